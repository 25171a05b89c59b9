//! The README's curl walk-through, extracted and run as it stands against the built binary
//! (`TLSCARBON`), on a free port and a temp data directory: what a newcomer copies works.
mod common;

use std::process::Command;

/// The first `sh` block after the "A session with curl" heading.
fn walkthrough() -> String {
    let readme = readme();
    let after = &readme[readme
        .find("## A session with curl")
        .expect("the README has the walk-through")..];
    let start = after.find("```sh\n").unwrap() + 6;
    after[start..start + after[start..].find("```").unwrap()].to_string()
}

#[test]
fn the_readme_walkthrough_runs_as_written() {
    for tool in ["curl", "jq"] {
        if Command::new(tool).arg("--version").output().is_err() {
            assert!(
                std::env::var("CI").is_err(),
                "{tool} is missing: .ci/run installs it"
            );
            eprintln!("SKIPPED: {tool} not installed");
            return;
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let scan = match common::data() {
        Some(d) => d.join("treels/pine_plot.laz"),
        None => common::server::las_of(&common::server::small_spec(1), &dir.path().join("s.las")),
    };
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let out = Command::new("bash")
        .args(["-euo", "pipefail", "-c", &walkthrough()])
        .current_dir(dir.path())
        .env("TLSCARBON", env!("CARGO_BIN_EXE_tlscarbon"))
        .env("TLSCARBON_BIND", format!("127.0.0.1:{port}"))
        .env("SCAN", &scan)
        .env_remove("TLSCARBON_DATA_DIR")
        .env_remove("TLSCARBON_WOOD_DENSITY")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{stdout}");
    assert!(
        stdout.contains(r#"{"state":"succeeded","error":null}"#),
        "{stdout}"
    );
    assert!(
        stdout.contains("tree_id,x_m,y_m,z_ground_m,dbh_cm,height_m"),
        "{stdout}"
    );
    assert!(stdout.contains(r#""status":"ok""#), "{stdout}");
    assert!(
        dir.path().join("walkthrough").is_dir() && !dir.path().join("data").exists(),
        "the service kept its data in ./walkthrough, apart from ./data"
    );
    if common::data().is_some() {
        // What the README prints for the pine plot: its species from the built-in table.
        for line in [
            r#""wd_levels":{"species":10}"#,
            r#"{"species":"Pinus sylvestris","wood_density":0.3954,"wd_level":"species"}"#,
        ] {
            assert!(stdout.contains(line), "{line} not in {stdout}");
            assert!(readme().contains(line), "the README does not show {line}");
        }
    }
}

/// The walk-through leaves a server on 8080 (the two commands' `serve`) alone: it listens on
/// its own port by default and ends, with the server's message, if that port is taken too.
#[test]
fn the_walkthrough_does_not_hang_on_a_taken_port() {
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new("bash")
        .args(["-euo", "pipefail", "-c", &walkthrough()])
        .current_dir(dir.path())
        .env("TLSCARBON", env!("CARGO_BIN_EXE_tlscarbon"))
        .env("TLSCARBON_BIND", format!("127.0.0.1:{port}"))
        .env_remove("TLSCARBON_DATA_DIR")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("ddress already in use"), "{stderr}");
    assert!(walkthrough().contains("TLSCARBON_BIND:-127.0.0.1:8181"));
}

/// The README's offline command, as written (the binary for `cargo run --release --`): every
/// file it lists is written, and the summary line names the wood density table it used.
#[test]
fn the_readme_process_command_writes_what_it_lists() {
    let Some(d) = common::data() else { return };
    let readme = readme();
    let cmd = "cargo run --release -- process ../shared/data/treels/pine_plot.laz --out out/";
    assert!(readme.contains(cmd));
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
        .args([
            "process",
            &d.join("treels/pine_plot.laz").to_string_lossy(),
            "--out",
        ])
        .arg(dir.path().join("out"))
        .env_remove("TLSCARBON_WOOD_DENSITY")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in [
        "trees.csv",
        "stem_curves.csv",
        "plot.json",
        "dtm.asc",
        "dsm.asc",
        "chm.asc",
        "dtm.tif",
        "dsm.tif",
        "chm.tif",
        "qsm.csv",
        "qsm.ply",
        "noise.laz",
        "report.html",
    ] {
        assert!(readme.contains(&format!("out/{f}")) || f.ends_with(".asc") || f.ends_with(".tif"));
        assert!(dir.path().join("out").join(f).is_file(), "out/{f} missing");
    }
    // No plot file: no species, so every counted tree takes the default, and says so.
    assert!(
        stdout.contains(
            "; wood density bundled GWDD 2009 (Zanne et al., via BIOMASS wdData): default 12 ->"
        ),
        "{stdout}"
    );
    let trees = std::fs::read_to_string(dir.path().join("out/trees.csv")).unwrap();
    assert!(
        trees.lines().skip(1).all(|l| l.contains("wd_default")),
        "{trees}"
    );
}

fn readme() -> String {
    std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap()
}
