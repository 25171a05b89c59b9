//! Areas (issue 35): an area's request, its tiles (uploaded to the area's plot and run as its
//! tile sub-jobs), its calibration plots (listed, or chosen by location), and each run's map,
//! crowns, total and report.
use axum::Json;
use axum::body::Bytes;
use axum::extract::{Path, Query, State};
use axum::http::{StatusCode, header};
use axum::response::{Html, IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ApiResult};
use crate::app::area::Known;
use crate::area::AreaResult;
use crate::area::link::TreeRef;
use crate::area::request::{AreaRequest, PlotRef};
use crate::store::{AreaRow, AreaRunRow, JobRow, PlotRow, Role};

/// An area: its row, its request and where its tiles go.
#[derive(Serialize, ToSchema)]
pub struct AreaDetail {
    #[serde(flatten)]
    pub area: AreaRow,
    pub request: AreaRequest,
    /// Tiles uploaded so far.
    pub tiles: usize,
    /// Where tiles are uploaded (`POST`, one LAS/LAZ per request; resumable: tus at
    /// `/v1/plots/{plot_id}/uploads`).
    pub upload: String,
}

/// A page of areas.
#[derive(Serialize, ToSchema)]
pub struct AreaList {
    pub items: Vec<AreaRow>,
    pub total: i64,
    pub limit: i64,
    pub offset: i64,
}

/// Paging of the area list.
#[derive(Deserialize, IntoParams)]
pub struct AreaPage {
    /// 1–1000 (default 100).
    pub limit: Option<i64>,
    pub offset: Option<i64>,
}

/// An area run's total.
#[derive(Serialize, ToSchema)]
pub struct AreaSummary {
    pub area_id: String,
    /// The run (job id).
    pub job_id: String,
    pub created_at: String,
    /// The total in Mg C and Mg CO₂e with their intervals, the model, its diagnostics and
    /// the flags.
    pub result: AreaResult,
}

/// Which run of the area.
#[derive(Deserialize, IntoParams)]
pub struct RunQuery {
    /// A specific run (job id); default the latest.
    pub job: Option<String>,
}

/// Which map.
#[derive(Deserialize, IntoParams)]
pub struct MapQuery {
    /// A specific run (job id); default the latest.
    pub job: Option<String>,
    /// `carbon` (Mg C ha⁻¹, default) or `se` (its standard error).
    pub layer: Option<String>,
}

/// A page of crowns.
#[derive(Deserialize, IntoParams)]
pub struct CrownPage {
    /// A specific run (job id); default the latest.
    pub job: Option<String>,
    /// 1–10000 (default 1000).
    pub limit: Option<usize>,
    pub offset: Option<usize>,
}

async fn area_or_404(st: &AppState, id: &str) -> ApiResult<AreaRow> {
    st.store
        .area(id)
        .await?
        .ok_or_else(|| ApiError::not_found("area"))
}

async fn run_or_404(
    st: &AppState,
    id: &str,
    job: Option<&str>,
) -> ApiResult<(AreaRow, AreaRunRow)> {
    let area = area_or_404(st, id).await?;
    let run = st
        .store
        .area_run(id, job)
        .await?
        .ok_or_else(|| ApiError::not_found("finished run of this area"))?;
    Ok((area, run))
}

/// Register an area.
#[utoipa::path(post, path = "/v1/areas", request_body = AreaRequest, responses(
    (status = 201, body = AreaDetail, description = "created; upload its tiles to `upload`, then queue a run"), (status = 401, description = "no or unknown token"), (status = 403, description = "needs the submit role"), (status = 422, description = "a field is invalid, a listed plot is unknown or in another CRS; the message names it")))]
pub async fn create_area(
    State(st): State<AppState>,
    caller: Caller,
    body: Bytes,
) -> ApiResult<(StatusCode, Json<AreaDetail>)> {
    caller.need(Role::Submit)?;
    let req = AreaRequest::from_service_json(&body)?;
    for r in &req.plots {
        if let Some(id) = &r.plot {
            listed_plot(&st, id, &req.crs).await?;
        }
    }
    let params = req.params.clone().unwrap_or_else(|| serde_json::json!({}));
    let meta = crate::app::area::tiles_meta(&req, params)?;
    crate::app::RunPlan::resolve(&meta, None, None)?;
    let area = st
        .store
        .insert_area(&req, &meta, Some(&caller.token_id))
        .await?;
    st.store
        .audit(
            Some(&caller.token_id),
            "area.create",
            &area.id,
            Some(&area.name),
        )
        .await?;
    tracing::info!(area = %area.id, name = %area.name, "area created");
    Ok((StatusCode::CREATED, Json(detail(&st, area).await?)))
}

async fn detail(st: &AppState, area: AreaRow) -> ApiResult<AreaDetail> {
    let tiles = st.store.scans(&area.plot_id, None).await?.len();
    Ok(AreaDetail {
        request: area.request()?,
        tiles,
        upload: format!("/v1/plots/{}/scans", area.plot_id),
        area,
    })
}

/// A listed calibration plot: it exists and shares the area's CRS.
async fn listed_plot(st: &AppState, id: &str, crs: &str) -> ApiResult<PlotRow> {
    let plot =
        st.store.plot(id).await?.ok_or_else(|| {
            ApiError::unprocessable(format!("calibration plot {id}: no such plot"))
        })?;
    if plot.crs != crs {
        return Err(ApiError::unprocessable(format!(
            "calibration plot `{}` ({id}) is in {}; the area is in {crs}",
            plot.name, plot.crs
        )));
    }
    if st.store.is_area_plot(id).await? {
        return Err(ApiError::unprocessable(format!(
            "calibration plot {id} holds an area's tiles; list TLS or field plots"
        )));
    }
    Ok(plot)
}

/// List areas, oldest first.
#[utoipa::path(get, path = "/v1/areas", params(AreaPage), responses((status = 200, body = AreaList, description = "one page of areas"), (status = 401, description = "no or unknown token")))]
pub async fn list_areas(
    State(st): State<AppState>,
    caller: Caller,
    Query(q): Query<AreaPage>,
) -> ApiResult<Json<AreaList>> {
    caller.need(Role::Read)?;
    let limit = q.limit.unwrap_or(100).clamp(1, 1000);
    let offset = q.offset.unwrap_or(0).max(0);
    let (items, total) = st.store.areas(limit, offset).await?;
    Ok(Json(AreaList {
        items,
        total,
        limit,
        offset,
    }))
}

/// One area: its request and tiles.
#[utoipa::path(get, path = "/v1/areas/{id}", responses((status = 200, body = AreaDetail, description = "the area"), (status = 401, description = "no or unknown token"), (status = 404, description = "no such area")))]
pub async fn get_area(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> ApiResult<Json<AreaDetail>> {
    caller.need(Role::Read)?;
    let area = area_or_404(&st, &id).await?;
    Ok(Json(detail(&st, area).await?))
}

/// Queue a run of the area: its tiles through the chain (as tile sub-jobs any worker takes),
/// the model fitted on the calibration plots as they are now, the map and total.
#[utoipa::path(post, path = "/v1/areas/{id}/jobs", responses(
    (status = 202, body = JobRow, description = "queued; follow it at `/v1/jobs/{id}`"), (status = 401, description = "no or unknown token"), (status = 403, description = "needs the submit role"), (status = 404, description = "no such area"), (status = 422, description = "no tiles, no calibration plot, a plot without carbon or outline, or fewer plots than the model's parameters; the message names it")))]
pub async fn create_area_job(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> ApiResult<(StatusCode, Json<JobRow>)> {
    caller.need(Role::Submit)?;
    let area = area_or_404(&st, &id).await?;
    let req = area.request()?;
    let plot = super::plots::plot_or_404(&st, &area.plot_id).await?;
    let none = super::plots::CampaignQuery { campaign: None };
    let campaign = super::plots::campaign_of(&st, &plot, &none).await?;
    if st
        .store
        .scans(&area.plot_id, Some(&campaign))
        .await?
        .is_empty()
    {
        return Err(ApiError::unprocessable(format!(
            "area {id} has no tiles; upload them to /v1/plots/{}/scans",
            area.plot_id
        )));
    }
    let known = calibration(&st, &req).await?;
    if known.is_empty() {
        return Err(crate::area::request::no_plots().into());
    }
    req.area.check_plots(known.len())?;
    let overrides = crate::app::area::tiles_params(&req, &crate::app::area::footprints(&known))?;
    let job = st
        .store
        .create_area_job(&area, &campaign, &overrides, &known, Some(&caller.token_id))
        .await?;
    st.store
        .audit(
            Some(&caller.token_id),
            "area.run",
            &job.id,
            Some(&format!("area {id}, {} calibration plots", known.len())),
        )
        .await?;
    st.jobs.wake();
    tracing::info!(area = %id, job = %job.id, plots = known.len(), "area run queued");
    Ok((StatusCode::ACCEPTED, Json(job)))
}

/// The calibration plots of `req` as they are now: the listed ones (service plots and field
/// plots), or, none listed, every plot in the area's CRS with carbon and an outline whose
/// centre lies inside the boundary.
async fn calibration(st: &AppState, req: &AreaRequest) -> ApiResult<Vec<Known>> {
    let mut out = Vec::new();
    if req.plots.is_empty() {
        for plot in st.store.plots_in(&req.crs).await? {
            let given = PlotRef::default();
            if let Ok(k) = service_plot(st, &plot, &given).await
                && inside(req, &k)
            {
                out.push(k);
            }
        }
        return Ok(out);
    }
    for (n, r) in req.plots.iter().enumerate() {
        out.push(match &r.plot {
            Some(id) => service_plot(st, &listed_plot(st, id, &req.crs).await?, r).await?,
            None => field_plot(n, r)?,
        });
    }
    Ok(out)
}

fn inside(req: &AreaRequest, k: &Known) -> bool {
    let c = crate::pipeline::grid::center(&k.geometry);
    req.boundary
        .as_deref()
        .is_none_or(|b| crate::plot::point_in_polygon(b, c[0], c[1]))
}

/// A service plot's latest run as a calibration plot.
async fn service_plot(st: &AppState, plot: &PlotRow, given: &PlotRef) -> ApiResult<Known> {
    let name = &plot.name;
    let (run, summary) = st.store.run(&plot.id, None).await?.ok_or_else(|| {
        ApiError::unprocessable(format!(
            "calibration plot `{name}` ({}) has no finished run",
            plot.id
        ))
    })?;
    let carbon = summary.carbon.as_ref().ok_or_else(|| {
        ApiError::unprocessable(format!(
            "calibration plot `{name}` has no carbon (status {}): it cannot calibrate",
            summary.status.as_str()
        ))
    })?;
    let geometry = (given.geometry.clone())
        .or(summary.geometry.clone())
        .or(plot.meta()?.geometry)
        .ok_or_else(|| {
            ApiError::unprocessable(format!(
                "calibration plot `{name}` records no outline; give `geometry`"
            ))
        })?;
    let trees = (st.store.trees(&run.job_id).await?.into_iter())
        .filter(|t| t.inside_plot && t.carbon.agb_kg.is_finite())
        .map(|t| TreeRef {
            plot: name.clone(),
            tree_id: t.tree_id,
            x: t.x,
            y: t.y,
            height_m: t.height_m.filter(|h| h.is_finite() && *h > 0.0),
            agb_kg: t.carbon.agb_kg,
        })
        .collect();
    Ok(Known {
        name: name.clone(),
        trees,
        geometry,
        carbon: carbon.carbon_mg_ha.mean,
        sd: carbon.carbon_mg_ha.sd,
    })
}

/// A field plot given with its figures.
fn field_plot(n: usize, r: &PlotRef) -> ApiResult<Known> {
    let need = |what: &str| {
        ApiError::unprocessable(format!(
            "calibration plots[{n}]: a field plot needs `{what}` (or name a service plot in `plot`)"
        ))
    };
    let sd = r.sd_mg_ha.ok_or_else(|| need("sd_mg_ha"))?;
    let carbon = r.carbon_mg_ha.ok_or_else(|| need("carbon_mg_ha"))?;
    if !(carbon.is_finite() && carbon >= 0.0 && sd.is_finite() && sd >= 0.0) {
        return Err(need("carbon_mg_ha and sd_mg_ha finite and not negative"));
    }
    Ok(Known {
        name: r.name.clone().ok_or_else(|| need("name"))?,
        trees: Vec::new(),
        geometry: r.geometry.clone().ok_or_else(|| need("geometry"))?,
        carbon,
        sd,
    })
}

/// The area's total: Mg C and Mg CO₂e with their intervals, the model and its diagnostics.
#[utoipa::path(get, path = "/v1/areas/{id}/summary", params(RunQuery), responses((status = 200, body = AreaSummary, description = "the latest (or a given) run's total"), (status = 401, description = "no or unknown token"), (status = 404, description = "no such area, or no finished run")))]
pub async fn area_summary(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<RunQuery>,
) -> ApiResult<Json<AreaSummary>> {
    caller.need(Role::Read)?;
    let (_, run) = run_or_404(&st, &id, q.job.as_deref()).await?;
    Ok(Json(AreaSummary {
        area_id: id,
        job_id: run.job_id,
        created_at: run.created_at,
        result: run.outcome.result,
    }))
}

/// The carbon map (Mg C ha⁻¹) or its standard error, a tiled GeoTIFF in the area's CRS.
#[utoipa::path(get, path = "/v1/areas/{id}/map", params(MapQuery), responses((status = 200, description = "the map, one band of 32-bit floats, nodata −9999", content_type = "image/tiff", body = Vec<u8>), (status = 401, description = "no or unknown token"), (status = 404, description = "no such area, or no finished run"), (status = 422, description = "unknown layer")))]
pub async fn area_map(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<MapQuery>,
) -> ApiResult<Response> {
    caller.need(Role::Read)?;
    let file = match q.layer.as_deref().unwrap_or("carbon") {
        "carbon" => crate::io::area::MAP,
        "se" => crate::io::area::MAP_SE,
        other => {
            return Err(ApiError::unprocessable(format!(
                "layer {other:?}: use carbon or se"
            )));
        }
    };
    let (area, run) = run_or_404(&st, &id, q.job.as_deref()).await?;
    let cell = cell_m(&area)?;
    let cells = run.outcome.cells;
    let bytes = tokio::task::spawn_blocking(move || -> crate::error::Result<Vec<u8>> {
        let dir = tempfile::tempdir()?;
        crate::io::area::write_maps(dir.path(), &cells, cell, &area.crs)?;
        Ok(std::fs::read(dir.path().join(file))?)
    })
    .await
    .map_err(|e| ApiError::from(crate::error::Error::internal(format!("map: {e}"))))??;
    let name = format!("attachment; filename=\"{id}.{file}\"");
    Ok((
        [
            (header::CONTENT_TYPE, "image/tiff".to_string()),
            (header::CONTENT_DISPOSITION, name),
        ],
        bytes,
    )
        .into_response())
}

/// The cell size the area's tiles ran with.
fn cell_m(area: &AreaRow) -> ApiResult<f64> {
    let req = area.request()?;
    let params = req.params.clone().unwrap_or_else(|| serde_json::json!({}));
    let meta = crate::app::area::tiles_meta(&req, params)?;
    Ok(crate::app::RunPlan::resolve(&meta, None, None)?
        .params
        .grid
        .cell_m)
}

/// The predicted cells (CSV: centre, area, carbon and its standard error, flags, metrics).
#[utoipa::path(get, path = "/v1/areas/{id}/cells", params(RunQuery), responses((status = 200, description = "one row per cell", content_type = "text/csv", body = String), (status = 401, description = "no or unknown token"), (status = 404, description = "no such area, or no finished run")))]
pub async fn area_cells(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<RunQuery>,
) -> ApiResult<Response> {
    caller.need(Role::Read)?;
    let (_, run) = run_or_404(&st, &id, q.job.as_deref()).await?;
    let csv = crate::io::area::cells_csv(&run.outcome.cells)?;
    Ok(([(header::CONTENT_TYPE, "text/csv")], csv).into_response())
}

/// The area's crowns as RFC 7946 GeoJSON polygons (WGS 84), a page at a time, each with its
/// AGB by the crown model and the TLS tree it was linked to.
#[utoipa::path(get, path = "/v1/areas/{id}/crowns", params(CrownPage), responses((status = 200, description = "a FeatureCollection; `total` counts every crown", content_type = "application/geo+json", body = serde_json::Value), (status = 401, description = "no or unknown token"), (status = 404, description = "no such area, or no finished run")))]
pub async fn area_crowns(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<CrownPage>,
) -> ApiResult<Response> {
    caller.need(Role::Read)?;
    let (area, run) = run_or_404(&st, &id, q.job.as_deref()).await?;
    let limit = q.limit.unwrap_or(1000).clamp(1, 10_000);
    let (total, page) = (st.store)
        .crowns(&run.job_id, q.offset.unwrap_or(0), limit)
        .await?;
    let mut g = crate::io::outputs::crowns_geojson(&page, &area.crs)?;
    let agb: std::collections::HashMap<u32, &crate::area::CrownAgb> =
        (run.outcome.crown_agb.iter())
            .map(|a| (a.crown_id, a))
            .collect();
    if let Some(fs) = g["features"].as_array_mut() {
        for (f, c) in fs.iter_mut().zip(&page) {
            let a = agb.get(&c.crown_id);
            f["properties"]["agb_kg"] = a.map(|a| a.agb_kg).into();
            f["properties"]["linked"] = a.and_then(|a| a.linked.clone()).into();
        }
    }
    g["total"] = total.into();
    g["job_id"] = run.job_id.into();
    Ok(([(header::CONTENT_TYPE, "application/geo+json")], Json(g)).into_response())
}

/// The area's page for a verifier: the total and its interval, its sources, the model and
/// its cross-validation, the flags.
#[utoipa::path(get, path = "/v1/areas/{id}/report", params(RunQuery), responses((status = 200, description = "the report", content_type = "text/html", body = String), (status = 401, description = "no or unknown token"), (status = 404, description = "no such area, or no finished run")))]
pub async fn area_report(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<RunQuery>,
) -> ApiResult<Html<String>> {
    caller.need(Role::Read)?;
    let (area, run) = run_or_404(&st, &id, q.job.as_deref()).await?;
    Ok(Html(crate::io::area::report(
        &area.request()?,
        &run.outcome.result,
    )))
}
