//! Durable job queue: rows in SQLite, a dispatcher that claims them, and a dedicated rayon
//! pool that runs the CPU work so the async runtime never blocks on a pipeline.
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot, Notify, Semaphore};
use tracing::Instrument;

use crate::error::{Error, Result};
use crate::io;
use crate::params::Params;
use crate::pipeline::biomass::WoodDensity;
use crate::pipeline::{self, Hooks, Output, StageReport};
use crate::plot::PlotMeta;
use crate::store::{JobRow, Store};

/// Reads the scans and runs the pipeline: the one code path of `process` and of the server.
pub fn execute(scans: &[PathBuf], meta: &PlotMeta, params: &Params, wood: &WoodDensity, hooks: &Hooks) -> Result<Output> {
    (hooks.progress)("read", 0.0);
    let t = Instant::now();
    let cloud = tracing::info_span!("read").in_scope(|| io::read_scans(scans))?;
    let read = StageReport {
        name: "read".into(),
        seconds: t.elapsed().as_secs_f64(),
        points_in: cloud.len(),
        points_out: cloud.len(),
        metrics: serde_json::json!({"scans": scans.len()}),
    };
    let mut out = pipeline::run(cloud, meta, params, wood, hooks)?;
    out.summary.stages.insert(0, read);
    Ok(out)
}

/// Counters for `/metrics` that the database does not hold.
#[derive(Default)]
pub struct Counters {
    pub points: AtomicU64,
    pub busy_micros: AtomicU64,
}

#[derive(Clone)]
pub struct Jobs {
    store: Store,
    pool: Arc<rayon::ThreadPool>,
    notify: Arc<Notify>,
    slots: Arc<Semaphore>,
    cancels: Arc<Mutex<HashMap<String, Arc<AtomicBool>>>>,
    wood: Arc<WoodDensity>,
    pub counters: Arc<Counters>,
}

impl Jobs {
    /// Re-queues jobs a previous process left running and starts the dispatcher.
    pub async fn start(store: Store, threads: usize, concurrent: usize, wood: WoodDensity) -> Result<Jobs> {
        let requeued = store.requeue_orphans().await?;
        if requeued > 0 {
            tracing::warn!(requeued, "re-queued jobs interrupted by a previous shutdown");
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .thread_name(|i| format!("pipeline-{i}"))
            .build()
            .map_err(|e| Error::invalid(format!("worker pool: {e}")))?;
        let jobs = Jobs {
            store,
            pool: Arc::new(pool),
            notify: Arc::new(Notify::new()),
            slots: Arc::new(Semaphore::new(concurrent.max(1))),
            cancels: Arc::default(),
            wood: Arc::new(wood),
            counters: Arc::default(),
        };
        tokio::spawn(jobs.clone().dispatch());
        Ok(jobs)
    }

    pub fn wake(&self) {
        self.notify.notify_one();
    }

    /// Signals a running job to stop at its next stage boundary.
    pub fn cancel(&self, id: &str) {
        if let Some(flag) = self.cancels.lock().ok().and_then(|m| m.get(id).cloned()) {
            flag.store(true, Ordering::Relaxed);
        }
    }

    async fn dispatch(self) {
        loop {
            let Ok(permit) = self.slots.clone().acquire_owned().await else { return };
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
                    let _ = tokio::time::timeout(Duration::from_secs(1), self.notify.notified()).await;
                }
                Err(e) => {
                    drop(permit);
                    tracing::error!(error = %e, "claiming a job failed");
                    tokio::time::sleep(Duration::from_secs(1)).await;
                }
            }
        }
    }

    async fn run(&self, job: JobRow) {
        tracing::info!(attempt = job.attempts, "job started");
        let result = self.run_inner(&job).await;
        let (state, msg) = match result {
            Ok(()) => return tracing::info!("job succeeded"),
            Err(Error::Cancelled) => ("cancelled", "cancelled by request".to_string()),
            Err(e) => ("failed", e.to_string()),
        };
        tracing::warn!(state, error = %msg, "job ended");
        if let Err(e) = self.store.fail_job(&job.id, state, &msg).await {
            tracing::error!(error = %e, "recording the job's failure failed");
        }
    }

    async fn run_inner(&self, job: &JobRow) -> Result<()> {
        let plot = self.store.plot(&job.plot_id).await?.ok_or_else(|| Error::invalid("plot not found"))?;
        let meta = plot.meta()?;
        let overrides: Option<serde_json::Value> = job.overrides_json.as_deref().map(serde_json::from_str).transpose()?;
        let params = meta.resolved_params(overrides.as_ref())?;
        let scans: Vec<PathBuf> = self.store.scans(&job.plot_id).await?.into_iter().map(|s| PathBuf::from(s.path)).collect();
        if scans.is_empty() {
            return Err(Error::invalid("the plot has no scans"));
        }
        let cancel = Arc::new(AtomicBool::new(self.store.cancel_requested(&job.id).await?));
        if let Ok(mut m) = self.cancels.lock() {
            m.insert(job.id.clone(), cancel.clone());
        }
        let (ptx, prx) = mpsc::unbounded_channel::<(String, f64)>();
        let progress = tokio::spawn(write_progress(self.store.clone(), job.id.clone(), prx));
        let (tx, rx) = oneshot::channel();
        let wood = match self.store.wood_density(&job.plot_id).await? {
            Some(csv) => Arc::new(io::tables::wood_density_bytes(csv.as_bytes(), "plot upload")?),
            None => self.wood.clone(),
        };
        let span = tracing::Span::current();
        let started = Instant::now();
        self.pool.spawn(move || {
            let _e = span.enter();
            let report = move |stage: &str, f: f64| {
                let _ = ptx.send((stage.to_string(), f));
            };
            let hooks = Hooks { progress: &report, cancel: &cancel };
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| execute(&scans, &meta, &params, &wood, &hooks)));
            let _ = tx.send(r);
        });
        let outcome = rx.await;
        let _ = progress.await;
        if let Ok(mut m) = self.cancels.lock() {
            m.remove(&job.id);
        }
        let out = match outcome {
            Ok(Ok(r)) => r?,
            Ok(Err(_)) => return Err(Error::stage("pipeline", "internal error (panic); see the server log")),
            Err(_) => return Err(Error::stage("pipeline", "worker vanished")),
        };
        let points = out.summary.input_points as u64;
        self.counters.points.fetch_add(points, Ordering::Relaxed);
        self.counters.busy_micros.fetch_add(started.elapsed().as_micros() as u64, Ordering::Relaxed);
        self.store.finish_job(job, &out).await
    }
}

/// Writes stage progress as it arrives; ends when the worker drops its sender.
async fn write_progress(store: Store, id: String, mut rx: mpsc::UnboundedReceiver<(String, f64)>) {
    while let Some((stage, f)) = rx.recv().await {
        if let Err(e) = store.set_progress(&id, &stage, f).await {
            tracing::warn!(error = %e, "progress update failed");
        }
    }
}
