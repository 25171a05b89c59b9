//! The use cases, shared by the command line and the HTTP API: process a plot, register its
//! scans, compute the carbon of a tree table, validate trees against an inventory. `io` only
//! parses and writes; `pipeline` only computes; this layer puts them together. `m3c2`: the
//! surface change between two epochs.

pub mod allometry;
pub mod area;
pub mod m3c2;

use std::path::PathBuf;

use serde::Serialize;

pub use crate::pipeline::plan::{PlotContext, RunPlan, plot_from_json};

use crate::cloud::Cloud;
use crate::error::Result;
use crate::io;
use crate::pipeline::biomass::{self, PlotCarbon, WoodDensity};
use crate::pipeline::inventory::{self, Obs, Validation};
use crate::pipeline::register::{self, RegistrationReport};
use crate::pipeline::survey;
use crate::pipeline::tiles::{self, Tile};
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
/// benchmark. `max_points` (from the memory budget) bounds what the readers accept: the whole
/// plot's points, or one tile's when the plot is read tile by tile ([`layout`]).
pub fn process(
    scans: &[PathBuf],
    plan: &RunPlan,
    wood: &WoodDensity,
    run: &mut Runner,
    max_points: u64,
) -> Result<Output> {
    check_crs(scans, plan)?;
    if let Some(layout) = layout(scans, plan)? {
        let mut parts = Vec::with_capacity(layout.tiles.len());
        for k in 0..layout.tiles.len() {
            let part = tile(scans, &layout, k, plan, run, max_points)?;
            parts.push(part.map(|part| (layout.tiles[k], part)));
        }
        return merged(&mut tiles::Held(parts), &layout, scans, plan, wood, run);
    }
    let ((cloud, aerial), _) = run.read(|| {
        let clouds = read_split(scans, plan, max_points)?;
        let m = ReadMetrics {
            scans: scans.len(),
            points: clouds.0.len() + clouds.1.as_ref().map_or(0, Cloud::len),
        };
        Ok((clouds, m))
    })?;
    let mut out = pipeline::fused(cloud, aerial, plan, wood, run)?;
    out.inputs = inputs(scans)?;
    Ok(out)
}

/// The ground-based scans in one cloud and the aerial ones (`plot.aerial_scans`) in another,
/// each in its own frame: a local-frame TLS and a UTM aerial cloud 470 km apart would share
/// f32 offsets good to 3 cm only.
fn read_split(
    scans: &[PathBuf],
    plan: &RunPlan,
    max_points: u64,
) -> Result<(Cloud, Option<Cloud>)> {
    let attrs = plan.params.segment.export_points;
    let air = &plan.plot.aerial_scans;
    let (mut ground, mut up) = (Vec::new(), Vec::new());
    for (i, p) in scans.iter().enumerate() {
        let i = io::scan_index(i)?;
        if air.contains(&i) {
            &mut up
        } else {
            &mut ground
        }
        .push((i, p.as_path()));
    }
    if ground.is_empty() {
        return Err(pipeline::all_aerial());
    }
    let cloud = io::read_indexed(&ground, max_points, attrs)?;
    let left = max_points.saturating_sub(cloud.len() as u64);
    let aerial = match up.is_empty() {
        true => None,
        false => Some(io::read_indexed(&up, left, false)?),
    };
    Ok((cloud, aerial))
}

/// The plot from its tiles' parts (in memory, or read one at a time from where the tiles
/// left them): merged, summarised, its input files recorded.
pub fn merged(
    parts: &mut dyn tiles::Parts,
    layout: &Layout,
    scans: &[PathBuf],
    plan: &RunPlan,
    wood: &WoodDensity,
    run: &mut Runner,
) -> Result<Output> {
    let part = tiles::merge_from(parts, layout.origin, &plan.params.tiles)?;
    run.stages.extend(parts.stages());
    let mut out = pipeline::finish(part, layout.points, layout.origin, None, plan, wood, run)?;
    out.inputs = inputs(scans)?;
    Ok(out)
}

/// The scans as a run records them: name, size and SHA-256.
fn inputs(scans: &[PathBuf]) -> Result<Vec<crate::pipeline::InputFile>> {
    scans.iter().map(|p| io::input_file(p)).collect()
}

fn check_crs(scans: &[PathBuf], plan: &RunPlan) -> Result<()> {
    for p in scans {
        crate::crs::check_scan(&plan.plot.crs, io::declared_epsg(p)?)
            .map_err(|e| crate::error::Error::invalid(format!("{}: {e}", p.display())))?;
    }
    Ok(())
}

/// A plot read tile by tile: the frame every tile shares, the tiles' cores in it, and the
/// points the scans declare.
pub struct Layout {
    /// World coordinates of the shared local frame's zero: the first scan's, as when the plot
    /// is read whole.
    pub origin: [f64; 3],
    pub tiles: Vec<Tile>,
    /// Points of every scan, as their headers declare.
    pub points: usize,
    /// The share of the plot's plan extent that the largest tile reads (core and buffer).
    pub largest_share: f64,
    /// The plot's survey blocks, from the same extent: every tile reads and measures them, so
    /// every tile is scaled to the same figures as the whole plot.
    pub blocks: Vec<survey::Block>,
    /// The plot's plan extent (local m, lower-left and upper-right).
    pub extent: ([f32; 2], [f32; 2]),
}

impl Layout {
    /// How many tiles the plot is cut into.
    pub fn len(&self) -> usize {
        self.tiles.len()
    }

    /// Whether there are no tiles (never, for a layout [`layout`] gives).
    pub fn is_empty(&self) -> bool {
        self.tiles.is_empty()
    }
}

/// The plot's tiles from the scans' headers, when it is read tile by tile: tiling is on, the
/// plot is larger than one tile, its scans are LAS/LAZ and need no registration (which sees
/// every scan whole; such plots are tiled after registration, in memory).
pub fn layout(scans: &[PathBuf], plan: &RunPlan) -> Result<Option<Layout>> {
    if plan.params.tiles.size_m <= 0.0 {
        return Ok(None);
    }
    let mut infos = Vec::with_capacity(scans.len());
    for s in scans {
        if io::CloudFormat::of(s)? != io::CloudFormat::Las {
            // Other formats are read whole anyway; they are tiled in memory.
            return Ok(None);
        }
        infos.push(io::inspect(s, u64::MAX)?.1);
    }
    Ok(layout_of(&infos, plan))
}

/// [`layout`] from the scans' header facts (as read, or as their upload recorded them).
pub fn layout_of(infos: &[io::lasio::ScanInfo], plan: &RunPlan) -> Option<Layout> {
    let p = &plan.params.tiles;
    if !plan.plot.aerial_scans.is_empty() {
        // The fusion reads the aerial scans whole after the merge: such a plot is read whole
        // (and tiled in memory by `pipeline::run`, the aerial points set aside first).
        return None;
    }
    let las = infos
        .iter()
        .all(|i| i.format == io::CloudFormat::Las.name());
    if p.size_m <= 0.0 || plan.registers(infos.len()) || infos.is_empty() || !las {
        return None;
    }
    let origin = infos[0].bounds_min.map(f64::floor);
    let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
    for i in infos {
        for a in 0..2 {
            lo[a] = lo[a].min((i.bounds_min[a] - origin[a]) as f32);
            hi[a] = hi[a].max((i.bounds_max[a] - origin[a]) as f32);
        }
    }
    let tiles = tiles::grid(lo, hi, p);
    if tiles.is_empty() {
        return None;
    }
    let area = ((hi[0] - lo[0]) * (hi[1] - lo[1])).max(1.0) as f64;
    let b = p.buffer_m as f32;
    let largest = tiles
        .iter()
        .map(|t| {
            let w = t.window(origin, b);
            let span = |a: usize| (w.hi[a].min(hi[a]) - w.lo[a].max(lo[a])).max(0.0);
            (span(0) * span(1)) as f64
        })
        .fold(0.0, f64::max);
    let points = infos.iter().map(|i| i.point_count as usize).sum();
    Some(Layout {
        origin,
        tiles,
        points,
        largest_share: (largest / area).min(1.0),
        blocks: survey::blocks(lo, hi, points, &plan.params.survey),
        extent: (lo, hi),
    })
}

/// Reads tile `k` of `layout` and runs the chain on it; `None` when its core holds none of
/// the plot's points (an irregular outline).
pub fn tile(
    scans: &[PathBuf],
    layout: &Layout,
    k: usize,
    plan: &RunPlan,
    run: &mut Runner,
    max_points: u64,
) -> Result<Option<tiles::Part>> {
    let tile = layout.tiles[k];
    let span = tracing::info_span!("tile", tile = k, of = layout.tiles.len());
    let _in = span.enter();
    let p = &plan.params;
    let mut buffer = p.tiles.buffer_m;
    loop {
        let Some(part) = tile_with(scans, layout, &tile, buffer, plan, run, max_points)? else {
            return Ok(None);
        };
        match p
            .tiles
            .wider(&part, &tile, layout.origin, buffer, layout.extent)
        {
            Some(b) => buffer = b,
            None => return Ok(Some(part)),
        }
    }
}

/// [`tile`] read with a `buffer` (m).
fn tile_with(
    scans: &[PathBuf],
    layout: &Layout,
    tile: &Tile,
    buffer: f64,
    plan: &RunPlan,
    run: &mut Runner,
    max_points: u64,
) -> Result<Option<tiles::Part>> {
    let p = &plan.params;
    let window = tile.window(layout.origin, buffer as f32);
    // One pass over the files reads the tile and the plot's survey blocks.
    let mut windows = vec![window];
    windows.extend(layout.blocks.iter().map(|b| b.window(layout.origin)));
    let (cloud, _) = run.read(|| {
        let c = io::read_window(scans, max_points, p.segment.export_points, &windows)?;
        let m = ReadMetrics {
            scans: scans.len(),
            points: c.len(),
        };
        Ok((c, m))
    })?;
    if !cloud.xyz.iter().any(|q| tile.holds(q[0], q[1])) {
        return Ok(None);
    }
    let survey = survey::measure::measure(&cloud, &layout.blocks, p);
    let inside: Vec<bool> = cloud.xyz.iter().map(|q| window.holds(*q)).collect();
    let cloud = if inside.iter().all(|k| *k) {
        cloud
    } else {
        cloud.select(&inside)
    };
    let stations = pipeline::stations(plan, cloud.origin, pipeline::sight::StationSource::Given);
    pipeline::analyse(cloud, plan, &survey, &stations, Some(tile), run).map(Some)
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
    let v = inventory::compare(&detected, &reference, p);
    Ok((reference, v))
}

/// One campaign of a change: a `process` output directory and, when the crew measured them,
/// its monuments (CSV `id,x,y,z` in that campaign's frame).
pub struct CampaignDir<'a> {
    /// The run directory.
    pub dir: &'a std::path::Path,
    /// The monument file.
    pub monuments: Option<&'a std::path::Path>,
}

/// The change between two campaigns of a plot, each a `process` output: read both (their
/// stable clouds too, at most `max_points` each, when ICP or the terrain's M3C2 is on), then
/// `change::run`.
/// The same directory twice is one campaign only, an error saying so.
pub fn change(
    from: CampaignDir,
    to: CampaignDir,
    years: Option<f64>,
    p: &crate::change::ChangeParams,
    max_points: u64,
) -> Result<crate::change::Change> {
    let same = match (from.dir.canonicalize(), to.dir.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if same {
        return Err(crate::error::Error::invalid(format!(
            "one campaign only: {} was given as both campaigns",
            from.dir.display()
        )));
    }
    let clouds = (p.icp.enabled || p.terrain).then_some(max_points);
    let a = io::campaign::read_epoch(from.dir, from.monuments, clouds)?;
    let b = io::campaign::read_epoch(to.dir, to.monuments, clouds)?;
    crate::change::run(&a, &b, years, p)
}
