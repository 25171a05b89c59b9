//! The shape of a stage. Every stage of the chain is a zero-sized type implementing [`Stage`]:
//! its name, where it runs when a plot is tiled ([`Scope`]), its share of a job's time (the
//! progress bar), its parameters (which member of the tree it reads), its input, its output,
//! how that output is merged across tiles ([`Merge`]), and its typed metrics. The
//! [`Runner`](super::Runner) runs a stage from that declaration alone, and refuses one that is
//! not in [`CHAIN`] or that runs in the wrong phase.
//!
//! To add a stage: write its module (params struct with defaults and `validate`, the pure
//! function, the metrics, and `impl Stage`), add its `SPEC` to [`CHAIN`] where it belongs, and
//! call it with `run.run::<YourStage>(input, params)` in `pipeline::analyse` (per tile) or
//! `pipeline::finish` (per plot). docs/ARCHITECTURE.md says more.
use crate::error::Result;
use crate::params::Params;

use super::runner::StageMetrics;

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
    /// Its parameters (a member of [`Params`], or the whole tree for a stage that runs
    /// others, as registration runs a stem map per scan).
    type Params<'a>;
    /// What it reads.
    type Input<'a>;
    /// What it makes.
    type Output;
    /// What it measures.
    type Metrics: StageMetrics;
    /// Its parameters within the whole tree.
    fn params(all: &Params) -> Self::Params<'_>;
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

/// The chain, in the order stages run. Progress: a stage starts at the sum of the shares of
/// those before it.
pub const CHAIN: [Spec; 10] = [
    READ,
    super::register::RegisterStage::SPEC,
    super::clean::CleanStage::SPEC,
    super::ground::GroundStage::SPEC,
    super::stems::StemsStage::SPEC,
    super::dbh::DbhStage::SPEC,
    super::tree_models::SegmentStage::SPEC,
    super::height::HeightStage::SPEC,
    super::tree_models::QsmStage::SPEC,
    super::biomass::BiomassStage::SPEC,
];

/// Where `name` sits in [`CHAIN`]: its position and the share of the job done when it starts.
pub fn position(name: &str) -> Option<(usize, f64)> {
    let k = CHAIN.iter().position(|s| s.name == name)?;
    Some((k, CHAIN[..k].iter().map(|s| s.share).sum()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_chain_is_named_once_each_and_its_shares_fill_one_job() {
        let mut names: Vec<&str> = CHAIN.iter().map(|s| s.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), CHAIN.len());
        let total: f64 = CHAIN.iter().map(|s| s.share).sum();
        assert!((total - 1.0).abs() < 1e-9, "{total}");
        assert!(CHAIN.iter().all(|s| s.share > 0.0));
    }

    #[test]
    fn phases_run_in_order_plot_then_tiles_then_merged() {
        let rank = |s: &Spec| match s.scope {
            Scope::Input | Scope::Plot => 0,
            Scope::Tile => 1,
            Scope::Merged => 2,
        };
        // Read runs per tile too (a tile reads its window), so it is ranked with the tiles.
        let ranks: Vec<i32> = CHAIN[1..].iter().map(rank).collect();
        assert!(ranks.windows(2).all(|w| w[0] <= w[1]), "{ranks:?}");
        for s in &CHAIN[1..] {
            let tiled = s.scope == Scope::Tile;
            assert_eq!(tiled, !matches!(s.merge, Merge::Whole), "{}", s.name);
        }
    }

    #[test]
    fn progress_starts_where_the_stages_before_end() {
        assert_eq!(position("read"), Some((0, 0.0)));
        let (k, at) = position("ground").expect("ground");
        assert_eq!(k, 3);
        assert!((at - 0.25).abs() < 1e-9, "{at}");
        assert!(position("no such stage").is_none());
    }
}
