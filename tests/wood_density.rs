//! The built-in wood density table: made from GWDD as its header says, resolved at the right
//! level through the product path (`process`, `carbon`), and overridden by a configured table.
mod common;

use std::path::Path;
use std::process::Command;

use tlscarbon::io::tables::{self, BUNDLED_WOOD_DENSITY};
use tlscarbon::pipeline::biomass::{WdLevel, taxon_means};

/// The walk-through's plot (README, "A session with curl").
const PINE_PLOT: &str = r#"{"name":"pine plot","crs":"local","sensor":"TLS",
  "geometry":{"center":[5,5],"radius_m":5},"forest_type":"temperate_conifer",
  "default_species":"SPECIES"}"#;

#[test]
fn the_bundled_table_is_gwdd_2009_aggregated_as_its_header_says() {
    let Some(d) = common::data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("gwdd_taxa.csv");
    let run = Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
        .args(["wood-density-table"])
        .arg(d.join("biomass/wdData.csv"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        std::fs::read_to_string(&out).unwrap() == BUNDLED_WOOD_DENSITY,
        "crates/core/data/gwdd_taxa.csv is not what its header's command makes"
    );
    let rows = tables::wood_density_records(BUNDLED_WOOD_DENSITY.as_bytes()).unwrap();
    let means = taxon_means(rows.into_iter());
    let count = |l: WdLevel| means.iter().filter(|m| m.level == l).count();
    assert_eq!(
        [
            count(WdLevel::Species),
            count(WdLevel::Genus),
            count(WdLevel::Family)
        ],
        [8386, 1687, 193]
    );
}

/// Independent means from the records: a species' of its records, its genus' of the genus'
/// species means.
fn gwdd_means(d: &Path, genus: &str, epithet: &str) -> (f64, f64) {
    let mut r = csv::Reader::from_path(d.join("biomass/wdData.csv")).unwrap();
    let mut by_species: std::collections::BTreeMap<String, Vec<f64>> = Default::default();
    for rec in r.records().map(Result::unwrap).filter(|x| &x[1] == genus) {
        by_species
            .entry(rec[2].to_string())
            .or_default()
            .push(rec[3].parse().unwrap());
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let species_means: Vec<f64> = by_species.values().map(|v| mean(v)).collect();
    (mean(&by_species[epithet]), mean(&species_means))
}

#[test]
fn species_genus_family_and_unknown_names_resolve_at_their_level() {
    let Some(d) = common::data() else { return };
    let t = tables::bundled_wood_density().unwrap();
    let (sylvestris, pinus) = gwdd_means(&d, "Pinus", "sylvestris");
    let (v, sd, l) = t.lookup("Pinus sylvestris", None).unwrap();
    assert_eq!(
        (l, sd),
        (WdLevel::Species, tlscarbon::pipeline::biomass::SD_SPECIES)
    );
    assert!(
        (v - sylvestris).abs() < 1e-6 && (v - 0.3954).abs() < 1e-9,
        "{v}"
    );
    for genus_only in ["Pinus", "Pinus notarealname"] {
        let (v, _, l) = t.lookup(genus_only, None).unwrap();
        assert_eq!(l, WdLevel::Genus, "{genus_only}");
        assert!((v - pinus).abs() < 1e-6, "{v} vs {pinus}");
    }
    let (v, _, l) = t.lookup("Pinaceae", None).unwrap();
    assert_eq!(l, WdLevel::Family);
    assert!((v - 0.442891).abs() < 1e-6, "{v}");
    assert!(t.lookup("Notagenus notaspecies", None).is_none());
}

/// `carbon` on a tree table whose species resolve at each level, with the built-in table.
#[test]
fn the_carbon_command_resolves_each_level_and_flags_the_default() {
    let dir = tempfile::tempdir().unwrap();
    let trees = dir.path().join("trees.csv");
    std::fs::write(
        &trees,
        "tree_id,dbh_cm,height_m,species\n1,30,20,Pinus sylvestris\n2,30,20,Pinus notarealname\n\
         3,30,20,Pinaceae\n4,30,20,Notagenus notaspecies\n",
    )
    .unwrap();
    let out = dir.path().join("carbon");
    let run = Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
        .args(["carbon"])
        .arg(&trees)
        .arg("--out")
        .arg(&out)
        .env_remove("TLSCARBON_WOOD_DENSITY")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(
        stdout.contains("wood density bundled GWDD 2009 (Zanne et al., via BIOMASS wdData): default 1, family 1, genus 1, species 1"),
        "{stdout}"
    );
    let csv = std::fs::read_to_string(out.join("trees.csv")).unwrap();
    let mut r = csv::Reader::from_reader(csv.as_bytes());
    let h = r.headers().unwrap().clone();
    let col = |n: &str| h.iter().position(|c| c == n).unwrap();
    let (wd, level) = (col("wood_density_g_cm3"), col("wd_level"));
    let got: Vec<(String, String)> = r
        .records()
        .map(|x| {
            let x = x.unwrap();
            (x[wd].to_string(), x[level].to_string())
        })
        .collect();
    let want = [
        ("0.3954", "species"),
        ("0.4403", "genus"),
        ("0.4429", "family"),
        ("0.5000", "default"),
    ];
    assert_eq!(
        got,
        want.map(|(a, b)| (a.to_string(), b.to_string())),
        "{csv}"
    );
}

/// `process` on the walk-through's pine plot: its species from the built-in table, a configured
/// table over it, and an unknown species on the default with a flag on each tree.
#[test]
fn process_takes_the_bundled_table_unless_one_is_configured() {
    let Some(d) = common::data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let scan = d.join("treels/pine_plot.laz");
    let own = dir.path().join("own.csv");
    std::fs::write(
        &own,
        "family,genus,species,wd\nPinaceae,Pinus,sylvestris,0.61\n",
    )
    .unwrap();
    let run = |species: &str, table: Option<&Path>| {
        let plot = dir.path().join(format!("{species}.json"));
        std::fs::write(&plot, PINE_PLOT.replace("SPECIES", species)).unwrap();
        let out = dir.path().join(format!("{species}-{}", table.is_some()));
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_tlscarbon"));
        cmd.arg("process")
            .arg(&scan)
            .arg("--plot")
            .arg(&plot)
            .arg("--out")
            .arg(&out);
        cmd.env_remove("TLSCARBON_WOOD_DENSITY");
        if let Some(t) = table {
            cmd.arg("--wood-density").arg(t);
        }
        let r = cmd.output().unwrap();
        let stdout = String::from_utf8_lossy(&r.stdout).to_string();
        assert!(
            r.status.success(),
            "{stdout}{}",
            String::from_utf8_lossy(&r.stderr)
        );
        let summary: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("plot.json")).unwrap()).unwrap();
        let trees = std::fs::read_to_string(out.join("trees.csv")).unwrap();
        let report = std::fs::read_to_string(out.join("report.html")).unwrap();
        let at = report.find("<p id=\"wood-density\">").unwrap();
        let levels = report[at..report[at..].find("</p>").unwrap() + at].to_string();
        (stdout, summary["carbon"].clone(), trees, levels)
    };
    let report_says = |levels: &str, counts: &str| {
        let want = format!(
            "Wood density: bundled GWDD 2009 (Zanne et al., via BIOMASS wdData): {counts} ("
        );
        assert!(levels.contains(&want), "{levels}");
    };
    let (line, bundled, trees, levels) = run("Pinus sylvestris", None);
    report_says(&levels, "species 10");
    assert!(
        line.contains(
            "; wood density bundled GWDD 2009 (Zanne et al., via BIOMASS wdData): species 10 ->"
        ),
        "{line}"
    );
    assert_eq!(bundled["wd_levels"], serde_json::json!({"species": 10}));
    assert!(
        trees
            .lines()
            .skip(1)
            .all(|l| l.contains(",Pinus sylvestris,0.3954,0.0708,species,"))
    );
    assert!(!trees.contains("wd_default"));

    let (line, configured, trees, _) = run("Pinus sylvestris", Some(&own));
    let source = configured["wood_density_source"].as_str().unwrap();
    assert!(source.starts_with(&own.display().to_string()), "{source}");
    assert!(
        line.contains(&format!("; wood density {}: species 10 ->", own.display())),
        "{line}"
    );
    assert!(
        trees
            .lines()
            .skip(1)
            .all(|l| l.contains(",Pinus sylvestris,0.6100,0.0708,species,"))
    );

    let (_, unknown, trees, levels) = run("Notagenus notaspecies", None);
    report_says(&levels, "default 10");
    assert_eq!(unknown["wd_levels"], serde_json::json!({"default": 10}));
    assert!(
        trees
            .lines()
            .skip(1)
            .all(|l| l.contains("wd_default") && l.contains(",0.5000,0.1000,default,"))
    );

    // The stock follows the density: the volume route is proportional to it, Chave 2014 to
    // its 0.976th power, so the ratio of stocks lies between the two.
    let stock = |c: &serde_json::Value| c["carbon_mg_ha"]["mean"].as_f64().unwrap();
    let (b, c, u) = (stock(&bundled), stock(&configured), stock(&unknown));
    eprintln!("pine plot, Mg C/ha: bundled {b:.2}, configured 0.61 {c:.2}, default 0.50 {u:.2}");
    for (ratio, rho) in [(c / b, 0.61_f64 / 0.3954), (u / b, 0.5 / 0.3954)] {
        assert!(
            (rho.powf(0.976) * 0.97..rho * 1.03).contains(&ratio),
            "stock ratio {ratio} for density ratio {rho}"
        );
    }
}
