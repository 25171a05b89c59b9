//! Plots: their rows (with the latest job's state and run's stock in lists), the list's
//! filters and pages.
use serde::Serialize;
use sqlx::FromRow;
use utoipa::ToSchema;

use super::{Pool, Store, new_id};
use crate::error::{Error, Result};
use crate::plot::PlotMeta;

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
    /// The plot's metadata, parsed.
    pub fn meta(&self) -> Result<PlotMeta> {
        Ok(serde_json::from_str(&self.meta_json)?)
    }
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

impl Store {
    /// Records a new plot from its metadata; returns its row.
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

    /// The plot `id`, if it exists.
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

    /// A page of the plots `f` selects, oldest first, with the count of all it selects.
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
}

#[cfg(test)]
mod tests {
    use super::super::tests::{plot, stores, tick, tls_plot};
    use super::*;

    #[tokio::test]
    async fn a_plot_round_trips_its_metadata() {
        for f in stores().await {
            let s = &f.store;
            let json = r#"{"name":"PRF025","crs":"EPSG:2959","sensor":"HMLS","forest_type":"temperate_conifer","geometry":{"center":[312029.5,5096039.4],"radius_m":11.28},"default_species":"Picea mariana"}"#;
            let row = plot(s, json).await;
            assert_eq!(
                (row.name.as_str(), row.crs.as_str(), row.sensor.as_str()),
                ("PRF025", "EPSG:2959", "HMLS"),
                "{}",
                s.backend()
            );
            assert_eq!(row.forest_type.as_deref(), Some("temperate_conifer"));
            let area = row.area_ha.expect("a circle's area");
            assert!((area - std::f64::consts::PI * 11.28 * 11.28 / 10_000.0).abs() < 1e-9);
            assert_eq!(
                row.meta().unwrap(),
                PlotMeta::from_json(json.as_bytes()).unwrap()
            );
            assert_eq!(
                s.plot(&row.id).await.unwrap().unwrap().meta_json,
                row.meta_json
            );
            assert!(s.plot("no-such-plot").await.unwrap().is_none());
        }
    }

    #[tokio::test]
    async fn the_list_filters_pages_and_shows_the_latest_job() {
        for f in stores().await {
            let s = &f.store;
            let a = tls_plot(s, "a").await;
            tick().await;
            let b = plot(
                s,
                r#"{"name":"b","crs":"local","sensor":"ULS","forest_type":"tropical_dry"}"#,
            )
            .await;
            tick().await;
            let c = tls_plot(s, "c").await;
            s.create_job(&a.id, "default", None, None).await.unwrap();
            let all = |limit, offset| PlotFilter {
                limit,
                offset,
                ..PlotFilter::default()
            };
            let (rows, total) = s.plots(&all(10, 0)).await.unwrap();
            let names: Vec<_> = rows.iter().map(|r| r.name.as_str()).collect();
            assert_eq!((names, total), (vec!["a", "b", "c"], 3), "{}", s.backend());
            assert_eq!(rows[0].last_job_state.as_deref(), Some("queued"));
            assert_eq!(
                (
                    rows[1].last_job_state.as_deref(),
                    rows[1].last_status.as_deref()
                ),
                (None, None)
            );
            let (page, total) = s.plots(&all(1, 1)).await.unwrap();
            assert_eq!(
                (page.len(), page[0].id.as_str(), total),
                (1, b.id.as_str(), 3),
                "{}: the count ignores the page",
                s.backend()
            );
            let tls = PlotFilter {
                sensor: Some("TLS".into()),
                ..all(10, 0)
            };
            let (rows, total) = s.plots(&tls).await.unwrap();
            assert_eq!((rows.len(), total), (2, 2));
            let dry = PlotFilter {
                forest_type: Some("tropical_dry".into()),
                ..all(10, 0)
            };
            assert_eq!(s.plots(&dry).await.unwrap().1, 1);
            let since = PlotFilter {
                since: Some(c.created_at.clone()),
                ..all(10, 0)
            };
            assert!(
                s.plots(&since)
                    .await
                    .unwrap()
                    .0
                    .iter()
                    .any(|r| r.id == c.id)
            );
            let until = PlotFilter {
                until: Some("2000-01-01T00:00:00.000Z".into()),
                ..all(10, 0)
            };
            let (rows, total) = s.plots(&until).await.unwrap();
            assert!(rows.is_empty() && total == 0, "{}", s.backend());
        }
    }
}
