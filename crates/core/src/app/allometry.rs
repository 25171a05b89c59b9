//! The local allometry of a project: the trees of its `process` runs whose tree models passed
//! their QC (route `qsm_volume`: AGB from the model's wood volume × wood density) fitted as
//! ln AGB = a + b·x (`pipeline::biomass::local`), the equation ready for the plots' params.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::io::tables::Table;
use crate::pipeline::biomass::EquationForm;
use crate::pipeline::biomass::local::{self, LocalFit, Sample};

/// What one run gave the fit.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RunUsed {
    /// Its output directory, as given (in the service: `plots/{id}/runs/{job}`).
    pub dir: String,
    /// Its plot's name (plot.json).
    pub plot: String,
    /// Its trees, and those whose tree model passed and gave their AGB.
    pub trees: usize,
    /// Of those, the trees the fit used.
    pub used: usize,
}

/// A fitted local allometry with where it came from.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Allometry {
    /// `local-` and the first 12 hex digits of the SHA-256 of the trees it was fitted on and
    /// its form: the same trees give the same version.
    pub version: String,
    /// The software that fitted it.
    pub software: String,
    /// The fit and its errors.
    pub fit: LocalFit,
    /// The runs it read.
    pub runs: Vec<RunUsed>,
    /// The parameters a plot takes to use it (trees without a passed model get it; `route`
    /// `user` for every tree).
    pub params: serde_json::Value,
}

/// The usable trees of one run's trees.csv.
fn samples(dir: &Path) -> Result<(RunUsed, Vec<Sample>)> {
    let read = |name: &str| {
        std::fs::read(dir.join(name))
            .map_err(|e| Error::invalid(format!("{}: {e}", dir.join(name).display())))
    };
    let t = Table::parse(&read("trees.csv")?)?;
    let plot: serde_json::Value = serde_json::from_slice(&read("plot.json")?)?;
    let c = |n: &str| t.col(&[n]);
    let text = |r: usize, n: &str| t.get(r, c(n)).unwrap_or("").to_string();
    let mut out = Vec::new();
    for r in 0..t.len() {
        if text(r, "qsm_status") != "ok" || text(r, "biomass_route") != "qsm_volume" {
            continue;
        }
        let s = Sample {
            dbh_cm: t.num(r, c("dbh_cm")).unwrap_or(f64::NAN),
            height_m: t.num(r, c("height_m")).unwrap_or(f64::NAN),
            wood_density: t.num(r, c("wood_density_g_cm3")).unwrap_or(f64::NAN),
            agb_kg: t.num(r, c("agb_kg")).unwrap_or(f64::NAN),
        };
        out.push(s);
    }
    let used = RunUsed {
        dir: dir.display().to_string(),
        plot: plot["plot"].as_str().unwrap_or_default().to_string(),
        trees: t.len(),
        used: out.len(),
    };
    Ok((used, out))
}

/// Fits the local allometry of the runs in `dirs` (`process` output directories), in `form`
/// or the best of the three by leave-one-out RMSE.
pub fn fit(dirs: &[PathBuf], form: Option<EquationForm>) -> Result<Allometry> {
    let mut runs = Vec::new();
    let mut all = Vec::new();
    for d in dirs {
        let (used, s) = samples(d)?;
        runs.push(used);
        all.extend(s);
    }
    fit_samples(runs, &all, form)
}

/// The trees of a run's rows the fit can use: those whose tree model passed its QC and gave
/// their AGB (route `qsm_volume`), as `process` writes them to trees.csv.
pub fn usable(rows: &[crate::pipeline::TreeRow]) -> Vec<Sample> {
    let ok = |t: &&crate::pipeline::TreeRow| {
        t.qsm_status == Some(crate::pipeline::qsm::QsmStatus::Ok)
            && t.carbon.biomass_route == "qsm_volume"
    };
    (rows.iter().filter(ok))
        .map(|t| Sample {
            dbh_cm: t.dbh_cm.unwrap_or(f64::NAN),
            height_m: t.height_m.unwrap_or(f64::NAN),
            wood_density: t.carbon.wood_density,
            agb_kg: t.carbon.agb_kg,
        })
        .collect()
}

/// The allometry of `all` (from `runs`), in `form` or the best of the three by
/// leave-one-out RMSE; its version from the trees and the form.
pub fn fit_samples(
    runs: Vec<RunUsed>,
    all: &[Sample],
    form: Option<EquationForm>,
) -> Result<Allometry> {
    let fit = match form {
        Some(f) => local::fit(all, f)?,
        None => local::best(all)?,
    };
    let mut h = Sha256::new();
    for s in all {
        h.update(format!(
            "{:.4},{:.4},{:.4},{:.4};",
            s.dbh_cm, s.height_m, s.wood_density, s.agb_kg
        ));
    }
    h.update(format!("{:?}", fit.equation.form));
    let version = format!("local-{}", &hex::encode(h.finalize())[..12]);
    let params = serde_json::json!({"biomass": {"equations": [fit.equation]}});
    Ok(Allometry {
        version,
        software: crate::params::provenance::VERSION.to_string(),
        fit,
        runs,
        params,
    })
}
