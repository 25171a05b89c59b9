//! Campaigns of a plot (repeat scans of a permanent plot) and the change between two of them.
use axum::Json;
use axum::body::Bytes;
use axum::extract::{Path, Query, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ApiResult};
use super::plots::{date_of_label, plot_or_404};
use crate::change::{Change, ChangeParams, Epoch, EpochTree, Monument};
use crate::cloud::Cloud;
use crate::geometry::raster::Raster;
use crate::plot::CampaignTag;
use crate::store::{CampaignRow, Role};

/// The plot's campaigns, by date.
#[utoipa::path(get, path = "/v1/plots/{id}/campaigns", responses((status = 200, body = Vec<CampaignRow>, description = "the campaigns, by date (undated last)"), (status = 404, description = "no such plot")))]
pub async fn list_campaigns(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> ApiResult<Json<Vec<CampaignRow>>> {
    caller.need(Role::Read)?;
    plot_or_404(&st, &id).await?;
    Ok(Json(st.store.campaigns(&id).await?))
}

/// What a campaign's PUT may set.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CampaignUpdate {
    /// Its date, ISO (`YYYY-MM-DD`, `YYYY-MM` or `YYYY`).
    pub date: Option<String>,
    /// `true` makes it the plot's reference frame (only `true` is meaningful: another
    /// campaign becomes the reference by its own PUT).
    #[serde(default)]
    pub reference: bool,
    /// The monuments measured in it, its frame (m); replaces the earlier list.
    pub monuments: Option<Vec<Monument>>,
}

/// Create a campaign or set its date, monuments or reference role.
#[utoipa::path(put, path = "/v1/plots/{id}/campaigns/{label}", request_body = CampaignUpdate, responses((status = 200, body = CampaignRow, description = "the campaign as stored"), (status = 404, description = "no such plot"), (status = 422, description = "a bad label, date or monument")))]
pub async fn put_campaign(
    State(st): State<AppState>,
    caller: Caller,
    Path((id, label)): Path<(String, String)>,
    body: Bytes,
) -> ApiResult<Json<CampaignRow>> {
    caller.need(Role::Submit)?;
    plot_or_404(&st, &id).await?;
    crate::plot::check_campaign(&label).map_err(ApiError::from)?;
    let u: CampaignUpdate = serde_json::from_slice(&body)
        .map_err(|e| ApiError::unprocessable(format!("campaign: {e}")))?;
    check_update(&u)?;
    st.store
        .ensure_campaign(&id, &label, u.date.as_deref().or(date_of_label(&label)))
        .await?;
    st.store
        .update_campaign(
            &id,
            &label,
            u.date.as_deref(),
            u.monuments.as_deref(),
            u.reference,
        )
        .await?;
    st.store
        .audit(
            Some(&caller.token_id),
            "campaign.put",
            &id,
            Some(&format!("campaign {label}")),
        )
        .await?;
    let row = st.store.campaign(&id, &label).await?;
    Ok(Json(row.ok_or_else(|| ApiError::not_found("campaign"))?))
}

/// A date that parses; monuments with names and finite positions, each named once.
fn check_update(u: &CampaignUpdate) -> ApiResult<()> {
    if let Some(d) = &u.date
        && crate::plot::campaign_date(d).is_none()
    {
        return Err(ApiError::unprocessable(format!(
            "date {d:?}: an ISO date (YYYY-MM-DD, YYYY-MM or YYYY)"
        )));
    }
    let mut seen = std::collections::HashSet::new();
    for (k, m) in u.monuments.iter().flatten().enumerate() {
        if m.id.is_empty() || m.id.len() > 100 || !seen.insert(&m.id) {
            return Err(ApiError::unprocessable(format!(
                "monuments[{k}]: a name of 1 to 100 characters, each monument once"
            )));
        }
        if !m.xyz.iter().all(|v| v.is_finite() && v.abs() < 1e8) {
            return Err(ApiError::unprocessable(format!(
                "monuments[{k}] ({}): finite coordinates",
                m.id
            )));
        }
    }
    Ok(())
}

/// Which two campaigns to compare, and how.
#[derive(Deserialize, IntoParams)]
pub struct ChangeQuery {
    /// The earlier campaign; default the plot's reference campaign.
    pub from: Option<String>,
    /// The later campaign; default the latest other campaign (by date, then creation).
    pub to: Option<String>,
    /// Years between them; default from the campaigns' dates.
    pub years: Option<f64>,
    /// `json` (default), `csv` (one row per tree), `geojson` (the trees by fate) or `html`
    /// (the change report).
    pub format: Option<String>,
}

/// The change between two campaigns of the plot: the later co-registered to the earlier
/// (monuments, else the stems), trees matched with their fates, growth and carbon change per
/// tree and per plot with the paired interval beside the naive one.
#[utoipa::path(get, path = "/v1/plots/{id}/change", params(ChangeQuery), responses(
    (status = 200, description = "the change: JSON (default), CSV (`format=csv`), RFC 7946 GeoJSON (`format=geojson`) or the HTML report (`format=html`)", content((Change = "application/json"), (String = "text/csv"), (serde_json::Value = "application/geo+json"), (String = "text/html"))),
    (status = 404, description = "no such plot or campaign"),
    (status = 422, description = "one campaign only, a campaign without a run or a measured stock, or an unknown format")))]
pub async fn change(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<ChangeQuery>,
) -> ApiResult<Response> {
    caller.need(Role::Read)?;
    plot_or_404(&st, &id).await?;
    let format = q.format.as_deref().unwrap_or("json");
    if !matches!(format, "json" | "csv" | "geojson" | "html") {
        return Err(ApiError::unprocessable(format!(
            "format {format:?}: use json, csv, geojson or html"
        )));
    }
    let (from, to) = pair(&st, &id, &q).await?;
    let (a, b) = (epoch(&st, &id, &from).await?, epoch(&st, &id, &to).await?);
    let years = q.years;
    let c = tokio::task::spawn_blocking(move || {
        crate::change::run(&a, &b, years, &ChangeParams::default())
    })
    .await
    .map_err(|e| {
        ApiError::new(
            axum::http::StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            e.to_string(),
        )
    })??;
    respond(&c, format)
}

/// The two campaigns of `q`, defaults filled in; a plot with one campaign is a 422.
async fn pair(st: &AppState, id: &str, q: &ChangeQuery) -> ApiResult<(CampaignRow, CampaignRow)> {
    let all = st.store.campaigns(id).await?;
    let named = |label: &str| {
        all.iter()
            .find(|c| c.label == label)
            .cloned()
            .ok_or_else(|| ApiError::not_found(&format!("campaign {label}")))
    };
    let from = match &q.from {
        Some(l) => named(l)?,
        None => all
            .iter()
            .find(|c| c.reference)
            .cloned()
            .ok_or_else(|| ApiError::unprocessable("the plot has no campaigns yet"))?,
    };
    let to = match &q.to {
        Some(l) => named(l)?,
        None => all
            .iter()
            .rev()
            .find(|c| c.label != from.label)
            .cloned()
            .ok_or_else(|| {
                ApiError::unprocessable(format!(
                    "one campaign only: the plot has campaign {} alone; upload the rescan with ?campaign=",
                    from.label
                ))
            })?,
    };
    if from.label == to.label {
        return Err(ApiError::unprocessable(format!(
            "one campaign only: {} was given as both campaigns",
            from.label
        )));
    }
    Ok((from, to))
}

/// One campaign as the change reads it: its latest run, its trees and sections, its monuments.
async fn epoch(st: &AppState, id: &str, c: &CampaignRow) -> ApiResult<Epoch> {
    let (run, mut summary) = st.store.campaign_run(id, &c.label).await?.ok_or_else(|| {
        ApiError::unprocessable(format!(
            "campaign {} has no succeeded run: submit a job with ?campaign={}",
            c.label, c.label
        ))
    })?;
    // The campaign's date as stored now (a PUT may have dated it after the run).
    summary.campaign = Some(CampaignTag {
        label: c.label.clone(),
        date: c
            .date
            .clone()
            .or_else(|| summary.campaign.as_ref().and_then(|t| t.date.clone())),
    });
    let mut trees: Vec<EpochTree> = st
        .store
        .trees(&run.job_id)
        .await?
        .into_iter()
        .map(|row| EpochTree {
            row,
            sections: Vec::new(),
        })
        .collect();
    for s in st.store.curves(&run.job_id).await? {
        if let Some(t) = trees.iter_mut().find(|t| t.row.tree_id == s.tree_id) {
            t.sections.push(s);
        }
    }
    let (chm, cloud) = surfaces(st, &run.job_id, summary.origin, &c.label).await?;
    Ok(Epoch {
        label: c.label.clone(),
        summary,
        trees,
        monuments: c.monuments.clone(),
        chm,
        cloud,
    })
}

/// The surface height and the ground and lower stems the run of `job_id` kept (none for a
/// run from before they were kept), read from the scan store.
async fn surfaces(
    st: &AppState,
    job_id: &str,
    origin: [f64; 3],
    label: &str,
) -> ApiResult<(Option<Raster>, Option<Cloud>)> {
    let kept = st.store.surfaces(job_id).await?;
    let files = crate::io::campaign::Surfaces {
        cloud: fetched(st, &kept.stable).await?,
        dsm: fetched(st, &kept.dsm).await?,
        dtm: fetched(st, &kept.dtm).await?,
    };
    let label = label.to_string();
    // Written by our own worker, thinned: no point bound beyond the file's.
    tokio::task::spawn_blocking(move || files.read(origin, Some(u64::MAX), &label))
        .await
        .map_err(|e| ApiError::from(crate::error::Error::internal(e.to_string())))?
        .map_err(ApiError::from)
}

/// The file on this machine holding a stored location, when there is one.
async fn fetched(
    st: &AppState,
    location: &Option<String>,
) -> ApiResult<Option<std::path::PathBuf>> {
    match location {
        Some(l) => Ok(Some(st.blobs.local(l).await?)),
        None => Ok(None),
    }
}

fn respond(c: &Change, format: &str) -> ApiResult<Response> {
    Ok(match format {
        "csv" => (
            [(header::CONTENT_TYPE, "text/csv")],
            crate::io::campaign::trees_csv(c)?,
        )
            .into_response(),
        "geojson" => (
            [(header::CONTENT_TYPE, "application/geo+json")],
            Json(crate::io::campaign::geojson(c)?),
        )
            .into_response(),
        "html" => (
            [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
            crate::io::change_report::html(c),
        )
            .into_response(),
        _ => Json(c).into_response(),
    })
}
