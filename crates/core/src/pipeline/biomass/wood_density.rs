//! Wood density: the taxon table (GWDD, BIOMASS::getWoodDensity style) and its lookup by
//! species, genus, family, else the plot default, each level with its prior SD.
use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use super::TreeInput;
use super::params::BiomassParams;

/// Prior SD of wood density by taxonomic level (BIOMASS `sd_10`, g cm⁻³).
pub const SD_SPECIES: f64 = 0.0708;
pub const SD_GENUS: f64 = 0.0941;
pub const SD_FAMILY: f64 = 0.1234;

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

pub(super) fn norm(s: &str) -> String {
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

/// The wood density a tree takes, with its prior SD, level, and the species it was looked up by.
pub(crate) struct Resolved {
    pub(crate) rho: f64,
    pub(crate) rho_sd: f64,
    pub(crate) level: WdLevel,
    pub(crate) species: Option<String>,
}

/// The tree's own density, else the table's by its (or the plot's) species, else the default.
pub(super) fn resolve(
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

#[cfg(test)]
mod tests {
    use super::*;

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
}
