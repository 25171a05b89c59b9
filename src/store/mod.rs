//! SQLite persistence (sqlx runtime API, WAL mode). Every write that accepts data commits
//! before the caller answers, so nothing acknowledged is lost on a crash.
use std::str::FromStr;
use std::time::Duration;

use serde::Serialize;
use sha2::{Digest, Sha256};
use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous};
use sqlx::{FromRow, Row};
use utoipa::ToSchema;

use crate::error::{Error, Result};
use crate::pipeline::{CurveRow, Output, PlotSummary, TreeRow};
use crate::plot::PlotMeta;

#[derive(Clone)]
pub struct Store {
    pub pool: SqlitePool,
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
            _ => Err(Error::invalid(format!("unknown role {s:?} (read, submit, admin)"))),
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

#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct JobRow {
    pub id: String,
    pub plot_id: String,
    pub state: String,
    #[serde(skip)]
    pub overrides_json: Option<String>,
    pub stage: Option<String>,
    pub progress: f64,
    pub error: Option<String>,
    pub attempts: i64,
    pub created_at: String,
    pub started_at: Option<String>,
    pub finished_at: Option<String>,
}

#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct RunRow {
    pub job_id: String,
    pub plot_id: String,
    pub version: String,
    pub params_sha256: String,
    pub trees: i64,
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

/// The plot list's filter (?1 forest type, ?2 sensor, ?3 since, ?4 until), shared by the page
/// and its count; a macro so the SQL stays a `&'static str`.
macro_rules! plot_filter {
    () => {
        "(?1 IS NULL OR forest_type = ?1) AND (?2 IS NULL OR sensor = ?2) AND (?3 IS NULL OR created_at >= ?3) AND (?4 IS NULL OR created_at <= ?4)"
    };
}

pub fn new_id() -> String {
    uuid::Uuid::new_v4().to_string()
}

pub fn hash_token(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

impl Store {
    pub async fn open(url: &str) -> Result<Store> {
        let opts = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new().max_connections(8).connect_with(opts).await?;
        sqlx::migrate!("./migrations").run(&pool).await.map_err(|e| Error::Db(e.into()))?;
        Ok(Store { pool })
    }

    // --- tokens -------------------------------------------------------------------------

    /// Creates a token for `role`; returns the secret (only its hash is stored).
    pub async fn create_token(&self, role: Role, label: Option<&str>) -> Result<String> {
        let secret = format!("tc_{}{}", uuid::Uuid::new_v4().simple(), uuid::Uuid::new_v4().simple());
        sqlx::query("INSERT INTO tokens (id, hash, role, label) VALUES (?, ?, ?, ?)")
            .bind(new_id())
            .bind(hash_token(&secret))
            .bind(role.as_str())
            .bind(label)
            .execute(&self.pool)
            .await?;
        Ok(secret)
    }

    pub async fn role_of(&self, token: &str) -> Result<Option<Role>> {
        let row = sqlx::query("SELECT role FROM tokens WHERE hash = ?").bind(hash_token(token)).fetch_optional(&self.pool).await?;
        Ok(row.and_then(|r| r.get::<String, _>(0).parse().ok()))
    }

    // --- plots --------------------------------------------------------------------------

    pub async fn insert_plot(&self, meta: &PlotMeta) -> Result<PlotRow> {
        let id = new_id();
        let area = meta.geometry.as_ref().map(|g| g.area_ha());
        let sensor = serde_json::to_value(meta.sensor)?.as_str().unwrap_or("").to_string();
        let kind = serde_json::to_value(meta.kind)?.as_str().unwrap_or("").to_string();
        sqlx::query("INSERT INTO plots (id, name, crs, sensor, kind, forest_type, area_ha, meta_json) VALUES (?, ?, ?, ?, ?, ?, ?, ?)")
            .bind(&id)
            .bind(&meta.name)
            .bind(&meta.crs)
            .bind(sensor)
            .bind(kind)
            .bind(&meta.forest_type)
            .bind(area)
            .bind(serde_json::to_string(meta)?)
            .execute(&self.pool)
            .await?;
        self.plot(&id).await?.ok_or_else(|| Error::invalid("plot vanished"))
    }

    pub async fn plot(&self, id: &str) -> Result<Option<PlotRow>> {
        Ok(sqlx::query_as::<_, PlotRow>("SELECT * FROM plots WHERE id = ?").bind(id).fetch_optional(&self.pool).await?)
    }

    pub async fn plots(&self, f: &PlotFilter) -> Result<(Vec<PlotRow>, i64)> {
        let rows = sqlx::query_as::<_, PlotRow>(
            concat!("SELECT * FROM plots WHERE ", plot_filter!(), " ORDER BY created_at, id LIMIT ?5 OFFSET ?6"),
        )
        .bind(&f.forest_type)
        .bind(&f.sensor)
        .bind(&f.since)
        .bind(&f.until)
        .bind(f.limit)
        .bind(f.offset)
        .fetch_all(&self.pool)
        .await?;
        let total: i64 = sqlx::query_scalar(
            concat!("SELECT COUNT(*) FROM plots WHERE ", plot_filter!()),
        )
        .bind(&f.forest_type)
        .bind(&f.sensor)
        .bind(&f.since)
        .bind(&f.until)
        .fetch_one(&self.pool)
        .await?;
        Ok((rows, total))
    }

    // --- scans --------------------------------------------------------------------------

    /// Records a scan; returns the existing row (and `false`) when these bytes were seen before.
    pub async fn insert_scan(&self, plot_id: &str, sha: &str, path: &str, bytes: i64, points: i64, info: &serde_json::Value) -> Result<(ScanRow, bool)> {
        let done = sqlx::query("INSERT INTO scans (id, plot_id, sha256, path, bytes, point_count, info_json) VALUES (?, ?, ?, ?, ?, ?, ?) ON CONFLICT (plot_id, sha256) DO NOTHING")
            .bind(new_id())
            .bind(plot_id)
            .bind(sha)
            .bind(path)
            .bind(bytes)
            .bind(points)
            .bind(info.to_string())
            .execute(&self.pool)
            .await?;
        let row = self.scan_by_sha(plot_id, sha).await?.ok_or_else(|| Error::invalid("scan vanished"))?;
        Ok((row, done.rows_affected() == 1))
    }

    pub async fn scan_by_sha(&self, plot_id: &str, sha: &str) -> Result<Option<ScanRow>> {
        Ok(sqlx::query_as::<_, ScanRow>("SELECT * FROM scans WHERE plot_id = ? AND sha256 = ?").bind(plot_id).bind(sha).fetch_optional(&self.pool).await?)
    }

    pub async fn scans(&self, plot_id: &str) -> Result<Vec<ScanRow>> {
        Ok(sqlx::query_as::<_, ScanRow>("SELECT * FROM scans WHERE plot_id = ? ORDER BY created_at, id").bind(plot_id).fetch_all(&self.pool).await?)
    }

    // --- inventories --------------------------------------------------------------------

    pub async fn put_inventory(&self, plot_id: &str, csv: &str, trees: i64) -> Result<()> {
        sqlx::query("INSERT INTO inventories (plot_id, csv, trees) VALUES (?, ?, ?) ON CONFLICT (plot_id) DO UPDATE SET csv = excluded.csv, trees = excluded.trees, uploaded_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')")
            .bind(plot_id)
            .bind(csv)
            .bind(trees)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn put_wood_density(&self, plot_id: &str, csv: &str, sha: &str, taxa: i64) -> Result<()> {
        sqlx::query("INSERT INTO plot_wood_density (plot_id, csv, sha256, taxa) VALUES (?, ?, ?, ?) ON CONFLICT (plot_id) DO UPDATE SET csv = excluded.csv, sha256 = excluded.sha256, taxa = excluded.taxa, uploaded_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')")
            .bind(plot_id)
            .bind(csv)
            .bind(sha)
            .bind(taxa)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn wood_density(&self, plot_id: &str) -> Result<Option<String>> {
        Ok(sqlx::query_scalar("SELECT csv FROM plot_wood_density WHERE plot_id = ?").bind(plot_id).fetch_optional(&self.pool).await?)
    }

    pub async fn inventory(&self, plot_id: &str) -> Result<Option<String>> {
        Ok(sqlx::query_scalar("SELECT csv FROM inventories WHERE plot_id = ?").bind(plot_id).fetch_optional(&self.pool).await?)
    }

    // --- jobs ---------------------------------------------------------------------------

    pub async fn create_job(&self, plot_id: &str, overrides: Option<&serde_json::Value>) -> Result<JobRow> {
        let id = new_id();
        sqlx::query("INSERT INTO jobs (id, plot_id, state, overrides_json) VALUES (?, ?, 'queued', ?)")
            .bind(&id)
            .bind(plot_id)
            .bind(overrides.map(|o| o.to_string()))
            .execute(&self.pool)
            .await?;
        self.job(&id).await?.ok_or_else(|| Error::invalid("job vanished"))
    }

    pub async fn job(&self, id: &str) -> Result<Option<JobRow>> {
        Ok(sqlx::query_as::<_, JobRow>("SELECT * FROM jobs WHERE id = ?").bind(id).fetch_optional(&self.pool).await?)
    }

    pub async fn jobs(&self, plot_id: Option<&str>, state: Option<&str>, limit: i64, offset: i64) -> Result<Vec<JobRow>> {
        Ok(sqlx::query_as::<_, JobRow>("SELECT * FROM jobs WHERE (?1 IS NULL OR plot_id = ?1) AND (?2 IS NULL OR state = ?2) ORDER BY created_at, id LIMIT ?3 OFFSET ?4")
            .bind(plot_id)
            .bind(state)
            .bind(limit)
            .bind(offset)
            .fetch_all(&self.pool)
            .await?)
    }

    /// Atomically moves the oldest queued job to `running`.
    pub async fn claim_next(&self) -> Result<Option<JobRow>> {
        Ok(sqlx::query_as::<_, JobRow>(
            "UPDATE jobs SET state = 'running', attempts = attempts + 1, started_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now'), stage = NULL, progress = 0 \
             WHERE id = (SELECT id FROM jobs WHERE state = 'queued' ORDER BY created_at, id LIMIT 1) AND state = 'queued' RETURNING *",
        )
        .fetch_optional(&self.pool)
        .await?)
    }

    /// At start-up: jobs a dead process left `running` go back to the queue (or fail after
    /// three attempts, so a job that crashes the process cannot loop forever).
    pub async fn requeue_orphans(&self) -> Result<u64> {
        sqlx::query("UPDATE jobs SET state = 'failed', error = 'interrupted three times', finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE state = 'running' AND attempts >= 3")
            .execute(&self.pool)
            .await?;
        let r = sqlx::query("UPDATE jobs SET state = 'queued' WHERE state = 'running'").execute(&self.pool).await?;
        Ok(r.rows_affected())
    }

    pub async fn set_progress(&self, id: &str, stage: &str, progress: f64) -> Result<()> {
        sqlx::query("UPDATE jobs SET stage = ?, progress = ? WHERE id = ? AND state = 'running'").bind(stage).bind(progress).bind(id).execute(&self.pool).await?;
        Ok(())
    }

    pub async fn fail_job(&self, id: &str, state: &str, error: &str) -> Result<()> {
        sqlx::query("UPDATE jobs SET state = ?, error = ?, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?").bind(state).bind(error).bind(id).execute(&self.pool).await?;
        Ok(())
    }

    /// Cancels a queued job outright, or flags a running one; returns the new row.
    pub async fn request_cancel(&self, id: &str) -> Result<Option<JobRow>> {
        sqlx::query("UPDATE jobs SET state = 'cancelled', finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ? AND state = 'queued'").bind(id).execute(&self.pool).await?;
        sqlx::query("UPDATE jobs SET cancel_requested = 1 WHERE id = ? AND state = 'running'").bind(id).execute(&self.pool).await?;
        self.job(id).await
    }

    pub async fn cancel_requested(&self, id: &str) -> Result<bool> {
        let v: Option<i64> = sqlx::query_scalar("SELECT cancel_requested FROM jobs WHERE id = ?").bind(id).fetch_optional(&self.pool).await?;
        Ok(v == Some(1))
    }

    /// Stores a run's results and marks the job succeeded, in one transaction.
    pub async fn finish_job(&self, job: &JobRow, out: &Output) -> Result<()> {
        let mut tx = self.pool.begin().await?;
        let s = &out.summary;
        sqlx::query("INSERT INTO runs (job_id, plot_id, version, params_sha256, summary_json, trees, carbon_mg_ha) VALUES (?, ?, ?, ?, ?, ?, ?)")
            .bind(&job.id)
            .bind(&job.plot_id)
            .bind(&s.provenance.version)
            .bind(&s.provenance.params_sha256)
            .bind(serde_json::to_string(s)?)
            .bind(out.trees.len() as i64)
            .bind(Some(s.carbon.carbon_mg_ha.mean).filter(|v| v.is_finite()))
            .execute(&mut *tx)
            .await?;
        for t in &out.trees {
            sqlx::query("INSERT INTO trees (job_id, tree_id, x, y, dbh_cm, height_m, carbon_kg, flags, row_json) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)")
                .bind(&job.id)
                .bind(t.tree_id as i64)
                .bind(t.x)
                .bind(t.y)
                .bind(t.dbh_cm)
                .bind(t.height_m)
                .bind(t.carbon.carbon_kg)
                .bind(&t.flags)
                .bind(serde_json::to_string(t)?)
                .execute(&mut *tx)
                .await?;
        }
        for q in &out.qsm {
            sqlx::query("INSERT INTO qsm (job_id, tree_id, cylinders, cylinders_json) VALUES (?, ?, ?, ?)")
                .bind(&job.id)
                .bind(q.tree_id as i64)
                .bind(q.cylinders.len() as i64)
                .bind(serde_json::to_string(&q.cylinders)?)
                .execute(&mut *tx)
                .await?;
        }
        for c in &out.curves {
            sqlx::query("INSERT OR REPLACE INTO stem_curves (job_id, tree_id, height_m, diameter_cm, fit_rmse_cm, arc_deg) VALUES (?, ?, ?, ?, ?, ?)")
                .bind(&job.id)
                .bind(c.tree_id as i64)
                .bind(c.height_m)
                .bind(c.diameter_cm)
                .bind(c.fit_rmse_cm)
                .bind(c.arc_deg)
                .execute(&mut *tx)
                .await?;
        }
        for st in &s.stages {
            sqlx::query("INSERT OR REPLACE INTO stages (job_id, name, seconds, points_in, points_out, metrics_json) VALUES (?, ?, ?, ?, ?, ?)")
                .bind(&job.id)
                .bind(&st.name)
                .bind(st.seconds)
                .bind(st.points_in as i64)
                .bind(st.points_out as i64)
                .bind(st.metrics.to_string())
                .execute(&mut *tx)
                .await?;
        }
        sqlx::query("UPDATE jobs SET state = 'succeeded', stage = 'done', progress = 1, error = NULL, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = ?")
            .bind(&job.id)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    // --- results ------------------------------------------------------------------------

    /// The run of `job_id`, or the plot's latest run.
    pub async fn run(&self, plot_id: &str, job_id: Option<&str>) -> Result<Option<(RunRow, PlotSummary)>> {
        let row = sqlx::query("SELECT job_id, plot_id, version, params_sha256, trees, carbon_mg_ha, created_at, summary_json FROM runs WHERE plot_id = ?1 AND (?2 IS NULL OR job_id = ?2) ORDER BY created_at DESC, job_id DESC LIMIT 1")
            .bind(plot_id)
            .bind(job_id)
            .fetch_optional(&self.pool)
            .await?;
        let Some(row) = row else { return Ok(None) };
        let summary: PlotSummary = serde_json::from_str(row.get::<&str, _>("summary_json"))?;
        Ok(Some((RunRow::from_row(&row)?, summary)))
    }

    pub async fn runs(&self, plot_id: &str) -> Result<Vec<RunRow>> {
        Ok(sqlx::query_as::<_, RunRow>("SELECT job_id, plot_id, version, params_sha256, trees, carbon_mg_ha, created_at FROM runs WHERE plot_id = ? ORDER BY created_at, job_id").bind(plot_id).fetch_all(&self.pool).await?)
    }

    pub async fn trees(&self, job_id: &str) -> Result<Vec<TreeRow>> {
        let rows: Vec<String> = sqlx::query_scalar("SELECT row_json FROM trees WHERE job_id = ? ORDER BY tree_id").bind(job_id).fetch_all(&self.pool).await?;
        rows.iter().map(|r| serde_json::from_str(r).map_err(Error::from)).collect()
    }

    /// One tree of a run with its cylinders (`None` when the run has no such tree).
    pub async fn tree_qsm(&self, job_id: &str, tree_id: u32) -> Result<Option<(TreeRow, Vec<crate::pipeline::qsm::Cylinder>)>> {
        let row: Option<String> = sqlx::query_scalar("SELECT row_json FROM trees WHERE job_id = ? AND tree_id = ?").bind(job_id).bind(tree_id as i64).fetch_optional(&self.pool).await?;
        let Some(row) = row else { return Ok(None) };
        let cyl: Option<String> = sqlx::query_scalar("SELECT cylinders_json FROM qsm WHERE job_id = ? AND tree_id = ?").bind(job_id).bind(tree_id as i64).fetch_optional(&self.pool).await?;
        let cylinders = match cyl {
            Some(c) => serde_json::from_str(&c)?,
            None => Vec::new(),
        };
        Ok(Some((serde_json::from_str(&row)?, cylinders)))
    }

    pub async fn curves(&self, job_id: &str) -> Result<Vec<CurveRow>> {
        let rows = sqlx::query("SELECT tree_id, height_m, diameter_cm, fit_rmse_cm, arc_deg FROM stem_curves WHERE job_id = ? ORDER BY tree_id, height_m").bind(job_id).fetch_all(&self.pool).await?;
        Ok(rows
            .iter()
            .map(|r| CurveRow { tree_id: r.get::<i64, _>(0) as u32, height_m: r.get(1), diameter_cm: r.get(2), fit_rmse_cm: r.get(3), arc_deg: r.get(4) })
            .collect())
    }

    pub async fn stages(&self, job_id: &str) -> Result<Vec<StageRow>> {
        Ok(sqlx::query_as::<_, StageRow>("SELECT name, seconds, points_in, points_out FROM stages WHERE job_id = ? ORDER BY rowid").bind(job_id).fetch_all(&self.pool).await?)
    }

    // --- metrics ------------------------------------------------------------------------

    pub async fn job_counts(&self) -> Result<Vec<(String, i64)>> {
        let rows = sqlx::query("SELECT state, COUNT(*) FROM jobs GROUP BY state ORDER BY state").fetch_all(&self.pool).await?;
        Ok(rows.iter().map(|r| (r.get(0), r.get(1))).collect())
    }

    /// Per stage: runs, total seconds, total input points.
    pub async fn stage_totals(&self) -> Result<Vec<(String, i64, f64, i64)>> {
        let rows = sqlx::query("SELECT name, COUNT(*), SUM(seconds), SUM(points_in) FROM stages GROUP BY name ORDER BY name").fetch_all(&self.pool).await?;
        Ok(rows.iter().map(|r| (r.get(0), r.get(1), r.get(2), r.get(3))).collect())
    }
}
