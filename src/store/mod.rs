//! Persistence in SQLite (the embedded default, WAL mode) or PostgreSQL (the shared store of a
//! deployment with many API nodes and workers), through sqlx's runtime API. Every query is
//! written once, with `$N` placeholders that both drivers take, and run by [`on!`] on whichever
//! pool the store holds. Every write that accepts data commits before the caller answers, so
//! nothing acknowledged is lost on a crash.
use std::str::FromStr;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use sqlx::postgres::{PgPool, PgPoolOptions};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};
use sqlx::{FromRow, Row};
use utoipa::ToSchema;

pub mod blobs;

use crate::error::{Error, Result};
use crate::io::html::Figures;
use crate::pipeline::{CurveRow, Output, PlotSummary, TreeQsm, TreeRow};
use crate::plot::PlotMeta;

/// What a run stores: an [`Output`](crate::pipeline::Output) without its rasters and point clouds.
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

/// The database: the only module that holds SQL.
#[derive(Clone)]
pub struct Store {
    pool: Pool,
}

#[derive(Clone)]
enum Pool {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// Runs `$body` with `$p` bound to the store's pool, once per driver: the same SQL, bound and
/// decoded by each (a type one driver cannot take fails to compile, not at run time).
macro_rules! on {
    ($store:expr, $p:ident => $body:block) => {
        match &$store.pool {
            Pool::Sqlite($p) => $body,
            Pool::Postgres($p) => $body,
        }
    };
}

/// The job `$1` as claimed by attempt `$2` of worker `$3`: every write after a claim is
/// fenced by it, so a worker whose job was taken over (even if the job was then handed back
/// and claimed again with the same attempt count) changes nothing.
macro_rules! held {
    () => {
        "id = $1 AND state = 'running' AND attempts = $2 AND COALESCE(worker, '') = COALESCE($3, '')"
    };
}

mod tiles;
pub use tiles::{TileClaim, TileRow};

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

/// A token as listed (never its secret).
#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct TokenRow {
    pub id: String,
    pub role: String,
    pub label: Option<String>,
    pub created_at: String,
    pub expires_at: Option<String>,
    pub revoked_at: Option<String>,
    pub last_used_at: Option<String>,
}

/// Who a valid bearer token is.
#[derive(Clone, Debug)]
pub struct Auth {
    pub token_id: String,
    pub role: Role,
}

/// One audit entry.
#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct AuditRow {
    pub id: i64,
    pub at: String,
    pub token_id: Option<String>,
    pub action: String,
    pub target: String,
    pub detail: Option<String>,
}

/// An unfinished (or just finished) resumable upload.
#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct UploadRow {
    pub id: String,
    pub plot_id: String,
    pub length: i64,
    pub received: i64,
    #[serde(skip)]
    pub path: String,
    pub filename: Option<String>,
    #[serde(skip)]
    pub token_id: Option<String>,
    pub created_at: String,
    pub expires_at: String,
    pub scan_id: Option<String>,
}

/// An expiry timestamp from a lifetime (`30d`, `12h`, `90m`) or a date (`2027-01-31`,
/// `2027-01-31T12:00:00Z`).
pub fn expiry_from(spec: &str) -> Result<String> {
    let s = spec.trim();
    let unit = |c: char| match c {
        'd' => Some(86_400),
        'h' => Some(3_600),
        'm' => Some(60),
        _ => None,
    };
    if let Some(secs) = s.chars().last().and_then(unit) {
        let n: u64 = s[..s.len() - 1].parse().map_err(|_| {
            Error::invalid(format!("expiry {s:?}: use e.g. 30d, 12h, 90m or a date"))
        })?;
        if n == 0 || n > 3650 * 86_400 / secs {
            return Err(Error::invalid(format!(
                "expiry {s:?} must lie between now and ten years ahead"
            )));
        }
        return Ok(timestamp(
            std::time::SystemTime::now() + std::time::Duration::from_secs(n * secs),
        ));
    }
    let date = s.get(..10).filter(|d| {
        d.len() == 10
            && d.as_bytes()[4] == b'-'
            && d.as_bytes()[7] == b'-'
            && d.chars().filter(|c| c.is_ascii_digit()).count() == 8
    });
    match date {
        Some(d) if s.len() == 10 => Ok(format!("{d}T00:00:00.000Z")),
        Some(_) if s.ends_with('Z') && s.len() >= 20 => Ok(s.to_string()),
        _ => Err(Error::invalid(format!(
            "expiry {s:?}: use e.g. 30d, 12h, 90m, 2027-01-31 or 2027-01-31T12:00:00Z"
        ))),
    }
}

/// SQLite's clock format, for timestamps computed in Rust.
pub(crate) fn timestamp(t: std::time::SystemTime) -> String {
    let secs = t
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.000Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Read,
    Submit,
    Admin,
}

impl FromStr for Role {
    type Err = Error;
    fn from_str(s: &str) -> Result<Role> {
        match s {
            "read" => Ok(Role::Read),
            "submit" => Ok(Role::Submit),
            "admin" => Ok(Role::Admin),
            _ => Err(Error::invalid(format!(
                "unknown role {s:?} (read, submit, admin)"
            ))),
        }
    }
}

impl Role {
    pub fn as_str(&self) -> &'static str {
        match self {
            Role::Read => "read",
            Role::Submit => "submit",
            Role::Admin => "admin",
        }
    }
}

#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct PlotRow {
    pub id: String,
    pub name: String,
    pub crs: String,
    pub sensor: String,
    pub kind: String,
    pub forest_type: Option<String>,
    pub area_ha: Option<f64>,
    #[serde(skip)]
    pub meta_json: String,
    pub created_at: String,
    /// State of the plot's latest job (`queued`, `running`, `succeeded`, …), in lists.
    #[sqlx(default)]
    pub last_job_state: Option<String>,
    /// Status and carbon stock (Mg C ha⁻¹) of its latest finished run, in lists.
    #[sqlx(default)]
    pub last_status: Option<String>,
    #[sqlx(default)]
    pub last_carbon_mg_ha: Option<f64>,
}

impl PlotRow {
    pub fn meta(&self) -> Result<PlotMeta> {
        Ok(serde_json::from_str(&self.meta_json)?)
    }
}

#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct ScanRow {
    pub id: String,
    pub plot_id: String,
    pub sha256: String,
    #[serde(skip)]
    pub path: String,
    pub bytes: i64,
    pub point_count: i64,
    #[schema(value_type = Object)]
    #[sqlx(json)]
    pub info_json: serde_json::Value,
    pub created_at: String,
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
    #[serde(skip)]
    pub cancel_requested: i64,
    /// The worker process that holds (or last held) the job: `host:pidns-pid`.
    pub worker: Option<String>,
}

#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct RunRow {
    pub job_id: String,
    pub plot_id: String,
    pub version: String,
    pub params_sha256: String,
    pub trees: i64,
    /// `ok`, `no_measurable_stems` or `dtm_failed`.
    pub status: String,
    /// Why the plot could not be measured.
    pub reason: Option<String>,
    /// Plot carbon (Mg C ha⁻¹); null unless `status` is `ok`.
    pub carbon_mg_ha: Option<f64>,
    pub created_at: String,
}

#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct StageRow {
    pub name: String,
    pub seconds: f64,
    pub points_in: i64,
    pub points_out: i64,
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

/// Filters of the plot list.
#[derive(Clone, Debug, Default)]
pub struct PlotFilter {
    pub forest_type: Option<String>,
    pub sensor: Option<String>,
    pub since: Option<String>,
    pub until: Option<String>,
    pub limit: i64,
    pub offset: i64,
}

/// The plot list's filter ($1 forest type, $2 sensor, $3 since, $4 until), shared by the page
/// and its count; a macro so the SQL stays a `&'static str`.
macro_rules! plot_filter {
    () => {
        "($1 IS NULL OR forest_type = $1) AND ($2 IS NULL OR sensor = $2) AND ($3 IS NULL OR created_at >= $3) AND ($4 IS NULL OR created_at <= $4)"
    };
}

pub(crate) fn new_id() -> String {
    uuid::Uuid::new_v4().to_string()
}

pub(crate) fn hash_token(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

impl Store {
    /// Opens (and migrates) the database at `url`: `postgres://…` or `postgresql://…` for
    /// PostgreSQL, anything else is an SQLite URL.
    pub async fn open(url: &str) -> Result<Store> {
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            return Store::open_postgres(url).await;
        }
        let opts = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .connect_with(opts)
            .await?;
        sqlx::migrate!("./migrations")
            .run(&pool)
            .await
            .map_err(|e| Error::Db(e.into()))?;
        Ok(Store {
            pool: Pool::Sqlite(pool),
        })
    }

    /// PostgreSQL: its own migrations (the same schema in its types, `migrations/postgres`),
    /// which sqlx serialises across processes starting at once with an advisory lock.
    async fn open_postgres(url: &str) -> Result<Store> {
        let pool = PgPoolOptions::new()
            .max_connections(8)
            .acquire_timeout(Duration::from_secs(30))
            .connect(url)
            .await?;
        sqlx::migrate!("./migrations/postgres")
            .run(&pool)
            .await
            .map_err(|e| Error::Db(e.into()))?;
        Ok(Store {
            pool: Pool::Postgres(pool),
        })
    }

    /// `sqlite` or `postgres`.
    pub fn backend(&self) -> &'static str {
        match self.pool {
            Pool::Sqlite(_) => "sqlite",
            Pool::Postgres(_) => "postgres",
        }
    }

    /// Liveness of the database (a trivial query).
    pub async fn ping(&self) -> Result<()> {
        on!(self, p => { sqlx::query("SELECT 1").execute(p).await?; });
        Ok(())
    }

    /// SQLite's own consistency check: `ok`, or what is broken. PostgreSQL checks its pages
    /// itself (checksums, WAL replay), so there a reachable server is `ok`.
    pub async fn integrity_check(&self) -> Result<String> {
        match &self.pool {
            Pool::Sqlite(p) => {
                let rows: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
                    .fetch_all(p)
                    .await?;
                Ok(rows.join("; "))
            }
            Pool::Postgres(_) => self.ping().await.map(|()| "ok".into()),
        }
    }

    /// Closes the pool (checkpoints SQLite's WAL).
    pub async fn close(&self) {
        on!(self, p => { p.close().await });
    }

    // --- tokens -------------------------------------------------------------------------

    /// Creates a token for `role`, valid until `expires_at` if given; returns its id and the
    /// secret (only the secret's hash is stored).
    pub async fn create_token(
        &self,
        role: Role,
        label: Option<&str>,
        expires_at: Option<&str>,
    ) -> Result<(String, String)> {
        on!(self, p => {
        let secret = format!(
            "tc_{}{}",
            uuid::Uuid::new_v4().simple(),
            uuid::Uuid::new_v4().simple()
        );
        let id = new_id();
        sqlx::query(
            "INSERT INTO tokens (id, hash, role, label, expires_at) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(&id)
        .bind(hash_token(&secret))
        .bind(role.as_str())
        .bind(label)
        .bind(expires_at)
        .execute(p)
        .await?;
        Ok((id, secret))
        })
    }

    /// The token behind a secret, if it exists, is not revoked and has not expired. Its
    /// last-used time is refreshed at most once a minute (reads must not turn into writes).
    pub async fn authenticate(&self, secret: &str) -> Result<Option<Auth>> {
        on!(self, p => {
        let row = sqlx::query(
            "SELECT id, role, last_used_at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now', '-60 seconds') OR last_used_at IS NULL FROM tokens \
             WHERE hash = $1 AND revoked_at IS NULL AND (expires_at IS NULL OR expires_at > strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))",
        )
        .bind(hash_token(secret))
        .fetch_optional(p)
        .await?;
        let Some(row) = row else { return Ok(None) };
        let (id, role, stale): (String, String, bool) = (row.get(0), row.get(1), row.get(2));
        if stale {
            // Best effort: a full disk must not lock every reader out.
            if let Err(e) = sqlx::query("UPDATE tokens SET last_used_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = $1").bind(&id).execute(p).await {
                tracing::warn!(error = %e, "could not record a token's last use");
            }
        }
        Ok(role.parse().ok().map(|role| Auth { token_id: id, role }))
        })
    }

    pub async fn tokens(&self) -> Result<Vec<TokenRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, TokenRow>("SELECT id, role, label, created_at, expires_at, revoked_at, last_used_at FROM tokens ORDER BY created_at, id").fetch_all(p).await?)
        })
    }

    /// Revokes a token at once; `false` when there is no such live token.
    pub async fn revoke_token(&self, id: &str) -> Result<bool> {
        on!(self, p => {
        let r = sqlx::query("UPDATE tokens SET revoked_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = $1 AND revoked_at IS NULL").bind(id).execute(p).await?;
        Ok(r.rows_affected() == 1)
        })
    }

    // --- audit --------------------------------------------------------------------------

    /// Records who did what.
    pub async fn audit(
        &self,
        token_id: Option<&str>,
        action: &str,
        target: &str,
        detail: Option<&str>,
    ) -> Result<()> {
        on!(self, p => {
        sqlx::query("INSERT INTO audit (token_id, action, target, detail) VALUES ($1, $2, $3, $4)")
            .bind(token_id)
            .bind(action)
            .bind(target)
            .bind(detail)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    /// The audit trail, newest first.
    pub async fn audit_log(&self, limit: i64, offset: i64) -> Result<Vec<AuditRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, AuditRow>("SELECT id, at, token_id, action, target, detail FROM audit ORDER BY id DESC LIMIT $1 OFFSET $2").bind(limit).bind(offset).fetch_all(p).await?)
        })
    }

    // --- plots --------------------------------------------------------------------------

    pub async fn insert_plot(&self, meta: &PlotMeta) -> Result<PlotRow> {
        on!(self, p => {
        let id = new_id();
        let area = meta.geometry.as_ref().map(|g| g.area_ha());
        let sensor = serde_json::to_value(meta.sensor)?
            .as_str()
            .unwrap_or("")
            .to_string();
        let kind = serde_json::to_value(meta.kind)?
            .as_str()
            .unwrap_or("")
            .to_string();
        sqlx::query("INSERT INTO plots (id, name, crs, sensor, kind, forest_type, area_ha, meta_json) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)")
            .bind(&id)
            .bind(&meta.name)
            .bind(&meta.crs)
            .bind(sensor)
            .bind(kind)
            .bind(meta.forest_type.map(|f| f.as_str()))
            .bind(area)
            .bind(serde_json::to_string(meta)?)
            .execute(p)
            .await?;
        self.plot(&id)
            .await?
            .ok_or_else(|| Error::internal("plot vanished after insert"))
        })
    }

    pub async fn plot(&self, id: &str) -> Result<Option<PlotRow>> {
        on!(self, p => {
        Ok(
            sqlx::query_as::<_, PlotRow>("SELECT * FROM plots WHERE id = $1")
                .bind(id)
                .fetch_optional(p)
                .await?,
        )
        })
    }

    pub async fn plots(&self, f: &PlotFilter) -> Result<(Vec<PlotRow>, i64)> {
        on!(self, p => {
        let rows = sqlx::query_as::<_, PlotRow>(concat!(
            "SELECT p.*, ",
            "(SELECT state FROM jobs j WHERE j.plot_id = p.id ORDER BY j.created_at DESC, j.id DESC LIMIT 1) AS last_job_state, ",
            "(SELECT status FROM runs r WHERE r.plot_id = p.id ORDER BY r.created_at DESC LIMIT 1) AS last_status, ",
            "(SELECT carbon_mg_ha FROM runs r WHERE r.plot_id = p.id ORDER BY r.created_at DESC LIMIT 1) AS last_carbon_mg_ha ",
            "FROM plots p WHERE ",
            plot_filter!(),
            " ORDER BY created_at, id LIMIT $5 OFFSET $6"
        ))
        .bind(&f.forest_type)
        .bind(&f.sensor)
        .bind(&f.since)
        .bind(&f.until)
        .bind(f.limit)
        .bind(f.offset)
        .fetch_all(p)
        .await?;
        let total: i64 =
            sqlx::query_scalar(concat!("SELECT COUNT(*) FROM plots WHERE ", plot_filter!()))
                .bind(&f.forest_type)
                .bind(&f.sensor)
                .bind(&f.since)
                .bind(&f.until)
                .fetch_one(p)
                .await?;
        Ok((rows, total))
        })
    }

    // --- scans --------------------------------------------------------------------------

    /// Records a scan; returns the existing row (and `false`) when these bytes were seen before.
    pub async fn insert_scan(
        &self,
        plot_id: &str,
        sha: &str,
        path: &str,
        bytes: i64,
        points: i64,
        info: &serde_json::Value,
    ) -> Result<(ScanRow, bool)> {
        on!(self, p => {
        let done = sqlx::query("INSERT INTO scans (id, plot_id, sha256, path, bytes, point_count, info_json) VALUES ($1, $2, $3, $4, $5, $6, $7) ON CONFLICT (plot_id, sha256) DO NOTHING")
            .bind(new_id())
            .bind(plot_id)
            .bind(sha)
            .bind(path)
            .bind(bytes)
            .bind(points)
            .bind(sqlx::types::Json(info))
            .execute(p)
            .await?;
        let row = self
            .scan_by_sha(plot_id, sha)
            .await?
            .ok_or_else(|| Error::internal("scan vanished after insert"))?;
        Ok((row, done.rows_affected() == 1))
        })
    }

    pub async fn scan_by_sha(&self, plot_id: &str, sha: &str) -> Result<Option<ScanRow>> {
        on!(self, p => {
        Ok(
            sqlx::query_as::<_, ScanRow>("SELECT * FROM scans WHERE plot_id = $1 AND sha256 = $2")
                .bind(plot_id)
                .bind(sha)
                .fetch_optional(p)
                .await?,
        )
        })
    }

    pub async fn scans(&self, plot_id: &str) -> Result<Vec<ScanRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, ScanRow>(
            "SELECT * FROM scans WHERE plot_id = $1 ORDER BY created_at, id",
        )
        .bind(plot_id)
        .fetch_all(p)
        .await?)
        })
    }

    // --- inventories --------------------------------------------------------------------

    pub async fn put_inventory(&self, plot_id: &str, csv: &str, trees: i64) -> Result<()> {
        on!(self, p => {
        sqlx::query("INSERT INTO inventories (plot_id, csv, trees) VALUES ($1, $2, $3) ON CONFLICT (plot_id) DO UPDATE SET csv = excluded.csv, trees = excluded.trees, uploaded_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')")
            .bind(plot_id)
            .bind(csv)
            .bind(trees)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    pub async fn put_wood_density(
        &self,
        plot_id: &str,
        csv: &str,
        sha: &str,
        taxa: i64,
    ) -> Result<()> {
        on!(self, p => {
        sqlx::query("INSERT INTO plot_wood_density (plot_id, csv, sha256, taxa) VALUES ($1, $2, $3, $4) ON CONFLICT (plot_id) DO UPDATE SET csv = excluded.csv, sha256 = excluded.sha256, taxa = excluded.taxa, uploaded_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')")
            .bind(plot_id)
            .bind(csv)
            .bind(sha)
            .bind(taxa)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    pub async fn wood_density(&self, plot_id: &str) -> Result<Option<String>> {
        on!(self, p => {
        Ok(
            sqlx::query_scalar("SELECT csv FROM plot_wood_density WHERE plot_id = $1")
                .bind(plot_id)
                .fetch_optional(p)
                .await?,
        )
        })
    }

    pub async fn inventory(&self, plot_id: &str) -> Result<Option<String>> {
        on!(self, p => {
        Ok(
            sqlx::query_scalar("SELECT csv FROM inventories WHERE plot_id = $1")
                .bind(plot_id)
                .fetch_optional(p)
                .await?,
        )
        })
    }

    // --- jobs ---------------------------------------------------------------------------

    pub async fn create_job(
        &self,
        plot_id: &str,
        overrides: Option<&serde_json::Value>,
        submitted_by: Option<&str>,
    ) -> Result<JobRow> {
        let id = new_id();
        on!(self, p => {
        sqlx::query("INSERT INTO jobs (id, plot_id, state, overrides_json, submitted_by) VALUES ($1, $2, 'queued', $3, $4)")
            .bind(&id)
            .bind(plot_id)
            .bind(overrides.map(|o| o.to_string()))
            .bind(submitted_by)
            .execute(p)
            .await?;
        });
        self.announce_job(&id).await;
        self.job(&id)
            .await?
            .ok_or_else(|| Error::internal("job vanished after insert"))
    }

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

    pub async fn cancel_requested(&self, id: &str) -> Result<bool> {
        on!(self, p => {
        let v: Option<i64> = sqlx::query_scalar("SELECT cancel_requested FROM jobs WHERE id = $1")
            .bind(id)
            .fetch_optional(p)
            .await?;
        Ok(v == Some(1))
        })
    }

    /// Stores a run's results and marks the job succeeded, in one transaction. Every stored
    /// JSON document is read back first: a value that would not survive (a non-finite number
    /// turned `null`) fails the job instead of breaking every result route later.
    ///
    /// The job's row is updated first, for this claim only (`job.attempts` by `job.worker`): when another
    /// worker took the job over meanwhile, nothing is stored and the answer is `false`. On
    /// PostgreSQL that update also locks the row until the commit, so two workers finishing
    /// the same job at once store one run.
    pub async fn finish_job(&self, job: &JobRow, out: &RunResult) -> Result<bool> {
        let s = &out.summary;
        let summary_json = serde_json::to_string(s)?;
        serde_json::from_str::<PlotSummary>(&summary_json).map_err(|e| {
            Error::internal(format!(
                "the run's summary does not survive storage ({e}); a non-finite number?"
            ))
        })?;
        let tree_json: Vec<String> = out
            .trees
            .iter()
            .map(serde_json::to_string)
            .collect::<std::result::Result<_, _>>()?;
        for (t, j) in out.trees.iter().zip(&tree_json) {
            serde_json::from_str::<TreeRow>(j).map_err(|e| {
                Error::internal(format!(
                    "tree {} does not survive storage ({e}); a non-finite number?",
                    t.tree_id
                ))
            })?;
        }
        on!(self, p => {
        let mut tx = p.begin().await?;
        let claimed = sqlx::query(concat!("UPDATE jobs SET state = 'succeeded', stage = 'done', progress = 1, error = NULL, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE ", held!()))
            .bind(&job.id)
            .bind(job.attempts)
            .bind(&job.worker)
            .execute(&mut *tx)
            .await?;
        if claimed.rows_affected() != 1 {
            return Ok(false);
        }
        sqlx::query("INSERT INTO runs (job_id, plot_id, version, params_sha256, summary_json, trees, status, reason, carbon_mg_ha) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)")
            .bind(&job.id)
            .bind(&job.plot_id)
            .bind(&s.provenance.version)
            .bind(&s.provenance.params_sha256)
            .bind(&summary_json)
            .bind(out.trees.len() as i64)
            .bind(s.status.as_str())
            .bind(&s.reason)
            .bind(s.carbon.as_ref().map(|c| c.carbon_mg_ha.mean).filter(|v| v.is_finite()))
            .execute(&mut *tx)
            .await?;
        for (t, row_json) in out.trees.iter().zip(&tree_json) {
            sqlx::query("INSERT INTO trees (job_id, tree_id, x, y, dbh_cm, height_m, carbon_kg, flags, row_json) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)")
                .bind(&job.id)
                .bind(t.tree_id as i64)
                .bind(t.x)
                .bind(t.y)
                .bind(t.dbh_cm)
                .bind(t.height_m)
                .bind(t.carbon.carbon_kg)
                .bind(crate::pipeline::Flag::join(&t.flags))
                .bind(row_json)
                .execute(&mut *tx)
                .await?;
        }
        for q in &out.qsm {
            sqlx::query(
                "INSERT INTO qsm (job_id, tree_id, cylinders, cylinders_json) VALUES ($1, $2, $3, $4)",
            )
            .bind(&job.id)
            .bind(q.tree_id as i64)
            .bind(q.cylinders.len() as i64)
            .bind(serde_json::to_string(&q.cylinders)?)
            .execute(&mut *tx)
            .await?;
        }
        for c in &out.curves {
            sqlx::query("INSERT INTO stem_curves (job_id, tree_id, height_m, diameter_cm, fit_rmse_cm, arc_deg, n_points, taper_cm, flags) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9) ON CONFLICT (job_id, tree_id, height_m) DO UPDATE SET diameter_cm = excluded.diameter_cm, fit_rmse_cm = excluded.fit_rmse_cm, arc_deg = excluded.arc_deg, n_points = excluded.n_points, taper_cm = excluded.taper_cm, flags = excluded.flags")
                .bind(&job.id)
                .bind(c.tree_id as i64)
                .bind(c.height_m)
                .bind(c.diameter_cm)
                .bind(c.fit_rmse_cm)
                .bind(c.arc_deg)
                .bind(c.n_points as i64)
                .bind(c.taper_cm)
                .bind(crate::io::tables::section_flags(&c.flags))
                .execute(&mut *tx)
                .await?;
        }
        sqlx::query("INSERT INTO figures (job_id, json) VALUES ($1, $2)")
            .bind(&job.id)
            .bind(serde_json::to_string(&out.figures)?)
            .execute(&mut *tx)
            .await?;
        // A plot in tiles runs each stage once per tile: its row sums them (the summary keeps
        // each).
        for st in &s.stages {
            sqlx::query("INSERT INTO stages (job_id, name, seconds, points_in, points_out, metrics_json) VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (job_id, name) DO UPDATE SET seconds = stages.seconds + excluded.seconds, points_in = stages.points_in + excluded.points_in, points_out = stages.points_out + excluded.points_out, metrics_json = excluded.metrics_json")
                .bind(&job.id)
                .bind(&st.name)
                .bind(st.seconds)
                .bind(st.points_in as i64)
                .bind(st.points_out as i64)
                .bind(st.metrics.to_string())
                .execute(&mut *tx)
                .await?;
        }
        crate::fault::point_async("store.before_commit").await;
        tx.commit().await?;
        Ok(true)
        })
    }

    // --- results ------------------------------------------------------------------------

    /// The run of `job_id`, or the plot's latest run.
    pub async fn run(
        &self,
        plot_id: &str,
        job_id: Option<&str>,
    ) -> Result<Option<(RunRow, PlotSummary)>> {
        on!(self, p => {
        let row = sqlx::query("SELECT job_id, plot_id, version, params_sha256, trees, status, reason, carbon_mg_ha, created_at, summary_json FROM runs WHERE plot_id = $1 AND ($2 IS NULL OR job_id = $2) ORDER BY created_at DESC, job_id DESC LIMIT 1")
            .bind(plot_id)
            .bind(job_id)
            .fetch_optional(p)
            .await?;
        let Some(row) = row else { return Ok(None) };
        let summary: PlotSummary = serde_json::from_str(row.get::<&str, _>("summary_json"))?;
        Ok(Some((RunRow::from_row(&row)?, summary)))
        })
    }

    pub async fn runs(&self, plot_id: &str) -> Result<Vec<RunRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, RunRow>("SELECT job_id, plot_id, version, params_sha256, trees, status, reason, carbon_mg_ha, created_at FROM runs WHERE plot_id = $1 ORDER BY created_at, job_id").bind(plot_id).fetch_all(p).await?)
        })
    }

    pub async fn trees(&self, job_id: &str) -> Result<Vec<TreeRow>> {
        on!(self, p => {
        let rows: Vec<String> =
            sqlx::query_scalar("SELECT row_json FROM trees WHERE job_id = $1 ORDER BY tree_id")
                .bind(job_id)
                .fetch_all(p)
                .await?;
        rows.iter()
            .map(|r| serde_json::from_str(r).map_err(Error::from))
            .collect()
        })
    }

    /// One tree of a run with its cylinders (`None` when the run has no such tree).
    pub async fn tree_qsm(
        &self,
        job_id: &str,
        tree_id: u32,
    ) -> Result<Option<(TreeRow, Vec<crate::pipeline::qsm::Cylinder>)>> {
        on!(self, p => {
        let row: Option<String> =
            sqlx::query_scalar("SELECT row_json FROM trees WHERE job_id = $1 AND tree_id = $2")
                .bind(job_id)
                .bind(tree_id as i64)
                .fetch_optional(p)
                .await?;
        let Some(row) = row else { return Ok(None) };
        let cyl: Option<String> =
            sqlx::query_scalar("SELECT cylinders_json FROM qsm WHERE job_id = $1 AND tree_id = $2")
                .bind(job_id)
                .bind(tree_id as i64)
                .fetch_optional(p)
                .await?;
        let cylinders = match cyl {
            Some(c) => serde_json::from_str(&c)?,
            None => Vec::new(),
        };
        Ok(Some((serde_json::from_str(&row)?, cylinders)))
        })
    }

    /// What a run's report draws beyond the tables (empty for runs stored before reports).
    pub async fn figures(&self, job_id: &str) -> Result<crate::io::html::Figures> {
        on!(self, p => {
        let row: Option<(String,)> = sqlx::query_as("SELECT json FROM figures WHERE job_id = $1")
            .bind(job_id)
            .fetch_optional(p)
            .await?;
        Ok(match row {
            Some((j,)) => serde_json::from_str(&j)?,
            None => Default::default(),
        })
        })
    }

    pub async fn curves(&self, job_id: &str) -> Result<Vec<CurveRow>> {
        on!(self, p => {
        let rows = sqlx::query("SELECT tree_id, height_m, diameter_cm, fit_rmse_cm, arc_deg, n_points, taper_cm, flags FROM stem_curves WHERE job_id = $1 ORDER BY tree_id, height_m").bind(job_id).fetch_all(p).await?;
        Ok(rows
            .iter()
            .map(|r| CurveRow {
                tree_id: r.get::<i64, _>(0) as u32,
                height_m: r.get(1),
                diameter_cm: r.get(2),
                fit_rmse_cm: r.get(3),
                arc_deg: r.get(4),
                n_points: r.get::<i64, _>(5) as usize,
                taper_cm: r.get(6),
                flags: r
                    .get::<String, _>(7)
                    .split('|')
                    .filter_map(crate::pipeline::dbh::SectionFlag::parse)
                    .collect(),
            })
            .collect())
        })
    }

    pub async fn stages(&self, job_id: &str) -> Result<Vec<StageRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, StageRow>("SELECT name, seconds, points_in, points_out FROM stages WHERE job_id = $1 ORDER BY rowid").bind(job_id).fetch_all(p).await?)
        })
    }

    // --- resumable uploads --------------------------------------------------------------

    /// Records a new upload of `length` bytes whose data go to `path`.
    pub async fn create_upload(
        &self,
        plot_id: &str,
        length: i64,
        path: &str,
        filename: Option<&str>,
        token_id: Option<&str>,
        expires_at: &str,
    ) -> Result<UploadRow> {
        on!(self, p => {
        let id = uuid::Uuid::new_v4().simple().to_string();
        sqlx::query("INSERT INTO uploads (id, plot_id, length, path, filename, token_id, expires_at) VALUES ($1, $2, $3, $4, $5, $6, $7)")
            .bind(&id)
            .bind(plot_id)
            .bind(length)
            .bind(path)
            .bind(filename)
            .bind(token_id)
            .bind(expires_at)
            .execute(p)
            .await?;
        self.upload(&id)
            .await?
            .ok_or_else(|| Error::internal("upload vanished after insert"))
        })
    }

    pub async fn upload(&self, id: &str) -> Result<Option<UploadRow>> {
        on!(self, p => {
        Ok(
            sqlx::query_as::<_, UploadRow>("SELECT * FROM uploads WHERE id = $1")
                .bind(id)
                .fetch_optional(p)
                .await?,
        )
        })
    }

    /// Bytes durably received.
    pub async fn set_received(&self, id: &str, received: i64) -> Result<()> {
        on!(self, p => {
        sqlx::query("UPDATE uploads SET received = $1 WHERE id = $2")
            .bind(received)
            .bind(id)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    /// Moves the upload's offset from `from` to `to`; `false` when it is no longer `from`
    /// (another API node stored a chunk there meanwhile).
    pub async fn advance_received(&self, id: &str, from: i64, to: i64) -> Result<bool> {
        on!(self, p => {
        let r = sqlx::query("UPDATE uploads SET received = $1 WHERE id = $2 AND received = $3")
            .bind(to)
            .bind(id)
            .bind(from)
            .execute(p)
            .await?;
        Ok(r.rows_affected() == 1)
        })
    }

    /// The upload became this scan.
    pub async fn complete_upload(&self, id: &str, scan_id: &str) -> Result<()> {
        on!(self, p => {
        sqlx::query("UPDATE uploads SET scan_id = $1, received = length WHERE id = $2")
            .bind(scan_id)
            .bind(id)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    pub async fn delete_upload(&self, id: &str) -> Result<()> {
        on!(self, p => {
        sqlx::query("DELETE FROM uploads WHERE id = $1")
            .bind(id)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    /// Uploads past their expiry (finished ones too: their record has served its purpose).
    pub async fn expired_uploads(&self) -> Result<Vec<UploadRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, UploadRow>(
            "SELECT * FROM uploads WHERE expires_at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now')",
        )
        .fetch_all(p)
        .await?)
        })
    }

    /// Data files of uploads still in progress.
    pub async fn open_upload_paths(&self) -> Result<Vec<String>> {
        on!(self, p => {
        Ok(
            sqlx::query_scalar("SELECT path FROM uploads WHERE scan_id IS NULL")
                .fetch_all(p)
                .await?,
        )
        })
    }

    // --- metrics ------------------------------------------------------------------------

    pub async fn job_counts(&self) -> Result<Vec<(JobState, i64)>> {
        let rows: Vec<(String, i64)> = on!(self, p => {
            sqlx::query_as("SELECT state, COUNT(*) FROM jobs GROUP BY state ORDER BY state")
                .fetch_all(p)
                .await?
        });
        rows.into_iter().map(|(s, n)| Ok((s.parse()?, n))).collect()
    }

    /// Per stage: runs, total seconds, total input points.
    pub async fn stage_totals(&self) -> Result<Vec<(String, i64, f64, i64)>> {
        on!(self, p => {
        let rows = sqlx::query("SELECT name, COUNT(*), SUM(seconds), CAST(SUM(points_in) AS BIGINT) FROM stages GROUP BY name ORDER BY name").fetch_all(p).await?;
        Ok(rows
            .iter()
            .map(|r| (r.get(0), r.get(1), r.get(2), r.get(3)))
            .collect())
        })
    }
}
