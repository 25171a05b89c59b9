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

mod tops;

pub use tops::tops;

/// How an aerial cloud's tops are fused with the TLS trees (`params.fusion`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct FusionParams {
    /// Cell of the aerial canopy height model (m; default 0.25).
    pub cell_m: f64,
    /// An apex is no lower than any cell within this share of its height (default 0.08:
    /// 2 m at 25 m, about a conifer's crown radius), …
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
}

impl Default for FusionParams {
    fn default() -> Self {
        FusionParams {
            cell_m: 0.25,
            window_share: 0.08,
            window_min_m: 0.75,
            window_max_m: 3.0,
            min_height_m: 3.0,
            link_share: 0.08,
            link_min_m: 1.0,
            gain_m: 0.5,
            height_sd_m: 0.3,
            min_linked_share: 0.3,
            agree_m: 1.0,
            max_offset_m: 1.0,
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
        c.range("fusion.min_linked_share", self.min_linked_share, 0.0, 1.0);
        c.range("fusion.agree_m", self.agree_m, 0.0, 50.0);
        c.range("fusion.max_offset_m", self.max_offset_m, 0.0, 20.0);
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
    /// Whether the aerial cloud was used.
    pub pass: bool,
    /// Why not.
    pub reason: Option<String>,
}
