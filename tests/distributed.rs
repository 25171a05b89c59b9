//! The distributed form (issue 18): one API node (`serve --no-workers`) and three
//! `tlscarbon worker` processes sharing a PostgreSQL database and a data directory. Needs
//! `TLSCARBON_TEST_POSTGRES` (`.ci/run` starts a server and sets it); skips loudly without it,
//! except in CI.
mod common;

use std::collections::HashSet;
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::server::*;
use reqwest::StatusCode;
use serde_json::Value;
use tlscarbon::synth::SceneSpec;

/// Short, so that a stopped worker's job is taken over within the test.
const LEASE_S: u64 = 6;

struct Worker {
    child: Child,
}

impl Worker {
    fn start(dir: &Path) -> Worker {
        Worker::start_with(dir, dir, &[])
    }

    /// With its own data directory (another machine's disk), the database of the environment
    /// in `env_dir`, and `extra` flags.
    fn start_with(dir: &Path, env_dir: &Path, extra: &[&str]) -> Worker {
        let mut child = Command::new(BIN)
            .args([
                "worker",
                "--threads",
                "2",
                "--lease-s",
                &LEASE_S.to_string(),
                "--data-dir",
            ])
            .arg(dir)
            .args(db_args(env_dir))
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        assert_eq!(line.trim(), "worker ready");
        Worker { child }
    }

    /// Its name in the jobs' `worker` field ends so.
    fn suffix(&self) -> String {
        format!("-{}", self.child.id())
    }

    fn signal(&self, sig: &str) {
        assert!(self.try_signal(sig), "kill {sig}");
    }

    fn try_signal(&self, sig: &str) -> bool {
        Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status()
            .is_ok_and(|s| s.success())
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.try_signal("-CONT");
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A running job held by `w`, once there is one.
async fn job_held_by(e: &Env, s: &Server, w: &Worker, limit: Duration) -> Value {
    let t = Instant::now();
    loop {
        let running: Value = get_json(e, s, "/v1/jobs?state=running&limit=1000").await;
        let held = running.as_array().unwrap().iter().find(|j| {
            j["worker"]
                .as_str()
                .is_some_and(|n| n.ends_with(&w.suffix()))
        });
        if let Some(j) = held {
            return j.clone();
        }
        assert!(t.elapsed() < limit, "worker {} never ran a job", w.suffix());
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Seconds from `since` until `job` is taken from its worker: back in the queue, or already
/// claimed again (its attempt 2).
async fn taken_over(e: &Env, s: &Server, job: &Value, since: Instant) -> f64 {
    let id = job["id"].as_str().unwrap();
    loop {
        let j = common::server::job(e, s, id).await;
        if j["state"] == "queued" || j["attempts"].as_i64() > job["attempts"].as_i64() {
            return since.elapsed().as_secs_f64();
        }
        assert!(
            since.elapsed() < Duration::from_secs(120),
            "job {id} never taken over: {j}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn spec() -> SceneSpec {
    SceneSpec {
        seed: 11,
        size: 16.0,
        trees: 8,
        crown_points: 6000,
        shrubs: 3,
        ..Default::default()
    }
}

/// The trees and stock of `las` on the single-node SQLite default.
async fn single_node(las: &[u8]) -> (Value, Value) {
    single_node_with(las, None).await
}

/// [`single_node`] with this plot JSON instead of the default plot's.
async fn single_node_with(las: &[u8], plot_json: Option<&Value>) -> (Value, Value) {
    let dir = tempfile::tempdir().unwrap();
    let admin = token(dir.path(), "admin");
    let solo = Env {
        reader: admin.clone(),
        admin,
        http: reqwest::Client::new(),
        dir,
    };
    let s = Server::start(solo.dir.path(), &[]);
    let plot = match plot_json {
        Some(j) => create_plot_with(&solo, &s, j).await,
        None => create_plot(&solo, &s, "solo").await,
    };
    let (st, _) = upload(&solo, &s, &plot, las.to_vec()).await;
    assert_eq!(st, StatusCode::CREATED);
    let id = submit(&solo, &s, &plot).await;
    let j = wait_done(&solo, &s, &id, Duration::from_secs(300)).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    let trees = get_json(&solo, &s, &format!("/v1/plots/{plot}/trees")).await["trees"].clone();
    let stock =
        get_json(&solo, &s, &format!("/v1/plots/{plot}/summary")).await["summary"]["carbon"]
            .clone();
    assert!(trees.as_array().unwrap().len() >= 5, "{trees}");
    (trees, stock)
}

/// 30 plots at once on three workers; one worker is SIGKILLed mid-job, another stopped
/// (SIGSTOP, a hung machine) past its lease, then let go on, and the third stopped gracefully
/// (SIGTERM) and replaced. Every job finishes once, by a
/// worker that holds it, and every plot's trees and stock equal a single-node SQLite run's.
#[tokio::test]
async fn thirty_plots_on_three_workers_finish_once_each_through_a_kill_and_a_hang() {
    if !use_postgres() {
        return;
    }
    let e = env();
    let las = std::fs::read(las_of(&spec(), &e.dir.path().join("p.las"))).unwrap();
    let api = Server::start(e.dir.path(), &["--no-workers", "--rate-limit", "0"]);
    let mut workers: Vec<Worker> = (0..3).map(|_| Worker::start(e.dir.path())).collect();
    let mut plots = Vec::new();
    for k in 0..30 {
        let plot = create_plot(&e, &api, &format!("d{k}")).await;
        let (st, _) = upload(&e, &api, &plot, las.clone()).await;
        assert_eq!(st, StatusCode::CREATED);
        plots.push(plot);
    }
    let mut jobs = Vec::new();
    for plot in &plots {
        jobs.push(submit(&e, &api, plot).await);
    }

    let killed = job_held_by(&e, &api, &workers[0], Duration::from_secs(60)).await;
    workers[0].signal("-KILL");
    let killed_at = Instant::now();
    let hung = job_held_by(&e, &api, &workers[1], Duration::from_secs(60)).await;
    workers[1].signal("-STOP");
    let hung_at = Instant::now();

    let k_taken = taken_over(&e, &api, &killed, killed_at).await;
    let h_taken = taken_over(&e, &api, &hung, hung_at).await;
    assert!(
        k_taken <= LEASE_S as f64,
        "a dead worker of this host is seen at once: {k_taken:.1} s"
    );
    assert!(
        h_taken <= 2.0 * LEASE_S as f64,
        "a silent worker loses its job after the lease: {h_taken:.1} s"
    );
    let k = wait_done(
        &e,
        &api,
        killed["id"].as_str().unwrap(),
        Duration::from_secs(120),
    )
    .await;
    let k_secs = killed_at.elapsed().as_secs_f64();
    let h = wait_done(
        &e,
        &api,
        hung["id"].as_str().unwrap(),
        Duration::from_secs(120),
    )
    .await;
    let h_secs = hung_at.elapsed().as_secs_f64();
    // A worker stopped gracefully (SIGTERM) hands its job back at once, uncounted; a new
    // worker takes its place and the hung one goes on.
    let handed = job_held_by(&e, &api, &workers[2], Duration::from_secs(60)).await;
    workers[2].signal("-TERM");
    let handed_at = Instant::now();
    let handed_id = handed["id"].as_str().unwrap();
    loop {
        let j = common::server::job(&e, &api, handed_id).await;
        if j["state"] == "queued"
            || !j["worker"]
                .as_str()
                .is_some_and(|w| w.ends_with(&workers[2].suffix()))
        {
            break;
        }
        assert!(
            handed_at.elapsed() < Duration::from_secs(30),
            "not handed back: {j}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let handed_secs = handed_at.elapsed().as_secs_f64();
    workers.push(Worker::start(e.dir.path()));
    workers[1].signal("-CONT");
    for j in [&k, &h] {
        assert_eq!(j["state"], "succeeded", "{j}");
        assert_eq!(j["attempts"], 2, "taken over once: {j}");
    }
    assert!(
        !k["worker"]
            .as_str()
            .unwrap()
            .ends_with(&workers[0].suffix())
    );
    assert!(
        !h["worker"]
            .as_str()
            .unwrap()
            .ends_with(&workers[1].suffix())
    );
    eprintln!(
        "killed worker's job taken over after {k_taken:.1} s and finished after {k_secs:.1} s; hung worker's taken over after {h_taken:.1} s, finished after {h_secs:.1} s (lease {LEASE_S} s); SIGTERMed worker's job back in the queue after {handed_secs:.2} s"
    );

    let started = Instant::now();
    for id in &jobs {
        let j = wait_done(&e, &api, id, Duration::from_secs(600)).await;
        assert_eq!(j["state"], "succeeded", "{j}");
    }
    eprintln!(
        "30 plots done {:.1} s after the takeovers",
        started.elapsed().as_secs_f64()
    );
    // The hung worker, let go on, finds its job taken and stores nothing.
    tokio::time::sleep(Duration::from_secs(2 * LEASE_S)).await;
    let all: Value = get_json(&e, &api, "/v1/jobs?limit=1000").await;
    let all = all.as_array().unwrap();
    assert_eq!(all.len(), 30);
    let retried: HashSet<&str> = [&k, &h].iter().map(|j| j["id"].as_str().unwrap()).collect();
    for j in all {
        let id = j["id"].as_str().unwrap();
        // A job handed back on SIGTERM ran twice but counts once.
        let want = if retried.contains(id) { 2 } else { 1 };
        assert_eq!(
            j["attempts"], want,
            "ran exactly as often as it was taken over: {j}"
        );
        assert_eq!(j["state"], "succeeded", "{j}");
        if id == handed_id {
            assert!(
                !j["worker"]
                    .as_str()
                    .unwrap()
                    .ends_with(&workers[2].suffix()),
                "{j}"
            );
        }
    }
    let by: HashSet<&str> = all.iter().filter_map(|j| j["worker"].as_str()).collect();
    assert!(by.len() >= 2, "the jobs were shared: {by:?}");

    let (want_trees, want_stock) = single_node(&las).await;
    for p in &plots {
        let trees = get_json(&e, &api, &format!("/v1/plots/{p}/trees")).await["trees"].clone();
        let stock =
            get_json(&e, &api, &format!("/v1/plots/{p}/summary")).await["summary"]["carbon"]
                .clone();
        assert_eq!(
            trees, want_trees,
            "plot {p}: trees differ from the single node's"
        );
        assert_eq!(
            stock, want_stock,
            "plot {p}: stock differs from the single node's"
        );
        let runs: Value = get_json(&e, &api, &format!("/v1/plots/{p}/runs")).await;
        assert_eq!(
            runs.as_array().map(Vec::len),
            Some(1),
            "plot {p}: one run: {runs}"
        );
    }
    drop(workers);
}

/// Scans in an S3 bucket (`s3s-fs`, a file-system-backed S3 server that `.ci/run` starts;
/// `TLSCARBON_TEST_S3` names the bucket, the `AWS_*` variables its endpoint and keys): the API
/// node keeps no scan on its disk, a worker with a disk of its own fetches it by ranges, and
/// the results equal a single node's. The scan is larger than one part, so it goes up in parts.
#[tokio::test]
async fn scans_in_a_bucket_reach_a_worker_on_another_disk() {
    if !use_postgres() {
        return;
    }
    let Some(bucket) = test_bucket() else {
        return;
    };
    let e = env();
    let big = SceneSpec {
        seed: 12,
        size: 20.0,
        trees: 12,
        crown_points: 20000,
        ..Default::default()
    };
    let las = std::fs::read(las_of(&big, &e.dir.path().join("big.las"))).unwrap();
    assert!(
        las.len() > 16 << 20,
        "more than one 16 MiB part: {} bytes",
        las.len()
    );
    std::fs::remove_file(e.dir.path().join("big.las")).unwrap();
    let store = format!("{bucket}/t-{}", uuid::Uuid::new_v4().simple());
    let api = Server::start(e.dir.path(), &["--no-workers", "--store", &store]);
    let far = tempfile::tempdir().unwrap();
    let _w = Worker::start_with(far.path(), e.dir.path(), &["--store", &store]);
    let plot = create_plot(&e, &api, "bucket").await;
    let (st, body) = upload(&e, &api, &plot, las.clone()).await;
    assert_eq!(st, StatusCode::CREATED, "{body}");
    let id = submit(&e, &api, &plot).await;
    let j = wait_done(&e, &api, &id, Duration::from_secs(300)).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(
        files_in(&e.dir.path().join("scans")),
        0,
        "the API node keeps no scan"
    );
    let cached: Vec<u64> = std::fs::read_dir(far.path().join("cache"))
        .unwrap()
        .flatten()
        .map(|f| f.metadata().unwrap().len())
        .collect();
    assert_eq!(
        cached,
        vec![las.len() as u64],
        "the worker fetched the scan whole"
    );
    let trees = get_json(&e, &api, &format!("/v1/plots/{plot}/trees")).await["trees"].clone();
    let stock =
        get_json(&e, &api, &format!("/v1/plots/{plot}/summary")).await["summary"]["carbon"].clone();
    let (want_trees, want_stock) = single_node(&las).await;
    assert_eq!(trees, want_trees);
    assert_eq!(stock, want_stock);
}

/// A big plot run as tiles (`params.tiles`, 3 × 3) on two workers. Both take tiles; the worker
/// holding the job (it runs tiles too, and merges) is SIGKILLed once a tile is done. The other
/// takes the job over, keeps the tiles done, re-runs the one that died with its worker, and
/// merges. The plot's trees equal a single node's run of the whole plot, untiled, and so does
/// its stock within 0.2 %.
#[tokio::test]
async fn a_tiled_plot_is_shared_by_two_workers_and_survives_a_kill() {
    if !use_postgres() {
        return;
    }
    let e = env();
    let spec = SceneSpec {
        seed: 13,
        size: 40.0,
        trees: 20,
        crown_points: 6000,
        shrubs: 4,
        ..Default::default()
    };
    let las = std::fs::read(las_of(&spec, &e.dir.path().join("big.las"))).unwrap();
    let plot_json = |params: Value| {
        serde_json::json!({"name": "big", "crs": "local", "sensor": "TLS",
            "geometry": {"center": [20.0, 20.0], "radius_m": 18.0},
            "forest_type": "temperate_conifer", "default_species": "Pinus sylvestris",
            "params": params})
    };
    let tiled = plot_json(serde_json::json!({"tiles": {"size_m": 14.0, "buffer_m": 6.0}}));
    let api = Server::start(e.dir.path(), &["--no-workers"]);
    let workers: Vec<Worker> = (0..2).map(|_| Worker::start(e.dir.path())).collect();
    let plot = create_plot_with(&e, &api, &tiled).await;
    let (st, _) = upload(&e, &api, &plot, las.clone()).await;
    assert_eq!(st, StatusCode::CREATED);
    let id = submit(&e, &api, &plot).await;

    // Once both workers run tiles and the job's own has finished one, kill the job's.
    let t = Instant::now();
    let (before, holder) = loop {
        let j = common::server::job(&e, &api, &id).await;
        let tiles = j["tiles"].as_array().cloned().unwrap_or_default();
        let done: Vec<Value> = tiles
            .iter()
            .filter(|t| t["state"] == "done")
            .cloned()
            .collect();
        // Both workers have taken tiles, and the job's own has finished one.
        let holder = j["worker"].as_str().unwrap_or("").to_string();
        let mine = |t: &Value| t["worker"].as_str() == Some(holder.as_str());
        let shared = tiles.iter().any(|t| t["worker"].is_string() && !mine(t));
        if done.iter().any(mine) && shared && done.len() < tiles.len() && j["state"] == "running" {
            break (done, holder);
        }
        assert!(j["state"] != "succeeded", "finished before the kill: {j}");
        assert!(t.elapsed() < Duration::from_secs(120), "no tile done: {j}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let killed = workers
        .iter()
        .position(|w| holder.ends_with(&w.suffix()))
        .expect("one of ours holds the job");
    workers[killed].signal("-KILL");
    let j = wait_done(&e, &api, &id, Duration::from_secs(300)).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    assert_eq!(j["attempts"], 2, "the job was taken over once: {j}");
    let tiles = j["tiles"].as_array().unwrap();
    assert!(
        tiles.len() >= 9,
        "3 × 3 tiles or more (crowns widen the extent): {j}"
    );
    assert!(tiles.iter().all(|t| t["state"] == "done"), "{j}");
    for b in &before {
        let after = &tiles[b["tile"].as_u64().unwrap() as usize];
        assert_eq!(after["worker"], b["worker"], "a done tile is kept: {after}");
        assert_eq!(
            after["attempts"], b["attempts"],
            "and not run again: {after}"
        );
    }
    // The job's stage rows sum its tiles' stages.
    let read = j["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "read")
        .unwrap();
    let tile_points: i64 = tiles.iter().map(|t| t["points"].as_i64().unwrap()).sum();
    assert_eq!(read["points_out"].as_i64(), Some(tile_points), "{j}");
    let by: HashSet<&str> = tiles.iter().filter_map(|t| t["worker"].as_str()).collect();
    assert!(by.len() >= 2, "the tiles were shared: {by:?}");
    let secs: Vec<f64> = tiles.iter().filter_map(|t| t["seconds"].as_f64()).collect();
    eprintln!(
        "{} tiles by {} workers, {} done before the kill; seconds per tile {secs:.1?}",
        tiles.len(),
        by.len(),
        before.len()
    );
    assert_eq!(
        files_in(&e.dir.path().join("scans").join("tiles").join(&id)),
        0,
        "merged parts are removed"
    );

    let trees = get_json(&e, &api, &format!("/v1/plots/{plot}/trees")).await["trees"].clone();
    let stock =
        get_json(&e, &api, &format!("/v1/plots/{plot}/summary")).await["summary"]["carbon"].clone();
    let whole = plot_json(serde_json::json!({}));
    let (want_trees, want_stock) = single_node_with(&las, Some(&whole)).await;
    let (got, want) = (trees.as_array().unwrap(), want_trees.as_array().unwrap());
    assert_eq!(got.len(), want.len(), "the same trees");
    assert!(want.len() >= 15, "{want_trees}");
    for (a, b) in got.iter().zip(want) {
        let f = |v: &Value, k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        let apart = (f(a, "x") - f(b, "x")).hypot(f(a, "y") - f(b, "y"));
        assert!(apart <= 0.001, "{apart} m apart: {a} vs {b}");
        assert!((f(a, "dbh_cm") - f(b, "dbh_cm")).abs() <= 0.1, "{a} vs {b}");
        let h = (f(a, "height_m") - f(b, "height_m")).abs();
        assert!(
            h <= 0.01 || (h.is_nan() && b["height_m"].is_null()),
            "{a} vs {b}"
        );
        assert_eq!(a["biomass_route"], b["biomass_route"], "{a} vs {b}");
        assert_eq!(a["qsm_status"], b["qsm_status"], "{a} vs {b}");
    }
    let mean = |s: &Value| s["carbon_mg_ha"]["mean"].as_f64().unwrap();
    eprintln!(
        "{} trees; stock tiled {:.3} vs untiled {:.3} Mg C/ha",
        got.len(),
        mean(&stock),
        mean(&want_stock)
    );
    // Every tile is scaled to the plot's survey, as the whole plot is (tests/tiles.rs).
    assert!(
        (mean(&stock) - mean(&want_stock)).abs() <= 0.001 * mean(&want_stock),
        "{stock} vs {want_stock}"
    );
    drop(workers);
}

/// The S3 bucket of the object-store tests (`TLSCARBON_TEST_S3`); skips loudly without it,
/// except in CI.
fn test_bucket() -> Option<String> {
    let b = std::env::var("TLSCARBON_TEST_S3").ok();
    if b.is_none() {
        assert!(
            std::env::var("CI").is_err(),
            "CI runs the object-store tests: set TLSCARBON_TEST_S3"
        );
        eprintln!(
            "!!! SKIPPED: TLSCARBON_TEST_S3 is not set (s3://bucket of an S3-compatible server) !!!"
        );
    }
    b
}

/// A resumable upload through two API nodes in turn (another machine each: own data
/// directory, shared database and bucket), as behind a load balancer. Its chunks are in the
/// bucket, so either node takes the next one and tells the offset; a chunk sent again at an
/// offset already taken is refused; neither node keeps a chunk on its disk; the scan it
/// becomes is the file sent, byte for byte.
#[tokio::test]
async fn a_resumable_upload_crosses_api_nodes() {
    if !use_postgres() {
        return;
    }
    let Some(bucket) = test_bucket() else {
        return;
    };
    let e = env();
    let las = std::fs::read(las_of(&spec(), &e.dir.path().join("p.las"))).unwrap();
    std::fs::remove_file(e.dir.path().join("p.las")).unwrap();
    let store = format!("{bucket}/t-{}", uuid::Uuid::new_v4().simple());
    let far = tempfile::tempdir().unwrap();
    std::fs::copy(
        e.dir.path().join(common::server::PG_URL_FILE),
        far.path().join(common::server::PG_URL_FILE),
    )
    .unwrap();
    let flags = ["--no-workers", "--store", store.as_str()];
    let nodes = [
        Server::start(e.dir.path(), &flags),
        Server::start(far.path(), &flags),
    ];
    let plot = create_plot(&e, &nodes[0], "tus").await;
    let r = e
        .http
        .post(nodes[0].url(&format!("/v1/plots/{plot}/uploads")))
        .bearer_auth(&e.admin)
        .header("Tus-Resumable", "1.0.0")
        .header("Upload-Length", las.len().to_string())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::CREATED);
    let loc = r.headers()["location"].to_str().unwrap().to_string();
    let patch = |node: usize, from: usize, to: usize| {
        e.http
            .patch(nodes[node].url(&loc))
            .bearer_auth(&e.admin)
            .header("Tus-Resumable", "1.0.0")
            .header("Content-Type", "application/offset+octet-stream")
            .header("Upload-Offset", from.to_string())
            .body(las[from..to].to_vec())
            .send()
    };
    let cuts = [0, las.len() / 3, 2 * las.len() / 3, las.len()];
    for k in 0..3 {
        let head = e
            .http
            .head(nodes[(k + 1) % 2].url(&loc))
            .bearer_auth(&e.admin)
            .header("Tus-Resumable", "1.0.0")
            .send()
            .await
            .unwrap();
        assert_eq!(
            head.headers()["upload-offset"].to_str().unwrap(),
            cuts[k].to_string(),
            "the other node tells the offset"
        );
        if k == 2 {
            // The second chunk again, to the other node: that offset is taken. (On a client
            // of its own: the node answers before reading the body, then closes the
            // connection.)
            let r = reqwest::Client::new()
                .patch(nodes[0].url(&loc))
                .bearer_auth(&e.admin)
                .header("Tus-Resumable", "1.0.0")
                .header("Content-Type", "application/offset+octet-stream")
                .header("Upload-Offset", cuts[1].to_string())
                .body(las[cuts[1]..cuts[2]].to_vec())
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), StatusCode::CONFLICT);
        }
        let r = patch(k % 2, cuts[k], cuts[k + 1]).await.unwrap();
        assert_eq!(r.status(), StatusCode::NO_CONTENT, "chunk {k}");
    }
    let scans: Value = get_json(&e, &nodes[1], &format!("/v1/plots/{plot}/scans")).await;
    let scans = scans.as_array().cloned().unwrap_or_default();
    assert_eq!(scans.len(), 1, "{scans:?}");
    use sha2::Digest;
    let want = hex::encode(sha2::Sha256::digest(&las));
    assert_eq!(scans[0]["sha256"], want.as_str(), "{scans:?}");
    for dir in [e.dir.path(), far.path()] {
        assert_eq!(
            files_in(&dir.join("uploads")),
            0,
            "no chunk stays on a node"
        );
        assert_eq!(files_in(&dir.join("scans")), 0, "nor the scan");
    }
}
