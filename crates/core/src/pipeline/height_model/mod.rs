//! Heights where the scan cannot give them: a height–diameter model of the plot (Näslund 1936,
//! H = 1.3 + D² / (a + b·D)², D in cm, H in m), fitted robustly on the trees whose tops the
//! scan saw, gives the height of a tree that has none, or whose doubted height (a flag on its
//! top; every height with `doubted_only` off) is implausible against the model: more than
//! `k_sigma` residual SDs off in log height, or `k_unseen` for a tree whose top the scan may
//! not have seen (`top_occluded`, `height_from_chm`, `top_unseen`: such a height is often
//! right, so the flag alone does not replace it). A `top_unseen` height is a lower bound: the
//! model raises it when well above, never lowers it. Such a tree keeps its measured
//! height in `height_measured_m`, takes the model's, is flagged `height_modelled` with the
//! reason, and its height's SD (the model's prediction error) enters the Monte Carlo in place
//! of the measurement's. A plot with too few well-measured trees, or whose heights do not
//! follow a curve (residual SD above `max_sd_log`), gets no model: its heights stay as
//! measured and flagged.
//!
//! Merged scope: the model is fitted on every tree of the plot, after the tiles are merged.
use serde::{Deserialize, Serialize};

use crate::params::check::Check;

pub mod fit;

/// The plot's height–diameter model.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct HdParams {
    /// Fit a model and use it for the heights the scan did not see.
    pub enabled: bool,
    /// Well-measured trees (DBH and a seen top) a model needs (count).
    pub min_trees: usize,
    /// A measured height this many residual SDs (log height) off the model is implausible.
    pub k_sigma: f64,
    /// Only heights something puts in doubt (`top_occluded`, `height_from_chm`,
    /// `top_unseen`, `top_hidden`) are tested against the model (default true); false tests
    /// every measured height (`k_sigma`).
    pub doubted_only: bool,
    /// The same for a tree whose top the scan may not have seen (`top_occluded`,
    /// `height_from_chm`).
    pub k_unseen: f64,
    /// A model whose residual SD (log height) is above this is not used: the plot's heights
    /// do not follow one curve (mixed stands, or a scan that saw few tops).
    pub max_sd_log: f64,
    /// Trees further than this many robust SDs off the fit are left out of the next fit.
    pub trim_sigma: f64,
    /// Fit, trim, refit: this many rounds.
    pub rounds: usize,
    /// The model is used within the fitted DBH range widened by this share on each side
    /// (fraction): beyond it an extrapolated height is no better than the measured one.
    pub range_margin: f64,
}

impl Default for HdParams {
    fn default() -> Self {
        HdParams {
            enabled: true,
            min_trees: 8,
            k_sigma: 3.0,
            doubted_only: true,
            k_unseen: 2.0,
            max_sd_log: 0.2,
            trim_sigma: 2.5,
            rounds: 3,
            range_margin: 0.25,
        }
    }
}

impl HdParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.count("height_model.min_trees", self.min_trees, 3, 100_000);
        c.range("height_model.k_sigma", self.k_sigma, 1.0, 20.0);
        c.range("height_model.k_unseen", self.k_unseen, 0.5, 20.0);
        c.range("height_model.max_sd_log", self.max_sd_log, 0.01, 2.0);
        c.range("height_model.trim_sigma", self.trim_sigma, 1.0, 20.0);
        c.count("height_model.rounds", self.rounds, 1, 20);
        c.range("height_model.range_margin", self.range_margin, 0.0, 2.0);
    }
}

/// Where a tree's height came from.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum HeightSource {
    /// The scan: the tree's own top (or the canopy model above it, flagged).
    Tls,
    /// The plot's height–diameter model.
    HdModel,
    /// A UAV or airborne lidar cloud of the plot: the apex of the tree's crown seen from above
    /// (`pipeline::fusion`).
    Uav,
}

impl HeightSource {
    /// Its name in CSV.
    pub fn as_str(&self) -> &'static str {
        match self {
            HeightSource::Tls => "tls",
            HeightSource::HdModel => "hd_model",
            HeightSource::Uav => "uav",
        }
    }
}

/// A fitted Näslund model, H = 1.3 + D² / (a + b·D)².
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HdModel {
    /// `a` (cm m^-1/2).
    pub a: f64,
    /// `b` (m^-1/2).
    pub b: f64,
    /// Trees in the final fit.
    pub trees: usize,
    /// Well-measured trees offered to the fit (the rest were trimmed).
    pub candidates: usize,
    /// SD of the fit's residuals in log height (the relative height error of a modelled tree).
    pub sd_log: f64,
    /// RMSE of the fit's heights (m).
    pub rmse_m: f64,
    /// DBH range of the fitted trees (cm).
    pub dbh_range_cm: [f64; 2],
    /// Trees that took the model's height.
    pub modelled: usize,
    /// Whether its heights were used (`false`: its residual SD is above
    /// `height_model.max_sd_log`).
    pub used: bool,
    /// The fitted trees' DBH (cm) and height (m), for the report's curve.
    pub points: Vec<[f64; 2]>,
}

impl HdModel {
    /// The model's height at `dbh_cm` (m).
    pub fn height(&self, dbh_cm: f64) -> f64 {
        let s = self.a + self.b * dbh_cm;
        1.3 + dbh_cm * dbh_cm / (s * s)
    }

    /// Whether the model is used at `dbh_cm` (within the fitted range and its margin).
    pub(crate) fn covers(&self, dbh_cm: f64, margin: f64) -> bool {
        let [lo, hi] = self.dbh_range_cm;
        let w = (hi - lo).max(1.0) * margin;
        dbh_cm >= lo - w && dbh_cm <= hi + w
    }
}
