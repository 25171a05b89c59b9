//! tlscarbon: laser scans of forest plots to per-tree and per-plot carbon stocks.
//!
//! `pipeline` holds the pure stages; `io` the file formats; `store` SQLite; `jobs` the queue
//! and worker pool; `api` the HTTP layer; `config` the service settings.
pub mod api;
pub mod bench;
pub mod cloud;
pub mod config;
pub mod error;
pub mod io;
pub mod jobs;
pub mod params;
pub mod pipeline;
pub mod plot;
pub mod store;
pub mod synth;
