//! The use cases, shared by the command line and the HTTP API: process a plot, register its
//! scans, compute the carbon of a tree table, validate trees against an inventory. `io` only
//! parses and writes; `pipeline` only computes; this layer puts them together.
mod plan;

use std::path::PathBuf;

use serde::Serialize;

pub use plan::{PlotContext, RunPlan};

use crate::cloud::Cloud;
use crate::error::Result;
use crate::io;
use crate::pipeline::biomass::{self, PlotCarbon, WoodDensity};
use crate::pipeline::register::{self, RegistrationReport};
use crate::pipeline::validate::{self, Obs, Validation};
use crate::pipeline::{self, Output, Runner, StageMetrics, TreeRow};

/// Metrics of the read stage.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ReadMetrics {
    pub scans: usize,
    pub points: usize,
}

impl StageMetrics for ReadMetrics {
    fn points_out(&self) -> usize {
        self.points
    }
}

/// Reads the scans and runs the pipeline: the one code path of `process`, the worker and the
/// benchmark. `max_points` (from the memory budget) bounds what the readers accept.
pub fn process(
    scans: &[PathBuf],
    plan: &RunPlan,
    wood: &WoodDensity,
    run: &mut Runner,
    max_points: u64,
) -> Result<Output> {
    let (cloud, _) = run.stage("read", 0.0, 0, || {
        for p in scans {
            crate::crs::check_scan(&plan.plot.crs, io::declared_epsg(p)?)
                .map_err(|e| crate::error::Error::invalid(format!("{}: {e}", p.display())))?;
        }
        let c = io::read_scans(scans, max_points, plan.params.segment.export_points)?;
        let m = ReadMetrics {
            scans: scans.len(),
            points: c.len(),
        };
        Ok((c, m))
    })?;
    let mut out = pipeline::run(cloud, plan, wood, run)?;
    out.inputs = scans
        .iter()
        .map(|p| io::input_file(p))
        .collect::<Result<_>>()?;
    Ok(out)
}

/// Registers the scans only: the merged cloud (scan id per point) and the QC report.
pub fn register(
    scans: &[PathBuf],
    plan: &RunPlan,
    max_points: u64,
) -> Result<(Cloud, RegistrationReport)> {
    let cloud = io::read_scans(scans, max_points, true)?;
    register::run(cloud, &plan.control, &plan.params)
}

/// Biomass and carbon of any tree table (a field inventory or another tool's output): the
/// table with carbon columns appended, and the plot totals.
pub fn carbon(table: &[u8], plan: &RunPlan, wood: &WoodDensity) -> Result<(Vec<u8>, PlotCarbon)> {
    let t = io::tables::tree_inputs(table, plan.plot.geometry.as_ref())?;
    let area = plan
        .plot
        .geometry
        .as_ref()
        .map_or(f64::NAN, |g| g.area_ha());
    let (trees, plot) = biomass::run(
        &t.inputs,
        area,
        plan.plot.forest_type,
        plan.plot.default_species.as_deref(),
        wood,
        &plan.params.biomass,
    );
    Ok((io::tables::carbon_csv(&t, &trees)?, plot))
}

/// Detected trees against a reference inventory (CSV), with the plot's matching parameters.
pub fn validate(
    trees: &[TreeRow],
    inventory_csv: &[u8],
    p: &crate::params::MatchParams,
) -> Result<Validation> {
    Ok(validate_with_reference(trees, inventory_csv, p)?.1)
}

/// [`validate`], also returning the inventory's trees as read (the report draws them).
pub fn validate_with_reference(
    trees: &[TreeRow],
    inventory_csv: &[u8],
    p: &crate::params::MatchParams,
) -> Result<(Vec<Obs>, Validation)> {
    let reference = io::tables::inventory(inventory_csv)?;
    let detected: Vec<Obs> = trees.iter().map(Obs::from).collect();
    let v = validate::compare(&detected, &reference, p);
    Ok((reference, v))
}
