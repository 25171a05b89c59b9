//! Faults that leave nothing behind: a full disk during a job, at the result write and during
//! an upload; SIGKILL during an upload and inside the result transaction. Every job ends in a
//! terminal state, no temp file survives a restart, and the database passes integrity_check.
//!
//! The full disk is a real one: a small tmpfs (these tests run as root, as CI does).
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use common::server::*;
use reqwest::StatusCode;
use serde_json::Value;

/// A tmpfs of `mb` MiB, unmounted on drop.
struct Tmpfs {
    dir: tempfile::TempDir,
}

impl Tmpfs {
    fn mount(mb: u64) -> Option<Tmpfs> {
        let dir = tempfile::tempdir().unwrap();
        let ok = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={mb}m"), "tmpfs"])
            .arg(dir.path())
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            assert!(
                std::env::var_os("CI").is_none(),
                "CI must run as root so the disk-full tests can mount a tmpfs"
            );
            eprintln!(
                "!!! SKIPPED: cannot mount a tmpfs (not root); the disk-full tests did not run !!!"
            );
            return None;
        }
        Some(Tmpfs { dir })
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }

    /// Fills the file system; returns the filler to delete for space to return.
    fn fill(&self) -> PathBuf {
        use std::io::Write;
        let p = self.path().join("filler");
        let mut f = std::fs::File::create(&p).unwrap();
        // Ever smaller blocks, down to single bytes: not a page may stay free.
        for size in [1 << 16, 1 << 12, 1 << 9, 1] {
            let block = vec![7u8; size];
            while f.write_all(&block).is_ok() {}
        }
        let _ = f.sync_all();
        p
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount")
            .arg("-l")
            .arg(self.dir.path())
            .status();
    }
}

fn check(data: &Path) -> String {
    let out = Command::new(BIN)
        .args(["check", "--data-dir"])
        .arg(data)
        .output()
        .unwrap();
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Empties SQLite's WAL file, so the next write must grow it (a WAL keeps its size otherwise,
/// and a write could land in space it already holds).
async fn truncate_wal(db: &Path) {
    use sqlx::ConnectOptions;
    use sqlx::Row;
    let mut c = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(db)
        .connect()
        .await
        .unwrap();
    let r = sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
        .fetch_one(&mut c)
        .await
        .unwrap();
    assert_eq!(r.get::<i64, _>(0), 0, "the checkpoint was blocked");
}

async fn wait_stage(e: &Env, s: &Server, id: &str, stage: &str) {
    let t = Instant::now();
    while job(e, s, id).await["stage"] != stage {
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "job never reached {stage}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

async fn scan_plot(e: &Env, s: &Server, seed: u64) -> String {
    let plot = create_plot(e, s, "faults").await;
    let las = std::fs::read(las_of(
        &small_spec(seed),
        &e.dir.path().join(format!("s{seed}.las")),
    ))
    .unwrap();
    let (st, v) = upload(e, s, &plot, las).await;
    assert_eq!(st, StatusCode::CREATED, "{v}");
    plot
}

#[tokio::test]
async fn a_full_database_disk_at_the_result_write_is_retried_until_space_returns() {
    let Some(fs) = Tmpfs::mount(48) else { return };
    let e = env();
    let db = fs.path().join("tlscarbon.db");
    let url = format!("sqlite://{}", db.display());
    // Tokens live in the database the server uses.
    let admin = String::from_utf8(
        Command::new(BIN)
            .args([
                "token",
                "create",
                "--role",
                "admin",
                "--database-url",
                &url,
                "--data-dir",
            ])
            .arg(e.dir.path())
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap();
    let e = Env {
        admin: admin.split_whitespace().last().unwrap().into(),
        reader: admin.split_whitespace().last().unwrap().into(),
        ..e
    };
    let s = Server::start_with(
        e.dir.path(),
        &["--database-url", &url],
        &[("TLSCARBON_FAILPOINTS", "jobs.before_store:sleep3")],
    );
    let plot = scan_plot(&e, &s, 21).await;
    let id = submit(&e, &s, &plot).await;
    wait_stage(&e, &s, &id, "done").await;
    // The worker is done; the server is about to store: the database's disk fills up.
    truncate_wal(&db).await;
    let filler = fs.fill();
    tokio::time::sleep(Duration::from_secs(6)).await;
    assert_eq!(
        job(&e, &s, &id).await["state"],
        "running",
        "results cannot be stored yet"
    );
    std::fs::remove_file(filler).unwrap();
    let j = wait_done(&e, &s, &id, Duration::from_secs(60)).await;
    assert_eq!(j["state"], "succeeded", "stored once space returned: {j}");
    let trees: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/trees")).await;
    assert!(!trees["trees"].as_array().unwrap().is_empty());
    drop(s);
    let c = Command::new(BIN)
        .args(["check", "--database-url", &url, "--data-dir"])
        .arg(e.dir.path())
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&c.stdout).contains("integrity_check: ok"));
}

#[tokio::test]
async fn a_disk_full_beyond_the_retry_window_fails_the_job_once_space_returns() {
    let Some(fs) = Tmpfs::mount(48) else { return };
    let e = env();
    let db = fs.path().join("tlscarbon.db");
    let url = format!("sqlite://{}", db.display());
    let admin = String::from_utf8(
        Command::new(BIN)
            .args([
                "token",
                "create",
                "--role",
                "admin",
                "--database-url",
                &url,
                "--data-dir",
            ])
            .arg(e.dir.path())
            .output()
            .unwrap()
            .stdout,
    )
    .unwrap();
    let e = Env {
        admin: admin.split_whitespace().last().unwrap().into(),
        reader: admin.split_whitespace().last().unwrap().into(),
        ..e
    };
    let s = Server::start_with(
        e.dir.path(),
        &["--database-url", &url, "--result-retry-s", "2"],
        &[("TLSCARBON_FAILPOINTS", "jobs.before_store:sleep3")],
    );
    let plot = scan_plot(&e, &s, 22).await;
    let id = submit(&e, &s, &plot).await;
    wait_stage(&e, &s, &id, "done").await;
    truncate_wal(&db).await;
    let filler = fs.fill();
    tokio::time::sleep(Duration::from_secs(8)).await;
    std::fs::remove_file(filler).unwrap();
    let j = wait_done(&e, &s, &id, Duration::from_secs(60)).await;
    assert_eq!(j["state"], "failed", "{j}");
    assert!(
        j["error"].as_str().unwrap().contains("could not be stored"),
        "{j}"
    );
}

#[tokio::test]
async fn a_full_data_disk_fails_the_job_and_the_upload_cleanly() {
    let Some(fs) = Tmpfs::mount(64) else { return };
    let e = env();
    let data = fs.path().join("data");
    std::fs::create_dir_all(&data).unwrap();
    let admin = token(&data, "admin");
    let e = Env {
        admin: admin.clone(),
        reader: admin,
        ..e
    };
    let s = Server::start_with(
        &data,
        &[],
        &[("TLSCARBON_FAILPOINTS", "worker.biomass:sleep3")],
    );
    let plot = scan_plot(&e, &s, 23).await;
    let id = submit(&e, &s, &plot).await;
    wait_stage(&e, &s, &id, "biomass").await;
    // The worker is about to write its result onto a full disk.
    let filler = fs.fill();
    tokio::time::sleep(Duration::from_secs(5)).await;
    // An upload now: 507, and no temp file stays.
    let las = std::fs::read(las_of(&small_spec(24), &e.dir.path().join("more.las"))).unwrap();
    let (st, v) = upload(&e, &s, &plot, las.clone()).await;
    assert_eq!(st, StatusCode::INSUFFICIENT_STORAGE, "{v}");
    assert_eq!(v["error"], "storage_full");
    std::fs::remove_file(filler).unwrap();
    let j = wait_done(&e, &s, &id, Duration::from_secs(60)).await;
    assert_eq!(j["state"], "failed", "{j}");
    assert!(
        j["error"]
            .as_str()
            .unwrap()
            .to_lowercase()
            .contains("space"),
        "the reason says so: {j}"
    );
    assert_eq!(
        std::fs::read_dir(data.join("uploads")).unwrap().count(),
        0,
        "no temp file left"
    );
    // Space is back: the same upload goes through.
    assert_eq!(upload(&e, &s, &plot, las).await.0, StatusCode::CREATED);
    drop(s);
    assert!(check(&data).contains("integrity_check: ok"));
}

#[tokio::test]
async fn sigkill_during_an_upload_leaves_no_temp_file_after_restart() {
    let e = env();
    let s = Server::start(e.dir.path(), &[]);
    let plot = create_plot(&e, &s, "kill upload").await;
    let addr = s.base.trim_start_matches("http://").to_string();
    let mut c = std::net::TcpStream::connect(&addr).unwrap();
    use std::io::Write;
    write!(c, "POST /v1/plots/{plot}/scans HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {}\r\nContent-Length: 50000000\r\n\r\n", e.admin).unwrap();
    c.write_all(&vec![1u8; 5_000_000]).unwrap();
    std::thread::sleep(Duration::from_millis(500));
    let temps = std::fs::read_dir(e.dir.path().join("uploads"))
        .unwrap()
        .count();
    assert_eq!(temps, 1, "the upload is streaming to a temp file");
    s.kill();
    drop(c);
    assert_eq!(
        std::fs::read_dir(e.dir.path().join("uploads"))
            .unwrap()
            .count(),
        1,
        "the killed process left it"
    );
    let s = Server::start(e.dir.path(), &[]);
    assert_eq!(
        std::fs::read_dir(e.dir.path().join("uploads"))
            .unwrap()
            .count(),
        0,
        "the next start removed it"
    );
    let scans: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/scans")).await;
    assert_eq!(scans.as_array().unwrap().len(), 0);
}

#[tokio::test]
async fn sigkill_inside_the_result_transaction_requeues_and_stores_once() {
    let e = env();
    let s = Server::start_with(
        e.dir.path(),
        &[],
        &[("TLSCARBON_FAILPOINTS", "store.before_commit:sleep20")],
    );
    let plot = scan_plot(&e, &s, 25).await;
    let id = submit(&e, &s, &plot).await;
    wait_stage(&e, &s, &id, "done").await;
    tokio::time::sleep(Duration::from_millis(1500)).await;
    s.kill();
    let s = Server::start(e.dir.path(), &[]);
    let j = wait_done(&e, &s, &id, Duration::from_secs(120)).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["attempts"], 2);
    let runs: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/runs")).await;
    assert_eq!(runs.as_array().unwrap().len(), 1, "stored exactly once");
    let trees: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/trees")).await;
    assert_eq!(
        trees["trees"].as_array().unwrap().len() as u64,
        runs[0]["trees"].as_u64().unwrap()
    );
    drop(s);
    let out = check(e.dir.path());
    assert!(
        out.contains("integrity_check: ok") && out.contains("jobs running: 0"),
        "{out}"
    );
}
