//! From a tree's measurements to its biomass: Chave et al. 2014 and 2005, user equations, the
//! volume route (stem curve volume × BEF, or a QSM's whole volume), the model chosen per tree,
//! the carbon fraction by taxon and the IPCC root-to-shoot ratio.
use super::TreeInput;
use super::params::{BiomassParams, EquationForm, UserEquation};
use super::wood_density::norm;
use crate::plot::{BiomassRoute, ForestType};

/// Residual standard error of Chave et al. 2014 eq. 4 in log space.
pub const CHAVE2014_RSE: f64 = 0.357;

impl UserEquation {
    pub(crate) fn eval(&self, rho: f64, d_cm: f64, h_m: f64) -> f64 {
        let x = match self.form {
            EquationForm::Power => return self.a * d_cm.powf(self.b),
            EquationForm::Log => d_cm.ln(),
            EquationForm::LogD2h => (d_cm * d_cm * h_m).ln(),
            EquationForm::LogRhoD2h => (rho * d_cm * d_cm * h_m).ln(),
        };
        (self.a + self.b * x).exp()
    }

    /// Whether the equation reads the tree's height.
    pub(crate) fn needs_height(&self) -> bool {
        matches!(self.form, EquationForm::LogD2h | EquationForm::LogRhoD2h)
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

/// The DBH or height passed to a model that does not read it (a volume model reads neither, a
/// user equation no height): never evaluated, so structural, not a parameter.
const UNREAD: f64 = 0.0;

/// The biomass model chosen for one tree.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Model {
    Volume(f64),
    WholeVolume(f64),
    Chave2014,
    Chave2005(Chave2005),
    User(usize),
}

impl Model {
    /// AGB (kg) for given ρ, D and H.
    pub(crate) fn eval(&self, p: &BiomassParams, rho: f64, d: f64, h: f64) -> f64 {
        match *self {
            Model::Volume(v) => v * rho * 1000.0 * p.bef,
            Model::WholeVolume(v) => v * rho * 1000.0,
            Model::Chave2014 => chave2014(rho, d, h),
            Model::Chave2005(f) => chave2005(f, rho, d, h),
            Model::User(i) => p.equations[i].eval(rho, d, h),
        }
    }

    /// The DBH (cm) and height (m) the model is evaluated at for `t`: the tree's own where the
    /// model reads them; `None` when it needs one the tree lacks (no biomass then, rather than
    /// an equation evaluated at 0).
    pub(crate) fn inputs(&self, t: &TreeInput) -> Option<(f64, f64)> {
        let d = t.dbh_cm.filter(|d| *d > 0.0);
        let h = t.height_m.filter(|h| *h > 0.0);
        match self {
            Model::Volume(_) | Model::WholeVolume(_) => Some((UNREAD, UNREAD)),
            Model::Chave2014 | Model::Chave2005(_) => Some((d?, h?)),
            // An equation without height never reads it; one with height is chosen only for
            // a tree that has one (`user_equation`).
            Model::User(_) => Some((d?, h.unwrap_or(UNREAD))),
        }
    }

    /// Residual SD in log space.
    pub(super) fn rse(&self, p: &BiomassParams) -> f64 {
        match *self {
            Model::Volume(_) | Model::WholeVolume(_) => 0.0,
            Model::Chave2014 => CHAVE2014_RSE,
            // Chave et al. 2005 report RSE 0.283–0.356 for the three forms with height.
            Model::Chave2005(_) => 0.356,
            Model::User(i) => p.equations[i].rse,
        }
    }

    pub(super) fn name(&self, p: &BiomassParams) -> String {
        match *self {
            Model::Volume(_) => "volume".into(),
            Model::WholeVolume(_) => "qsm_volume".into(),
            Model::Chave2014 => "chave2014".into(),
            Model::Chave2005(f) => format!("chave2005_{}", f.name()),
            Model::User(i) => format!("user:{}", p.equations[i].taxon),
        }
    }
}

/// The first user equation for the species, else its genus, else `*`, among those the tree's
/// DBH `d` lies in and whose height it has (`with_height`).
fn user_equation(
    p: &BiomassParams,
    species: Option<&str>,
    d: f64,
    with_height: bool,
) -> Option<usize> {
    let sp = species
        .map(|s| s.trim().to_ascii_lowercase())
        .unwrap_or_default();
    let genus = sp.split_whitespace().next().unwrap_or("").to_string();
    let fits = |e: &UserEquation| {
        e.dbh_min_cm.is_none_or(|m| d >= m)
            && e.dbh_max_cm.is_none_or(|m| d <= m)
            && (with_height || !e.needs_height())
    };
    let find = |key: &str| {
        p.equations
            .iter()
            .position(|e| e.taxon.trim().to_ascii_lowercase() == key && fits(e))
    };
    find(&sp).or_else(|| find(&genus)).or_else(|| find("*"))
}

/// The model of the asked route for one tree; `None` when the route has none for it.
pub(crate) fn choose(p: &BiomassParams, t: &TreeInput, species: Option<&str>) -> Option<Model> {
    let d = t.dbh_cm.filter(|d| *d > 0.0);
    let dh = d.is_some() && t.height_m.is_some_and(|h| h > 0.0);
    let whole = t
        .whole_volume_m3
        .filter(|v| *v > 0.0)
        .map(Model::WholeVolume);
    let stem = t.volume_m3.filter(|v| *v > 0.0).map(Model::Volume);
    let volume = whole.or(stem);
    let user = d
        .and_then(|d| user_equation(p, species, d, dh))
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
pub(super) fn taxon_carbon_fraction(p: &BiomassParams, species: Option<&str>) -> f64 {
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

/// The root-to-shoot ratio and where it came from: IPCC Table 4.4 by the plot's forest type and
/// AGB (Mg ha⁻¹) when asked and known, else `root_shoot` (`none` when that is 0).
pub(super) fn root_shoot_ratio(
    p: &BiomassParams,
    forest: Option<ForestType>,
    agb_mg_ha: f64,
) -> (f64, String) {
    match (
        p.root_shoot_ipcc,
        forest.and_then(|f| ipcc_root_shoot(f, agb_mg_ha)),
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
}
