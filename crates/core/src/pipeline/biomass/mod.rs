//! Biomass and carbon per tree and per plot, with Monte Carlo uncertainty.
//!
//! Wood density follows BIOMASS::getWoodDensity: species mean, else genus mean (of species
//! means), else family mean (of genus means), else the plot default; each level carries the
//! prior SD of Chave/BIOMASS `sd_10`. The table itself is data (GWDD, loaded by `io::tables`).
use rand::SeedableRng;
use rand::rngs::SmallRng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::Serialize;

use super::runner::StageMetrics;
use super::stage::{Merge, Scope, Spec, Stage};
pub use crate::plot::BiomassRoute;
use crate::plot::ForestType;

mod allometry;
mod monte_carlo;
mod params;
mod wood_density;

pub use allometry::{CHAVE2014_RSE, Chave2005, chave2014};
use allometry::{Model, choose};
pub(crate) use allometry::{curve_volume, ipcc_root_shoot};
pub use monte_carlo::{Histogram, Interval, PlotCarbon, SourceShare, TreeCarbon};
use monte_carlo::{Sources, one_tree, plot_carbon};
pub use params::{BiomassParams, EquationForm, UserEquation};
use wood_density::{Resolved, resolve};
pub use wood_density::{SD_FAMILY, SD_GENUS, SD_SPECIES, WdLevel, WoodDensity};

/// What the biomass stage needs of one tree.
#[derive(Clone, Debug)]
pub struct TreeInput {
    pub dbh_cm: Option<f64>,
    pub height_m: Option<f64>,
    /// DBH fit error (cm) added to the measurement SD.
    pub dbh_err_cm: f64,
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
    let n = p.draws;
    let cf_draws: Vec<f64> = {
        let mut rng = SmallRng::seed_from_u64(p.seed ^ 0x9e37_79b9_7f4a_7c15);
        let nd = Normal::new(p.carbon_fraction, p.carbon_fraction_sd.max(0.0)).ok();
        (0..n)
            .map(|_| nd.map_or(p.carbon_fraction, |d| d.sample(&mut rng).clamp(0.0, 1.0)))
            .collect()
    };
    let plans: Vec<(Resolved, Option<Model>)> = trees
        .iter()
        .map(|t| {
            let r = resolve(t, default_species, table, p);
            let m = choose(p, t, r.species.as_deref());
            (r, m)
        })
        .collect();
    let point = |t: &TreeInput, r: &Resolved, m: &Model| {
        m.eval(p, r.rho, t.dbh_cm.unwrap_or(0.0), t.height_m.unwrap_or(0.0))
    };
    let agb_inside: f64 = trees
        .iter()
        .zip(&plans)
        .filter(|(t, _)| t.inside)
        .filter_map(|(t, (r, m))| m.map(|m| point(t, r, &m)))
        .sum();
    let per_ha = if area_ha > 0.0 {
        1.0 / (1000.0 * area_ha)
    } else {
        f64::NAN
    };
    let (rs, rs_source) = match (
        p.root_shoot_ipcc,
        forest.and_then(|f| ipcc_root_shoot(f, agb_inside * per_ha)),
    ) {
        (true, Some(r)) => (
            r,
            format!(
                "IPCC 2006 Table 4.4 ({})",
                forest.map_or("", |f| f.as_str())
            ),
        ),
        _ => (
            p.root_shoot,
            if p.root_shoot > 0.0 {
                "params.biomass.root_shoot".into()
            } else {
                "none".into()
            },
        ),
    };
    let simulate = |only: Sources| -> Vec<(TreeCarbon, Option<Vec<f64>>)> {
        trees
            .par_iter()
            .zip(&plans)
            .enumerate()
            .map(|(i, (t, (r, m)))| one_tree(i, t, r, *m, rs, p, &cf_draws, only))
            .collect()
    };
    let per_tree = simulate(Sources::ALL);
    let mut plot_agb = vec![0.0; n];
    let (mut counted, mut missing, mut bgb) = (0, 0, 0.0);
    let mut routes = std::collections::BTreeMap::new();
    for ((tc, draws), t) in per_tree.iter().zip(trees) {
        if !t.inside {
            continue;
        }
        match draws {
            Some(d) => {
                counted += 1;
                *routes.entry(tc.biomass_route.clone()).or_insert(0) += 1;
                bgb += tc.bgb_kg;
                for (a, x) in plot_agb.iter_mut().zip(d) {
                    *a += x;
                }
            }
            None => missing += 1,
        }
    }
    let plot_c = plot_carbon(&per_tree, trees, rs, &cf_draws, p.carbon_fraction, true);
    let histogram = Histogram::of(&plot_c, 30, per_ha);
    // Each error source alone: the spread it would give with the others held at their values.
    let sources = Sources::EACH
        .iter()
        .map(|(name, only)| {
            let cf = only.carbon_fraction;
            let draws = plot_carbon(
                &simulate(*only),
                trees,
                rs,
                &cf_draws,
                p.carbon_fraction,
                cf,
            );
            (name.to_string(), Interval::of(draws).sd * per_ha)
        })
        .collect::<Vec<_>>();
    let total_var: f64 = sources.iter().map(|(_, sd)| sd * sd).sum();
    let uncertainty = sources
        .into_iter()
        .map(|(source, sd)| SourceShare {
            source,
            carbon_sd_mg_ha: sd,
            share: if total_var > 0.0 {
                sd * sd / total_var
            } else {
                0.0
            },
        })
        .collect();
    let carbon = Interval::of(plot_c).scaled(per_ha);
    let plot = PlotCarbon {
        area_ha,
        trees_counted: counted,
        trees_without_biomass: missing,
        routes,
        agb_mg_ha: Interval::of(plot_agb).scaled(per_ha),
        bgb_mg_ha: bgb * per_ha,
        root_shoot: rs,
        root_shoot_source: rs_source,
        co2e_mg_ha: carbon.scaled(44.0 / 12.0),
        carbon_mg_ha: carbon,
        draws: n,
        seed: p.seed,
        wood_density_source: table.source.clone(),
        carbon_histogram: histogram,
        uncertainty,
    };
    (per_tree.into_iter().map(|(t, _)| t).collect(), plot)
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
        share: 0.15,
        output: "per-tree biomass and carbon, plot totals with their Monte Carlo interval",
        merge: Merge::Whole,
    };
    type Params<'a> = &'a BiomassParams;
    type Input<'a> = BiomassInput<'a>;
    type Output = (Vec<TreeCarbon>, PlotCarbon);
    type Metrics = BiomassMetrics;
    fn params(all: &crate::params::Params) -> &BiomassParams {
        &all.biomass
    }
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
            dbh_err_cm: 0.0,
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
            dbh_err_cm: 0.0,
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
            dbh_err_cm: 0.0,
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
            dbh_err_cm: 0.0,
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
}
