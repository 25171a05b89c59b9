//! Monte Carlo: per-tree draws of DBH, height, wood density, model error and carbon fraction,
//! their intervals, and the plot's totals per draw, whole and by error source.
use std::collections::BTreeMap;

use rand::SeedableRng;
use rand::rngs::SmallRng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::TreeInput;
use super::allometry::{Model, taxon_carbon_fraction};
use super::params::BiomassParams;
use super::wood_density::Resolved;

/// Biomass and carbon of one tree.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TreeCarbon {
    /// Species the wood density and equations were looked up by (the tree's or the plot's).
    pub species: Option<String>,
    /// Wood density used (g cm⁻³ = Mg m⁻³).
    pub wood_density: f64,
    /// Its SD in the Monte Carlo draws (g cm⁻³).
    pub wd_sd: f64,
    /// Where the density came from: `species`, `genus`, `family`, `user` or `default`.
    pub wd_level: String,
    /// The model that gave the biomass: `qsm_volume`, `volume`, `chave2014`, `user:<taxon>`, ….
    pub biomass_route: String,
    /// Above-ground biomass, point estimate (kg dry mass).
    pub agb_kg: f64,
    /// Its Monte Carlo SD (kg).
    pub agb_sd: f64,
    /// Its Monte Carlo 2.5 % quantile (kg).
    pub agb_p2_5: f64,
    /// Its Monte Carlo 97.5 % quantile (kg).
    pub agb_p97_5: f64,
    /// Below-ground biomass from the root-to-shoot ratio (kg; 0 when disabled).
    pub bgb_kg: f64,
    /// Carbon fraction applied (species / genus override or the plot's).
    pub carbon_fraction: f64,
    /// Carbon, above and below ground (kg C).
    pub carbon_kg: f64,
    /// Its Monte Carlo 2.5 % quantile (kg C).
    pub carbon_p2_5: f64,
    /// Its Monte Carlo 97.5 % quantile (kg C).
    pub carbon_p97_5: f64,
    /// The DBH fit error was unknown (a DBH without a circle fit, a table without
    /// `fit_rmse_cm`): the DBH draws took the measurement SD alone. Left out when false.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub dbh_error_unknown: bool,
}

/// The plot's carbon draws binned (Mg C ha⁻¹), for drawing the distribution.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Histogram {
    /// Lower edge of the first bin.
    pub lo: f64,
    /// Upper edge of the last bin.
    pub hi: f64,
    /// Draws per bin, equal widths.
    pub counts: Vec<u32>,
}

impl Histogram {
    /// `bins` equal bins over the range of `draws × scale`.
    pub(super) fn of(draws: &[f64], bins: usize, scale: f64) -> Histogram {
        let v: Vec<f64> = draws
            .iter()
            .map(|d| d * scale)
            .filter(|d| d.is_finite())
            .collect();
        let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        if v.is_empty() || bins == 0 {
            return Histogram::default();
        }
        let width = ((hi - lo) / bins as f64).max(1e-12);
        let mut counts = vec![0u32; bins];
        for d in v {
            counts[(((d - lo) / width) as usize).min(bins - 1)] += 1;
        }
        Histogram { lo, hi, counts }
    }
}

/// What one error source alone contributes to the plot's carbon uncertainty.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SourceShare {
    /// `dbh`, `height`, `wood_density`, `allometry` or `carbon_fraction`.
    pub source: String,
    /// SD of the plot's carbon with only this source drawn (Mg C ha⁻¹).
    pub carbon_sd_mg_ha: f64,
    /// Its share of the summed variances of all sources (interactions left out).
    pub share: f64,
}

/// Summary of a Monte Carlo distribution.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Interval {
    /// Mean of the draws.
    pub mean: f64,
    /// Median of the draws.
    pub median: f64,
    /// Standard deviation of the draws.
    pub sd: f64,
    /// 2.5 % quantile.
    pub p2_5: f64,
    /// 97.5 % quantile.
    pub p97_5: f64,
}

impl Interval {
    /// The summary of a set of draws (all zeros when empty).
    pub fn of(mut v: Vec<f64>) -> Interval {
        if v.is_empty() {
            return Interval::default();
        }
        v.sort_by(|a, b| a.total_cmp(b));
        let n = v.len() as f64;
        let mean = v.iter().sum::<f64>() / n;
        let sd = (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0)).sqrt();
        Interval {
            mean,
            median: quantile(&v, 0.5),
            sd,
            p2_5: quantile(&v, 0.025),
            p97_5: quantile(&v, 0.975),
        }
    }

    pub(crate) fn scaled(&self, k: f64) -> Interval {
        Interval {
            mean: self.mean * k,
            median: self.median * k,
            sd: self.sd * k,
            p2_5: self.p2_5 * k,
            p97_5: self.p97_5 * k,
        }
    }
}

/// Linear-interpolated quantile of sorted data (type 7).
pub(crate) fn quantile(sorted: &[f64], q: f64) -> f64 {
    let pos = q * (sorted.len() - 1) as f64;
    let (i, f) = (pos.floor() as usize, pos.fract());
    if i + 1 < sorted.len() {
        sorted[i] * (1.0 - f) + sorted[i + 1] * f
    } else {
        sorted[i]
    }
}

/// The plot's stock with its Monte Carlo uncertainty.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct PlotCarbon {
    /// Area the per-hectare values use (ha).
    pub area_ha: f64,
    /// Trees inside the plot with a biomass.
    pub trees_counted: usize,
    /// Trees inside the plot without one (no DBH, or no model on the asked route).
    pub trees_without_biomass: usize,
    /// Counted trees per biomass route (`qsm_volume`, `chave2014`, `volume`, …).
    #[serde(default)]
    pub routes: std::collections::BTreeMap<String, usize>,
    /// Above-ground biomass, Mg ha⁻¹.
    pub agb_mg_ha: Interval,
    /// Below-ground biomass from the root-to-shoot ratio, Mg ha⁻¹ (0 when disabled).
    pub bgb_mg_ha: f64,
    /// Root-to-shoot ratio used, and where it came from.
    pub root_shoot: f64,
    /// Where the ratio came from (`IPCC 2006 Table 4.4 (…)`, `params.biomass.root_shoot`, `none`).
    pub root_shoot_source: String,
    /// Carbon (above + below ground), Mg C ha⁻¹.
    pub carbon_mg_ha: Interval,
    /// CO₂ equivalent, Mg CO₂e ha⁻¹ (C × 44/12).
    pub co2e_mg_ha: Interval,
    /// Carbon (above + below ground) of the counted trees, kg C: the stock before the area
    /// divides it, defined where no area is (a single tree).
    #[serde(default)]
    pub carbon_kg: Interval,
    /// Monte Carlo draws.
    pub draws: usize,
    /// Monte Carlo seed.
    pub seed: u64,
    /// The wood density table used (name and SHA-256).
    pub wood_density_source: String,
    /// Counted trees per wood density level (`species`, `genus`, `family`, `user`,
    /// `default`): how much of the stock rests on the table and how much on the default.
    #[serde(default)]
    pub wd_levels: BTreeMap<String, usize>,
    /// The carbon draws binned (Mg C ha⁻¹ above and below ground).
    #[serde(default)]
    pub carbon_histogram: Histogram,
    /// Each error source's part of the carbon's spread: the draws rerun with that one alone.
    #[serde(default)]
    pub uncertainty: Vec<SourceShare>,
}

impl PlotCarbon {
    /// Where the counted trees' wood densities came from, for a line of text: the table
    /// (without its hash) and the trees per level, e.g. `bundled GWDD 2009 (…): species 11,
    /// default 1`.
    pub fn wood_density_line(&self) -> String {
        let table = self
            .wood_density_source
            .split(" sha256:")
            .next()
            .unwrap_or_default();
        let levels: Vec<String> = self
            .wd_levels
            .iter()
            .map(|(level, n)| format!("{level} {n}"))
            .collect();
        if levels.is_empty() {
            return table.to_string();
        }
        format!("{table}: {}", levels.join(", "))
    }
}

/// Salt of the carbon-fraction draws' seed, so they are not the stream of tree 0: a fixed bit
/// pattern (the 64-bit golden ratio), not a parameter; `seed` is the user's knob.
const CF_STREAM: u64 = 0x9e37_79b9_7f4a_7c15;

/// The plot-wide carbon fraction per draw (systematic: every tree shares it), within 0..1.
pub(crate) fn carbon_fraction_draws(p: &BiomassParams) -> Vec<f64> {
    let mut rng = SmallRng::seed_from_u64(p.seed ^ CF_STREAM);
    let nd = Normal::new(p.carbon_fraction, p.carbon_fraction_sd.max(0.0)).ok();
    (0..p.draws)
        .map(|_| nd.map_or(p.carbon_fraction, |d| d.sample(&mut rng).clamp(0.0, 1.0)))
        .collect()
}

/// Every tree's point estimate and draws with the error sources `only` drawn, in parallel.
pub(super) fn draw_trees(
    trees: &[TreeInput],
    plans: &[(Resolved, Option<Model>)],
    rs: f64,
    p: &BiomassParams,
    cf_draws: &[f64],
    only: Sources,
) -> Vec<(TreeCarbon, Option<Vec<f64>>)> {
    trees
        .par_iter()
        .zip(plans)
        .enumerate()
        .map(|(i, (t, (r, m)))| one_tree(i, t, r, *m, rs, p, cf_draws, only))
        .collect()
}

/// What the trees inside the plot add up to.
pub(super) struct Totals {
    /// Trees with a biomass.
    pub(super) counted: usize,
    /// Trees without one.
    pub(super) missing: usize,
    /// Their below-ground biomass (kg).
    pub(super) bgb_kg: f64,
    /// Counted trees per route.
    pub(super) routes: BTreeMap<String, usize>,
    /// Counted trees per wood density level.
    pub(super) wd_levels: BTreeMap<String, usize>,
    /// Their AGB per draw (kg).
    pub(super) agb_draws: Vec<f64>,
}

impl Totals {
    /// Sums over the trees inside the plot, `n` draws each.
    pub(super) fn of(
        per_tree: &[(TreeCarbon, Option<Vec<f64>>)],
        trees: &[TreeInput],
        n: usize,
    ) -> Totals {
        let mut plot_agb = vec![0.0; n];
        let (mut counted, mut missing, mut bgb) = (0, 0, 0.0);
        let (mut routes, mut wd_levels) = (BTreeMap::new(), BTreeMap::new());
        for ((tc, draws), t) in per_tree.iter().zip(trees) {
            if !t.inside {
                continue;
            }
            match draws {
                Some(d) => {
                    counted += 1;
                    *routes.entry(tc.biomass_route.clone()).or_insert(0) += 1;
                    *wd_levels.entry(tc.wd_level.clone()).or_insert(0) += 1;
                    bgb += tc.bgb_kg;
                    for (a, x) in plot_agb.iter_mut().zip(d) {
                        *a += x;
                    }
                }
                None => missing += 1,
            }
        }
        Totals {
            counted,
            missing,
            bgb_kg: bgb,
            routes,
            wd_levels,
            agb_draws: plot_agb,
        }
    }
}

/// Each error source's SD of the plot's carbon (Mg C ha⁻¹) from `plot_draws` (kg C per draw
/// with that source alone) and its share of their summed variances.
pub(super) fn source_shares(
    plot_draws: impl Fn(Sources) -> Vec<f64>,
    per_ha: f64,
) -> Vec<SourceShare> {
    let sources = Sources::EACH
        .iter()
        .map(|(name, only)| {
            let draws = plot_draws(*only);
            (name.to_string(), Interval::of(draws).sd * per_ha)
        })
        .collect::<Vec<_>>();
    let total_var: f64 = sources.iter().map(|(_, sd)| sd * sd).sum();
    sources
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
        .collect()
}

/// The plot's carbon per draw (kg C) over the trees inside: the carbon-fraction error is
/// systematic, so every tree shares the draw's deviation (`with_cf`), else each tree keeps its
/// own fraction.
pub(super) fn plot_carbon(
    per_tree: &[(TreeCarbon, Option<Vec<f64>>)],
    trees: &[TreeInput],
    rs: f64,
    cf_draws: &[f64],
    cf_mean: f64,
    with_cf: bool,
) -> Vec<f64> {
    let mut plot_c = vec![0.0; cf_draws.len()];
    for ((tc, draws), t) in per_tree.iter().zip(trees) {
        let Some(d) = draws.as_ref().filter(|_| t.inside) else {
            continue;
        };
        for ((c, a), f) in plot_c.iter_mut().zip(d).zip(cf_draws) {
            let shift = if with_cf { f - cf_mean } else { 0.0 };
            *c += a * (1.0 + rs) * (tc.carbon_fraction + shift);
        }
    }
    plot_c
}

/// Which error sources a Monte Carlo run draws; the others stay at their point values.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Sources {
    dbh: bool,
    height: bool,
    wood_density: bool,
    allometry: bool,
    pub(super) carbon_fraction: bool,
}

impl Sources {
    pub(crate) const ALL: Sources = Sources {
        dbh: true,
        height: true,
        wood_density: true,
        allometry: true,
        carbon_fraction: true,
    };
    const NONE: Sources = Sources {
        dbh: false,
        height: false,
        wood_density: false,
        allometry: false,
        carbon_fraction: false,
    };
    /// Each source alone, by the name the report gives it.
    pub(super) const EACH: [(&'static str, Sources); 5] = [
        (
            "dbh",
            Sources {
                dbh: true,
                ..Sources::NONE
            },
        ),
        (
            "height",
            Sources {
                height: true,
                ..Sources::NONE
            },
        ),
        (
            "wood_density",
            Sources {
                wood_density: true,
                ..Sources::NONE
            },
        ),
        (
            "allometry",
            Sources {
                allometry: true,
                ..Sources::NONE
            },
        ),
        (
            "carbon_fraction",
            Sources {
                carbon_fraction: true,
                ..Sources::NONE
            },
        ),
    ];
}

/// The SD of a tree's DBH draws (cm): the measurement SD and the fit error in quadrature, the
/// measurement SD alone when the fit error is unknown (√(s²) = s exactly, so a tree without a
/// fit draws what it drew when its error was taken as 0).
fn dbh_sd_cm(p: &BiomassParams, t: &TreeInput) -> f64 {
    match t.dbh_err_cm {
        Some(e) => (p.dbh_sd_cm.powi(2) + e.powi(2)).sqrt(),
        None => p.dbh_sd_cm,
    }
}

/// One tree's point estimate and, when it has a model, its Monte Carlo draws of AGB (kg).
#[allow(clippy::too_many_arguments)]
pub(super) fn one_tree(
    i: usize,
    t: &TreeInput,
    r: &Resolved,
    model: Option<Model>,
    rs: f64,
    p: &BiomassParams,
    cf: &[f64],
    only: Sources,
) -> (TreeCarbon, Option<Vec<f64>>) {
    let mut out = TreeCarbon {
        species: r.species.clone(),
        wood_density: r.rho,
        wd_sd: r.rho_sd,
        wd_level: r.level.as_str().into(),
        ..Default::default()
    };
    let Some((model, (d0, h0))) = model.and_then(|m| Some((m, m.inputs(t)?))) else {
        out.biomass_route = "none".into();
        return (out, None);
    };
    out.dbh_error_unknown = t.dbh_cm.is_some() && t.dbh_err_cm.is_none();
    let agb0 = model.eval(p, r.rho, d0, h0);
    let cf0 = taxon_carbon_fraction(p, r.species.as_deref());
    out.biomass_route = model.name(p);
    out.agb_kg = agb0;
    out.bgb_kg = agb0 * rs;
    out.carbon_fraction = cf0;
    out.carbon_kg = agb0 * (1.0 + rs) * cf0;
    let mut rng = tree_rng(p.seed, i);
    let errors = TreeErrors::of(t, r, &model, p, only);
    let mut draws = Vec::with_capacity(cf.len());
    for _ in 0..cf.len() {
        let (d, h) = errors.measured(&mut rng, d0, h0);
        let (rho, e) = errors.common(&mut rng, r.rho);
        draws.push(model.eval(p, rho, d, h) * e.exp());
    }
    let a = Interval::of(draws.clone());
    out.agb_sd = a.sd;
    out.agb_p2_5 = a.p2_5;
    out.agb_p97_5 = a.p97_5;
    let c = Interval::of(
        draws
            .iter()
            .zip(cf)
            .map(|(a, f)| a * (1.0 + rs) * (cf0 + f - p.carbon_fraction))
            .collect(),
    );
    out.carbon_p2_5 = c.p2_5;
    out.carbon_p97_5 = c.p97_5;
    (out, Some(draws))
}

/// The random stream of tree `i`: seeded per tree so results do not depend on thread
/// scheduling.
pub(crate) fn tree_rng(seed: u64, i: usize) -> SmallRng {
    SmallRng::seed_from_u64(seed.wrapping_mul(0x1000_0000_01b3).wrapping_add(i as u64))
}

/// One tree's error distributions: its measurement (DBH, height), drawn anew each time the
/// tree is measured, and the errors common to every measurement of the same tree (its wood
/// density and its residual from the allometry), which a change between campaigns draws once.
pub(crate) struct TreeErrors {
    dbh: Option<Normal<f64>>,
    height: Option<Normal<f64>>,
    rho: Option<Normal<f64>>,
    residual: Option<Normal<f64>>,
}

impl TreeErrors {
    /// The distributions of `t` under `model`, the sources not in `only` held at their values.
    pub(crate) fn of(
        t: &TreeInput,
        r: &Resolved,
        model: &Model,
        p: &BiomassParams,
        only: Sources,
    ) -> TreeErrors {
        let std = |m: f64, s: f64| Normal::new(m, s.max(1e-12)).ok();
        TreeErrors {
            dbh: t
                .dbh_cm
                .filter(|_| only.dbh)
                .and_then(|d| std(d, dbh_sd_cm(p, t))),
            height: t
                .height_m
                .filter(|_| only.height)
                .and_then(|h| std(h, t.height_sd_m.unwrap_or(h * p.height_sd_frac))),
            rho: std(r.rho, r.rho_sd).filter(|_| only.wood_density),
            residual: std(0.0, model.rse(p)).filter(|_| only.allometry),
        }
    }

    /// One measurement draw of DBH and height (cm, m) about `d0`, `h0` (the distributions'
    /// spread, recentred: a change draws the later campaign about its own values).
    pub(crate) fn measured(&self, rng: &mut SmallRng, d0: f64, h0: f64) -> (f64, f64) {
        // About the distribution's own mean the draw is the sample itself (bit for bit).
        let shifted = |n: &Normal<f64>, rng: &mut SmallRng, at: f64| {
            let s = n.sample(rng);
            if at == n.mean() { s } else { at + s - n.mean() }
        };
        let d = self
            .dbh
            .as_ref()
            .map_or(d0, |n| shifted(n, rng, d0).max(0.1));
        let h = self
            .height
            .as_ref()
            .map_or(h0, |n| shifted(n, rng, h0).max(0.1));
        (d, h)
    }

    /// One draw of the common errors: wood density (g cm⁻³) and the log-space residual.
    pub(crate) fn common(&self, rng: &mut SmallRng, rho0: f64) -> (f64, f64) {
        let rho = self.rho.as_ref().map_or(rho0, |n| n.sample(rng).max(0.05));
        let e = self.residual.as_ref().map_or(0.0, |n| n.sample(rng));
        (rho, e)
    }
}
