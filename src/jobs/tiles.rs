//! A big plot's job as tiles that any worker takes (issue 18). The job's own worker queues its
//! tiles, runs them too, and waits; idle workers anywhere claim the others. Each tile runs in
//! a worker process of its own, reading only its core and buffer from the scans, and leaves
//! its part (trees, curves, rasters, terrain QC) in the scan store. Once every tile is done,
//! the job's worker merges the parts and summarises the plot in one more worker process. A
//! tile is leased and fenced like a job: a dead worker's tile goes back to the queue, and a
//! job taken over keeps the tiles already done.
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::Notify;
use tracing::Instrument;

use super::process::{Task, TileResult};
use super::{Failure, Jobs, Prepared, RunResult, read_result};
use crate::error::{CoreError, Error};
use crate::store::{Beat, JobRow, TileClaim, TileRow};

type Outcome<T> = std::result::Result<T, Failure>;

impl Jobs {
    /// Runs `job` as `n` tiles, then merges them; the plot's results.
    pub(super) async fn run_tiles(
        &self,
        job: &JobRow,
        n: usize,
        prep: Prepared,
        stop: Arc<Notify>,
        lost: Arc<AtomicBool>,
    ) -> Outcome<RunResult> {
        self.store.create_tiles(&job.id, n).await?;
        tracing::info!(tiles = n, "plot queued as tiles");
        let done = Arc::new(AtomicUsize::new(0));
        let cancelled = Arc::new(AtomicBool::new(false));
        // The job's heartbeat while its tiles run, here and elsewhere.
        let beat = tokio::spawn(self.clone().beat_job(
            job.claim(),
            n,
            done.clone(),
            (stop.clone(), cancelled.clone(), lost.clone()),
        ));
        let out = self
            .tiles_then_merge(job, n, prep, &done, (&stop, &cancelled, &lost))
            .await;
        beat.abort();
        if let Err(f) = &out
            && !lost.load(Ordering::Relaxed)
            && let Err(e) = self.store.close_tiles(&job.id, &f.reason).await
        {
            tracing::warn!(error = %e, "closing the job's tiles failed");
        }
        out
    }

    async fn tiles_then_merge(
        &self,
        job: &JobRow,
        n: usize,
        mut prep: Prepared,
        done: &AtomicUsize,
        (stop, cancelled, lost): (&Arc<Notify>, &AtomicBool, &AtomicBool),
    ) -> Outcome<RunResult> {
        let rows = loop {
            if cancelled.load(Ordering::Relaxed) {
                return Err(Error::Core(CoreError::Cancelled).into());
            }
            if lost.load(Ordering::Relaxed) {
                return Err(Failure::failed("the job was taken over by another worker"));
            }
            let rows = self.store.tiles(&job.id).await?;
            if let Some(t) = rows.iter().find(|t| t.state == "failed") {
                let why = t.error.as_deref().unwrap_or("no reason recorded");
                return Err(Failure::failed(format!("tile {} of {n}: {why}", t.tile)));
            }
            let finished = rows.iter().filter(|t| t.state == "done").count();
            done.store(finished, Ordering::Relaxed);
            if finished == n {
                break rows;
            }
            match self.store.claim_tile(&self.me, Some(&job.id)).await? {
                Some(t) => self.run_tile(t).await,
                None => {
                    let wait = tokio::time::timeout(Duration::from_secs(1), stop.notified());
                    let _ = wait.await;
                }
            }
        };
        let mut parts = Vec::with_capacity(rows.len());
        for t in &rows {
            let at = t.part.as_deref().ok_or_else(|| {
                Failure::failed(format!("tile {} is done but its part is gone", t.tile))
            })?;
            parts.push((t.tile as usize, self.settings.blobs.local(at).await?));
        }
        prep.request.task = Task::Merge(parts);
        let (store, claim) = (self.store.clone(), job.claim());
        let beat = move |stage: String, f: f64| {
            let (store, claim) = (store.clone(), claim.clone());
            async move {
                store
                    .set_progress(&claim, &format!("merge {stage}"), f)
                    .await
            }
        };
        let lost = Arc::new(AtomicBool::new(false));
        let dir = self.job_dir(&job.id);
        let path = self.execute(&dir, &prep, beat, stop.clone(), lost).await?;
        let result = read_result(&path)?;
        self.drop_parts(&job.id, &rows).await;
        Ok(result)
    }

    /// Beats for the job every heartbeat, its progress the share of tiles done; flags a
    /// cancel or a lost claim and stops what runs.
    async fn beat_job(
        self,
        claim: crate::store::Claim,
        n: usize,
        done: Arc<AtomicUsize>,
        (stop, cancelled, lost): (Arc<Notify>, Arc<AtomicBool>, Arc<AtomicBool>),
    ) {
        let mut tick = tokio::time::interval(self.beat_every());
        loop {
            tick.tick().await;
            let f = done.load(Ordering::Relaxed) as f64 / n.max(1) as f64;
            match self.store.set_progress(&claim, "tiles", f).await {
                Ok(Beat::Go) => continue,
                Ok(Beat::Cancel) => cancelled.store(true, Ordering::Relaxed),
                Ok(Beat::Lost) => lost.store(true, Ordering::Relaxed),
                Err(e) => {
                    tracing::warn!(error = %e, "job heartbeat failed");
                    continue;
                }
            }
            // Stops the tile running here; the loop then sees the flag.
            stop.notify_one();
        }
    }

    /// Removes the merged parts from the store.
    async fn drop_parts(&self, job: &str, rows: &[TileRow]) {
        for at in rows.iter().filter_map(|t| t.part.as_deref()) {
            self.settings.blobs.remove(at).await;
        }
        if let Err(e) = self.store.forget_parts(job).await {
            tracing::warn!(error = %e, "forgetting merged parts failed");
        }
    }

    /// Runs a claimed tile in a worker process and records how it ended.
    pub(super) async fn run_tile(&self, t: TileClaim) {
        let span = tracing::info_span!("tile", job = %t.job_id, tile = t.tile);
        self.run_tile_in(t).instrument(span).await
    }

    async fn run_tile_in(&self, t: TileClaim) {
        if let Ok(mut held) = self.tiles.lock() {
            held.push(t.clone());
        }
        let started = Instant::now();
        let dir = self.job_dir(&format!("{}-t{}", t.job_id, t.tile));
        let outcome = self.tile_inner(&t, &dir).await;
        let seconds = started.elapsed().as_secs_f64();
        let recorded = match &outcome {
            Ok((at, points, peak)) => {
                let kept = self
                    .store
                    .finish_tile(&t, at, *points, (seconds, *peak))
                    .await;
                if !matches!(kept, Ok(true)) {
                    self.settings.blobs.remove(at).await;
                }
                kept
            }
            Err(f) => self.store.fail_tile(&t, &f.reason).await,
        };
        match (&outcome, recorded) {
            (Ok((_, points, peak)), Ok(true)) => {
                tracing::info!(points, seconds, peak_mib = peak, "tile done")
            }
            (Err(f), Ok(true)) => tracing::warn!(error = %f.reason, "tile failed"),
            (_, Ok(false)) => tracing::warn!("the tile was taken over by another worker"),
            (_, Err(e)) => {
                tracing::warn!(error = %e, "recording the tile failed; its lease will expire")
            }
        }
        if let Ok(mut held) = self.tiles.lock() {
            held.retain(|h| (h.job_id.as_str(), h.tile) != (t.job_id.as_str(), t.tile));
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// The tile's part, stored: its location, the points the tile read and its worker
    /// process's peak memory (MiB).
    async fn tile_inner(
        &self,
        t: &TileClaim,
        dir: &std::path::Path,
    ) -> Outcome<(String, i64, f64)> {
        let job = self
            .store
            .job(&t.job_id)
            .await?
            .ok_or_else(|| Error::from(CoreError::NotFound(format!("job {}", t.job_id))))?;
        let mut prep = self.prepare(&job).await?;
        prep.request.task = Task::Tile(t.tile as usize);
        let (store, claim) = (self.store.clone(), t.clone());
        let beat = move |_: String, _: f64| {
            let (store, claim) = (store.clone(), claim.clone());
            async move { store.beat_tile(&claim).await }
        };
        let stop = Arc::new(Notify::new());
        let lost = Arc::new(AtomicBool::new(false));
        let path = self.execute(dir, &prep, beat, stop, lost.clone()).await?;
        if lost.load(Ordering::Relaxed) {
            return Err(Failure::failed("the tile was taken over by another worker"));
        }
        let (points, peak) = tile_figures(&path)?;
        let name = format!("tiles/{0}/{0}-t{1}.json", t.job_id, t.tile);
        let at = self.settings.blobs.put_file(&path, &name).await?;
        Ok((at, points as i64, peak as f64 / (1 << 20) as f64))
    }

    /// Claims a queued tile of any running job, for an idle slot.
    pub(super) async fn claim_any_tile(&self) -> crate::error::Result<Option<TileClaim>> {
        self.store.claim_tile(&self.me, None).await
    }

    /// Re-queues running tiles that no process holds any more (as for jobs).
    pub(super) async fn reclaim_tiles(&self) -> crate::error::Result<usize> {
        let mine: Vec<(String, i64)> = self
            .tiles
            .lock()
            .map(|h| h.iter().map(|t| (t.job_id.clone(), t.tile)).collect())
            .unwrap_or_default();
        let mut n = 0;
        for c in self
            .store
            .tile_claims(self.settings.lease.as_secs())
            .await?
        {
            if mine.contains(&(c.job_id.clone(), c.tile))
                || !(c.stale || super::worker_gone(c.worker.as_deref()))
            {
                continue;
            }
            if self.store.requeue_tile(&c, true).await? {
                tracing::warn!(job = %c.job_id, tile = c.tile, worker = ?c.worker, "took over a tile whose worker stopped");
                n += 1;
            }
        }
        Ok(n)
    }

    /// Hands this process's running tiles back (a graceful stop; the attempt does not count).
    pub(super) async fn release_tiles(&self) {
        let held: Vec<TileClaim> = self.tiles.lock().map(|h| h.clone()).unwrap_or_default();
        for c in held {
            if let Err(e) = self.store.requeue_tile(&c, false).await {
                tracing::warn!(job = %c.job_id, tile = c.tile, error = %e, "handing a tile back failed; its lease will expire");
            }
        }
    }
}

/// The points a tile read and its process's peak memory (bytes), from its result file.
fn tile_figures(path: &std::path::Path) -> Outcome<(usize, u64)> {
    let r: TileResult = std::fs::read(path)
        .map_err(Error::from)
        .and_then(|b| Ok(serde_json::from_slice(&b)?))
        .map_err(|e| Failure::failed(format!("the tile's result is unreadable: {e}")))?;
    Ok((r.points, r.peak_bytes))
}
