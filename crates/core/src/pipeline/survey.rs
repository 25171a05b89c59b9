//! The plot's survey: the data-derived figures that stages scale themselves to — the point
//! spacing (noise and isolation radii), the statistics of the outlier filter, the spacing of
//! the stem slice (stem features, DBH inliers, tree models) and how densely the ground is
//! sampled (which ground filter `auto` runs) — measured once per plot and handed to the whole
//! plot or to every tile alike.
//!
//! A stage that measured "the cloud it was given" would give a tile its own figures, and the
//! answer would depend on how the plot is cut. The survey reads small full-density blocks
//! spread evenly over the plot's plan extent: points a tile reads with its own window in the
//! same pass over the files (so tiling costs no second read), and the whole plot selects from
//! memory. Blocks are laid on the extent snapped to whole decimetres, so the scans' header
//! bounds and their points' bounds give the same blocks.
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::cloud::{Cloud, Window};
use crate::geometry::Index;
use crate::params::Params;
use crate::params::check::Check;
use crate::pipeline::clean::{self, StrictFilter};

/// Where the survey looks.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct SurveyParams {
    /// Blocks per side of the grid laid over the plot's plan extent [default: 6]: 36 blocks.
    pub blocks_per_side: usize,
    /// Edge of a block (m) [default: 1.5], at most its grid cell's. Points are measured at a
    /// quarter of the edge or more from the block's sides, their neighbours found in the block:
    /// the quarter must exceed the sparsest scan's spacing (airborne ~0.3 m).
    pub block_m: f64,
    /// Fewest points (after cleaning's subsampling) for a block to be measured [default: 50].
    pub min_block_points: usize,
    /// Points measured per block and figure at most, an even sample [default: 2000].
    pub sample_per_block: usize,
}

impl Default for SurveyParams {
    fn default() -> Self {
        SurveyParams {
            blocks_per_side: 6,
            block_m: 1.5,
            min_block_points: 50,
            sample_per_block: 2000,
        }
    }
}

impl SurveyParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range(
            "survey.blocks_per_side",
            self.blocks_per_side as f64,
            1.0,
            64.0,
        );
        c.range("survey.block_m", self.block_m, 0.2, 50.0);
        c.range(
            "survey.min_block_points",
            self.min_block_points as f64,
            5.0,
            1e6,
        );
        c.range(
            "survey.sample_per_block",
            self.sample_per_block as f64,
            50.0,
            1e6,
        );
    }
}

/// The plot's figures. A figure the blocks cannot give (too few points) is `None`, and the
/// stage then measures its own cloud, as a plot too small to be tiled does anyway.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Survey {
    /// Blocks measured (with `survey.min_block_points` or more).
    pub blocks: usize,
    /// Their points after cleaning's subsampling.
    pub points: usize,
    /// Median nearest-neighbour distance (m).
    pub spacing_m: Option<f32>,
    /// Median points per m² of plan, over the blocks.
    pub points_per_m2: Option<f64>,
    /// Median points per occupied 0.5 m column.
    pub column_points: Option<f64>,
    /// Mean of the mean distance to the `clean.sor_k` nearest neighbours, air points aside (m).
    pub sor_mean_m: Option<f64>,
    /// SD of that distance (m).
    pub sor_sd_m: Option<f64>,
    /// Median nearest-neighbour distance of the stem slice's points that pass the strict
    /// filter, heights taken above each 0.5 m column's low floor (m).
    pub slice_spacing_m: Option<f32>,
}

/// One survey block: a square of the plot's plan (local m), half-open.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Block {
    lo: [f32; 2],
    hi: [f32; 2],
}

impl Block {
    fn holds(&self, q: &[f32; 3]) -> bool {
        q[0] >= self.lo[0] && q[0] < self.hi[0] && q[1] >= self.lo[1] && q[1] < self.hi[1]
    }

    /// At a quarter of the edge or more from every side: its neighbours are in the block.
    fn inner(&self, q: &[f32; 3]) -> bool {
        let m = (self.hi[0] - self.lo[0]) / 4.0;
        q[0] >= self.lo[0] + m
            && q[0] < self.hi[0] - m
            && q[1] >= self.lo[1] + m
            && q[1] < self.hi[1] - m
    }

    /// The block in the frame of `origin`, as the readers take it.
    pub fn window(&self, origin: [f64; 3]) -> Window {
        Window {
            origin,
            lo: self.lo,
            hi: self.hi,
        }
    }
}

/// The survey blocks of a plot spanning `lo..=hi` in plan (local m): one centred in each
/// cell of the grid over the extent snapped outward to whole decimetres.
pub fn blocks(lo: [f32; 2], hi: [f32; 2], p: &SurveyParams) -> Vec<Block> {
    let n = p.blocks_per_side.max(1);
    let snap = |v: f32, f: fn(f64) -> f64| (f(v as f64 * 10.0) / 10.0) as f32;
    let (x0, y0) = (snap(lo[0], f64::floor), snap(lo[1], f64::floor));
    let (x1, y1) = (snap(hi[0], f64::ceil), snap(hi[1], f64::ceil));
    let (dx, dy) = (((x1 - x0) / n as f32), ((y1 - y0) / n as f32));
    let edge = (p.block_m as f32).min(dx).min(dy);
    if !(edge > 0.0) {
        return Vec::new();
    }
    let mut out = Vec::with_capacity(n * n);
    for j in 0..n {
        for i in 0..n {
            let cx = x0 + dx * (i as f32 + 0.5);
            let cy = y0 + dy * (j as f32 + 0.5);
            out.push(Block {
                lo: [cx - edge / 2.0, cy - edge / 2.0],
                hi: [cx + edge / 2.0, cy + edge / 2.0],
            });
        }
    }
    out
}

/// The survey of a plot held in memory: its blocks from its own extent, measured.
pub fn of_cloud(cloud: &Cloud, p: &Params) -> Survey {
    match cloud.bounds() {
        Some((lo, hi)) => measure(cloud, &blocks([lo[0], lo[1]], [hi[0], hi[1]], &p.survey), p),
        None => Survey::default(),
    }
}

/// One block's points, cleaned as the clean stage cleans them (voxel, minimum distance),
/// indexed, with an even sample of its inner points.
struct Sample {
    xyz: Vec<[f32; 3]>,
    index: Index,
    inner: Vec<u32>,
    inner_area_m2: f64,
    block: Block,
}

/// The figures from the points of `cloud` inside `blocks` (others are ignored).
pub fn measure(cloud: &Cloud, blocks: &[Block], p: &Params) -> Survey {
    let mut ids: Vec<Vec<u32>> = vec![Vec::new(); blocks.len()];
    for (i, q) in cloud.xyz.iter().enumerate() {
        if let Some(k) = blocks.iter().position(|b| b.holds(q)) {
            ids[k].push(i as u32);
        }
    }
    let samples: Vec<Sample> = blocks
        .par_iter()
        .zip(ids)
        .filter_map(|(b, ids)| sample(cloud, *b, &ids, p))
        .collect();
    let mut s = Survey {
        blocks: samples.len(),
        points: samples.iter().map(|s| s.xyz.len()).sum(),
        ..Default::default()
    };
    if samples.is_empty() {
        return s;
    }
    s.spacing_m = median_f32(samples.par_iter().flat_map_iter(nearest).collect());
    s.points_per_m2 = median_f64(
        samples
            .iter()
            .map(|b| b.xyz.iter().filter(|q| b.block.inner(q)).count() as f64 / b.inner_area_m2)
            .collect(),
    );
    s.column_points = median_f64(samples.iter().flat_map(columns).collect());
    let spacing = s.spacing_m.unwrap_or(0.0);
    let air = (p.noise.air_radius_m as f32).max(p.noise.air_spacing_factor as f32 * spacing);
    if p.clean.sor_k > 0 {
        let d: Vec<f64> = samples
            .par_iter()
            .flat_map_iter(|b| knn_means(b, p.clean.sor_k, air))
            .collect();
        if !d.is_empty() {
            let n = d.len() as f64;
            let mu = d.iter().sum::<f64>() / n;
            s.sor_mean_m = Some(mu);
            s.sor_sd_m = Some((d.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / n).sqrt());
        }
    }
    let strict = strict_filter(&s, spacing, p);
    s.slice_spacing_m = median_f32(
        samples
            .par_iter()
            .flat_map_iter(|b| slice_nearest(b, &strict, p))
            .collect(),
    );
    s
}

fn sample(cloud: &Cloud, block: Block, ids: &[u32], p: &Params) -> Option<Sample> {
    let mut c = clean::voxel(&cloud.subset(ids), p.clean.voxel_m).ok()?;
    if p.clean.min_distance_m > 0.0 {
        c = clean::min_distance(&c, p.clean.min_distance_m);
    }
    if c.len() < p.survey.min_block_points {
        return None;
    }
    let index = Index::new(&c.xyz)?;
    let inner: Vec<u32> = (0..c.len() as u32)
        .filter(|&i| block.inner(&c.xyz[i as usize]))
        .collect();
    let step = (inner.len() / p.survey.sample_per_block.max(1)).max(1);
    let edge = (block.hi[0] - block.lo[0]) as f64 / 2.0;
    Some(Sample {
        inner: inner.into_iter().step_by(step).collect(),
        xyz: c.xyz,
        index,
        inner_area_m2: (edge * edge).max(1e-6),
        block,
    })
}

/// Nearest-neighbour distances of the block's sampled inner points.
fn nearest(b: &Sample) -> impl Iterator<Item = f32> + '_ {
    b.inner.iter().filter_map(|&i| {
        b.index
            .knn(&b.xyz[i as usize], 2)
            .get(1)
            .map(|r| r.1.sqrt())
    })
}

/// Points per occupied 0.5 m column (columns aligned to the local frame, wholly in the block).
fn columns(b: &Sample) -> Vec<f64> {
    let mut count = std::collections::HashMap::<(i64, i64), u32>::new();
    let cell = |v: f32| (v / 0.5).floor() as i64;
    let (i0, j0) = (cell(b.block.lo[0]) + 1, cell(b.block.lo[1]) + 1);
    let (i1, j1) = (cell(b.block.hi[0]) - 1, cell(b.block.hi[1]) - 1);
    for q in &b.xyz {
        let (i, j) = (cell(q[0]), cell(q[1]));
        if (i0..=i1).contains(&i) && (j0..=j1).contains(&j) {
            *count.entry((i, j)).or_default() += 1;
        }
    }
    count.into_values().map(f64::from).collect()
}

/// Mean distances to the `k` nearest neighbours of the sampled inner points that are not air
/// points (a neighbour within `air` m).
fn knn_means(b: &Sample, k: usize, air: f32) -> impl Iterator<Item = f64> + '_ {
    b.inner.iter().filter_map(move |&i| {
        let nn = b.index.knn(&b.xyz[i as usize], k + 1);
        let near = nn.get(1).is_some_and(|r| r.1 <= air * air);
        near.then(|| clean::mean_distance(&nn, k))
    })
}

/// The strict filter the clean stage will build from these figures.
fn strict_filter(s: &Survey, spacing: f32, p: &Params) -> StrictFilter {
    let c = &p.clean;
    let mut f = StrictFilter::default();
    if c.isolated_radius_m > 0.0 && c.isolated_min_neighbours > 0 {
        let r = (c.isolated_radius_m as f32).max(c.isolated_spacing_factor as f32 * spacing);
        f.isolated = Some((r, c.isolated_min_neighbours));
    }
    if let (Some(mu), Some(sd), true) = (s.sor_mean_m, s.sor_sd_m, c.sor_k > 0 && c.sor_sigma > 0.0)
    {
        f.sor = Some((c.sor_k, mu + c.sor_sigma * sd));
    }
    f
}

/// Nearest-neighbour distances of the block's inner stem-slice points that pass `strict`:
/// heights above the low floor (5th percentile) of each 0.5 m column.
fn slice_nearest<'a>(
    b: &'a Sample,
    strict: &'a StrictFilter,
    p: &Params,
) -> impl Iterator<Item = f32> + 'a {
    let key = |q: &[f32; 3]| ((q[0] / 0.5).floor() as i64, (q[1] / 0.5).floor() as i64);
    let mut zs = std::collections::HashMap::<(i64, i64), Vec<f32>>::new();
    for q in &b.xyz {
        zs.entry(key(q)).or_default().push(q[2]);
    }
    let floors: std::collections::HashMap<(i64, i64), f32> = zs
        .into_iter()
        .map(|(k, mut z)| {
            let at = z.len() / 20;
            (k, *z.select_nth_unstable_by(at, f32::total_cmp).1)
        })
        .collect();
    let (lo, hi) = (p.stems.slice_min_m as f32, p.stems.slice_max_m as f32);
    let slice: Vec<u32> = (0..b.xyz.len() as u32)
        .filter(|&i| {
            let q = &b.xyz[i as usize];
            let h = q[2] - floors.get(&key(q)).copied().unwrap_or(q[2]);
            b.block.inner(q) && (lo..=hi).contains(&h)
        })
        .collect();
    let step = (slice.len() / p.survey.sample_per_block.max(1)).max(1);
    slice.into_iter().step_by(step).filter_map(move |i| {
        let q = &b.xyz[i as usize];
        let nn = b.index.knn(q, strict.k().max(2));
        strict
            .passes(&nn)
            .then(|| nn.get(1).map(|r| r.1.sqrt()))
            .flatten()
    })
}

fn median_f32(mut d: Vec<f32>) -> Option<f32> {
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    Some(*d.select_nth_unstable_by(mid, f32::total_cmp).1)
}

fn median_f64(mut d: Vec<f64>) -> Option<f64> {
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    Some(*d.select_nth_unstable_by(mid, f64::total_cmp).1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_are_the_same_for_header_and_point_bounds() {
        let p = SurveyParams::default();
        let a = blocks([0.0001, 0.02], [59.9999, 40.03], &p);
        let b = blocks([0.00012, 0.0201], [59.99988, 40.0299], &p);
        assert_eq!(a, b);
        assert_eq!(a.len(), 36);
        assert!(a.iter().all(|b| (b.hi[0] - b.lo[0] - 1.5).abs() < 1e-4));
    }

    #[test]
    fn a_plane_sampled_at_2_cm_has_a_2_cm_spacing() {
        let mut pts = Vec::new();
        for i in 0..500 {
            for j in 0..500 {
                pts.push([i as f64 * 0.02, j as f64 * 0.02, 0.1 * i as f64 * 0.02]);
            }
        }
        let cloud = Cloud::from_world(&pts, 0);
        let s = of_cloud(&cloud, &Params::default());
        assert_eq!(s.blocks, 36);
        let sp = s.spacing_m.expect("spacing");
        assert!((sp - 0.02).abs() < 0.001, "{sp}");
        let d = s.points_per_m2.expect("density");
        assert!((d - 2500.0).abs() < 100.0, "{d}");
        assert!(
            s.slice_spacing_m.is_none(),
            "a bare plane has no stem slice"
        );
    }
}
