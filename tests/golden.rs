//! What `process` writes, held against what a reviewed earlier version wrote: a refactoring
//! must not move a number. Four runs through the binary (the product path): the real
//! `treels/pine_plot` clip with the defaults, a generated 20-tree plot on a 10° slope whole
//! and in 12 m tiles, and the real `treels/pine` tree as `single_tree`. The tree table and the
//! stem curves are compared line by line (a failure shows the first line that moved); the
//! cylinder table, the three rasters and the plot summary (without the stage timings and the
//! provenance, which records the parameter tree itself) by SHA-256.
//!
//! `tests/golden/` was written by the version before the change that introduced this test.
//! When a change is meant to move numbers, rewrite it with `GOLDEN_BLESS=1 cargo test --test
//! golden` and say why in the commit; `GOLDEN_BIN=path` runs another binary (how the files
//! were made from the earlier version).
mod common;

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

const COMPARED: [&str; 2] = ["trees.csv", "stem_curves.csv"];
const HASHED: [&str; 4] = ["qsm.csv", "dtm.asc", "dsm.asc", "chm.asc"];

fn golden_dir(case: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(case)
}

fn binary() -> PathBuf {
    std::env::var_os("GOLDEN_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_tlscarbon")))
}

/// The generated plot (the `synth` command's scene for these settings).
fn scene(dir: &Path) -> PathBuf {
    let spec = tlscarbon::synth::SceneSpec {
        seed: 7,
        size: 30.0,
        trees: 20,
        slope_deg: 10.0,
        ..Default::default()
    };
    let scene = tlscarbon::synth::generate(&spec);
    let path = dir.join("scene.las");
    tlscarbon::io::lasio::write(
        &path,
        &tlscarbon::cloud::Cloud::from_world(&scene.points, 0),
    )
    .expect("write the scene");
    path
}

/// The summary without what legitimately differs between identical runs or versions.
fn summary_digest(plot_json: &Path) -> String {
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(plot_json).expect("plot.json")).expect("json");
    let o = v.as_object_mut().expect("object");
    o.remove("provenance");
    for s in o
        .get_mut("stages")
        .and_then(|s| s.as_array_mut())
        .into_iter()
        .flatten()
    {
        s.as_object_mut().expect("stage").remove("seconds");
    }
    hex(&serde_json::to_vec(&v).expect("json"))
}

fn hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn sums(out: &Path) -> String {
    let mut s = String::new();
    for f in HASHED {
        let bytes = std::fs::read(out.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
        s.push_str(&format!("{}  {f}\n", hex(&bytes)));
    }
    s.push_str(&format!(
        "{}  plot.json (normalised)\n",
        summary_digest(&out.join("plot.json"))
    ));
    s
}

/// Runs `process` on `scan` with `plot` (JSON text, or the default plot) and holds its outputs
/// against `tests/golden/<case>`.
fn check(case: &str, scan: &Path, plot: Option<&str>) {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("out");
    let mut cmd = std::process::Command::new(binary());
    cmd.arg("--quiet")
        .arg("process")
        .arg(scan)
        .arg("--out")
        .arg(&out);
    if let Some(json) = plot {
        let p = dir.path().join("plot.json");
        std::fs::write(&p, json).expect("plot json");
        cmd.arg("--plot").arg(p);
    }
    // The README's process command: no wood density table unless one is given.
    cmd.env_remove("TLSCARBON_WOOD_DENSITY");
    let run = cmd.output().expect("process runs");
    assert!(
        run.status.success(),
        "{case}: process failed: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    let golden = golden_dir(case);
    if std::env::var_os("GOLDEN_BLESS").is_some() {
        std::fs::create_dir_all(&golden).expect("golden dir");
        for f in COMPARED {
            std::fs::copy(out.join(f), golden.join(f)).expect("copy");
        }
        std::fs::write(golden.join("SHA256SUMS"), sums(&out)).expect("sums");
        return;
    }
    for f in COMPARED {
        let want = std::fs::read_to_string(golden.join(f)).expect("golden file");
        let got = std::fs::read_to_string(out.join(f)).expect("output");
        if let Some((k, (w, g))) = want
            .lines()
            .zip(got.lines())
            .enumerate()
            .find(|(_, (w, g))| w != g)
        {
            panic!("{case}/{f} line {}:\n  was {w}\n  now {g}", k + 1);
        }
        assert_eq!(
            want.lines().count(),
            got.lines().count(),
            "{case}/{f}: line count"
        );
    }
    let want = std::fs::read_to_string(golden.join("SHA256SUMS")).expect("golden sums");
    assert_eq!(sums(&out), want, "{case}: outputs moved");
}

#[test]
fn the_pine_plot_clip_comes_out_as_before() {
    let Some(data) = common::data() else { return };
    check("pine_plot", &data.join("treels/pine_plot.laz"), None);
}

#[test]
fn a_generated_plot_comes_out_as_before_whole_and_in_tiles() {
    let dir = tempfile::tempdir().expect("tempdir");
    let scan = scene(dir.path());
    let plot = r#"{"name":"golden scene","crs":"local","sensor":"TLS","forest_type":"temperate_broadleaf","default_species":"Fagus sylvatica"}"#;
    check("scene", &scan, Some(plot));
    let tiled = r#"{"name":"golden scene tiled","crs":"local","sensor":"TLS","forest_type":"temperate_broadleaf","default_species":"Fagus sylvatica","params":{"tiles":{"size_m":12}}}"#;
    check("scene_tiled", &scan, Some(tiled));
}

#[test]
fn the_single_pine_comes_out_as_before() {
    let plot = r#"{"name":"golden tree","crs":"local","sensor":"TLS","kind":"single_tree","default_species":"Pinus sylvestris"}"#;
    let Some(data) = common::data() else { return };
    check("pine_tree", &data.join("treels/pine.laz"), Some(plot));
}
