//! Writes a pipeline run to a directory: trees.csv, stem_curves.csv, plot.json, rasters,
//! report.html, registration.json, the cylinder models (qsm.csv, qsm.ply), the noise points
//! (noise.laz), the ground and lower stems a later campaign co-registers to (stable.laz) and,
//! when asked for, the classified plot (classified.laz) and the trees' points
//! (trees/tree_<id>.laz).
use std::path::Path;

use super::raster::{write_ascii_grid, write_geotiff};
use super::tables;
use crate::crs::Crs;
use crate::error::{Error, Result};
use crate::pipeline::Output;

/// Writes every output file of `out` into `dir` (created if missing). An output whose CRS
/// does not parse is an error naming it, before anything is written: its files would
/// otherwise claim a local frame.
pub fn write_dir(dir: &Path, out: &Output) -> Result<()> {
    let crs = crs_of(&out.summary.crs)?;
    std::fs::create_dir_all(dir)?;
    write_tables(dir, out)?;
    write_points(dir, out, crs.wkt())?;
    write_rasters(dir, out, &crs)
}

/// The CRS the files are written in. The plot's CRS is not checked on every path before a
/// run (a scan without a declared EPSG code skips `crs::check_scan`), so one that does not
/// parse is an error naming it, not a local frame its files would silently claim. A local
/// CRS has no code and no WKT.
fn crs_of(crs: &str) -> Result<Crs> {
    Crs::parse(crs).map_err(|e| Error::invalid(format!("the run's {e}")))
}

/// The tables, the plot summary, the report page, the registration and the cylinder models.
fn write_tables(dir: &Path, out: &Output) -> Result<()> {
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
    if !out.grid.cells.is_empty() {
        std::fs::write(dir.join("grid.csv"), tables::grid_csv(&out.grid.cells)?)?;
    }
    if !out.crowns.is_empty() {
        std::fs::write(dir.join("crowns.csv"), tables::crowns_csv(&out.crowns)?)?;
        let g = crowns_geojson(&out.crowns, &out.summary.crs)?;
        std::fs::write(dir.join("crowns.geojson"), serde_json::to_vec(&g)?)?;
    }
    if !out.qsm.is_empty() {
        std::fs::write(dir.join("qsm.csv"), tables::qsm_csv(&out.qsm)?)?;
        super::ply::write_cylinders(&dir.join("qsm.ply"), &out.qsm)?;
    }
    Ok(())
}

/// The point files: noise.laz, classified.laz and trees/tree_<id>.laz, each with `wkt`.
fn write_points(dir: &Path, out: &Output, wkt: Option<&str>) -> Result<()> {
    if !out.noise.is_empty() {
        // The points the noise filters took out, classified 7 (low) or 18 (air).
        super::lasio::write_with(&dir.join("noise.laz"), &out.noise, wkt, &Default::default())?;
    }
    write_stable(dir, out, wkt)?;
    if let Some(c) = &out.classified {
        let extras = super::lasio::Extras {
            tree: Some(&c.tree),
            hag: Some(&c.hag),
            wood: (c.wood.len() == c.cloud.len()).then_some(&c.wood[..]),
            ..Default::default()
        };
        super::lasio::write_with(&dir.join("classified.laz"), &c.cloud, wkt, &extras)?;
    }
    if let Some(c) = &out.crown_points {
        let extras = super::lasio::Extras {
            tree: Some(&c.crown),
            ..Default::default()
        };
        super::lasio::write_with(&dir.join("crowns.laz"), &c.cloud, wkt, &extras)?;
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
                ..Default::default()
            };
            super::lasio::write_with(
                &dir.join(format!("trees/tree_{id}.laz")),
                cloud,
                wkt,
                &extras,
            )?;
        }
    }
    Ok(())
}

/// RFC 7946 GeoJSON of the crowns: each outline a polygon in WGS 84 longitude/latitude, every
/// figure of the crown as properties (`x`, `y`, `z` in the plot's CRS). A local plot has no
/// place on the Earth: its features have null geometry (RFC 7946 §3.2); crowns.csv holds their
/// outlines in the local frame.
pub fn crowns_geojson(
    crowns: &[crate::pipeline::crowns::Crown],
    name: &str,
) -> Result<serde_json::Value> {
    let crs = crs_of(name)?;
    let mut features = Vec::with_capacity(crowns.len());
    for c in crowns {
        let ring: Vec<[f64; 2]> = c.outline.iter().chain(c.outline.first()).copied().collect();
        let geometry = crs
            .to_wgs84(&ring)?
            .filter(|r| r.len() >= 4)
            .map(|r| serde_json::json!({"type": "Polygon", "coordinates": [r]}));
        let props = crate::pipeline::crowns::Crown {
            outline: Vec::new(),
            ..c.clone()
        };
        features.push(serde_json::json!({"type": "Feature", "id": c.crown_id, "geometry": geometry, "properties": props}));
    }
    Ok(serde_json::json!({"type": "FeatureCollection", "native_crs": name, "features": features}))
}

/// stable.laz: the ground and lower stems a later campaign's change co-registers to (none
/// when the run kept none).
fn write_stable(dir: &Path, out: &Output, wkt: Option<&str>) -> Result<()> {
    if out.stable.is_empty() {
        return Ok(());
    }
    super::lasio::write_with(
        &dir.join("stable.laz"),
        &out.stable,
        wkt,
        &Default::default(),
    )
}

/// What a later campaign's change reads of this run besides its tables (stumps and ICP):
/// stable.laz, dsm.asc and dtm.asc, written into `dir`; the names of those written.
pub fn write_surfaces(dir: &Path, out: &Output) -> Result<Vec<&'static str>> {
    let crs = crs_of(&out.summary.crs)?;
    write_stable(dir, out, crs.wkt())?;
    let o = out.summary.origin;
    write_ascii_grid(&dir.join("dsm.asc"), &out.dsm, o, o[2])?;
    write_ascii_grid(&dir.join("dtm.asc"), &out.dtm, o, o[2])?;
    let mut names = vec!["dsm.asc", "dtm.asc"];
    if !out.stable.is_empty() {
        names.insert(0, "stable.laz");
    }
    Ok(names)
}

/// The DTM, DSM and CHM as ESRI ASCII grids (with a `.prj` when the CRS has a WKT) and
/// GeoTIFFs.
fn write_rasters(dir: &Path, out: &Output, crs: &Crs) -> Result<()> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unparsable_crs_is_an_error_naming_it() {
        for bad in ["EPSG:bogus", "EPSG:4326", "utm32"] {
            let e = crs_of(bad).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(e.contains(bad), "{bad}: {e}");
        }
        assert!(matches!(crs_of("local"), Ok(Crs::Local)));
        assert!(crs_of("EPSG:32632").is_ok_and(|c| c.epsg() == Some(32632)));
    }
}
