//! E57 (ASTM E2807) scans through the `e57` crate: every point cloud in the file with its pose
//! applied, so a multi-station file comes out in its project frame as one scan; spherical
//! records are turned Cartesian by the crate, and points without a valid Cartesian position
//! (no return) are skipped.
use std::path::Path;

use e57::{CartesianCoordinate, E57Reader};

use crate::cloud::{Attrs, Cloud};
use crate::error::{Error, Result};

fn bad(path: &Path, e: e57::Error) -> Error {
    Error::Format(format!("{}: not a readable E57 file: {e}", path.display()))
}

/// Points the file's point clouds declare (read from its XML section only).
pub fn declared(path: &Path) -> Result<u64> {
    let reader = E57Reader::from_file(path).map_err(|e| bad(path, e))?;
    Ok(reader.pointclouds().iter().map(|c| c.records).sum())
}

/// Reads all point clouds of an E57 file, refusing more than `max_points` points (counted
/// from the declared records before any is read); intensity and colour when `keep`.
pub fn read(path: &Path, scan: u16, max_points: u64, keep: bool) -> Result<Cloud> {
    let bad = |e| bad(path, e);
    let mut reader = E57Reader::from_file(path).map_err(bad)?;
    let clouds = reader.pointclouds();
    let declared: u64 = clouds.iter().map(|c| c.records).sum();
    if declared > max_points {
        return Err(Error::Format(format!(
            "{}: declares {declared} points, more than the {max_points} the job's memory budget allows",
            path.display()
        )));
    }
    let mut pts: Vec<[f64; 3]> = Vec::new();
    let mut attrs = Attrs::default();
    for pc in &clouds {
        for p in reader.pointcloud_simple(pc).map_err(bad)? {
            let p = p.map_err(bad)?;
            match p.cartesian {
                CartesianCoordinate::Valid { x, y, z }
                    if x.is_finite() && y.is_finite() && z.is_finite() =>
                {
                    pts.push([x, y, z]);
                    if !keep {
                        continue;
                    }
                    // The crate scales intensity and colour to 0–1; LAS keeps 16 bits.
                    attrs.intensity.push(p.intensity.map_or(0, to_u16));
                    let c = p.color.map_or([0.0; 3], |c| [c.red, c.green, c.blue]);
                    attrs.rgb.push(c.map(to_u16));
                }
                _ => {}
            }
        }
    }
    attrs.drop_blank();
    if pts.is_empty() {
        return Err(Error::Format(format!(
            "{}: no points with a valid position",
            path.display()
        )));
    }
    let mut cloud = Cloud::from_world(&pts, scan);
    cloud.attrs = attrs;
    Ok(cloud)
}

fn to_u16(unit: f32) -> u16 {
    (unit.clamp(0.0, 1.0) * f32::from(u16::MAX)).round() as u16
}
