//! Tree tops from the sensor that sees them: a UAV or airborne lidar cloud of the same plot,
//! in the same frame, gives the tops TLS cannot see from below. Its canopy height model over
//! the TLS terrain (a ground-based scan sees the ground best) is searched for crown apices
//! (local maxima in a height-dependent window); each apex is linked one to one to the nearest
//! TLS stem within its crown's reach; a linked tree takes the apex when its TLS top was not
//! seen or lies well below it. Suppressed trees under another crown have no apex of their own
//! and keep the TLS height (the ground-based scan sees them best). A QC first checks that the
//! two clouds are of one plot in one frame: enough stems linked, and the apices agreeing with
//! the TLS tops that were seen.
use serde::{Deserialize, Serialize};

use crate::params::check::Check;

mod apex;
mod coreg;
mod tops;

pub use coreg::{CoregReport, PlanMotion, coregister};
pub use tops::tops;

/// How an aerial cloud's tops are fused with the TLS trees (`params.fusion`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct FusionParams {
    /// Cell of the aerial canopy height model (m; default 0.25).
    pub cell_m: f64,
    /// An apex is no lower than any cell within this share of its height (default 0.05:
    /// 1.25 m at 25 m, within a conifer's crown radius: wider, a tree beside a taller
    /// neighbour loses its apex to the neighbour's crown; 0.08 gave 0.98 m height RMSE on
    /// the five-station test plot, 0.05 gives 0.48 m), …
    pub window_share: f64,
    /// … and never within less than this (m; default 0.75) …
    pub window_min_m: f64,
    /// … nor more (m; default 3).
    pub window_max_m: f64,
    /// Apices below this height above the terrain are no tree tops (m; default 3).
    pub min_height_m: f64,
    /// A stem links to an apex within this share of the apex's height in plan of where its
    /// top should be (its base moved by its lean; default 0.08: 1.6 m at 20 m — wider, a
    /// suppressed tree beside an undetected dominant takes the dominant's apex) …
    pub link_share: f64,
    /// … and never less than this (m; default 1).
    pub link_min_m: f64,
    /// A tree whose seen TLS top lies more than this below its apex takes the apex (m;
    /// default 0.5: aerial lidar misses an apex by less, TLS misses tall ones by metres).
    pub gain_m: f64,
    /// SD of an aerial height, for the Monte Carlo (m; default 0.3).
    pub height_sd_m: f64,
    /// Every tree's `canopy_m` is the aerial canopy's highest within this of where its top
    /// stands (m; default 0.5: the stem's lean is known to a degree or two); the
    /// height–diameter model gives no height above it.
    pub ceiling_m: f64,
    /// QC: at least this share of the TLS trees links to an apex (default 0.3; suppressed
    /// trees have none).
    pub min_linked_share: f64,
    /// A linked tree whose seen TLS top lies within this of its apex agrees with it (m;
    /// default 1; reported: a dominant's top seen from below may be metres short, so
    /// agreement is no test of the frame).
    pub agree_m: f64,
    /// QC: the median offset of the linked apices from where their stems' tops should be is
    /// at most this (m; default 1: in one frame an apex stands over its stem, leaning as it
    /// leans; in a wrong one the links fall anywhere within their reach).
    pub max_offset_m: f64,
    /// Putting the TLS into the aerial cloud's frame first.
    pub coregister: CoregParams,
}

impl Default for FusionParams {
    fn default() -> Self {
        FusionParams {
            cell_m: 0.25,
            window_share: 0.05,
            window_min_m: 0.75,
            window_max_m: 3.0,
            min_height_m: 3.0,
            link_share: 0.08,
            link_min_m: 1.0,
            gain_m: 0.5,
            height_sd_m: 0.3,
            ceiling_m: 0.5,
            min_linked_share: 0.3,
            agree_m: 1.0,
            max_offset_m: 1.0,
            coregister: CoregParams::default(),
        }
    }
}

impl FusionParams {
    /// Range checks naming each field that fails (under `fusion.`).
    pub fn validate(&self, c: &mut Check) {
        c.range("fusion.cell_m", self.cell_m, 0.05, 5.0);
        c.range("fusion.window_share", self.window_share, 0.0, 1.0);
        c.range("fusion.window_min_m", self.window_min_m, 0.1, 20.0);
        c.range(
            "fusion.window_max_m",
            self.window_max_m,
            self.window_min_m,
            50.0,
        );
        c.range("fusion.min_height_m", self.min_height_m, 0.0, 100.0);
        c.range("fusion.link_share", self.link_share, 0.0, 1.0);
        c.range("fusion.link_min_m", self.link_min_m, 0.1, 20.0);
        c.range("fusion.gain_m", self.gain_m, 0.0, 20.0);
        c.range("fusion.height_sd_m", self.height_sd_m, 0.0, 10.0);
        c.range("fusion.ceiling_m", self.ceiling_m, 0.0, 5.0);
        c.range("fusion.min_linked_share", self.min_linked_share, 0.0, 1.0);
        c.range("fusion.agree_m", self.agree_m, 0.0, 50.0);
        c.range("fusion.max_offset_m", self.max_offset_m, 0.0, 20.0);
        self.coregister.validate(c);
    }
}

/// How the TLS is put into the aerial cloud's frame (`params.fusion.coregister`): the two
/// canopy height models correlated over handedness, heading and shift, coarse to fine; the
/// height shift from the ground both see.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct CoregParams {
    /// Co-register before the chain runs (default true; false: the clouds are taken to share
    /// their frame, as a plot scanned and flown with one GNSS base may).
    pub enabled: bool,
    /// Cell of both clouds' ground and canopy grids (m; default 0.5).
    pub cell_m: f64,
    /// The lowest (highest) point of a cell counts as ground (top) only with another of the
    /// cell within this above (below) it (m; default 0.5: a lone point is multipath or air).
    pub support_m: f64,
    /// The ground under a canopy cell is the lowest within this (m; default 1.5).
    pub ground_window_m: f64,
    /// Apices lower than this above ground are not paired (m; default 5: shrubs and
    /// regrowth differ between views).
    pub min_height_m: f64,
    /// At most this many apices of each cloud, the highest, are paired (default 400).
    pub max_apices: usize,
    /// Heading step of the search (degrees; default 2).
    pub heading_step_deg: f64,
    /// Cell of the search's coarse canopy grids (m; default 2; coarser when the search would
    /// take more than `max_evaluations`).
    pub search_cell_m: f64,
    /// Cell comparisons the coarse search may make (default 2·10⁹: a few seconds).
    pub max_evaluations: f64,
    /// Distinct peaks of the coarse search polished (default 12).
    pub refined: usize,
    /// A fit counts only where at least this share of the TLS canopy cells falls on aerial
    /// canopy cells (default 0.5).
    pub min_overlap: f64,
    /// QC: the canopies correlate at least this much under the fit (default 0.5).
    pub min_correlation: f64,
    /// QC: the runner-up solution correlates at most this share of the best's (default 0.8).
    pub max_ambiguity: f64,
    /// A runner-up is another solution when its heading differs by more than this (degrees;
    /// default 10) …
    pub distinct_deg: f64,
    /// … or its shift by more than this (m; default 3), or it is mirrored.
    pub distinct_m: f64,
    /// Apices within this of each other under the fit pair (m; default 1.5).
    pub pair_m: f64,
    /// The TLS is moved only when the motion moves some canopy cell by more than this and
    /// than twice its standard error there (m; default 0.1): a smaller correction is the
    /// fit's noise, and moving a cloud re-grids every stage.
    pub min_move_m: f64,
    /// Width of the densest band of ground height differences that gives the height shift
    /// (m; default 0.5).
    pub ground_band_m: f64,
    /// QC: at least this many ground cells in the band (default 20).
    pub min_ground_cells: usize,
}

impl Default for CoregParams {
    fn default() -> Self {
        CoregParams {
            enabled: true,
            cell_m: 0.5,
            support_m: 0.5,
            ground_window_m: 1.5,
            min_height_m: 5.0,
            max_apices: 400,
            heading_step_deg: 2.0,
            search_cell_m: 2.0,
            max_evaluations: 2e9,
            refined: 12,
            min_overlap: 0.5,
            min_correlation: 0.5,
            max_ambiguity: 0.8,
            distinct_deg: 10.0,
            distinct_m: 3.0,
            pair_m: 1.5,
            min_move_m: 0.1,
            ground_band_m: 0.5,
            min_ground_cells: 20,
        }
    }
}

impl CoregParams {
    fn validate(&self, c: &mut Check) {
        let k = |f: &str| format!("fusion.coregister.{f}");
        c.range(&k("cell_m"), self.cell_m, 0.1, 5.0);
        c.range(&k("support_m"), self.support_m, 0.01, 10.0);
        c.range(&k("ground_window_m"), self.ground_window_m, 0.0, 20.0);
        c.range(&k("min_height_m"), self.min_height_m, 0.0, 100.0);
        c.count(&k("max_apices"), self.max_apices, 3, 100_000);
        c.range(&k("heading_step_deg"), self.heading_step_deg, 0.1, 30.0);
        c.range(&k("search_cell_m"), self.search_cell_m, self.cell_m, 100.0);
        c.range(&k("max_evaluations"), self.max_evaluations, 1e6, 1e12);
        c.count(&k("refined"), self.refined, 1, 1000);
        c.range(&k("min_overlap"), self.min_overlap, 0.01, 1.0);
        c.range(&k("min_correlation"), self.min_correlation, -1.0, 1.0);
        c.range(&k("max_ambiguity"), self.max_ambiguity, 0.0, 1.0);
        c.range(&k("distinct_deg"), self.distinct_deg, 0.0, 180.0);
        c.range(&k("distinct_m"), self.distinct_m, 0.0, 100.0);
        c.range(&k("pair_m"), self.pair_m, 0.1, 20.0);
        c.range(&k("min_move_m"), self.min_move_m, 0.0, 100.0);
        c.range(&k("ground_band_m"), self.ground_band_m, 0.01, 10.0);
        c.count(&k("min_ground_cells"), self.min_ground_cells, 1, 10_000_000);
    }
}

/// What the fusion did, in the plot summary (`summary.fusion`).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct FusionReport {
    /// Points of the aerial scans.
    pub points: usize,
    /// Crown apices found in their canopy height model.
    pub apices: usize,
    /// TLS trees linked to an apex.
    pub linked: usize,
    /// Linked trees whose height is now the apex's (`height_source = uav`).
    pub heights_from_aerial: usize,
    /// Median apex − TLS top of the linked trees whose top TLS saw (m).
    pub median_difference_m: Option<f64>,
    /// Of those, the ones within `agree_m` of their apex.
    pub agreeing: usize,
    /// Median offset of a linked apex from where its stem's top should be (plan distance less
    /// the lean over the height, m).
    pub median_offset_m: Option<f64>,
    /// The TLS put into the aerial cloud's frame (`fusion.coregister`).
    pub coregistration: Option<CoregReport>,
    /// Whether the aerial cloud was used.
    pub pass: bool,
    /// Why not.
    pub reason: Option<String>,
}
