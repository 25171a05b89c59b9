//! Writes an M3C2 comparison to a directory: `m3c2.json` (the summary), `m3c2_core_points.csv`
//! and `m3c2.laz` (one row / point per core point) and `m3c2_dod.tif` (the DoD raster).
use std::path::Path;

use serde::Serialize;

use super::lasio::{Dim, Extras, Values};
use super::raster::write_geotiff;
use crate::change::m3c2::{CorePoint, M3c2};
use crate::cloud::Cloud;
use crate::crs::Crs;
use crate::error::Result;
use crate::geometry::raster::Raster;

/// Writes every M3C2 output of `result` (local coordinates around `origin`, in `crs`) and
/// `summary` into `dir` (created if missing).
pub fn write_dir(
    dir: &Path,
    result: &M3c2,
    origin: [f64; 3],
    crs: &Crs,
    summary: &impl Serialize,
) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("m3c2.json"), serde_json::to_vec_pretty(summary)?)?;
    write_results(dir, "m3c2", &result.core, &result.dod, origin, crs)
}

/// `<stem>_core_points.csv`, `<stem>.laz` and `<stem>_dod.tif` in `dir`: the core points with
/// their distances and the DoD raster, world coordinates.
pub fn write_results(
    dir: &Path,
    stem: &str,
    core: &[CorePoint],
    dod: &Raster,
    origin: [f64; 3],
    crs: &Crs,
) -> Result<()> {
    std::fs::write(
        dir.join(format!("{stem}_core_points.csv")),
        core_csv(core, origin)?,
    )?;
    write_las(&dir.join(format!("{stem}.laz")), core, origin, crs.wkt())?;
    write_geotiff(
        &dir.join(format!("{stem}_dod.tif")),
        dod,
        origin,
        0.0,
        crs.epsg(),
    )
}

/// The core points as CSV, world coordinates; an unknown value is an empty cell.
pub fn core_csv(core: &[CorePoint], origin: [f64; 3]) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "x_m",
        "y_m",
        "z_m",
        "normal_x",
        "normal_y",
        "normal_z",
        "normal_radius_m",
        "distance_m",
        "lod95_m",
        "significant",
        "n1",
        "n2",
        "sd1_m",
        "sd2_m",
    ])?;
    let num = |v: f64, digits: usize| {
        if v.is_finite() {
            format!("{v:.digits$}")
        } else {
            String::new()
        }
    };
    for r in core {
        let mut row: Vec<String> = (0..3)
            .map(|a| format!("{:.4}", origin[a] + r.xyz[a] as f64))
            .collect();
        row.extend(r.normal.iter().map(|v| num(*v, 6)));
        row.push(num(r.normal_radius_m, 3));
        for v in [r.distance_m, r.lod95_m] {
            row.push(num(v, 6));
        }
        row.push(u8::from(r.significant).to_string());
        row.push(r.n1.to_string());
        row.push(r.n2.to_string());
        for v in [r.sd1_m, r.sd2_m] {
            row.push(num(v, 6));
        }
        w.write_record(&row)?;
    }
    w.into_inner()
        .map_err(|e| crate::error::Error::internal(e.to_string()))
}

/// The core points as LAS 1.4 with extra bytes `distance`, `lod95`, `significant`, `n1`, `n2`
/// (NaN distance and LoD where not measured).
fn write_las(path: &Path, core: &[CorePoint], origin: [f64; 3], wkt: Option<&str>) -> Result<()> {
    let mut cloud = Cloud::with_origin(origin);
    cloud.xyz = core.iter().map(|r| r.xyz).collect();
    cloud.scan = vec![0; core.len()];
    cloud.class = vec![crate::cloud::class::NEVER; core.len()];
    let distance: Vec<f32> = core.iter().map(|r| r.distance_m as f32).collect();
    let lod: Vec<f32> = core.iter().map(|r| r.lod95_m as f32).collect();
    let significant: Vec<bool> = core.iter().map(|r| r.significant).collect();
    let n1: Vec<u32> = core.iter().map(|r| r.n1).collect();
    let n2: Vec<u32> = core.iter().map(|r| r.n2).collect();
    let dim = |name, description, values| Dim {
        name,
        description,
        values,
    };
    let extras = Extras {
        more: vec![
            dim(
                "distance",
                "M3C2 distance (m; NaN: none)",
                Values::F32(&distance),
            ),
            dim("lod95", "level of detection 95 % (m)", Values::F32(&lod)),
            dim(
                "significant",
                "1: |distance| > lod95",
                Values::Bool(&significant),
            ),
            dim("n1", "reference points in cylinder", Values::U32(&n1)),
            dim("n2", "compared points in cylinder", Values::U32(&n2)),
        ],
        ..Default::default()
    };
    super::lasio::write_with(path, &cloud, wkt, &extras)
}
