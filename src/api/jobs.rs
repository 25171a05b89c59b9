//! Processing jobs: queue, status, cancel.
use axum::Json;
use axum::body::Bytes;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ApiResult};
use super::plots::plot_or_404;
use crate::store::{JobRow, JobState, Role, StageRow};

/// Optional body of a job request.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JobRequest {
    /// Partial parameter overrides, merged over the plot's.
    #[schema(value_type = Option<Object>)]
    pub params: Option<serde_json::Value>,
}

#[derive(Serialize, ToSchema)]
pub struct JobStatus {
    #[serde(flatten)]
    pub job: JobRow,
    /// Stages that ran, with timings (filled once the job finished).
    pub stages: Vec<StageRow>,
    /// A plot run as tiles (`params.tiles`): each tile, its state, worker, points and time.
    pub tiles: Vec<crate::store::TileRow>,
}

#[derive(Deserialize, IntoParams)]
pub struct JobQuery {
    pub plot_id: Option<String>,
    #[param(value_type = Option<crate::store::JobState>)]
    pub state: Option<String>,
    pub limit: Option<i64>,
    pub offset: Option<i64>,
}

/// Queue a processing job for the plot.
#[utoipa::path(post, path = "/v1/plots/{id}/jobs", params(super::plots::CampaignQuery), request_body = Option<JobRequest>, responses(
    (status = 202, body = JobRow, description = "queued"), (status = 404, description = "no such plot"), (status = 422, description = "the campaign has no scans, or a parameter is unknown / out of range")))]
pub async fn create_job(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(q): Query<super::plots::CampaignQuery>,
    body: Bytes,
) -> ApiResult<(StatusCode, Json<JobRow>)> {
    caller.need(Role::Submit)?;
    let plot = plot_or_404(&st, &id).await?;
    let req: JobRequest = if body.iter().all(u8::is_ascii_whitespace) {
        JobRequest { params: None }
    } else {
        serde_json::from_slice(&body)
            .map_err(|e| ApiError::unprocessable(format!("job request: {e}")))?
    };
    crate::app::RunPlan::resolve(&plot.meta()?, req.params.as_ref(), None)?;
    let campaign = super::plots::campaign_of(&st, &plot, &q).await?;
    if st.store.scans(&id, Some(&campaign)).await?.is_empty() {
        return Err(ApiError::unprocessable(format!(
            "campaign {campaign} of the plot has no scans; upload one first"
        )));
    }
    let job = st
        .store
        .create_job(&id, &campaign, req.params.as_ref(), Some(&caller.token_id))
        .await?;
    st.store
        .audit(
            Some(&caller.token_id),
            "job.submit",
            &job.id,
            Some(&format!("plot {id}, campaign {campaign}")),
        )
        .await?;
    st.jobs.wake();
    tracing::info!(plot = %id, job = %job.id, "job queued");
    Ok((StatusCode::ACCEPTED, Json(job)))
}

async fn job_or_404(st: &AppState, id: &str) -> ApiResult<JobRow> {
    st.store
        .job(id)
        .await?
        .ok_or_else(|| ApiError::not_found("job"))
}

/// Job state, stage, progress (0–1), timings and error text.
#[utoipa::path(get, path = "/v1/jobs/{id}", responses((status = 200, body = JobStatus, description = "the job, its stage and progress"), (status = 404, description = "no such job")))]
pub async fn get_job(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> ApiResult<Json<JobStatus>> {
    caller.need(Role::Read)?;
    let job = job_or_404(&st, &id).await?;
    let stages = st.store.stages(&id).await?;
    let tiles = st.store.tiles(&id).await?;
    Ok(Json(JobStatus { job, stages, tiles }))
}

/// Cancel a queued or running job (a running one stops at its next stage boundary).
#[utoipa::path(delete, path = "/v1/jobs/{id}", responses((status = 200, body = JobRow, description = "cancelled"), (status = 404, description = "no such job"), (status = 409, description = "already finished")))]
pub async fn cancel_job(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> ApiResult<Json<JobRow>> {
    caller.need(Role::Submit)?;
    let job = job_or_404(&st, &id).await?;
    if job.state.is_terminal() {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "finished",
            format!("job is already {}", job.state.as_str()),
        ));
    }
    let row = st
        .store
        .request_cancel(&id)
        .await?
        .ok_or_else(|| ApiError::not_found("job"))?;
    st.jobs.cancel(&id);
    st.store
        .audit(Some(&caller.token_id), "job.cancel", &id, None)
        .await?;
    Ok(Json(row))
}

/// List jobs, oldest first.
#[utoipa::path(get, path = "/v1/jobs", params(JobQuery), responses((status = 200, body = Vec<JobRow>, description = "jobs, newest first"), (status = 422, description = "`state` names no job state")))]
pub async fn list_jobs(
    State(st): State<AppState>,
    caller: Caller,
    Query(q): Query<JobQuery>,
) -> ApiResult<Json<Vec<JobRow>>> {
    caller.need(Role::Read)?;
    let state = q.state.as_deref().map(str::parse::<JobState>).transpose()?;
    let rows = st
        .store
        .jobs(
            q.plot_id.as_deref(),
            state,
            q.limit.unwrap_or(100).clamp(1, 1000),
            q.offset.unwrap_or(0).max(0),
        )
        .await?;
    Ok(Json(rows))
}
