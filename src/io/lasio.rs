//! LAS/LAZ 1.0–1.4, all point formats, through the `las` crate (LAZ via `laz-rs`).
use std::path::Path;

use las::Reader;
use serde::Serialize;
use utoipa::ToSchema;

use crate::cloud::Cloud;
use crate::error::{Error, Result};

const CHUNK: u64 = 1 << 20;

/// Header facts checked before a scan is accepted.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct ScanInfo {
    pub version: String,
    pub point_format: u8,
    pub compressed: bool,
    pub point_count: u64,
    pub bounds_min: [f64; 3],
    pub bounds_max: [f64; 3],
    pub scale: [f64; 3],
    pub offset: [f64; 3],
    /// EPSG code of the horizontal CRS when the file carries GeoTIFF keys.
    pub epsg: Option<u16>,
    pub has_wkt: bool,
}

/// Parses and sanity-checks the header; detects truncation of uncompressed files.
pub fn inspect(path: &Path) -> Result<ScanInfo> {
    let reader = Reader::from_path(path).map_err(|e| Error::Format(format!("not a readable LAS/LAZ file: {e}")))?;
    let h = reader.header();
    let fmt = h.point_format();
    let n = h.number_of_points();
    let b = h.bounds();
    let t = h.transforms();
    let info = ScanInfo {
        version: format!("{}.{}", h.version().major, h.version().minor),
        point_format: fmt.to_u8().unwrap_or(255),
        compressed: fmt.is_compressed,
        point_count: n,
        bounds_min: [b.min.x, b.min.y, b.min.z],
        bounds_max: [b.max.x, b.max.y, b.max.z],
        scale: [t.x.scale, t.y.scale, t.z.scale],
        offset: [t.x.offset, t.y.offset, t.z.offset],
        epsg: h.get_geotiff_crs().ok().flatten().and_then(|c| c.get_projected_crs_geo_key_value().or_else(|| c.get_geodetic_crs_geo_key_value())),
        has_wkt: h.has_wkt_crs(),
    };
    if n == 0 {
        return Err(Error::Format("the header declares zero points".into()));
    }
    if info.scale.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(Error::Format("scale factors must be positive".into()));
    }
    let finite = info.bounds_min.iter().chain(&info.bounds_max).all(|v| v.is_finite());
    if !finite || (0..3).any(|a| info.bounds_min[a] > info.bounds_max[a]) {
        return Err(Error::Format("header bounds are invalid".into()));
    }
    if !info.compressed {
        let raw = las::raw::Header::read_from(std::fs::File::open(path)?)?;
        let need = raw.offset_to_point_data as u64 + n * raw.point_data_record_length as u64;
        let have = std::fs::metadata(path)?.len();
        if have < need {
            return Err(Error::Format(format!("truncated: header declares {n} points ({need} bytes), file has {have} bytes")));
        }
    }
    Ok(info)
}

/// Reads every point in 1 M-point chunks into a cloud (origin from the header bounds).
pub fn read(path: &Path, scan: u16) -> Result<Cloud> {
    let mut reader = Reader::from_path(path)?;
    let h = reader.header();
    let b = h.bounds();
    let n = h.number_of_points();
    let origin = [b.min.x.floor(), b.min.y.floor(), b.min.z.floor()];
    let mut cloud = Cloud::with_origin(origin);
    cloud.xyz.reserve(n as usize);
    cloud.scan.reserve(n as usize);
    let mut buf = las::PointDataBuilder::new().for_header(h).build();
    loop {
        let got = reader.fill_points(CHUNK, &mut buf)?;
        if got == 0 {
            break;
        }
        for ((x, y), z) in buf.x().zip(buf.y()).zip(buf.z()) {
            cloud.push_world([x, y, z], scan);
        }
    }
    if cloud.is_empty() {
        return Err(Error::Format(format!("{}: no points", path.display())));
    }
    // The header bounds may be stale; re-anchor if the data fall below them.
    let data_origin = crate::cloud::floor_min((0..cloud.len()).map(|i| cloud.world(i)));
    if data_origin != origin {
        let world: Vec<[f64; 3]> = (0..cloud.len()).map(|i| cloud.world(i)).collect();
        cloud = Cloud::from_world(&world, scan);
    }
    Ok(cloud)
}

/// Writes a cloud as LAS/LAZ (by extension) with 0.1 mm scale, format 0, LAS 1.2; the scan
/// index goes to `point_source_id`.
pub fn write(path: &Path, cloud: &Cloud) -> Result<()> {
    let mut builder = las::Builder::from((1, 2));
    builder.point_format = las::point::Format::new(0)?;
    let scale = 0.0001;
    builder.transforms = las::Vector {
        x: las::Transform { scale, offset: cloud.origin[0] },
        y: las::Transform { scale, offset: cloud.origin[1] },
        z: las::Transform { scale, offset: cloud.origin[2] },
    };
    let header = builder.into_header()?;
    let mut w = las::Writer::from_path(path, header)?;
    for i in 0..cloud.len() {
        let p = cloud.world(i);
        w.write_point(las::Point { x: p[0], y: p[1], z: p[2], point_source_id: cloud.scan[i], ..Default::default() })?;
    }
    w.close()?;
    Ok(())
}
