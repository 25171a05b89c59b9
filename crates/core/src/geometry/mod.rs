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
