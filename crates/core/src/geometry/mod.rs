//! The geometry below the stages: neighbour index, local shape, circle fits and the least
//! squares they share, voxel keys and grouping, graphs and shortest paths, rasters, hulls,
//! monotone (taper) fits.
//! Nothing here knows about plots, parameters or stages.
pub mod circle;
pub mod graph;
pub mod hash;
pub mod hull;
pub mod index;
pub mod lsq;
pub mod raster;
pub mod shape;
pub mod taper;
pub mod voxel;

pub use index::Index;
pub(crate) use index::{sampled_spacing, spacing};
pub use shape::Shape;
pub(crate) use shape::basis;

/// One-to-one pairs from candidate `(distance, a, b)` pairs, nearest first: each of the `na`
/// a's and `nb` b's in at most one pair; `(a, b, distance)` in the order taken.
pub(crate) fn nearest_pairs(
    mut near: Vec<(f64, usize, usize)>,
    na: usize,
    nb: usize,
) -> Vec<(usize, usize, f64)> {
    near.sort_by(|x, y| x.0.total_cmp(&y.0));
    let (mut a_done, mut b_done) = (vec![false; na], vec![false; nb]);
    let mut out = Vec::new();
    for (d, i, j) in near {
        if !a_done[i] && !b_done[j] {
            a_done[i] = true;
            b_done[j] = true;
            out.push((i, j, d));
        }
    }
    out
}

/// The median of `v` (the mean of the middle two when their number is even); `None` when
/// empty.
pub(crate) fn median(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let m = s.len() / 2;
    Some(if s.len().is_multiple_of(2) {
        (s[m - 1] + s[m]) / 2.0
    } else {
        s[m]
    })
}
