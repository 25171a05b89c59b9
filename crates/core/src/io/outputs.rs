//! Writes a pipeline run to a directory: trees.csv, stem_curves.csv, plot.json, rasters,
//! report.html, registration.json, the cylinder models (qsm.csv, qsm.ply), the noise points (noise.laz)
//! and, when asked for, the classified plot (classified.laz) and the trees' points
//! (trees/tree_<id>.laz).
use std::path::Path;

use super::raster::{write_ascii_grid, write_geotiff};
use super::tables;
use crate::error::Result;
use crate::pipeline::Output;

pub fn write_dir(dir: &Path, out: &Output) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    // The plot's CRS was checked when the plot was made; a local one has no code and no WKT.
    let crs = crate::crs::Crs::parse(&out.summary.crs).unwrap_or(crate::crs::Crs::Local);

    std::fs::write(dir.join("trees.csv"), tables::trees_csv(&out.trees)?)?;
    std::fs::write(
        dir.join("stem_curves.csv"),
        tables::curves_csv(&out.curves)?,
    )?;
    std::fs::write(
        dir.join("plot.json"),
        serde_json::to_vec_pretty(&out.summary)?,
    )?;
    let figures = super::html::Figures::of(out);
    let report = super::html::html(&super::html::Report {
        summary: &out.summary,
        trees: &out.trees,
        curves: &out.curves,
        figures: &figures,
        qsm: &out.qsm,
        inventory: None,
        all_trees: false,
    });
    std::fs::write(dir.join("report.html"), report)?;
    if let Some(r) = &out.summary.registration {
        std::fs::write(dir.join("registration.json"), serde_json::to_vec_pretty(r)?)?;
    }
    if !out.qsm.is_empty() {
        std::fs::write(dir.join("qsm.csv"), tables::qsm_csv(&out.qsm)?)?;
        super::ply::write_cylinders(&dir.join("qsm.ply"), &out.qsm)?;
    }
    if !out.noise.is_empty() {
        // The points the noise filters took out, classified 7 (low) or 18 (air).
        super::lasio::write_with(
            &dir.join("noise.laz"),
            &out.noise,
            crs.wkt(),
            &Default::default(),
        )?;
    }
    if let Some(c) = &out.classified {
        let extras = super::lasio::Extras {
            tree: Some(&c.tree),
            hag: Some(&c.hag),
            wood: (c.wood.len() == c.cloud.len()).then_some(&c.wood[..]),
        };
        super::lasio::write_with(&dir.join("classified.laz"), &c.cloud, crs.wkt(), &extras)?;
    }
    if !out.tree_points.is_empty() {
        std::fs::create_dir_all(dir.join("trees"))?;
        for t in &out.tree_points {
            // Each point carries its tree's id, and its wood/leaf label when modelled.
            let (id, cloud) = (t.tree_id, &t.cloud);
            let ids = vec![id; cloud.len()];
            let extras = super::lasio::Extras {
                tree: Some(&ids),
                hag: None,
                wood: (t.wood.len() == cloud.len()).then_some(&t.wood[..]),
            };
            super::lasio::write_with(
                &dir.join(format!("trees/tree_{id}.laz")),
                cloud,
                crs.wkt(),
                &extras,
            )?;
        }
    }
    let o = out.summary.origin;
    let epsg = crs.epsg();
    for (name, r, shift) in [
        ("dtm", &out.dtm, o[2]),
        ("dsm", &out.dsm, o[2]),
        ("chm", &out.chm, 0.0),
    ] {
        write_ascii_grid(&dir.join(format!("{name}.asc")), r, o, shift)?;
        if let Some(wkt) = crs.wkt() {
            // The ESRI ASCII grid's CRS lives in a `.prj` beside it (GDAL and QGIS read it).
            std::fs::write(dir.join(format!("{name}.prj")), wkt)?;
        }
        write_geotiff(&dir.join(format!("{name}.tif")), r, o, shift, epsg)?;
    }
    Ok(())
}
