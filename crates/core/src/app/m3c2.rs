//! The `m3c2` use case: two epochs' files in, the surface change between them out, with the
//! inputs, parameters and version it was computed from.
use std::path::Path;

use serde::Serialize;

use crate::change::m3c2::{self, M3c2, M3c2Metrics, M3c2Params};
use crate::cloud::Cloud;
use crate::crs::Crs;
use crate::error::{Error, Result};
use crate::io;
use crate::pipeline::InputFile;

/// What `m3c2.json` holds: the counts and statistics, and what produced them.
#[derive(Clone, Debug, Serialize)]
pub struct M3c2Summary {
    /// Counts, share significant and distance statistics.
    #[serde(flatten)]
    pub metrics: M3c2Metrics,
    /// CRS of the outputs: `local` or `EPSG:<code>` (the one the files declare).
    pub crs: String,
    /// The reference epoch (normals and core points come from it).
    pub reference: InputFile,
    /// The compared (later) epoch.
    pub compared: InputFile,
    /// The core points file, when core points were given.
    pub core_points_file: Option<InputFile>,
    /// The parameters, defaults resolved.
    pub params: M3c2Params,
    /// The software version.
    pub version: String,
}

/// A comparison: its result in the reference's local frame, the frame, and the summary.
pub struct M3c2Run {
    /// Core points and DoD raster.
    pub result: M3c2,
    /// World coordinates of the local frame's zero (the reference epoch's).
    pub origin: [f64; 3],
    /// The CRS the epochs declare (local when neither does).
    pub crs: Crs,
    /// What `m3c2.json` holds.
    pub summary: M3c2Summary,
}

/// M3C2 from `reference` to `compared` (any cloud format), at the points of `core` when given
/// (any cloud format) or subsampled from the reference. Files declaring different CRSs are
/// refused; `max_points` bounds each read.
pub fn m3c2(
    reference: &Path,
    compared: &Path,
    core: Option<&Path>,
    p: &M3c2Params,
    max_points: u64,
) -> Result<M3c2Run> {
    let crs = common_crs(&[Some(reference), Some(compared), core])?;
    let ref_cloud = read(reference, max_points)?;
    let origin = ref_cloud.origin;
    let cmp = in_frame(&read(compared, max_points)?, origin);
    let core_pts = core
        .map(|c| read(c, max_points).map(|cloud| in_frame(&cloud, origin)))
        .transpose()?;
    let (result, metrics) = m3c2::run(&ref_cloud.xyz, &cmp, core_pts.as_deref(), p)?;
    let summary = M3c2Summary {
        metrics,
        crs: crs.epsg().map_or("local".into(), |c| format!("EPSG:{c}")),
        reference: io::input_file(reference)?,
        compared: io::input_file(compared)?,
        core_points_file: core.map(io::input_file).transpose()?,
        params: p.clone(),
        version: crate::params::VERSION.to_string(),
    };
    Ok(M3c2Run {
        result,
        origin,
        crs,
        summary,
    })
}

/// The CRS the files declare: one EPSG code shared by those that declare one, or local.
fn common_crs(paths: &[Option<&Path>]) -> Result<Crs> {
    let mut seen: Option<(u16, &Path)> = None;
    for path in paths.iter().flatten() {
        let Some(code) = io::declared_epsg(path).map_err(|e| in_file(path, e))? else {
            continue;
        };
        match seen {
            Some((first, at)) if first != code => {
                return Err(Error::invalid(format!(
                    "{} declares EPSG:{code} but {} declares EPSG:{first}: reproject one epoch into the other's CRS first",
                    path.display(),
                    at.display()
                )));
            }
            _ => seen = Some((code, path)),
        }
    }
    match seen {
        Some((code, path)) => Crs::parse(&format!("EPSG:{code}")).map_err(|e| in_file(path, e)),
        None => Ok(Crs::Local),
    }
}

/// One file's cloud, its errors naming it; a file without points is an error.
fn read(path: &Path, max_points: u64) -> Result<Cloud> {
    if !path.is_file() {
        return Err(Error::NotFound(format!("file {}", path.display())));
    }
    let cloud = io::read_scans(&[path], max_points, false).map_err(|e| in_file(path, e))?;
    if cloud.is_empty() {
        return Err(Error::invalid(format!("{}: no points", path.display())));
    }
    Ok(cloud)
}

/// The error of reading `path`, naming it when the reader did not.
fn in_file(path: &Path, e: Error) -> Error {
    let name = path.display().to_string();
    match e {
        Error::Format(m) if !m.contains(&name) => Error::Format(format!("{name}: {m}")),
        Error::Invalid(m) if !m.contains(&name) => Error::Invalid(format!("{name}: {m}")),
        other => other,
    }
}

/// The cloud's points in the local frame around `origin`.
fn in_frame(c: &Cloud, origin: [f64; 3]) -> Vec<[f32; 3]> {
    let d: [f64; 3] = std::array::from_fn(|a| c.origin[a] - origin[a]);
    c.xyz
        .iter()
        .map(|q| std::array::from_fn(|a| (q[a] as f64 + d[a]) as f32))
        .collect()
}
