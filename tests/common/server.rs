//! The real server binary on a loopback port with a temp data dir, and HTTP helpers.
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use reqwest::StatusCode;
use serde_json::{Value, json};
use tlscarbon::cloud::Cloud;
use tlscarbon::synth::{SceneSpec, generate};

pub const BIN: &str = env!("CARGO_BIN_EXE_tlscarbon");

/// Where an environment on PostgreSQL keeps its database URL, for the helpers.
pub const PG_URL_FILE: &str = ".test-database-url";

thread_local! {
    /// This test runs on PostgreSQL (`use_postgres`); a tokio test's body runs on its thread.
    static ON_POSTGRES: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Puts the rest of this test on PostgreSQL: every [`env`] it makes gets a fresh database on
/// the server `TLSCARBON_TEST_POSTGRES` names (a URL whose user may create databases). `false`,
/// with a loud skip, when none is configured; in CI that is a failure.
pub fn use_postgres() -> bool {
    if std::env::var("TLSCARBON_TEST_POSTGRES").is_err() {
        assert!(
            std::env::var("CI").is_err(),
            "CI runs every HTTP test on PostgreSQL too: set TLSCARBON_TEST_POSTGRES"
        );
        eprintln!("!!! SKIPPED on PostgreSQL: TLSCARBON_TEST_POSTGRES is not set !!!");
        return false;
    }
    ON_POSTGRES.with(|c| c.set(true));
    true
}

/// `--database-url URL` when the environment in `dir` uses PostgreSQL.
pub fn db_args(dir: &Path) -> Vec<String> {
    match std::fs::read_to_string(dir.join(PG_URL_FILE)) {
        Ok(url) => vec!["--database-url".into(), url],
        Err(_) => Vec::new(),
    }
}

/// A new empty database on the test PostgreSQL server for the environment in `dir`, when this
/// test runs on PostgreSQL; its URL.
pub fn fresh_postgres(dir: &Path) -> Option<String> {
    if !ON_POSTGRES.with(|c| c.get()) {
        return None;
    }
    let admin = std::env::var("TLSCARBON_TEST_POSTGRES").ok()?;
    let name = format!("t_{}", uuid::Uuid::new_v4().simple());
    let out = Command::new("psql")
        .args([admin.as_str(), "-qc", &format!("CREATE DATABASE {name}")])
        .output()
        .expect("psql (PostgreSQL's client) runs");
    assert!(
        out.status.success(),
        "creating a test database: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let (base, _) = admin
        .rsplit_once('/')
        .expect("a database URL ends in /DBNAME");
    let url = format!("{base}/{name}");
    std::fs::write(dir.join(PG_URL_FILE), &url).unwrap();
    Some(url)
}

pub fn token(dir: &Path, role: &str) -> String {
    let out = Command::new(BIN)
        .args(["token", "create", "--role", role, "--data-dir"])
        .arg(dir)
        .args(db_args(dir))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout)
        .unwrap()
        .split_whitespace()
        .last()
        .unwrap()
        .to_string()
}

pub struct Server {
    pub child: Child,
    pub base: String,
}

impl Server {
    pub fn start(dir: &Path, extra: &[&str]) -> Server {
        Server::start_with(dir, extra, &[])
    }

    /// With extra environment (failpoints).
    pub fn start_with(dir: &Path, extra: &[&str], envs: &[(&str, &str)]) -> Server {
        let mut child = Command::new(BIN)
            .args([
                "serve",
                "--bind",
                "127.0.0.1:0",
                "--threads",
                "2",
                "--data-dir",
            ])
            .arg(dir)
            .args(db_args(dir))
            .args(extra)
            .env("RUST_LOG", "warn")
            .envs(envs.iter().copied())
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let base = line
            .trim()
            .strip_prefix("listening on ")
            .expect("address line")
            .to_string();
        Server { child, base }
    }

    pub fn url(&self, p: &str) -> String {
        format!("{}{p}", self.base)
    }
}

impl Server {
    /// SIGKILL, as a crash or the OOM killer would.
    pub fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub struct Env {
    pub dir: tempfile::TempDir,
    pub admin: String,
    pub reader: String,
    pub http: reqwest::Client,
}

pub fn env() -> Env {
    let dir = tempfile::tempdir().unwrap();
    fresh_postgres(dir.path());
    let admin = token(dir.path(), "admin");
    let reader = token(dir.path(), "read");
    tlscarbon::client::init_tls();
    Env {
        dir,
        admin,
        reader,
        http: reqwest::Client::new(),
    }
}

pub fn las_of(spec: &SceneSpec, path: &Path) -> PathBuf {
    let scene = generate(spec);
    tlscarbon::io::lasio::write(path, &Cloud::from_world(&scene.points, 0)).unwrap();
    path.to_path_buf()
}

pub fn small_spec(seed: u64) -> SceneSpec {
    SceneSpec {
        seed,
        size: 10.0,
        trees: 3,
        crown_points: 3000,
        shrubs: 2,
        ..Default::default()
    }
}

pub async fn create_plot(e: &Env, s: &Server, name: &str) -> String {
    create_plot_with(e, s, &json!({"name": name, "crs": "local", "sensor": "TLS", "geometry": {"center": [5.0, 5.0], "radius_m": 5.0}, "forest_type": "temperate_conifer", "default_species": "Pinus sylvestris"})).await
}

/// Creates a plot from this JSON and returns its id.
pub async fn create_plot_with(e: &Env, s: &Server, plot: &Value) -> String {
    let r = e
        .http
        .post(s.url("/v1/plots"))
        .bearer_auth(&e.admin)
        .json(plot)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::CREATED);
    r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

pub async fn upload(e: &Env, s: &Server, plot: &str, bytes: Vec<u8>) -> (StatusCode, Value) {
    let r = e
        .http
        .post(s.url(&format!("/v1/plots/{plot}/scans")))
        .bearer_auth(&e.admin)
        .body(bytes)
        .send()
        .await
        .unwrap();
    let st = r.status();
    (st, r.json().await.unwrap_or(Value::Null))
}

pub async fn submit(e: &Env, s: &Server, plot: &str) -> String {
    let r = e
        .http
        .post(s.url(&format!("/v1/plots/{plot}/jobs")))
        .bearer_auth(&e.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::ACCEPTED);
    r.json::<Value>().await.unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string()
}

/// GETs `path` with the reader's token and reads the JSON body.
pub async fn get_json(e: &Env, s: &Server, path: &str) -> Value {
    e.http
        .get(s.url(path))
        .bearer_auth(&e.reader)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap()
}

pub async fn job(e: &Env, s: &Server, id: &str) -> Value {
    get_json(e, s, &format!("/v1/jobs/{id}")).await
}

/// Waits until the job has ended, succeeded or failed.
pub async fn wait_done(e: &Env, s: &Server, id: &str, limit: Duration) -> Value {
    wait_state(e, s, id, &["succeeded", "failed"], limit).await
}

pub async fn wait_state(e: &Env, s: &Server, id: &str, want: &[&str], limit: Duration) -> Value {
    let t = Instant::now();
    loop {
        let j = job(e, s, id).await;
        if want.contains(&j["state"].as_str().unwrap_or("")) {
            return j;
        }
        assert!(t.elapsed() < limit, "job {id} stuck at {j}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

pub fn files_in(dir: &Path) -> usize {
    std::fs::read_dir(dir).map(|d| d.count()).unwrap_or(0)
}

/// GETs `url` as admin and checks the 200 body against the schema the checked-in OpenAPI
/// document gives for `route` (its path template): the served payload is the documented one.
pub async fn conforms(e: &Env, s: &Server, route: &str, url: &str) -> Value {
    let r = e
        .http
        .get(s.url(url))
        .bearer_auth(&e.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK, "{url}");
    let body: Value = r.json().await.unwrap();
    let doc = concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json");
    let mut doc: Value = serde_json::from_str(&std::fs::read_to_string(doc).unwrap()).unwrap();
    let pointer = format!(
        "/paths/{}/get/responses/200/content/application~1json/schema",
        route.replace('~', "~0").replace('/', "~1")
    );
    assert!(
        doc.pointer(&pointer).is_some(),
        "{route}: no JSON schema documented"
    );
    // The document is the root schema; `$ref` picks the response's schema, whose own `$ref`s
    // resolve against `#/components` there.
    doc["$ref"] = Value::String(format!(
        "#{}",
        pointer.replace('{', "%7B").replace('}', "%7D")
    ));
    let validator = jsonschema::validator_for(&doc).unwrap();
    let errors: Vec<String> = validator
        .iter_errors(&body)
        .map(|err| format!("{} at {}", err, err.instance_path()))
        .collect();
    assert!(
        errors.is_empty(),
        "{url} does not match its schema: {errors:#?}"
    );
    body
}
