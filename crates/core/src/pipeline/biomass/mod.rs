//! Biomass and carbon per tree and per plot, with Monte Carlo uncertainty.
//!
//! Wood density follows BIOMASS::getWoodDensity: species mean, else genus mean (of species
//! means), else family mean (of genus means), else the plot default; each level carries the
//! prior SD of Chave/BIOMASS `sd_10`. The table itself is data (GWDD, loaded by `io::tables`).
use serde::Serialize;

use super::stage::StageMetrics;
use super::stage::{Merge, Scope, Spec, Stage};
pub use crate::plot::BiomassRoute;
use crate::plot::ForestType;

mod allometry;
pub mod local;
mod monte_carlo;
mod params;
mod wood_density;

pub(crate) use allometry::curve_volume;
use allometry::root_shoot_ratio;
pub use allometry::{CHAVE2014_RSE, Chave2005, chave2014};
pub(crate) use allometry::{Model, choose};
pub use monte_carlo::{Histogram, Interval, PlotCarbon, SourceShare, TreeCarbon};
pub(crate) use monte_carlo::{Sources, TreeErrors, carbon_fraction_draws, tree_rng};
use monte_carlo::{Totals, draw_trees, plot_carbon, source_shares};
pub use params::{BiomassParams, EquationForm, UserEquation};
pub(crate) use wood_density::Resolved;
use wood_density::resolve;
pub use wood_density::{
    SD_FAMILY, SD_GENUS, SD_SPECIES, TaxonMean, WdLevel, WoodDensity, taxon_means,
};

/// What the biomass stage needs of one tree.
#[derive(Clone, Debug)]
pub struct TreeInput {
    pub dbh_cm: Option<f64>,
    pub height_m: Option<f64>,
    /// SD of the height when it is not the scan's measurement (a modelled height: the model's
    /// prediction error, m); `None`: `height_sd_frac` of the height.
    pub height_sd_m: Option<f64>,
    /// DBH fit error (cm), added to the measurement SD in quadrature; `None` when unknown (a DBH
    /// without a circle fit, a table without `fit_rmse_cm`): the draws take the measurement SD
    /// alone and the tree is marked `dbh_error_unknown`.
    pub dbh_err_cm: Option<f64>,
    /// Stem volume (m³), expanded to the whole tree by `bef`.
    pub volume_m3: Option<f64>,
    /// Whole-tree wood volume, stem and branches, from a QSM (m³): no expansion factor.
    pub whole_volume_m3: Option<f64>,
    pub species: Option<String>,
    pub wood_density: Option<f64>,
    /// Counted in plot totals.
    pub inside: bool,
}

/// Per-tree carbon with Monte Carlo intervals, and plot totals over trees flagged `inside`.
/// `forest` (the plot's forest type) selects the IPCC root-to-shoot ratio when enabled.
pub fn run(
    trees: &[TreeInput],
    area_ha: f64,
    forest: Option<ForestType>,
    default_species: Option<&str>,
    table: &WoodDensity,
    p: &BiomassParams,
) -> (Vec<TreeCarbon>, PlotCarbon) {
    let cf_draws = carbon_fraction_draws(p);
    let plans = plans(trees, default_species, table, p);
    let agb_inside = inside_agb_kg(trees, &plans, p);
    let per_ha = per_hectare(area_ha);
    let (rs, rs_source) = root_shoot_ratio(p, forest, agb_inside * per_ha);
    let simulate = |only: Sources| draw_trees(trees, &plans, rs, p, &cf_draws, only);
    let per_tree = simulate(Sources::ALL);
    let totals = Totals::of(&per_tree, trees, p.draws);
    let plot_c = plot_carbon(&per_tree, trees, rs, &cf_draws, p.carbon_fraction, true);
    let histogram = Histogram::of(&plot_c, p.histogram_bins, per_ha);
    // Each error source alone: the spread it would give with the others held at their values.
    let uncertainty = source_shares(
        |only| {
            let cf = only.carbon_fraction;
            plot_carbon(&simulate(only), trees, rs, &cf_draws, p.carbon_fraction, cf)
        },
        per_ha,
    );
    let total = Interval::of(plot_c);
    let carbon = total.scaled(per_ha);
    let plot = PlotCarbon {
        area_ha,
        trees_counted: totals.counted,
        trees_without_biomass: totals.missing,
        routes: totals.routes,
        wd_levels: totals.wd_levels,
        agb_mg_ha: Interval::of(totals.agb_draws).scaled(per_ha),
        bgb_mg_ha: totals.bgb_kg * per_ha,
        root_shoot: rs,
        root_shoot_source: rs_source,
        co2e_mg_ha: carbon.scaled(CO2_PER_C),
        carbon_mg_ha: carbon,
        carbon_kg: total,
        draws: p.draws,
        seed: p.seed,
        wood_density_source: table.source.clone(),
        carbon_histogram: histogram,
        uncertainty,
    };
    (per_tree.into_iter().map(|(t, _)| t).collect(), plot)
}

/// kg in a Mg (t): a unit conversion, not a parameter.
const KG_PER_MG: f64 = 1000.0;
/// CO₂ per carbon by mass, the molar masses 44 / 12: a physical constant, not a parameter.
pub const CO2_PER_C: f64 = 44.0 / 12.0;

/// Each tree's wood density and model, resolved once for all the Monte Carlo runs.
fn plans(
    trees: &[TreeInput],
    default_species: Option<&str>,
    table: &WoodDensity,
    p: &BiomassParams,
) -> Vec<(Resolved, Option<Model>)> {
    trees
        .iter()
        .map(|t| {
            let r = resolve(t, default_species, table, p);
            let m = choose(p, t, r.species.as_deref());
            (r, m)
        })
        .collect()
}

/// The point-estimate AGB (kg) of the trees inside the plot, which picks the IPCC
/// root-to-shoot class.
fn inside_agb_kg(
    trees: &[TreeInput],
    plans: &[(Resolved, Option<Model>)],
    p: &BiomassParams,
) -> f64 {
    let point =
        |t: &TreeInput, r: &Resolved, m: &Model| m.inputs(t).map(|(d, h)| m.eval(p, r.rho, d, h));
    trees
        .iter()
        .zip(plans)
        .filter(|(t, _)| t.inside)
        .filter_map(|(t, (r, m))| m.and_then(|m| point(t, r, &m)))
        .sum()
}

/// The factor from kg on the plot to Mg ha⁻¹; NaN when the area is unknown.
fn per_hectare(area_ha: f64) -> f64 {
    if area_ha > 0.0 {
        1.0 / (KG_PER_MG * area_ha)
    } else {
        f64::NAN
    }
}

/// Metrics of the biomass stage.
#[derive(Clone, Debug, Default, Serialize)]
pub struct BiomassMetrics {
    pub draws: usize,
    pub trees: usize,
}

impl StageMetrics for BiomassMetrics {
    fn points_out(&self) -> usize {
        self.trees
    }
}

/// What the biomass stage reads: the trees and what is known of the plot.
pub struct BiomassInput<'a> {
    pub trees: &'a [TreeInput],
    /// Plot area (ha); NaN when unknown (no per-hectare figures then).
    pub area_ha: f64,
    pub forest: Option<ForestType>,
    pub default_species: Option<&'a str>,
    pub wood: &'a WoodDensity,
}

/// The biomass stage: per-tree biomass and carbon with Monte Carlo intervals, plot totals.
pub struct BiomassStage;

impl Stage for BiomassStage {
    const SPEC: Spec = Spec {
        name: "biomass",
        scope: Scope::Merged,
        share: 0.14,
        output: "per-tree biomass and carbon, plot totals with their Monte Carlo interval",
        merge: Merge::Whole,
    };
    type Params<'a> = &'a BiomassParams;
    type Input<'a> = BiomassInput<'a>;
    type Output = (Vec<TreeCarbon>, PlotCarbon);
    type Metrics = BiomassMetrics;
    fn run(
        i: BiomassInput<'_>,
        p: &BiomassParams,
    ) -> crate::error::Result<((Vec<TreeCarbon>, PlotCarbon), BiomassMetrics)> {
        let out = run(i.trees, i.area_ha, i.forest, i.default_species, i.wood, p);
        let metrics = BiomassMetrics {
            draws: p.draws,
            trees: i.trees.len(),
        };
        Ok((out, metrics))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monte_carlo_covers_the_lognormal_answer() {
        // Only the model error varies: AGB·e^ε, ε ~ N(0, 0.357): median = AGB, 97.5 % = AGB·e^(1.96·0.357).
        let p = BiomassParams {
            draws: 20_000,
            dbh_sd_cm: 0.0,
            height_sd_frac: 0.0,
            carbon_fraction_sd: 0.0,
            ..Default::default()
        };
        let t = TreeInput {
            dbh_cm: Some(30.0),
            height_m: Some(25.0),
            height_sd_m: None,
            dbh_err_cm: None,
            volume_m3: None,
            whole_volume_m3: None,
            species: None,
            wood_density: Some(0.6),
            inside: true,
        };
        let table = WoodDensity::default();
        let mut p2 = p.clone();
        p2.route = BiomassRoute::Chave2014;
        let (trees, plot) = run(std::slice::from_ref(&t), 1.0, None, None, &table, &p2);
        let agb = chave2014(0.6, 30.0, 25.0);
        let tc = &trees[0];
        assert!((tc.agb_kg - agb).abs() < 1e-9);
        // ρ SD 0.0708 on 0.6 adds ~11 % to the log SD: sd_log ≈ sqrt(0.357² + (0.976·0.118)²) ≈ 0.375.
        let sd_log = (0.357f64.powi(2) + (0.976 * SD_SPECIES / 0.6).powi(2)).sqrt();
        let hi = agb * (1.96 * sd_log).exp();
        let lo = agb * (-1.96 * sd_log).exp();
        assert!(
            (tc.agb_p97_5 / hi - 1.0).abs() < 0.05,
            "{} vs {hi}",
            tc.agb_p97_5
        );
        assert!(
            (tc.agb_p2_5 / lo - 1.0).abs() < 0.05,
            "{} vs {lo}",
            tc.agb_p2_5
        );
        assert!((plot.agb_mg_ha.median / (agb / 1000.0) - 1.0).abs() < 0.03);
        // Same seed → same numbers.
        let (again, _) = run(std::slice::from_ref(&t), 1.0, None, None, &table, &p2);
        assert_eq!(again[0].agb_p97_5, tc.agb_p97_5);
        // Only wood density and the allometry vary here: the shares say so, and each source
        // alone gives the spread its own log SD predicts (ρ enters Chave 2014 as ρ^0.976).
        let share = |name: &str| {
            plot.uncertainty
                .iter()
                .find(|u| u.source == name)
                .map(|u| (u.share, u.carbon_sd_mg_ha))
                .unwrap()
        };
        for quiet in ["dbh", "height", "carbon_fraction"] {
            assert!(share(quiet).0 < 1e-9, "{quiet}: {:?}", share(quiet));
        }
        let (wd, allo) = (share("wood_density"), share("allometry"));
        let var = |sd_log: f64| (sd_log * sd_log).exp_m1() * (sd_log * sd_log).exp();
        let expect = var(0.976 * SD_SPECIES / 0.6) / var(0.357);
        assert!(
            ((wd.1 / allo.1).powi(2) / expect - 1.0).abs() < 0.1,
            "{wd:?} {allo:?} {expect}"
        );
        assert!((wd.0 + allo.0 - 1.0).abs() < 1e-9);
        let h = &plot.carbon_histogram;
        assert_eq!(h.counts.iter().sum::<u32>() as usize, p2.draws);
        assert!(h.lo <= plot.carbon_mg_ha.p2_5 && h.hi >= plot.carbon_mg_ha.p97_5);
    }
}

#[cfg(test)]
mod more_tests {
    use super::allometry::ipcc_root_shoot;
    use super::*;

    #[test]
    fn user_equations_by_species_genus_or_any() {
        let mut p = BiomassParams {
            route: BiomassRoute::User,
            draws: 10,
            ..Default::default()
        };
        p.equations = vec![
            UserEquation {
                taxon: "Picea mariana".into(),
                form: crate::params::EquationForm::Log,
                a: -2.1,
                b: 2.4,
                rse: 0.2,
                dbh_min_cm: None,
                dbh_max_cm: None,
            },
            UserEquation {
                taxon: "Quercus".into(),
                form: crate::params::EquationForm::Power,
                a: 0.1,
                b: 2.5,
                rse: 0.3,
                dbh_min_cm: Some(5.0),
                dbh_max_cm: Some(80.0),
            },
        ];
        let tree = |sp: &str, d: f64| TreeInput {
            dbh_cm: Some(d),
            height_m: None,
            height_sd_m: None,
            dbh_err_cm: None,
            volume_m3: None,
            whole_volume_m3: None,
            species: Some(sp.into()),
            wood_density: Some(0.5),
            inside: true,
        };
        let (t, _) = run(
            &[
                tree("Picea mariana", 20.0),
                tree("Quercus alba", 20.0),
                tree("Quercus alba", 90.0),
                tree("Acer rubrum", 20.0),
            ],
            1.0,
            None,
            None,
            &WoodDensity::empty("t"),
            &p,
        );
        assert!((t[0].agb_kg - (-2.1f64 + 2.4 * 20f64.ln()).exp()).abs() < 1e-9);
        assert_eq!(t[0].biomass_route, "user:Picea mariana");
        assert!((t[1].agb_kg - 0.1 * 20f64.powf(2.5)).abs() < 1e-9);
        assert_eq!(
            t[2].biomass_route, "none",
            "outside the equation's DBH range"
        );
        assert_eq!(t[3].biomass_route, "none");
    }

    #[test]
    fn carbon_fraction_by_species_then_genus() {
        let mut p = BiomassParams {
            route: BiomassRoute::Chave2014,
            draws: 20,
            carbon_fraction_sd: 0.0,
            ..Default::default()
        };
        p.carbon_fraction_by_taxon.insert("Pinus".into(), 0.51);
        p.carbon_fraction_by_taxon
            .insert("Pinus nigra".into(), 0.52);
        let t = |sp: &str| TreeInput {
            dbh_cm: Some(30.0),
            height_m: Some(25.0),
            height_sd_m: None,
            dbh_err_cm: None,
            volume_m3: None,
            whole_volume_m3: None,
            species: Some(sp.into()),
            wood_density: Some(0.6),
            inside: true,
        };
        let (trees, plot) = run(
            &[t("Pinus sylvestris"), t("Pinus nigra"), t("Quercus robur")],
            1.0,
            None,
            None,
            &WoodDensity::empty("t"),
            &p,
        );
        let cfs: Vec<f64> = trees.iter().map(|x| x.carbon_fraction).collect();
        assert_eq!(cfs, vec![0.51, 0.52, 0.47]);
        assert!((trees[0].carbon_kg - 0.51 * trees[0].agb_kg).abs() < 1e-9);
        let sum: f64 = trees.iter().map(|x| x.carbon_kg).sum::<f64>() / 1000.0;
        assert!((plot.carbon_mg_ha.median / sum - 1.0).abs() < 0.2);
    }

    #[test]
    fn ipcc_root_shoot_by_forest_and_biomass() {
        assert_eq!(
            ipcc_root_shoot(ForestType::TemperateConifer, 40.0),
            Some(0.40)
        );
        assert_eq!(
            ipcc_root_shoot(ForestType::TemperateConifer, 100.0),
            Some(0.29)
        );
        assert_eq!(
            ipcc_root_shoot(ForestType::TemperateConifer, 200.0),
            Some(0.20)
        );
        assert_eq!(ipcc_root_shoot(ForestType::TropicalRain, 300.0), Some(0.37));
        assert_eq!(ipcc_root_shoot(ForestType::Mangrove, 300.0), None);
        let p = BiomassParams {
            route: BiomassRoute::Chave2014,
            draws: 50,
            root_shoot_ipcc: true,
            ..Default::default()
        };
        let t = TreeInput {
            dbh_cm: Some(30.0),
            height_m: Some(25.0),
            height_sd_m: None,
            dbh_err_cm: None,
            volume_m3: None,
            whole_volume_m3: None,
            species: None,
            wood_density: Some(0.6),
            inside: true,
        };
        // 723 kg on 0.01 ha = 72.3 Mg/ha → temperate conifer class 50–150: R = 0.29.
        let (trees, plot) = run(
            &[t],
            0.01,
            Some(ForestType::TemperateConifer),
            None,
            &WoodDensity::empty("t"),
            &p,
        );
        assert_eq!(plot.root_shoot, 0.29);
        assert!((trees[0].bgb_kg - 0.29 * trees[0].agb_kg).abs() < 1e-9);
        assert!((trees[0].carbon_kg - 1.29 * 0.47 * trees[0].agb_kg).abs() < 1e-9);
    }

    /// A 30 cm, 25 m tree of density 0.6 inside the plot, with a known fit error.
    fn measured() -> TreeInput {
        TreeInput {
            dbh_cm: Some(30.0),
            height_m: Some(25.0),
            height_sd_m: None,
            dbh_err_cm: Some(0.4),
            volume_m3: None,
            whole_volume_m3: None,
            species: None,
            wood_density: Some(0.6),
            inside: true,
        }
    }

    fn any_tree_equation() -> UserEquation {
        UserEquation {
            taxon: "*".into(),
            form: EquationForm::Power,
            a: 0.1,
            b: 2.5,
            rse: 0.3,
            dbh_min_cm: None,
            dbh_max_cm: None,
        }
    }

    #[test]
    fn a_tree_without_dbh_gets_no_biomass_on_any_route() {
        let no_dbh = TreeInput {
            dbh_cm: None,
            ..measured()
        };
        // The measured tree first, so it draws the same numbers alone (seeded by index).
        let trees = [measured(), no_dbh];
        for route in [
            BiomassRoute::Auto,
            BiomassRoute::Chave2014,
            BiomassRoute::Chave2005Moist,
            BiomassRoute::User,
        ] {
            let p = BiomassParams {
                route,
                draws: 50,
                equations: vec![any_tree_equation()],
                ..Default::default()
            };
            let wood = WoodDensity::empty("t");
            let (t, plot) = run(&trees, 1.0, None, None, &wood, &p);
            assert_ne!(t[0].biomass_route, "none", "{route:?}");
            assert_eq!(t[1].biomass_route, "none", "{route:?}");
            assert_eq!((t[1].agb_kg, t[1].carbon_kg), (0.0, 0.0), "{route:?}");
            assert_eq!((plot.trees_counted, plot.trees_without_biomass), (1, 1));
            // The plot's totals are the measured tree's alone: no 0-cm estimate added.
            let (_, alone) = run(&trees[..1], 1.0, None, None, &wood, &p);
            assert_eq!(plot.agb_mg_ha.mean, alone.agb_mg_ha.mean, "{route:?}");
            assert_eq!(
                plot.carbon_mg_ha.p97_5, alone.carbon_mg_ha.p97_5,
                "{route:?}"
            );
        }
    }

    #[test]
    fn a_tree_without_the_height_its_equation_needs_gets_no_biomass() {
        let no_height = TreeInput {
            height_m: None,
            height_sd_m: None,
            ..measured()
        };
        let run_on = |route| {
            let p = BiomassParams {
                route,
                draws: 50,
                equations: vec![any_tree_equation()],
                ..Default::default()
            };
            let trees = [no_height.clone()];
            run(&trees, 1.0, None, None, &WoodDensity::empty("t"), &p)
        };
        for route in [BiomassRoute::Chave2014, BiomassRoute::Chave2005Dry] {
            let (t, plot) = run_on(route);
            assert_eq!(t[0].biomass_route, "none", "{route:?}");
            assert_eq!((plot.trees_counted, plot.trees_without_biomass), (0, 1));
        }
        // A user equation reads DBH only: the tree keeps its estimate there.
        let (t, plot) = run_on(BiomassRoute::User);
        assert_eq!(t[0].biomass_route, "user:*");
        assert!((t[0].agb_kg - 0.1 * 30f64.powf(2.5)).abs() < 1e-9);
        assert_eq!(plot.trees_counted, 1);
        // And the model says what it lacks, rather than evaluating at 0.
        assert!(Model::Chave2014.inputs(&no_height).is_none());
        assert_eq!(
            Model::User(0).inputs(&no_height).map(|(d, _)| d),
            Some(30.0)
        );
    }

    #[test]
    fn an_unknown_dbh_fit_error_draws_the_measurement_sd_alone_and_is_marked() {
        let p = BiomassParams {
            route: BiomassRoute::Chave2014,
            draws: 200,
            ..Default::default()
        };
        let table = WoodDensity::empty("t");
        let with = |e: Option<f64>| {
            let t = TreeInput {
                dbh_err_cm: e,
                ..measured()
            };
            run(&[t], 1.0, None, None, &table, &p).0.remove(0)
        };
        let (unknown, zero, known) = (with(None), with(Some(0.0)), with(Some(3.0)));
        assert!(unknown.dbh_error_unknown);
        assert!(!zero.dbh_error_unknown && !known.dbh_error_unknown);
        // The measurement SD alone draws exactly what an error of 0 drew.
        assert_eq!(
            (unknown.agb_sd, unknown.agb_p2_5, unknown.agb_p97_5),
            (zero.agb_sd, zero.agb_p2_5, zero.agb_p97_5)
        );
        assert!(known.agb_sd > unknown.agb_sd);
        // Marked in the JSON only where it is unknown: a measured tree's output is unchanged.
        let json = |c: &TreeCarbon| serde_json::to_value(c).unwrap();
        assert_eq!(json(&unknown)["dbh_error_unknown"], true);
        assert!(json(&known).get("dbh_error_unknown").is_none());
    }
}
