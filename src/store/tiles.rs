//! The tiles of a big plot's job: sub-jobs in `job_tiles`, claimed, leased and fenced like
//! jobs (`FOR UPDATE SKIP LOCKED` on PostgreSQL), so any worker takes any tile and a dead
//! worker's tile goes back to the queue.
use serde::Serialize;
use sqlx::FromRow;
use utoipa::ToSchema;

use super::{Beat, Pool, Store};
use crate::error::Result;

/// A tile `$1`/`$2` as claimed by attempt `$3` of worker `$4` (see `held!`).
macro_rules! tile_held {
    () => {
        "job_id = $1 AND tile = $2 AND state = 'running' AND attempts = $3 AND COALESCE(worker, '') = COALESCE($4, '')"
    };
}

/// A running tile's claim, and whether its heartbeat is older than the lease.
#[derive(Clone, Debug, FromRow)]
pub struct TileClaim {
    /// The plot's job.
    pub job_id: String,
    /// The tile's index in the plot's layout.
    pub tile: i64,
    /// The attempt its worker holds.
    pub attempts: i64,
    /// `node-pid` of that worker.
    pub worker: Option<String>,
    /// No heartbeat within the lease.
    pub stale: bool,
}

/// One tile of a job, as recorded.
#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct TileRow {
    /// Index in the plot's layout (row by row from the south-west).
    pub tile: i64,
    /// `queued`, `running`, `done` or `failed`.
    pub state: String,
    /// The worker that ran (or runs) it.
    pub worker: Option<String>,
    /// Times a worker claimed it (a worker that died mid-tile counts).
    pub attempts: i64,
    /// Where its part waits for the merge (dropped once merged).
    #[serde(skip)]
    pub part: Option<String>,
    /// Points the tile read, core and buffer.
    pub points: Option<i64>,
    /// Seconds its worker process took.
    pub seconds: Option<f64>,
    /// Peak resident memory of that process (MiB).
    pub peak_mib: Option<f64>,
    /// Why it failed, for a failed tile.
    pub error: Option<String>,
}

impl Store {
    /// Queues tiles `0..n` of `job`; tiles an earlier attempt of the job left keep their
    /// state (a done tile is not run again).
    pub async fn create_tiles(&self, job: &str, n: usize) -> Result<()> {
        on!(self, p => {
            for k in 0..n as i64 {
                sqlx::query("INSERT INTO job_tiles (job_id, tile, state) VALUES ($1, $2, 'queued') ON CONFLICT (job_id, tile) DO NOTHING")
                    .bind(job)
                    .bind(k)
                    .execute(p)
                    .await?;
            }
        });
        self.announce_job(job).await;
        Ok(())
    }

    /// Moves the first queued tile (of `job`, or of the oldest job with one) to `running`,
    /// claimed by `worker`.
    pub async fn claim_tile(&self, worker: &str, job: Option<&str>) -> Result<Option<TileClaim>> {
        macro_rules! claim {
            ($lock:literal) => {
                concat!("UPDATE job_tiles SET state = 'running', attempts = attempts + 1, worker = $1, started_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now'), heartbeat_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') \
                 WHERE state = 'queued' AND (job_id, tile) = (SELECT t.job_id, t.tile FROM job_tiles t JOIN jobs j ON j.id = t.job_id WHERE t.state = 'queued' AND j.state = 'running' AND COALESCE($2, t.job_id) = t.job_id ORDER BY j.created_at, t.job_id, t.tile LIMIT 1", $lock, ") \
                 RETURNING job_id, tile, attempts, worker, false AS stale")
            };
        }
        Ok(match &self.pool {
            Pool::Sqlite(p) => {
                sqlx::query_as::<_, TileClaim>(claim!(""))
                    .bind(worker)
                    .bind(job)
                    .fetch_optional(p)
                    .await?
            }
            Pool::Postgres(p) => {
                sqlx::query_as::<_, TileClaim>(claim!(" FOR UPDATE OF t SKIP LOCKED"))
                    .bind(worker)
                    .bind(job)
                    .fetch_optional(p)
                    .await?
            }
        })
    }

    /// A running tile's heartbeat: whether its claim holds and whether its job is cancelled.
    pub async fn beat_tile(&self, c: &TileClaim) -> Result<Beat> {
        let cancel: Option<i64> = on!(self, p => {
            sqlx::query_scalar(concat!("UPDATE job_tiles SET heartbeat_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE ", tile_held!(), " RETURNING (SELECT cancel_requested FROM jobs WHERE id = $1)"))
                .bind(&c.job_id)
                .bind(c.tile)
                .bind(c.attempts)
                .bind(&c.worker)
                .fetch_optional(p)
                .await?
        });
        Ok(match cancel {
            None => Beat::Lost,
            Some(1) => Beat::Cancel,
            Some(_) => Beat::Go,
        })
    }

    /// Records a claimed tile done, its part at `part`; `false` when the claim no longer holds.
    pub async fn finish_tile(
        &self,
        c: &TileClaim,
        part: &str,
        points: i64,
        (seconds, peak_mib): (f64, f64),
    ) -> Result<bool> {
        on!(self, p => {
            let r = sqlx::query(concat!("UPDATE job_tiles SET state = 'done', part = $5, points = $6, seconds = $7, peak_mib = $8, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE ", tile_held!()))
                .bind(&c.job_id)
                .bind(c.tile)
                .bind(c.attempts)
                .bind(&c.worker)
                .bind(part)
                .bind(points)
                .bind(seconds)
                .bind(peak_mib)
                .execute(p)
                .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    /// Records a claimed tile failed with its reason (the job then fails with it).
    pub async fn fail_tile(&self, c: &TileClaim, error: &str) -> Result<bool> {
        on!(self, p => {
            let r = sqlx::query(concat!("UPDATE job_tiles SET state = 'failed', error = $5, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE ", tile_held!()))
                .bind(&c.job_id)
                .bind(c.tile)
                .bind(c.attempts)
                .bind(&c.worker)
                .bind(error)
                .execute(p)
                .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    /// Every running tile with its claim and whether its heartbeat is older than `secs`.
    pub async fn tile_claims(&self, secs: u64) -> Result<Vec<TileClaim>> {
        on!(self, p => {
            Ok(sqlx::query_as::<_, TileClaim>("SELECT job_id, tile, attempts, worker, (heartbeat_at IS NULL OR heartbeat_at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now', $1)) AS stale FROM job_tiles WHERE state = 'running'")
                .bind(format!("-{secs} seconds"))
                .fetch_all(p)
                .await?)
        })
    }

    /// Puts a running tile whose worker is gone back in the queue; at its third attempt it
    /// fails instead (a tile that kills its worker must not loop forever). With `counted`
    /// false (a graceful stop) the attempt does not count.
    pub async fn requeue_tile(&self, c: &TileClaim, counted: bool) -> Result<bool> {
        if counted && c.attempts >= 3 {
            return self
                .fail_tile(
                    c,
                    "interrupted three times (its worker stopped during each attempt)",
                )
                .await;
        }
        let back = if counted { 0 } else { 1 };
        let done = on!(self, p => {
            sqlx::query(concat!("UPDATE job_tiles SET state = 'queued', worker = NULL, attempts = attempts - $5 WHERE ", tile_held!()))
                .bind(&c.job_id)
                .bind(c.tile)
                .bind(c.attempts)
                .bind(&c.worker)
                .bind(back)
                .execute(p)
                .await?
                .rows_affected()
                == 1
        });
        if done {
            self.announce_job(&c.job_id).await;
        }
        Ok(done)
    }

    /// The job's tiles in layout order.
    pub async fn tiles(&self, job: &str) -> Result<Vec<TileRow>> {
        on!(self, p => {
            Ok(sqlx::query_as::<_, TileRow>("SELECT tile, state, worker, attempts, part, points, seconds, peak_mib, error FROM job_tiles WHERE job_id = $1 ORDER BY tile")
                .bind(job)
                .fetch_all(p)
                .await?)
        })
    }

    /// Ends the job's tiles that are not done (its attempt ends): queued ones are not run and
    /// running ones stop at their next heartbeat.
    pub async fn close_tiles(&self, job: &str, reason: &str) -> Result<()> {
        on!(self, p => {
            sqlx::query("UPDATE job_tiles SET state = 'failed', error = $2, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE job_id = $1 AND state IN ('queued', 'running')")
                .bind(job)
                .bind(reason)
                .execute(p)
                .await?;
        });
        Ok(())
    }

    /// Forgets where the job's merged parts were (they are removed from the store).
    pub async fn forget_parts(&self, job: &str) -> Result<()> {
        on!(self, p => {
            sqlx::query("UPDATE job_tiles SET part = NULL WHERE job_id = $1")
                .bind(job)
                .execute(p)
                .await?;
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{stores, tls_plot};
    use super::*;

    #[tokio::test]
    async fn tiles_are_claimed_in_order_and_fenced() {
        for f in stores().await {
            let s = &f.store;
            let plot = tls_plot(s, "tiled").await;
            let job = s.create_job(&plot.id, "default", None, None).await.unwrap();
            s.create_tiles(&job.id, 3).await.unwrap();
            assert!(
                s.claim_tile("w1", None).await.unwrap().is_none(),
                "{}: only a running job's tiles",
                s.backend()
            );
            s.claim_next("main").await.unwrap().unwrap();
            let t0 = s.claim_tile("w1", Some(&job.id)).await.unwrap().unwrap();
            let t1 = s.claim_tile("w2", None).await.unwrap().unwrap();
            assert_eq!(
                (t0.tile, t0.attempts, t1.tile),
                (0, 1, 1),
                "{}",
                s.backend()
            );
            assert_eq!(s.beat_tile(&t0).await.unwrap(), Beat::Go);
            let stale = TileClaim {
                worker: Some("w9".into()),
                ..t0.clone()
            };
            assert_eq!(
                s.beat_tile(&stale).await.unwrap(),
                Beat::Lost,
                "{}",
                s.backend()
            );
            assert!(!s.finish_tile(&stale, "/p/0", 10, (1.0, 2.0)).await.unwrap());
            assert!(s.finish_tile(&t0, "/p/0", 10, (1.5, 64.0)).await.unwrap());
            // Given back uncounted, then claimed again by another worker.
            assert!(s.requeue_tile(&t1, false).await.unwrap());
            let again = s.claim_tile("w3", None).await.unwrap().unwrap();
            assert_eq!((again.tile, again.attempts), (1, 1), "{}", s.backend());
            assert!(!s.fail_tile(&t1, "late").await.unwrap());
            // Creating the tiles again keeps what an earlier attempt did.
            s.create_tiles(&job.id, 3).await.unwrap();
            let rows = s.tiles(&job.id).await.unwrap();
            let states: Vec<_> = rows.iter().map(|t| t.state.as_str()).collect();
            assert_eq!(states, ["done", "running", "queued"], "{}", s.backend());
            assert_eq!(
                (rows[0].points, rows[0].seconds, rows[0].part.as_deref()),
                (Some(10), Some(1.5), Some("/p/0"))
            );
            assert_eq!(s.tile_claims(3600).await.unwrap().len(), 1);
            s.request_cancel(&job.id).await.unwrap();
            assert_eq!(
                s.beat_tile(&again).await.unwrap(),
                Beat::Cancel,
                "{}",
                s.backend()
            );
            s.close_tiles(&job.id, "cancelled").await.unwrap();
            s.forget_parts(&job.id).await.unwrap();
            let rows = s.tiles(&job.id).await.unwrap();
            let states: Vec<_> = rows
                .iter()
                .map(|t| (t.state.as_str(), t.part.is_none()))
                .collect();
            assert_eq!(
                states,
                [("done", true), ("failed", true), ("failed", true)],
                "{}",
                s.backend()
            );
            assert_eq!(s.beat_tile(&again).await.unwrap(), Beat::Lost);
        }
    }

    #[tokio::test]
    async fn a_tile_interrupted_three_times_fails() {
        for f in stores().await {
            let s = &f.store;
            let plot = tls_plot(s, "crashy").await;
            let job = s.create_job(&plot.id, "default", None, None).await.unwrap();
            s.claim_next("main").await.unwrap().unwrap();
            s.create_tiles(&job.id, 1).await.unwrap();
            for attempt in 1..=3 {
                let t = s.claim_tile("w", None).await.unwrap().unwrap();
                assert_eq!(t.attempts, attempt, "{}", s.backend());
                assert!(s.requeue_tile(&t, true).await.unwrap());
            }
            let rows = s.tiles(&job.id).await.unwrap();
            assert_eq!(rows[0].state, "failed", "{}", s.backend());
            assert!(rows[0].error.as_deref().unwrap().contains("three times"));
            assert!(s.claim_tile("w", None).await.unwrap().is_none());
        }
    }
}
