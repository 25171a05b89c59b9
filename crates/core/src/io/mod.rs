//! Point-cloud and table formats. Everything that touches files lives here, not in `pipeline`.
pub mod area;
pub mod ascii;
pub mod campaign;
pub mod change_report;
pub mod e57;
pub mod html;
pub mod lasio;
pub mod m3c2;
pub mod outputs;
pub mod ply;
pub mod raster;
pub mod tables;

use std::path::Path;

use crate::cloud::{Cloud, Window};
use crate::error::{Error, Result};

/// Cloud formats by extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CloudFormat {
    Las,
    Ascii,
    Ply,
    E57,
}

impl CloudFormat {
    pub fn of(path: &Path) -> Result<CloudFormat> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or("")
            .to_ascii_lowercase();
        match ext.as_str() {
            "las" | "laz" => Ok(CloudFormat::Las),
            "xyz" | "txt" | "pts" | "csv" | "asc" => Ok(CloudFormat::Ascii),
            "ply" => Ok(CloudFormat::Ply),
            "e57" => Ok(CloudFormat::E57),
            _ => Err(Error::Format(format!(
                "{}: unsupported file extension {ext:?} (las, laz, e57, ply, xyz, txt, pts, csv)",
                path.display()
            ))),
        }
    }

    /// What a file holds, from its first bytes: an upload arrives without a name to trust.
    /// `LASF` is LAS/LAZ, `ASTM-E57` E57, a `ply` line PLY, anything else is read as ASCII
    /// `x y z` lines.
    pub fn sniff(path: &Path) -> Result<CloudFormat> {
        use std::io::Read;
        let mut head = [0u8; 8];
        let n = std::fs::File::open(path)?.read(&mut head)?;
        Ok(match &head[..n] {
            [b'L', b'A', b'S', b'F', ..] => CloudFormat::Las,
            b"ASTM-E57" => CloudFormat::E57,
            [b'p', b'l', b'y', b'\n' | b'\r', ..] => CloudFormat::Ply,
            _ => CloudFormat::Ascii,
        })
    }

    /// The extension a stored scan of this format gets (what `read_cloud` goes by).
    pub fn extension(self, compressed: bool) -> &'static str {
        match self {
            CloudFormat::Las if compressed => "laz",
            CloudFormat::Las => "las",
            CloudFormat::Ascii => "xyz",
            CloudFormat::Ply => "ply",
            CloudFormat::E57 => "e57",
        }
    }

    /// Its name in a scan record (`info_json.format`).
    pub fn name(self) -> &'static str {
        match self {
            CloudFormat::Las => "las",
            CloudFormat::Ascii => "ascii",
            CloudFormat::Ply => "ply",
            CloudFormat::E57 => "e57",
        }
    }
}

/// An uploaded scan's record, whatever its format (by content): the header's facts for
/// LAS/LAZ; for E57, PLY and ASCII the count and bounds of the points themselves (ASCII
/// streamed, the others read), refused beyond `max_points`.
pub fn inspect(path: &Path, max_points: u64) -> Result<(CloudFormat, lasio::ScanInfo)> {
    let format = CloudFormat::sniff(path)?;
    let named = |e: Error| match e {
        Error::Format(m) => {
            Error::Format(format!("not a LAS/LAZ, E57, PLY or ASCII x y z cloud: {m}"))
        }
        other => other,
    };
    let (count, lo, hi) = match format {
        CloudFormat::Las => return Ok((format, lasio::inspect(path)?)),
        CloudFormat::Ascii => ascii::summary(path, max_points).map_err(named)?,
        CloudFormat::Ply | CloudFormat::E57 => {
            let c = read_as(format, path, 0, max_points, false).map_err(named)?;
            let (lo, hi) = c
                .bounds()
                .ok_or_else(|| Error::Format(format!("{}: no points", path.display())))?;
            let world = |p: [f32; 3]| std::array::from_fn(|k| c.origin[k] + p[k] as f64);
            (c.len() as u64, world(lo), world(hi))
        }
    };
    let info = lasio::ScanInfo {
        format: format.name().into(),
        version: String::new(),
        point_format: 0,
        compressed: false,
        point_count: count,
        bounds_min: lo,
        bounds_max: hi,
        scale: [0.0; 3],
        offset: [0.0; 3],
        epsg: None,
        has_wkt: false,
    };
    Ok((format, info))
}

/// Reads any supported cloud by extension, refusing one of more than `max_points` points.
pub fn read_cloud(path: &Path, scan: u16, max_points: u64) -> Result<Cloud> {
    read_as(CloudFormat::of(path)?, path, scan, max_points, true)
}

/// Reads a cloud of a known format, whatever its file name; `attrs`: keep intensity, time and
/// colour (only exported clouds show them, and they cost up to 16 bytes a point).
fn read_as(
    format: CloudFormat,
    path: &Path,
    scan: u16,
    max_points: u64,
    attrs: bool,
) -> Result<Cloud> {
    match format {
        CloudFormat::Las => lasio::read(path, scan, max_points, attrs),
        CloudFormat::Ascii => ascii::read(path, scan, max_points),
        CloudFormat::Ply => ply::read(path, scan, max_points),
        CloudFormat::E57 => e57::read(path, scan, max_points, attrs),
    }
}

/// Reads several scans into one cloud in the frame of the first; `max_points` bounds them all;
/// `attrs` as for [`read_as`].
pub(crate) fn read_scans(
    paths: &[impl AsRef<Path>],
    max_points: u64,
    attrs: bool,
) -> Result<Cloud> {
    let indexed = paths
        .iter()
        .enumerate()
        .map(|(i, p)| Ok((scan_index(i)?, p.as_ref())))
        .collect::<Result<Vec<_>>>()?;
    read_indexed(&indexed, max_points, attrs)
}

/// [`read_scans`] of some of a plot's scans, each with its index in the plot.
pub(crate) fn read_indexed(paths: &[(u16, &Path)], max_points: u64, attrs: bool) -> Result<Cloud> {
    let mut all: Option<Cloud> = None;
    for &(scan, path) in paths {
        let left = max_points.saturating_sub(all.as_ref().map_or(0, |a| a.len() as u64));
        let c = read_as(CloudFormat::of(path)?, path, scan, left, attrs)?;
        match &mut all {
            None => all = Some(c),
            Some(a) => a.append(&c),
        }
    }
    all.ok_or_else(|| Error::invalid("no scans given"))
}

/// The points of several LAS/LAZ scans inside any of `windows` (one frame), in that frame
/// (one tile of a plot and the survey's blocks), streamed, so memory follows the windows, not
/// the files.
pub(crate) fn read_window(
    paths: &[impl AsRef<Path>],
    max_points: u64,
    attrs: bool,
    windows: &[Window],
) -> Result<Cloud> {
    let origin = windows.first().map(|w| w.origin).unwrap_or_default();
    let mut all = Cloud::with_origin(origin);
    for (i, p) in paths.iter().enumerate() {
        let left = max_points.saturating_sub(all.len() as u64);
        let path = p.as_ref();
        let scan = scan_index(i)?;
        if CloudFormat::of(path)? != CloudFormat::Las {
            return Err(Error::invalid(format!(
                "{}: only LAS/LAZ scans are read tile by tile",
                path.display()
            )));
        }
        let c = lasio::read_window(path, scan, left, attrs, windows)?;
        all.append(&c);
        if all.len() as u64 > max_points {
            return Err(Error::Format(format!(
                "one tile holds more than the {max_points} points the job's memory budget allows; use smaller tiles (params.tiles.size_m)"
            )));
        }
    }
    Ok(all)
}

pub(crate) fn scan_index(i: usize) -> Result<u16> {
    u16::try_from(i).map_err(|_| Error::invalid("more than 65 536 scans in one plot"))
}

/// An input file's name, size and SHA-256, read in 1 MiB blocks.
pub fn input_file(path: &Path) -> Result<crate::pipeline::InputFile> {
    use sha2::Digest as _;
    use std::io::Read as _;
    let mut f = std::fs::File::open(path)?;
    let mut h = sha2::Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        bytes += n as u64;
        h.update(&buf[..n]);
    }
    Ok(crate::pipeline::InputFile {
        name: path
            .file_name()
            .map_or_else(String::new, |n| n.to_string_lossy().into_owned()),
        bytes,
        sha256: hex::encode(h.finalize()),
    })
}

/// Points a file will hold, for a memory estimate before reading: the header's count for
/// LAS/LAZ (after the header checks) and E57, for PLY and ASCII the file size over the
/// shortest usual record (an upper bound).
pub fn declared_points(path: &Path) -> Result<u64> {
    Ok(match CloudFormat::of(path)? {
        CloudFormat::Las => lasio::inspect(path)?.point_count,
        CloudFormat::E57 => e57::declared(path)?,
        CloudFormat::Ascii | CloudFormat::Ply => std::fs::metadata(path)?.len() / 12,
    })
}

/// The EPSG code a LAS/LAZ file declares (GeoTIFF keys or WKT); `None` for other formats.
pub fn declared_epsg(path: &Path) -> Result<Option<u16>> {
    Ok(match CloudFormat::of(path)? {
        CloudFormat::Las => lasio::inspect(path)?.epsg,
        CloudFormat::Ascii | CloudFormat::Ply | CloudFormat::E57 => None,
    })
}
