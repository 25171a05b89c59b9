//! Durable job queue: rows in SQLite, a dispatcher that claims them, and one worker process
//! per running job, so that a job which aborts (a failed allocation, a stack overflow, a bug
//! in a decoder) fails that job with its reason and the service goes on.
mod worker;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};
use tokio::sync::{Notify, Semaphore};
use tracing::Instrument;

pub use worker::{Budget, Load, child_main};

use crate::app::RunPlan;
use crate::error::{Error, Result};
use crate::io::report::Figures;
use crate::pipeline::{CurveRow, Output, PlotSummary, TreeQsm, TreeRow};
use crate::store::{JobRow, JobState, Store};

/// What a run stores: an [`Output`] without its rasters and point clouds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunResult {
    pub trees: Vec<TreeRow>,
    pub qsm: Vec<TreeQsm>,
    pub curves: Vec<CurveRow>,
    pub summary: PlotSummary,
    /// What the run's report draws beyond these tables.
    pub figures: Figures,
}

impl From<Output> for RunResult {
    fn from(o: Output) -> RunResult {
        RunResult {
            figures: Figures::of(&o),
            trees: o.trees,
            qsm: o.qsm,
            curves: o.curves,
            summary: o.summary,
        }
    }
}

/// Station names and priors given with the uploads (`?station=`, `&x=&y=&yaw_deg=`), by scan
/// index (upload order); a prior in the plot's own JSON for that scan wins.
fn stations_from_uploads(meta: &mut crate::plot::PlotMeta, scans: &[crate::store::ScanRow]) {
    let reg = &mut meta.registration;
    for (k, s) in scans.iter().enumerate() {
        let Some(station) = s.info_json.get("station") else {
            continue;
        };
        if let Some(name) = station.get("name").and_then(|v| v.as_str()) {
            if reg.names.len() < scans.len() {
                reg.names.resize(scans.len(), String::new());
            }
            reg.names[k] = name.to_string();
        }
        let given = reg.stations.iter().any(|p| p.scan as usize == k);
        let prior = station
            .get("prior")
            .filter(|p| !p.is_null() && !given)
            .and_then(|p| {
                serde_json::from_value::<crate::pipeline::register::StationPrior>(p.clone()).ok()
            });
        if let Some(mut p) = prior {
            p.scan = k as u16;
            reg.stations.push(p);
        }
    }
}

/// Counters for `/metrics` that the database does not hold.
#[derive(Default)]
pub struct Counters {
    pub points: AtomicU64,
    pub busy_micros: AtomicU64,
}

/// How the job runner is set up.
#[derive(Clone, Debug)]
pub struct JobSettings {
    /// Jobs run at once.
    pub concurrent: usize,
    /// Threads of each worker process.
    pub threads: usize,
    /// Memory a job may use.
    pub budget: Budget,
    /// Where job working directories live.
    pub jobs_dir: PathBuf,
    /// The server's wood density table, if any (each worker loads it).
    pub wood_density: Option<PathBuf>,
    /// How long a finished job's results are retried when the database refuses them.
    pub result_retry: Duration,
}

/// Why a job ended without results.
#[derive(Debug)]
struct Failure {
    state: JobState,
    reason: String,
}

impl Failure {
    fn failed(reason: impl Into<String>) -> Failure {
        Failure {
            state: JobState::Failed,
            reason: reason.into(),
        }
    }
}

impl From<Error> for Failure {
    fn from(e: Error) -> Failure {
        match e {
            Error::Cancelled => Failure {
                state: JobState::Cancelled,
                reason: "cancelled by request".into(),
            },
            e => Failure::failed(e.to_string()),
        }
    }
}

/// The queue's front: claims jobs, runs each in a worker process, stores what comes back.
#[derive(Clone)]
pub struct Jobs {
    store: Store,
    settings: Arc<JobSettings>,
    notify: Arc<Notify>,
    slots: Arc<Semaphore>,
    running: Arc<Mutex<HashMap<String, Arc<Notify>>>>,
    pub counters: Arc<Counters>,
}

/// A running job's worker that stops writing progress for this long has vanished.
const LEASE: Duration = Duration::from_secs(600);

impl Jobs {
    /// Re-queues jobs a previous process left running, clears what it left on disk and starts
    /// the dispatcher and the watchdog.
    pub async fn start(store: Store, settings: JobSettings) -> Result<Jobs> {
        let requeued = store.requeue_orphans().await?;
        if requeued > 0 {
            tracing::warn!(
                requeued,
                "re-queued jobs interrupted by a previous shutdown"
            );
        }
        // No job runs yet, so every working directory is a leftover.
        if settings.jobs_dir.is_dir() {
            std::fs::remove_dir_all(&settings.jobs_dir)?;
        }
        std::fs::create_dir_all(&settings.jobs_dir)?;
        let jobs = Jobs {
            store,
            slots: Arc::new(Semaphore::new(settings.concurrent.max(1))),
            settings: Arc::new(settings),
            notify: Arc::new(Notify::new()),
            running: Arc::default(),
            counters: Arc::default(),
        };
        tokio::spawn(jobs.clone().dispatch());
        tokio::spawn(jobs.clone().watchdog());
        Ok(jobs)
    }

    pub(crate) fn wake(&self) {
        self.notify.notify_one();
    }

    /// Stops a running job now (its worker is killed).
    pub fn cancel(&self, id: &str) {
        if let Some(n) = self.running.lock().ok().and_then(|m| m.get(id).cloned()) {
            n.notify_one();
        }
    }

    fn alive(&self) -> Vec<String> {
        self.running
            .lock()
            .map(|m| m.keys().cloned().collect())
            .unwrap_or_default()
    }

    async fn dispatch(self) {
        loop {
            let Ok(permit) = self.slots.clone().acquire_owned().await else {
                return;
            };
            match self.store.claim_next().await {
                Ok(Some(job)) => {
                    let me = self.clone();
                    let span = tracing::info_span!("job", id = %job.id, plot = %job.plot_id);
                    tokio::spawn(
                        async move {
                            me.run(job).await;
                            drop(permit);
                        }
                        .instrument(span),
                    );
                }
                Ok(None) => {
                    drop(permit);
                    let _ =
                        tokio::time::timeout(Duration::from_secs(1), self.notify.notified()).await;
                }
                Err(e) => {
                    drop(permit);
                    tracing::error!(error = %e, "claiming a job failed");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
            }
        }
    }

    /// Jobs left `running` by a worker that no longer beats go back to the queue.
    async fn watchdog(self) {
        let mut tick = tokio::time::interval(Duration::from_secs(60));
        loop {
            tick.tick().await;
            match self
                .store
                .reclaim_stale(LEASE.as_secs(), &self.alive())
                .await
            {
                Ok(0) => {}
                Ok(n) => {
                    tracing::warn!(reclaimed = n, "jobs whose worker vanished were re-queued");
                    self.wake();
                }
                Err(e) => tracing::warn!(error = %e, "watchdog query failed"),
            }
        }
    }

    async fn run(&self, job: JobRow) {
        tracing::info!(attempt = job.attempts, "job started");
        let stop = Arc::new(Notify::new());
        if let Ok(mut m) = self.running.lock() {
            m.insert(job.id.clone(), stop.clone());
        }
        let started = Instant::now();
        let outcome = self.run_inner(&job, stop).await;
        match outcome {
            Ok(result) => {
                self.counters
                    .points
                    .fetch_add(result.summary.input_points as u64, Ordering::Relaxed);
                self.counters
                    .busy_micros
                    .fetch_add(started.elapsed().as_micros() as u64, Ordering::Relaxed);
                self.store_result(&job, &result).await;
            }
            Err(f) => {
                tracing::warn!(state = f.state.as_str(), error = %f.reason, "job ended");
                self.end(&job.id, f).await;
            }
        }
        if let Ok(mut m) = self.running.lock() {
            m.remove(&job.id);
        }
        let _ = std::fs::remove_dir_all(self.settings.jobs_dir.join(&job.id));
    }

    async fn run_inner(
        &self,
        job: &JobRow,
        stop: Arc<Notify>,
    ) -> std::result::Result<RunResult, Failure> {
        let plot = self
            .store
            .plot(&job.plot_id)
            .await?
            .ok_or_else(|| Error::NotFound(format!("plot {}", job.plot_id)))?;
        let mut meta = plot.meta()?;
        let overrides: Option<serde_json::Value> = job
            .overrides_json
            .as_deref()
            .map(serde_json::from_str)
            .transpose()
            .map_err(Error::from)?;
        let scans = self.store.scans(&job.plot_id).await?;
        if scans.is_empty() {
            return Err(Failure::failed("the plot has no scans"));
        }
        stations_from_uploads(&mut meta, &scans);
        let plan = RunPlan::resolve(&meta, overrides.as_ref(), None)?;
        if job.cancel_requested == 1 {
            return Err(Error::Cancelled.into());
        }
        let points: u64 = scans.iter().map(|s| s.point_count.max(0) as u64).sum();
        let budget = &self.settings.budget;
        let load = worker::Load::of(&plan.params);
        budget.check(points, load)?;
        let dir = self.settings.jobs_dir.join(&job.id);
        let wood_csv = self.store.wood_density(&job.plot_id).await?;
        let request = worker::Request {
            scans: scans.iter().map(|s| PathBuf::from(&s.path)).collect(),
            meta,
            overrides,
            wood_density: self.settings.wood_density.clone(),
            threads: self.settings.threads,
            max_points: budget.max_points(load),
            memory_limit: budget.backstop(),
        };
        let store = self.store.clone();
        let id = job.id.clone();
        let beat = move |stage: String, f: f64| {
            let (store, id) = (store.clone(), id.clone());
            async move {
                if let Err(e) = store.set_progress(&id, &stage, f).await {
                    tracing::warn!(error = %e, "progress update failed");
                }
            }
        };
        worker::run(&dir, &request, wood_csv.as_deref(), beat, stop).await
    }

    /// Stores results; when the database refuses them (a full disk), retries with backoff
    /// for `result_retry`, then records the failure as soon as the database takes writes.
    async fn store_result(&self, job: &JobRow, r: &RunResult) {
        crate::fault::point_async("jobs.before_store").await;
        let deadline = Instant::now() + self.settings.result_retry;
        let mut delay = Duration::from_millis(500);
        let last = loop {
            match self.store.finish_job(job, r).await {
                Ok(()) => return tracing::info!(trees = r.trees.len(), "job succeeded"),
                Err(e @ Error::Internal(_)) => break e,
                Err(e) if Instant::now() >= deadline => break e,
                Err(e) => {
                    tracing::warn!(error = %e, retry_in = ?delay, "storing the results failed; retrying");
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(Duration::from_secs(15));
                }
            }
        };
        self.end(
            &job.id,
            Failure::failed(format!("the results could not be stored: {last}")),
        )
        .await;
    }

    /// Records the job's end, retrying until the database takes the write: a job never stays
    /// `running` once its worker is gone.
    async fn end(&self, id: &str, f: Failure) {
        let mut delay = Duration::from_millis(500);
        while let Err(e) = self.store.fail_job(id, f.state, &f.reason).await {
            tracing::error!(error = %e, retry_in = ?delay, "recording the job's end failed; retrying");
            tokio::time::sleep(delay).await;
            delay = (delay * 2).min(Duration::from_secs(15));
        }
    }
}

/// Removes leftovers older than `age` from `dir`: temp files of cut uploads, and data files of
/// resumable uploads that no longer have a record (`keep` lists the live ones).
pub(crate) fn sweep_dir(dir: &Path, age: Duration, keep: &[String]) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    let mut removed = 0;
    for e in entries.flatten() {
        let path = e.path();
        if keep.iter().any(|k| Path::new(k) == path) {
            continue;
        }
        let old = e
            .metadata()
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.elapsed().ok())
            .is_some_and(|a| a >= age);
        if old && path.is_file() && std::fs::remove_file(&path).is_ok() {
            removed += 1;
        }
    }
    removed
}
