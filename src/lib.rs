//! tlscarbon: laser scans of forest plots to per-tree and per-plot carbon stocks.
//!
//! `pipeline` holds the pure stages; `io` the file formats; `store` the database; `jobs` the
//! queue and worker processes; `api` the HTTP layer; `service` runs them together; `client`
//! is the resumable upload client; `config` the service settings. With the `testkit` feature
//! (on by default): `synth`, synthetic scenes with exact truth, and `bench`, the benchmarks.
// `!(x >= lo)` is how the range checks reject NaN along with out-of-range values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod api;
pub mod app;
#[cfg(feature = "testkit")]
pub mod bench;
pub mod client;
pub mod cloud;
pub mod config;
pub mod crs;
pub mod error;
pub mod fault;
pub mod geometry;
pub mod io;
pub mod jobs;
pub mod params;
pub mod pipeline;
pub mod plot;
pub mod service;
pub mod store;
#[cfg(feature = "testkit")]
pub mod synth;
