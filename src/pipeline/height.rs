//! Tree height from the canopy height model. The stem axis (fitted to the upper half of the
//! stem curve) is extended upwards; the tree top is the CHM peak (a cell no lower than any
//! within `peak_window_m`) nearest to that axis, each peak judged against the axis at the
//! peak's own height and only when no other tree's axis is nearer. This follows leaning
//! stems to their tops and keeps a tree from taking a taller neighbour's top beside it; a
//! tree whose top is hidden under a neighbour's crown cannot be measured from a CHM at all.
//! Without any peak, the highest cell within `search_radius_m` of the axis is used.
use super::dbh::Stem;
use crate::geometry::raster::Raster;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::runner::StageMetrics;
use crate::params::Check;

/// Tree height from the canopy above each stem's extended axis.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct HeightParams {
    /// Fallback radius around the extended axis when no canopy peak is found (m).
    pub search_radius_m: f64,
    /// Largest distance from the extended axis to the tree's top (m).
    pub max_radius_m: f64,
    /// A canopy peak is no lower than any cell within this distance (m).
    pub peak_window_m: f64,
    /// A plot of one tree takes the height of all its points (the `single_tree` preset).
    pub from_whole_cloud: bool,
}

impl Default for HeightParams {
    fn default() -> Self {
        HeightParams { search_radius_m: 0.75, max_radius_m: 2.5, peak_window_m: 0.75, from_whole_cloud: false }
    }
}

impl HeightParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("height.search_radius_m", self.search_radius_m, 0.0, 20.0);
        c.range("height.max_radius_m", self.max_radius_m, 0.0, 50.0);
        c.range("height.peak_window_m", self.peak_window_m, 0.05, 10.0);
    }
}

/// x, y of the axis as linear functions of height: (x0, ax, y0, ay, top of the visible stem).
#[derive(Clone, Copy)]
struct Axis {
    x0: f64,
    ax: f64,
    y0: f64,
    ay: f64,
    visible_top: f64,
}

impl Axis {
    fn of(s: &Stem) -> Axis {
        let top = s.curve.last().map_or(s.dbh.height_m, |c| c.height_m);
        let upper: Vec<(f64, f64, f64)> = s.curve.iter().filter(|c| c.height_m >= top / 2.0).map(|c| (c.height_m, c.x, c.y)).collect();
        let n = upper.len() as f64;
        let hm = upper.iter().map(|p| p.0).sum::<f64>() / n.max(1.0);
        let shh: f64 = upper.iter().map(|p| (p.0 - hm).powi(2)).sum();
        if upper.len() < 2 || shh < 0.25 {
            return Axis { x0: s.x, ax: 0.0, y0: s.y, ay: 0.0, visible_top: top };
        }
        let xm = upper.iter().map(|p| p.1).sum::<f64>() / n;
        let ym = upper.iter().map(|p| p.2).sum::<f64>() / n;
        let ax = upper.iter().map(|p| (p.0 - hm) * (p.1 - xm)).sum::<f64>() / shh;
        let ay = upper.iter().map(|p| (p.0 - hm) * (p.2 - ym)).sum::<f64>() / shh;
        Axis { x0: xm - ax * hm, ax, y0: ym - ay * hm, ay, visible_top: top }
    }

    fn at(&self, h: f64) -> (f64, f64) {
        (self.x0 + self.ax * h, self.y0 + self.ay * h)
    }
}

/// Metrics of the height stage.
#[derive(Clone, Debug, Default, Serialize)]
pub struct HeightMetrics {
    pub trees: usize,
}

impl StageMetrics for HeightMetrics {
    fn points_out(&self) -> usize {
        self.trees
    }
}

/// Height of each stem's tree: from the CHM, or for a plot of one tree the top of all its
/// points (`from_whole_cloud`).
pub fn run(stems: &[Stem], hag: &[f32], chm: &Raster, p: &HeightParams) -> (Vec<f64>, HeightMetrics) {
    let h = if p.from_whole_cloud && stems.len() == 1 { vec![hag.iter().copied().fold(0.0f32, f32::max) as f64] } else { heights(stems, chm, p) };
    let m = HeightMetrics { trees: h.len() };
    (h, m)
}

fn heights(stems: &[Stem], chm: &Raster, p: &HeightParams) -> Vec<f64> {
    let axes: Vec<Axis> = stems.iter().map(Axis::of).collect();
    let w = (p.peak_window_m / chm.cell as f64).round().max(1.0) as i64;
    axes.iter().enumerate().map(|(k, a)| height_of(k, a, &axes, chm, p, w)).collect()
}

/// The CHM peak nearest to the extended axis (each candidate judged at its own height).
fn height_of(k: usize, a: &Axis, axes: &[Axis], chm: &Raster, p: &HeightParams, w: i64) -> f64 {
    let (tx, ty) = a.at(a.visible_top);
    let span = p.max_radius_m + 60.0 * a.ax.hypot(a.ay);
    let (i0, j0) = chm.index((tx - span) as f32, (ty - span) as f32);
    let (i1, j1) = chm.index((tx + span) as f32, (ty + span) as f32);
    let mut best: Option<(f64, f64)> = None; // (distance, height)
    let mut fallback = a.visible_top;
    for j in j0..=j1 {
        for i in i0..=i1 {
            let v = chm.get(i, j) as f64;
            if !(v > a.visible_top) {
                continue;
            }
            let (x, y) = chm.center(i, j);
            let (x, y) = (x as f64, y as f64);
            let (cx, cy) = a.at(v);
            let d = (x - cx).hypot(y - cy);
            if d <= p.search_radius_m {
                fallback = fallback.max(v);
            }
            if d > p.max_radius_m || !is_peak(chm, i, j, v as f32, w) {
                continue;
            }
            let own = axes.iter().enumerate().all(|(o, b)| {
                let (ox, oy) = b.at(v);
                o == k || (x - ox).hypot(y - oy) >= d
            });
            let better = best.is_none_or(|(bd, bv)| d < bd - 1e-9 || ((d - bd).abs() <= 1e-9 && v > bv));
            if own && better {
                best = Some((d, v));
            }
        }
    }
    best.map_or(fallback, |(_, v)| v)
}

/// No cell within `w` cells is higher.
fn is_peak(chm: &Raster, i: usize, j: usize, v: f32, w: i64) -> bool {
    for dj in -w..=w {
        for di in -w..=w {
            let (a, b) = (i as i64 + di, j as i64 + dj);
            if a >= 0 && b >= 0 && (a as usize) < chm.nx && (b as usize) < chm.ny && chm.get(a as usize, b as usize) > v {
                return false;
            }
        }
    }
    true
}
