//! Stem detection: a slice above ground, points whose local surface is vertical (normal
//! from the eigen-decomposition of their neighbourhood), single-linkage clustering, and shape
//! tests on each cluster.
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::clean::StrictFilter;
use super::stage::StageMetrics;
use super::stage::{Merge, Scope, Spec, Stage};
use super::survey::Survey;
use crate::cloud::Cloud;
use crate::geometry::graph::find;
use crate::geometry::{Index, Shape};
use crate::params::check::Check;

/// Stem detection in a horizontal slice above ground.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct StemParams {
    /// Slice bottom above ground (m).
    pub slice_min_m: f64,
    /// Slice top above ground (m).
    pub slice_max_m: f64,
    /// Neighbourhood radius for normals / eigenvalue features (m).
    pub feature_radius_m: f64,
    /// Keep points whose normal is at least this horizontal (1 − |n_z|).
    pub min_verticality: f64,
    /// Clustering link distance (m).
    pub cluster_eps_m: f64,
    /// Vertical link reach as a multiple of the plan link distance (≥ 1): stem pieces split by
    /// occlusion along the height still join.
    pub cluster_z_reach: f64,
    /// Smallest stem cluster (points).
    pub min_cluster_points: usize,
    /// A stem must cover this fraction of the slice height.
    pub min_extent_frac: f64,
    /// Largest axis tilt from vertical (degrees).
    pub max_lean_deg: f64,
    /// Plausible diameter range (m).
    pub min_diameter_m: f64,
    pub max_diameter_m: f64,
    /// Split a cluster whose top falls into separate stems (a fork below the slice top) into
    /// one candidate per stem. Off for `single_tree` plots, which are one tree by definition.
    pub split_forks: bool,
    /// A fork is looked for in this top part of a cluster (m).
    pub fork_top_m: f64,
    /// Each piece of a fork holds at least this share of the cluster's top points.
    pub fork_min_share: f64,
    /// Each piece of a fork spans at least this height (m).
    pub fork_min_span_m: f64,
    /// The feature radius is at least this many point spacings.
    pub feature_spacing_factor: f64,
    /// The link distance is at least this many point spacings.
    pub cluster_spacing_factor: f64,
    /// A cluster may be this many times `max_diameter_m` wide (plus its lean) and still be a stem.
    pub width_slack: f64,
}

impl Default for StemParams {
    fn default() -> Self {
        StemParams {
            slice_min_m: 1.0,
            slice_max_m: 3.0,
            feature_radius_m: 0.05,
            min_verticality: 0.6,
            cluster_eps_m: 0.05,
            cluster_z_reach: 2.0,
            min_cluster_points: 40,
            min_extent_frac: 0.4,
            max_lean_deg: 35.0,
            min_diameter_m: 0.04,
            max_diameter_m: 1.6,
            split_forks: true,
            fork_top_m: 0.6,
            fork_min_share: 0.25,
            fork_min_span_m: 0.3,
            feature_spacing_factor: 3.0,
            cluster_spacing_factor: 2.0,
            width_slack: 1.2,
        }
    }
}

impl StemParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("stems.slice_min_m", self.slice_min_m, 0.0, 10.0);
        c.range("stems.slice_max_m", self.slice_max_m, 0.2, 20.0);
        c.holds(
            self.slice_max_m > self.slice_min_m,
            "stems.slice_max_m must lie above stems.slice_min_m",
        );
        c.range("stems.feature_radius_m", self.feature_radius_m, 0.005, 1.0);
        c.range("stems.min_verticality", self.min_verticality, 0.0, 1.0);
        c.range("stems.cluster_eps_m", self.cluster_eps_m, 0.005, 1.0);
        c.range("stems.cluster_z_reach", self.cluster_z_reach, 1.0, 10.0);
        c.count(
            "stems.min_cluster_points",
            self.min_cluster_points,
            3,
            1_000_000,
        );
        c.range("stems.min_extent_frac", self.min_extent_frac, 0.0, 1.0);
        c.range("stems.max_lean_deg", self.max_lean_deg, 0.0, 80.0);
        c.range("stems.min_diameter_m", self.min_diameter_m, 0.005, 5.0);
        c.range("stems.max_diameter_m", self.max_diameter_m, 0.01, 10.0);
        c.holds(
            self.max_diameter_m > self.min_diameter_m,
            "stems.max_diameter_m must exceed stems.min_diameter_m",
        );
        c.range("stems.fork_top_m", self.fork_top_m, 0.1, 5.0);
        c.range("stems.fork_min_share", self.fork_min_share, 0.0, 0.5);
        c.range("stems.fork_min_span_m", self.fork_min_span_m, 0.0, 5.0);
        c.range(
            "stems.feature_spacing_factor",
            self.feature_spacing_factor,
            0.0,
            20.0,
        );
        c.range(
            "stems.cluster_spacing_factor",
            self.cluster_spacing_factor,
            0.0,
            20.0,
        );
        c.range("stems.width_slack", self.width_slack, 1.0, 5.0);
    }
}

/// A cluster of vertical-surface points that may be a stem: indices into the cloud.
#[derive(Clone, Debug)]
pub struct Candidate {
    pub idx: Vec<u32>,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct StemMetrics {
    /// Slice points dropped by the strict (isolated / SOR) filter.
    pub strict_removed: usize,
    pub slice_points: usize,
    pub vertical_points: usize,
    pub clusters: usize,
    pub candidates: usize,
    /// Median nearest-neighbour distance in the slice (m).
    pub spacing_m: f32,
    /// Radii actually used: max(param, 3 × spacing) and max(param, 2 × spacing).
    pub feature_radius_used_m: f32,
    pub cluster_eps_used_m: f32,
}

impl StageMetrics for StemMetrics {
    fn points_out(&self) -> usize {
        self.candidates
    }
}

/// Only slice points that pass the strict cleaning filter are used. `spacing` is the plot's
/// slice spacing (m), when surveyed; else the slice's own is measured.
pub(crate) fn detect(
    cloud: &Cloud,
    hag: &[f32],
    full: &Index,
    strict: &StrictFilter,
    p: &StemParams,
    spacing: Option<f32>,
) -> (Vec<Candidate>, StemMetrics) {
    let mut m = StemMetrics::default();
    let (lo, hi) = (p.slice_min_m as f32, p.slice_max_m as f32);
    let slice: Vec<u32> = (0..cloud.len() as u32)
        .filter(|&i| (lo..=hi).contains(&hag[i as usize]))
        .collect();
    if slice.is_empty() {
        return (Vec::new(), m);
    }
    let xyz = &cloud.xyz;
    // The spacing scales the feature radius, so it comes first.
    m.spacing_m = spacing.unwrap_or_else(|| slice_spacing(xyz, &slice, full, strict));
    let r = (p.feature_radius_m as f32).max(p.feature_spacing_factor as f32 * m.spacing_m);
    m.feature_radius_used_m = r;
    m.cluster_eps_used_m =
        (p.cluster_eps_m as f32).max(p.cluster_spacing_factor as f32 * m.spacing_m);
    let (ok, vertical) = features(xyz, &slice, full, strict, r, p);
    m.strict_removed = ok.iter().filter(|k| !**k).count();
    let (slice, vertical): (Vec<u32>, Vec<bool>) = slice
        .into_iter()
        .zip(vertical)
        .zip(ok)
        .filter(|(_, k)| *k)
        .map(|(sv, _)| sv)
        .unzip();
    m.slice_points = slice.len();
    let pts: Vec<[f32; 3]> = slice.iter().map(|&i| xyz[i as usize]).collect();
    m.vertical_points = vertical.iter().filter(|v| **v).count();
    let groups = vertical_clusters(
        pts,
        &slice,
        &vertical,
        m.cluster_eps_used_m,
        p.cluster_z_reach as f32,
    );
    m.clusters = groups.len();
    let cands = candidates(cloud, hag, groups, m.cluster_eps_used_m, p);
    m.candidates = cands.len();
    (cands, m)
}

/// The slice's point spacing, from an even sample (about 5000) of the slice points that pass
/// the strict filter.
fn slice_spacing(xyz: &[[f32; 3]], slice: &[u32], full: &Index, strict: &StrictFilter) -> f32 {
    let step = (slice.len() / 5000).max(1);
    let sample: Vec<[f32; 3]> = slice
        .iter()
        .step_by(step)
        .filter(|&&i| strict.passes(&full.knn(&xyz[i as usize], strict.k())))
        .map(|&i| xyz[i as usize])
        .collect();
    crate::geometry::spacing(&sample, full, sample.len())
}

/// Per slice point: whether it passes the strict filter, and whether its neighbourhood
/// within `r` is vertical. One neighbour query per point serves both. Features read the
/// plot's index: the slice needs no index of its own (memory), and neighbours just above or
/// below the slice only steady the normals at its edges.
fn features(
    xyz: &[[f32; 3]],
    slice: &[u32],
    full: &Index,
    strict: &StrictFilter,
    r: f32,
    p: &StemParams,
) -> (Vec<bool>, Vec<bool>) {
    slice
        .par_iter()
        .map(|&i| {
            let nn = full.knn(&xyz[i as usize], strict.k().max(16));
            if !strict.passes(&nn) {
                return (false, false);
            }
            let near: Vec<u32> = nn
                .iter()
                .take(16)
                .filter(|(_, d)| *d <= r * r)
                .map(|(j, _)| *j)
                .collect();
            (
                true,
                near.len() >= 6
                    && Shape::of(near.iter().map(|&j| &xyz[j as usize]))
                        .is_some_and(|s| 1.0 - s.normal().z.abs() >= p.min_verticality),
            )
        })
        .unzip()
}

/// The clusters that make stem candidates: forks split when asked, then those with enough
/// points and a plausible stem's shape.
fn candidates(
    cloud: &Cloud,
    hag: &[f32],
    groups: Vec<Vec<u32>>,
    eps: f32,
    p: &StemParams,
) -> Vec<Candidate> {
    let min_extent = (p.min_extent_frac * (p.slice_max_m - p.slice_min_m)) as f32;
    groups
        .into_iter()
        .flat_map(|g| {
            if p.split_forks {
                split_fork(cloud, hag, g, eps, p)
            } else {
                vec![g]
            }
        })
        .filter(|g| g.len() >= p.min_cluster_points && plausible(cloud, hag, g, min_extent, p))
        .map(|idx| Candidate { idx })
        .collect()
}

/// Single-linkage clusters of the vertical points (as cloud indices, each sorted). Heights are
/// divided by `z_reach`, so two points link across a vertical gap `z_reach` times the plan
/// distance: an occluded or sparsely hit stem breaks into pieces stacked along its height, and
/// those must join; neighbouring stems stand side by side, never above each other.
fn vertical_clusters(
    mut pts: Vec<[f32; 3]>,
    slice: &[u32],
    vertical: &[bool],
    eps: f32,
    z_reach: f32,
) -> Vec<Vec<u32>> {
    pts.iter_mut().for_each(|q| q[2] /= z_reach.max(1.0));
    let Some(index) = Index::new(&pts) else {
        return Vec::new();
    };
    let labels = cluster(&pts, &index, vertical, eps);
    drop(index);
    let mut groups: Vec<Vec<u32>> = Vec::new();
    let mut slot = std::collections::HashMap::new();
    for (k, l) in labels.iter().enumerate().filter(|(k, _)| vertical[*k]) {
        let g = *slot.entry(*l).or_insert_with(|| {
            groups.push(Vec::new());
            groups.len() - 1
        });
        groups[g].push(slice[k]);
    }
    groups
}

/// A stem forked below the slice top is one cluster at its base but two at the top: the top
/// `fork_top_m` of the cluster is clustered again, and when it falls into two or more pieces
/// that each hold `fork_min_share` of it and span `fork_min_span_m` of height, every point
/// goes to the piece whose centroid is nearest in plan. (The DBH fit then reads the full cloud around each axis.)
fn split_fork(cloud: &Cloud, hag: &[f32], g: Vec<u32>, eps: f32, p: &StemParams) -> Vec<Vec<u32>> {
    let top = g.iter().map(|&i| hag[i as usize]).fold(f32::MIN, f32::max);
    let upper: Vec<u32> = g
        .iter()
        .copied()
        .filter(|&i| hag[i as usize] >= top - p.fork_top_m as f32)
        .collect();
    if upper.len() < p.min_cluster_points {
        return vec![g];
    }
    let pts: Vec<[f32; 3]> = upper.iter().map(|&i| cloud.xyz[i as usize]).collect();
    let Some(index) = Index::new(&pts) else {
        return vec![g];
    };
    let labels = cluster(&pts, &index, &vec![true; pts.len()], eps);
    let mut pieces: std::collections::BTreeMap<u32, Vec<usize>> = std::collections::BTreeMap::new();
    for (k, l) in labels.iter().enumerate() {
        pieces.entry(*l).or_default().push(k);
    }
    let centres: Vec<(f32, f32)> = pieces
        .values()
        .filter(|ks| {
            let (lo, hi) = ks
                .iter()
                .map(|&k| hag[upper[k] as usize])
                .fold((f32::MAX, f32::MIN), |(a, b), h| (a.min(h), b.max(h)));
            ks.len() as f64 >= p.fork_min_share * upper.len() as f64
                && hi - lo >= p.fork_min_span_m as f32
        })
        .map(|ks| {
            let n = ks.len() as f32;
            (
                ks.iter().map(|&k| pts[k][0]).sum::<f32>() / n,
                ks.iter().map(|&k| pts[k][1]).sum::<f32>() / n,
            )
        })
        .collect();
    if centres.len() < 2 {
        return vec![g];
    }
    let mut out = vec![Vec::new(); centres.len()];
    for i in g {
        let q = cloud.xyz[i as usize];
        let k = (0..centres.len()).min_by(|&a, &b| {
            let d = |c: (f32, f32)| (q[0] - c.0).powi(2) + (q[1] - c.1).powi(2);
            d(centres[a]).total_cmp(&d(centres[b]))
        });
        if let Some(k) = k {
            out[k].push(i);
        }
    }
    out
}

fn plausible(cloud: &Cloud, hag: &[f32], g: &[u32], min_extent: f32, p: &StemParams) -> bool {
    let (mut zlo, mut zhi) = (f32::MAX, f32::MIN);
    let (mut xlo, mut xhi, mut ylo, mut yhi) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
    for &i in g {
        let q = cloud.xyz[i as usize];
        let h = hag[i as usize];
        zlo = zlo.min(h);
        zhi = zhi.max(h);
        xlo = xlo.min(q[0]);
        xhi = xhi.max(q[0]);
        ylo = ylo.min(q[1]);
        yhi = yhi.max(q[1]);
    }
    let lean_room = (zhi - zlo) * (p.max_lean_deg as f32).to_radians().tan();
    let span = (xhi - xlo).max(yhi - ylo);
    zhi - zlo >= min_extent && span <= p.max_diameter_m as f32 * p.width_slack as f32 + lean_room
}

/// Single-linkage clusters of the active points: links to active points among each one's 16
/// nearest within `eps`. Links are found a block at a time in parallel and joined at once, so
/// they are never all held. Labels are the smallest member index (independent of order).
pub(crate) fn cluster(pts: &[[f32; 3]], index: &Index, active: &[bool], eps: f32) -> Vec<u32> {
    let n = pts.len();
    let mut parent: Vec<u32> = (0..n as u32).collect();
    for start in (0..n).step_by(1 << 16) {
        let block = start..(start + (1 << 16)).min(n);
        let links: Vec<Vec<u32>> = block
            .clone()
            .into_par_iter()
            .map(|i| {
                if !active[i] {
                    return Vec::new();
                }
                index
                    .knn(&pts[i], 16)
                    .into_iter()
                    .filter(|(j, d)| *d <= eps * eps && active[*j as usize])
                    .map(|(j, _)| j)
                    .collect()
            })
            .collect();
        for (i, nn) in block.zip(&links) {
            for &j in nn {
                union(&mut parent, i as u32, j);
            }
        }
    }
    for i in 0..n as u32 {
        let root = find(&mut parent, i);
        parent[i as usize] = root;
    }
    parent
}

fn union(parent: &mut [u32], a: u32, b: u32) {
    let (ra, rb) = (find(parent, a), find(parent, b));
    if ra != rb {
        let (lo, hi) = (ra.min(rb), ra.max(rb));
        parent[hi as usize] = lo;
    }
}

/// The stem stage: candidate stems in the breast-height slice.
pub struct StemsStage;

impl Stage for StemsStage {
    const SPEC: Spec = Spec {
        name: "stems",
        scope: Scope::Tile,
        share: 0.15,
        output: "stem candidates (clusters of the stem slice)",
        merge: Merge::Internal,
    };
    type Params<'a> = (&'a StemParams, &'a Survey);
    /// The cloud, its heights above ground, its index and the strict filter of cleaning.
    type Input<'a> = (&'a Cloud, &'a [f32], &'a Index, &'a StrictFilter);
    type Output = Vec<Candidate>;
    type Metrics = StemMetrics;
    fn run(
        (cloud, hag, index, strict): Self::Input<'_>,
        (p, survey): Self::Params<'_>,
    ) -> crate::error::Result<(Vec<Candidate>, StemMetrics)> {
        Ok(detect(cloud, hag, index, strict, p, survey.slice_spacing_m))
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn clusters_split_by_gap_and_skip_inactive_points() {
        let mut pts = Vec::new();
        for i in 0..50 {
            pts.push([i as f32 * 0.01, 0.0, 0.0]);
            pts.push([i as f32 * 0.01 + 2.0, 0.0, 0.0]);
        }
        // An inactive bridge between the two rows links nothing.
        for i in 0..200 {
            pts.push([0.5 + i as f32 * 0.0075, 0.0, 0.0]);
        }
        let active: Vec<bool> = (0..pts.len()).map(|i| i < 100).collect();
        let index = super::Index::new(&pts).unwrap();
        let l = super::cluster(&pts, &index, &active, 0.02);
        assert_eq!(l[0], l[2]);
        assert_ne!(l[0], l[1]);
        let mut u: Vec<u32> = (0..100).map(|i| l[i]).collect();
        u.sort();
        u.dedup();
        assert_eq!(u.len(), 2);
    }

    /// Two pieces of one stem surface, 8 cm apart vertically (a band hidden by a branch).
    #[test]
    fn pieces_stacked_along_a_stem_join_when_the_vertical_reach_allows() {
        let mut pts = Vec::new();
        for iz in 0..40 {
            let z = iz as f32 * 0.02 + if iz < 20 { 0.0 } else { 0.06 };
            for ia in 0..10 {
                let t = ia as f32 * 0.15;
                pts.push([0.2 * t.cos(), 0.2 * t.sin(), z]);
            }
        }
        let slice: Vec<u32> = (0..pts.len() as u32).collect();
        let vertical = vec![true; pts.len()];
        assert_eq!(
            super::vertical_clusters(pts.clone(), &slice, &vertical, 0.05, 1.0).len(),
            2
        );
        let joined = super::vertical_clusters(pts.clone(), &slice, &vertical, 0.05, 2.0);
        assert_eq!(joined.len(), 1);
        assert_eq!(joined[0].len(), pts.len());
    }
}
