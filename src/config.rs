//! Service settings: flags, then environment, then a TOML file, then defaults.
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::error::{Error, Result};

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
    /// Database URL [default: sqlite://DATA_DIR/tlscarbon.db].
    #[arg(long, env = "TLSCARBON_DATABASE_URL")]
    pub database_url: Option<String>,
    /// Largest accepted scan upload in MiB [default: 51200].
    #[arg(long, env = "TLSCARBON_MAX_UPLOAD_MB")]
    pub max_upload_mb: Option<u64>,
    /// Jobs processed at once (each holds a whole plot in memory) [default: 1].
    #[arg(long, env = "TLSCARBON_WORKERS")]
    pub workers: Option<usize>,
    /// Threads of the pipeline pool [default: all cores].
    #[arg(long, env = "TLSCARBON_THREADS")]
    pub threads: Option<usize>,
    /// Wood density table (GWDD-style CSV) [default: DATA_DIR/wood_density.csv if present].
    #[arg(long, env = "TLSCARBON_WOOD_DENSITY")]
    pub wood_density: Option<PathBuf>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    bind: Option<String>,
    data_dir: Option<PathBuf>,
    database_url: Option<String>,
    max_upload_mb: Option<u64>,
    workers: Option<usize>,
    threads: Option<usize>,
    wood_density: Option<PathBuf>,
}

#[derive(Clone, Debug)]
pub struct Config {
    pub bind: String,
    pub data_dir: PathBuf,
    pub database_url: String,
    pub max_upload_bytes: u64,
    pub workers: usize,
    pub threads: usize,
    pub wood_density: Option<PathBuf>,
}

impl Config {
    pub fn resolve(a: &ServeArgs) -> Result<Config> {
        let f: FileConfig = match &a.config {
            Some(p) => {
                let text = std::fs::read_to_string(p)?;
                toml::from_str(&text).map_err(|e| Error::invalid(format!("{}: {e}", p.display())))?
            }
            None => FileConfig::default(),
        };
        let data_dir = a.data_dir.clone().or(f.data_dir).unwrap_or_else(|| PathBuf::from("data"));
        let database_url = a.database_url.clone().or(f.database_url).unwrap_or_else(|| default_db(&data_dir));
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        Ok(Config {
            bind: a.bind.clone().or(f.bind).unwrap_or_else(|| "127.0.0.1:8080".into()),
            database_url,
            max_upload_bytes: a.max_upload_mb.or(f.max_upload_mb).unwrap_or(51_200) * 1024 * 1024,
            workers: a.workers.or(f.workers).unwrap_or(1).max(1),
            threads: a.threads.or(f.threads).unwrap_or(cores).max(1),
            wood_density: a.wood_density.clone().or(f.wood_density),
            data_dir,
        })
    }

    pub fn uploads_dir(&self) -> PathBuf {
        self.data_dir.join("uploads")
    }

    pub fn scans_dir(&self) -> PathBuf {
        self.data_dir.join("scans")
    }
}

pub fn default_db(data_dir: &Path) -> String {
    format!("sqlite://{}", data_dir.join("tlscarbon.db").display())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_beat_file_beat_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("c.toml");
        std::fs::write(&file, "bind = \"0.0.0.0:9000\"\nworkers = 3\nmax_upload_mb = 10\n").unwrap();
        let a = ServeArgs { config: Some(file), workers: Some(2), data_dir: Some("/srv/x".into()), ..Default::default() };
        let c = Config::resolve(&a).unwrap();
        assert_eq!(c.bind, "0.0.0.0:9000");
        assert_eq!(c.workers, 2);
        assert_eq!(c.max_upload_bytes, 10 * 1024 * 1024);
        assert_eq!(c.database_url, "sqlite:///srv/x/tlscarbon.db");
        let bad = dir.path().join("bad.toml");
        std::fs::write(&bad, "bindd = 1\n").unwrap();
        let e = Config::resolve(&ServeArgs { config: Some(bad), ..Default::default() }).unwrap_err().to_string();
        assert!(e.contains("bindd"), "{e}");
    }
}
