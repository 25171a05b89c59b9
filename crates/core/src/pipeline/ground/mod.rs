//! Ground filtering (cloth simulation, Zhang et al. 2016; or a hierarchical lowest-point TIN
//! densification), DTM raster from a TIN of ground points (spade), heights above ground,
//! DSM and canopy height model.
mod ptd;
mod qc;

pub use ptd::PtdParams;
pub use qc::{DtmQc, DtmQcParams};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use spade::{DelaunayTriangulation, FloatTriangulation, HasPosition, Point2};

use super::stage::StageMetrics;
use super::stage::{Merge, Scope, Spec, Stage};
use super::survey::Survey;
use crate::cloud::{Cloud, class};
use crate::error::{Error, Result};
use crate::geometry::raster::Raster;
use crate::params::check::Check;

/// Which ground filter runs, each with its own parameters (`"method"` names it).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(tag = "method", rename_all = "snake_case")]
pub enum GroundFilter {
    /// Chosen from the data: the cloth where the lowest surface is densely sampled
    /// (terrestrial and handheld scans), TIN densification where it is sparse (airborne).
    Auto(AutoFilterParams),
    /// Cloth simulation filter (Zhang et al. 2016).
    Csf(CsfParams),
    /// Hierarchical lowest-point grid with TIN densification.
    Hierarchical(HierarchicalParams),
    /// Progressive TIN densification (Axelsson 2000).
    Ptd(PtdParams),
}

impl Default for GroundFilter {
    fn default() -> Self {
        GroundFilter::Auto(AutoFilterParams::default())
    }
}

/// The two filters `auto` chooses between, and the density that decides.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct AutoFilterParams {
    pub csf: CsfParams,
    pub ptd: PtdParams,
    /// Points per occupied 0.5 m column (median) from which the cloud counts as dense.
    pub dense_points_per_column: f64,
}

impl Default for AutoFilterParams {
    fn default() -> Self {
        AutoFilterParams {
            csf: CsfParams::default(),
            ptd: PtdParams::default(),
            dense_points_per_column: 20.0,
        }
    }
}

/// Where the ground points come from.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum GroundSource {
    /// The input's ground class (2) when it has one, checked against the filter's result;
    /// the filter otherwise.
    #[default]
    Auto,
    /// Always the ground filter.
    Compute,
    /// Always the input's ground class (an error when it has none).
    Input,
}

/// Cloth simulation: the cloud turned upside down, a cloth falls onto it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct CsfParams {
    /// Cloth grid spacing (m).
    pub cloth_resolution_m: f64,
    /// Rigidness 1 (steep terrain) … 3 (flat terrain): constraint passes per step.
    pub rigidness: u32,
    /// Integration time step.
    pub time_step: f64,
    /// Maximum iterations.
    pub iterations: u32,
    /// Snap movable cloth particles next to fixed ones on steep slopes.
    pub slope_smooth: bool,
    /// The cloth stops at the point this share up each cell's height order, not at the
    /// lowest: stray low points left by the noise filter cannot pull it down.
    pub target_share: f64,
    /// The cloth is dropped block by block, on squares of this edge laid on the plot's local
    /// frame (m) [default: 6]: where it settles then depends on the terrain near the block
    /// only, never on how far the cloud it was given reaches, so a tile's ground is the whole
    /// plot's. One cloth over the whole cloud (its start height, its stopping rule and its hole
    /// filling span the cloud's extent) moved the terrain under a stem by 0.9 m between tile
    /// sizes on a sparse TLS plot. 0 drops one cloth over the cloud given (extent-dependent).
    pub block_m: f64,
    /// Terrain around each block that its cloth also covers (m) [default: 2]: the block's
    /// cells are far from the free edge of its cloth. `block_m` + this must stay well inside
    /// `tiles.buffer_m`, so a tile holds every block it keeps whole.
    pub block_margin_m: f64,
    /// A cell's lowest point and those of its neighbours lie on one plane within this (m)
    /// for the cloth to stop at it rather than at the `target_share` point [default: 0.08]:
    /// a ground's roughness, well under the depth of a low point the noise filter leaves.
    pub support_m: f64,
    /// A cell whose floor stands more than this above a 45° cone over every other cell's
    /// floor holds no ground — a crown seen where a stem shadows the ground from the station
    /// — and is filled from the terrain around instead of pulling the cloth up to it (m)
    /// [default: 2].
    pub unseen_rise_m: f64,
}

impl Default for CsfParams {
    fn default() -> Self {
        CsfParams {
            cloth_resolution_m: 0.5,
            rigidness: 2,
            time_step: 0.65,
            iterations: 500,
            slope_smooth: true,
            target_share: 0.02,
            block_m: 6.0,
            block_margin_m: 2.0,
            support_m: 0.08,
            unseen_rise_m: 2.0,
        }
    }
}

impl CsfParams {
    fn validate(&self, c: &mut Check) {
        c.range(
            "ground.filter.cloth_resolution_m",
            self.cloth_resolution_m,
            0.05,
            10.0,
        );
        c.count("ground.filter.rigidness", self.rigidness as usize, 1, 3);
        c.range("ground.filter.support_m", self.support_m, 0.0, 5.0);
        c.range(
            "ground.filter.unseen_rise_m",
            self.unseen_rise_m,
            0.1,
            1000.0,
        );
        c.range("ground.filter.time_step", self.time_step, 0.01, 2.0);
        c.count(
            "ground.filter.iterations",
            self.iterations as usize,
            1,
            10_000,
        );
        c.range("ground.filter.target_share", self.target_share, 0.0, 0.5);
        if self.block_m != 0.0 {
            c.range("ground.filter.block_m", self.block_m, 1.0, 10_000.0);
        }
        c.range(
            "ground.filter.block_margin_m",
            self.block_margin_m,
            0.0,
            100.0,
        );
    }
}

/// Hierarchical lowest points: a coarse grid's lowest points, densified by ever finer grids.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct HierarchicalParams {
    /// Coarsest cell (m).
    pub coarse_cell_m: f64,
}

impl Default for HierarchicalParams {
    fn default() -> Self {
        HierarchicalParams { coarse_cell_m: 4.0 }
    }
}

/// Ground filter and terrain rasters.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct GroundParams {
    pub source: GroundSource,
    pub filter: GroundFilter,
    pub qc: DtmQcParams,
    /// Points within this height of the cloth (or TIN) are ground (m).
    pub class_threshold_m: f64,
    /// DTM raster cell (m).
    pub dtm_cell_m: f64,
    /// DSM / CHM raster cell (m).
    pub dsm_cell_m: f64,
    /// Without terrain (DTM coverage below `fallback_coverage`), the lowest points are the
    /// ground: a segmented single tree (the `single_tree` preset).
    pub stem_base_fallback: bool,
    /// Share of DTM cells holding ground below which the stem-base fallback applies.
    pub fallback_coverage: f64,
    /// Largest raster a plot may need (cells): 4 × 10⁸ cells of f32 is 1.6 GB per raster;
    /// a larger plot is refused (split it or raise the cell sizes).
    pub max_raster_cells: f64,
}

impl Default for GroundParams {
    fn default() -> Self {
        GroundParams {
            source: GroundSource::Auto,
            filter: GroundFilter::default(),
            qc: DtmQcParams::default(),
            class_threshold_m: 0.25,
            dtm_cell_m: 0.25,
            dsm_cell_m: 0.25,
            stem_base_fallback: false,
            fallback_coverage: 0.3,
            max_raster_cells: 4e8,
        }
    }
}

impl GroundParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        match &self.filter {
            GroundFilter::Auto(a) => {
                a.csf.validate(c);
                a.ptd.validate(c);
                c.range(
                    "ground.filter.dense_points_per_column",
                    a.dense_points_per_column,
                    0.0,
                    1e6,
                );
            }
            GroundFilter::Csf(p) => p.validate(c),
            GroundFilter::Hierarchical(p) => {
                c.range("ground.filter.coarse_cell_m", p.coarse_cell_m, 0.2, 100.0)
            }
            GroundFilter::Ptd(p) => p.validate(c),
        }
        self.qc.validate(c);
        c.range(
            "ground.class_threshold_m",
            self.class_threshold_m,
            0.01,
            5.0,
        );
        c.range("ground.dtm_cell_m", self.dtm_cell_m, 0.01, 10.0);
        c.range("ground.dsm_cell_m", self.dsm_cell_m, 0.01, 10.0);
        c.range("ground.fallback_coverage", self.fallback_coverage, 0.0, 1.0);
        c.range("ground.max_raster_cells", self.max_raster_cells, 1e4, 1e10);
    }
}

pub struct Ground {
    /// Vertices of the convex hull of the ground points (local m): its area is the plot area
    /// when no geometry is given; tiles' hulls join into the plot's.
    pub ground_hull: Vec<(f64, f64)>,
    /// Whether each point is ground: a tile's share of the plot's hull is taken from the
    /// ground points in its core (`pipeline::analyse`).
    pub is_ground: Vec<bool>,
    /// Height above ground per point (m).
    pub hag: Vec<f32>,
    pub dtm: Raster,
    pub dsm: Raster,
    pub chm: Raster,
}

impl StageMetrics for GroundMetrics {
    fn points_out(&self) -> usize {
        self.ground_points
    }
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct GroundMetrics {
    pub method: String,
    pub ground_points: usize,
    /// Share of DTM cells holding a ground point before interpolation.
    pub dtm_coverage: f64,
    pub cloth_iterations: u32,
    /// True when no terrain was found and the stem base was used as ground.
    pub flat_base: bool,
    /// The terrain QC (the summary's `dtm` block).
    pub qc: DtmQc,
}

/// The ground stage: ground points (the input's class or a filter's), the DTM under them,
/// its QC, heights above ground, the DSM and CHM, and the ground points' hull.
/// Ground, terrain and canopy of `cloud`; `auto` chooses its filter by the plot's `survey`
/// (the cloud's own sampling where the survey has none).
pub fn run(cloud: &Cloud, p: &GroundParams, survey: &Survey) -> Result<(Ground, GroundMetrics)> {
    let (lo, hi) = cloud
        .bounds()
        .ok_or_else(|| Error::stage("ground", "empty cloud"))?;
    check_extent(p, lo, hi)?;
    let mut metrics = GroundMetrics::default();
    let use_input = use_input(cloud, p)?;
    let mut dtm = Raster::covering([lo[0], lo[1]], [hi[0], hi[1]], p.dtm_cell_m as f32);
    let is_ground = classify(
        cloud,
        p,
        (lo, hi),
        use_input,
        survey,
        &mut dtm,
        &mut metrics,
    );
    metrics.ground_points = is_ground.iter().filter(|g| **g).count();
    if metrics.ground_points == 0 {
        return Err(Error::stage("ground", "no ground points found"));
    }
    assess(cloud, &is_ground, &dtm, &p.qc, &mut metrics);
    let hag: Vec<f32> = cloud
        .xyz
        .par_iter()
        .map(|q| q[2] - dtm.sample(q[0], q[1]))
        .collect();
    let (dsm, chm) = canopy(cloud, &hag, p.dsm_cell_m as f32, lo, hi);
    let ground_hull = ground_hull(cloud, &is_ground);
    Ok((
        Ground {
            ground_hull,
            is_ground,
            hag,
            dtm,
            dsm,
            chm,
        },
        metrics,
    ))
}

/// Refuses a cloud whose finest raster (cloth, DTM or DSM cell) would exceed
/// `max_raster_cells`.
fn check_extent(p: &GroundParams, lo: [f32; 3], hi: [f32; 3]) -> Result<()> {
    let cloth = match &p.filter {
        GroundFilter::Auto(a) => a.csf.cloth_resolution_m.min(a.ptd.candidate_cell_m),
        GroundFilter::Csf(c) => c.cloth_resolution_m,
        GroundFilter::Hierarchical(_) => f64::INFINITY,
        GroundFilter::Ptd(p) => p.candidate_cell_m,
    };
    let finest = cloth.min(p.dtm_cell_m).min(p.dsm_cell_m);
    let cells = ((hi[0] - lo[0]) as f64 / finest + 3.0) * ((hi[1] - lo[1]) as f64 / finest + 3.0);
    if cells > p.max_raster_cells {
        return Err(Error::stage(
            "ground",
            format!(
                "the cloud spans {:.0} × {:.0} m: too many raster cells at {finest} m; split the plot or raise the cell sizes",
                hi[0] - lo[0],
                hi[1] - lo[1]
            ),
        ));
    }
    Ok(())
}

/// Whether the input's ground class is used (`ground.source`, and whether the scan holds
/// one); an error when `input` is asked for and the scan holds too few ground points.
fn use_input(cloud: &Cloud, p: &GroundParams) -> Result<bool> {
    let input_ground = cloud.class.iter().filter(|c| **c == class::GROUND).count();
    let has_input = input_ground >= 100.max(cloud.len() / 200);
    Ok(match p.source {
        GroundSource::Input if !has_input => {
            return Err(Error::stage(
                "ground",
                format!(
                    "ground.source is \"input\" but the scan holds {input_ground} ground-class points"
                ),
            ));
        }
        GroundSource::Input => true,
        GroundSource::Auto => has_input,
        GroundSource::Compute => false,
    })
}

/// The ground points, and the DTM through them in `dtm`: the input's class (checked against
/// the filter's) or the filter's, or the stem base of a lone tree without terrain.
fn classify(
    cloud: &Cloud,
    p: &GroundParams,
    (lo, hi): ([f32; 3], [f32; 3]),
    use_input: bool,
    survey: &Survey,
    dtm: &mut Raster,
    metrics: &mut GroundMetrics,
) -> Vec<bool> {
    let computed = filter(cloud, p, lo, hi, survey, metrics);
    let mut is_ground = if use_input {
        // Checked against the filter: the input's classification may be wrong.
        let mut own = dtm.clone();
        tin_dtm(cloud, &computed, &mut own);
        let input: Vec<bool> = cloud.class.iter().map(|c| *c == class::GROUND).collect();
        let (coverage, backed) = tin_dtm(cloud, &input, dtm);
        metrics.dtm_coverage = coverage;
        let (rmse, within) = qc::compare(&own, dtm, &backed);
        metrics.qc.input_rmse_m = Some(rmse);
        metrics.qc.input_within_0_5 = Some(within);
        metrics.qc.source = "input".into();
        input
    } else {
        metrics.qc.source = "computed".into();
        computed
    };
    if !use_input {
        metrics.dtm_coverage = tin_dtm(cloud, &is_ground, dtm).0;
    }
    if p.stem_base_fallback && metrics.dtm_coverage < p.fallback_coverage {
        // A segmented tree without terrain: the stem base is the ground.
        let base = low_percentile(cloud, 0.002);
        dtm.data.iter_mut().for_each(|v| *v = base);
        is_ground = cloud
            .xyz
            .iter()
            .map(|q| q[2] - base < p.class_threshold_m as f32)
            .collect();
        metrics.flat_base = true;
    }
    is_ground
}

/// The terrain QC `m.qc` measured again on the points `keep` marks: a tile's core, whose
/// terrain is the plot's (near the side of the tile's window, the terrain is another tile's
/// business and may differ).
pub(crate) fn qc_within(
    cloud: &Cloud,
    g: &Ground,
    m: &GroundMetrics,
    p: &DtmQcParams,
    keep: &[bool],
) -> DtmQc {
    let ground: Vec<bool> = (g.is_ground.iter().zip(keep))
        .filter(|(_, k)| **k)
        .map(|(g, _)| *g)
        .collect();
    let mut m = m.clone();
    assess(&cloud.select(keep), &ground, &g.dtm, p, &mut m);
    m.qc
}

/// The terrain QC into `metrics.qc`, with the source, method and input comparison the
/// classification recorded.
fn assess(
    cloud: &Cloud,
    is_ground: &[bool],
    dtm: &Raster,
    p: &DtmQcParams,
    metrics: &mut GroundMetrics,
) {
    let mut qc = qc::assess(cloud, is_ground, dtm, p);
    (qc.source, qc.method, qc.input_rmse_m, qc.input_within_0_5) = (
        std::mem::take(&mut metrics.qc.source),
        metrics.method.clone(),
        metrics.qc.input_rmse_m,
        metrics.qc.input_within_0_5,
    );
    if metrics.flat_base {
        // A lone tree's base is its ground by definition: coverage says nothing.
        qc.reasons.clear();
        qc.pass = true;
    }
    if qc.input_within_0_5.is_some_and(|w| w < 0.9) {
        qc.reasons.push(format!("the computed terrain and the input's ground class disagree: {:.0} % of cells within 0.5 m, RMSE {:.2} m", 100.0 * qc.input_within_0_5.unwrap_or(0.0), qc.input_rmse_m.unwrap_or(0.0)));
    }
    metrics.qc = qc;
}

/// The ground filter's classification (the method used goes into `m`).
fn filter(
    cloud: &Cloud,
    p: &GroundParams,
    lo: [f32; 3],
    hi: [f32; 3],
    survey: &Survey,
    m: &mut GroundMetrics,
) -> Vec<bool> {
    let t = p.class_threshold_m as f32;
    let density = || survey.column_points.unwrap_or_else(|| dense(cloud, lo, hi));
    let (filter, auto) = match &p.filter {
        GroundFilter::Auto(a) if density() >= a.dense_points_per_column => {
            (GroundFilter::Csf(a.csf.clone()), "auto:")
        }
        GroundFilter::Auto(a) => (GroundFilter::Ptd(a.ptd.clone()), "auto:"),
        other => (other.clone(), ""),
    };
    let (name, ground) = match &filter {
        GroundFilter::Csf(c) => {
            let (g, it) = csf(cloud, c, t, lo, hi);
            m.cloth_iterations = it;
            ("csf", g)
        }
        GroundFilter::Hierarchical(h) => (
            "hierarchical",
            hierarchical(cloud, h, t, p.dtm_cell_m, lo, hi),
        ),
        GroundFilter::Ptd(d) => {
            let (surface, rounds) = ptd::surface(cloud, d, lo, hi);
            m.cloth_iterations = rounds as u32;
            (
                "ptd",
                cloud
                    .xyz
                    .par_iter()
                    .map(|q| (q[2] - surface.sample(q[0], q[1])).abs() < t)
                    .collect(),
            )
        }
        GroundFilter::Auto(_) => ("auto", vec![false; cloud.len()]),
    };
    m.method = format!("{auto}{name}");
    ground
}

/// Median points per occupied 0.5 m column: how densely the scan samples the ground.
fn dense(cloud: &Cloud, lo: [f32; 3], hi: [f32; 3]) -> f64 {
    let grid = Raster::covering([lo[0], lo[1]], [hi[0], hi[1]], 0.5);
    let mut count = vec![0u32; grid.data.len()];
    for q in &cloud.xyz {
        let (i, j) = grid.index(q[0], q[1]);
        count[j * grid.nx + i] += 1;
    }
    let mut occupied: Vec<u32> = count.into_iter().filter(|c| *c > 0).collect();
    if occupied.is_empty() {
        return 0.0;
    }
    let mid = occupied.len() / 2;
    *occupied.select_nth_unstable(mid).1 as f64
}

/// Hull area of the ground points, a million at a time (the hull of the chunks' hull vertices
/// is the hull of all), so no copy of all ground points is ever held.
pub(crate) fn ground_hull(cloud: &Cloud, is_ground: &[bool]) -> Vec<(f64, f64)> {
    let mut vertices: Vec<(f64, f64)> = Vec::new();
    for (xyz, g) in cloud.xyz.chunks(1 << 20).zip(is_ground.chunks(1 << 20)) {
        let mut pts: Vec<(f64, f64)> = xyz
            .iter()
            .zip(g)
            .filter(|(_, g)| **g)
            .map(|(p, _)| (p[0] as f64, p[1] as f64))
            .collect();
        vertices.extend(crate::geometry::hull::hull(&mut pts));
    }
    crate::geometry::hull::hull(&mut vertices)
}

fn low_percentile(cloud: &Cloud, q: f64) -> f32 {
    let mut z: Vec<f32> = cloud.xyz.iter().map(|p| p[2]).collect();
    let k = ((z.len() as f64 * q) as usize).min(z.len() - 1);
    let (_, v, _) = z.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *v
}

/// Per cell the point `share` up the cell's height order (the lowest for 0; NaN where empty)
/// and, for a share above 0, each cell's lowest point from the same pass.
fn low_grid(
    cloud: &Cloud,
    lo: [f32; 3],
    hi: [f32; 3],
    cell: f32,
    share: f64,
) -> (Raster, Option<Raster>) {
    if share <= 0.0 {
        return (lowest_grid(cloud, lo, hi, cell), None);
    }
    let mut r = Raster::covering([lo[0], lo[1]], [hi[0], hi[1]], cell);
    let mut cols: Vec<Vec<f32>> = vec![Vec::new(); r.data.len()];
    for q in &cloud.xyz {
        let (i, j) = r.index(q[0], q[1]);
        cols[j * r.nx + i].push(q[2]);
    }
    let (at_share, lowest): (Vec<f32>, Vec<f32>) = cols
        .into_par_iter()
        .map(|mut z| {
            if z.is_empty() {
                return (f32::NAN, f32::NAN);
            }
            let k = ((share * z.len() as f64).floor() as usize).min(z.len() - 1);
            let (below, at, _) = z.select_nth_unstable_by(k, f32::total_cmp);
            let low = below.iter().copied().fold(*at, f32::min);
            (*at, low)
        })
        .unzip();
    let lowest = Raster {
        data: lowest,
        ..r.clone()
    };
    r.data = at_share;
    (r, Some(lowest))
}

/// Where a cell's lowest point lies more than `t` under its `target_share` point and on one
/// plane (within `support`) with the lowest points of six of its eight neighbours (three in
/// four at the plot's edge, at least four), the cloth stops at it: that is a ground sampled
/// with a point or two per cell under a dense shrub or stem (grazing range, a thinned
/// ground), which the share would put on the shrub. A stray low point the noise filter left
/// is alone at its depth and keeps the share.
fn lower_to_supported(floor: &mut Raster, lowest: &Raster, t: f32, support: f32) {
    let (nx, ny) = (floor.nx as i64, floor.ny as i64);
    let at = |i: i64, j: i64| {
        (i >= 0 && j >= 0 && i < nx && j < ny)
            .then(|| lowest.get(i as usize, j as usize))
            .filter(|v| v.is_finite())
    };
    let lowered: Vec<(usize, usize, f32)> = (0..ny)
        .into_par_iter()
        .flat_map_iter(|j| (0..nx).map(move |i| (i, j)))
        .filter_map(|(i, j)| {
            let z = at(i, j)?;
            if !(z < floor.get(i as usize, j as usize) - t) {
                return None;
            }
            let near: Vec<[f64; 3]> = (-1..=1)
                .flat_map(|dj| (-1..=1).map(move |di| (di, dj)))
                .filter(|d| *d != (0, 0))
                .filter_map(|(di, dj)| at(i + di, j + dj).map(|v| [di as f64, dj as f64, v as f64]))
                .collect();
            // Six of eight inside the plot; at its edge, three in four of those there are.
            let min = (near.len() * 3).div_ceil(4).clamp(4, 6);
            on_plane_with(&near, z as f64, support as f64, min)
                .then_some((i as usize, j as usize, z))
        })
        .collect();
    for (i, j, z) in lowered {
        floor.set(i, j, z);
    }
}

/// Whether at least `min` of `near` (cell offsets and heights) lie within `t` of one plane
/// (the worst dropped one by one) that passes within `t` of height `z` at offset (0, 0).
fn on_plane_with(near: &[[f64; 3]], z: f64, t: f64, min: usize) -> bool {
    let mut kept = near.to_vec();
    while kept.len() >= min {
        let Some(pl) = crate::geometry::lsq::plane_z(&kept) else {
            return false;
        };
        let off = |p: &[f64; 3]| (p[2] - (pl[0] + pl[1] * p[0] + pl[2] * p[1])).abs();
        let Some((worst, r)) = kept
            .iter()
            .enumerate()
            .map(|(k, p)| (k, off(p)))
            .max_by(|a, b| a.1.total_cmp(&b.1))
        else {
            return false;
        };
        if r <= t {
            return (z - pl[0]).abs() <= t;
        }
        kept.swap_remove(worst);
    }
    false
}

/// Empties the cells whose floor stands more than `rise` (m) above a 45° cone over the floor
/// of every other cell: no ground was seen there — a column of crown points only, in a
/// station's shadow behind a stem — and the cloth would sag up towards that crown (4.6 m
/// under a big stem at the edge of a single station's plot). They are filled from the
/// terrain around. The cone is a two-pass chamfer distance transform seeded with the floor.
fn drop_unseen(floor: &mut Raster, rise: f32) {
    let (nx, ny) = (floor.nx, floor.ny);
    let (w1, w2) = (floor.cell, floor.cell * std::f32::consts::SQRT_2);
    let mut cone: Vec<f32> = floor
        .data
        .iter()
        .map(|v| if v.is_finite() { *v } else { f32::INFINITY })
        .collect();
    let pass =
        |cone: &mut Vec<f32>, order: &mut dyn Iterator<Item = (usize, usize)>, back: bool| {
            let s: i64 = if back { 1 } else { -1 };
            for (i, j) in order {
                let mut best = cone[j * nx + i];
                for (di, dj, w) in [(s, 0, w1), (s, s, w2), (0, s, w1), (-s, s, w2)] {
                    let (a, b) = (i as i64 + di, j as i64 + dj);
                    if a >= 0 && b >= 0 && (a as usize) < nx && (b as usize) < ny {
                        best = best.min(cone[b as usize * nx + a as usize] + w);
                    }
                }
                cone[j * nx + i] = best;
            }
        };
    pass(
        &mut cone,
        &mut (0..ny).flat_map(|j| (0..nx).map(move |i| (i, j))),
        false,
    );
    pass(
        &mut cone,
        &mut (0..ny)
            .rev()
            .flat_map(|j| (0..nx).rev().map(move |i| (i, j))),
        true,
    );
    // A cell's bound is its neighbours' cone one step on: a path back through the cell itself
    // comes out two steps above its own floor, never below it.
    let bound = |i: usize, j: usize| {
        let mut b = f32::INFINITY;
        for dj in -1i64..=1 {
            for di in -1i64..=1 {
                let (a, c) = (i as i64 + di, j as i64 + dj);
                if (di, dj) != (0, 0) && a >= 0 && c >= 0 && (a as usize) < nx && (c as usize) < ny
                {
                    let w = if di != 0 && dj != 0 { w2 } else { w1 };
                    b = b.min(cone[c as usize * nx + a as usize] + w);
                }
            }
        }
        b
    };
    let empty: Vec<usize> = (0..nx * ny)
        .filter(|&k| floor.data[k] > bound(k % nx, k / nx) + rise)
        .collect();
    for k in empty {
        floor.data[k] = f32::NAN;
    }
}

/// Lowest point per cell (NaN where empty).
fn lowest_grid(cloud: &Cloud, lo: [f32; 3], hi: [f32; 3], cell: f32) -> Raster {
    let mut r = Raster::covering([lo[0], lo[1]], [hi[0], hi[1]], cell);
    for q in &cloud.xyz {
        let (i, j) = r.index(q[0], q[1]);
        let v = r.get(i, j);
        if !(v <= q[2]) {
            r.set(i, j, q[2]);
        }
    }
    r
}

/// Cloth simulation on the upside-down cloud, block by block (`block_m`) or over the whole
/// cloud. Returns the ground mask and the most iterations a cloth used.
fn csf(cloud: &Cloud, p: &CsfParams, t: f32, lo: [f32; 3], hi: [f32; 3]) -> (Vec<bool>, u32) {
    let cell = p.cloth_resolution_m as f32;
    let (mut floor, lowest) = low_grid(cloud, lo, hi, cell, p.target_share);
    if let Some(lowest) = lowest {
        lower_to_supported(&mut floor, &lowest, t, p.support_m as f32);
    }
    drop_unseen(&mut floor, p.unseen_rise_m as f32);
    let (cloth, it) = if p.block_m > 0.0 {
        blocked_cloth(&floor, p)
    } else {
        drop_cloth(floor, p)
    };
    let ground = cloud
        .xyz
        .par_iter()
        .map(|q| (q[2] - cloth.sample(q[0], q[1])).abs() < t)
        .collect();
    (ground, it)
}

/// The cloth over `floor`, one cloth per block of `p.block_m` (with `p.block_margin_m` of
/// terrain around it), each block's cells taken from its own cloth. Blocks are counted in
/// whole cells from the local frame's zero, so a tile and the whole plot lay the same blocks;
/// each block's floor is a fixed square (cells the cloud does not reach are empty), so its
/// cloth is a function of the points near it only.
fn blocked_cloth(floor: &Raster, p: &CsfParams) -> (Raster, u32) {
    let cell = floor.cell;
    let n = ((p.block_m as f32 / cell).round() as i64).max(1);
    let m = (p.block_margin_m as f32 / cell).ceil().max(1.0) as i64;
    // The floor's first cell, in cells from the frame's zero (its corner is a whole cell).
    let (g0, h0) = (
        (floor.x0 / cell).round() as i64,
        (floor.y0 / cell).round() as i64,
    );
    let span = |g0: i64, len: usize| g0.div_euclid(n)..=(g0 + len as i64 - 1).div_euclid(n);
    let blocks: Vec<(i64, i64)> = span(h0, floor.ny)
        .flat_map(|ky| span(g0, floor.nx).map(move |kx| (kx, ky)))
        .collect();
    let clothes: Vec<Option<(i64, i64, Raster, u32)>> = blocks
        .par_iter()
        .map(|&(kx, ky)| {
            let (a, b) = (kx * n - m, ky * n - m);
            let size = (n + 2 * m) as usize;
            let mut sub = Raster::nan(a as f32 * cell, b as f32 * cell, cell, size, size);
            for j in 0..size {
                for i in 0..size {
                    let (fi, fj) = (a + i as i64 - g0, b + j as i64 - h0);
                    if fi >= 0 && fj >= 0 && (fi as usize) < floor.nx && (fj as usize) < floor.ny {
                        sub.set(i, j, floor.get(fi as usize, fj as usize));
                    }
                }
            }
            // No terrain near the block: no point is sampled on its cells.
            sub.data.iter().any(|v| v.is_finite()).then(|| {
                let (c, it) = drop_cloth(sub, p);
                (kx, ky, c, it)
            })
        })
        .collect();
    let mut cloth = Raster::nan(floor.x0, floor.y0, cell, floor.nx, floor.ny);
    let mut most = 0;
    for (kx, ky, c, it) in clothes.into_iter().flatten() {
        most = most.max(it);
        for j in 0..n {
            for i in 0..n {
                let (fi, fj) = (kx * n + i - g0, ky * n + j - h0);
                if fi >= 0 && fj >= 0 && (fi as usize) < floor.nx && (fj as usize) < floor.ny {
                    cloth.set(
                        fi as usize,
                        fj as usize,
                        c.get((i + m) as usize, (j + m) as usize),
                    );
                }
            }
        }
    }
    cloth.fill_holes();
    (cloth, most)
}

/// One cloth dropped onto `floor` (NaN where empty, filled from the neighbours first).
/// Returns the cloth (real heights) and the iterations it took to settle.
fn drop_cloth(mut floor: Raster, p: &CsfParams) -> (Raster, u32) {
    let cell = p.cloth_resolution_m as f32;
    floor.fill_holes();
    // Inverted frame: height' = −z, the cloth falls from above onto the lowest points.
    let target: Vec<f32> = floor.data.iter().map(|z| -z).collect();
    let (nx, ny) = (floor.nx, floor.ny);
    let top = target.iter().copied().fold(f32::MIN, f32::max) + 1.0;
    let mut pos = vec![top; nx * ny];
    let mut prev = pos.clone();
    let mut movable = vec![true; nx * ny];
    let gravity = 0.2 * (p.time_step * p.time_step) as f32;
    let damping = 0.01f32;
    let mut it = 0;
    while it < p.iterations {
        it += 1;
        let mut max_step = 0f32;
        for c in 0..nx * ny {
            if movable[c] {
                let next = pos[c] + (pos[c] - prev[c]) * (1.0 - damping) - gravity;
                prev[c] = pos[c];
                pos[c] = next;
            }
        }
        for _ in 0..p.rigidness.max(1) {
            relax(&mut pos, &movable, nx, ny);
        }
        for c in 0..nx * ny {
            if movable[c] {
                if pos[c] <= target[c] {
                    pos[c] = target[c];
                    movable[c] = false;
                }
                max_step = max_step.max((pos[c] - prev[c]).abs());
            }
        }
        if it > 10 && (max_step < 0.005 || !movable.iter().any(|m| *m)) {
            break;
        }
    }
    if p.slope_smooth {
        smooth_slopes(&mut pos, &mut movable, &target, nx, ny, cell);
    }
    let cloth = Raster {
        data: pos.iter().map(|v| -v).collect(),
        ..floor
    };
    (cloth, it)
}

/// One pass of spring constraints: each movable particle moves half-way to its neighbours' mean.
fn relax(pos: &mut [f32], movable: &[bool], nx: usize, ny: usize) {
    let old = pos.to_vec();
    for j in 0..ny {
        for i in 0..nx {
            let c = j * nx + i;
            if !movable[c] {
                continue;
            }
            let (mut s, mut n) = (0.0, 0.0);
            for (di, dj) in [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)] {
                let (a, b) = (i as i64 + di, j as i64 + dj);
                if a >= 0 && b >= 0 && (a as usize) < nx && (b as usize) < ny {
                    s += old[b as usize * nx + a as usize];
                    n += 1.0;
                }
            }
            if n > 0.0 {
                pos[c] = 0.5 * old[c] + 0.5 * s / n;
            }
        }
    }
}

/// CSF slope post-processing: a movable particle next to a fixed one whose own target is
/// within one cell-slope of it is dropped onto its target (steep terrain the stiff cloth bridged).
fn smooth_slopes(
    pos: &mut [f32],
    movable: &mut [bool],
    target: &[f32],
    nx: usize,
    ny: usize,
    cell: f32,
) {
    let limit = cell; // 45° between neighbouring particles
    let mut changed = true;
    while changed {
        changed = false;
        for j in 0..ny {
            for i in 0..nx {
                let c = j * nx + i;
                if !movable[c] {
                    continue;
                }
                let near_fixed = [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)]
                    .iter()
                    .any(|(di, dj)| {
                        let (a, b) = (i as i64 + di, j as i64 + dj);
                        a >= 0 && b >= 0 && (a as usize) < nx && (b as usize) < ny && {
                            let n = b as usize * nx + a as usize;
                            !movable[n] && (target[c] - pos[n]).abs() < limit
                        }
                    });
                if near_fixed {
                    pos[c] = target[c];
                    movable[c] = false;
                    changed = true;
                }
            }
        }
    }
}

/// Hierarchical filter: lowest points of a coarse grid seed a TIN, which is densified by the
/// lowest points of ever finer grids that lie close to it.
fn hierarchical(
    cloud: &Cloud,
    p: &HierarchicalParams,
    t: f32,
    dtm_cell_m: f64,
    lo: [f32; 3],
    hi: [f32; 3],
) -> Vec<bool> {
    let mut cell = p.coarse_cell_m as f32;
    let mut surface = lowest_grid(cloud, lo, hi, cell);
    surface.fill_holes();
    let finest = (dtm_cell_m as f32 * 2.0).max(0.2);
    while cell / 2.0 >= finest {
        cell /= 2.0;
        let lowest = lowest_grid(cloud, lo, hi, cell);
        let mut next = lowest.clone();
        for j in 0..next.ny {
            for i in 0..next.nx {
                let v = lowest.get(i, j);
                let (x, y) = lowest.center(i, j);
                let expect = surface.sample(x, y);
                // Accept a lower point freely, a higher one only within a 45° rise of the cell.
                if !(v.is_finite() && v - expect < t + cell) {
                    next.set(i, j, f32::NAN);
                }
            }
        }
        if next.filled_fraction() == 0.0 {
            break;
        }
        next.fill_holes();
        surface = next;
    }
    cloud
        .xyz
        .par_iter()
        .map(|q| (q[2] - surface.sample(q[0], q[1])).abs() < t)
        .collect()
}

/// A TIN vertex: plan position and height (the DTM's and the TIN densification's).
struct Vertex {
    pos: Point2<f64>,
    z: f64,
}

impl HasPosition for Vertex {
    type Scalar = f64;
    fn position(&self) -> Point2<f64> {
        self.pos
    }
}

/// Fills `dtm` by barycentric interpolation of a TIN through one ground point per cell (the
/// point of median height, which stays unbiased on slopes). Returns the share of cells that
/// held ground.
fn tin_dtm(cloud: &Cloud, is_ground: &[bool], dtm: &mut Raster) -> (f64, Vec<bool>) {
    let mut cells: Vec<(usize, u32)> = cloud
        .xyz
        .iter()
        .enumerate()
        .filter(|(i, _)| is_ground[*i])
        .map(|(i, q)| {
            let (a, b) = dtm.index(q[0], q[1]);
            (b * dtm.nx + a, i as u32)
        })
        .collect();
    cells.sort_unstable_by(|x, y| {
        x.0.cmp(&y.0)
            .then(cloud.xyz[x.1 as usize][2].total_cmp(&cloud.xyz[y.1 as usize][2]))
            .then(x.1.cmp(&y.1))
    });
    let mut verts = Vec::new();
    let mut start = 0;
    while start < cells.len() {
        let mut end = start;
        while end < cells.len() && cells[end].0 == cells[start].0 {
            end += 1;
        }
        let q = cloud.xyz[cells[(start + end) / 2].1 as usize];
        verts.push(Vertex {
            pos: Point2::new(q[0] as f64, q[1] as f64),
            z: q[2] as f64,
        });
        start = end;
    }
    let coverage = verts.len() as f64 / dtm.data.len() as f64;
    dtm.data.iter_mut().for_each(|v| *v = f32::NAN);
    if verts.len() >= 3 {
        if let Ok(tin) = DelaunayTriangulation::<Vertex>::bulk_load_stable(verts) {
            let bary = tin.barycentric();
            for j in 0..dtm.ny {
                for i in 0..dtm.nx {
                    let (x, y) = dtm.center(i, j);
                    if let Some(z) =
                        bary.interpolate(|v| v.data().z, Point2::new(x as f64, y as f64))
                    {
                        dtm.set(i, j, z as f32);
                    }
                }
            }
        }
    } else if let Some(v) = verts.first() {
        dtm.data.iter_mut().for_each(|c| *c = v.z as f32);
    }
    let backed = dtm.data.iter().map(|v| v.is_finite()).collect();
    dtm.fill_holes();
    (coverage, backed)
}

/// DSM (highest point per cell, local z) and CHM (highest height above ground per cell).
fn canopy(cloud: &Cloud, hag: &[f32], cell: f32, lo: [f32; 3], hi: [f32; 3]) -> (Raster, Raster) {
    let mut dsm = Raster::covering([lo[0], lo[1]], [hi[0], hi[1]], cell);
    let mut chm = dsm.clone();
    for (q, h) in cloud.xyz.iter().zip(hag) {
        let (i, j) = dsm.index(q[0], q[1]);
        if !(dsm.get(i, j) >= q[2]) {
            dsm.set(i, j, q[2]);
        }
        if !(chm.get(i, j) >= *h) {
            chm.set(i, j, h.max(0.0));
        }
    }
    (dsm, chm)
}

/// The terrain stage: ground points, DTM, DSM, CHM, heights above ground, terrain QC.
pub struct GroundStage;

impl Stage for GroundStage {
    const SPEC: Spec = Spec {
        name: "ground",
        scope: Scope::Tile,
        share: 0.17,
        output: "ground classes, DTM/DSM/CHM, heights above ground, terrain QC",
        merge: Merge::ByCore,
    };
    type Params<'a> = (&'a GroundParams, &'a Survey);
    type Input<'a> = &'a Cloud;
    type Output = Ground;
    type Metrics = GroundMetrics;
    fn run(cloud: &Cloud, (p, s): Self::Params<'_>) -> Result<(Ground, GroundMetrics)> {
        run(cloud, p, s)
    }
}
