//! Biomass and carbon per tree and per plot, with Monte Carlo uncertainty.
//!
//! Wood density follows BIOMASS::getWoodDensity: species mean, else genus mean (of species
//! means), else family mean (of genus means), else the plot default; each level carries the
//! prior SD of Chave/BIOMASS `sd_10`. The table itself is data (GWDD, loaded by `io::tables`).
use std::collections::HashMap;

use rand::SeedableRng;
use rand::rngs::SmallRng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::stage::StageMetrics;
use super::stage::{Merge, Scope, Spec, Stage};
use crate::params::check::Check;
pub use crate::plot::BiomassRoute;
use crate::plot::ForestType;

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum EquationForm {
    /// AGB = a · D^b
    Power,
    /// AGB = exp(a + b · ln D)
    Log,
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

impl UserEquation {
    pub(crate) fn eval(&self, d_cm: f64) -> f64 {
        match self.form {
            EquationForm::Power => self.a * d_cm.powf(self.b),
            EquationForm::Log => (self.a + self.b * d_cm.ln()).exp(),
        }
    }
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

/// Prior SD of wood density by taxonomic level (BIOMASS `sd_10`, g cm⁻³).
pub const SD_SPECIES: f64 = 0.0708;
pub const SD_GENUS: f64 = 0.0941;
pub const SD_FAMILY: f64 = 0.1234;
/// Residual standard error of Chave et al. 2014 eq. 4 in log space.
pub const CHAVE2014_RSE: f64 = 0.357;

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum WdLevel {
    Species,
    Genus,
    Family,
    Default,
    /// Given in the input table.
    User,
}

impl WdLevel {
    pub fn as_str(&self) -> &'static str {
        match self {
            WdLevel::Species => "species",
            WdLevel::Genus => "genus",
            WdLevel::Family => "family",
            WdLevel::Default => "default",
            WdLevel::User => "user",
        }
    }
}

/// Taxon → wood density means (g cm⁻³).
#[derive(Clone, Debug, Default)]
pub struct WoodDensity {
    species: HashMap<String, f64>,
    genus: HashMap<String, f64>,
    genus_family: HashMap<String, String>,
    family: HashMap<String, f64>,
    /// Where the table came from and its SHA-256, for provenance.
    pub source: String,
}

fn norm(s: &str) -> String {
    s.trim().to_ascii_lowercase().replace('_', " ")
}

impl WoodDensity {
    /// From record-level rows (family, genus, species epithet, density), BIOMASS style.
    pub(crate) fn from_records(
        rows: impl Iterator<Item = (String, String, String, f64)>,
        source: String,
    ) -> WoodDensity {
        let mut sp: HashMap<String, (f64, usize, String, String)> = HashMap::new();
        for (fam, genus, epi, wd) in rows {
            if !(wd.is_finite() && wd > 0.0) || genus.trim().is_empty() {
                continue;
            }
            let key = norm(&format!("{genus} {epi}"));
            let e = sp.entry(key).or_insert((0.0, 0, norm(&genus), norm(&fam)));
            e.0 += wd;
            e.1 += 1;
        }
        let mut t = WoodDensity {
            source,
            ..Default::default()
        };
        let mut genera: HashMap<String, (f64, usize)> = HashMap::new();
        for (k, (s, n, g, f)) in &sp {
            let m = s / *n as f64;
            t.species.insert(k.clone(), m);
            let e = genera.entry(g.clone()).or_insert((0.0, 0));
            e.0 += m;
            e.1 += 1;
            t.genus_family.insert(g.clone(), f.clone());
        }
        let mut fam: HashMap<String, (f64, usize)> = HashMap::new();
        for (g, (s, n)) in &genera {
            let m = s / *n as f64;
            t.genus.insert(g.clone(), m);
            if let Some(f) = t.genus_family.get(g) {
                let e = fam.entry(f.clone()).or_insert((0.0, 0));
                e.0 += m;
                e.1 += 1;
            }
        }
        t.family = fam
            .into_iter()
            .map(|(f, (s, n))| (f, s / n as f64))
            .collect();
        t
    }

    pub fn empty(source: &str) -> WoodDensity {
        WoodDensity {
            source: source.into(),
            ..Default::default()
        }
    }

    pub fn is_empty(&self) -> bool {
        self.species.is_empty()
    }

    /// Species with a mean.
    pub fn taxa(&self) -> usize {
        self.species.len()
    }

    /// Looks up a binomial ("Pinus sylvestris"); an optional family helps when the genus is unknown.
    pub fn lookup(&self, species: &str, family: Option<&str>) -> Option<(f64, f64, WdLevel)> {
        let s = norm(species);
        if let Some(v) = self.species.get(&s) {
            return Some((*v, SD_SPECIES, WdLevel::Species));
        }
        let genus = s.split_whitespace().next().unwrap_or("");
        if let Some(v) = self.genus.get(genus) {
            return Some((*v, SD_GENUS, WdLevel::Genus));
        }
        let fam = family
            .map(norm)
            .or_else(|| self.genus_family.get(genus).cloned())?;
        self.family
            .get(&fam)
            .map(|v| (*v, SD_FAMILY, WdLevel::Family))
    }
}

/// Allometric or volume model.
pub fn chave2014(rho: f64, d_cm: f64, h_m: f64) -> f64 {
    0.0673 * (rho * d_cm * d_cm * h_m).powf(0.976)
}

/// The three forest forms of Chave et al. 2005.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Chave2005 {
    Dry,
    Moist,
    Wet,
}

impl Chave2005 {
    fn name(&self) -> &'static str {
        match self {
            Chave2005::Dry => "dry",
            Chave2005::Moist => "moist",
            Chave2005::Wet => "wet",
        }
    }
}

/// Chave et al. 2005 with height: AGB = a (ρ D² H)^b, (a, b) by forest form.
pub(crate) fn chave2005(form: Chave2005, rho: f64, d_cm: f64, h_m: f64) -> f64 {
    let (a, b) = match form {
        Chave2005::Dry => (0.112, 0.916),
        Chave2005::Wet => (0.0776, 0.940),
        Chave2005::Moist => (0.0509, 1.0),
    };
    a * (rho * d_cm * d_cm * h_m).powf(b)
}

/// Stem volume (m³) from a stem curve: Smalian frusta between sections, a cylinder from the
/// ground to the lowest section, and a cone from the highest section to the tree top.
pub(crate) fn curve_volume(curve: &[(f64, f64)], height_m: f64) -> Option<f64> {
    let (h0, d0) = *curve.first()?;
    let area = |d_cm: f64| std::f64::consts::PI * (d_cm / 200.0).powi(2);
    let mut v = area(d0) * h0;
    for w in curve.windows(2) {
        v += (area(w[0].1) + area(w[1].1)) / 2.0 * (w[1].0 - w[0].0);
    }
    let (ht, dt) = *curve.last()?;
    if height_m > ht {
        v += area(dt) * (height_m - ht) / 3.0;
    }
    Some(v)
}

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
    fn of(draws: &[f64], bins: usize, scale: f64) -> Histogram {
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
    /// Monte Carlo draws.
    pub draws: usize,
    /// Monte Carlo seed.
    pub seed: u64,
    /// The wood density table used (name and SHA-256).
    pub wood_density_source: String,
    /// The carbon draws binned (Mg C ha⁻¹ above and below ground).
    #[serde(default)]
    pub carbon_histogram: Histogram,
    /// Each error source's part of the carbon's spread: the draws rerun with that one alone.
    #[serde(default)]
    pub uncertainty: Vec<SourceShare>,
}

struct Resolved {
    rho: f64,
    rho_sd: f64,
    level: WdLevel,
    species: Option<String>,
}

fn resolve(
    t: &TreeInput,
    default_species: Option<&str>,
    table: &WoodDensity,
    p: &BiomassParams,
) -> Resolved {
    let species = t
        .species
        .clone()
        .or_else(|| default_species.map(str::to_string));
    if let Some(rho) = t.wood_density.filter(|r| *r > 0.0) {
        return Resolved {
            rho,
            rho_sd: SD_SPECIES,
            level: WdLevel::User,
            species,
        };
    }
    match species.as_deref().and_then(|s| table.lookup(s, None)) {
        Some((rho, sd, level)) => Resolved {
            rho,
            rho_sd: sd,
            level,
            species,
        },
        None => Resolved {
            rho: p.default_wood_density,
            rho_sd: p.default_wood_density_sd,
            level: WdLevel::Default,
            species,
        },
    }
}

/// The biomass model chosen for one tree.
#[derive(Clone, Copy, Debug)]
enum Model {
    Volume(f64),
    WholeVolume(f64),
    Chave2014,
    Chave2005(Chave2005),
    User(usize),
}

impl Model {
    /// AGB (kg) for given ρ, D and H.
    fn eval(&self, p: &BiomassParams, rho: f64, d: f64, h: f64) -> f64 {
        match *self {
            Model::Volume(v) => v * rho * 1000.0 * p.bef,
            Model::WholeVolume(v) => v * rho * 1000.0,
            Model::Chave2014 => chave2014(rho, d, h),
            Model::Chave2005(f) => chave2005(f, rho, d, h),
            Model::User(i) => p.equations[i].eval(d),
        }
    }

    /// Residual SD in log space.
    fn rse(&self, p: &BiomassParams) -> f64 {
        match *self {
            Model::Volume(_) | Model::WholeVolume(_) => 0.0,
            Model::Chave2014 => CHAVE2014_RSE,
            // Chave et al. 2005 report RSE 0.283–0.356 for the three forms with height.
            Model::Chave2005(_) => 0.356,
            Model::User(i) => p.equations[i].rse,
        }
    }

    fn name(&self, p: &BiomassParams) -> String {
        match *self {
            Model::Volume(_) => "volume".into(),
            Model::WholeVolume(_) => "qsm_volume".into(),
            Model::Chave2014 => "chave2014".into(),
            Model::Chave2005(f) => format!("chave2005_{}", f.name()),
            Model::User(i) => format!("user:{}", p.equations[i].taxon),
        }
    }
}

/// The first user equation for the species, else its genus, else `*`.
fn user_equation(p: &BiomassParams, species: Option<&str>, d: f64) -> Option<usize> {
    let sp = species
        .map(|s| s.trim().to_ascii_lowercase())
        .unwrap_or_default();
    let genus = sp.split_whitespace().next().unwrap_or("").to_string();
    let fits = |e: &UserEquation| {
        e.dbh_min_cm.is_none_or(|m| d >= m) && e.dbh_max_cm.is_none_or(|m| d <= m)
    };
    let find = |key: &str| {
        p.equations
            .iter()
            .position(|e| e.taxon.trim().to_ascii_lowercase() == key && fits(e))
    };
    find(&sp).or_else(|| find(&genus)).or_else(|| find("*"))
}

fn choose(p: &BiomassParams, t: &TreeInput, species: Option<&str>) -> Option<Model> {
    let d = t.dbh_cm.filter(|d| *d > 0.0);
    let dh = d.is_some() && t.height_m.is_some_and(|h| h > 0.0);
    let whole = t
        .whole_volume_m3
        .filter(|v| *v > 0.0)
        .map(Model::WholeVolume);
    let stem = t.volume_m3.filter(|v| *v > 0.0).map(Model::Volume);
    let volume = whole.or(stem);
    let user = d
        .and_then(|d| user_equation(p, species, d))
        .map(Model::User);
    let with_h = |m: Model| dh.then_some(m);
    match p.route {
        BiomassRoute::Volume => volume,
        BiomassRoute::Chave2014 => with_h(Model::Chave2014),
        BiomassRoute::Chave2005Dry => with_h(Model::Chave2005(Chave2005::Dry)),
        BiomassRoute::Chave2005Moist => with_h(Model::Chave2005(Chave2005::Moist)),
        BiomassRoute::Chave2005Wet => with_h(Model::Chave2005(Chave2005::Wet)),
        BiomassRoute::User => user,
        // A QC-passed whole-tree volume, else an equation, else a stem volume × BEF.
        BiomassRoute::Auto => whole.or(user).or_else(|| with_h(Model::Chave2014)).or(stem),
    }
}

/// The carbon fraction for a species: its own entry, else its genus', else the plot's.
fn taxon_carbon_fraction(p: &BiomassParams, species: Option<&str>) -> f64 {
    let Some(sp) = species.map(norm) else {
        return p.carbon_fraction;
    };
    let genus = sp.split_whitespace().next().unwrap_or("").to_string();
    let find = |k: &str| {
        p.carbon_fraction_by_taxon
            .iter()
            .find(|(t, _)| norm(t) == k)
            .map(|(_, v)| *v)
    };
    find(&sp)
        .or_else(|| find(&genus))
        .unwrap_or(p.carbon_fraction)
}

/// Root-to-shoot ratio R of IPCC 2006 (Vol. 4, ch. 4, Table 4.4) by forest type and the
/// plot's above-ground biomass (Mg ha⁻¹); `None` for a forest type without an entry.
pub(crate) fn ipcc_root_shoot(forest: ForestType, agb_mg_ha: f64) -> Option<f64> {
    let r = match forest {
        ForestType::TropicalRain => 0.37,
        ForestType::TropicalMoist => {
            if agb_mg_ha < 125.0 {
                0.20
            } else {
                0.24
            }
        }
        ForestType::TropicalDry => {
            if agb_mg_ha < 20.0 {
                0.56
            } else {
                0.28
            }
        }
        ForestType::TemperateConifer => match agb_mg_ha {
            a if a < 50.0 => 0.40,
            a if a <= 150.0 => 0.29,
            _ => 0.20,
        },
        ForestType::TemperateBroadleaf => match agb_mg_ha {
            a if a < 75.0 => 0.46,
            a if a <= 150.0 => 0.23,
            _ => 0.24,
        },
        ForestType::Boreal => {
            if agb_mg_ha < 75.0 {
                0.39
            } else {
                0.24
            }
        }
        ForestType::Mangrove | ForestType::Other => return None,
    };
    Some(r)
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

/// The plot's carbon per draw (kg C) over the trees inside: the carbon-fraction error is
/// systematic, so every tree shares the draw's deviation (`with_cf`), else each tree keeps its
/// own fraction.
fn plot_carbon(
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
struct Sources {
    dbh: bool,
    height: bool,
    wood_density: bool,
    allometry: bool,
    carbon_fraction: bool,
}

impl Sources {
    const ALL: Sources = Sources {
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
    const EACH: [(&'static str, Sources); 5] = [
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

#[allow(clippy::too_many_arguments)]
fn one_tree(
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
    let Some(model) = model else {
        out.biomass_route = "none".into();
        return (out, None);
    };
    let (d0, h0) = (t.dbh_cm.unwrap_or(0.0), t.height_m.unwrap_or(0.0));
    let agb0 = model.eval(p, r.rho, d0, h0);
    let cf0 = taxon_carbon_fraction(p, r.species.as_deref());
    out.biomass_route = model.name(p);
    out.agb_kg = agb0;
    out.bgb_kg = agb0 * rs;
    out.carbon_fraction = cf0;
    out.carbon_kg = agb0 * (1.0 + rs) * cf0;
    // Seeded per tree so results do not depend on thread scheduling.
    let mut rng =
        SmallRng::seed_from_u64(p.seed.wrapping_mul(0x1000_0000_01b3).wrapping_add(i as u64));
    let std = |m: f64, s: f64| Normal::new(m, s.max(1e-12)).ok();
    let nd = t
        .dbh_cm
        .filter(|_| only.dbh)
        .and_then(|d| std(d, (p.dbh_sd_cm.powi(2) + t.dbh_err_cm.powi(2)).sqrt()));
    let nh = t
        .height_m
        .filter(|_| only.height)
        .and_then(|h| std(h, h * p.height_sd_frac));
    let nr = std(r.rho, r.rho_sd).filter(|_| only.wood_density);
    let eps = std(0.0, model.rse(p)).filter(|_| only.allometry);
    let mut draws = Vec::with_capacity(cf.len());
    for _ in 0..cf.len() {
        let d = nd.map_or(d0, |n| n.sample(&mut rng).max(0.1));
        let h = nh.map_or(h0, |n| n.sample(&mut rng).max(0.1));
        let rho = nr.map_or(r.rho, |n| n.sample(&mut rng).max(0.05));
        let e = eps.map_or(0.0, |n| n.sample(&mut rng));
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
    fn chave2014_by_hand() {
        // ρ 0.6 g/cm³, D 30 cm, H 25 m: ρD²H = 13 500; ln 13 500 = 9.51044; ×0.976 = 9.28219;
        // e^9.28219 = 10 744.9; ×0.0673 = 723.13 kg.
        assert!((chave2014(0.6, 30.0, 25.0) - 723.14).abs() < 0.05);
    }

    #[test]
    fn curve_volume_of_a_cylinder_and_cone() {
        let curve: Vec<(f64, f64)> = (1..=10).map(|k| (k as f64, 20.0)).collect();
        let v = curve_volume(&curve, 13.0).unwrap();
        let a = std::f64::consts::PI * 0.01;
        assert!((v - (a * 10.0 + a * 3.0 / 3.0)).abs() < 1e-12);
    }

    #[test]
    fn wood_density_falls_back_by_level() {
        let rows = vec![
            ("Pinaceae", "Pinus", "sylvestris", 0.40),
            ("Pinaceae", "Pinus", "sylvestris", 0.44),
            ("Pinaceae", "Pinus", "nigra", 0.50),
            ("Pinaceae", "Picea", "abies", 0.38),
        ];
        let t = WoodDensity::from_records(
            rows.into_iter()
                .map(|(a, b, c, d)| (a.into(), b.into(), c.into(), d)),
            "test".into(),
        );
        let (v, sd, l) = t.lookup("Pinus sylvestris", None).unwrap();
        assert!((v - 0.42).abs() < 1e-12 && l == WdLevel::Species && sd == SD_SPECIES);
        let (v, _, l) = t.lookup("Pinus contorta", None).unwrap();
        assert!((v - 0.46).abs() < 1e-12 && l == WdLevel::Genus);
        let (v, _, l) = t.lookup("Abies alba", Some("Pinaceae")).unwrap();
        assert!((v - (0.46 + 0.38) / 2.0).abs() < 1e-12 && l == WdLevel::Family);
        assert!(t.lookup("Quercus robur", None).is_none());
    }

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
