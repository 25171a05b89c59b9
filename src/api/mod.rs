//! The HTTP layer: axum routes under `/v1`, bearer auth, JSON errors, OpenAPI from the code.
mod auth;
mod error;
mod jobs;
mod ops;
mod plots;
mod results;

use std::sync::Arc;

use axum::extract::DefaultBodyLimit;
use axum::routing::{get, post};
use axum::Router;
use tower_http::trace::TraceLayer;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};

pub use error::{ApiError, ApiResult};

use crate::config::Config;
use crate::jobs::Jobs;
use crate::store::Store;

#[derive(Clone)]
pub struct AppState {
    pub store: Store,
    pub jobs: Jobs,
    pub config: Arc<Config>,
}

#[derive(OpenApi)]
#[openapi(
    info(title = "tlscarbon", description = "Forest laser scans to per-tree and per-plot carbon stocks. Units: m, DBH cm, m³, kg, Mg C ha⁻¹."),
    paths(
        plots::create_plot, plots::list_plots, plots::get_plot, plots::upload_scan, plots::list_scans, plots::put_inventory, plots::put_wood_density,
        jobs::create_job, jobs::get_job, jobs::cancel_job, jobs::list_jobs,
        results::trees, results::summary, results::validation, results::runs, results::curves, results::tree_qsm,
        ops::healthz, ops::metrics,
    ),
    components(schemas(
        crate::plot::PlotMeta, crate::plot::Geometry, crate::plot::Sensor, crate::plot::PlotKind, crate::plot::Acquisition,
        crate::store::PlotRow, crate::store::ScanRow, crate::store::JobRow, crate::store::RunRow, crate::store::StageRow,
        crate::pipeline::TreeRow, crate::pipeline::CurveRow, crate::pipeline::PlotSummary, crate::pipeline::StageReport,
        crate::pipeline::biomass::TreeCarbon, crate::pipeline::biomass::PlotCarbon, crate::pipeline::biomass::Interval,
        crate::pipeline::validate::Validation, crate::pipeline::validate::Pair, crate::pipeline::validate::ErrorStats,
        crate::params::Params, crate::params::Provenance, crate::params::UserEquation, crate::params::EquationForm, crate::io::lasio::ScanInfo,
        plots::Created, plots::PlotList, jobs::JobStatus, jobs::JobRequest, results::TreeList, results::SummaryOut, results::TreeQsmOut,
        crate::pipeline::qsm::Cylinder, crate::pipeline::register::RegistrationReport, crate::pipeline::register::Registration,
    )),
    modifiers(&Bearer),
    security(("bearer" = [])),
)]
pub struct ApiDoc;

struct Bearer;

impl Modify for Bearer {
    fn modify(&self, api: &mut utoipa::openapi::OpenApi) {
        let c = api.components.get_or_insert_with(Default::default);
        c.add_security_scheme("bearer", SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()));
    }
}

/// The OpenAPI document as pretty JSON (also served at `/openapi.json`).
pub fn openapi_json() -> String {
    ApiDoc::openapi().to_pretty_json().unwrap_or_default()
}

pub fn router(state: AppState) -> Router {
    let v1 = Router::new()
        .route("/plots", post(plots::create_plot).get(plots::list_plots))
        .route("/plots/{id}", get(plots::get_plot))
        .route("/plots/{id}/scans", post(plots::upload_scan).get(plots::list_scans).layer(DefaultBodyLimit::disable()))
        .route("/plots/{id}/inventory", post(plots::put_inventory).layer(DefaultBodyLimit::max(64 << 20)))
        .route("/plots/{id}/wood_density", post(plots::put_wood_density).layer(DefaultBodyLimit::max(64 << 20)))
        .route("/plots/{id}/jobs", post(jobs::create_job))
        .route("/plots/{id}/trees", get(results::trees))
        .route("/plots/{id}/summary", get(results::summary))
        .route("/plots/{id}/validation", get(results::validation))
        .route("/plots/{id}/runs", get(results::runs))
        .route("/plots/{id}/stem_curves", get(results::curves))
        .route("/trees/{key}/qsm", get(results::tree_qsm))
        .route("/jobs", get(jobs::list_jobs))
        .route("/jobs/{id}", get(jobs::get_job).delete(jobs::cancel_job));
    Router::new()
        .nest("/v1", v1)
        .route("/healthz", get(ops::healthz))
        .route("/metrics", get(ops::metrics))
        .route("/openapi.json", get(ops::openapi))
        .layer(TraceLayer::new_for_http())
        .with_state(state)
}
