//! Stem detection: a slice above ground, points whose local surface is vertical (normal
//! from the eigen-decomposition of their neighbourhood), single-linkage clustering, and shape
//! tests on each cluster.
use rayon::prelude::*;
use serde::Serialize;

use super::geom::{Index, Shape};
use crate::cloud::Cloud;
use super::clean::StrictFilter;
use crate::params::StemParams;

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

/// Only slice points that pass the strict cleaning filter are used.
pub fn detect(cloud: &Cloud, hag: &[f32], full: &Index, strict: &StrictFilter, p: &StemParams) -> (Vec<Candidate>, StemMetrics) {
    let mut m = StemMetrics::default();
    let (lo, hi) = (p.slice_min_m as f32, p.slice_max_m as f32);
    let slice: Vec<u32> = (0..cloud.len() as u32).filter(|&i| (lo..=hi).contains(&hag[i as usize])).collect();
    let ok = strict.mask(cloud, full, &slice);
    m.strict_removed = ok.iter().filter(|k| !**k).count();
    let slice: Vec<u32> = slice.into_iter().zip(ok).filter(|(_, k)| *k).map(|(i, _)| i).collect();
    m.slice_points = slice.len();
    let pts: Vec<[f32; 3]> = slice.iter().map(|&i| cloud.xyz[i as usize]).collect();
    let Some(index) = Index::new(&pts) else { return (Vec::new(), m) };
    m.spacing_m = super::geom::spacing(&pts, &index, 5000);
    let r = (p.feature_radius_m as f32).max(3.0 * m.spacing_m);
    m.feature_radius_used_m = r;
    m.cluster_eps_used_m = (p.cluster_eps_m as f32).max(2.0 * m.spacing_m);
    let eps2 = m.cluster_eps_used_m * m.cluster_eps_used_m;
    // One neighbour query per point serves both the normal and the clustering links.
    let (vertical, links): (Vec<bool>, Vec<Vec<u32>>) = pts
        .par_iter()
        .map(|q| {
            let nn = index.knn(q, 16);
            let links = nn.iter().filter(|(_, d)| *d <= eps2).map(|(i, _)| *i).collect();
            let near: Vec<u32> = nn.iter().filter(|(_, d)| *d <= r * r).map(|(i, _)| *i).collect();
            let vertical = near.len() >= 6
                && Shape::of(near.iter().map(|&i| &pts[i as usize])).is_some_and(|s| 1.0 - s.normal().z.abs() >= p.min_verticality);
            (vertical, links)
        })
        .unzip();
    m.vertical_points = vertical.iter().filter(|v| **v).count();
    let labels = components(&links, &vertical);
    let mut groups: Vec<Vec<u32>> = Vec::new();
    let mut slot = std::collections::HashMap::new();
    for (k, l) in labels.iter().enumerate() {
        if !vertical[k] {
            continue;
        }
        let g = *slot.entry(*l).or_insert_with(|| {
            groups.push(Vec::new());
            groups.len() - 1
        });
        groups[g].push(slice[k]);
    }
    m.clusters = groups.len();
    let min_extent = (p.min_extent_frac * (p.slice_max_m - p.slice_min_m)) as f32;
    let cands: Vec<Candidate> = groups
        .into_iter()
        .filter(|g| g.len() >= p.min_cluster_points && plausible(cloud, hag, g, min_extent, p))
        .map(|idx| Candidate { idx })
        .collect();
    m.candidates = cands.len();
    (cands, m)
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
    zhi - zlo >= min_extent && span <= p.max_diameter_m as f32 * 1.2 + lean_room
}

/// Connected components of the active points over `links` (single linkage). Labels are the
/// smallest member index, so they do not depend on traversal order.
pub fn components(links: &[Vec<u32>], active: &[bool]) -> Vec<u32> {
    let mut parent: Vec<u32> = (0..links.len() as u32).collect();
    for (i, nn) in links.iter().enumerate() {
        if !active[i] {
            continue;
        }
        for &j in nn {
            if active[j as usize] {
                union(&mut parent, i as u32, j);
            }
        }
    }
    (0..links.len() as u32).map(|i| find(&mut parent, i)).collect()
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let g = parent[parent[i as usize] as usize];
        parent[i as usize] = g;
        i = g;
    }
    i
}

fn union(parent: &mut [u32], a: u32, b: u32) {
    let (ra, rb) = (find(parent, a), find(parent, b));
    if ra != rb {
        let (lo, hi) = (ra.min(rb), ra.max(rb));
        parent[hi as usize] = lo;
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn components_follow_links_between_active_points() {
        // 0–1–2 chained, 3 linked to 2 but inactive, 4–5 apart.
        let links = vec![vec![1], vec![0, 2], vec![1, 3], vec![2], vec![5], vec![4]];
        let active = [true, true, true, false, true, true];
        let l = super::components(&links, &active);
        assert_eq!(&l[..3], &[0, 0, 0]);
        assert_eq!(l[3], 3);
        assert_eq!(&l[4..], &[4, 4]);
    }
}
