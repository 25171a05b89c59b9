//! Tree height from the tree's own points: the highest of the points the segmentation gave it
//! that has several of them just below (one stray point above a crown cannot be the top) and
//! lies within `max_radius_m` of its extended axis (a neighbour's crown piece given to it by
//! the segmentation cannot either), above the DTM at its stem base. An understory tree under a
//! neighbour's crown gets its own top, which no canopy model can see. Flags: `top_occluded`
//! where the tree's top touches another tree's points (the crowns merge, the split between
//! them is uncertain: the tree's own canopy peak decides when it has one),
//! `height_from_chm` where the tree has too few points of its own.
//!
//! The canopy-model fallback: the stem axis (fitted to the upper half of the stem curve) is
//! extended upwards; the top is the CHM peak (a cell no lower than any within
//! `peak_window_m`) nearest to that axis, each peak judged against the axis at the peak's own
//! height and only when no other tree's axis is nearer. Without any peak, the highest cell
//! within `search_radius_m` of the axis is used.
use std::collections::HashMap;

use rayon::prelude::*;

use super::dbh::Stem;
use super::flag::Flag;
use crate::cloud::Cloud;
use crate::geometry::raster::Raster;
use crate::geometry::voxel::VoxelKey;
use serde::{Deserialize, Serialize};

use super::sight::{SightParams, StationSource, Stations, View};
use super::stage::StageMetrics;
use super::stage::{Merge, Scope, Spec, Stage};
use crate::params::check::Check;

/// Tree height: the top of each tree's own points, the canopy above its extended axis as the
/// fallback.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct HeightParams {
    /// Fallback radius around the extended axis when no canopy peak is found (m).
    pub search_radius_m: f64,
    /// Largest distance from the extended axis to the tree's top, own point or canopy peak (m).
    pub max_radius_m: f64,
    /// A canopy peak is no lower than any cell within this distance (m).
    pub peak_window_m: f64,
    /// A plot of one tree takes the height of all its points (the `single_tree` preset).
    pub from_whole_cloud: bool,
    /// Heights from each tree's own segmented points (the CHM only as a fallback).
    pub from_own_points: bool,
    /// Cell of the top search (m): the top has `top_min_points - 1` of the tree's points
    /// below it within one cell across and `top_depth_cells` cells down.
    pub top_voxel_m: f64,
    /// Points (the top among them) a tree's top needs within its support (count).
    pub top_min_points: usize,
    /// Depth of a top's support below it, in top cells (`top_voxel_m`): a crown's sparse apex
    /// has its points within a metre below, a stray point above the crown none.
    pub top_depth_cells: f64,
    /// The stem axis is fitted to the sections from this share of the visible stem's top
    /// upwards (fraction): the upper stem leans as the crown does, the butt flares.
    pub axis_from_share: f64,
    /// Another tree's points within this distance of the top mark it `top_occluded` (m).
    pub merge_distance_m: f64,
    /// Whether a scanner saw the space above each top (`top_unseen` where none did).
    pub sight: SightParams,
}

impl Default for HeightParams {
    fn default() -> Self {
        HeightParams {
            search_radius_m: 0.75,
            max_radius_m: 2.5,
            peak_window_m: 0.75,
            from_whole_cloud: false,
            from_own_points: true,
            top_voxel_m: 0.25,
            top_min_points: 3,
            top_depth_cells: 4.0,
            axis_from_share: 0.5,
            merge_distance_m: 0.5,
            sight: SightParams::default(),
        }
    }
}

impl HeightParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("height.search_radius_m", self.search_radius_m, 0.0, 20.0);
        c.range("height.max_radius_m", self.max_radius_m, 0.0, 50.0);
        c.range("height.peak_window_m", self.peak_window_m, 0.05, 10.0);
        c.range("height.top_voxel_m", self.top_voxel_m, 0.01, 5.0);
        c.count("height.top_min_points", self.top_min_points, 1, 10_000);
        c.range("height.top_depth_cells", self.top_depth_cells, 0.5, 100.0);
        c.range("height.axis_from_share", self.axis_from_share, 0.0, 1.0);
        c.range("height.merge_distance_m", self.merge_distance_m, 0.01, 10.0);
        self.sight.validate(c);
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
    /// The axis through the sections from `from_share` of the visible top upwards.
    fn of(s: &Stem, from_share: f64) -> Axis {
        let top = s.curve.last().map_or(s.dbh.height_m, |c| c.height_m);
        let upper: Vec<(f64, f64, f64)> = s
            .curve
            .iter()
            .filter(|c| c.height_m >= top * from_share)
            .map(|c| (c.height_m, c.x, c.y))
            .collect();
        let n = upper.len() as f64;
        let hm = upper.iter().map(|p| p.0).sum::<f64>() / n.max(1.0);
        let shh: f64 = upper.iter().map(|p| (p.0 - hm).powi(2)).sum();
        if upper.len() < 2 || shh < 0.25 {
            return Axis {
                x0: s.x,
                ax: 0.0,
                y0: s.y,
                ay: 0.0,
                visible_top: top,
            };
        }
        let xm = upper.iter().map(|p| p.1).sum::<f64>() / n;
        let ym = upper.iter().map(|p| p.2).sum::<f64>() / n;
        let ax = upper.iter().map(|p| (p.0 - hm) * (p.1 - xm)).sum::<f64>() / shh;
        let ay = upper.iter().map(|p| (p.0 - hm) * (p.2 - ym)).sum::<f64>() / shh;
        Axis {
            x0: xm - ax * hm,
            ax,
            y0: ym - ay * hm,
            ay,
            visible_top: top,
        }
    }

    fn at(&self, h: f64) -> (f64, f64) {
        (self.x0 + self.ax * h, self.y0 + self.ay * h)
    }
}

/// Metrics of the height stage.
#[derive(Clone, Debug, Default, Serialize)]
pub struct HeightMetrics {
    pub trees: usize,
    /// Heights from the tree's own points.
    pub from_own_points: usize,
    /// Heights from the canopy model (too few points of its own, or own points off).
    pub from_chm: usize,
    /// Tops touching another tree's points.
    pub top_occluded: usize,
    /// Scanner stations the tops were tested from.
    pub stations: usize,
    /// Where those stations came from.
    pub station_source: StationSource,
    /// Tops tested for being in view.
    pub tops_tested: usize,
    /// Of those, hidden from every station by their own crown (`top_unseen`).
    pub top_unseen: usize,
    /// Of those, hidden from every station by other crowns (`top_hidden`).
    pub top_hidden: usize,
}

impl StageMetrics for HeightMetrics {
    fn points_out(&self) -> usize {
        self.trees
    }
}

/// One tree's height (m) and the flags saying how it was measured.
#[derive(Clone, Debug, PartialEq)]
pub struct TreeHeight {
    pub m: f64,
    pub flags: Vec<Flag>,
}

/// What the height stage reads: the cloud, the stems, each tree's point indices (empty when
/// the plot was not segmented), heights above ground, the terrain and canopy models, and the
/// scanner stations when known (else placed from the stems' arcs where it can).
pub struct HeightInput<'a> {
    /// The plot's (or tile's) cleaned cloud.
    pub cloud: &'a Cloud,
    /// The stems, one tree each.
    pub stems: &'a [Stem],
    /// Each tree's point indices.
    pub members: &'a [Vec<u32>],
    /// Each point's height above the ground (m).
    pub hag: &'a [f32],
    /// The terrain model (the stations stand on it).
    pub dtm: &'a Raster,
    /// The canopy height model.
    pub chm: &'a Raster,
    /// The scanner stations, when known.
    pub stations: &'a Stations,
}

/// Height of each stem's tree.
pub fn run(input: &HeightInput, p: &HeightParams) -> (Vec<TreeHeight>, HeightMetrics) {
    let HeightInput {
        cloud,
        stems,
        members,
        hag,
        chm,
        ..
    } = *input;
    if p.from_whole_cloud && stems.len() == 1 {
        let m = hag.iter().copied().fold(0.0f32, f32::max) as f64;
        return (
            vec![TreeHeight {
                m,
                flags: Vec::new(),
            }],
            HeightMetrics {
                trees: 1,
                ..Default::default()
            },
        );
    }
    let chm_h = heights(stems, chm, p);
    let own: Vec<Option<(f64, bool)>> = if p.from_own_points && members.len() == stems.len() {
        own_tops(cloud, stems, members, p)
    } else {
        vec![None; stems.len()]
    };
    let mut out: Vec<TreeHeight> = stems
        .iter()
        .zip(own)
        .zip(chm_h)
        .map(|((s, own), chm)| match own {
            Some((top, false)) => TreeHeight {
                m: (top - s.z_ground).max(s.dbh.height_m),
                flags: Vec::new(),
            },
            // Merged crowns: the segmentation's split is uncertain. A canopy peak that is
            // this tree's (no other axis nearer) is its top; without one, the lower of the two
            // readings is the one a neighbour's crown has not inflated.
            Some((top, true)) => TreeHeight {
                m: match chm {
                    Chm::Peak(v) => v,
                    Chm::Near(v) => (top - s.z_ground).min(v),
                }
                .max(s.dbh.height_m),
                flags: vec![Flag::TopOccluded],
            },
            None => TreeHeight {
                m: chm.value(),
                flags: vec![Flag::HeightFromChm],
            },
        })
        .collect();
    let mut m = HeightMetrics::default();
    if p.sight.enabled {
        sight_test(input, &mut out, &mut m, p);
    }
    let count = |f: Flag| out.iter().filter(|h| h.flags.contains(&f)).count();
    m.trees = out.len();
    m.from_chm = count(Flag::HeightFromChm);
    m.top_occluded = count(Flag::TopOccluded);
    m.from_own_points = out.len() - m.from_chm;
    m.top_unseen = count(Flag::TopUnseen);
    m.top_hidden = count(Flag::TopHidden);
    (out, m)
}

/// Flags the trees whose measured top no station had in view (`super::sight`): `top_unseen`
/// where their own crown hid it, `top_hidden` where other crowns did.
fn sight_test(
    input: &HeightInput,
    out: &mut [TreeHeight],
    m: &mut HeightMetrics,
    p: &HeightParams,
) {
    let s = &p.sight;
    let placed;
    let stations = if input.stations.xy.is_empty() {
        if input.stations.source == StationSource::Unknown {
            // Seen from above: the tops are in view.
            return;
        }
        let arcs = if input.stations.source == StationSource::StemArcs {
            super::sight::from_arcs(input.cloud, input.stems, input.members, input.hag, s)
        } else {
            Vec::new()
        };
        placed = if arcs.is_empty() {
            Stations {
                xy: super::sight::anywhere(input.stems, s),
                source: StationSource::Anywhere,
            }
        } else {
            Stations {
                xy: arcs,
                source: StationSource::StemArcs,
            }
        };
        if placed.xy.is_empty() {
            return;
        }
        &placed
    } else {
        input.stations
    };
    tracing::debug!(stations = ?stations.xy, source = ?stations.source, "tops tested from");
    m.stations = stations.xy.len();
    m.station_source = stations.source;
    let probes: Vec<Option<[[f64; 3]; 2]>> = input
        .stems
        .iter()
        .zip(out.iter())
        .map(|(st, h)| {
            // A canopy-model height is no top of the tree's own to test.
            if h.flags.contains(&Flag::HeightFromChm) {
                return None;
            }
            let axis = Axis::of(st, p.axis_from_share);
            let at = |k: f64| {
                let z = h.m + k * s.probe_m;
                let (x, y) = axis.at(z);
                [x, y, st.z_ground + z]
            };
            Some([at(1.0), at(2.0)])
        })
        .collect();
    let views = super::sight::probes_seen(
        input.cloud,
        input.hag,
        input.dtm,
        input.members,
        &stations.xy,
        &probes,
        s,
    );
    for ((h, v), pr) in out.iter_mut().zip(views).zip(&probes) {
        m.tops_tested += usize::from(v.is_some());
        // Under a canopy reaching well above the probes, what hid the top is that canopy,
        // whoever's points the lines met first.
        let under = pr.is_some_and(|pr| {
            let canopy = input.chm.sample(pr[1][0] as f32, pr[1][1] as f32) as f64;
            canopy > h.m + 2.0 * s.probe_m + s.overtopped_m
        });
        // From candidate stations a top none sees is in doubt, not a lower bound: the
        // candidates are not where the scanner stood (a walk through a crown samples tops
        // whose lines from 1.5 m all cross the crown).
        let bound = stations.source != StationSource::Anywhere;
        match v {
            Some(View::HiddenByItself) if !under && bound => h.flags.push(Flag::TopUnseen),
            Some(View::HiddenByItself | View::HiddenByOthers) => h.flags.push(Flag::TopHidden),
            _ => {}
        }
    }
}

/// Per tree: the local z of its top (the highest of its points within `max_radius_m` of its
/// extended axis with `top_min_points` of its points around) and whether another tree's points
/// lie within `merge_distance_m` of it; `None` without such a point. A crown piece of a
/// neighbour that the segmentation gave the tree lies off its axis and cannot be its top.
fn own_tops(
    cloud: &Cloud,
    stems: &[Stem],
    members: &[Vec<u32>],
    p: &HeightParams,
) -> Vec<Option<(f64, bool)>> {
    let tops: Vec<Option<[f32; 3]>> = stems
        .par_iter()
        .zip(members)
        .map(|(s, ids)| {
            let axis = Axis::of(s, p.axis_from_share);
            let near = |q: &[f32; 3]| {
                let (ax, ay) = axis.at(q[2] as f64 - s.z_ground);
                (q[0] as f64 - ax).hypot(q[1] as f64 - ay) <= p.max_radius_m
            };
            top_of(cloud, ids, near, p.top_voxel_m, p)
        })
        .collect();
    // Owner of each coarse voxel near a top: the tree, or MIXED where several meet.
    const MIXED: u32 = u32::MAX;
    let cell = p.merge_distance_m;
    let mut near_tops: HashMap<VoxelKey, u32> = HashMap::new();
    for t in tops.iter().flatten() {
        let k = VoxelKey::of_f32(t, cell);
        for n in k.block() {
            near_tops.insert(n, NONE_OWNER);
        }
    }
    for (tree, ids) in members.iter().enumerate() {
        for &i in ids {
            if let Some(o) = near_tops.get_mut(&VoxelKey::of_f32(&cloud.xyz[i as usize], cell)) {
                *o = match *o {
                    NONE_OWNER => tree as u32,
                    x if x == tree as u32 => x,
                    _ => MIXED,
                };
            }
        }
    }
    tops.iter()
        .enumerate()
        .map(|(tree, t)| {
            let t = (*t)?;
            let k = VoxelKey::of_f32(&t, cell);
            let merged = k.block().any(|n| {
                near_tops
                    .get(&n)
                    .is_some_and(|o| *o != NONE_OWNER && *o != tree as u32)
            });
            Some((t[2] as f64, merged))
        })
        .collect()
}

const NONE_OWNER: u32 = u32::MAX - 1;

/// The highest of `ids` that `may_top` allows with at least `min_points - 1` others of them
/// below it within one voxel edge across and `top_depth_cells` down: a crown's sparse apex
/// counts, a stray point above it does not.
fn top_of(
    cloud: &Cloud,
    ids: &[u32],
    may_top: impl Fn(&[f32; 3]) -> bool,
    cell: f64,
    p: &HeightParams,
) -> Option<[f32; 3]> {
    let min_points = p.top_min_points;
    let mut columns: HashMap<(i64, i64), Vec<f32>> = HashMap::new();
    let col = |q: &[f32; 3]| {
        (
            (q[0] as f64 / cell).floor() as i64,
            (q[1] as f64 / cell).floor() as i64,
        )
    };
    for &i in ids {
        let q = cloud.xyz[i as usize];
        columns.entry(col(&q)).or_default().push(q[2]);
    }
    for z in columns.values_mut() {
        z.sort_unstable_by(|a, b| b.total_cmp(a));
    }
    let mut order: Vec<[f32; 3]> = ids
        .iter()
        .map(|&i| cloud.xyz[i as usize])
        .filter(|q| may_top(q))
        .collect();
    order.sort_unstable_by(|a, b| b[2].total_cmp(&a[2]));
    // f32 as before: 4.0_f32 × cell.
    let depth = p.top_depth_cells as f32 * cell as f32;
    order.into_iter().find(|q| {
        let (ci, cj) = col(q);
        let mut below = 0;
        for dj in -1..=1 {
            for di in -1..=1 {
                if let Some(z) = columns.get(&(ci + di, cj + dj)) {
                    below += z
                        .iter()
                        .filter(|z| **z < q[2] && **z >= q[2] - depth)
                        .count();
                }
            }
        }
        below + 1 >= min_points
    })
}

/// A canopy-model height: the tree's own peak, or the highest cell near its axis.
#[derive(Clone, Copy)]
enum Chm {
    Peak(f64),
    Near(f64),
}

impl Chm {
    fn value(self) -> f64 {
        match self {
            Chm::Peak(v) | Chm::Near(v) => v,
        }
    }
}

fn heights(stems: &[Stem], chm: &Raster, p: &HeightParams) -> Vec<Chm> {
    let axes: Vec<Axis> = stems
        .iter()
        .map(|s| Axis::of(s, p.axis_from_share))
        .collect();
    let w = (p.peak_window_m / chm.cell as f64).round().max(1.0) as i64;
    axes.iter()
        .enumerate()
        .map(|(k, a)| height_of(k, a, &axes, chm, p, w))
        .collect()
}

/// The CHM peak nearest to the extended axis (each candidate judged at its own height).
fn height_of(k: usize, a: &Axis, axes: &[Axis], chm: &Raster, p: &HeightParams, w: i64) -> Chm {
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
            let better =
                best.is_none_or(|(bd, bv)| d < bd - 1e-9 || ((d - bd).abs() <= 1e-9 && v > bv));
            if own && better {
                best = Some((d, v));
            }
        }
    }
    best.map_or(Chm::Near(fallback), |(_, v)| Chm::Peak(v))
}

/// No cell within `w` cells is higher.
fn is_peak(chm: &Raster, i: usize, j: usize, v: f32, w: i64) -> bool {
    for dj in -w..=w {
        for di in -w..=w {
            let (a, b) = (i as i64 + di, j as i64 + dj);
            if a >= 0
                && b >= 0
                && (a as usize) < chm.nx
                && (b as usize) < chm.ny
                && chm.get(a as usize, b as usize) > v
            {
                return false;
            }
        }
    }
    true
}

/// The height stage: each tree's top from its own points, else the CHM.
pub struct HeightStage;

impl Stage for HeightStage {
    const SPEC: Spec = Spec {
        name: "height",
        scope: Scope::Tile,
        share: 0.05,
        output: "tree heights with their source and flags",
        merge: Merge::ByStem,
    };
    type Params<'a> = &'a HeightParams;
    type Input<'a> = HeightInput<'a>;
    type Output = Vec<TreeHeight>;
    type Metrics = HeightMetrics;
    fn run(
        input: Self::Input<'_>,
        p: &HeightParams,
    ) -> crate::error::Result<(Vec<TreeHeight>, HeightMetrics)> {
        Ok(run(&input, p))
    }
}
