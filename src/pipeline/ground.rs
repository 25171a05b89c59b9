//! Ground filtering (cloth simulation, Zhang et al. 2016; or a hierarchical lowest-point TIN
//! densification), DTM raster from a TIN of ground points (spade), heights above ground,
//! DSM and canopy height model.
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;
use spade::{DelaunayTriangulation, FloatTriangulation, HasPosition, Point2};

use crate::geometry::raster::Raster;
use crate::cloud::Cloud;
use crate::error::{Error, Result};
use super::runner::StageMetrics;
use crate::params::Check;

/// Which ground filter runs, each with its own parameters (`"method"` names it).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(tag = "method", rename_all = "snake_case")]
pub enum GroundFilter {
    /// Cloth simulation filter (Zhang et al. 2016).
    Csf(CsfParams),
    /// Hierarchical lowest-point grid with TIN densification.
    Hierarchical(HierarchicalParams),
}

impl Default for GroundFilter {
    fn default() -> Self {
        GroundFilter::Csf(CsfParams::default())
    }
}

/// Cloth simulation: the cloud turned upside down, a cloth falls onto it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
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
}

impl Default for CsfParams {
    fn default() -> Self {
        CsfParams { cloth_resolution_m: 0.5, rigidness: 2, time_step: 0.65, iterations: 500, slope_smooth: true }
    }
}

/// Hierarchical lowest points: a coarse grid's lowest points, densified by ever finer grids.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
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
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct GroundParams {
    pub filter: GroundFilter,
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
}

impl Default for GroundParams {
    fn default() -> Self {
        GroundParams { filter: GroundFilter::default(), class_threshold_m: 0.25, dtm_cell_m: 0.25, dsm_cell_m: 0.25, stem_base_fallback: false, fallback_coverage: 0.3 }
    }
}

impl GroundParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        match &self.filter {
            GroundFilter::Csf(p) => {
                c.range("ground.filter.cloth_resolution_m", p.cloth_resolution_m, 0.05, 10.0);
                c.count("ground.filter.rigidness", p.rigidness as usize, 1, 3);
                c.range("ground.filter.time_step", p.time_step, 0.01, 2.0);
                c.count("ground.filter.iterations", p.iterations as usize, 1, 10_000);
            }
            GroundFilter::Hierarchical(p) => c.range("ground.filter.coarse_cell_m", p.coarse_cell_m, 0.2, 100.0),
        }
        c.range("ground.class_threshold_m", self.class_threshold_m, 0.01, 5.0);
        c.range("ground.dtm_cell_m", self.dtm_cell_m, 0.01, 10.0);
        c.range("ground.dsm_cell_m", self.dsm_cell_m, 0.01, 10.0);
        c.range("ground.fallback_coverage", self.fallback_coverage, 0.0, 1.0);
    }
}

/// Largest raster (cells) a plot may need: 4 × 10⁸ cells of f32 is 1.6 GB.
const MAX_CELLS: f64 = 4e8;

pub struct Ground {
    /// Area of the convex hull of the ground points (m²): the plot area when no geometry is given.
    pub ground_hull_m2: f64,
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
}

pub fn run(cloud: &Cloud, p: &GroundParams) -> Result<(Ground, GroundMetrics)> {
    let (lo, hi) = cloud.bounds().ok_or_else(|| Error::stage("ground", "empty cloud"))?;
    let cloth = match &p.filter {
        GroundFilter::Csf(c) => c.cloth_resolution_m,
        GroundFilter::Hierarchical(_) => f64::INFINITY,
    };
    let finest = cloth.min(p.dtm_cell_m).min(p.dsm_cell_m);
    let cells = ((hi[0] - lo[0]) as f64 / finest + 3.0) * ((hi[1] - lo[1]) as f64 / finest + 3.0);
    if cells > MAX_CELLS {
        return Err(Error::stage("ground", format!("the cloud spans {:.0} × {:.0} m: too many raster cells at {finest} m; split the plot or raise the cell sizes", hi[0] - lo[0], hi[1] - lo[1])));
    }
    let mut metrics = GroundMetrics::default();
    let t = p.class_threshold_m as f32;
    let mut is_ground = match &p.filter {
        GroundFilter::Csf(c) => {
            metrics.method = "csf".into();
            let (g, it) = csf(cloud, c, t, lo, hi);
            metrics.cloth_iterations = it;
            g
        }
        GroundFilter::Hierarchical(h) => {
            metrics.method = "hierarchical".into();
            hierarchical(cloud, h, t, p.dtm_cell_m, lo, hi)
        }
    };
    let mut dtm = Raster::covering([lo[0], lo[1]], [hi[0], hi[1]], p.dtm_cell_m as f32);
    let coverage = tin_dtm(cloud, &is_ground, &mut dtm);
    metrics.dtm_coverage = coverage;
    if p.stem_base_fallback && coverage < p.fallback_coverage {
        // A segmented tree without terrain: the stem base is the ground.
        let base = low_percentile(cloud, 0.002);
        dtm.data.iter_mut().for_each(|v| *v = base);
        is_ground = cloud.xyz.iter().map(|q| q[2] - base < p.class_threshold_m as f32).collect();
        metrics.flat_base = true;
    }
    metrics.ground_points = is_ground.iter().filter(|g| **g).count();
    if metrics.ground_points == 0 {
        return Err(Error::stage("ground", "no ground points found"));
    }
    let hag: Vec<f32> = cloud.xyz.par_iter().map(|q| q[2] - dtm.sample(q[0], q[1])).collect();
    let (dsm, chm) = canopy(cloud, &hag, p.dsm_cell_m as f32, lo, hi);
    let ground_hull_m2 = ground_hull(cloud, &is_ground);
    drop(is_ground);
    Ok((Ground { ground_hull_m2, hag, dtm, dsm, chm }, metrics))
}

/// Hull area of the ground points, a million at a time (the hull of the chunks' hull vertices
/// is the hull of all), so no copy of all ground points is ever held.
fn ground_hull(cloud: &Cloud, is_ground: &[bool]) -> f64 {
    let mut vertices: Vec<(f64, f64)> = Vec::new();
    for (xyz, g) in cloud.xyz.chunks(1 << 20).zip(is_ground.chunks(1 << 20)) {
        let mut pts: Vec<(f64, f64)> = xyz.iter().zip(g).filter(|(_, g)| **g).map(|(p, _)| (p[0] as f64, p[1] as f64)).collect();
        vertices.extend(crate::geometry::hull::hull(&mut pts));
    }
    crate::geometry::hull::hull_area(&mut vertices)
}

fn low_percentile(cloud: &Cloud, q: f64) -> f32 {
    let mut z: Vec<f32> = cloud.xyz.iter().map(|p| p[2]).collect();
    let k = ((z.len() as f64 * q) as usize).min(z.len() - 1);
    let (_, v, _) = z.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *v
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

/// Cloth simulation on the upside-down cloud. Returns the ground mask and iterations used.
fn csf(cloud: &Cloud, p: &CsfParams, t: f32, lo: [f32; 3], hi: [f32; 3]) -> (Vec<bool>, u32) {
    let cell = p.cloth_resolution_m as f32;
    let mut floor = lowest_grid(cloud, lo, hi, cell);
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
    let cloth = Raster { data: pos.iter().map(|v| -v).collect(), ..floor };
    let ground = cloud.xyz.par_iter().map(|q| (q[2] - cloth.sample(q[0], q[1])).abs() < t).collect();
    (ground, it)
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
fn smooth_slopes(pos: &mut [f32], movable: &mut [bool], target: &[f32], nx: usize, ny: usize, cell: f32) {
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
                let near_fixed = [(-1i64, 0i64), (1, 0), (0, -1), (0, 1)].iter().any(|(di, dj)| {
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
fn hierarchical(cloud: &Cloud, p: &HierarchicalParams, t: f32, dtm_cell_m: f64, lo: [f32; 3], hi: [f32; 3]) -> Vec<bool> {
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
    cloud.xyz.par_iter().map(|q| (q[2] - surface.sample(q[0], q[1])).abs() < t).collect()
}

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
fn tin_dtm(cloud: &Cloud, is_ground: &[bool], dtm: &mut Raster) -> f64 {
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
        x.0.cmp(&y.0).then(cloud.xyz[x.1 as usize][2].total_cmp(&cloud.xyz[y.1 as usize][2])).then(x.1.cmp(&y.1))
    });
    let mut verts = Vec::new();
    let mut start = 0;
    while start < cells.len() {
        let mut end = start;
        while end < cells.len() && cells[end].0 == cells[start].0 {
            end += 1;
        }
        let q = cloud.xyz[cells[(start + end) / 2].1 as usize];
        verts.push(Vertex { pos: Point2::new(q[0] as f64, q[1] as f64), z: q[2] as f64 });
        start = end;
    }
    let coverage = verts.len() as f64 / dtm.data.len() as f64;
    if verts.len() >= 3 {
        if let Ok(tin) = DelaunayTriangulation::<Vertex>::bulk_load_stable(verts) {
            let bary = tin.barycentric();
            for j in 0..dtm.ny {
                for i in 0..dtm.nx {
                    let (x, y) = dtm.center(i, j);
                    if let Some(z) = bary.interpolate(|v| v.data().z, Point2::new(x as f64, y as f64)) {
                        dtm.set(i, j, z as f32);
                    }
                }
            }
        }
    } else if let Some(v) = verts.first() {
        dtm.data.iter_mut().for_each(|c| *c = v.z as f32);
    }
    dtm.fill_holes();
    coverage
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
