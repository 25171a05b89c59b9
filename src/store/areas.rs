//! Areas: the request, the plot their tiles run as, the jobs that run them with the
//! calibration chosen when each was queued, and each run's figures.
use serde::{Deserialize, Serialize};
use sqlx::{FromRow, Row};
use utoipa::ToSchema;

use super::{JobRow, Pool, Store, new_id};
use crate::area::request::AreaRequest;
use crate::area::{AreaResult, CellCarbon, CrownAgb};
use crate::error::{Error, Result};

/// An area.
#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct AreaRow {
    /// Its id.
    pub id: String,
    /// Its name, as requested.
    pub name: String,
    /// Its CRS (`EPSG:n`): tiles, boundary and plots are in it.
    pub crs: String,
    /// The plot its tiles are uploaded to (`/v1/plots/{plot_id}/scans`, or tus at
    /// `/v1/plots/{plot_id}/uploads`) and run as.
    pub plot_id: String,
    /// The request as JSON (parsed by [`AreaRow::request`]).
    #[serde(skip)]
    pub request: String,
    /// When it was created (UTC, ISO 8601).
    pub created_at: String,
}

impl AreaRow {
    /// The area's request, parsed.
    pub fn request(&self) -> Result<AreaRequest> {
        Ok(serde_json::from_str(&self.request)?)
    }
}

/// What an area run stores beside the tiles' run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AreaOutcome {
    /// The total, its interval, the model and the flags.
    pub result: AreaResult,
    /// Every predicted cell.
    pub cells: Vec<CellCarbon>,
    /// Each crown's AGB by the crown model.
    pub crown_agb: Vec<CrownAgb>,
}

/// An area run's row.
#[derive(Clone, Debug)]
pub struct AreaRunRow {
    /// The run (its job's id).
    pub job_id: String,
    /// When the run was stored (UTC, ISO 8601).
    pub created_at: String,
    /// Its figures.
    pub outcome: AreaOutcome,
}

impl Store {
    /// Records a new area and the plot its tiles run as; returns its row.
    pub async fn insert_area(
        &self,
        req: &AreaRequest,
        tiles_plot: &crate::plot::PlotMeta,
        created_by: Option<&str>,
    ) -> Result<AreaRow> {
        let plot = self.insert_plot(tiles_plot).await?;
        let id = new_id();
        on!(self, p => {
        sqlx::query("INSERT INTO areas (id, name, crs, plot_id, request, created_by) VALUES ($1, $2, $3, $4, $5, $6)")
            .bind(&id)
            .bind(&req.name)
            .bind(&req.crs)
            .bind(&plot.id)
            .bind(serde_json::to_string(req)?)
            .bind(created_by)
            .execute(p)
            .await?;
        });
        self.area(&id)
            .await?
            .ok_or_else(|| Error::internal("area vanished after insert"))
    }

    /// The area `id`, if it exists.
    pub async fn area(&self, id: &str) -> Result<Option<AreaRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, AreaRow>("SELECT id, name, crs, plot_id, request, created_at FROM areas WHERE id = $1")
            .bind(id)
            .fetch_optional(p)
            .await?)
        })
    }

    /// A page of the areas, oldest first, with the count of all.
    pub async fn areas(&self, limit: i64, offset: i64) -> Result<(Vec<AreaRow>, i64)> {
        on!(self, p => {
        let rows = sqlx::query_as::<_, AreaRow>("SELECT id, name, crs, plot_id, request, created_at FROM areas ORDER BY created_at, id LIMIT $1 OFFSET $2")
            .bind(limit)
            .bind(offset)
            .fetch_all(p)
            .await?;
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM areas").fetch_one(p).await?;
        Ok((rows, n))
        })
    }

    /// Whether plot `id` is an area's tiles (not a calibration plot).
    pub async fn is_area_plot(&self, plot_id: &str) -> Result<bool> {
        on!(self, p => {
        let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM areas WHERE plot_id = $1")
            .bind(plot_id)
            .fetch_one(p)
            .await?;
        Ok(n > 0)
        })
    }

    /// The plots in `crs` that are no area's tiles: the candidates an area chooses its
    /// calibration plots from by location.
    pub async fn plots_in(&self, crs: &str) -> Result<Vec<super::PlotRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, super::PlotRow>("SELECT * FROM plots WHERE crs = $1 AND id NOT IN (SELECT plot_id FROM areas) ORDER BY created_at, id")
            .bind(crs)
            .fetch_all(p)
            .await?)
        })
    }

    /// Queues a job for the area's tiles with `overrides`, and the calibration it is fitted
    /// on, in one transaction; announces it.
    pub async fn create_area_job(
        &self,
        area: &AreaRow,
        campaign: &str,
        overrides: &serde_json::Value,
        calibration: &[crate::app::area::Known],
        submitted_by: Option<&str>,
    ) -> Result<JobRow> {
        let id = new_id();
        let calibration = serde_json::to_string(calibration)?;
        on!(self, p => {
        let mut tx = p.begin().await?;
        sqlx::query("INSERT INTO area_jobs (job_id, area_id, calibration) VALUES ($1, $2, $3)")
            .bind(&id)
            .bind(&area.id)
            .bind(&calibration)
            .execute(&mut *tx)
            .await?;
        sqlx::query("INSERT INTO jobs (id, plot_id, state, overrides_json, submitted_by, campaign) VALUES ($1, $2, 'queued', $3, $4, $5)")
            .bind(&id)
            .bind(&area.plot_id)
            .bind(overrides.to_string())
            .bind(submitted_by)
            .bind(campaign)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        });
        self.announce_job(&id).await;
        self.job(&id)
            .await?
            .ok_or_else(|| Error::internal("job vanished after insert"))
    }

    /// The area job `job_id`'s request and calibration, when it is one.
    pub async fn area_job(
        &self,
        job_id: &str,
    ) -> Result<Option<(AreaRequest, Vec<crate::app::area::Known>)>> {
        on!(self, p => {
        let row = sqlx::query("SELECT a.request, j.calibration FROM area_jobs j JOIN areas a ON a.id = j.area_id WHERE j.job_id = $1")
            .bind(job_id)
            .fetch_optional(p)
            .await?;
        let Some(row) = row else { return Ok(None) };
        let req: AreaRequest = serde_json::from_str(row.get::<&str, _>("request"))?;
        let cal = serde_json::from_str(row.get::<&str, _>("calibration"))?;
        Ok(Some((req, cal)))
        })
    }

    /// The area's latest run (or the run of `job_id`).
    pub async fn area_run(
        &self,
        area_id: &str,
        job_id: Option<&str>,
    ) -> Result<Option<AreaRunRow>> {
        on!(self, p => {
        let row = sqlx::query("SELECT r.job_id, r.created_at, a.result, a.cells, a.crown_agb FROM area_results a JOIN runs r ON r.job_id = a.job_id WHERE a.area_id = $1 AND ($2 IS NULL OR a.job_id = $2) ORDER BY r.created_at DESC, r.job_id DESC LIMIT 1")
            .bind(area_id)
            .bind(job_id)
            .fetch_optional(p)
            .await?;
        let Some(row) = row else { return Ok(None) };
        Ok(Some(AreaRunRow {
            job_id: row.get("job_id"),
            created_at: row.get("created_at"),
            outcome: AreaOutcome {
                result: serde_json::from_str(row.get::<&str, _>("result"))?,
                cells: serde_json::from_str(row.get::<&str, _>("cells"))?,
                crown_agb: serde_json::from_str(row.get::<&str, _>("crown_agb"))?,
            },
        }))
        })
    }
}
