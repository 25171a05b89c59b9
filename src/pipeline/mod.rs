//! The pure processing chain: cloud + plot + params → trees, stem curves, rasters, plot
//! summary and per-stage metrics. No files, no database: callers do the I/O.
pub mod biomass;
pub mod clean;
pub mod dbh;
pub mod ground;
pub mod height;
pub mod leafwood;
pub mod qsm;
pub mod register;
pub mod segment;
pub mod stems;
pub mod validate;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::cloud::Cloud;
use crate::error::{Error, Result};
use crate::params::{Params, Provenance};
use crate::plot::{PlotKind, PlotMeta};
use biomass::{PlotCarbon, TreeCarbon, TreeInput, WoodDensity};
use crate::geometry::raster::Raster;

/// Progress and cancellation, shared with the job runner.
pub struct Hooks<'a> {
    pub progress: &'a (dyn Fn(&str, f64) + Sync),
    pub cancel: &'a AtomicBool,
}

impl Hooks<'_> {
    fn check(&self) -> Result<()> {
        if self.cancel.load(Ordering::Relaxed) { Err(Error::Cancelled) } else { Ok(()) }
    }
}

/// One tree as reported (world coordinates, units of the brief).
#[derive(Clone, Debug, Default, Serialize, Deserialize, ToSchema)]
pub struct TreeRow {
    pub tree_id: u32,
    pub x: f64,
    pub y: f64,
    pub z_ground: f64,
    pub dbh_cm: Option<f64>,
    pub height_m: Option<f64>,
    pub fit_rmse_cm: Option<f64>,
    pub arc_deg: Option<f64>,
    pub n_points: usize,
    pub lean_deg: Option<f64>,
    /// `|`-separated quality flags (empty when clean).
    pub flags: String,
    pub inside_plot: bool,
    /// Whole-tree wood volume from the QSM (m³).
    pub volume_m3: Option<f64>,
    /// Stem volume (m³): the QSM's stem cylinders, else the stem curve.
    pub stem_volume_m3: Option<f64>,
    /// Branch volume from the QSM (m³).
    pub branch_volume_m3: Option<f64>,
    /// Cylinders in the tree's QSM (0 without one).
    pub qsm_cylinders: usize,
    /// DBH of the QSM's stem cylinder at 1.3 m (cm).
    pub qsm_dbh_cm: Option<f64>,
    /// Stem and branch length of the QSM (m).
    pub qsm_stem_length_m: Option<f64>,
    pub qsm_branch_length_m: Option<f64>,
    /// QSM branches per order, first order first, `|`-separated.
    pub qsm_branches_by_order: String,
    #[serde(flatten)]
    pub carbon: TreeCarbon,
}

#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct CurveRow {
    pub tree_id: u32,
    pub height_m: f64,
    pub diameter_cm: f64,
    pub fit_rmse_cm: f64,
    pub arc_deg: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct StageReport {
    pub name: String,
    pub seconds: f64,
    pub points_in: usize,
    pub points_out: usize,
    #[schema(value_type = Object)]
    pub metrics: serde_json::Value,
}

#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct PlotSummary {
    pub plot: String,
    /// The plot's CRS (`local` or `EPSG:n`), which the world coordinates are in.
    #[serde(default)]
    pub crs: String,
    pub trees: usize,
    pub trees_inside: usize,
    /// Candidates that crashed or failed fitting and were dropped (the rest went on).
    pub trees_failed: usize,
    pub area_ha: Option<f64>,
    /// `geometry`, `cloud_hull` or `none`.
    pub area_source: String,
    pub basal_area_m2_ha: Option<f64>,
    pub stems_ha: Option<f64>,
    pub carbon: PlotCarbon,
    /// QC of the scan registration, when the plot asked for one.
    pub registration: Option<register::RegistrationReport>,
    pub input_points: usize,
    pub origin: [f64; 3],
    pub stages: Vec<StageReport>,
    pub provenance: Provenance,
}

/// The cylinders of one tree, world coordinates.
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct TreeQsm {
    pub tree_id: u32,
    pub cylinders: Vec<qsm::Cylinder>,
}

pub struct Output {
    pub trees: Vec<TreeRow>,
    pub qsm: Vec<TreeQsm>,
    /// Each tree's points (tree id, cloud) when `qsm.export_points` asks for them.
    pub tree_points: Vec<(u32, Cloud)>,
    pub curves: Vec<CurveRow>,
    pub summary: PlotSummary,
    pub dtm: Raster,
    pub dsm: Raster,
    pub chm: Raster,
}

struct Timer {
    stages: Vec<StageReport>,
    t: Instant,
}

impl Timer {
    fn done(&mut self, name: &str, points_in: usize, points_out: usize, metrics: impl Serialize) {
        let seconds = self.t.elapsed().as_secs_f64();
        let metrics = serde_json::to_value(metrics).unwrap_or(serde_json::Value::Null);
        tracing::info!(stage = name, seconds, points_in, points_out, "stage done");
        self.stages.push(StageReport { name: name.into(), seconds, points_in, points_out, metrics });
        self.t = Instant::now();
    }
}

/// Runs every stage; consumes the cloud so its memory is freed once subsampled.
pub fn run(cloud: Cloud, meta: &PlotMeta, params: &Params, wood: &WoodDensity, hooks: &Hooks) -> Result<Output> {
    let single;
    let params = if meta.kind == PlotKind::SingleTree && params.stems.split_forks {
        single = Params { stems: crate::params::StemParams { split_forks: false, ..params.stems.clone() }, ..params.clone() };
        &single
    } else {
        params
    };
    let mut timer = Timer { stages: Vec::new(), t: Instant::now() };
    let n_in = cloud.len();
    let mut registration = None;
    let cloud = if meta.registration.is_noop() {
        cloud
    } else {
        (hooks.progress)("register", 0.02);
        let (c, r) = tracing::info_span!("register").in_scope(|| register::run(cloud, &meta.registration, &params.register))?;
        timer.done("register", n_in, c.len(), &r);
        registration = Some(r);
        hooks.check()?;
        c
    };
    (hooks.progress)("clean", 0.05);
    let cleaned = tracing::info_span!("clean").in_scope(|| clean::run(cloud, &params.clean))?;
    timer.done("clean", n_in, cleaned.cloud.len(), &cleaned.metrics);
    let clean::Cleaned { cloud: clean, strict, index, .. } = cleaned;
    release_free_memory();
    let index = index.ok_or_else(|| Error::stage("clean", "no points left"))?;
    hooks.check()?;

    (hooks.progress)("ground", 0.25);
    let g = tracing::info_span!("ground").in_scope(|| ground::run(&clean, &params.ground, meta.kind))?;
    timer.done("ground", clean.len(), g.metrics.ground_points, &g.metrics);
    release_free_memory();
    hooks.check()?;

    (hooks.progress)("stems", 0.45);
    let (cands, sm) = tracing::info_span!("stems").in_scope(|| stems::detect(&clean, &g.hag, &index, &strict, &params.stems));
    timer.done("stems", clean.len(), cands.len(), &sm);
    hooks.check()?;

    (hooks.progress)("dbh", 0.6);
    let inlier_m = params.dbh.inlier_m.max(0.3 * sm.spacing_m as f64);
    let ctx = dbh::Context { cloud: &clean, hag: &g.hag, index: &index, dtm: &g.dtm, dbh: &params.dbh, stems: &params.stems, inlier_m };
    let fitted: Vec<std::result::Result<Option<dbh::Stem>, ()>> = cands
        .par_iter()
        .map(|c| std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| dbh::fit(c, &ctx))).map_err(|_| ()))
        .collect();
    let crashed = fitted.iter().filter(|f| f.is_err()).count();
    let unfit = fitted.iter().filter(|f| matches!(f, Ok(None))).count();
    let stems = dedupe(fitted.into_iter().filter_map(|f| f.ok().flatten()).collect());
    timer.done("dbh", cands.len(), stems.len(), serde_json::json!({"candidates": cands.len(), "not_stems": unfit, "crashed": crashed, "stems": stems.len(), "inlier_used_m": inlier_m}));
    hooks.check()?;

    (hooks.progress)("height", 0.75);
    let heights = if meta.kind == PlotKind::SingleTree && stems.len() == 1 {
        vec![g.hag.iter().copied().fold(0.0f32, f32::max) as f64]
    } else {
        height::heights(&stems, &g.chm, &params.height)
    };
    timer.done("height", stems.len(), stems.len(), serde_json::json!({}));
    hooks.check()?;

    (hooks.progress)("qsm", 0.8);
    let (models, qm, members) = if params.qsm.enabled {
        tracing::info_span!("qsm").in_scope(|| tree_models(&clean, &g.hag, &stems, meta.kind, &params.qsm))
    } else {
        (stems.iter().map(|_| None).collect(), serde_json::json!({"enabled": false}), Vec::new())
    };
    let tree_points: Vec<(u32, Cloud)> = if params.qsm.export_points {
        members.iter().enumerate().map(|(k, ids)| {
            let mut c = Cloud::with_origin(clean.origin);
            c.xyz = ids.iter().map(|&i| clean.xyz[i as usize]).collect();
            c.scan = ids.iter().map(|&i| clean.scan[i as usize]).collect();
            (k as u32 + 1, c)
        }).collect()
    } else {
        Vec::new()
    };
    drop(members);
    timer.done("qsm", clean.len(), models.iter().flatten().count(), qm);

    (hooks.progress)("biomass", 0.85);
    let (mut trees, curves, qsm) = tree_rows(&clean, &stems, &heights, models, meta);
    let (area_ha, area_source) = plot_area(meta, g.ground_hull_m2);
    let inputs: Vec<TreeInput> = trees.iter().map(|t| TreeInput {
        dbh_cm: t.dbh_cm,
        height_m: t.height_m,
        dbh_err_cm: t.fit_rmse_cm.unwrap_or(0.0),
        volume_m3: t.stem_volume_m3.filter(|_| params.biomass.route == crate::params::BiomassRoute::Volume),
        whole_volume_m3: t.volume_m3.filter(|_| params.biomass.route == crate::params::BiomassRoute::Volume),
        species: None,
        wood_density: None,
        inside: t.inside_plot,
    }).collect();
    let (carbon, plot_carbon) = biomass::run(&inputs, area_ha.unwrap_or(f64::NAN), meta.forest_type.as_deref(), meta.default_species.as_deref(), wood, &params.biomass);
    for (t, c) in trees.iter_mut().zip(carbon) {
        t.carbon = c;
    }
    timer.done("biomass", trees.len(), trees.len(), serde_json::json!({"draws": params.biomass.draws}));

    let inside: Vec<&TreeRow> = trees.iter().filter(|t| t.inside_plot).collect();
    let ba: f64 = inside.iter().filter_map(|t| t.dbh_cm).map(|d| std::f64::consts::PI * (d / 200.0).powi(2)).sum();
    let summary = PlotSummary {
        plot: meta.name.clone(),
        crs: meta.crs.clone(),
        trees: trees.len(),
        trees_inside: inside.len(),
        trees_failed: crashed,
        area_ha,
        area_source,
        basal_area_m2_ha: area_ha.map(|a| ba / a),
        stems_ha: area_ha.map(|a| inside.len() as f64 / a),
        carbon: plot_carbon,
        registration,
        input_points: n_in,
        origin: clean.origin,
        stages: timer.stages,
        provenance: Provenance::new(params),
    };
    (hooks.progress)("done", 1.0);
    Ok(Output { trees, qsm, tree_points, curves, summary, dtm: g.dtm, dsm: g.dsm, chm: g.chm })
}

/// Hands memory freed by a stage (the input cloud, sort buffers) back to the OS: glibc keeps
/// large freed blocks in its heap otherwise, and the next stages' peak would include them.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free heap pages; it touches no live allocation.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Drops stems whose breast-height centre lies inside a better-measured stem.
fn dedupe(mut stems: Vec<dbh::Stem>) -> Vec<dbh::Stem> {
    stems.sort_by(|a, b| b.dbh.points.cmp(&a.dbh.points).then(a.x.total_cmp(&b.x)).then(a.y.total_cmp(&b.y)));
    let mut kept: Vec<dbh::Stem> = Vec::new();
    for s in stems {
        let clash = kept.iter().any(|k| {
            let r = k.dbh.diameter_cm.max(s.dbh.diameter_cm) / 200.0;
            (k.x - s.x).hypot(k.y - s.y) < r.max(0.05)
        });
        if !clash {
            kept.push(s);
        }
    }
    // Ids follow position (west to east, then south to north), so they survive reordering.
    kept.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    kept
}

/// Segments the plot by the detected stems, separates wood, and models each tree; a tree
/// whose model fails (or panics) just has none. Also returns each tree's point indices.
pub fn tree_models(cloud: &Cloud, hag: &[f32], stems: &[dbh::Stem], kind: PlotKind, p: &crate::params::QsmParams) -> (Vec<Option<qsm::Qsm>>, serde_json::Value, Vec<Vec<u32>>) {
    let t = Instant::now();
    let seeds: Vec<segment::Seed> = stems.iter().map(|s| segment::Seed { x: s.x, y: s.y, z: s.z_ground + 1.3, radius: s.dbh.diameter_cm / 200.0 }).collect();
    let (labels, sm) = if kind == PlotKind::SingleTree && stems.len() == 1 {
        let labels: Vec<u32> = hag.iter().map(|h| if *h as f64 >= p.segment_min_height_m { 0 } else { crate::geometry::graph::NONE }).collect();
        let n = labels.iter().filter(|l| **l == 0).count();
        (labels, segment::SegmentMetrics { voxels: 0, assigned_points: n, unassigned_points: 0 })
    } else {
        segment::segment(cloud, hag, &seeds, p)
    };
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); stems.len()];
    for (i, l) in labels.iter().enumerate() {
        if let Some(m) = members.get_mut(*l as usize) {
            m.push(i as u32);
        }
    }
    drop(labels);
    let segment_s = t.elapsed().as_secs_f64();
    let built: Vec<(Option<qsm::Qsm>, usize)> = stems
        .par_iter()
        .zip(&members)
        .map(|(s, ids)| {
            let pts: Vec<[f32; 3]> = ids.iter().map(|&i| cloud.xyz[i as usize]).collect();
            let (wood, wm) = leafwood::wood_mask(&pts, p);
            let q = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| qsm::build(&pts, &wood, s.z_ground, Some([s.x, s.y]), p))).ok().flatten();
            (q, wm.wood_points)
        })
        .collect();
    let wood: usize = built.iter().map(|b| b.1).sum();
    let failed = built.iter().filter(|b| b.0.is_none()).count();
    let metrics = serde_json::json!({"segmentation": sm, "segmentation_s": segment_s, "models_s": t.elapsed().as_secs_f64() - segment_s, "wood_points": wood, "models": built.len() - failed, "failed": failed});
    (built.into_iter().map(|b| b.0).collect(), metrics, members)
}

fn tree_rows(cloud: &Cloud, stems: &[dbh::Stem], heights: &[f64], models: Vec<Option<qsm::Qsm>>, meta: &PlotMeta) -> (Vec<TreeRow>, Vec<CurveRow>, Vec<TreeQsm>) {
    let o = cloud.origin;
    let mut trees = Vec::new();
    let mut curves = Vec::new();
    let mut qsms = Vec::new();
    for (k, ((s, h), model)) in stems.iter().zip(heights).zip(models).enumerate() {
        let id = k as u32 + 1;
        let (x, y) = (o[0] + s.x, o[1] + s.y);
        let fitted = s.dbh.points > 0;
        let inside = meta.geometry.as_ref().is_none_or(|g| g.contains(x, y));
        let mut flags = s.flags.clone();
        if !inside {
            flags.push("outside_plot");
        }
        let curve: Vec<(f64, f64)> = s.curve.iter().map(|c| (c.height_m, c.diameter_cm)).collect();
        let r6 = |v: f64| round(v, 6);
        trees.push(TreeRow {
            tree_id: id,
            x,
            y,
            z_ground: o[2] + s.z_ground,
            dbh_cm: Some(round(s.dbh.diameter_cm, 2)),
            height_m: Some(round(*h, 2)),
            fit_rmse_cm: fitted.then(|| round(s.dbh.rmse_cm, 3)),
            arc_deg: fitted.then(|| round(s.dbh.arc_deg, 1)),
            n_points: s.dbh.points,
            lean_deg: Some(round(s.lean_deg, 2)),
            flags: flags.join("|"),
            inside_plot: inside,
            volume_m3: model.as_ref().map(|q| r6(q.volume_m3)),
            stem_volume_m3: model.as_ref().map(|q| r6(q.stem_volume_m3)).or_else(|| biomass::curve_volume(&curve, *h)),
            branch_volume_m3: model.as_ref().map(|q| r6(q.branch_volume_m3)),
            qsm_cylinders: model.as_ref().map_or(0, |q| q.cylinders.len()),
            qsm_dbh_cm: model.as_ref().and_then(|q| q.dbh_cm).map(|d| round(d, 2)),
            qsm_stem_length_m: model.as_ref().map(|q| round(q.stem_length_m, 3)),
            qsm_branch_length_m: model.as_ref().map(|q| round(q.branch_length_m, 3)),
            qsm_branches_by_order: model.as_ref().map_or(String::new(), |q| q.branches_by_order.iter().map(|n| n.to_string()).collect::<Vec<_>>().join("|")),
            carbon: TreeCarbon::default(),
        });
        for c in &s.curve {
            curves.push(CurveRow { tree_id: id, height_m: c.height_m, diameter_cm: round(c.diameter_cm, 2), fit_rmse_cm: round(c.rmse_cm, 3), arc_deg: round(c.arc_deg, 1) });
        }
        if let Some(q) = model {
            let cylinders = q.cylinders.into_iter().map(|mut c| {
                c.start = [o[0] + c.start[0], o[1] + c.start[1], o[2] + c.start[2]];
                c
            }).collect();
            qsms.push(TreeQsm { tree_id: id, cylinders });
        }
    }
    (trees, curves, qsms)
}

fn round(v: f64, digits: i32) -> f64 {
    let k = 10f64.powi(digits);
    (v * k).round() / k
}

/// Plot area from the declared geometry, else the convex hull of the ground points.
fn plot_area(meta: &PlotMeta, ground_hull_m2: f64) -> (Option<f64>, String) {
    if let Some(g) = &meta.geometry {
        return (Some(g.area_ha()), "geometry".into());
    }
    if meta.kind == PlotKind::SingleTree {
        return (None, "none".into());
    }
    if ground_hull_m2 > 0.0 { (Some(ground_hull_m2 / 1e4), "cloud_hull".into()) } else { (None, "none".into()) }
}
