//! Health, Prometheus metrics, the OpenAPI document and its reference page (`/docs`).
use std::fmt::Write;
use std::sync::atomic::Ordering;

use axum::Json;
use axum::extract::{Path, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ApiResult};
use crate::store::Role;

/// Liveness and database reachability (no token needed).
#[utoipa::path(get, path = "/healthz", security(), responses((status = 200, description = "ok")))]
pub async fn healthz(State(st): State<AppState>) -> ApiResult<Json<serde_json::Value>> {
    st.store.ping().await?;
    Ok(Json(
        serde_json::json!({"status": "ok", "version": crate::params::VERSION}),
    ))
}

/// Prometheus text: jobs by state, stage durations and throughput.
#[utoipa::path(get, path = "/metrics", responses((status = 200, content_type = "text/plain", body = String, description = "Prometheus text format: jobs by state, queue depth, stage seconds, request counts")))]
pub async fn metrics(State(st): State<AppState>, caller: Caller) -> ApiResult<impl IntoResponse> {
    caller.need(Role::Read)?;
    let mut s = String::new();
    let counts = st.store.job_counts().await?;
    let _ = writeln!(
        s,
        "# HELP tlscarbon_jobs Jobs by state.\n# TYPE tlscarbon_jobs gauge"
    );
    for state in crate::store::JobState::ALL {
        let n = counts
            .iter()
            .find(|(k, _)| *k == state)
            .map_or(0, |(_, n)| *n);
        let _ = writeln!(s, "tlscarbon_jobs{{state=\"{}\"}} {n}", state.as_str());
    }
    let stages = st.store.stage_totals().await?;
    let _ = writeln!(
        s,
        "# HELP tlscarbon_stage_seconds_total Time spent per pipeline stage.\n# TYPE tlscarbon_stage_seconds_total counter"
    );
    for (name, _, secs, _) in &stages {
        let _ = writeln!(
            s,
            "tlscarbon_stage_seconds_total{{stage=\"{name}\"}} {secs}"
        );
    }
    let _ = writeln!(
        s,
        "# HELP tlscarbon_stage_runs_total Finished runs per stage.\n# TYPE tlscarbon_stage_runs_total counter"
    );
    for (name, runs, _, _) in &stages {
        let _ = writeln!(s, "tlscarbon_stage_runs_total{{stage=\"{name}\"}} {runs}");
    }
    let _ = writeln!(
        s,
        "# HELP tlscarbon_stage_points_per_second Input points per second of each stage, over all runs.\n# TYPE tlscarbon_stage_points_per_second gauge"
    );
    for (name, _, secs, pts) in &stages {
        let rate = if *secs > 0.0 { *pts as f64 / secs } else { 0.0 };
        let _ = writeln!(
            s,
            "tlscarbon_stage_points_per_second{{stage=\"{name}\"}} {rate}"
        );
    }
    let c = &st.jobs.counters;
    let (pts, us) = (
        c.points.load(Ordering::Relaxed),
        c.busy_micros.load(Ordering::Relaxed),
    );
    let _ = writeln!(
        s,
        "# HELP tlscarbon_points_processed_total Input points of jobs finished by this process.\n# TYPE tlscarbon_points_processed_total counter\ntlscarbon_points_processed_total {pts}"
    );
    let rate = if us > 0 {
        pts as f64 / (us as f64 / 1e6)
    } else {
        0.0
    };
    let _ = writeln!(
        s,
        "# HELP tlscarbon_points_per_second End-to-end job throughput of this process.\n# TYPE tlscarbon_points_per_second gauge\ntlscarbon_points_per_second {rate}"
    );
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], s))
}

pub async fn openapi() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "application/json")],
        super::openapi_json(),
    )
}

/// The API reference page: the OpenAPI document rendered in the browser by a small script
/// served beside it (embedded in the binary, no CDN).
const DOCS_CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; frame-ancestors 'none'";

/// The web interface's policy: its own script and styles only; the report it shows in a frame
/// (from a blob) brings inline styles and PNG data URLs.
const UI_CSP: &str = "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; connect-src 'self'; frame-src blob:; frame-ancestors 'none'";

/// An embedded page's files: name, content type, body.
type Files = [(&'static str, &'static str, &'static str)];

const HTML: &str = "text/html; charset=utf-8";
const JS: &str = "text/javascript; charset=utf-8";
const CSS: &str = "text/css; charset=utf-8";

const UI_FILES: &Files = &[
    ("index.html", HTML, include_str!("ui/index.html")),
    ("ui.js", JS, include_str!("ui/ui.js")),
    ("ui.css", CSS, include_str!("ui/ui.css")),
];

const DOCS_FILES: &Files = &[
    ("index.html", HTML, include_str!("docs/index.html")),
    ("app.js", JS, include_str!("docs/app.js")),
    ("app.css", CSS, include_str!("docs/app.css")),
];

/// `/`: the web interface.
pub async fn ui_index() -> Response {
    embedded(UI_FILES, "index.html", UI_CSP)
}

/// `/ui/{asset}`: its script and style sheet.
pub async fn ui_asset(Path(asset): Path<String>) -> Response {
    embedded(UI_FILES, &asset, UI_CSP)
}

/// `/docs`: the page.
pub async fn docs_index() -> Response {
    embedded(DOCS_FILES, "index.html", DOCS_CSP)
}

/// `/docs/{asset}`: its script and style sheet.
pub async fn docs_asset(Path(asset): Path<String>) -> Response {
    embedded(DOCS_FILES, &asset, DOCS_CSP)
}

/// One of `files` with its content type and the page's policy.
fn embedded(files: &Files, name: &str, csp: &'static str) -> Response {
    let Some((_, kind, body)) = files.iter().find(|f| f.0 == name) else {
        return ApiError::not_found("asset").into_response();
    };
    (
        [
            (header::CONTENT_TYPE, *kind),
            (header::CONTENT_SECURITY_POLICY, csp),
        ],
        *body,
    )
        .into_response()
}
