//! Point-cloud and table formats. Everything that touches files lives here, not in `pipeline`.
pub mod ascii;
pub mod lasio;
pub mod outputs;
pub mod ply;
pub mod raster;
pub mod tables;

use std::path::Path;

use crate::cloud::Cloud;
use crate::error::{Error, Result};

/// Cloud formats by extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CloudFormat {
    Las,
    Ascii,
    Ply,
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
            _ => Err(Error::Format(format!(
                "{}: unsupported file extension {ext:?} (las, laz, ply, xyz, txt, pts, csv)",
                path.display()
            ))),
        }
    }
}

/// Reads any supported cloud by extension, refusing one of more than `max_points` points.
pub fn read_cloud(path: &Path, scan: u16, max_points: u64) -> Result<Cloud> {
    match CloudFormat::of(path)? {
        CloudFormat::Las => lasio::read(path, scan, max_points),
        CloudFormat::Ascii => ascii::read(path, scan, max_points),
        CloudFormat::Ply => ply::read(path, scan, max_points),
    }
}

/// Reads several scans into one cloud in the frame of the first; `max_points` bounds them all.
pub(crate) fn read_scans(paths: &[impl AsRef<Path>], max_points: u64) -> Result<Cloud> {
    let mut all: Option<Cloud> = None;
    for (i, p) in paths.iter().enumerate() {
        let left = max_points.saturating_sub(all.as_ref().map_or(0, |a| a.len() as u64));
        let scan =
            u16::try_from(i).map_err(|_| Error::invalid("more than 65 536 scans in one plot"))?;
        let c = read_cloud(p.as_ref(), scan, left)?;
        match &mut all {
            None => all = Some(c),
            Some(a) => a.append(&c),
        }
    }
    all.ok_or_else(|| Error::invalid("no scans given"))
}

/// Points a file will hold, for a memory estimate before reading: the header's count for
/// LAS/LAZ (after the header checks) and PLY, the file size over the shortest usual line for
/// ASCII (an upper bound).
pub fn declared_points(path: &Path) -> Result<u64> {
    Ok(match CloudFormat::of(path)? {
        CloudFormat::Las => lasio::inspect(path)?.point_count,
        CloudFormat::Ascii | CloudFormat::Ply => std::fs::metadata(path)?.len() / 12,
    })
}

/// The EPSG code a LAS/LAZ file declares (GeoTIFF keys or WKT); `None` for other formats.
pub fn declared_epsg(path: &Path) -> Result<Option<u16>> {
    Ok(match CloudFormat::of(path)? {
        CloudFormat::Las => lasio::inspect(path)?.epsg,
        CloudFormat::Ascii | CloudFormat::Ply => None,
    })
}
