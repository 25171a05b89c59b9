//! Jobs: their lifecycle, the queue, claims fenced by attempt (`held!`), heartbeats, the
//! lease's take-overs, cancellation and the wake-ups of idle workers.
use std::str::FromStr;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use sqlx::FromRow;
use utoipa::ToSchema;

use super::{Pool, Store, new_id};
use crate::error::{Error, Result};

/// The channel a new or re-queued job is announced on (PostgreSQL `NOTIFY`).
const JOBS_CHANNEL: &str = "tlscarbon_jobs";

/// Lifecycle of a job. Stored as its lower-case name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    /// Every state, in lifecycle order.
    pub const ALL: [JobState; 5] = [
        JobState::Queued,
        JobState::Running,
        JobState::Succeeded,
        JobState::Failed,
        JobState::Cancelled,
    ];

    /// The stored name.
    pub fn as_str(&self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    /// Finished for good.
    pub(crate) fn is_terminal(&self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }
}

impl TryFrom<String> for JobState {
    type Error = Error;
    fn try_from(s: String) -> Result<JobState> {
        s.parse()
    }
}

impl FromStr for JobState {
    type Err = Error;
    fn from_str(s: &str) -> Result<JobState> {
        JobState::ALL
            .into_iter()
            .find(|j| j.as_str() == s)
            .ok_or_else(|| {
                Error::invalid(format!(
                    "unknown job state {s:?} (queued, running, succeeded, failed, cancelled)"
                ))
            })
    }
}

/// A job: one run of a plot's pipeline, queued, running or ended.
#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct JobRow {
    /// The job's id.
    pub id: String,
    /// The plot it processes.
    pub plot_id: String,
    /// Where it is in its lifecycle.
    #[sqlx(try_from = "String")]
    pub state: JobState,
    /// The parameter overrides it was submitted with (JSON).
    #[serde(skip)]
    pub overrides_json: Option<String>,
    /// The stage running now (`done` once succeeded).
    pub stage: Option<String>,
    /// Fraction of the stage done, 0–1.
    pub progress: f64,
    /// Why it failed or was cancelled.
    pub error: Option<String>,
    /// Times a worker claimed it (more than 1: taken over from a worker that stopped).
    pub attempts: i64,
    /// When it was submitted (UTC, ISO 8601).
    pub created_at: String,
    /// When its last attempt started.
    pub started_at: Option<String>,
    /// When it ended.
    pub finished_at: Option<String>,
    /// Last sign of life of the job's worker (running jobs).
    pub heartbeat_at: Option<String>,
    /// Token that submitted the job.
    pub submitted_by: Option<String>,
    /// The campaign whose scans it processes.
    pub campaign: String,
    #[serde(skip)]
    pub cancel_requested: i64,
    /// The worker process that holds (or last held) the job: `host:pidns-pid`.
    pub worker: Option<String>,
}

impl JobRow {
    /// The claim a worker holds on this job (as `claim_next` returned it).
    pub fn claim(&self) -> Claim {
        Claim {
            id: self.id.clone(),
            attempts: self.attempts,
            worker: self.worker.clone(),
            stale: false,
        }
    }
}

/// A running job's claim: which attempt, by which worker (`host:pidns-pid`), and whether its
/// heartbeat is older than the lease.
#[derive(Clone, Debug, FromRow)]
pub struct Claim {
    /// The job.
    pub id: String,
    /// The attempt its worker holds (every later write names it).
    pub attempts: i64,
    /// `host:pidns-pid` of that worker; none for a job claimed before workers were named.
    pub worker: Option<String>,
    /// No heartbeat within the lease.
    pub stale: bool,
}

/// What a worker's heartbeat learns.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Beat {
    /// The claim holds: go on.
    Go,
    /// Someone asked to cancel the job.
    Cancel,
    /// The job is no longer this claim's (it was given up as dead and re-queued).
    Lost,
}

impl Store {
    /// Queues a job for the scans of one campaign of the plot and announces it.
    pub async fn create_job(
        &self,
        plot_id: &str,
        campaign: &str,
        overrides: Option<&serde_json::Value>,
        submitted_by: Option<&str>,
    ) -> Result<JobRow> {
        let id = new_id();
        on!(self, p => {
        sqlx::query("INSERT INTO jobs (id, plot_id, state, overrides_json, submitted_by, campaign) VALUES ($1, $2, 'queued', $3, $4, $5)")
            .bind(&id)
            .bind(plot_id)
            .bind(overrides.map(|o| o.to_string()))
            .bind(submitted_by)
            .bind(campaign)
            .execute(p)
            .await?;
        });
        self.announce_job(&id).await;
        self.job(&id)
            .await?
            .ok_or_else(|| Error::internal("job vanished after insert"))
    }

    /// The job `id`, if it exists.
    pub async fn job(&self, id: &str) -> Result<Option<JobRow>> {
        on!(self, p => {
        Ok(
            sqlx::query_as::<_, JobRow>("SELECT * FROM jobs WHERE id = $1")
                .bind(id)
                .fetch_optional(p)
                .await?,
        )
        })
    }

    /// A page of the jobs of a plot and/or in a state, oldest first.
    pub async fn jobs(
        &self,
        plot_id: Option<&str>,
        state: Option<JobState>,
        limit: i64,
        offset: i64,
    ) -> Result<Vec<JobRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, JobRow>("SELECT * FROM jobs WHERE ($1 IS NULL OR plot_id = $1) AND ($2 IS NULL OR state = $2) ORDER BY created_at, id LIMIT $3 OFFSET $4")
            .bind(plot_id)
            .bind(state.map(|s| s.as_str()))
            .bind(limit)
            .bind(offset)
            .fetch_all(p)
            .await?)
        })
    }

    /// Atomically moves the oldest queued job to `running`, claimed by `worker`. On PostgreSQL
    /// the row is locked with `SKIP LOCKED`, so workers claiming at once take different jobs
    /// without waiting for each other; SQLite serialises writers anyway.
    pub async fn claim_next(&self, worker: &str) -> Result<Option<JobRow>> {
        macro_rules! claim {
            ($lock:literal) => {
                concat!("UPDATE jobs SET state = 'running', attempts = attempts + 1, worker = $1, started_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now'), heartbeat_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now'), stage = NULL, progress = 0 \
                 WHERE state = 'queued' AND id = (SELECT id FROM jobs WHERE state = 'queued' ORDER BY created_at, id LIMIT 1", $lock, ") RETURNING *")
            };
        }
        Ok(match &self.pool {
            Pool::Sqlite(p) => {
                sqlx::query_as::<_, JobRow>(claim!(""))
                    .bind(worker)
                    .fetch_optional(p)
                    .await?
            }
            Pool::Postgres(p) => {
                sqlx::query_as::<_, JobRow>(claim!(" FOR UPDATE SKIP LOCKED"))
                    .bind(worker)
                    .fetch_optional(p)
                    .await?
            }
        })
    }

    /// Every running job with its claim, and whether its heartbeat is older than `secs`.
    pub async fn claims(&self, secs: u64) -> Result<Vec<Claim>> {
        on!(self, p => {
            Ok(sqlx::query_as::<_, Claim>("SELECT id, attempts, worker, (heartbeat_at IS NULL OR heartbeat_at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now', $1)) AS stale FROM jobs WHERE state = 'running'")
                .bind(format!("-{secs} seconds"))
                .fetch_all(p)
                .await?)
        })
    }

    /// Puts a running job whose worker is gone back in the queue, unless this was its third
    /// attempt (a job that kills its worker must not loop forever): then it fails. Only this
    /// claim is touched, so a job finished or claimed again meanwhile stays as it is.
    pub async fn requeue(&self, c: &Claim) -> Result<bool> {
        if c.attempts >= 3 {
            return self
                .fail_job(
                    c,
                    JobState::Failed,
                    "interrupted three times (its worker stopped during each attempt)",
                )
                .await;
        }
        self.give_back(c, true).await
    }

    /// Hands a claim back to the queue without counting it (its worker stops gracefully);
    /// `false` when the job is no longer that claim's.
    pub async fn release(&self, c: &Claim) -> Result<bool> {
        self.give_back(c, false).await
    }

    /// Queues the claimed job again; its attempt stays counted or not.
    async fn give_back(&self, c: &Claim, counted: bool) -> Result<bool> {
        let sql = if counted {
            concat!(
                "UPDATE jobs SET state = 'queued', worker = NULL WHERE ",
                held!()
            )
        } else {
            concat!(
                "UPDATE jobs SET state = 'queued', worker = NULL, attempts = attempts - 1 WHERE ",
                held!()
            )
        };
        let done = on!(self, p => {
            sqlx::query(sql)
                .bind(&c.id)
                .bind(c.attempts)
                .bind(&c.worker)
                .execute(p)
                .await?
                .rows_affected()
                == 1
        });
        if done {
            self.announce_job(&c.id).await;
        }
        Ok(done)
    }

    /// Stage progress of a claim, which is also its heartbeat; says whether the claim still
    /// holds and whether a cancel was asked for.
    pub async fn set_progress(&self, c: &Claim, stage: &str, progress: f64) -> Result<Beat> {
        let cancel: Option<i64> = on!(self, p => {
            sqlx::query_scalar(concat!("UPDATE jobs SET stage = $4, progress = $5, heartbeat_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE ", held!(), " RETURNING cancel_requested"))
                .bind(&c.id)
                .bind(c.attempts)
                .bind(&c.worker)
                .bind(stage)
                .bind(progress)
                .fetch_optional(p)
                .await?
        });
        Ok(match cancel {
            None => Beat::Lost,
            Some(1) => Beat::Cancel,
            Some(_) => Beat::Go,
        })
    }

    /// Ends a claimed job in `state` (failed or cancelled) with the reason; `false` when the
    /// job is no longer that claim's (another worker took it over).
    pub async fn fail_job(&self, c: &Claim, state: JobState, error: &str) -> Result<bool> {
        on!(self, p => {
            let r = sqlx::query(concat!("UPDATE jobs SET state = $4, error = $5, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE ", held!()))
                .bind(&c.id)
                .bind(c.attempts)
                .bind(&c.worker)
                .bind(state.as_str())
                .bind(error)
                .execute(p)
                .await?;
            Ok(r.rows_affected() == 1)
        })
    }

    /// Wakes idle workers of every process: PostgreSQL `NOTIFY` (SQLite workers in other
    /// processes poll once a second). Best effort: a lost wake-up costs a poll interval.
    pub async fn announce_job(&self, id: &str) {
        if let Pool::Postgres(p) = &self.pool
            && let Err(e) = sqlx::query("SELECT pg_notify($1, $2)")
                .bind(JOBS_CHANNEL)
                .bind(id)
                .execute(p)
                .await
        {
            tracing::warn!(error = %e, "announcing a job failed");
        }
    }

    /// Calls `wake` whenever a job is announced (PostgreSQL `LISTEN`); returns at once on
    /// SQLite. Reconnects after a lost connection.
    pub async fn watch_jobs(&self, wake: impl Fn()) {
        let Pool::Postgres(pool) = &self.pool else {
            return;
        };
        loop {
            let listening = async {
                let mut l = sqlx::postgres::PgListener::connect_with(pool).await?;
                l.listen(JOBS_CHANNEL).await?;
                loop {
                    l.recv().await?;
                    wake();
                }
            };
            let ended: std::result::Result<std::convert::Infallible, sqlx::Error> = listening.await;
            let Err(e) = ended;
            tracing::warn!(error = %e, "listening for jobs failed; polling until it is back");
            wake();
            tokio::time::sleep(Duration::from_secs(5)).await;
        }
    }

    /// Cancels a queued job outright, or flags a running one; returns the new row.
    pub async fn request_cancel(&self, id: &str) -> Result<Option<JobRow>> {
        on!(self, p => {
        sqlx::query("UPDATE jobs SET state = 'cancelled', finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = $1 AND state = 'queued'").bind(id).execute(p).await?;
        sqlx::query("UPDATE jobs SET cancel_requested = 1 WHERE id = $1 AND state = 'running'")
            .bind(id)
            .execute(p)
            .await?;
        self.job(id).await
        })
    }

    /// Whether someone asked to cancel the job.
    pub async fn cancel_requested(&self, id: &str) -> Result<bool> {
        on!(self, p => {
        let v: Option<i64> = sqlx::query_scalar("SELECT cancel_requested FROM jobs WHERE id = $1")
            .bind(id)
            .fetch_optional(p)
            .await?;
        Ok(v == Some(1))
        })
    }

    /// Jobs per state (states without jobs left out).
    pub async fn job_counts(&self) -> Result<Vec<(JobState, i64)>> {
        let rows: Vec<(String, i64)> = on!(self, p => {
            sqlx::query_as("SELECT state, COUNT(*) FROM jobs GROUP BY state ORDER BY state")
                .fetch_all(p)
                .await?
        });
        rows.into_iter().map(|(s, n)| Ok((s.parse()?, n))).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{stores, tick, tls_plot};
    use super::*;

    /// A claim as a worker that lost the job would still hold it.
    fn stale(c: &Claim, attempts: i64, worker: Option<&str>) -> Claim {
        Claim {
            attempts,
            worker: worker.map(str::to_string),
            ..c.clone()
        }
    }

    #[tokio::test]
    async fn queue_claims_oldest_first_once() {
        for f in stores().await {
            let s = &f.store;
            let plot = tls_plot(s, "queue").await;
            let a = s.create_job(&plot.id, "default", None, None).await.unwrap();
            tick().await;
            let b = s
                .create_job(&plot.id, "default", None, Some("tok"))
                .await
                .unwrap();
            assert_eq!(a.state, JobState::Queued, "{}", s.backend());
            assert_eq!((a.attempts, b.submitted_by.as_deref()), (0, Some("tok")));
            let first = s.claim_next("w1").await.unwrap().expect("a queued job");
            assert_eq!(first.id, a.id, "{}: the oldest job first", s.backend());
            assert_eq!(first.state, JobState::Running);
            assert_eq!((first.attempts, first.worker.as_deref()), (1, Some("w1")));
            let second = s.claim_next("w2").await.unwrap().expect("the other job");
            assert_eq!(second.id, b.id);
            assert!(
                s.claim_next("w3").await.unwrap().is_none(),
                "{}",
                s.backend()
            );
            let claims = s.claims(3600).await.unwrap();
            assert_eq!(claims.len(), 2);
            assert!(
                claims.iter().all(|c| !c.stale),
                "{}: fresh heartbeats",
                s.backend()
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
            assert!(s.claims(0).await.unwrap().iter().all(|c| c.stale));
        }
    }

    #[tokio::test]
    async fn writes_are_fenced_by_the_claim() {
        for f in stores().await {
            let s = &f.store;
            let plot = tls_plot(s, "fenced").await;
            s.create_job(&plot.id, "default", None, None).await.unwrap();
            let job = s.claim_next("w1").await.unwrap().unwrap();
            let held = job.claim();
            assert_eq!(s.set_progress(&held, "dbh", 0.5).await.unwrap(), Beat::Go);
            let row = s.job(&job.id).await.unwrap().unwrap();
            assert_eq!((row.stage.as_deref(), row.progress), (Some("dbh"), 0.5));
            // A previous attempt and another worker write nothing.
            for old in [
                stale(&held, 0, Some("w1")),
                stale(&held, 1, Some("w2")),
                stale(&held, 1, None),
            ] {
                assert_eq!(
                    s.set_progress(&old, "ground", 0.9).await.unwrap(),
                    Beat::Lost,
                    "{}",
                    s.backend()
                );
                assert!(!s.fail_job(&old, JobState::Failed, "stale").await.unwrap());
                assert!(!s.requeue(&old).await.unwrap());
                assert!(!s.release(&old).await.unwrap());
            }
            let row = s.job(&job.id).await.unwrap().unwrap();
            assert_eq!(
                (row.state, row.stage.as_deref()),
                (JobState::Running, Some("dbh")),
                "{}",
                s.backend()
            );
            // Taken over: the first claim is lost, the new one holds.
            assert!(s.requeue(&held).await.unwrap());
            let again = s.claim_next("w2").await.unwrap().unwrap();
            assert_eq!(again.attempts, 2);
            assert_eq!(s.set_progress(&held, "dbh", 0.6).await.unwrap(), Beat::Lost);
            assert!(!s.fail_job(&held, JobState::Failed, "late").await.unwrap());
            assert!(
                s.fail_job(&again.claim(), JobState::Failed, "broken")
                    .await
                    .unwrap()
            );
            let row = s.job(&job.id).await.unwrap().unwrap();
            assert_eq!(
                (row.state, row.error.as_deref()),
                (JobState::Failed, Some("broken"))
            );
            assert!(row.finished_at.is_some());
        }
    }

    #[tokio::test]
    async fn requeue_counts_attempts_and_release_does_not() {
        for f in stores().await {
            let s = &f.store;
            let plot = tls_plot(s, "attempts").await;
            let id = s
                .create_job(&plot.id, "default", None, None)
                .await
                .unwrap()
                .id;
            let c = s.claim_next("w").await.unwrap().unwrap().claim();
            assert!(s.release(&c).await.unwrap());
            let row = s.job(&id).await.unwrap().unwrap();
            assert_eq!(
                (row.state, row.attempts, row.worker),
                (JobState::Queued, 0, None)
            );
            for attempt in 1..=3 {
                let c = s.claim_next("w").await.unwrap().unwrap().claim();
                assert_eq!(c.attempts, attempt, "{}", s.backend());
                assert!(s.requeue(&c).await.unwrap());
            }
            // The third interrupted attempt fails the job instead of queueing it again.
            let row = s.job(&id).await.unwrap().unwrap();
            assert_eq!(row.state, JobState::Failed, "{}", s.backend());
            assert!(row.error.unwrap().contains("three times"));
            assert!(s.claim_next("w").await.unwrap().is_none());
        }
    }

    #[tokio::test]
    async fn cancel_queued_at_once_running_at_its_beat() {
        for f in stores().await {
            let s = &f.store;
            let plot = tls_plot(s, "cancel").await;
            let queued = s.create_job(&plot.id, "default", None, None).await.unwrap();
            let row = s.request_cancel(&queued.id).await.unwrap().unwrap();
            assert_eq!(row.state, JobState::Cancelled, "{}", s.backend());
            assert!(row.finished_at.is_some());
            assert!(!s.cancel_requested(&queued.id).await.unwrap());
            s.create_job(&plot.id, "default", None, None).await.unwrap();
            let c = s.claim_next("w").await.unwrap().unwrap().claim();
            let row = s.request_cancel(&c.id).await.unwrap().unwrap();
            assert_eq!(row.state, JobState::Running, "{}", s.backend());
            assert!(s.cancel_requested(&c.id).await.unwrap());
            assert_eq!(
                s.set_progress(&c, "stems", 0.1).await.unwrap(),
                Beat::Cancel
            );
            assert!(
                s.fail_job(&c, JobState::Cancelled, "cancelled")
                    .await
                    .unwrap()
            );
            assert!(s.request_cancel("no-such-job").await.unwrap().is_none());
            assert!(!s.cancel_requested("no-such-job").await.unwrap());
        }
    }

    #[tokio::test]
    async fn list_filters_pages_and_counts() {
        for f in stores().await {
            let s = &f.store;
            let (p1, p2) = (tls_plot(s, "one").await, tls_plot(s, "two").await);
            let mut ids = Vec::new();
            for p in [&p1, &p1, &p2] {
                tick().await;
                ids.push(
                    s.create_job(
                        &p.id,
                        "default",
                        Some(&serde_json::json!({"dbh": {}})),
                        None,
                    )
                    .await
                    .unwrap()
                    .id,
                );
            }
            s.claim_next("w").await.unwrap().unwrap();
            let all: Vec<String> = s
                .jobs(None, None, 10, 0)
                .await
                .unwrap()
                .into_iter()
                .map(|j| j.id)
                .collect();
            assert_eq!(all, ids, "{}: in submission order", s.backend());
            let page: Vec<String> = s
                .jobs(None, None, 1, 1)
                .await
                .unwrap()
                .into_iter()
                .map(|j| j.id)
                .collect();
            assert_eq!(page, ids[1..2]);
            assert_eq!(s.jobs(Some(&p1.id), None, 10, 0).await.unwrap().len(), 2);
            let running = s.jobs(None, Some(JobState::Running), 10, 0).await.unwrap();
            assert_eq!(running.len(), 1);
            assert_eq!(running[0].id, ids[0]);
            assert_eq!(
                s.jobs(Some(&p2.id), Some(JobState::Queued), 10, 0)
                    .await
                    .unwrap()
                    .len(),
                1
            );
            assert_eq!(running[0].overrides_json.as_deref(), Some(r#"{"dbh":{}}"#));
            let counts = s.job_counts().await.unwrap();
            assert_eq!(
                counts,
                vec![(JobState::Queued, 2), (JobState::Running, 1)],
                "{}",
                s.backend()
            );
            assert!(
                s.create_job("no-such-plot", "default", None, None)
                    .await
                    .is_err(),
                "{}: a job needs its plot",
                s.backend()
            );
        }
    }

    #[test]
    fn states_round_trip_their_names() {
        for st in JobState::ALL {
            assert_eq!(st.as_str().parse::<JobState>().unwrap(), st);
        }
        assert!("done".parse::<JobState>().is_err());
        assert!(JobState::Cancelled.is_terminal() && !JobState::Running.is_terminal());
    }
}
