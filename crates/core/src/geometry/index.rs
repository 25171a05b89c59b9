//! Neighbour search over a point set (kiddo's immutable k-d tree, f32, squared distances).
use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};

/// A k-d tree over points, queried by index into the slice it was built from.
pub struct Index {
    tree: ImmutableKdTree<f32, 3>,
}

impl Index {
    /// `None` for no points.
    pub fn new(points: &[[f32; 3]]) -> Option<Index> {
        if points.is_empty() {
            return None;
        }
        ImmutableKdTree::new_from_slice(points)
            .ok()
            .map(|tree| Index { tree })
    }

    /// The `k` nearest points (including a point at `q` itself), nearest first: (index, squared distance).
    pub(crate) fn knn(&self, q: &[f32; 3], k: usize) -> Vec<(u32, f32)> {
        let Some(k) = NonZeroUsize::new(k) else {
            return Vec::new();
        };
        self.tree
            .query(q)
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .execute()
            .into_iter()
            .map(|r| (r.item, r.distance))
            .collect()
    }

    /// The nearest point to `q`: (index, squared distance).
    pub fn nearest(&self, q: &[f32; 3]) -> (u32, f32) {
        let r = self
            .tree
            .query(q)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        (r.item, r.distance)
    }

    /// Indices within radius `r` (unsorted).
    pub fn within(&self, q: &[f32; 3], r: f32) -> Vec<u32> {
        self.tree
            .query(q)
            .within::<SquaredEuclidean<f32>>(r * r)
            .unsorted()
            .execute()
            .into_iter()
            .map(|r| r.item)
            .collect()
    }
}

/// Median nearest-neighbour distance over an evenly spread sample of at most `sample` points:
/// the scan's point spacing, from which density-dependent radii are scaled.
pub(crate) fn spacing(points: &[[f32; 3]], index: &Index, sample: usize) -> f32 {
    if points.len() < 2 {
        return 0.0;
    }
    let step = (points.len() / sample.max(1)).max(1);
    let mut d: Vec<f32> = points
        .iter()
        .step_by(step)
        .filter_map(|q| index.knn(q, 2).get(1).map(|r| r.1.sqrt()))
        .collect();
    if d.is_empty() {
        return 0.0;
    }
    let mid = d.len() / 2;
    let (_, v, _) = d.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    *v
}

/// Median nearest-neighbour distance without an index of the whole cloud: small blocks
/// (`block` metres square, full height) on a 4 × 4 grid over the footprint are indexed on
/// their own, and their inner points (at least `block`/4 from a block's side) measured.
pub(crate) fn sampled_spacing(points: &[[f32; 3]], block: f32) -> f32 {
    let Some((lo, hi)) = bounds(points) else {
        return 0.0;
    };
    let mut dists = Vec::new();
    for by in 0..4 {
        for bx in 0..4 {
            let cx = lo[0] + (hi[0] - lo[0]) * (bx as f32 + 0.5) / 4.0;
            let cy = lo[1] + (hi[1] - lo[1]) * (by as f32 + 0.5) / 4.0;
            let inside =
                |q: &[f32; 3], half: f32| (q[0] - cx).abs() <= half && (q[1] - cy).abs() <= half;
            let pts: Vec<[f32; 3]> = points
                .iter()
                .filter(|q| inside(q, block / 2.0))
                .copied()
                .collect();
            let Some(index) = Index::new(&pts) else {
                continue;
            };
            let inner: Vec<&[f32; 3]> = pts.iter().filter(|q| inside(q, block / 4.0)).collect();
            let step = (inner.len() / 500).max(1);
            dists.extend(
                inner
                    .iter()
                    .step_by(step)
                    .filter_map(|q| index.knn(q, 2).get(1).map(|r| r.1.sqrt())),
            );
        }
    }
    if dists.is_empty() {
        return 0.0;
    }
    let mid = dists.len() / 2;
    *dists.select_nth_unstable_by(mid, f32::total_cmp).1
}

fn bounds(points: &[[f32; 3]]) -> Option<([f32; 3], [f32; 3])> {
    let first = *points.first()?;
    Some(points.iter().fold((first, first), |(mut lo, mut hi), p| {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
        (lo, hi)
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_matches_brute_force() {
        let pts: Vec<[f32; 3]> = (0..500)
            .map(|i| {
                let t = i as f32;
                [
                    (t * 0.37).sin() * 5.0,
                    (t * 0.91).cos() * 5.0,
                    (t * 0.13).sin() * 2.0,
                ]
            })
            .collect();
        let idx = Index::new(&pts).unwrap();
        let q = [0.3, -0.2, 0.1];
        let got = idx.knn(&q, 5);
        let mut brute: Vec<(usize, f32)> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| {
                (
                    i,
                    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2),
                )
            })
            .collect();
        brute.sort_by(|a, b| a.1.total_cmp(&b.1));
        for (g, b) in got.iter().zip(&brute) {
            assert!((g.1 - b.1).abs() < 1e-6);
        }
        let r = 1.5f32;
        let n = brute.iter().filter(|b| b.1 <= r * r).count();
        assert_eq!(idx.within(&q, r).len(), n);
    }
}
