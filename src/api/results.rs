//! Results of finished runs: trees (JSON, CSV, GeoJSON), stem curves, plot summary, run
//! history and validation against the field inventory.
use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ApiResult};
use super::plots::plot_or_404;
use crate::pipeline::inventory::Validation;
use crate::pipeline::{CurveRow, PlotSummary, TreeRow};
use crate::store::{Role, RunRow};

#[derive(Deserialize, IntoParams)]
pub struct ResultQuery {
    /// A specific run (job id); default the latest.
    pub job: Option<String>,
    /// `json` (default), `csv` or `geojson` (trees only).
    pub format: Option<String>,
}

#[derive(Serialize, ToSchema)]
pub struct TreeList {
    pub plot_id: String,
    pub job_id: String,
    pub trees: Vec<TreeRow>,
}

#[derive(Serialize, ToSchema)]
pub struct SummaryOut {
    pub plot_id: String,
    pub run: RunRow,
    pub summary: PlotSummary,
}

async fn latest(st: &AppState, plot: &str, job: Option<&str>) -> ApiResult<(RunRow, PlotSummary)> {
    plot_or_404(st, plot).await?;
    st.store
        .run(plot, job)
        .await?
        .ok_or_else(|| ApiError::not_found("finished run for this plot"))
}

/// Trees of the latest (or a given) run.
#[utoipa::path(get, path = "/v1/plots/{id}/trees", params(ResultQuery), responses((status = 200, description = "the trees: JSON (default), CSV (`format=csv`, units in the column names) or RFC 7946 GeoJSON (`format=geojson`)", content((TreeList = "application/json"), (String = "text/csv"), (serde_json::Value = "application/geo+json"))), (status = 404, description = "no such plot, or no finished run"), (status = 422, description = "unknown format")))]
pub async fn trees(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<ResultQuery>,
) -> ApiResult<Response> {
    caller.need(Role::Read)?;
    let (run, _) = latest(&st, &id, q.job.as_deref()).await?;
    let trees = st.store.trees(&run.job_id).await?;
    match q.format.as_deref().unwrap_or("json") {
        "json" => Ok(Json(TreeList {
            plot_id: id,
            job_id: run.job_id,
            trees,
        })
        .into_response()),
        "csv" => Ok((
            [(header::CONTENT_TYPE, "text/csv")],
            crate::io::tables::trees_csv(&trees)?,
        )
            .into_response()),
        "geojson" => {
            let plot = plot_or_404(&st, &id).await?;
            Ok((
                [(header::CONTENT_TYPE, "application/geo+json")],
                Json(geojson(&trees, &plot.crs, &run.job_id)?),
            )
                .into_response())
        }
        other => Err(ApiError::unprocessable(format!(
            "format {other:?}: use json, csv or geojson"
        ))),
    }
}

#[derive(Serialize, ToSchema)]
pub struct CrownList {
    pub plot_id: String,
    pub job_id: String,
    /// Crowns in the run (before paging).
    pub total: usize,
    pub crowns: Vec<crate::pipeline::crowns::Crown>,
}

#[derive(Deserialize, IntoParams)]
pub struct CrownQuery {
    /// A specific run (job id); default the latest.
    pub job: Option<String>,
    /// `json` (default), `csv` (outline as WKT in the plot's CRS) or `geojson` (RFC 7946
    /// polygons).
    pub format: Option<String>,
    /// Crowns skipped, in id order (default 0).
    pub offset: Option<usize>,
    /// Crowns returned at most (default all).
    pub limit: Option<usize>,
}

/// Crowns of the latest (or a given) run, delineated from above (UAV and airborne plots, or
/// any run with `crowns.when = always`): apex, height, area, diameter, height percentiles,
/// volume, gap fraction and outline per crown, in id order (west to east), paged by `offset`
/// and `limit`.
#[utoipa::path(get, path = "/v1/plots/{id}/crowns", params(CrownQuery), responses((status = 200, description = "the crowns: JSON (default), CSV (`format=csv`) or RFC 7946 GeoJSON polygons (`format=geojson`)", content((CrownList = "application/json"), (String = "text/csv"), (serde_json::Value = "application/geo+json"))), (status = 404, description = "no such plot, or no finished run"), (status = 422, description = "unknown format")))]
pub async fn crowns(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<CrownQuery>,
) -> ApiResult<Response> {
    caller.need(Role::Read)?;
    let (run, summary) = latest(&st, &id, q.job.as_deref()).await?;
    let (total, crowns) = (st.store)
        .crowns(
            &run.job_id,
            q.offset.unwrap_or(0),
            q.limit.unwrap_or(usize::MAX),
        )
        .await?;
    match q.format.as_deref().unwrap_or("json") {
        "json" => Ok(Json(CrownList {
            plot_id: id,
            job_id: run.job_id,
            total,
            crowns,
        })
        .into_response()),
        "csv" => Ok((
            [(header::CONTENT_TYPE, "text/csv")],
            crate::io::tables::crowns_csv(&crowns)?,
        )
            .into_response()),
        "geojson" => Ok((
            [(header::CONTENT_TYPE, "application/geo+json")],
            Json(crate::io::outputs::crowns_geojson(&crowns, &summary.crs)?),
        )
            .into_response()),
        other => Err(ApiError::unprocessable(format!(
            "format {other:?}: use json, csv or geojson"
        ))),
    }
}

#[derive(Serialize, ToSchema)]
pub struct TreeQsmOut {
    pub job_id: String,
    pub tree: TreeRow,
    /// World coordinates; `parent` links cylinders into the branching structure.
    pub cylinders: Vec<crate::pipeline::qsm::Cylinder>,
}

#[derive(Deserialize, IntoParams)]
pub struct FormatQuery {
    /// `json` (default) or `csv`.
    pub format: Option<String>,
}

/// The cylinder model of one tree. The tree key is `<job_id>.<tree_id>`, as in the tree lists
/// (`job_id` there, `tree_id` per tree).
#[utoipa::path(get, path = "/v1/trees/{key}/qsm", params(("key" = String, Path, description = "<job_id>.<tree_id>"), FormatQuery), responses((status = 200, body = TreeQsmOut, description = "the tree and its cylinders"), (status = 404, description = "no such tree"), (status = 422, description = "bad key or format")))]
pub async fn tree_qsm(
    State(st): State<AppState>,
    caller: Caller,
    Path(key): Path<String>,
    Query(q): Query<FormatQuery>,
) -> ApiResult<Response> {
    caller.need(Role::Read)?;
    let (job, tree) = key
        .rsplit_once('.')
        .ok_or_else(|| ApiError::unprocessable("tree key must be <job_id>.<tree_id>"))?;
    let tree_id: u32 = tree
        .parse()
        .map_err(|_| ApiError::unprocessable(format!("tree id {tree:?} is not a number")))?;
    let (tree, cylinders) = st
        .store
        .tree_qsm(job, tree_id)
        .await?
        .ok_or_else(|| ApiError::not_found("tree"))?;
    match q.format.as_deref().unwrap_or("json") {
        "json" => Ok(Json(TreeQsmOut {
            job_id: job.into(),
            tree,
            cylinders,
        })
        .into_response()),
        "csv" => Ok((
            [(header::CONTENT_TYPE, "text/csv")],
            crate::io::tables::qsm_csv(&[crate::pipeline::TreeQsm { tree_id, cylinders }])?,
        )
            .into_response()),
        other => Err(ApiError::unprocessable(format!(
            "format {other:?}: use json or csv"
        ))),
    }
}

/// RFC 7946 GeoJSON: points in WGS 84 longitude/latitude (and the ground height), the bbox,
/// every tree field as properties (`x`, `y` in the plot's CRS). A local plot has no place on
/// the Earth: its features have null geometry (RFC 7946 §3.2) and no bbox.
fn geojson(trees: &[TreeRow], crs: &str, job: &str) -> ApiResult<serde_json::Value> {
    let native: Vec<[f64; 2]> = trees.iter().map(|t| [t.x, t.y]).collect();
    let lonlat = crate::crs::Crs::parse(crs)?.to_wgs84(&native)?;
    let features: Vec<serde_json::Value> = trees
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let geometry = lonlat.as_ref().map(|ll| {
                serde_json::json!({"type": "Point", "coordinates": [ll[i][0], ll[i][1], t.z_ground]})
            });
            serde_json::json!({"type": "Feature", "id": t.tree_id, "geometry": geometry, "properties": t})
        })
        .collect();
    let mut fc = serde_json::json!({"type": "FeatureCollection", "native_crs": crs, "job_id": job, "features": features});
    if let Some(ll) = lonlat.filter(|ll| !ll.is_empty()) {
        let (lo, la) = (ll.iter().map(|p| p[0]), ll.iter().map(|p| p[1]));
        fc["bbox"] = serde_json::json!([
            lo.clone().fold(f64::INFINITY, f64::min),
            la.clone().fold(f64::INFINITY, f64::min),
            lo.fold(f64::NEG_INFINITY, f64::max),
            la.fold(f64::NEG_INFINITY, f64::max)
        ]);
    }
    Ok(fc)
}

/// Stem curves of the latest (or a given) run.
#[utoipa::path(get, path = "/v1/plots/{id}/stem_curves", params(ResultQuery), responses((status = 200, body = Vec<CurveRow>, description = "stem diameters by height, per tree")))]
pub async fn curves(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<ResultQuery>,
) -> ApiResult<Response> {
    caller.need(Role::Read)?;
    let (run, _) = latest(&st, &id, q.job.as_deref()).await?;
    let curves = st.store.curves(&run.job_id).await?;
    if q.format.as_deref() == Some("csv") {
        return Ok((
            [(header::CONTENT_TYPE, "text/csv")],
            crate::io::tables::curves_csv(&curves)?,
        )
            .into_response());
    }
    Ok(Json(curves).into_response())
}

/// Plot stocks with intervals, counts, basal area, stage timings, parameters and version.
#[utoipa::path(get, path = "/v1/plots/{id}/summary", params(ResultQuery), responses((status = 200, body = SummaryOut, description = "the plot summary: status, stock and interval, QC"), (status = 404, description = "no such plot, or no finished run")))]
pub async fn summary(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<ResultQuery>,
) -> ApiResult<Json<SummaryOut>> {
    caller.need(Role::Read)?;
    let (run, summary) = latest(&st, &id, q.job.as_deref()).await?;
    Ok(Json(SummaryOut {
        plot_id: id,
        run,
        summary,
    }))
}

/// Registration report of the latest (or a given) run: per scan what tied it (targets, stems,
/// as given), its transform, residuals and ICP, and the QC verdict with its reasons.
#[utoipa::path(get, path = "/v1/plots/{id}/registration", params(ResultQuery), responses((status = 200, body = crate::pipeline::register::RegistrationReport, description = "the registration report of the run"), (status = 404, description = "no such plot, no finished run, or a run whose scans were not registered")))]
pub async fn registration(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<ResultQuery>,
) -> ApiResult<Json<crate::pipeline::register::RegistrationReport>> {
    caller.need(Role::Read)?;
    let (_, summary) = latest(&st, &id, q.job.as_deref()).await?;
    summary.registration.map(Json).ok_or_else(|| {
        ApiError::not_found("registration report: this run's scans were not registered (params.register.mode \"registered\")")
    })
}

#[derive(Deserialize, IntoParams)]
pub struct ReportQuery {
    /// A specific run (job id); default the latest.
    pub job: Option<String>,
    /// Cards for every tree, not only the flagged ones.
    #[serde(default)]
    pub all: bool,
}

/// The plot report of the latest (or a given) run: one self-contained HTML page (no script, no
/// network) with the stock and its Monte Carlo distribution and error sources, the stem map
/// (each marker `data-tree-id`), the flagged trees' cross-sections and stem curves, terrain
/// and canopy, registration QC, the inventory comparison when the plot has one, and the
/// parameters, their hash, the version and the input hashes.
#[utoipa::path(get, path = "/v1/plots/{id}/report", params(ReportQuery), responses((status = 200, description = "the report", content_type = "text/html", body = String), (status = 404, description = "no such plot, or no finished run")))]
pub async fn report(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<ReportQuery>,
) -> ApiResult<Response> {
    caller.need(Role::Read)?;
    let (run, summary) = latest(&st, &id, q.job.as_deref()).await?;
    let trees = st.store.trees(&run.job_id).await?;
    let curves = st.store.curves(&run.job_id).await?;
    let figures = st.store.figures(&run.job_id).await?;
    let matched = match st.store.inventory(&id).await? {
        Some(csv) => Some(crate::app::validate_with_reference(
            &trees,
            csv.as_bytes(),
            &summary.provenance.params.matching,
        )?),
        None => None,
    }
    .filter(|(reference, _)| !reference.is_empty());
    // The cylinder models of the trees that get a card.
    let mut qsm = Vec::new();
    for t in trees.iter().filter(|t| q.all || !t.flags.is_empty()) {
        if let Some((_, cylinders)) = st.store.tree_qsm(&run.job_id, t.tree_id).await? {
            qsm.push(crate::pipeline::TreeQsm {
                tree_id: t.tree_id,
                cylinders,
            });
        }
    }
    let html = crate::io::html::html(&crate::io::html::Report {
        summary: &summary,
        trees: &trees,
        curves: &curves,
        figures: &figures,
        qsm: &qsm,
        inventory: matched
            .as_ref()
            .map(|(reference, validation)| crate::io::html::Inventory {
                validation,
                reference,
            }),
        all_trees: q.all,
    });
    // Nothing in it may load: the page is complete offline.
    Ok((
        [
            (header::CONTENT_TYPE, "text/html; charset=utf-8"),
            (
                header::CONTENT_SECURITY_POLICY,
                "default-src 'none'; style-src 'unsafe-inline'; img-src data:",
            ),
        ],
        html,
    )
        .into_response())
}

/// Every finished run of the plot, oldest first (results of earlier runs stay queryable with `?job=`).
#[utoipa::path(get, path = "/v1/plots/{id}/runs", responses((status = 200, body = Vec<RunRow>, description = "finished runs, newest first")))]
pub async fn runs(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> ApiResult<Json<Vec<RunRow>>> {
    caller.need(Role::Read)?;
    plot_or_404(&st, &id).await?;
    Ok(Json(st.store.runs(&id).await?))
}

/// Detected trees of the latest (or a given) run against the plot's field inventory.
#[utoipa::path(get, path = "/v1/plots/{id}/validation", params(ResultQuery), responses((status = 200, body = Validation, description = "detection and DBH/height agreement with the inventory"), (status = 404, description = "no run or no inventory")))]
pub async fn validation(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<ResultQuery>,
) -> ApiResult<Json<Validation>> {
    caller.need(Role::Read)?;
    let (run, summary) = latest(&st, &id, q.job.as_deref()).await?;
    let csv = st
        .store
        .inventory(&id)
        .await?
        .ok_or_else(|| ApiError::not_found("inventory for this plot"))?;
    let trees = st.store.trees(&run.job_id).await?;
    Ok(Json(crate::app::validate(
        &trees,
        csv.as_bytes(),
        &summary.provenance.params.matching,
    )?))
}
