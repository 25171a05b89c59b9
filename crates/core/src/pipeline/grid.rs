//! Area-based lidar metrics: the returns' heights above ground summarised on a regular grid
//! (20 m cells by default, the size of the plots an area-based model is calibrated on) and
//! over given footprints (the calibration plots), the predictors of `area::model`.
//!
//! Per cell or footprint, after Næsset (2002) and the carbon guide's list: mean, maximum,
//! standard deviation and coefficient of variation of the canopy returns' heights (those above
//! `cover_m`), their percentiles p25–p95, canopy cover (the share of all returns above
//! `cover_m`; the cloud holds no return numbers, so all returns, not first returns only), and
//! the vertical complexity index of van Ewijk et al. (2011) (the entropy of the canopy
//! returns over 1 m height bins, divided by the log of the bin count). `coverage` is the share
//! of the cell's 1 m squares holding a return: a cell at the edge of the flight is part
//! empty, and its metrics say less.
//!
//! Cells lie on multiples of `cell_m` in the plot's CRS (not its local frame), so the cells of
//! any tile, of any run over the same coordinates, are the same cells. A tile keeps the cells
//! whose centre lies in its core, and the footprints whose centre does (its buffer must reach
//! half a cell and a footprint's radius: `tlscarbon area` widens it).
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

use crate::cloud::Cloud;
use crate::error::Result;
use crate::params::check::Check;
use crate::pipeline::crowns::CrownsWhen;
use crate::pipeline::stage::{Merge, Scope, Spec, Stage, StageMetrics};
use crate::plot::Geometry;

/// A named footprint whose metrics are computed beside the cells.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Footprint {
    /// Its name (a calibration plot's).
    pub name: String,
    /// Its outline, in the plot's CRS (not the local frame).
    pub geometry: Geometry,
}

/// Grid metrics (`params.grid`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct GridParams {
    /// When the metrics are computed (default `auto`: UAV and airborne plots, as crowns).
    pub when: CrownsWhen,
    /// Cell size (m; default 20). Cells lie on its multiples in the plot's CRS.
    pub cell_m: f64,
    /// Returns above this height are canopy: cover counts them, the height metrics use them
    /// (m; default 2).
    pub cover_m: f64,
    /// A cell or footprint with fewer returns has no metrics (default 20).
    pub min_returns: usize,
    /// Footprints whose metrics are also computed (the area's calibration plots; `tlscarbon
    /// area` sets them; default none).
    pub footprints: Vec<Footprint>,
}

impl Default for GridParams {
    fn default() -> Self {
        GridParams {
            when: CrownsWhen::Auto,
            cell_m: 20.0,
            cover_m: 2.0,
            min_returns: 20,
            footprints: Vec::new(),
        }
    }
}

impl GridParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("grid.cell_m", self.cell_m, 1.0, 1000.0);
        c.holds(
            self.cell_m.fract() == 0.0,
            "grid.cell_m must be whole metres (cells lie on its multiples in the CRS)",
        );
        c.range("grid.cover_m", self.cover_m, 0.0, 50.0);
        c.count("grid.min_returns", self.min_returns, 1, 1_000_000);
        c.holds(
            self.footprints.len() <= 10_000,
            "grid.footprints holds at most 10000 footprints",
        );
    }

    /// Whether the metrics are computed on a plot of `sensor`.
    pub fn runs(&self, sensor: crate::plot::Sensor) -> bool {
        self.when.runs(sensor)
    }
}

/// The lidar metrics of one cell or footprint (heights above ground, m).
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Metrics {
    /// Returns.
    pub returns: usize,
    /// Returns above `cover_m`.
    pub canopy_returns: usize,
    /// Mean height of the canopy returns.
    pub mean_m: f64,
    /// Highest return.
    pub max_m: f64,
    /// Standard deviation of the canopy returns' heights.
    pub sd_m: f64,
    /// Their coefficient of variation.
    pub cv: f64,
    /// Height percentiles of the canopy returns.
    pub p25_m: f64,
    /// 50th percentile.
    pub p50_m: f64,
    /// 75th percentile.
    pub p75_m: f64,
    /// 90th percentile.
    pub p90_m: f64,
    /// 95th percentile.
    pub p95_m: f64,
    /// Share of the returns above `cover_m`.
    pub cover: f64,
    /// Vertical complexity index (0 all in one metre, 1 even over the height).
    pub vci: f64,
    /// Share of the footprint's 1 m squares holding a return.
    pub coverage: f64,
}

/// One grid cell (its centre in the plot's CRS) and its metrics.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Cell {
    /// Centre east (CRS m).
    pub x: f64,
    /// Centre north (CRS m).
    pub y: f64,
    /// Its metrics.
    #[serde(flatten)]
    pub metrics: Metrics,
}

/// A footprint's metrics.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FootprintMetrics {
    /// The footprint's name.
    pub name: String,
    /// Its centre (CRS m): the tile whose core holds it keeps it.
    pub center: [f64; 2],
    /// Its metrics (`None`: fewer returns than `grid.min_returns`).
    pub metrics: Option<Metrics>,
}

/// The grid of a cloud.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Grid {
    /// Cells holding `min_returns` returns, south to north then west to east.
    pub cells: Vec<Cell>,
    /// The footprints, in the order asked.
    pub footprints: Vec<FootprintMetrics>,
}

/// What the stage reports.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GridMetrics {
    /// Cell size (m).
    pub cell_m: f64,
    /// Cells with metrics.
    pub cells: usize,
    /// Footprints with metrics.
    pub footprints: usize,
}

impl StageMetrics for GridMetrics {
    fn points_out(&self) -> usize {
        self.cells
    }
}

/// The grid stage.
pub struct GridStage;

impl Stage for GridStage {
    const SPEC: Spec = Spec {
        name: "grid",
        scope: Scope::Tile,
        share: 0.01,
        output: "area-based lidar metrics on a grid in the CRS and over given footprints",
        merge: Merge::ByCore,
    };
    type Params<'a> = &'a GridParams;
    type Input<'a> = (&'a Cloud, &'a [f32]);
    type Output = Grid;
    type Metrics = GridMetrics;
    fn run((cloud, hag): Self::Input<'_>, p: &GridParams) -> Result<(Grid, GridMetrics)> {
        let grid = run(cloud, hag, p);
        let m = GridMetrics {
            cell_m: p.cell_m,
            cells: grid.cells.len(),
            footprints: grid
                .footprints
                .iter()
                .filter(|f| f.metrics.is_some())
                .count(),
        };
        Ok((grid, m))
    }
}

/// Heights and 1 m squares of one cell or footprint.
#[derive(Default)]
struct Bin {
    heights: Vec<f32>,
    squares: std::collections::HashSet<(i64, i64)>,
}

impl Bin {
    fn add(&mut self, x: f64, y: f64, h: f32) {
        self.heights.push(h);
        self.squares.insert((x.floor() as i64, y.floor() as i64));
    }
}

/// The cells and footprints of `cloud` (heights above ground `hag`; NaN: not ground-normalised).
pub fn run(cloud: &Cloud, hag: &[f32], p: &GridParams) -> Grid {
    let cell = p.cell_m;
    let mut bins: HashMap<(i64, i64), Bin> = HashMap::new();
    let mut feet: Vec<Bin> = p.footprints.iter().map(|_| Bin::default()).collect();
    let boxes: Vec<([f64; 2], [f64; 2])> = p.footprints.iter().map(|f| bbox(&f.geometry)).collect();
    for (k, &h) in hag.iter().enumerate() {
        if !h.is_finite() {
            continue;
        }
        let [x, y, _] = cloud.world(k);
        let h = h.max(0.0);
        let key = ((x / cell).floor() as i64, (y / cell).floor() as i64);
        bins.entry(key).or_default().add(x, y, h);
        for (j, (lo, hi)) in boxes.iter().enumerate() {
            if x >= lo[0]
                && x <= hi[0]
                && y >= lo[1]
                && y <= hi[1]
                && p.footprints[j].geometry.contains(x, y)
            {
                feet[j].add(x, y, h);
            }
        }
    }
    let squares = (cell * cell).max(1.0);
    let mut cells: Vec<Cell> = bins
        .into_iter()
        .filter_map(|((i, j), mut b)| {
            let metrics = describe(&mut b.heights, b.squares.len() as f64 / squares, p)?;
            let (x, y) = ((i as f64 + 0.5) * cell, (j as f64 + 0.5) * cell);
            Some(Cell { x, y, metrics })
        })
        .collect();
    cells.sort_by(|a, b| a.y.total_cmp(&b.y).then(a.x.total_cmp(&b.x)));
    let footprints = p
        .footprints
        .iter()
        .zip(feet)
        .map(|(f, mut b)| {
            let area = f.geometry.area_ha() * 1e4;
            let coverage = (b.squares.len() as f64 / area.max(1.0)).min(1.0);
            FootprintMetrics {
                name: f.name.clone(),
                center: center(&f.geometry),
                metrics: describe(&mut b.heights, coverage, p),
            }
        })
        .collect();
    Grid { cells, footprints }
}

/// A footprint's plan box (CRS m).
fn bbox(g: &Geometry) -> ([f64; 2], [f64; 2]) {
    let o = g.outline();
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    for q in o {
        for a in 0..2 {
            lo[a] = lo[a].min(q[a]);
            hi[a] = hi[a].max(q[a]);
        }
    }
    (lo, hi)
}

/// A footprint's centre: the circle's, or the polygon's vertex mean.
pub fn center(g: &Geometry) -> [f64; 2] {
    match g {
        Geometry::Circle { center, .. } => *center,
        Geometry::Polygon { polygon } => {
            let n = polygon.len().max(1) as f64;
            let s = polygon
                .iter()
                .fold([0.0, 0.0], |a, q| [a[0] + q[0], a[1] + q[1]]);
            [s[0] / n, s[1] / n]
        }
    }
}

/// The metrics of one set of heights (module doc), `None` below `min_returns`.
pub fn describe(heights: &mut [f32], coverage: f64, p: &GridParams) -> Option<Metrics> {
    if heights.len() < p.min_returns {
        return None;
    }
    let cover_m = p.cover_m as f32;
    let returns = heights.len();
    heights.sort_by(f32::total_cmp);
    let above = heights.partition_point(|h| *h <= cover_m);
    let canopy = &heights[above..];
    let max_m = heights[returns - 1] as f64;
    let mut m = Metrics {
        returns,
        canopy_returns: canopy.len(),
        max_m,
        cover: canopy.len() as f64 / returns as f64,
        coverage: coverage.min(1.0),
        ..Default::default()
    };
    if canopy.is_empty() {
        return Some(m);
    }
    let n = canopy.len() as f64;
    let mean = canopy.iter().map(|h| *h as f64).sum::<f64>() / n;
    let var = canopy
        .iter()
        .map(|h| (*h as f64 - mean).powi(2))
        .sum::<f64>()
        / n;
    let q = |f: f64| canopy[((f * (n - 1.0)).round() as usize).min(canopy.len() - 1)] as f64;
    m.mean_m = mean;
    m.sd_m = var.sqrt();
    m.cv = if mean > 0.0 { var.sqrt() / mean } else { 0.0 };
    (m.p25_m, m.p50_m, m.p75_m, m.p90_m, m.p95_m) = (q(0.25), q(0.5), q(0.75), q(0.9), q(0.95));
    m.vci = vci(canopy, max_m);
    Some(m)
}

/// Van Ewijk et al. (2011)'s vertical complexity index over 1 m bins up to the top.
fn vci(canopy: &[f32], top: f64) -> f64 {
    let bins = top.ceil().max(2.0) as usize;
    let mut count = vec![0usize; bins];
    for h in canopy {
        count[((*h as f64).floor() as usize).min(bins - 1)] += 1;
    }
    let n = canopy.len() as f64;
    let h: f64 = count
        .iter()
        .filter(|c| **c > 0)
        .map(|c| {
            let p = *c as f64 / n;
            -p * p.ln()
        })
        .sum();
    h / (bins as f64).ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_of_known_heights() {
        let p = GridParams::default();
        // 50 ground returns, 50 canopy returns at 10.5 … 19.5 m (five per metre).
        let mut h: Vec<f32> = (0..50).map(|_| 0.1).collect();
        h.extend((0..50).map(|k| 10.5 + (k / 5) as f32));
        let m = describe(&mut h, 1.0, &p).unwrap_or_default();
        assert_eq!((m.returns, m.canopy_returns), (100, 50));
        assert!((m.cover - 0.5).abs() < 1e-12);
        assert!((m.mean_m - 15.0).abs() < 1e-6 && (m.max_m - 19.5).abs() < 1e-6);
        assert!((m.p50_m - 15.5).abs() < 1e-6 || (m.p50_m - 14.5).abs() < 1e-6);
        // Ten filled bins of twenty: ln 10 / ln 20.
        assert!((m.vci - 10f64.ln() / 20f64.ln()).abs() < 1e-9, "{}", m.vci);
        assert!(describe(&mut h[..10], 1.0, &p).is_none());
    }

    #[test]
    fn cells_lie_on_the_crs_grid_whatever_the_origin() {
        let pts: Vec<[f64; 3]> = (0..4000)
            .map(|k| {
                [
                    500_003.0 + (k % 60) as f64,
                    4_000_001.0 + (k / 60) as f64 * 0.5,
                    10.0,
                ]
            })
            .collect();
        let cloud = Cloud::from_world(&pts, 0);
        let hag = vec![5.0f32; pts.len()];
        let p = GridParams {
            min_returns: 1,
            footprints: vec![Footprint {
                name: "a".into(),
                geometry: Geometry::Circle {
                    center: [500_020.0, 4_000_010.0],
                    radius_m: 5.0,
                },
            }],
            ..Default::default()
        };
        let g = run(&cloud, &hag, &p);
        assert!(
            g.cells
                .iter()
                .all(|c| ((c.x - 10.0) / 20.0).fract() == 0.0
                    && ((c.y - 10.0) / 20.0).fract() == 0.0)
        );
        assert_eq!(g.cells[0].x, 500_010.0);
        let f = g.footprints[0].metrics.unwrap_or_default();
        // Points every 1 m × 0.5 m: about 2 per m² over 78.5 m².
        assert!((140..=175).contains(&f.returns), "{}", f.returns);
        assert!((f.mean_m - 5.0).abs() < 1e-6 && f.cover == 1.0);
    }
}
