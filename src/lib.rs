//! tlscarbon: laser scans of forest plots to per-tree and per-plot carbon stocks.
//!
//! The computing lives in the `tlscarbon-core` crate (re-exported here under the same module
//! names: `cloud`, `geometry`, `plot`, `params`, `pipeline`, `io`, `app`, `crs`, `synth`).
//! This crate serves it: `store` the database, `jobs` the queue and worker processes, `api`
//! the HTTP layer, `service` runs them together, `client` is the resumable upload client,
//! `config` the service settings, `error` the service's error. With the `testkit` feature (on
//! by default): `bench`, the benchmarks.
// `!(x >= lo)` is how the range checks reject NaN along with out-of-range values.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

#[cfg(feature = "testkit")]
pub use tlscarbon_core::synth;
pub use tlscarbon_core::{app, area, change, cloud, crs, geometry, io, params, pipeline, plot};

pub mod api;
#[cfg(feature = "testkit")]
pub mod bench;
pub mod client;
pub mod config;
pub mod error;
pub mod fault;
pub mod jobs;
pub mod service;
pub mod store;
