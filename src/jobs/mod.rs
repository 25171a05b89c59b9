//! Durable job queue: rows in the database, a dispatcher that claims them, and one worker
//! process per running job, so that a job which aborts (a failed allocation, a stack overflow,
//! a bug in a decoder) fails that job with its reason and the service goes on.
//!
//! Any number of processes (`serve`, `tlscarbon worker`, on one machine or many) may claim from
//! one database. Each claim names its process (`node-pid`) and counts as an attempt; everything
//! a worker writes afterwards (progress, results, failure) is for that claim only (attempt and
//! worker), so a job taken over from a worker presumed dead is never finished twice. A job whose
//! worker died is taken over at once by a process of the same node (host and pid namespace: the
//! pid is gone), and by any other process once its heartbeat is older than the lease.
mod budget;
mod process;
mod tiles;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{Notify, Semaphore};
use tracing::Instrument;

pub use budget::{Budget, Load, rss};
pub use process::child_main;

use crate::app::RunPlan;
use crate::error::{CoreError, Error, Result};
use crate::store::{Beat, Claim, JobRow, JobState, RunResult, Store};

/// Station names and priors given with the uploads (`?station=`, `&x=&y=&yaw_deg=`), by scan
/// index (upload order); a prior in the plot's own JSON for that scan wins. A prior that cannot
/// be used fails the job: upload validation (`StationQuery`) only stores valid ones, so it is
/// an internal error (a damaged or hand-edited row), named with its scan.
fn stations_from_uploads(
    meta: &mut crate::plot::PlotMeta,
    scans: &[crate::store::ScanRow],
) -> Result<()> {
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
        let Some(p) = station.get("prior").filter(|p| !p.is_null() && !given) else {
            continue;
        };
        reg.stations.push(upload_prior(k, s, p)?);
    }
    Ok(())
}

/// The scans whose upload named a UAV or airborne sensor (`?sensor=ULS|ALS`) join the plot's
/// `aerial_scans`, by scan index (upload order).
fn aerial_from_uploads(meta: &mut crate::plot::PlotMeta, scans: &[crate::store::ScanRow]) {
    for (k, s) in scans.iter().enumerate() {
        let sensor = s.info_json.get("sensor").and_then(|v| v.as_str());
        let aerial = sensor
            .and_then(crate::plot::Sensor::from_name)
            .is_some_and(|s| s.aerial());
        if let (true, Ok(k)) = (aerial, u16::try_from(k))
            && !meta.aerial_scans.contains(&k)
        {
            meta.aerial_scans.push(k);
        }
    }
    meta.aerial_scans.sort_unstable();
}

/// The station prior stored with scan `k`'s upload, or why it cannot be used.
fn upload_prior(
    k: usize,
    scan: &crate::store::ScanRow,
    prior: &serde_json::Value,
) -> Result<crate::pipeline::register::StationPrior> {
    let bad = |why: String| {
        let file = scan.info_json.get("filename").and_then(|v| v.as_str());
        let file = file.map_or(String::new(), |f| format!(" ({f})"));
        Error::internal(format!(
            "scan {k}{file}, id {}: its upload's station prior {why}",
            scan.id
        ))
    };
    let mut p: crate::pipeline::register::StationPrior =
        serde_json::from_value(prior.clone()).map_err(|e| bad(format!("is unreadable: {e}")))?;
    if !p.is_valid() || p.yaw_tolerance_deg > 180.0 {
        return Err(bad(
            "needs finite x, y, yaw_deg, tolerance_m > 0 and 0 < yaw_tolerance_deg <= 180".into(),
        ));
    }
    p.scan = u16::try_from(k).map_err(|_| {
        bad(format!(
            "is for a scan past the last one a prior can name ({})",
            u16::MAX
        ))
    })?;
    Ok(p)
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
    /// How long a silent worker keeps its job before others take it over.
    pub lease: Duration,
    /// Where the scans are (fetched to a local cache when they are in a bucket).
    pub blobs: Arc<crate::store::blobs::Blobs>,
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
            Error::Core(CoreError::Cancelled) => Failure {
                state: JobState::Cancelled,
                reason: "cancelled by request".into(),
            },
            e => Failure::failed(e.to_string()),
        }
    }
}

impl From<CoreError> for Failure {
    fn from(e: CoreError) -> Failure {
        Error::Core(e).into()
    }
}

/// What a job's worker processes are given.
struct Prepared {
    request: process::Request,
    /// The plot's own wood density table, if any.
    wood_csv: Option<String>,
    /// How many tiles it runs as, when other workers may take them.
    tiles: Option<usize>,
}

/// A run's results as its worker process left them.
fn read_result(path: &Path) -> std::result::Result<RunResult, Failure> {
    let bytes = std::fs::read(path)
        .map_err(|e| Failure::failed(format!("the worker left no result: {e}")))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| Failure::failed(format!("the worker's result is unreadable: {e}")))
}

/// A job running here: its stop signal and this process's claim on it.
type Held = (Arc<Notify>, Claim);

/// The queue's front: claims jobs, runs each in a worker process, stores what comes back.
#[derive(Clone)]
pub struct Jobs {
    store: Store,
    settings: Arc<JobSettings>,
    /// This process in the jobs' `worker` column: `node-pid`.
    me: Arc<str>,
    notify: Arc<Notify>,
    slots: Arc<Semaphore>,
    /// Held while a job is claimed and registered in `running`; `true` once this process
    /// stops claiming, so that `release` sees every job it claimed.
    claiming: Arc<tokio::sync::Mutex<bool>>,
    running: Arc<Mutex<HashMap<String, Held>>>,
    /// Tiles this process runs.
    tiles: Arc<Mutex<Vec<crate::store::TileClaim>>>,
    pub counters: Arc<Counters>,
}

impl Jobs {
    /// Takes over jobs whose worker is gone, clears what dead workers of this host left on
    /// disk and starts the dispatcher, the watchdog and the listener. With `concurrent == 0`
    /// (an API-only node) it runs nothing and only hands out what the API asks of it.
    pub async fn start(store: Store, settings: JobSettings) -> Result<Jobs> {
        let jobs = Jobs {
            store,
            me: worker_id().into(),
            slots: Arc::new(Semaphore::new(settings.concurrent.max(1))),
            claiming: Arc::default(),
            settings: Arc::new(settings),
            notify: Arc::new(Notify::new()),
            running: Arc::default(),
            tiles: Arc::default(),
            counters: Arc::default(),
        };
        if jobs.settings.concurrent == 0 {
            return Ok(jobs);
        }
        let requeued = jobs.reclaim().await?;
        if requeued > 0 {
            tracing::warn!(requeued, "re-queued jobs whose worker had stopped");
        }
        clear_leftovers(&jobs.settings.jobs_dir, &jobs.me)?;
        tokio::spawn(jobs.clone().dispatch());
        tokio::spawn(jobs.clone().watchdog());
        let (store, notify) = (jobs.store.clone(), jobs.notify.clone());
        tokio::spawn(async move { store.watch_jobs(|| notify.notify_one()).await });
        Ok(jobs)
    }

    pub(crate) fn wake(&self) {
        self.notify.notify_one();
    }

    /// Stops a running job now (its worker is killed).
    pub fn cancel(&self, id: &str) {
        if let Some((n, _)) = self.running.lock().ok().and_then(|m| m.get(id).cloned()) {
            n.notify_one();
        }
    }

    /// Gives this process's running jobs back to the queue (a graceful stop: the attempt does
    /// not count), so that other workers go on with them at once.
    pub async fn release(&self) {
        // No claim is in flight after this, and none follows.
        *self.claiming.lock().await = true;
        let held: Vec<Claim> = self
            .running
            .lock()
            .map(|m| m.values().map(|(_, c)| c.clone()).collect())
            .unwrap_or_default();
        self.release_tiles().await;
        for c in held {
            match self.store.release(&c).await {
                Ok(true) => tracing::info!(job = %c.id, "running job handed back to the queue"),
                Ok(false) => {}
                Err(e) => {
                    tracing::warn!(job = %c.id, error = %e, "handing a job back failed; its lease will expire")
                }
            }
        }
    }

    fn alive(&self) -> Vec<String> {
        self.running
            .lock()
            .map(|m| m.keys().cloned().collect())
            .unwrap_or_default()
    }

    /// Re-queues running jobs that no process holds any more: their worker is a dead process
    /// of this host, or its heartbeat is older than the lease.
    async fn reclaim(&self) -> Result<usize> {
        let mine = self.alive();
        let mut n = 0;
        for c in self.store.claims(self.settings.lease.as_secs()).await? {
            if mine.contains(&c.id) || !(c.stale || worker_gone(c.worker.as_deref())) {
                continue;
            }
            if self.store.requeue(&c).await? {
                tracing::warn!(job = %c.id, worker = ?c.worker, stale = c.stale, "took over a job whose worker stopped");
                n += 1;
            }
        }
        Ok(n + self.reclaim_tiles().await?)
    }

    /// How often a running job's worker beats: well inside the lease.
    fn beat_every(&self) -> Duration {
        (self.settings.lease / 4).clamp(Duration::from_secs(1), Duration::from_secs(30))
    }

    async fn dispatch(self) {
        loop {
            let Ok(permit) = self.slots.clone().acquire_owned().await else {
                return;
            };
            let claimed = {
                let stopped = self.claiming.lock().await;
                if *stopped {
                    return;
                }
                self.store
                    .claim_next(&self.me)
                    .await
                    .map(|j| j.map(|job| (self.hold(&job), job)))
            };
            match claimed {
                Ok(Some((stop, job))) => {
                    let me = self.clone();
                    let span = tracing::info_span!("job", id = %job.id, plot = %job.plot_id);
                    tokio::spawn(
                        async move {
                            me.run(job, stop).await;
                            drop(permit);
                        }
                        .instrument(span),
                    );
                }
                Ok(None) => match self.claim_any_tile().await {
                    Ok(Some(t)) => {
                        let me = self.clone();
                        tokio::spawn(async move {
                            me.run_tile(t).await;
                            drop(permit);
                        });
                    }
                    idle => {
                        drop(permit);
                        if let Err(e) = idle {
                            tracing::error!(error = %e, "claiming a tile failed");
                        }
                        let wait = self.notify.notified();
                        let _ = tokio::time::timeout(Duration::from_secs(1), wait).await;
                    }
                },
                Err(e) => {
                    drop(permit);
                    tracing::error!(error = %e, "claiming a job failed");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
            }
        }
    }

    /// Jobs left `running` by a worker that is gone go back to the queue.
    async fn watchdog(self) {
        let every =
            (self.settings.lease / 3).clamp(Duration::from_secs(1), Duration::from_secs(60));
        let mut tick = tokio::time::interval(every);
        loop {
            tick.tick().await;
            match self.reclaim().await {
                Ok(0) => {}
                Ok(n) => {
                    tracing::warn!(reclaimed = n, "jobs whose worker vanished were re-queued");
                    self.wake();
                }
                Err(e) => tracing::warn!(error = %e, "watchdog query failed"),
            }
        }
    }

    /// Registers a job this process just claimed; its stop signal.
    fn hold(&self, job: &JobRow) -> Arc<Notify> {
        let stop = Arc::new(Notify::new());
        if let Ok(mut m) = self.running.lock() {
            m.insert(job.id.clone(), (stop.clone(), job.claim()));
        }
        stop
    }

    async fn run(&self, job: JobRow, stop: Arc<Notify>) {
        tracing::info!(attempt = job.attempts, "job started");
        let started = Instant::now();
        let lost = Arc::new(AtomicBool::new(false));
        let outcome = self.run_inner(&job, stop, lost.clone()).await;
        match outcome {
            _ if lost.load(Ordering::Relaxed) => {
                tracing::warn!("another worker took this job over; this attempt stopped");
            }
            Ok(mut result) => {
                self.keep_surfaces(&job, &mut result).await;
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
                self.end(&job, f).await;
            }
        }
        if let Ok(mut m) = self.running.lock() {
            m.remove(&job.id);
        }
        let _ = std::fs::remove_dir_all(self.job_dir(&job.id));
    }

    async fn run_inner(
        &self,
        job: &JobRow,
        stop: Arc<Notify>,
        lost: Arc<AtomicBool>,
    ) -> std::result::Result<RunResult, Failure> {
        let prep = self.prepare(job).await?;
        if job.cancel_requested == 1 {
            return Err(Error::Core(CoreError::Cancelled).into());
        }
        if let Some(n) = prep.tiles {
            return self.run_tiles(job, n, prep, stop, lost).await;
        }
        let (store, claim) = (self.store.clone(), job.claim());
        let beat = move |stage: String, f: f64| {
            let (store, claim) = (store.clone(), claim.clone());
            async move { store.set_progress(&claim, &stage, f).await }
        };
        let dir = self.job_dir(&job.id);
        let path = self.execute(&dir, &prep, beat, stop, lost).await?;
        read_result(&path)
    }

    /// What a job's worker processes need: its plan resolved, its scans on this machine, its
    /// memory checked, and its tiles when it runs as tiles that any worker may take.
    async fn prepare(&self, job: &JobRow) -> std::result::Result<Prepared, Failure> {
        let plot = self
            .store
            .plot(&job.plot_id)
            .await?
            .ok_or_else(|| Error::from(CoreError::NotFound(format!("plot {}", job.plot_id))))?;
        let mut meta = plot.meta()?;
        let overrides: Option<serde_json::Value> = job
            .overrides_json
            .as_deref()
            .map(serde_json::from_str)
            .transpose()
            .map_err(Error::from)?;
        let scans = self.store.scans(&job.plot_id, Some(&job.campaign)).await?;
        if scans.is_empty() {
            return Err(Failure::failed(format!(
                "campaign {} of the plot has no scans",
                job.campaign
            )));
        }
        let campaign = self.store.campaign(&job.plot_id, &job.campaign).await?;
        meta.acquisition.date = campaign
            .and_then(|c| c.date)
            .or(meta.acquisition.date.take());
        meta.campaign = Some(job.campaign.clone());
        stations_from_uploads(&mut meta, &scans)?;
        aerial_from_uploads(&mut meta, &scans);
        let plan = RunPlan::resolve(&meta, overrides.as_ref(), None)?;
        // Checked before the scans are fetched, from the headers their uploads recorded. A
        // tiled plot holds one tile at a time: its points, for an even density.
        let infos: Vec<crate::io::lasio::ScanInfo> = scans
            .iter()
            .filter_map(|s| serde_json::from_value(s.info_json.clone()).ok())
            .collect();
        let share = (infos.len() == scans.len())
            .then(|| crate::app::layout_of(&infos, &plan))
            .flatten()
            .map_or(1.0, |l| l.largest_share);
        let points: u64 = scans.iter().map(|s| s.point_count.max(0) as u64).sum();
        let budget = &self.settings.budget;
        let load = Load::of(&plan.params);
        budget.check((points as f64 * share).ceil() as u64, load)?;
        let mut files = Vec::with_capacity(scans.len());
        for s in &scans {
            files.push(self.settings.blobs.local(&s.path).await?);
        }
        let layout = crate::app::layout(&files, &plan)?;
        // Tiles travel between workers without point clouds; exported clouds keep a plot in
        // one worker (read tile by tile all the same).
        let tiles = layout
            .filter(|l| l.len() > 1 && !plan.params.segment.export_points)
            .map(|l| l.len());
        Ok(Prepared {
            request: process::Request {
                scans: files,
                meta,
                overrides,
                wood_density: self.settings.wood_density.clone(),
                threads: self.settings.threads,
                max_points: budget.max_points(load),
                memory_limit: budget.backstop(),
                task: process::Task::Plot,
                area: self.store.area_job(&job.id).await?,
            },
            wood_csv: self.store.wood_density(&job.plot_id).await?,
            tiles,
        })
    }

    /// Runs `prep`'s request in a worker process in `dir`, beating with `beat` at every stage
    /// line and heartbeat; the file of its results.
    async fn execute<B, Fut>(
        &self,
        dir: &Path,
        prep: &Prepared,
        beat: B,
        stop: Arc<Notify>,
        lost: Arc<AtomicBool>,
    ) -> std::result::Result<PathBuf, Failure>
    where
        B: Fn(String, f64) -> Fut,
        Fut: std::future::Future<Output = Result<Beat>>,
    {
        let halt = stop.clone();
        let progress = move |stage: String, f: f64| {
            let (beat, halt, lost) = (beat(stage, f), halt.clone(), lost.clone());
            async move {
                match beat.await {
                    Ok(Beat::Go) => {}
                    Ok(Beat::Cancel) => halt.notify_one(),
                    Ok(Beat::Lost) => {
                        lost.store(true, Ordering::Relaxed);
                        halt.notify_one();
                    }
                    Err(e) => tracing::warn!(error = %e, "progress update failed"),
                }
            }
        };
        let wood = prep.wood_csv.as_deref();
        process::run(dir, &prep.request, wood, progress, self.beat_every(), stop).await
    }

    /// Moves the surfaces the worker left (stable.laz, dsm.asc, dtm.asc) into the scan store
    /// (`runs/<job>.<file>`) and puts their locations in `r`. A file that cannot be kept costs
    /// a later change its ICP, stumps and terrain, not this run: it is logged and left out.
    async fn keep_surfaces(&self, job: &JobRow, r: &mut RunResult) {
        let dir = self.job_dir(&job.id);
        for slot in r.surfaces.slots() {
            let Some(name) = slot.take() else { continue };
            let stored_as = format!("runs/{}.{name}", job.id);
            match self
                .settings
                .blobs
                .put_file(&dir.join(&name), &stored_as)
                .await
            {
                Ok(location) => *slot = Some(location),
                Err(e) => tracing::warn!(file = %name, error = %e, "a run's surface was not kept"),
            }
        }
    }

    /// The job's working directory, under this process's own.
    fn job_dir(&self, id: &str) -> PathBuf {
        self.settings.jobs_dir.join(&*self.me).join(id)
    }

    /// Stores results; when the database refuses them (a full disk), retries with backoff
    /// for `result_retry`, then records the failure as soon as the database takes writes.
    async fn store_result(&self, job: &JobRow, r: &RunResult) {
        crate::fault::point_async("jobs.before_store").await;
        let deadline = Instant::now() + self.settings.result_retry;
        let mut delay = Duration::from_millis(500);
        let last = loop {
            match self.store.finish_job(job, r).await {
                Ok(true) => return tracing::info!(trees = r.trees.len(), "job succeeded"),
                Ok(false) => {
                    return tracing::warn!(
                        "the job was taken over by another worker; these results are dropped"
                    );
                }
                Err(e @ Error::Core(CoreError::Internal(_))) => break e,
                Err(e) if Instant::now() >= deadline => break e,
                Err(e) => {
                    tracing::warn!(error = %e, retry_in = ?delay, "storing the results failed; retrying");
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(Duration::from_secs(15));
                }
            }
        };
        self.end(
            job,
            Failure::failed(format!("the results could not be stored: {last}")),
        )
        .await;
    }

    /// Records the job's end, retrying until the database takes the write: a job never stays
    /// `running` once its worker is gone. Nothing is written when the job is no longer this
    /// attempt's.
    async fn end(&self, job: &JobRow, f: Failure) {
        let mut delay = Duration::from_millis(500);
        loop {
            match self.store.fail_job(&job.claim(), f.state, &f.reason).await {
                Ok(true) => return,
                Ok(false) => return tracing::warn!("the job was taken over by another worker"),
                Err(e) => {
                    tracing::error!(error = %e, retry_in = ?delay, "recording the job's end failed; retrying");
                    tokio::time::sleep(delay).await;
                    delay = (delay * 2).min(Duration::from_secs(15));
                }
            }
        }
    }
}

/// This process as a job's `worker`: `node-pid`.
fn worker_id() -> String {
    format!("{}-{}", node(), std::process::id())
}

/// Where a pid names this process table: the host name and the pid namespace
/// (`host:4026531836`), so that containers sharing a host name never judge each other's pids.
fn node() -> String {
    let ns: String = std::fs::read_link("/proc/self/ns/pid")
        .map(|l| {
            l.to_string_lossy()
                .chars()
                .filter(char::is_ascii_digit)
                .collect()
        })
        .unwrap_or_default();
    format!("{}:{ns}", hostname())
}

fn hostname() -> String {
    let mut buf = [0u8; 256];
    // SAFETY: the buffer is valid for its length; gethostname NUL-terminates within it.
    let ok = unsafe { libc::gethostname(buf.as_mut_ptr().cast(), buf.len()) } == 0;
    let name = buf.split(|&b| b == 0).next().unwrap_or_default();
    match std::str::from_utf8(name) {
        Ok(n) if ok && !n.is_empty() => n.to_string(),
        _ => "localhost".into(),
    }
}

/// `node-pid` split, when it is one.
fn node_pid(worker: &str) -> Option<(&str, i32)> {
    let (node, pid) = worker.rsplit_once('-')?;
    Some((node, pid.parse().ok()?))
}

/// The claim's worker is certainly gone: a process of this node that no longer runs (or a job
/// claimed before workers were named, by a single-node server that has since stopped).
/// Workers elsewhere are judged by their heartbeat alone.
fn worker_gone(worker: Option<&str>) -> bool {
    let Some(w) = worker else {
        return true;
    };
    match node_pid(w) {
        Some((n, pid)) if n == node() => !process_runs(pid),
        _ => false,
    }
}

/// Whether process `pid` of this host runs (a zombie, killed but not yet reaped, does not).
fn process_runs(pid: i32) -> bool {
    // SAFETY: signal 0 only checks that the process exists and may be signalled.
    let exists = unsafe { libc::kill(pid, 0) } == 0
        || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM);
    let zombie = std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .ok()
        .and_then(|s| {
            s.rsplit_once(')')
                .map(|(_, rest)| rest.trim_start().starts_with('Z'))
        })
        .unwrap_or(false);
    exists && !zombie
}

/// Removes the working directories of this node's workers that no longer run (this process's
/// own included: nothing runs yet), and those of the single-directory layout before workers
/// were named.
fn clear_leftovers(jobs_dir: &Path, me: &str) -> Result<()> {
    std::fs::create_dir_all(jobs_dir)?;
    let here = node();
    for e in std::fs::read_dir(jobs_dir)?.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        let dead = match node_pid(&name) {
            Some((n, pid)) => n == here && (name == me || !process_runs(pid)),
            None => true,
        };
        if dead {
            std::fs::remove_dir_all(e.path())?;
        }
    }
    Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;

    fn scan(id: &str, info: serde_json::Value) -> crate::store::ScanRow {
        crate::store::ScanRow {
            id: id.into(),
            plot_id: "p".into(),
            sha256: String::new(),
            path: String::new(),
            bytes: 0,
            point_count: 0,
            info_json: info,
            created_at: String::new(),
            campaign: "default".into(),
        }
    }

    fn meta() -> crate::plot::PlotMeta {
        crate::plot::PlotMeta::from_json(br#"{"name":"a","crs":"local","sensor":"TLS"}"#).unwrap()
    }

    #[test]
    fn upload_priors_are_numbered_by_scan() {
        let prior = serde_json::json!({"scan": 0, "x": 1.0, "y": 2.0, "yaw_deg": 30.0,
            "tolerance_m": 5.0, "yaw_tolerance_deg": 15.0});
        let scans = [
            scan("a", serde_json::json!({})),
            scan(
                "b",
                serde_json::json!({"station": {"name": "S2", "prior": prior}}),
            ),
        ];
        let mut m = meta();
        stations_from_uploads(&mut m, &scans).unwrap();
        assert_eq!(m.registration.names, ["", "S2"]);
        assert_eq!(m.registration.stations.len(), 1);
        assert_eq!(m.registration.stations[0].scan, 1);
        assert_eq!(m.registration.stations[0].x, 1.0);
    }

    #[test]
    fn an_unusable_upload_prior_fails_the_job_naming_its_scan() {
        let unreadable = serde_json::json!({"x": "north", "y": 2.0, "yaw_deg": 30.0});
        let invalid = serde_json::json!({"scan": 0, "x": 1.0, "y": 2.0, "yaw_deg": 30.0,
            "tolerance_m": -1.0, "yaw_tolerance_deg": 15.0});
        for (prior, why) in [(unreadable, "unreadable"), (invalid, "tolerance_m > 0")] {
            let scans = [
                scan("a", serde_json::json!({})),
                scan(
                    "b",
                    serde_json::json!({"filename": "s2.laz", "station": {"prior": prior}}),
                ),
            ];
            let e = stations_from_uploads(&mut meta(), &scans).unwrap_err();
            assert!(matches!(e, Error::Core(CoreError::Internal(_))), "{e}");
            let msg = e.to_string();
            assert!(msg.contains("scan 1 (s2.laz), id b"), "{msg}");
            assert!(msg.contains(why), "{msg}");
        }
    }

    #[test]
    fn the_plots_own_prior_wins_over_the_upload() {
        let mut m = crate::plot::PlotMeta::from_json(
            br#"{"name":"a","crs":"local","sensor":"TLS","registration":{"stations":[{"scan":0,"x":9,"y":9,"yaw_deg":0}]}}"#,
        )
        .unwrap();
        // Not even read: the plot's JSON says where scan 0 stood.
        let scans = [scan(
            "a",
            serde_json::json!({"station": {"prior": {"x": "bad"}}}),
        )];
        stations_from_uploads(&mut m, &scans).unwrap();
        assert_eq!(m.registration.stations.len(), 1);
        assert_eq!(m.registration.stations[0].x, 9.0);
    }
}
