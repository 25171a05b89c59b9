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
use serde::{Deserialize, Serialize};

use crate::cloud::Window;
use crate::params::check::Check;

pub mod measure;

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
    /// Mean points per m² over every block holding any point, as read (an airborne plot's
    /// blocks hold too few points to be measured, and it still has a density: the crown
    /// stage's raster cell follows it).
    #[serde(default)]
    pub read_points_per_m2: Option<f64>,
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

    fn area_m2(&self) -> f64 {
        ((self.hi[0] - self.lo[0]) * (self.hi[1] - self.lo[1])).max(1e-6) as f64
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
pub fn blocks(lo: [f32; 2], hi: [f32; 2], points: usize, p: &SurveyParams) -> Vec<Block> {
    let n = p.blocks_per_side.max(1);
    let snap = |v: f32, f: fn(f64) -> f64| (f(v as f64 * 10.0) / 10.0) as f32;
    let (x0, y0) = (snap(lo[0], f64::floor), snap(lo[1], f64::floor));
    let (x1, y1) = (snap(hi[0], f64::ceil), snap(hi[1], f64::ceil));
    let (dx, dy) = (((x1 - x0) / n as f32), ((y1 - y0) / n as f32));
    // A sparse plot's blocks are wider: twice the points a block needs on average, the
    // edge rounded up to half metres (the headers' count and the cloud's give one edge).
    let density = points as f64 / (((x1 - x0) * (y1 - y0)) as f64).max(1e-6);
    let need = (2.0 * p.min_block_points as f64 / density.max(1e-9)).sqrt();
    let need = ((need * 2.0).ceil() / 2.0) as f32;
    let edge = (p.block_m as f32).max(need).min(dx).min(dy);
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_are_the_same_for_header_and_point_bounds() {
        let p = SurveyParams::default();
        let a = blocks([0.0001, 0.02], [59.9999, 40.03], 2_400_000, &p);
        let b = blocks([0.00012, 0.0201], [59.99988, 40.0299], 2_400_000, &p);
        assert_eq!(a, b);
        assert_eq!(a.len(), 36);
        assert!(a.iter().all(|b| (b.hi[0] - b.lo[0] - 1.5).abs() < 1e-4));
        // An airborne plot of 2 points per m²: blocks of 7.5 m hold 112 points.
        let c = blocks([0.0, 0.0], [200.0, 200.0], 80_000, &p);
        assert!(
            c.iter().all(|b| (b.hi[0] - b.lo[0] - 7.5).abs() < 1e-4),
            "{:?}",
            c[0]
        );
    }
}
