//! Service settings: flags, then environment, then a TOML file, then defaults.
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::Deserialize;

use crate::error::{Error, Result};
use crate::jobs::Budget;

#[derive(Clone, Debug, Default, clap::Args)]
pub struct ServeArgs {
    /// TOML file with any of the settings below (snake_case keys).
    #[arg(long, env = "TLSCARBON_CONFIG")]
    pub config: Option<PathBuf>,
    /// Listen address [default: 127.0.0.1:8080].
    #[arg(long, env = "TLSCARBON_BIND")]
    pub bind: Option<String>,
    /// Scans, uploads and the default database live here [default: ./data].
    #[arg(long, env = "TLSCARBON_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// Database URL: `sqlite://…`, or `postgres://user@host/db` for a store shared by many API
    /// nodes and workers [default: sqlite://DATA_DIR/tlscarbon.db].
    #[arg(long, env = "TLSCARBON_DATABASE_URL")]
    pub database_url: Option<String>,
    /// Where scans are kept: `s3://bucket/prefix` (any S3-compatible server; credentials and
    /// endpoint from the `AWS_*` variables), shared by API nodes and workers on any machine, or
    /// a directory [default: DATA_DIR/scans].
    #[arg(long, env = "TLSCARBON_STORE")]
    pub store: Option<String>,
    /// Largest accepted scan upload in MiB [default: 51200].
    #[arg(long, env = "TLSCARBON_MAX_UPLOAD_MB")]
    pub max_upload_mb: Option<u64>,
    /// Jobs processed at once (each holds a whole plot in memory) [default: 1].
    #[arg(long, env = "TLSCARBON_WORKERS")]
    pub workers: Option<usize>,
    /// `serve` answers the API only and runs no jobs; `tlscarbon worker` processes, on this
    /// machine or others sharing the database and the data directory, run them.
    #[arg(long, env = "TLSCARBON_NO_WORKERS")]
    pub no_workers: bool,
    /// Seconds a running job's worker may go without a heartbeat before another worker takes
    /// the job over (a worker on the same host that died is seen at once) [default: 600].
    #[arg(long, env = "TLSCARBON_LEASE_S")]
    pub lease_s: Option<u64>,
    /// Threads of the pipeline pool [default: all cores].
    #[arg(long, env = "TLSCARBON_THREADS")]
    pub threads: Option<usize>,
    /// Wood density table (GWDD-style CSV) [default: DATA_DIR/wood_density.csv if present, else
    /// the built-in GWDD 2009 table].
    #[arg(long, env = "TLSCARBON_WOOD_DENSITY")]
    pub wood_density: Option<PathBuf>,
    /// Memory one job may use in MiB; a plot needing more fails before it is read
    /// [default: 80 % of the machine's memory / workers].
    #[arg(long, env = "TLSCARBON_JOB_MEMORY_MB")]
    pub job_memory_mb: Option<u64>,
    /// Open connections at once; more get 503 [default: 512].
    #[arg(long, env = "TLSCARBON_MAX_CONNECTIONS")]
    pub max_connections: Option<usize>,
    /// Seconds a client has to send its request headers [default: 30].
    #[arg(long, env = "TLSCARBON_HEADER_TIMEOUT_S")]
    pub header_timeout_s: Option<u64>,
    /// Seconds a request body may stall between two chunks [default: 120].
    #[arg(long, env = "TLSCARBON_BODY_TIMEOUT_S")]
    pub body_timeout_s: Option<u64>,
    /// Requests per second per token, on average; 0 disables the limit [default: 50].
    #[arg(long, env = "TLSCARBON_RATE_LIMIT")]
    pub rate_limit: Option<f64>,
    /// Requests a token may burst above the rate [default: 200].
    #[arg(long, env = "TLSCARBON_RATE_BURST")]
    pub rate_burst: Option<f64>,
    /// Hours an unfinished resumable upload is kept [default: 24].
    #[arg(long, env = "TLSCARBON_UPLOAD_EXPIRY_HOURS")]
    pub upload_expiry_hours: Option<u64>,
    /// Seconds a finished job's results are retried when the disk is full [default: 600].
    #[arg(long, env = "TLSCARBON_RESULT_RETRY_S")]
    pub result_retry_s: Option<u64>,
    /// Origin of a web portal allowed to call the API from a browser (CORS), e.g.
    /// `https://portal.example.org`; repeat the flag or separate by commas [default: none, CORS
    /// off].
    #[arg(
        long = "cors-origin",
        env = "TLSCARBON_CORS_ORIGIN",
        value_delimiter = ','
    )]
    pub cors_origins: Vec<String>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    bind: Option<String>,
    data_dir: Option<PathBuf>,
    database_url: Option<String>,
    store: Option<String>,
    max_upload_mb: Option<u64>,
    workers: Option<usize>,
    no_workers: Option<bool>,
    lease_s: Option<u64>,
    threads: Option<usize>,
    wood_density: Option<PathBuf>,
    job_memory_mb: Option<u64>,
    max_connections: Option<usize>,
    header_timeout_s: Option<u64>,
    body_timeout_s: Option<u64>,
    rate_limit: Option<f64>,
    rate_burst: Option<f64>,
    upload_expiry_hours: Option<u64>,
    result_retry_s: Option<u64>,
    cors_origins: Option<Vec<String>>,
}

/// The resolved service settings.
#[derive(Clone, Debug)]
pub struct Config {
    pub bind: String,
    pub data_dir: PathBuf,
    pub database_url: String,
    /// The scan store as given (`s3://…` or a directory); none: `DATA_DIR/scans`.
    pub store: Option<String>,
    pub max_upload_bytes: u64,
    pub workers: usize,
    /// Run no jobs in this process (an API-only node).
    pub no_workers: bool,
    /// How long a silent worker keeps its job.
    pub lease: Duration,
    pub threads: usize,
    pub wood_density: Option<PathBuf>,
    pub job_memory: Budget,
    pub max_connections: usize,
    pub header_timeout: Duration,
    pub body_timeout: Duration,
    pub rate_limit: f64,
    pub rate_burst: f64,
    pub upload_expiry: Duration,
    pub result_retry: Duration,
    /// Browser origins allowed by CORS (empty: CORS off).
    pub cors_origins: Vec<String>,
}

impl Config {
    pub fn resolve(a: &ServeArgs) -> Result<Config> {
        let f: FileConfig = match &a.config {
            Some(p) => {
                let text = std::fs::read_to_string(p)?;
                toml::from_str(&text)
                    .map_err(|e| Error::invalid(format!("{}: {e}", p.display())))?
            }
            None => FileConfig::default(),
        };
        let data_dir = a
            .data_dir
            .clone()
            .or(f.data_dir)
            .unwrap_or_else(|| PathBuf::from("data"));
        let database_url = a
            .database_url
            .clone()
            .or(f.database_url)
            .unwrap_or_else(|| default_db(&data_dir));
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        let workers = a.workers.or(f.workers).unwrap_or(1).max(1);
        let secs = |v: Option<u64>, d: u64| Duration::from_secs(v.unwrap_or(d).max(1));
        Ok(Config {
            bind: a
                .bind
                .clone()
                .or(f.bind)
                .unwrap_or_else(|| "127.0.0.1:8080".into()),
            database_url,
            store: a.store.clone().or(f.store),
            max_upload_bytes: a
                .max_upload_mb
                .or(f.max_upload_mb)
                .unwrap_or(51_200)
                .saturating_mul(1024 * 1024),
            workers,
            no_workers: a.no_workers || f.no_workers.unwrap_or(false),
            lease: secs(a.lease_s.or(f.lease_s), 600),
            threads: a.threads.or(f.threads).unwrap_or(cores).max(1),
            wood_density: a.wood_density.clone().or(f.wood_density),
            job_memory: a
                .job_memory_mb
                .or(f.job_memory_mb)
                .map_or_else(|| Budget::from_machine(workers), Budget::from_mb),
            max_connections: a
                .max_connections
                .or(f.max_connections)
                .unwrap_or(512)
                .max(1),
            header_timeout: secs(a.header_timeout_s.or(f.header_timeout_s), 30),
            body_timeout: secs(a.body_timeout_s.or(f.body_timeout_s), 120),
            rate_limit: a.rate_limit.or(f.rate_limit).unwrap_or(50.0).max(0.0),
            rate_burst: a.rate_burst.or(f.rate_burst).unwrap_or(200.0).max(1.0),
            upload_expiry: secs(
                a.upload_expiry_hours
                    .or(f.upload_expiry_hours)
                    .map(|h| h.saturating_mul(3600)),
                24 * 3600,
            ),
            result_retry: secs(a.result_retry_s.or(f.result_retry_s), 600),
            cors_origins: cors_origins(&a.cors_origins, f.cors_origins)?,
            data_dir,
        })
    }

    pub(crate) fn uploads_dir(&self) -> PathBuf {
        self.data_dir.join("uploads")
    }

    pub(crate) fn scans_dir(&self) -> PathBuf {
        self.data_dir.join("scans")
    }

    /// Working directories of running jobs.
    pub(crate) fn jobs_dir(&self) -> PathBuf {
        self.data_dir.join("jobs")
    }
}

/// The wood density table to use: the explicit path (flag or `TLSCARBON_WOOD_DENSITY`), else
/// `DATA_DIR/wood_density.csv` when it exists, else none (the jobs take the built-in GWDD table).
pub(crate) fn wood_density_path(explicit: Option<&Path>, data_dir: &Path) -> Option<PathBuf> {
    explicit
        .map(Path::to_path_buf)
        .or_else(|| Some(data_dir.join("wood_density.csv")).filter(|p| p.is_file()))
}

pub fn default_db(data_dir: &Path) -> String {
    format!("sqlite://{}", data_dir.join("tlscarbon.db").display())
}

/// The CORS origins, flags before the file: each a scheme and host (and port), nothing more —
/// a browser sends exactly that, so a path or a `*` would never match or would open the API to
/// every site.
fn cors_origins(flags: &[String], file: Option<Vec<String>>) -> Result<Vec<String>> {
    let list = if flags.is_empty() {
        file.unwrap_or_default()
    } else {
        flags.to_vec()
    };
    let mut out = Vec::new();
    for o in list.iter().map(|o| o.trim().trim_end_matches('/')) {
        let rest = o
            .strip_prefix("https://")
            .or_else(|| o.strip_prefix("http://"));
        match rest {
            Some(host) if !host.is_empty() && !host.contains(['/', '*', ' ']) => {
                out.push(o.to_string())
            }
            _ => {
                return Err(Error::invalid(format!(
                    "cors origin {o:?}: give scheme and host, e.g. https://portal.example.org"
                )));
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    #[test]
    fn cors_origins_are_scheme_and_host_only() {
        let ok = cors_origins(&["https://a.example.org/".into()], None).unwrap();
        assert_eq!(ok, ["https://a.example.org"]);
        let file = cors_origins(&[], Some(vec!["http://localhost:3000".into()])).unwrap();
        assert_eq!(file, ["http://localhost:3000"]);
        for bad in [
            "*",
            "a.example.org",
            "https://a.example.org/portal",
            "https://",
        ] {
            let e = cors_origins(&[bad.into()], None).unwrap_err().to_string();
            assert!(e.contains("scheme and host"), "{bad}: {e}");
        }
    }

    use super::*;

    #[test]
    fn flags_beat_file_beat_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        std::fs::write(
            &file,
            "bind = \"0.0.0.0:9000\"\nworkers = 3\nmax_upload_mb = 10\n",
        )
        .unwrap();
        let a = ServeArgs {
            config: Some(file),
            workers: Some(2),
            data_dir: Some("/srv/x".into()),
            ..Default::default()
        };
        let c = Config::resolve(&a).unwrap();
        assert_eq!(c.bind, "0.0.0.0:9000");
        assert_eq!(c.workers, 2);
        assert_eq!(c.max_upload_bytes, 10 * 1024 * 1024);
        assert_eq!(c.database_url, "sqlite:///srv/x/tlscarbon.db");
        let bad = dir.path().join("bad.toml");
        std::fs::write(&bad, "bindd = 1\n").unwrap();
        let e = Config::resolve(&ServeArgs {
            config: Some(bad),
            ..Default::default()
        })
        .unwrap_err()
        .to_string();
        assert!(e.contains("bindd"), "{e}");
    }
}
