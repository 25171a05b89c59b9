//! tlscarbon-core: everything that turns scans into numbers, and nothing that serves them.
//!
//! `cloud` is the point cloud; `geometry` the primitives below the stages; `plot` the plot's
//! metadata and field control data; `params` the typed parameter tree; `pipeline` the pure
//! stages and the run plan; `change` what differs between two campaigns (M3C2 surface
//! change); `io` the file formats; `app` the use cases that read files and run
//! the pipeline (shared by the command line and the service). With the `testkit` feature:
//! `synth`, synthetic scenes with exact truth. The crate has no async runtime, HTTP, database
//! or OpenAPI dependency (the schemas are behind the `openapi` feature), so the compiler keeps
//! the layering that `docs/ARCHITECTURE.md` describes.
// `!(x >= lo)` is how the range checks reject NaN along with out-of-range values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod app;
pub mod area;
pub mod change;
pub mod cloud;
pub mod crs;
pub mod error;
pub mod geometry;
pub mod io;
pub mod params;
pub mod pipeline;
pub mod plot;
#[cfg(feature = "testkit")]
pub mod synth;
