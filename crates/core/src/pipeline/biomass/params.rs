//! The biomass stage's parameters: route, carbon fraction, wood-density default, Monte Carlo
//! settings, root-to-shoot ratio and user equations, with their defaults and range checks.
use serde::{Deserialize, Serialize};

use crate::params::check::Check;
use crate::plot::BiomassRoute;

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum EquationForm {
    /// AGB = a · D^b
    Power,
    /// AGB = exp(a + b · ln D)
    Log,
    /// AGB = exp(a + b · ln(D² H)), H in m (a local allometry with height)
    LogD2h,
    /// AGB = exp(a + b · ln(ρ D² H)), ρ in g cm⁻³ (with wood density, as Chave et al. 2014)
    LogRhoD2h,
}

/// A published species or group equation, AGB in kg from DBH in cm.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct UserEquation {
    /// Binomial, genus, or `*` for any tree.
    pub taxon: String,
    pub form: EquationForm,
    pub a: f64,
    pub b: f64,
    /// Residual standard error in log space (Monte Carlo); 0 for none.
    #[serde(default)]
    pub rse: f64,
    /// DBH range (cm) the equation was fitted on; trees outside get no estimate from it.
    #[serde(default)]
    pub dbh_min_cm: Option<f64>,
    #[serde(default)]
    pub dbh_max_cm: Option<f64>,
}

/// Biomass, carbon and uncertainty.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct BiomassParams {
    pub route: BiomassRoute,
    /// Carbon fraction of dry biomass (IPCC 2006 default 0.47).
    pub carbon_fraction: f64,
    /// Carbon fraction SD for Monte Carlo (IPCC range 0.44–0.50 ≈ ±2σ).
    pub carbon_fraction_sd: f64,
    /// Wood density when no species/genus/family match (g cm⁻³).
    pub default_wood_density: f64,
    /// SD of the default wood density (g cm⁻³).
    pub default_wood_density_sd: f64,
    /// Biomass expansion factor from stem to whole-tree above-ground biomass (volume route).
    pub bef: f64,
    /// Monte Carlo draws.
    pub draws: usize,
    /// Monte Carlo seed.
    pub seed: u64,
    /// Bins of the plot's carbon histogram (`carbon_histogram`); 30 resolve a 1 000-draw
    /// distribution's shape without mostly empty bins.
    pub histogram_bins: usize,
    /// DBH measurement SD floor (cm), added to the fit RMSE.
    pub dbh_sd_cm: f64,
    /// Height measurement SD as a fraction of height.
    pub height_sd_frac: f64,
    /// Root-to-shoot ratio for below-ground biomass; 0 disables.
    pub root_shoot: f64,
    /// Take the ratio from IPCC 2006 Table 4.4 by the plot's forest type and AGB class
    /// (falls back to `root_shoot` for a forest type without an entry).
    pub root_shoot_ipcc: bool,
    /// User allometric equations (route `user`, or `auto` when one matches).
    pub equations: Vec<UserEquation>,
    /// Carbon fraction by species or genus (e.g. `{"Pinus": 0.51}`), over `carbon_fraction`.
    pub carbon_fraction_by_taxon: std::collections::BTreeMap<String, f64>,
    /// Without a plot geometry, the plot area is the convex hull of the ground points (off in
    /// the `single_tree` preset: a lone tree has no area).
    pub area_from_hull: bool,
}

impl Default for BiomassParams {
    fn default() -> Self {
        BiomassParams {
            route: BiomassRoute::Auto,
            carbon_fraction: 0.47,
            carbon_fraction_sd: 0.015,
            default_wood_density: 0.5,
            default_wood_density_sd: 0.1,
            bef: 1.3,
            draws: 1000,
            seed: 42,
            histogram_bins: 30,
            dbh_sd_cm: 0.5,
            height_sd_frac: 0.1,
            root_shoot: 0.0,
            root_shoot_ipcc: false,
            equations: Vec::new(),
            carbon_fraction_by_taxon: Default::default(),
            area_from_hull: true,
        }
    }
}

impl BiomassParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("biomass.carbon_fraction", self.carbon_fraction, 0.3, 0.65);
        c.range(
            "biomass.carbon_fraction_sd",
            self.carbon_fraction_sd,
            0.0,
            0.1,
        );
        c.range(
            "biomass.default_wood_density",
            self.default_wood_density,
            0.05,
            1.6,
        );
        c.range(
            "biomass.default_wood_density_sd",
            self.default_wood_density_sd,
            0.0,
            0.5,
        );
        c.range("biomass.bef", self.bef, 1.0, 5.0);
        c.count("biomass.draws", self.draws, 1, 1_000_000);
        c.count("biomass.histogram_bins", self.histogram_bins, 1, 1000);
        c.range("biomass.dbh_sd_cm", self.dbh_sd_cm, 0.0, 10.0);
        c.range("biomass.height_sd_frac", self.height_sd_frac, 0.0, 1.0);
        c.range("biomass.root_shoot", self.root_shoot, 0.0, 2.0);
        for (k, e) in self.equations.iter().enumerate() {
            let f = |n: &str| format!("biomass.equations[{k}].{n}");
            c.holds(
                !e.taxon.trim().is_empty(),
                &format!("{} must name a binomial, a genus or *", f("taxon")),
            );
            c.range(&f("a"), e.a, -1e6, 1e6);
            c.range(&f("b"), e.b, -100.0, 100.0);
            c.range(&f("rse"), e.rse, 0.0, 2.0);
            for (n, v) in [("dbh_min_cm", e.dbh_min_cm), ("dbh_max_cm", e.dbh_max_cm)] {
                if let Some(v) = v {
                    c.range(&f(n), v, 0.0, 1500.0);
                }
            }
            if let (Some(lo), Some(hi)) = (e.dbh_min_cm, e.dbh_max_cm) {
                c.holds(
                    lo < hi,
                    &format!("{} must be below {}", f("dbh_min_cm"), f("dbh_max_cm")),
                );
            }
        }
        for (taxon, cf) in &self.carbon_fraction_by_taxon {
            c.range(
                &format!("biomass.carbon_fraction_by_taxon.{taxon}"),
                *cf,
                0.3,
                0.65,
            );
        }
    }
}
