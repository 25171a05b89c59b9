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
