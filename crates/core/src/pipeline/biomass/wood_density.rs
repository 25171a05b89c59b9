//! Wood density: the taxon table (GWDD, BIOMASS::getWoodDensity style) and its lookup by
//! species, genus, family, else the plot default, each level with its prior SD.
use std::collections::{BTreeMap, HashMap};

use serde::{Deserialize, Serialize};

use super::TreeInput;
use super::params::BiomassParams;

/// Prior SD of wood density at species level (BIOMASS `sd_10`, g cm⁻³).
pub const SD_SPECIES: f64 = 0.0708;
/// Prior SD of wood density at genus level (BIOMASS `sd_10`, g cm⁻³).
pub const SD_GENUS: f64 = 0.0941;
/// Prior SD of wood density at family level (BIOMASS `sd_10`, g cm⁻³).
pub const SD_FAMILY: f64 = 0.1234;

/// The taxonomic level a tree's wood density was found at.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum WdLevel {
    /// The species' mean.
    Species,
    /// The genus' mean (of its species' means).
    Genus,
    /// The family's mean (of its genera's means).
    Family,
    /// No match at any level: `biomass.default_wood_density`.
    Default,
    /// Given in the input table.
    User,
}

impl WdLevel {
    /// The name used in CSV, JSON and the database.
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

/// One taxon's mean wood density and what it rests on: a row of the bundled table.
#[derive(Clone, Debug, PartialEq)]
pub struct TaxonMean {
    /// `Species`, `Genus` or `Family`.
    pub level: WdLevel,
    /// The family (of the genus, by most records when the records disagree).
    pub family: String,
    /// The genus; empty for a family.
    pub genus: String,
    /// The binomial; empty for a genus or a family.
    pub species: String,
    /// Mean wood density (g cm⁻³): of the records for a species, of the species' means for a
    /// genus, of the genera's means for a family.
    pub wd: f64,
    /// Records behind the mean.
    pub records: usize,
    /// SD of the records (g cm⁻³), for a species with two or more.
    pub sd: Option<f64>,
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

/// A running sum of densities, with the family names its records gave.
#[derive(Default)]
struct Acc {
    sum: f64,
    sum_sq: f64,
    records: usize,
    means: Vec<f64>,
    families: BTreeMap<String, usize>,
    name: String,
}

impl Acc {
    fn mean(&self) -> f64 {
        if self.means.is_empty() {
            self.sum / self.records as f64
        } else {
            self.means.iter().sum::<f64>() / self.means.len() as f64
        }
    }

    /// SD of the records (n − 1), when there are two or more.
    fn sd(&self) -> Option<f64> {
        let n = self.records as f64;
        (self.records > 1).then(|| {
            ((self.sum_sq - self.sum * self.sum / n) / (n - 1.0))
                .max(0.0)
                .sqrt()
        })
    }

    /// The family most records name (the first by name on a tie), so a genus filed under two
    /// families in the records (four in GWDD 2009) gets one, the same on every run.
    fn family(&self) -> String {
        self.families
            .iter()
            .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
            .map(|(f, _)| f.clone())
            .unwrap_or_default()
    }
}

/// Species, genus and family means from record-level rows (family, genus, species epithet,
/// density), BIOMASS style: a species' mean of its records, a genus' of its species' means, a
/// family's of its genera's means. Rows without a genus or a positive density are skipped.
/// Sorted by family, genus, species (each family before its genera, each genus before its
/// species).
pub fn taxon_means(rows: impl Iterator<Item = (String, String, String, f64)>) -> Vec<TaxonMean> {
    let mut species: BTreeMap<String, (Acc, String)> = BTreeMap::new();
    for (fam, genus, epi, wd) in rows {
        if !(wd.is_finite() && wd > 0.0) || genus.trim().is_empty() {
            continue;
        }
        let name = format!("{} {}", genus.trim(), epi.trim());
        let (a, g) = species.entry(norm(&name)).or_default();
        a.name = name;
        *g = genus.trim().to_string();
        a.sum += wd;
        a.sum_sq += wd * wd;
        a.records += 1;
        *a.families.entry(fam.trim().to_string()).or_insert(0) += 1;
    }
    let mut genera: BTreeMap<String, Acc> = BTreeMap::new();
    for (a, g) in species.values() {
        let e = genera.entry(norm(g)).or_default();
        e.name.clone_from(g);
        e.records += a.records;
        e.means.push(a.mean());
        for (f, n) in &a.families {
            *e.families.entry(f.clone()).or_insert(0) += n;
        }
    }
    let mut families: BTreeMap<String, Acc> = BTreeMap::new();
    for g in genera.values() {
        let f = g.family();
        let e = families.entry(norm(&f)).or_default();
        e.name = f;
        e.records += g.records;
        e.means.push(g.mean());
    }
    let mut out = Vec::with_capacity(species.len() + genera.len() + families.len());
    for f in families.values() {
        out.push(TaxonMean {
            level: WdLevel::Family,
            family: f.name.clone(),
            genus: String::new(),
            species: String::new(),
            wd: f.mean(),
            records: f.records,
            sd: None,
        });
    }
    for g in genera.values() {
        out.push(TaxonMean {
            level: WdLevel::Genus,
            family: g.family(),
            genus: g.name.clone(),
            species: String::new(),
            wd: g.mean(),
            records: g.records,
            sd: None,
        });
    }
    for (a, g) in species.values() {
        let family = genera.get(&norm(g)).map(Acc::family).unwrap_or_default();
        out.push(TaxonMean {
            level: WdLevel::Species,
            family,
            genus: g.clone(),
            species: a.name.clone(),
            wd: a.mean(),
            records: a.records,
            sd: a.sd(),
        });
    }
    out.sort_by(|a, b| {
        (norm(&a.family), norm(&a.genus), norm(&a.species)).cmp(&(
            norm(&b.family),
            norm(&b.genus),
            norm(&b.species),
        ))
    });
    out
}

impl WoodDensity {
    /// From record-level rows (family, genus, species epithet, density), BIOMASS style
    /// ([`taxon_means`]).
    pub(crate) fn from_records(
        rows: impl Iterator<Item = (String, String, String, f64)>,
        source: String,
    ) -> WoodDensity {
        let mut t = WoodDensity {
            source,
            ..Default::default()
        };
        for m in taxon_means(rows) {
            match m.level {
                WdLevel::Species => {
                    t.species.insert(norm(&m.species), m.wd);
                }
                WdLevel::Genus => {
                    t.genus.insert(norm(&m.genus), m.wd);
                    t.genus_family.insert(norm(&m.genus), norm(&m.family));
                }
                _ => {
                    t.family.insert(norm(&m.family), m.wd);
                }
            }
        }
        t
    }

    /// A table without taxa: every tree without its own density takes the default.
    pub fn empty(source: &str) -> WoodDensity {
        WoodDensity {
            source: source.into(),
            ..Default::default()
        }
    }

    /// No species in it.
    pub fn is_empty(&self) -> bool {
        self.species.is_empty()
    }

    /// Species with a mean.
    pub fn taxa(&self) -> usize {
        self.species.len()
    }

    /// Looks up a binomial ("Pinus sylvestris"), a genus ("Pinus") or a family ("Pinaceae");
    /// an optional family helps when the genus is unknown.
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
            .or_else(|| self.genus_family.get(genus).cloned())
            .unwrap_or_else(|| s.clone());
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
        let (v, _, l) = t.lookup("Pinaceae", None).unwrap();
        assert!((v - (0.46 + 0.38) / 2.0).abs() < 1e-12 && l == WdLevel::Family);
        assert!(t.lookup("Quercus robur", None).is_none());
    }

    #[test]
    fn taxon_means_count_records_and_settle_a_genus_in_two_families() {
        let rows = [
            ("Pinaceae", "Pinus", "sylvestris", 0.40),
            ("Pinaceae", "Pinus", "sylvestris", 0.44),
            ("Pinaceae", "Pinus", "nigra", 0.50),
            ("Violaceae", "Pinus", "nigra", 0.52),
        ];
        let m = taxon_means(
            rows.iter()
                .map(|(a, b, c, d)| (a.to_string(), b.to_string(), c.to_string(), *d)),
        );
        let levels: Vec<_> = m.iter().map(|t| (t.level, t.records)).collect();
        assert_eq!(
            levels,
            [
                (WdLevel::Family, 4),
                (WdLevel::Genus, 4),
                (WdLevel::Species, 2),
                (WdLevel::Species, 2)
            ]
        );
        // Three records name Pinaceae, one Violaceae: the genus and its species are Pinaceae's.
        assert!(m.iter().all(|t| t.family == "Pinaceae"));
        let nigra = &m[2];
        assert_eq!(nigra.species, "Pinus nigra");
        assert!((nigra.wd - 0.51).abs() < 1e-12);
        assert!((nigra.sd.unwrap() - 0.02f64.sqrt() / 10.0).abs() < 1e-12);
        assert!((m[1].wd - (0.42 + 0.51) / 2.0).abs() < 1e-12);
    }
}
