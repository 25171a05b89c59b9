//! The README's curl walk-through, extracted and run as it stands against the built binary
//! (`TLSCARBON`), on a free port and a temp data directory: what a newcomer copies works.
mod common;

use std::process::Command;

/// The first `sh` block after the "A session with curl" heading.
fn walkthrough() -> String {
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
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
        .env("API", format!("http://127.0.0.1:{port}"))
        .env("SCAN", &scan)
        .env_remove("TLSCARBON_DATA_DIR")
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
        dir.path().join("data").is_dir(),
        "the service kept its data in ./data"
    );
}
