//! The web interface in a real browser: `tests/browser/ui.mjs` (playwright-core driving
//! Debian's Chromium) against the real server. `.ci/run` installs Chromium and the npm
//! package; without them the test is skipped loudly, and never in CI.
mod common;

use std::path::Path;
use std::process::Command;

use common::server::*;

/// Whether node, the npm package and Chromium are here (CI must have them).
fn tools() -> bool {
    let chromium = std::env::var("CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into());
    let missing: Vec<&str> = [
        (
            "node",
            Command::new("node").arg("--version").output().is_ok(),
        ),
        (
            "tests/browser/node_modules/playwright-core",
            Path::new("tests/browser/node_modules/playwright-core").is_dir(),
        ),
        ("chromium", Path::new(&chromium).exists()),
    ]
    .into_iter()
    .filter(|(_, ok)| !ok)
    .map(|(name, _)| name)
    .collect();
    if missing.is_empty() {
        return true;
    }
    assert!(
        std::env::var("CI").is_err(),
        "{missing:?} missing: .ci/run installs them"
    );
    eprintln!(
        "SKIPPED: {missing:?} not installed (apt-get install chromium; npm ci in tests/browser)"
    );
    false
}

#[test]
fn the_web_interface_runs_a_plot_from_sign_in_to_report() {
    if !tools() {
        return;
    }
    let e = env();
    // The script fills the store with 1 000 plots as fast as it can.
    let s = Server::start(e.dir.path(), &["--rate-limit", "0"]);
    let scan = match common::data() {
        Some(d) => d.join("treels/pine_plot.laz"),
        None => las_of(&small_spec(1), &e.dir.path().join("s.las")),
    };
    // Screenshots stay beside the build output for CI to keep as artefacts.
    let shots = Path::new(env!("CARGO_TARGET_TMPDIR")).join("screenshots");
    std::fs::create_dir_all(&shots).unwrap();
    let out = Command::new("node")
        .arg("tests/browser/ui.mjs")
        .env("BASE", &s.base)
        .env("TOKEN", &e.admin)
        .env("SCAN", &scan)
        .env("SHOTS", &shots)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}");
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("browser: done"));
    for shot in [
        "01-plots",
        "03-uploaded",
        "04-results",
        "06-report-offline",
        "07-change",
    ] {
        assert!(shots.join(format!("{shot}.png")).is_file(), "{shot}");
    }
    eprintln!("screenshots in {}", shots.display());
}
