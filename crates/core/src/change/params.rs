//! The parameters of change between campaigns: co-registration, tree matching and the
//! per-tree change flags.
use serde::{Deserialize, Serialize};

use super::icp::IcpParams;
use super::m3c2::M3c2Params;
use crate::params::check::Check;

/// How two campaigns of a plot are co-registered, their trees matched and their change judged.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct ChangeParams {
    /// A monument whose position, under the fit of the others, is off by more than this has
    /// moved between the campaigns: it is named and left out of the fit (m; default 0.005 —
    /// stable monuments move below 2.5 mm).
    pub monument_tolerance_m: f64,
    /// Fewest stable monuments a monument fit needs; with fewer, marker-free co-registration
    /// from stem positions is used (default 3).
    pub min_monuments: usize,
    /// Marker-free co-registration: stems (breast-height centres) of the two campaigns agree
    /// within this after the coarse match (m; default 0.3).
    pub stem_tolerance_m: f64,
    /// Marker-free co-registration: the coarse match (the stem constellation) uses this many
    /// stems of largest DBH per campaign; the refits then pair all of them (default 25: its
    /// search grows with a high power of the stems — 220 stems do not finish in minutes — and
    /// the large trees are the ones that survive).
    pub coarse_stems: usize,
    /// Fewest matched stems a marker-free co-registration needs (default 6).
    pub min_stems: usize,
    /// A co-registration whose residual RMS (monuments or stems) exceeds this fails its QC (m;
    /// default 0.01).
    pub max_rmse_m: f64,
    /// The uncertainty of the co-registration is reported as the displacement of a point this
    /// far from the centre of the fit (m; default 20).
    pub error_radius_m: f64,
    /// A tree of one campaign and a tree of the other further apart than this after
    /// co-registration are never the same tree (m; default 0.75).
    pub match_radius_m: f64,
    /// A matched tree with another candidate within this of its match distance is `ambiguous`
    /// (m; default 0.2).
    pub ambiguity_m: f64,
    /// Typical DBH growth, the centre of the matching cost's growth term (cm yr⁻¹; default 0.5).
    pub typical_growth_cm_yr: f64,
    /// Fastest plausible DBH growth: a pair growing faster is not matched, a survivor growing
    /// faster is flagged (cm yr⁻¹; default 2.0).
    pub max_growth_cm_yr: f64,
    /// A pair whose DBH shrank by more than this is not matched (cm; default 1.5).
    pub max_shrink_cm: f64,
    /// Weight of the DBH term in the matching cost, in metres of distance per cm of DBH off
    /// the typical growth (m cm⁻¹; default 0.05).
    pub dbh_cost_m_per_cm: f64,
    /// Interval between the campaigns when it is not given (years; 0 = unknown, no rates).
    pub years: f64,
    /// Lowest stem-curve section paired for ΔDBH (m above ground; default 0.8).
    pub section_min_m: f64,
    /// Highest stem-curve section paired for ΔDBH (m above ground; default 2.5).
    pub section_max_m: f64,
    /// Two sections pair when their heights above ground agree within this (m; default 0.02).
    pub section_pair_m: f64,
    /// Floor of one section diameter's SD, for what its fit residual does not show (bark,
    /// out-of-roundness; cm; default 0.1).
    pub section_sd_cm: f64,
    /// A survivor's height dropping by more than this is flagged `height_dropped` (m;
    /// default 5).
    pub max_height_drop_m: f64,
    /// A matched tree whose height fell below this share of its first height is standing
    /// dead or broken: fate `died` (default 0.5).
    pub dead_height_share: f64,
    /// The inventory's DBH threshold: ingrowth is a new tree above it, at most this plus the
    /// fastest growth over the interval (cm; default 10).
    pub dbh_threshold_cm: f64,
    /// Around a vanished tree, the later canopy height model is searched this far for a stump
    /// (m; default 0.5).
    pub stump_search_m: f64,
    /// A stump stands at least this high (m; default 0.15).
    pub stump_min_m: f64,
    /// … and at most this high (m; default 1.5).
    pub stump_max_m: f64,
    /// Monte Carlo draws of the plot change (default 2000).
    pub draws: usize,
    /// Seed of the plot change's Monte Carlo (default 32).
    pub seed: u64,
    /// ICP on ground and lower stems: refines a marker-free co-registration, checks a
    /// monument one.
    pub icp: IcpParams,
    /// Compare the two campaigns' ground by M3C2 when both runs kept it (stable.laz; default
    /// true).
    pub terrain: bool,
    /// The terrain's M3C2; its `registration_error_m` (default 5 mm) is the floor of the
    /// co-registration error every level of detection carries.
    pub m3c2: M3c2Params,
}

impl Default for ChangeParams {
    fn default() -> Self {
        ChangeParams {
            monument_tolerance_m: 0.005,
            min_monuments: 3,
            stem_tolerance_m: 0.3,
            coarse_stems: 25,
            min_stems: 6,
            max_rmse_m: 0.01,
            error_radius_m: 20.0,
            match_radius_m: 0.75,
            ambiguity_m: 0.2,
            typical_growth_cm_yr: 0.5,
            max_growth_cm_yr: 2.0,
            max_shrink_cm: 1.5,
            dbh_cost_m_per_cm: 0.05,
            years: 0.0,
            section_min_m: 0.8,
            section_max_m: 2.5,
            section_pair_m: 0.02,
            section_sd_cm: 0.1,
            max_height_drop_m: 5.0,
            dead_height_share: 0.5,
            dbh_threshold_cm: 10.0,
            stump_search_m: 0.5,
            stump_min_m: 0.15,
            stump_max_m: 1.5,
            draws: 2000,
            seed: 32,
            icp: IcpParams::default(),
            terrain: true,
            m3c2: M3c2Params::default(),
        }
    }
}

impl ChangeParams {
    /// Range checks, each failure naming its field under `change.`.
    pub fn validate(&self) -> crate::error::Result<()> {
        let mut c = Check::default();
        c.range("monument_tolerance_m", self.monument_tolerance_m, 1e-5, 1.0);
        c.count("min_monuments", self.min_monuments, 3, 1000);
        c.range("stem_tolerance_m", self.stem_tolerance_m, 0.01, 5.0);
        c.count("coarse_stems", self.coarse_stems, 3, 1000);
        c.count("min_stems", self.min_stems, 3, 100_000);
        c.range("max_rmse_m", self.max_rmse_m, 1e-5, 1.0);
        c.range("error_radius_m", self.error_radius_m, 0.0, 1000.0);
        c.range("match_radius_m", self.match_radius_m, 0.01, 10.0);
        c.range("ambiguity_m", self.ambiguity_m, 0.0, 10.0);
        c.range("typical_growth_cm_yr", self.typical_growth_cm_yr, 0.0, 10.0);
        c.range("max_growth_cm_yr", self.max_growth_cm_yr, 0.0, 20.0);
        c.range("max_shrink_cm", self.max_shrink_cm, 0.0, 50.0);
        c.range("dbh_cost_m_per_cm", self.dbh_cost_m_per_cm, 0.0, 10.0);
        c.range("years", self.years, 0.0, 200.0);
        c.range("section_min_m", self.section_min_m, 0.0, 50.0);
        c.range(
            "section_max_m",
            self.section_max_m,
            self.section_min_m,
            50.0,
        );
        c.range("section_pair_m", self.section_pair_m, 0.0, 1.0);
        c.range("section_sd_cm", self.section_sd_cm, 0.0, 10.0);
        c.range("max_height_drop_m", self.max_height_drop_m, 0.0, 100.0);
        c.range("dead_height_share", self.dead_height_share, 0.0, 1.0);
        c.range("dbh_threshold_cm", self.dbh_threshold_cm, 0.0, 500.0);
        c.range("stump_search_m", self.stump_search_m, 0.0, 5.0);
        c.range("stump_min_m", self.stump_min_m, 0.0, 10.0);
        c.range("stump_max_m", self.stump_max_m, self.stump_min_m, 10.0);
        c.count("draws", self.draws, 10, 1_000_000);
        self.icp.validate(&mut c);
        self.m3c2.validate(&mut c);
        c.finish("change")
    }

    /// The fastest plausible DBH growth over `years` plus what a shrink may hide (cm).
    pub(crate) fn max_gain_cm(&self, years: f64) -> f64 {
        self.max_growth_cm_yr * years + self.max_shrink_cm
    }
}
