//! The shape of a stage. Every stage of the chain is a zero-sized type implementing [`Stage`]:
//! its name, where it runs when a plot is tiled ([`Scope`]), its share of a job's time (the
//! progress bar), its parameters (the members of the tree it reads), its input, its output,
//! how that output is merged across tiles ([`Merge`]), and its typed metrics. The
//! [`Runner`](super::Runner) runs a stage from that declaration alone, and refuses one that is
//! not in [`CHAIN`](super::CHAIN) or that runs in the wrong phase.
//!
//! To add a stage: write its module (params struct with defaults and `validate`, the pure
//! function, the metrics, and `impl Stage`), add its `SPEC` to `pipeline::CHAIN` where it
//! belongs, and call it with `run.run::<YourStage>(input, params, points)` in
//! `pipeline::analyse` (per tile) or `pipeline::finish` (per plot). docs/ARCHITECTURE.md says
//! more.
use serde::Serialize;

use crate::error::Result;

/// Where a stage runs when the plot is cut into tiles.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scope {
    /// Reads the input: the whole plot, or one tile's window ([`READ`]).
    Input,
    /// Once on the whole plot, before any tiling (registration: tiles need one frame).
    Plot,
    /// Once per tile, on the tile's core and buffer (or once on an untiled plot): what it
    /// makes is part of a tile's [`Part`](super::tiles::Part) and is merged.
    Tile,
    /// Once per plot, on the merged tiles' parts.
    Merged,
}

/// How a per-tile output comes back into one plot's.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Merge {
    /// Not a tile output (the stage runs on the whole plot).
    Whole,
    /// Consumed by later stages of the same tile; nothing of it reaches the merge.
    Internal,
    /// Per tree: kept by the tile whose core holds the tree's stem, renumbered west to east.
    ByStem,
    /// Points and raster cells: kept by the core they fall in; counts and QC combined.
    ByCore,
}

/// What a stage declares about itself.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Spec {
    /// The stage's name in progress, logs, metrics and the run's stage list.
    pub name: &'static str,
    pub scope: Scope,
    /// Share of a job's time it takes on a typical plot (0–1): the progress bar's step.
    pub share: f64,
    /// What it hands on, in a few words (docs and the `params` listing).
    pub output: &'static str,
    pub merge: Merge,
}

/// A stage: a pure function of its input and its own parameters to its output and metrics.
pub trait Stage {
    /// The declaration.
    const SPEC: Spec;
    /// Its parameters: its member(s) of the parameter tree (`crate::params::Params`), or the
    /// whole tree for a stage that runs others (registration runs a stem map per scan).
    type Params<'a>;
    /// What it reads.
    type Input<'a>;
    /// What it makes.
    type Output;
    /// What it measures.
    type Metrics: StageMetrics;
    /// The stage itself.
    fn run(input: Self::Input<'_>, p: Self::Params<'_>) -> Result<(Self::Output, Self::Metrics)>;
}

/// Reading the scans: I/O, so the stage is the caller's (`app`); the chain places it first.
pub const READ: Spec = Spec {
    name: "read",
    scope: Scope::Input,
    share: 0.02,
    output: "the point cloud (scan id per point)",
    merge: Merge::Internal,
};

/// Typed metrics of a stage: serialised into its report, and saying how many points (or
/// items) the stage passed on.
pub trait StageMetrics: Serialize {
    /// Points or items the stage handed to the next one.
    fn points_out(&self) -> usize;
}
