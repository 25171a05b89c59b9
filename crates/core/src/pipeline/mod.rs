//! The pure processing chain: cloud + run plan → trees, stem curves, rasters, plot summary and
//! per-stage metrics. No files, no database: callers do the I/O. Each stage is a function of
//! its input and its own parameters returning its output and typed metrics; [`Runner`] times
//! and records them, and [`report`] turns their outputs into what a run reports.
pub mod biomass;
pub mod clean;
pub mod crowns;
pub mod dbh;
pub mod flag;
pub mod fusion;
pub mod grid;
pub mod ground;
pub mod height;
pub mod height_model;
pub mod inventory;
pub mod leafwood;
pub mod noise;
pub mod output;
pub mod plan;
pub mod qsm;
pub mod register;
pub mod runner;
pub mod segment;
pub mod sight;
pub mod stable;
pub mod stage;
pub mod stems;
pub mod survey;
pub mod tiles;
pub mod tree_models;

pub use output::{
    Classified, CrossSection, CurveRow, Flag, InputFile, Output, PlotStatus, PlotSummary, TreeQsm,
    TreeRow,
};
pub use runner::{Hooks, Observer, Runner, StageReport};
pub use stage::{Merge, Scope, Spec, Stage, StageMetrics};

use crate::cloud::Cloud;
use crate::error::{Error, Result};
use crate::params::provenance::Provenance;
use crate::plot::Sensor;
use biomass::{BiomassInput, BiomassStage, PlotCarbon, TreeInput, WdLevel, WoodDensity};
use clean::CleanStage;
use dbh::DbhStage;
use ground::GroundStage;
use height::HeightStage;
use plan::RunPlan;
use register::RegisterStage;
use stems::StemsStage;
use tree_models::{QsmStage, SegmentStage};

/// The chain, in the order stages run. Progress: a stage starts at the sum of the shares of
/// those before it.
pub const CHAIN: [Spec; 13] = [
    stage::READ,
    register::RegisterStage::SPEC,
    clean::CleanStage::SPEC,
    ground::GroundStage::SPEC,
    crowns::CrownsStage::SPEC,
    grid::GridStage::SPEC,
    stems::StemsStage::SPEC,
    dbh::DbhStage::SPEC,
    tree_models::SegmentStage::SPEC,
    height::HeightStage::SPEC,
    tree_models::QsmStage::SPEC,
    height_model::fit::HeightModelStage::SPEC,
    biomass::BiomassStage::SPEC,
];

/// Where `name` sits in [`CHAIN`]: its position and the share of the job done when it starts.
pub fn position(name: &str) -> Option<(usize, f64)> {
    let k = CHAIN.iter().position(|s| s.name == name)?;
    Some((k, CHAIN[..k].iter().map(|s| s.share).sum()))
}

/// Runs every stage after reading; consumes the cloud so its memory is freed once subsampled.
/// The scans in `plot.aerial_scans` are taken out of it for the fusion.
pub fn run(cloud: Cloud, plan: &RunPlan, wood: &WoodDensity, run: &mut Runner) -> Result<Output> {
    let (cloud, aerial) = split_aerial(cloud, &plan.plot.aerial_scans)?;
    fused(cloud, aerial, plan, wood, run)
}

/// [`run`] of the ground-based scans' cloud with the aerial scans' in its own (frame).
pub fn fused(
    mut cloud: Cloud,
    aerial: Option<Cloud>,
    plan: &RunPlan,
    wood: &WoodDensity,
    run: &mut Runner,
) -> Result<Output> {
    let p = &plan.params;
    if !p.segment.export_points {
        // Only exported clouds show intensity, time and colour; the stages never read them
        // (`app::process` does not read them then; a caller's cloud may carry them).
        cloud.attrs = crate::cloud::Attrs::default();
    }
    let n_in = cloud.len() + aerial.as_ref().map_or(0, Cloud::len);
    run.enter(Scope::Plot);
    let scans = cloud.scan.iter().any(|s| Some(s) != cloud.scan.first());
    let (cloud, registration) = if plan.registers(if scans { 2 } else { 1 }) {
        let (c, r) = run.run::<RegisterStage>((cloud, &plan.control), p, n_in)?;
        (c, Some(r))
    } else {
        (cloud, None)
    };
    let registered = registration
        .as_ref()
        .and_then(|r| with_origins(plan, r, &cloud));
    let plan = registered.as_ref().unwrap_or(plan);
    let (cloud, moved, coreg) = coregistered(cloud, aerial.as_ref(), plan);
    let plan = moved.as_ref().unwrap_or(plan);
    let tiles = tiles::plan(&cloud, &p.tiles);
    let origin = cloud.origin;
    let source = if registered.is_some() {
        sight::StationSource::Registration
    } else {
        sight::StationSource::Given
    };
    let stations = stations(plan, origin, source);
    let survey = tracing::info_span!("survey").in_scope(|| survey::measure::of_cloud(&cloud, p));
    let mut part = if tiles.is_empty() {
        analyse(cloud, plan, &survey, &stations, None, run)?
    } else {
        let mut parts = Vec::with_capacity(tiles.len());
        let extent = cloud.bounds().map_or(([0.0; 2], [0.0; 2]), |(lo, hi)| {
            ([lo[0], lo[1]], [hi[0], hi[1]])
        });
        for (k, tile) in tiles.iter().enumerate() {
            let span = tracing::info_span!("tile", tile = k, of = tiles.len());
            let _in = span.enter();
            let mut buffer = p.tiles.buffer_m;
            let part = loop {
                let piece = tiles::cut(&cloud, tile, buffer);
                if !piece.xyz.iter().any(|q| tile.holds(q[0], q[1])) {
                    // Nothing of the plot in this core (an irregular outline): no tile to run.
                    break None;
                }
                let part = analyse(piece, plan, &survey, &stations, Some(tile), run)?;
                match p.tiles.wider(&part, tile, origin, buffer, extent) {
                    Some(b) => buffer = b,
                    None => break Some(part),
                }
            };
            parts.extend(part.map(|part| (*tile, part)));
        }
        drop(cloud);
        tiles::merge(parts, origin, &p.tiles)
    };
    if let Some(a) = &aerial {
        let span = tracing::info_span!("fusion", points = a.len());
        let r = match coreg {
            Some(c) if !c.pass => fusion::FusionReport {
                points: a.len(),
                reason: c.reason.as_ref().map(|w| format!("co-registration: {w}")),
                coregistration: Some(c),
                ..Default::default()
            },
            c => fusion::FusionReport {
                coregistration: c,
                ..span.in_scope(|| fusion::tops(&mut part.trees, a, &part.dtm, origin, &p.fusion))
            },
        };
        tracing::info!(
            linked = r.linked,
            from_aerial = r.heights_from_aerial,
            pass = r.pass,
            "fusion done"
        );
        part.fusion = Some(r);
    }
    finish(part, n_in, origin, registration, plan, wood, run)
}

/// The plan with the registered scans' origins as its scanner positions (where the scanner
/// of each scan stood) when it lists none; `None` when it lists some, when no scan moved (all
/// uploaded in one frame), or no origin lies within the cloud (scans given in a project
/// frame, whose origin is no scanner).
fn with_origins(
    plan: &RunPlan,
    r: &register::RegistrationReport,
    cloud: &Cloud,
) -> Option<RunPlan> {
    // The height stage places each unmoved scan from its stems instead. Moved: by more than
    // 5 cm or 0.573° (cos θ < 1 − 5·10⁻⁵).
    let moved = |s: &register::ScanReport| {
        let [x, y, z] = s.translation_m;
        x.hypot(y).hypot(z) > 0.05 || s.rotation_deg > 0.573
    };
    if !r.scans.iter().any(moved) {
        return None;
    }
    let (lo, hi) = cloud.bounds()?;
    let o = cloud.origin;
    let within = |v: f64, a: f32, b: f32| v >= a as f64 - 10.0 && v <= b as f64 + 10.0;
    let xy: Vec<[f64; 2]> = r
        .scans
        .iter()
        .map(|s| [s.matrix[0][3], s.matrix[1][3]])
        .filter(|q| within(q[0], lo[0], hi[0]) && within(q[1], lo[1], hi[1]))
        .map(|q| [q[0] + o[0], q[1] + o[1]])
        .collect();
    if !plan.plot.scanner_positions.is_empty() || xy.is_empty() {
        return None;
    }
    let mut plan = plan.clone();
    plan.plot.scanner_positions = xy;
    Some(plan)
}

/// The plan's scanner positions local to `origin`, from `source` (none: the height stage
/// places each static scan's station from its stems, else tries them all; a walk's it tries
/// all; seen from above a top is not tested).
pub(crate) fn stations(
    plan: &RunPlan,
    origin: [f64; 3],
    source: sight::StationSource,
) -> sight::Stations {
    let xy: Vec<[f64; 2]> = plan
        .plot
        .scanner_positions
        .iter()
        .map(|q| [q[0] - origin[0], q[1] - origin[1]])
        .collect();
    let source = if !xy.is_empty() {
        source
    } else {
        match plan.plot.sensor {
            Sensor::Uls | Sensor::Als => sight::StationSource::Unknown,
            // A walk has no station to place from its stems.
            Sensor::Hmls => sight::StationSource::Anywhere,
            Sensor::Tls => sight::StationSource::StemArcs,
        }
    };
    sight::Stations { xy, source }
}

/// The ground-based cloud in the aerial cloud's frame when the co-registration moved it, with
/// the plan moved alike, and the co-registration's report (`None` without an aerial cloud or
/// with `fusion.coregister.enabled = false`).
fn coregistered(
    cloud: Cloud,
    aerial: Option<&Cloud>,
    plan: &RunPlan,
) -> (Cloud, Option<RunPlan>, Option<fusion::CoregReport>) {
    let p = &plan.params.fusion;
    let Some(a) = aerial.filter(|_| p.coregister.enabled) else {
        return (cloud, None, None);
    };
    let span = tracing::info_span!("coregister", aerial = a.len());
    let (m, r) = span.in_scope(|| fusion::coregister(&cloud, a, &p.coregister, p));
    tracing::info!(pass = r.pass, correlation = ?r.correlation, reason = ?r.reason, "co-registration done");
    match m {
        Some(m) => (m.moved(&cloud), Some(plan.moved(&m)), Some(r)),
        None => (cloud, None, Some(r)),
    }
}

/// The points of the aerial scans taken out of `cloud`: the chain runs on the ground-based
/// ones, the fusion reads these. A plot of aerial scans only is an error saying so.
fn split_aerial(cloud: Cloud, aerial: &[u16]) -> Result<(Cloud, Option<Cloud>)> {
    if aerial.is_empty() {
        return Ok((cloud, None));
    }
    let up: Vec<bool> = cloud.scan.iter().map(|s| aerial.contains(s)).collect();
    let ground: Vec<bool> = up.iter().map(|a| !a).collect();
    let (tls, air) = (cloud.select(&ground), cloud.select(&up));
    if tls.is_empty() {
        return Err(all_aerial());
    }
    Ok((tls, (!air.is_empty()).then_some(air)))
}

/// The error of a plot whose every scan is aerial.
pub(crate) fn all_aerial() -> Error {
    Error::invalid(
        "every scan is aerial (plot.aerial_scans): the chain needs a ground-based scan; for an airborne plot leave aerial_scans empty",
    )
}

/// The plot from its analysed part (the whole cloud, or the merged tiles): area, carbon with
/// its Monte Carlo, stand figures, status and the summary.
pub(crate) fn finish(
    part: tiles::Part,
    n_in: usize,
    origin: [f64; 3],
    registration: Option<register::RegistrationReport>,
    plan: &RunPlan,
    wood: &WoodDensity,
    run: &mut Runner,
) -> Result<Output> {
    let p = &plan.params;
    let mut part = part;
    let hull_m2 = crate::geometry::hull::hull_area(&mut part.hull);
    let band = part.band_points as f64 / hull_m2.max(1.0) / 2.0;
    let (area_ha, area_source) = output::plot_area(&plan.plot, p.biomass.area_from_hull, hull_m2);
    let (plot_carbon, height_model) = carbon(&mut part.trees, area_ha, plan, wood, run)?;
    let (basal_area_m2_ha, stems_ha, trees_inside) = output::stand(&part.trees, area_ha);
    let (status, reason) = output::status(&part.qc, &part.trees, band);
    if let Some(r) = &reason {
        tracing::warn!(
            status = status.as_str(),
            reason = r.as_str(),
            "plot not measurable"
        );
    }
    let summary = PlotSummary {
        plot: plan.plot.name.clone(),
        crs: plan.plot.crs.clone(),
        trees: part.trees.len(),
        trees_inside,
        trees_failed: part.crashed,
        crowns: part.crowns.len(),
        geometry: plan.plot.geometry.clone(),
        area_ha,
        area_source,
        basal_area_m2_ha,
        stems_ha,
        status,
        reason,
        dtm: part.qc.clone(),
        carbon: (status == PlotStatus::Ok).then_some(plot_carbon),
        registration,
        height_model,
        fusion: part.fusion.take(),
        survey: std::mem::take(&mut part.survey),
        campaign: plan.plot.campaign.clone(),
        input_points: n_in,
        origin,
        stages: std::mem::take(&mut run.stages),
        provenance: Provenance::new(p),
    };
    run.done();
    let boundary = plan.plot.geometry.as_ref().map(|g| g.outline());
    Ok(assemble(part, summary, boundary.unwrap_or_default()))
}

/// The height–diameter model and the biomass stage on the merged trees: each tree's height
/// source and carbon set, the plot's carbon and model returned.
fn carbon(
    trees: &mut [TreeRow],
    area_ha: Option<f64>,
    plan: &RunPlan,
    wood: &WoodDensity,
    run: &mut Runner,
) -> Result<(PlotCarbon, Option<height_model::HdModel>)> {
    run.enter(Scope::Merged);
    let n = trees.len();
    let (model, _) =
        run.run::<height_model::fit::HeightModelStage>(trees, &plan.params.height_model, n)?;
    let inputs: Vec<TreeInput> = trees.iter().map(TreeInput::from).collect();
    let input = BiomassInput {
        trees: &inputs,
        area_ha: area_ha.unwrap_or(f64::NAN),
        forest: plan.plot.forest_type,
        default_species: plan.plot.default_species.as_deref(),
        wood,
    };
    let ((carbon, plot_carbon), _) = run.run::<BiomassStage>(input, &plan.params.biomass, n)?;
    for (t, c) in trees.iter_mut().zip(carbon) {
        if c.wd_level == WdLevel::Default.as_str() {
            t.flags.push(Flag::WdDefault);
        }
        t.carbon = c;
    }
    Ok((plot_carbon, model))
}

/// The run's output: the merged part's tables, rasters and points with the summary.
fn assemble(part: tiles::Part, summary: PlotSummary, boundary: Vec<[f64; 2]>) -> Output {
    let tiles::Part {
        trees,
        curves,
        qsm,
        sections,
        tree_points,
        classified,
        dtm,
        dsm,
        chm,
        noise,
        stable,
        crowns,
        crown_points,
        grid,
        ..
    } = part;
    Output {
        sections,
        boundary,
        inputs: Vec::new(),
        classified,
        trees,
        qsm,
        tree_points,
        curves,
        summary,
        dtm,
        dsm,
        chm,
        noise,
        stable,
        crowns,
        crown_points,
        grid,
    }
}

/// The chain from cleaning to the tree rows on one cloud: the whole plot, or one tile (its
/// `core`), each scaled to the plot's `survey`.
pub(crate) fn analyse(
    cloud: Cloud,
    plan: &RunPlan,
    survey: &survey::Survey,
    stations: &sight::Stations,
    core: Option<&tiles::Tile>,
    run: &mut Runner,
) -> Result<tiles::Part> {
    let p = &plan.params;
    let n_in = cloud.len();
    run.enter(Scope::Tile);
    let (cleaned, _) = run.run::<CleanStage>(cloud, (&p.clean, &p.noise, survey), n_in)?;
    let clean::Cleaned {
        cloud,
        strict,
        index,
        noise,
    } = cleaned;
    let index = index.ok_or_else(|| Error::stage("clean", "no points left"))?;
    let (mut g, gm) = run.run::<GroundStage>(&cloud, (&p.ground, survey), cloud.len())?;
    let band_points = g.hag.iter().filter(|h| (1.0..3.0).contains(*h)).count();
    let crowns = if p.crowns.runs(plan.plot.sensor) {
        let input = (&cloud, &g.hag[..]);
        run.run::<crowns::CrownsStage>(input, (&p.crowns, survey), cloud.len())?
            .0
    } else {
        crowns::Crowns::default()
    };
    let grid = if p.grid.runs(plan.plot.sensor) {
        let input = (&cloud, &g.hag[..]);
        run.run::<grid::GridStage>(input, &p.grid, cloud.len())?.0
    } else {
        grid::Grid::default()
    };
    let input = (&cloud, &g.hag[..], &index, &strict);
    let (cands, sm) = run.run::<StemsStage>(input, (&p.stems, survey), cloud.len())?;
    let input = (&cands[..], &cloud, &g, &index, sm.spacing_m);
    let (mut stems, dm) = run.run::<DbhStage>(input, (&p.dbh, &p.stems), cands.len())?;
    drop(cands);
    let input = (&cloud, &g.hag[..], &stems[..]);
    let (members, _) = run.run::<SegmentStage>(input, p, cloud.len())?;
    let input = height::HeightInput {
        cloud: &cloud,
        stems: &stems,
        members: &members,
        hag: &g.hag,
        dtm: &g.dtm,
        chm: &g.chm,
        stations,
    };
    let (heights, _) = run.run::<HeightStage>(input, &p.height, stems.len())?;
    let input = (
        &cloud,
        &stems[..],
        &members[..],
        &heights[..],
        sm.spacing_m as f64,
    );
    let (mut models, _) = run.run::<QsmStage>(input, p, cloud.len())?;
    let classified = p.segment.export_points.then(|| {
        let ground = p.ground.class_threshold_m as f32;
        output::classified(&cloud, &g.hag, &members, &models.wood, ground)
    });
    let tree_points = if p.segment.export_points {
        tree_points(&cloud, &members, &mut models.wood)
    } else {
        Vec::new()
    };
    let reach = members.iter().map(|ids| plan_box(&cloud, ids)).collect();
    let stable = stable::surfaces(&cloud, &g.hag, &members, &p.stable)?;
    drop(members);
    let (trees, curves, qsm) =
        output::tree_rows(&cloud, &stems, &heights, models.trees, &plan.plot);
    let sections = output::cross_sections(&mut stems);
    let (qc, hull) = kept_by_core(&cloud, &mut g, gm, &p.ground.qc, core);
    Ok(tiles::Part {
        trees,
        curves,
        qsm,
        sections,
        tree_points,
        classified,
        dtm: g.dtm,
        dsm: g.dsm,
        chm: g.chm,
        noise,
        stable,
        fusion: None,
        crowns: crowns.crowns,
        crown_points: crowns.points,
        grid,
        qc,
        hull,
        band_points,
        crashed: dm.crashed,
        survey: survey.clone(),
        reach,
    })
}

/// The terrain QC and the ground hull a part reports: a tile's measured on its core and kept
/// by it, as its points and cells are (near the window's side the tile's terrain is not the
/// plot's, and must neither fail its QC nor stretch the plot's hull); a whole plot's as the
/// ground stage gave them.
fn kept_by_core(
    cloud: &Cloud,
    g: &mut ground::Ground,
    gm: ground::GroundMetrics,
    p: &ground::DtmQcParams,
    core: Option<&tiles::Tile>,
) -> (ground::DtmQc, Vec<(f64, f64)>) {
    let Some(t) = core else {
        return (gm.qc, std::mem::take(&mut g.ground_hull));
    };
    let keep: Vec<bool> = cloud.xyz.iter().map(|q| t.holds(q[0], q[1])).collect();
    let qc = ground::qc_within(cloud, g, &gm, p, &keep);
    let inside: Vec<bool> = (keep.iter().zip(&g.is_ground))
        .map(|(k, g)| *k && *g)
        .collect();
    (qc, ground::ground_hull(cloud, &inside))
}

/// Each tree's points (`members`), classed high vegetation (ASPRS 5) whatever the input
/// said, with its wood mask (taken from `wood`).
fn tree_points(
    cloud: &Cloud,
    members: &[Vec<u32>],
    wood: &mut [Vec<bool>],
) -> Vec<output::TreePoints> {
    members
        .iter()
        .enumerate()
        .map(|(k, ids)| {
            let mut c = cloud.subset(ids);
            c.class.fill(crate::cloud::class::HIGH_VEGETATION);
            output::TreePoints {
                tree_id: k as u32 + 1,
                cloud: c,
                wood: wood.get_mut(k).map(std::mem::take).unwrap_or_default(),
            }
        })
        .collect()
}

/// The plan box of the points `ids` of `cloud` (min x, min y, max x, max y).
fn plan_box(cloud: &Cloud, ids: &[u32]) -> [f32; 4] {
    ids.iter().fold(
        [
            f32::INFINITY,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NEG_INFINITY,
        ],
        |b, &i| {
            let q = cloud.xyz[i as usize];
            [
                b[0].min(q[0]),
                b[1].min(q[1]),
                b[2].max(q[0]),
                b[3].max(q[1]),
            ]
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use stage::{Merge, Scope, Spec};

    #[test]
    fn the_chain_is_named_once_each_and_its_shares_fill_one_job() {
        let mut names: Vec<&str> = CHAIN.iter().map(|s| s.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), CHAIN.len());
        let total: f64 = CHAIN.iter().map(|s| s.share).sum();
        assert!((total - 1.0).abs() < 1e-9, "{total}");
        assert!(CHAIN.iter().all(|s| s.share > 0.0));
    }

    #[test]
    fn phases_run_in_order_plot_then_tiles_then_merged() {
        let rank = |s: &Spec| match s.scope {
            Scope::Input | Scope::Plot => 0,
            Scope::Tile => 1,
            Scope::Merged => 2,
        };
        // Read runs per tile too (a tile reads its window), so it is ranked with the tiles.
        let ranks: Vec<i32> = CHAIN[1..].iter().map(rank).collect();
        assert!(ranks.windows(2).all(|w| w[0] <= w[1]), "{ranks:?}");
        for s in &CHAIN[1..] {
            let tiled = s.scope == Scope::Tile;
            assert_eq!(tiled, !matches!(s.merge, Merge::Whole), "{}", s.name);
        }
    }

    #[test]
    fn progress_starts_where_the_stages_before_end() {
        assert_eq!(position("read"), Some((0, 0.0)));
        let (k, at) = position("ground").expect("ground");
        assert_eq!(k, 3);
        assert!((at - 0.25).abs() < 1e-9, "{at}");
        assert!(position("no such stage").is_none());
    }
}
