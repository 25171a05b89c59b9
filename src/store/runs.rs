//! Runs and their results: the transaction that stores a run and ends its job, and the
//! reads of its summary, trees, cylinders, stem curves, figures and stage times.
use serde::{Deserialize, Serialize};
use sqlx::{FromRow, Row};
use utoipa::ToSchema;

use super::{JobRow, Pool, Store};
use crate::error::{Error, Result};
use crate::io::html::Figures;
use crate::pipeline::{CurveRow, Output, PlotSummary, TreeQsm, TreeRow};

/// Crowns per stored page: a page of the crowns routes reads one or two.
const CROWN_PAGE: usize = 1000;

/// What a run stores: an [`Output`](crate::pipeline::Output) without its rasters and point clouds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunResult {
    /// One row per tree.
    pub trees: Vec<TreeRow>,
    /// The trees' cylinder models.
    pub qsm: Vec<TreeQsm>,
    /// The stem curves' sections.
    pub curves: Vec<CurveRow>,
    /// The plot-level result.
    pub summary: PlotSummary,
    /// What the run's report draws beyond these tables.
    pub figures: Figures,
    /// Its surfaces for a later campaign's change: the worker's file names in result.json,
    /// their locations in the scan store once kept.
    #[serde(default)]
    pub surfaces: RunSurfaces,
    /// The crowns seen from above (empty when the crown stage did not run).
    #[serde(default)]
    pub crowns: Vec<crate::pipeline::crowns::Crown>,
    /// An area run's figures (none for a plot's run).
    #[serde(default)]
    pub area: Option<super::AreaOutcome>,
}

/// The files a run keeps for a later campaign's change (`change`'s ICP, stumps and terrain).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct RunSurfaces {
    /// Its ground and lower stems (stable.laz).
    pub stable: Option<String>,
    /// Its surface model (dsm.asc).
    pub dsm: Option<String>,
    /// Its terrain model (dtm.asc).
    pub dtm: Option<String>,
}

impl RunSurfaces {
    /// Each file by its name, as `io::outputs::write_surfaces` wrote them.
    pub fn named(names: &[&str]) -> RunSurfaces {
        let has = |n: &str| names.contains(&n).then(|| n.to_string());
        RunSurfaces {
            stable: has("stable.laz"),
            dsm: has("dsm.asc"),
            dtm: has("dtm.asc"),
        }
    }

    /// The three slots, mutably.
    pub fn slots(&mut self) -> [&mut Option<String>; 3] {
        [&mut self.stable, &mut self.dsm, &mut self.dtm]
    }
}

impl From<Output> for RunResult {
    fn from(o: Output) -> RunResult {
        RunResult {
            figures: Figures::of(&o),
            trees: o.trees,
            qsm: o.qsm,
            curves: o.curves,
            summary: o.summary,
            surfaces: RunSurfaces::default(),
            crowns: o.crowns,
            area: None,
        }
    }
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
    /// The campaign it measured.
    pub campaign: String,
}

#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct StageRow {
    pub name: String,
    pub seconds: f64,
    pub points_in: i64,
    pub points_out: i64,
}

impl Store {
    /// Stores a run's results and marks the job succeeded, in one transaction. Every stored
    /// JSON document is read back first: a value that would not survive (a non-finite number
    /// turned `null`) fails the job instead of breaking every result route later.
    ///
    /// The job's row is updated first, for this claim only (`job.attempts` by `job.worker`): when another
    /// worker took the job over meanwhile, nothing is stored and the answer is `false`. On
    /// PostgreSQL that update also locks the row until the commit, so two workers finishing
    /// the same job at once store one run.
    pub async fn finish_job(&self, job: &JobRow, out: &RunResult) -> Result<bool> {
        let json = Documents::of(out)?;
        on!(self, p => { store_run(p.begin().await?, job, out, &json).await })
    }

    /// The run of `job_id`, or the plot's latest run.
    pub async fn run(
        &self,
        plot_id: &str,
        job_id: Option<&str>,
    ) -> Result<Option<(RunRow, PlotSummary)>> {
        self.latest_run(plot_id, job_id, None).await
    }

    /// The latest run of one campaign of the plot.
    pub async fn campaign_run(
        &self,
        plot_id: &str,
        campaign: &str,
    ) -> Result<Option<(RunRow, PlotSummary)>> {
        self.latest_run(plot_id, None, Some(campaign)).await
    }

    /// The plot's latest run, of `job_id` and of `campaign` when given.
    async fn latest_run(
        &self,
        plot_id: &str,
        job_id: Option<&str>,
        campaign: Option<&str>,
    ) -> Result<Option<(RunRow, PlotSummary)>> {
        on!(self, p => {
        let row = sqlx::query("SELECT job_id, plot_id, version, params_sha256, trees, status, reason, carbon_mg_ha, created_at, campaign, summary_json FROM runs WHERE plot_id = $1 AND ($2 IS NULL OR job_id = $2) AND ($3 IS NULL OR campaign = $3) ORDER BY created_at DESC, job_id DESC LIMIT 1")
            .bind(plot_id)
            .bind(job_id)
            .bind(campaign)
            .fetch_optional(p)
            .await?;
        let Some(row) = row else { return Ok(None) };
        let summary: PlotSummary = serde_json::from_str(row.get::<&str, _>("summary_json"))?;
        Ok(Some((RunRow::from_row(&row)?, summary)))
        })
    }

    /// Where the run of `job_id` keeps its surfaces (none for runs from before they were kept).
    pub async fn surfaces(&self, job_id: &str) -> Result<RunSurfaces> {
        on!(self, p => {
        let json: Option<Option<String>> =
            sqlx::query_scalar("SELECT surfaces_json FROM runs WHERE job_id = $1")
                .bind(job_id)
                .fetch_optional(p)
                .await?;
        Ok(match json.flatten() {
            Some(j) => serde_json::from_str(&j)?,
            None => RunSurfaces::default(),
        })
        })
    }

    /// The plot's runs, oldest first.
    pub async fn runs(&self, plot_id: &str) -> Result<Vec<RunRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, RunRow>("SELECT job_id, plot_id, version, params_sha256, trees, status, reason, carbon_mg_ha, created_at, campaign FROM runs WHERE plot_id = $1 ORDER BY created_at, job_id").bind(plot_id).fetch_all(p).await?)
        })
    }

    /// The trees of a run, by id.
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

    /// The crowns of a run, west to east, `offset` skipped and at most `limit` returned, with
    /// how many the run has (none for a run without them). Only the pages holding them are
    /// read.
    pub async fn crowns(
        &self,
        job_id: &str,
        offset: usize,
        limit: usize,
    ) -> Result<(usize, Vec<crate::pipeline::crowns::Crown>)> {
        let (lo, hi) = (
            offset as i64,
            offset.saturating_add(limit).min(i64::MAX as usize) as i64,
        );
        on!(self, p => {
        let total: i64 = sqlx::query_scalar("SELECT CAST(COALESCE(SUM(count), 0) AS BIGINT) FROM crown_pages WHERE job_id = $1")
            .bind(job_id)
            .fetch_one(p)
            .await?;
        let pages: Vec<(i64, String)> = sqlx::query_as("SELECT first_crown, json FROM crown_pages WHERE job_id = $1 AND first_crown < $2 AND first_crown + count > $3 ORDER BY first_crown")
            .bind(job_id)
            .bind(hi)
            .bind(lo)
            .fetch_all(p)
            .await?;
        let mut out = Vec::new();
        for (first, json) in pages {
            let page: Vec<crate::pipeline::crowns::Crown> = serde_json::from_str(&json)?;
            let skip = (lo - first).max(0) as usize;
            out.extend(page.into_iter().skip(skip));
        }
        out.truncate(limit);
        Ok((total as usize, out))
        })
    }

    /// The stem-curve sections of a run, by tree and height.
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

    /// Time and points of a run's stages, in the order they ran.
    pub async fn stages(&self, job_id: &str) -> Result<Vec<StageRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, StageRow>("SELECT name, seconds, points_in, points_out FROM stages WHERE job_id = $1 ORDER BY rowid").bind(job_id).fetch_all(p).await?)
        })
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

/// The JSON documents a run stores, serialised once and read back (see [`Store::finish_job`]).
struct Documents {
    /// The plot summary.
    summary: String,
    /// Each tree's row, in `out.trees` order.
    trees: Vec<String>,
}

impl Documents {
    /// Serialises the summary and the trees; an error when one would not read back.
    fn of(out: &RunResult) -> Result<Documents> {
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
        Ok(Documents {
            summary: summary_json,
            trees: tree_json,
        })
    }
}

/// The steps of the result transaction, in the order [`store_run`] takes them. Implemented by
/// `result_tx!` for each driver's transaction: the same SQL, bound by each (as `on!` does).
trait ResultTx: Sized {
    /// Marks the claimed job succeeded; `false` when the claim no longer holds.
    async fn succeed(&mut self, job: &JobRow) -> Result<bool>;
    /// The run's row: its provenance, status, stock and summary.
    async fn insert_run(&mut self, job: &JobRow, out: &RunResult, summary: &str) -> Result<()>;
    /// One row per tree, with its JSON document.
    async fn insert_trees(&mut self, job: &JobRow, out: &RunResult, rows: &[String]) -> Result<()>;
    /// Each tree model's cylinders.
    async fn insert_qsm(&mut self, job: &JobRow, out: &RunResult) -> Result<()>;
    /// The stem-curve sections.
    async fn insert_curves(&mut self, job: &JobRow, out: &RunResult) -> Result<()>;
    /// What the report draws beyond the tables.
    async fn insert_figures(&mut self, job: &JobRow, out: &RunResult) -> Result<()>;
    /// The crowns, when the run has any, in pages of [`CROWN_PAGE`].
    async fn insert_crowns(&mut self, job: &JobRow, out: &RunResult) -> Result<()>;
    /// An area run's figures, when it is one.
    async fn insert_area(&mut self, job: &JobRow, out: &RunResult) -> Result<()>;
    /// Time and points per stage.
    async fn insert_stages(&mut self, job: &JobRow, s: &PlotSummary) -> Result<()>;
    /// Commits the transaction.
    async fn commit(self) -> Result<()>;
}

/// Runs the result transaction `tx` for `job`: all of it, or (dropped uncommitted, rolled
/// back) nothing.
async fn store_run(
    mut tx: impl ResultTx,
    job: &JobRow,
    out: &RunResult,
    json: &Documents,
) -> Result<bool> {
    if !tx.succeed(job).await? {
        return Ok(false);
    }
    tx.insert_run(job, out, &json.summary).await?;
    tx.insert_trees(job, out, &json.trees).await?;
    tx.insert_qsm(job, out).await?;
    tx.insert_curves(job, out).await?;
    tx.insert_figures(job, out).await?;
    tx.insert_crowns(job, out).await?;
    tx.insert_area(job, out).await?;
    tx.insert_stages(job, &out.summary).await?;
    crate::fault::point_async("store.before_commit").await;
    tx.commit().await?;
    Ok(true)
}

/// [`ResultTx`] for the transaction type of driver `$db`.
macro_rules! result_tx {
    ($db:ty) => {
        impl ResultTx for sqlx::Transaction<'_, $db> {
            async fn succeed(&mut self, job: &JobRow) -> Result<bool> {
                let claimed = sqlx::query(concat!("UPDATE jobs SET state = 'succeeded', stage = 'done', progress = 1, error = NULL, finished_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE ", held!()))
                    .bind(&job.id)
                    .bind(job.attempts)
                    .bind(&job.worker)
                    .execute(&mut **self)
                    .await?;
                Ok(claimed.rows_affected() == 1)
            }

            async fn insert_run(&mut self, job: &JobRow, out: &RunResult, summary_json: &str) -> Result<()> {
                let s = &out.summary;
                let surfaces = (out.surfaces != RunSurfaces::default())
                    .then(|| serde_json::to_string(&out.surfaces))
                    .transpose()?;
                sqlx::query("INSERT INTO runs (job_id, plot_id, version, params_sha256, summary_json, trees, status, reason, carbon_mg_ha, campaign, surfaces_json) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)")
                    .bind(&job.id)
                    .bind(&job.plot_id)
                    .bind(&s.provenance.version)
                    .bind(&s.provenance.params_sha256)
                    .bind(summary_json)
                    .bind(out.trees.len() as i64)
                    .bind(s.status.as_str())
                    .bind(&s.reason)
                    .bind(s.carbon.as_ref().map(|c| c.carbon_mg_ha.mean).filter(|v| v.is_finite()))
                    .bind(&job.campaign)
                    .bind(surfaces)
                    .execute(&mut **self)
                    .await?;
                Ok(())
            }

            async fn insert_trees(&mut self, job: &JobRow, out: &RunResult, tree_json: &[String]) -> Result<()> {
                for (t, row_json) in out.trees.iter().zip(tree_json) {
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
                        .execute(&mut **self)
                        .await?;
                }
                Ok(())
            }

            async fn insert_qsm(&mut self, job: &JobRow, out: &RunResult) -> Result<()> {
                for q in &out.qsm {
                    sqlx::query(
                        "INSERT INTO qsm (job_id, tree_id, cylinders, cylinders_json) VALUES ($1, $2, $3, $4)",
                    )
                    .bind(&job.id)
                    .bind(q.tree_id as i64)
                    .bind(q.cylinders.len() as i64)
                    .bind(serde_json::to_string(&q.cylinders)?)
                    .execute(&mut **self)
                    .await?;
                }
                Ok(())
            }

            async fn insert_curves(&mut self, job: &JobRow, out: &RunResult) -> Result<()> {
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
                        .execute(&mut **self)
                        .await?;
                }
                Ok(())
            }

            async fn insert_figures(&mut self, job: &JobRow, out: &RunResult) -> Result<()> {
                sqlx::query("INSERT INTO figures (job_id, json) VALUES ($1, $2)")
                    .bind(&job.id)
                    .bind(serde_json::to_string(&out.figures)?)
                    .execute(&mut **self)
                    .await?;
                Ok(())
            }

            async fn insert_crowns(&mut self, job: &JobRow, out: &RunResult) -> Result<()> {
                if out.crowns.is_empty() {
                    return Ok(());
                }
                for (k, page) in out.crowns.chunks(CROWN_PAGE).enumerate() {
                    sqlx::query("INSERT INTO crown_pages (job_id, first_crown, count, json) VALUES ($1, $2, $3, $4)")
                        .bind(&job.id)
                        .bind((k * CROWN_PAGE) as i64)
                        .bind(page.len() as i64)
                        .bind(serde_json::to_string(page)?)
                        .execute(&mut **self)
                        .await?;
                }
                Ok(())
            }

            async fn insert_area(&mut self, job: &JobRow, out: &RunResult) -> Result<()> {
                let Some(a) = &out.area else { return Ok(()) };
                let result = serde_json::to_string(&a.result)?;
                serde_json::from_str::<crate::area::AreaResult>(&result).map_err(|e| {
                    Error::internal(format!(
                        "the area's result does not survive storage ({e}); a non-finite number?"
                    ))
                })?;
                let done = sqlx::query("INSERT INTO area_results (job_id, area_id, carbon_mg, result, cells, crown_agb) SELECT $1, area_id, $2, $3, $4, $5 FROM area_jobs WHERE job_id = $1")
                    .bind(&job.id)
                    .bind(a.result.carbon_mg.mean)
                    .bind(result)
                    .bind(serde_json::to_string(&a.cells)?)
                    .bind(serde_json::to_string(&a.crown_agb)?)
                    .execute(&mut **self)
                    .await?;
                if done.rows_affected() != 1 {
                    return Err(Error::internal(format!("job {} is no area's job", job.id)));
                }
                Ok(())
            }

            async fn insert_stages(&mut self, job: &JobRow, s: &PlotSummary) -> Result<()> {
                // A plot in tiles runs each stage once per tile: its row sums them (the summary
                // keeps each).
                for st in &s.stages {
                    sqlx::query("INSERT INTO stages (job_id, name, seconds, points_in, points_out, metrics_json) VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (job_id, name) DO UPDATE SET seconds = stages.seconds + excluded.seconds, points_in = stages.points_in + excluded.points_in, points_out = stages.points_out + excluded.points_out, metrics_json = excluded.metrics_json")
                        .bind(&job.id)
                        .bind(&st.name)
                        .bind(st.seconds)
                        .bind(st.points_in as i64)
                        .bind(st.points_out as i64)
                        .bind(st.metrics.to_string())
                        .execute(&mut **self)
                        .await?;
                }
                Ok(())
            }

            async fn commit(self) -> Result<()> {
                sqlx::Transaction::commit(self).await?;
                Ok(())
            }
        }
    };
}

result_tx!(sqlx::Sqlite);
result_tx!(sqlx::Postgres);

#[cfg(test)]
mod tests {
    use super::super::tests::{stores, tls_plot};
    use super::*;
    use crate::params::{Params, Provenance};
    use crate::pipeline::StageReport;

    /// A small run of two trees (one with a stem curve and a model), stage `ground` run twice
    /// (two tiles).
    fn result(plot: &str) -> RunResult {
        let tree = |id: u32, dbh: f64| TreeRow {
            tree_id: id,
            x: 10.0 + f64::from(id),
            y: 20.5,
            dbh_cm: Some(dbh),
            height_m: Some(18.25),
            n_points: 40,
            ..TreeRow::default()
        };
        let stage = |name: &str, seconds: f64, n: usize| StageReport {
            name: name.into(),
            seconds,
            points_in: n,
            points_out: n / 2,
            metrics: serde_json::json!({ "n": n }),
        };
        RunResult {
            trees: vec![tree(1, 31.5), tree(2, 24.0)],
            qsm: vec![TreeQsm {
                tree_id: 1,
                cylinders: Vec::new(),
            }],
            curves: vec![CurveRow {
                tree_id: 1,
                height_m: 1.3,
                diameter_cm: 31.4,
                fit_rmse_cm: 0.4,
                arc_deg: 300.0,
                n_points: 35,
                taper_cm: Some(31.2),
                flags: Vec::new(),
            }],
            summary: PlotSummary {
                plot: plot.into(),
                crs: "local".into(),
                trees: 2,
                trees_inside: 2,
                trees_failed: 0,
                crowns: 0,
                geometry: None,
                area_ha: Some(0.04),
                area_source: "geometry".into(),
                basal_area_m2_ha: Some(30.5),
                stems_ha: Some(50.0),
                status: Default::default(),
                reason: None,
                dtm: Default::default(),
                carbon: None,
                registration: None,
                height_model: None,
                fusion: None,
                survey: Default::default(),
                campaign: None,
                input_points: 1000,
                origin: [0.0, 0.0, 0.0],
                stages: vec![
                    stage("ground", 1.5, 1000),
                    stage("stems", 2.0, 800),
                    stage("ground", 0.5, 200),
                ],
                provenance: Provenance::new(&Params::default()),
            },
            figures: Figures::default(),
            surfaces: RunSurfaces {
                stable: Some("s3://b/runs/j.stable.laz".into()),
                ..Default::default()
            },
            crowns: vec![crate::pipeline::crowns::Crown {
                crown_id: 1,
                x: 5.0,
                y: 6.0,
                z: 121.5,
                height_m: 21.5,
                area_m2: 12.5,
                diameter_m: 3.99,
                p25_m: 12.0,
                p50_m: 15.0,
                p75_m: 18.0,
                p95_m: 21.0,
                volume_m3: 80.0,
                gap_fraction: 0.1,
                points: 140,
                edge: false,
                outline: vec![[3.0, 4.0], [7.0, 4.0], [7.0, 8.0], [3.0, 8.0]],
            }],
            area: None,
        }
    }

    /// A store with a plot and its job claimed by worker `w`.
    async fn claimed(s: &Store) -> (String, JobRow) {
        let plot = tls_plot(s, "runs").await;
        s.create_job(&plot.id, "default", None, None).await.unwrap();
        (plot.id, s.claim_next("w").await.unwrap().unwrap())
    }

    #[tokio::test]
    async fn crowns_are_read_a_page_at_a_time_across_stored_pages() {
        for f in stores().await {
            let s = &f.store;
            let (_, job) = claimed(s).await;
            let mut r = result("runs");
            let one = r.crowns[0].clone();
            r.crowns = (1..=2345)
                .map(|k| crate::pipeline::crowns::Crown {
                    crown_id: k,
                    ..one.clone()
                })
                .collect();
            assert!(s.finish_job(&job, &r).await.unwrap());
            let ids = |c: Vec<crate::pipeline::crowns::Crown>| -> Vec<u32> {
                c.iter().map(|c| c.crown_id).collect()
            };
            // A page across the stored pages' seam, one at the end, one past it.
            let (n, c) = s.crowns(&job.id, 998, 4).await.unwrap();
            assert_eq!(
                (n, ids(c)),
                (2345, vec![999, 1000, 1001, 1002]),
                "{}",
                s.backend()
            );
            let (_, c) = s.crowns(&job.id, 2340, 100).await.unwrap();
            assert_eq!(ids(c), (2341..=2345).collect::<Vec<_>>());
            let (_, c) = s.crowns(&job.id, 5000, 10).await.unwrap();
            assert!(c.is_empty());
            let (_, c) = s.crowns(&job.id, 0, usize::MAX).await.unwrap();
            assert_eq!(ids(c), (1..=2345).collect::<Vec<_>>());
        }
    }

    #[tokio::test]
    async fn a_run_reads_back_as_stored() {
        for f in stores().await {
            let s = &f.store;
            let (plot, job) = claimed(s).await;
            assert!(
                s.finish_job(&job, &result("runs")).await.unwrap(),
                "{}",
                s.backend()
            );
            let row = s.job(&job.id).await.unwrap().unwrap();
            assert_eq!(row.state, crate::store::JobState::Succeeded);
            assert_eq!((row.stage.as_deref(), row.progress), (Some("done"), 1.0));
            let (run, summary) = s.run(&plot, None).await.unwrap().unwrap();
            assert_eq!(
                (run.job_id.as_str(), run.trees, run.status.as_str()),
                (job.id.as_str(), 2, "ok")
            );
            assert_eq!(run.carbon_mg_ha, None, "{}", s.backend());
            assert_eq!(summary.plot, "runs");
            assert_eq!(run.params_sha256, summary.provenance.params_sha256);
            assert!(s.run(&plot, Some(&job.id)).await.unwrap().is_some());
            assert!(s.run(&plot, Some("other")).await.unwrap().is_none());
            assert_eq!(s.runs(&plot).await.unwrap().len(), 1);
            let kept = s.surfaces(&job.id).await.unwrap();
            assert_eq!(kept.stable.as_deref(), Some("s3://b/runs/j.stable.laz"));
            assert_eq!((kept.dsm, kept.dtm), (None, None));
            assert_eq!(s.surfaces("none").await.unwrap(), RunSurfaces::default());
            let trees = s.trees(&job.id).await.unwrap();
            let dbh: Vec<_> = trees.iter().map(|t| (t.tree_id, t.dbh_cm)).collect();
            assert_eq!(
                dbh,
                vec![(1, Some(31.5)), (2, Some(24.0))],
                "{}",
                s.backend()
            );
            let (t, cyl) = s.tree_qsm(&job.id, 1).await.unwrap().unwrap();
            assert_eq!((t.x, cyl.len()), (11.0, 0));
            assert!(s.tree_qsm(&job.id, 2).await.unwrap().unwrap().1.is_empty());
            assert!(s.tree_qsm(&job.id, 3).await.unwrap().is_none());
            let curves = s.curves(&job.id).await.unwrap();
            assert_eq!(curves.len(), 1);
            let c = &curves[0];
            assert_eq!(
                (c.height_m, c.diameter_cm, c.n_points, c.taper_cm),
                (1.3, 31.4, 35, Some(31.2))
            );
            assert!(c.flags.is_empty());
            // Stage rows sum the tiles' runs of a stage, in the order first written.
            let stages: Vec<_> = s
                .stages(&job.id)
                .await
                .unwrap()
                .into_iter()
                .map(|r| (r.name, r.seconds, r.points_in))
                .collect();
            assert_eq!(
                stages,
                vec![("ground".into(), 2.0, 1200), ("stems".into(), 2.0, 800)],
                "{}",
                s.backend()
            );
            let totals = s.stage_totals().await.unwrap();
            assert_eq!(
                totals,
                vec![
                    ("ground".into(), 1, 2.0, 1200),
                    ("stems".into(), 1, 2.0, 800)
                ]
            );
            let all = result("runs").crowns;
            assert_eq!(s.crowns(&job.id, 0, usize::MAX).await.unwrap(), (1, all));
            assert_eq!(s.crowns("none", 0, 10).await.unwrap(), (0, Vec::new()));
            let figures = s.figures(&job.id).await.unwrap();
            assert_eq!(
                serde_json::to_value(figures).unwrap(),
                serde_json::to_value(Figures::default()).unwrap()
            );
        }
    }

    #[tokio::test]
    async fn a_lost_claim_stores_nothing() {
        for f in stores().await {
            let s = &f.store;
            let (plot, job) = claimed(s).await;
            let old = JobRow {
                attempts: 0,
                ..job.clone()
            };
            let other = JobRow {
                worker: Some("w2".into()),
                ..job.clone()
            };
            for lost in [&old, &other] {
                assert!(
                    !s.finish_job(lost, &result("runs")).await.unwrap(),
                    "{}",
                    s.backend()
                );
            }
            assert!(s.runs(&plot).await.unwrap().is_empty());
            assert!(s.trees(&job.id).await.unwrap().is_empty());
            assert_eq!(
                s.job(&job.id).await.unwrap().unwrap().state,
                crate::store::JobState::Running
            );
            // Finished once: a second finish of the same claim stores no second run.
            assert!(s.finish_job(&job, &result("runs")).await.unwrap());
            assert!(
                !s.finish_job(&job, &result("runs")).await.unwrap(),
                "{}",
                s.backend()
            );
            assert_eq!(s.runs(&plot).await.unwrap().len(), 1);
            assert_eq!(s.trees(&job.id).await.unwrap().len(), 2);
        }
    }

    #[tokio::test]
    async fn a_failed_write_stores_nothing() {
        for f in stores().await {
            let s = &f.store;
            let (plot, job) = claimed(s).await;
            // The second tree's row breaks the trees' key after the job, run and first tree
            // were written: the transaction is rolled back whole.
            let mut twice = result("runs");
            twice.trees[1].tree_id = 1;
            assert!(s.finish_job(&job, &twice).await.is_err(), "{}", s.backend());
            let row = s.job(&job.id).await.unwrap().unwrap();
            assert_eq!(
                (row.state, row.stage),
                (crate::store::JobState::Running, None),
                "{}",
                s.backend()
            );
            assert!(s.run(&plot, None).await.unwrap().is_none());
            assert!(s.trees(&job.id).await.unwrap().is_empty());
            assert!(s.stages(&job.id).await.unwrap().is_empty());
            // Values that would not read back fail before anything is written.
            let mut nan = result("runs");
            nan.summary.origin[0] = f64::NAN;
            assert!(s.finish_job(&job, &nan).await.is_err());
            let mut nan = result("runs");
            nan.trees[0].x = f64::INFINITY;
            assert!(s.finish_job(&job, &nan).await.is_err());
            assert!(
                s.finish_job(&job, &result("runs")).await.unwrap(),
                "{}: the claim still holds",
                s.backend()
            );
        }
    }
}
