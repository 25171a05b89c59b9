//! The service as one running thing: database, job runner, upload housekeeping and the HTTP
//! listener, started and stopped together ([`run`]); or a worker alone, which claims and runs
//! jobs from a database shared with API nodes ([`work`]).
use std::sync::Arc;
use std::time::Duration;

use crate::api::{self, AppState};
use crate::config::Config;
use crate::error::{Error, Result};
use crate::jobs::{JobSettings, Jobs, sweep_dir};
use crate::store::Store;
use crate::store::blobs::Blobs;

/// Leftover files untouched for this long are dead: an upload in progress writes at least
/// every body timeout.
const STALE_FILE: Duration = Duration::from_secs(3600);
/// How often housekeeping runs.
const SWEEP_EVERY: Duration = Duration::from_secs(600);

/// Runs the service until SIGINT or SIGTERM. `ready` receives the bound address.
pub async fn run(cfg: Config, ready: impl FnOnce(std::net::SocketAddr)) -> Result<()> {
    for d in [cfg.uploads_dir(), cfg.scans_dir(), cfg.jobs_dir()] {
        std::fs::create_dir_all(&d)
            .map_err(|e| Error::invalid(format!("creating {}: {e}", d.display())))?;
    }
    let store = Store::open(&cfg.database_url).await?;
    let blobs = Arc::new(Blobs::open(cfg.store.as_deref(), &cfg.data_dir)?);
    // Nothing is uploading yet: every temp file is a leftover of a killed process.
    let removed = housekeeping(&store, &blobs, &cfg, Duration::ZERO).await?;
    if removed > 0 {
        tracing::warn!(removed, "removed files left by an earlier process");
    }
    let concurrent = if cfg.no_workers { 0 } else { cfg.workers };
    let jobs = Jobs::start(store.clone(), job_settings(&cfg, concurrent, &blobs)).await?;
    let listener = tokio::net::TcpListener::bind(&cfg.bind)
        .await
        .map_err(|e| Error::invalid(format!("binding {}: {e}", cfg.bind)))?;
    let addr = listener.local_addr()?;
    tracing::info!(%addr, data_dir = %cfg.data_dir.display(), database = store.backend(), workers = concurrent, threads = cfg.threads, job_memory_mib = cfg.job_memory.bytes >> 20, "tlscarbon serving");
    ready(addr);
    let limits = api::serve::Limits {
        header_timeout: cfg.header_timeout,
        max_connections: cfg.max_connections,
    };
    tokio::spawn(sweeper(store.clone(), blobs.clone(), cfg.clone()));
    let app = api::router(AppState::new(store.clone(), jobs.clone(), blobs, cfg));
    api::serve::serve(listener, app, limits, shutdown()).await?;
    jobs.release().await;
    store.close().await;
    Ok(())
}

/// Runs jobs from the database until SIGINT or SIGTERM, then hands the running ones back to
/// the queue. The scans are read from the data directory the API nodes write (a shared file
/// system when they run on other machines). `ready` is called once jobs are being claimed.
pub async fn work(cfg: Config, ready: impl FnOnce()) -> Result<()> {
    std::fs::create_dir_all(cfg.jobs_dir())
        .map_err(|e| Error::invalid(format!("creating {}: {e}", cfg.jobs_dir().display())))?;
    let store = Store::open(&cfg.database_url).await?;
    let blobs = Arc::new(Blobs::open(cfg.store.as_deref(), &cfg.data_dir)?);
    let jobs = Jobs::start(store.clone(), job_settings(&cfg, cfg.workers, &blobs)).await?;
    tracing::info!(data_dir = %cfg.data_dir.display(), database = store.backend(), workers = cfg.workers, threads = cfg.threads, lease_s = cfg.lease.as_secs(), "tlscarbon worker claiming jobs");
    ready();
    shutdown().await;
    jobs.release().await;
    store.close().await;
    Ok(())
}

fn job_settings(cfg: &Config, concurrent: usize, blobs: &Arc<Blobs>) -> JobSettings {
    let wood = crate::config::wood_density_path(cfg.wood_density.as_deref(), &cfg.data_dir);
    tracing::info!(table = ?wood, "wood density table");
    JobSettings {
        concurrent,
        threads: cfg.threads,
        budget: cfg.job_memory,
        jobs_dir: cfg.jobs_dir(),
        wood_density: wood,
        result_retry: cfg.result_retry,
        lease: cfg.lease,
        blobs: blobs.clone(),
    }
}

/// Expired resumable uploads, stale temp files, data files of uploads with no record.
async fn housekeeping(store: &Store, blobs: &Blobs, cfg: &Config, age: Duration) -> Result<usize> {
    let expired = api::tus::expire(store, blobs).await?;
    let keep = store.open_upload_paths().await?;
    let dir = cfg.uploads_dir();
    let swept = tokio::task::spawn_blocking(move || sweep_dir(&dir, age, &keep))
        .await
        .map_err(|e| Error::internal(e.to_string()))?;
    Ok(expired + swept)
}

async fn sweeper(store: Store, blobs: Arc<Blobs>, cfg: Config) {
    let mut tick = tokio::time::interval(SWEEP_EVERY);
    tick.tick().await;
    loop {
        tick.tick().await;
        match housekeeping(&store, &blobs, &cfg, STALE_FILE).await {
            Ok(0) => {}
            Ok(n) => tracing::info!(removed = n, "housekeeping removed stale uploads"),
            Err(e) => tracing::warn!(error = %e, "housekeeping failed"),
        }
    }
}

async fn shutdown() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
    tracing::info!("shutting down; running jobs go back to the queue");
}
