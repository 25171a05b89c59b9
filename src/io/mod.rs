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

/// Reads any supported cloud by extension.
pub fn read_cloud(path: &Path, scan: u16) -> Result<Cloud> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    match ext.as_str() {
        "las" | "laz" => lasio::read(path, scan),
        "xyz" | "txt" | "pts" | "csv" | "asc" => ascii::read(path, scan),
        "ply" => ply::read(path, scan),
        _ => Err(Error::Format(format!("unsupported file extension {ext:?} (las, laz, ply, xyz, txt, pts, csv)"))),
    }
}

/// Reads several scans into one cloud in the frame of the first.
pub fn read_scans(paths: &[impl AsRef<Path>]) -> Result<Cloud> {
    let mut all: Option<Cloud> = None;
    for (i, p) in paths.iter().enumerate() {
        let c = read_cloud(p.as_ref(), i as u16)?;
        match &mut all {
            None => all = Some(c),
            Some(a) => a.append(&c),
        }
    }
    all.ok_or_else(|| Error::invalid("no scans given"))
}
