//! The HTTP layer: axum routes under `/v1`, bearer auth, JSON errors, OpenAPI from the code.
mod allometries;
mod areas;
mod auth;
mod campaigns;
mod error;
mod jobs;
mod ops;
mod plots;
mod results;
pub mod serve;
mod tokens;
pub mod tus;

use std::collections::BTreeSet;
use std::sync::Arc;

use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderValue, header};
use axum::response::IntoResponse;
use axum::routing::{delete, get, post};
use serde_json::Value;
use tower::ServiceBuilder;
use tower_http::cors::{AllowHeaders, AllowOrigin, CorsLayer, ExposeHeaders};
use tower_http::set_header::SetResponseHeaderLayer;
use tower_http::timeout::RequestBodyTimeoutLayer;
use tower_http::trace::TraceLayer;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

pub use auth::RateLimiter;
pub use error::{ApiError, ApiResult};

use crate::config::Config;
use crate::jobs::Jobs;
use crate::store::Store;
use crate::store::blobs::Blobs;

#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub jobs: Jobs,
    /// Where accepted scans go.
    pub blobs: Arc<Blobs>,
    pub config: Arc<Config>,
    pub limiter: Arc<RateLimiter>,
    pub tus: Arc<tus::Busy>,
}

impl AppState {
    pub fn new(store: Store, jobs: Jobs, blobs: Arc<Blobs>, config: Config) -> AppState {
        let limiter = Arc::new(RateLimiter::new(config.rate_limit, config.rate_burst));
        AppState {
            store,
            jobs,
            blobs,
            config: Arc::new(config),
            limiter,
            tus: Arc::default(),
        }
    }
}

#[derive(OpenApi)]
#[openapi(
    info(title = "tlscarbon", description = "Forest laser scans to per-tree and per-plot carbon stocks. Units: m, DBH cm, m³, kg, Mg C ha⁻¹."),
    paths(
        plots::create_plot, plots::list_plots, plots::get_plot, plots::upload_scan, plots::list_scans, plots::put_inventory, plots::put_wood_density,
        jobs::create_job, jobs::get_job, jobs::cancel_job, jobs::list_jobs,
        results::trees, results::summary, results::validation, results::registration, results::report, results::runs, results::curves, results::crowns, results::tree_qsm,
        campaigns::list_campaigns, campaigns::put_campaign, campaigns::change,
        allometries::fit_allometry,
        areas::create_area, areas::list_areas, areas::get_area, areas::create_area_job, areas::area_summary, areas::area_map, areas::area_cells, areas::area_crowns, areas::area_report,
        tus::create, tus::head, tus::patch, tus::terminate,
        tokens::list, tokens::create, tokens::revoke, tokens::audit,
        ops::healthz, ops::metrics,
    ),
    components(schemas(
        crate::plot::PlotMeta, crate::plot::Geometry, crate::plot::Sensor, crate::plot::PlotKind, crate::plot::Acquisition,
        crate::store::PlotRow, crate::store::ScanRow, crate::store::JobRow, crate::store::JobState, crate::store::RunRow, crate::store::StageRow, crate::store::TileRow,
        crate::store::TokenRow, crate::store::Role, crate::store::AuditRow, tokens::TokenRequest, tokens::TokenCreated,
        crate::pipeline::TreeRow, crate::pipeline::CurveRow, crate::pipeline::PlotSummary, crate::pipeline::StageReport,
        crate::pipeline::biomass::TreeCarbon, crate::pipeline::biomass::PlotCarbon, crate::pipeline::biomass::Interval,
        crate::pipeline::inventory::Validation, crate::pipeline::inventory::Pair, crate::pipeline::inventory::ErrorStats,
        crate::params::Params, crate::params::Provenance, crate::params::UserEquation, crate::params::EquationForm, crate::io::lasio::ScanInfo,
        allometries::AllometryRequest,
        areas::AreaDetail, areas::AreaList, areas::AreaSummary, crate::store::AreaRow, crate::area::request::AreaRequest, crate::area::AreaResult,
        plots::Created, plots::PlotList, plots::PlotDetail, plots::ScanForm, jobs::JobStatus, jobs::JobRequest, results::TreeList, results::CrownList, results::SummaryOut, results::TreeQsmOut,
        crate::store::CampaignRow, campaigns::CampaignUpdate, crate::change::Monument, crate::change::Change,
        crate::pipeline::qsm::Cylinder, crate::pipeline::register::RegistrationReport, crate::pipeline::register::Registration, crate::pipeline::register::TieMethod,
    )),
    modifiers(&Bearer),
    security(("bearer" = [])),
)]
pub struct ApiDoc;

struct Bearer;

impl Modify for Bearer {
    fn modify(&self, api: &mut utoipa::openapi::OpenApi) {
        let c = api.components.get_or_insert_with(Default::default);
        c.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

/// The OpenAPI document as pretty JSON (also served at `/openapi.json`).
pub fn openapi_json() -> String {
    let Ok(mut doc) = serde_json::to_value(ApiDoc::openapi()) else {
        return String::new();
    };
    close_tagged_variants(&mut doc);
    document_errors(&mut doc);
    serde_json::to_string_pretty(&doc).unwrap_or_default()
}

/// The answers every route can give besides its own, as the server gives them: every error
/// is an `Error` JSON body; a route behind a token answers 401 without a valid one and 429
/// past the token's rate (with `Retry-After`); a route with query parameters or a body
/// answers 400 when they do not parse; a route with a path id answers 404 when it names
/// nothing.
fn document_errors(doc: &mut Value) {
    let error = serde_json::json!({
        "type": "object",
        "description": "Every error answer: a stable code and a message naming the problem.",
        "required": ["error", "message"],
        "properties": {
            "error": {"type": "string", "description": "Stable code (`not_found`, `too_large`, …)."},
            "message": {"type": "string"},
            "error_id": {"type": "string", "description": "Server errors: the id to quote to the operator."}
        }
    });
    if let Some(Value::Object(s)) = doc.pointer_mut("/components/schemas") {
        s.insert("Error".into(), error);
    }
    let secured_by_default = doc["security"].as_array().is_some_and(|s| !s.is_empty());
    let Some(Value::Object(paths)) = doc.get_mut("paths") else {
        return;
    };
    for (path, item) in paths.iter_mut() {
        let Value::Object(ops) = item else { continue };
        for op in ops.values_mut().filter(|o| o.get("responses").is_some()) {
            let secured = op
                .get("security")
                .and_then(Value::as_array)
                .map_or(secured_by_default, |s| !s.is_empty());
            let params = op["parameters"].as_array().cloned().unwrap_or_default();
            let has = |kind: &str| params.iter().any(|p| p["in"] == kind);
            let mut add = vec![];
            if secured {
                add.push(("401", "no valid bearer token"));
                add.push((
                    "429",
                    "past the token's request rate; `Retry-After` says when to come back",
                ));
            }
            if has("query") || op.get("requestBody").is_some() {
                add.push(("400", "a query value or the body does not parse"));
            }
            if path.contains('{') {
                add.push(("404", "no such resource"));
            }
            if params.iter().any(|p| p["name"] == "Tus-Resumable") {
                add.push((
                    "412",
                    "`Tus-Resumable` is not 1.0.0, the protocol version served",
                ));
            }
            if let Some(Value::Array(ps)) = op.get_mut("parameters") {
                for p in ps.iter_mut().filter(|p| p["name"] == "Tus-Resumable") {
                    p["schema"] = serde_json::json!({"type": "string", "enum": ["1.0.0"]});
                }
            }
            let Some(Value::Object(responses)) = op.get_mut("responses") else {
                continue;
            };
            for (status, why) in add {
                responses
                    .entry(status)
                    .or_insert_with(|| serde_json::json!({"description": why}));
            }
            for (status, r) in responses.iter_mut() {
                if status.as_str() >= "400" && r.get("content").is_none() {
                    r["content"] = serde_json::json!({"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}});
                }
            }
        }
    }
}

/// A tagged enum's variant is `allOf: [{$ref: Params}, {tag property}]`; with `Params` closed
/// (`additionalProperties: false`, from `deny_unknown_fields`) no instance can match, since the
/// tag is unknown to `Params`. The closing moves to the variant as `unevaluatedProperties:
/// false` (JSON Schema 2020-12, OpenAPI 3.1), which sees the properties of both parts.
fn close_tagged_variants(doc: &mut Value) {
    let closed: BTreeSet<String> = doc
        .pointer("/components/schemas")
        .and_then(Value::as_object)
        .map(|m| {
            m.iter()
                .filter(|(_, s)| s["additionalProperties"] == Value::Bool(false))
                .map(|(k, _)| format!("#/components/schemas/{k}"))
                .collect()
        })
        .unwrap_or_default();
    let mut opened = BTreeSet::new();
    close_variants(doc, &closed, &mut opened);
    for r in opened {
        if let Some(Value::Object(s)) = doc.pointer_mut(&r[1..]) {
            s.remove("additionalProperties");
        }
    }
}

fn close_variants(v: &mut Value, closed: &BTreeSet<String>, opened: &mut BTreeSet<String>) {
    match v {
        Value::Object(m) => {
            if let Some(Value::Array(parts)) = m.get("allOf") {
                let refs: Vec<String> = parts
                    .iter()
                    .filter_map(|p| p["$ref"].as_str())
                    .filter(|r| closed.contains(*r))
                    .map(String::from)
                    .collect();
                if !refs.is_empty() && parts.iter().any(|p| p.get("properties").is_some()) {
                    opened.extend(refs);
                    m.insert("unevaluatedProperties".into(), Value::Bool(false));
                }
            }
            m.values_mut()
                .for_each(|c| close_variants(c, closed, opened));
        }
        Value::Array(a) => a.iter_mut().for_each(|c| close_variants(c, closed, opened)),
        _ => {}
    }
}

/// Largest body of a table upload (inventory, wood density): 64 MiB, far above any real table.
const TABLE_BODY_LIMIT: usize = 64 << 20;

/// Largest JSON body (plots, jobs, tokens): axum's default limit, which those routes keep.
const JSON_BODY_LIMIT: u64 = 2 << 20;

/// The largest body a route takes: a scan (raw or a tus chunk) up to `max_upload_bytes`, a
/// table up to [`TABLE_BODY_LIMIT`], anything else JSON.
fn body_limit(path: &str, max_upload: u64) -> u64 {
    let under = |p: &str| path.strip_prefix("/v1/").is_some_and(|r| r.starts_with(p));
    if under("uploads/") || (under("plots/") && path.ends_with("/scans")) {
        max_upload
    } else if under("plots/")
        && (path.ends_with("/inventory")
            || path.ends_with("/wood_density")
            || path.contains("/campaigns/"))
    {
        TABLE_BODY_LIMIT as u64
    } else {
        JSON_BODY_LIMIT
    }
}

/// Up to this much over its limit, a body is still read (and dropped) before the 413: a
/// client still writing when the answer comes and the connection closes sees a broken pipe,
/// not the answer.
const DRAINED_EXCESS: u64 = 16 << 20;

/// A body announced (`Content-Length`) far above its route's limit is refused at once,
/// unread, and the connection closed: reading gigabytes only to refuse them held a client for
/// the whole body timeout.
async fn announced_size(
    axum::extract::State(st): axum::extract::State<AppState>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let limit = body_limit(req.uri().path(), st.config.max_upload_bytes);
    let declared = req
        .headers()
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    match declared {
        Some(n) if n > limit.saturating_add(DRAINED_EXCESS) => {
            let mut r = ApiError::new(
                axum::http::StatusCode::PAYLOAD_TOO_LARGE,
                "too_large",
                format!("the body announces {n} bytes; this route takes at most {limit}"),
            )
            .into_response();
            r.headers_mut().insert(
                axum::http::header::CONNECTION,
                axum::http::HeaderValue::from_static("close"),
            );
            r
        }
        _ => next.run(req).await,
    }
}

pub(crate) fn router(state: AppState) -> Router {
    let body_idle = state.config.body_timeout;
    let v1 = plot_routes()
        .merge(upload_routes())
        .merge(result_routes())
        .merge(job_routes())
        .merge(area_routes())
        .merge(token_routes());
    let app = Router::new()
        .nest("/v1", v1)
        .merge(ops_routes())
        .fallback(|| async { ApiError::not_found("route") })
        .layer(axum::middleware::from_fn(error::json_errors))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            announced_size,
        ))
        .layer(RequestBodyTimeoutLayer::new(body_idle));
    let app = with_security_headers(app).layer(TraceLayer::new_for_http());
    let Some(cors) = cors(&state.config.cors_origins) else {
        return app.with_state(state);
    };
    let app = app.with_state(state);
    // The CORS layer answers every OPTIONS as a preflight; an OPTIONS that is none (no
    // `Access-Control-Request-Method`: tus discovery by a field laptop) goes past it.
    app.clone()
        .layer(cors)
        .layer(axum::middleware::from_fn_with_state(app, past_cors))
}

/// Plots, their scans (raw uploads) and their tables, under `/v1`.
fn plot_routes() -> Router<AppState> {
    Router::new()
        .route("/plots", post(plots::create_plot).get(plots::list_plots))
        .route("/plots/{id}", get(plots::get_plot))
        .route(
            "/plots/{id}/scans",
            post(plots::upload_scan)
                .get(plots::list_scans)
                .layer(DefaultBodyLimit::disable()),
        )
        .route("/plots/{id}/campaigns", get(campaigns::list_campaigns))
        .route(
            "/plots/{id}/campaigns/{label}",
            axum::routing::put(campaigns::put_campaign)
                .layer(DefaultBodyLimit::max(TABLE_BODY_LIMIT)),
        )
        .route(
            "/plots/{id}/inventory",
            post(plots::put_inventory).layer(DefaultBodyLimit::max(TABLE_BODY_LIMIT)),
        )
        .route(
            "/plots/{id}/wood_density",
            post(plots::put_wood_density).layer(DefaultBodyLimit::max(TABLE_BODY_LIMIT)),
        )
}

/// Resumable (tus) uploads, under `/v1`.
fn upload_routes() -> Router<AppState> {
    Router::new()
        .route(
            "/plots/{id}/uploads",
            post(tus::create).options(tus::options),
        )
        .route(
            "/uploads/{id}",
            axum::routing::head(tus::head)
                .patch(tus::patch)
                .delete(tus::terminate)
                .options(tus::options)
                .layer(DefaultBodyLimit::disable()),
        )
}

/// A plot's results and a tree's QSM, under `/v1`.
fn result_routes() -> Router<AppState> {
    Router::new()
        .route("/plots/{id}/trees", get(results::trees))
        .route("/plots/{id}/summary", get(results::summary))
        .route("/plots/{id}/validation", get(results::validation))
        .route("/plots/{id}/registration", get(results::registration))
        .route("/plots/{id}/report", get(results::report))
        .route("/plots/{id}/runs", get(results::runs))
        .route("/plots/{id}/change", get(campaigns::change))
        .route("/plots/{id}/stem_curves", get(results::curves))
        .route("/plots/{id}/crowns", get(results::crowns))
        .route("/trees/{key}/qsm", get(results::tree_qsm))
}

/// Jobs: submitting one for a plot, listing, status, cancelling; under `/v1`.
fn job_routes() -> Router<AppState> {
    Router::new()
        .route("/plots/{id}/jobs", post(jobs::create_job))
        .route("/jobs", get(jobs::list_jobs))
        .route("/jobs/{id}", get(jobs::get_job).delete(jobs::cancel_job))
}

/// Areas: their requests, runs, totals, maps, cells, crowns and reports; the local
/// allometry that carries the TLS trees to them; under `/v1`.
fn area_routes() -> Router<AppState> {
    Router::new()
        .route("/allometries", post(allometries::fit_allometry))
        .route("/areas", post(areas::create_area).get(areas::list_areas))
        .route("/areas/{id}", get(areas::get_area))
        .route("/areas/{id}/jobs", post(areas::create_area_job))
        .route("/areas/{id}/summary", get(areas::area_summary))
        .route("/areas/{id}/map", get(areas::area_map))
        .route("/areas/{id}/cells", get(areas::area_cells))
        .route("/areas/{id}/crowns", get(areas::area_crowns))
        .route("/areas/{id}/report", get(areas::area_report))
}

/// Tokens and the audit log, under `/v1`.
fn token_routes() -> Router<AppState> {
    Router::new()
        .route("/tokens", get(tokens::list).post(tokens::create))
        .route("/tokens/{id}", delete(tokens::revoke))
        .route("/audit", get(tokens::audit))
}

/// Outside `/v1`: health, metrics, the OpenAPI document, the UI and the docs.
fn ops_routes() -> Router<AppState> {
    Router::new()
        .route("/healthz", get(ops::healthz))
        .route("/metrics", get(ops::metrics))
        .route("/openapi.json", get(ops::openapi))
        .route("/", get(ops::ui_index))
        .route("/ui/{asset}", get(ops::ui_asset))
        .route("/docs", get(ops::docs_index))
        .route("/docs/{asset}", get(ops::docs_asset))
}

/// Every response: no sniffing, no framing, no referrer, no caching of results or tokens by
/// intermediaries.
fn with_security_headers(app: Router<AppState>) -> Router<AppState> {
    app.layer(
        ServiceBuilder::new()
            .layer(SetResponseHeaderLayer::if_not_present(
                header::X_CONTENT_TYPE_OPTIONS,
                HeaderValue::from_static("nosniff"),
            ))
            .layer(SetResponseHeaderLayer::if_not_present(
                header::X_FRAME_OPTIONS,
                HeaderValue::from_static("DENY"),
            ))
            .layer(SetResponseHeaderLayer::if_not_present(
                header::REFERRER_POLICY,
                HeaderValue::from_static("no-referrer"),
            ))
            .layer(SetResponseHeaderLayer::if_not_present(
                header::CONTENT_SECURITY_POLICY,
                HeaderValue::from_static("default-src 'none'; frame-ancestors 'none'"),
            ))
            .layer(SetResponseHeaderLayer::if_not_present(
                header::CACHE_CONTROL,
                HeaderValue::from_static("no-store"),
            )),
    )
}

/// Routes a non-preflight OPTIONS to the app without the CORS layer (`plain`).
async fn past_cors(
    axum::extract::State(plain): axum::extract::State<Router>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    if req.method() == axum::http::Method::OPTIONS
        && !req
            .headers()
            .contains_key(header::ACCESS_CONTROL_REQUEST_METHOD)
    {
        use tower::ServiceExt;
        return match plain.oneshot(req).await {
            Ok(r) => r,
            Err(never) => match never {},
        };
    }
    next.run(req).await
}

/// CORS for the configured portal origins; none: no layer at all (it would answer every
/// `OPTIONS`, the tus discovery request too). Outside the auth and error layers, so a
/// preflight — which carries no token — is answered here; the tus headers are allowed and
/// exposed so a browser can resume an upload.
fn cors(origins: &[String]) -> Option<CorsLayer> {
    let origins: Vec<HeaderValue> = origins
        .iter()
        .filter_map(|o| HeaderValue::from_str(o).ok())
        .collect();
    if origins.is_empty() {
        return None;
    }
    let tus = [
        "tus-resumable",
        "upload-length",
        "upload-offset",
        "upload-metadata",
        "upload-checksum",
        "upload-expires",
        "tus-version",
        "tus-max-size",
    ]
    .map(header::HeaderName::from_static);
    let layer = CorsLayer::new()
        .allow_origin(AllowOrigin::list(origins))
        .allow_methods([
            axum::http::Method::GET,
            axum::http::Method::POST,
            axum::http::Method::PATCH,
            axum::http::Method::DELETE,
            axum::http::Method::HEAD,
        ])
        .allow_headers(AllowHeaders::list(
            [header::AUTHORIZATION, header::CONTENT_TYPE]
                .into_iter()
                .chain(tus.clone()),
        ))
        .expose_headers(ExposeHeaders::list(
            [header::LOCATION, header::RETRY_AFTER]
                .into_iter()
                .chain(tus),
        ))
        .max_age(std::time::Duration::from_secs(3600));
    Some(layer)
}
