//! An area's carbon over one machine: its airborne or UAV tiles run through the chain (ground,
//! crowns and the grid metrics, tile by tile, with the calibration plots' footprints), its
//! calibration plots read (TLS `process` runs, or field plots given with their carbon), the
//! area-based model fitted and applied to every cell (`area`), and the map and total written
//! by `io::area`.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::area::link::TreeRef;
use crate::area::request::{AreaRequest, PlotRef};
use crate::area::{self, AreaResult, Calibration, CellCarbon, CrownAgb};
use crate::error::{Error, Result};
use crate::pipeline::crowns::Crown;
use crate::pipeline::grid::{Footprint, Grid, GridParams};
use crate::pipeline::plan::RunPlan;
use crate::pipeline::{Output, PlotSummary, Runner};
use crate::plot::{Geometry, PlotMeta};

/// A calibration plot read (from a run's files here, from the database in the service),
/// before its footprint is measured.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Known {
    /// The plot's name.
    pub name: String,
    /// Its trees, for the crowns (none listed: empty).
    pub trees: Vec<TreeRef>,
    /// Its outline in the area's CRS.
    pub geometry: Geometry,
    /// Its carbon (Mg C ha⁻¹).
    pub carbon: f64,
    /// The carbon's standard error (Mg C ha⁻¹).
    pub sd: f64,
}

/// The figures of an area run.
pub struct AreaRun {
    /// The total, the model and the flags.
    pub result: AreaResult,
    /// Every predicted cell.
    pub cells: Vec<CellCarbon>,
    /// The tiles' run (crowns, DTM, grid metrics, its summary and provenance).
    pub lidar: Output,
    /// Each crown's AGB by the crown model (empty without one).
    pub crown_agb: Vec<CrownAgb>,
}

/// Reads `r`: a run's plot.json, or the field plot as given.
fn known(r: &PlotRef, base: &Path, crs: &str) -> Result<Known> {
    let Some(dir) = &r.run else {
        let name = r.name.clone().unwrap_or_default();
        let need = |what: &str| {
            Error::invalid(format!(
                "calibration plot `{name}`: a field plot needs `{what}`"
            ))
        };
        let trees = match &r.trees {
            Some(t) => trees_of(&base.join(t), &name)?,
            None => Vec::new(),
        };
        return Ok(Known {
            trees,
            geometry: r.geometry.clone().ok_or_else(|| need("geometry"))?,
            carbon: r.carbon_mg_ha.ok_or_else(|| need("carbon_mg_ha"))?,
            sd: r.sd_mg_ha.ok_or_else(|| need("sd_mg_ha"))?,
            name: r.name.clone().ok_or_else(|| need("name"))?,
        });
    };
    let path = base.join(dir).join("plot.json");
    let bytes = std::fs::read(&path)
        .map_err(|e| Error::invalid(format!("calibration run {}: {e}", path.display())))?;
    let bad =
        |e: serde_json::Error| Error::invalid(format!("calibration run {}: {e}", path.display()));
    // The CRS first: a run from another project says so rather than what else it lacks.
    let v: serde_json::Value = serde_json::from_slice(&bytes).map_err(bad)?;
    if v["crs"] != crs {
        return Err(Error::invalid(format!(
            "calibration plot `{}` is in {}; the area is in {crs}",
            v["plot"].as_str().unwrap_or("?"),
            v["crs"].as_str().unwrap_or("no CRS")
        )));
    }
    let s: PlotSummary = serde_json::from_value(v).map_err(bad)?;
    let carbon = s.carbon.as_ref().ok_or_else(|| {
        Error::invalid(format!(
            "calibration plot `{}` has no carbon (status {}): it cannot calibrate",
            s.plot,
            s.status.as_str()
        ))
    })?;
    let geometry = r.geometry.clone().or(s.geometry.clone()).ok_or_else(|| {
        Error::invalid(format!(
            "calibration plot `{}`: its run records no outline; give `geometry`",
            s.plot
        ))
    })?;
    Ok(Known {
        trees: trees_of(&base.join(dir).join("trees.csv"), &s.plot)?,
        name: s.plot.clone(),
        geometry,
        carbon: carbon.carbon_mg_ha.mean,
        sd: carbon.carbon_mg_ha.sd,
    })
}

/// The trees of a trees CSV (`x_m`, `y_m`, `height_m`, `agb_kg`; rows without a position or
/// an AGB left out; `inside_plot` false left out).
fn trees_of(path: &Path, plot: &str) -> Result<Vec<TreeRef>> {
    let bytes = std::fs::read(path).map_err(|e| {
        Error::invalid(format!(
            "calibration plot `{plot}`: {}: {e}",
            path.display()
        ))
    })?;
    let t = crate::io::tables::Table::parse(&bytes)?;
    let c = |n: &str| t.col(&[n]);
    let (x, y, h, agb, id, inside) = (
        c("x_m"),
        c("y_m"),
        c("height_m"),
        c("agb_kg"),
        c("tree_id"),
        c("inside_plot"),
    );
    if x.is_none() || y.is_none() || agb.is_none() {
        return Err(Error::invalid(format!(
            "calibration plot `{plot}`: {} needs columns x_m, y_m and agb_kg",
            path.display()
        )));
    }
    let mut out = Vec::new();
    for r in 0..t.len() {
        if t.get(r, inside) == Some("false") {
            continue;
        }
        let (Some(xv), Some(yv), Some(a)) = (t.num(r, x), t.num(r, y), t.num(r, agb)) else {
            continue;
        };
        out.push(TreeRef {
            plot: plot.to_string(),
            tree_id: t.num(r, id).map_or(r as u32 + 1, |v| v as u32),
            x: xv,
            y: yv,
            height_m: t.num(r, h).filter(|v| v.is_finite() && *v > 0.0),
            agb_kg: a,
        });
    }
    Ok(out)
}

/// Each calibration plot's footprint, for the grid stage to measure.
pub fn footprints(known: &[Known]) -> Vec<Footprint> {
    known
        .iter()
        .map(|k| Footprint {
            name: k.name.clone(),
            geometry: k.geometry.clone(),
        })
        .collect()
}

/// The params the tiles run under: the request's, with the plots' footprints, a tile buffer
/// that holds every footprint whole, and no stable cloud kept unless asked for.
pub fn tiles_params(req: &AreaRequest, feet: &[Footprint]) -> Result<serde_json::Value> {
    let reach = feet
        .iter()
        .map(|f| {
            let c = crate::pipeline::grid::center(&f.geometry);
            f.geometry
                .outline()
                .iter()
                .map(|q| (q[0] - c[0]).hypot(q[1] - c[1]))
                .fold(0.0, f64::max)
        })
        .fold(0.0, f64::max);
    let mut params = req.params.clone().unwrap_or_else(|| serde_json::json!({}));
    let obj = params
        .as_object_mut()
        .ok_or_else(|| Error::invalid("area request: params must be an object"))?;
    let grid = obj.entry("grid").or_insert_with(|| serde_json::json!({}));
    grid.as_object_mut()
        .ok_or_else(|| Error::invalid("area request: params.grid must be an object"))?
        .insert("footprints".into(), serde_json::to_value(feet)?);
    let tiles = obj.entry("tiles").or_insert_with(|| serde_json::json!({}));
    let tiles = tiles
        .as_object_mut()
        .ok_or_else(|| Error::invalid("area request: params.tiles must be an object"))?;
    let buffer = tiles
        .get("buffer_m")
        .and_then(|v| v.as_f64())
        .unwrap_or(12.0);
    tiles.insert("buffer_m".into(), (buffer.max(reach + 1.0)).into());
    // The area's surfaces at 1 m unless asked: the merge holds them whole, and the map the
    // area is for is at the grid's cells (20 m).
    tiles.entry("merged_cell_m").or_insert(1.0.into());
    // An area's tiles are no permanent plot's campaign: without a later change to refine,
    // their ground is not kept (at an area's size it would be most of its returns, held
    // whole by the merge), unless the request asks for it.
    let stable = obj.entry("stable").or_insert_with(|| serde_json::json!({}));
    if let Some(st) = stable.as_object_mut() {
        st.entry("enabled").or_insert(false.into());
    }
    Ok(params)
}

/// The plot metadata the tiles run under: the area's name, CRS and sensor, and `params`
/// (the request's without footprints when the service creates the area's plot).
pub fn tiles_meta(req: &AreaRequest, params: serde_json::Value) -> Result<PlotMeta> {
    let meta = serde_json::json!({
        "name": req.name, "crs": req.crs, "sensor": req.sensor.name(), "params": params,
    });
    PlotMeta::from_json(&serde_json::to_vec(&meta)?)
}

/// Runs the area of `req` over `tiles` (LAS/LAZ in its CRS); calibration runs are found
/// relative to `base`.
pub fn run(
    req: &AreaRequest,
    base: &Path,
    tiles: &[PathBuf],
    runner: &mut Runner,
    max_points: u64,
) -> Result<AreaRun> {
    if tiles.is_empty() {
        return Err(Error::invalid(
            "an area needs at least one airborne or UAV tile",
        ));
    }
    let known: Vec<Known> = (req.plots.iter())
        .map(|r| known(r, base, &req.crs))
        .collect::<Result<_>>()?;
    let feet = footprints(&known);
    let meta = tiles_meta(req, tiles_params(req, &feet)?)?;
    let plan = RunPlan::resolve(&meta, None, None)?;
    let wood = crate::io::tables::bundled_wood_density()?;
    let lidar = super::process(tiles, &plan, &wood, runner, max_points)?;
    let (result, cells, crown_agb) =
        fit(req, known, &lidar.grid, &lidar.crowns, &plan.params.grid)?;
    Ok(AreaRun {
        result,
        cells,
        lidar,
        crown_agb,
    })
}

/// The area's model fitted on the plots' footprints in `grid` and applied to its cells (run
/// under `gp`), and the crowns carried to biomass through the plots' trees.
pub fn fit(
    req: &AreaRequest,
    known: Vec<Known>,
    grid: &Grid,
    crowns: &[Crown],
    gp: &GridParams,
) -> Result<(AreaResult, Vec<CellCarbon>, Vec<CrownAgb>)> {
    let mut calib = Vec::new();
    let mut left_out = Vec::new();
    for k in &known {
        let m = grid.footprints.iter().find(|f| f.name == k.name);
        match m.and_then(|f| f.metrics) {
            Some(metrics) => calib.push(Calibration {
                name: k.name.clone(),
                center: crate::pipeline::grid::center(&k.geometry),
                carbon_mg_ha: k.carbon,
                sd_mg_ha: k.sd,
                metrics,
            }),
            None => left_out.push(format!(
                "{}: fewer than {} lidar returns in its footprint (outside the tiles?)",
                k.name, gp.min_returns
            )),
        }
    }
    let boundary = req.boundary.as_deref();
    let (mut result, cells) = area::run(&grid.cells, gp.cell_m, boundary, &calib, &req.area)?;
    for l in &left_out {
        result.flags.push(format!("calibration plot left out: {l}"));
    }
    let trees: Vec<TreeRef> = known.into_iter().flat_map(|k| k.trees).collect();
    let mut crown_agb = Vec::new();
    if !crowns.is_empty() && !trees.is_empty() {
        let (c, agb) = area::crown_area(crowns, &trees, boundary, &req.area.link);
        result.crowns = Some(c);
        crown_agb = agb;
    }
    Ok((result, cells, crown_agb))
}
