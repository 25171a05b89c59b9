//! Plots, streamed scan uploads and field inventories.

use axum::Json;
use axum::body::{Body, Bytes};
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode};
use http_body_util::BodyExt;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use tokio::io::AsyncWriteExt;
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ApiResult};
use crate::pipeline::register::{StationPrior, prior_tolerance_deg, prior_tolerance_m};
use crate::plot::PlotMeta;
use crate::store::{DEFAULT_CAMPAIGN, PlotFilter, PlotRow, Role, ScanRow};

#[derive(Serialize, ToSchema)]
pub struct Created {
    pub id: String,
    pub area_ha: Option<f64>,
}

#[derive(Serialize, ToSchema)]
pub struct PlotList {
    pub items: Vec<PlotRow>,
    pub total: i64,
    pub limit: i64,
    pub offset: i64,
}

#[derive(Deserialize, IntoParams)]
pub struct PlotQuery {
    pub forest_type: Option<String>,
    pub sensor: Option<String>,
    /// Created at or after (ISO 8601).
    pub since: Option<String>,
    /// Created at or before (ISO 8601).
    pub until: Option<String>,
    pub limit: Option<i64>,
    pub offset: Option<i64>,
}

pub(super) async fn plot_or_404(state: &AppState, id: &str) -> ApiResult<PlotRow> {
    state
        .store
        .plot(id)
        .await?
        .ok_or_else(|| ApiError::not_found("plot"))
}

/// Register a plot.
#[utoipa::path(post, path = "/v1/plots", request_body = PlotMeta, responses(
    (status = 201, body = Created, description = "created; `id` names the plot"), (status = 401, description = "no or unknown token"), (status = 403, description = "needs the submit role"), (status = 422, description = "a field is invalid; the message names it")))]
pub async fn create_plot(
    State(st): State<AppState>,
    caller: Caller,
    body: Bytes,
) -> ApiResult<(StatusCode, Json<Created>)> {
    caller.need(Role::Submit)?;
    let meta = crate::app::plot_from_json(&body)?;
    let row = st.store.insert_plot(&meta).await?;
    st.store
        .audit(
            Some(&caller.token_id),
            "plot.create",
            &row.id,
            Some(&row.name),
        )
        .await?;
    tracing::info!(plot = %row.id, name = %row.name, "plot created");
    Ok((
        StatusCode::CREATED,
        Json(Created {
            id: row.id,
            area_ha: row.area_ha,
        }),
    ))
}

/// List plots, oldest first, with filters.
#[utoipa::path(get, path = "/v1/plots", params(PlotQuery), responses((status = 200, body = PlotList, description = "one page of plots")))]
pub async fn list_plots(
    State(st): State<AppState>,
    caller: Caller,
    Query(q): Query<PlotQuery>,
) -> ApiResult<Json<PlotList>> {
    caller.need(Role::Read)?;
    let limit = q.limit.unwrap_or(100).clamp(1, 1000);
    let offset = q.offset.unwrap_or(0).max(0);
    let f = PlotFilter {
        forest_type: q.forest_type,
        sensor: q.sensor,
        since: q.since,
        until: q.until,
        limit,
        offset,
    };
    let (items, total) = st.store.plots(&f).await?;
    Ok(Json(PlotList {
        items,
        total,
        limit,
        offset,
    }))
}

/// A scan sent as an HTML form (documents the form: the handler streams the part, it never
/// builds this).
#[derive(ToSchema)]
#[allow(dead_code)]
pub struct ScanForm {
    /// The scan file (LAS/LAZ); its file name is kept.
    #[schema(value_type = String, format = Binary)]
    pub scan: Vec<u8>,
}

/// A plot: its row and the metadata it was created with.
#[derive(Serialize, ToSchema)]
pub struct PlotDetail {
    #[serde(flatten)]
    pub plot: PlotRow,
    pub meta: PlotMeta,
}

/// One plot with its metadata.
#[utoipa::path(get, path = "/v1/plots/{id}", responses((status = 200, body = PlotDetail, description = "the plot row and its metadata as submitted"), (status = 404, description = "no such plot")))]
pub async fn get_plot(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> ApiResult<Json<PlotDetail>> {
    caller.need(Role::Read)?;
    let plot = plot_or_404(&st, &id).await?;
    let meta = plot.meta()?;
    Ok(Json(PlotDetail { plot, meta }))
}

/// The sensor an upload's scan is: `TLS`, `HMLS` (the ground-based scans the chain runs on),
/// `ULS` or `ALS` (a UAV or airborne lidar cloud of the plot: the TLS is co-registered to it
/// and takes its tree tops, `plot.aerial_scans`). Default: the plot's sensor, ground-based.
#[derive(Deserialize, IntoParams)]
pub struct SensorQuery {
    /// The scan's sensor (`TLS`, `HMLS`, `ULS`, `ALS`).
    pub sensor: Option<crate::plot::Sensor>,
}

/// The campaign an upload or a job is for.
#[derive(Deserialize, IntoParams)]
pub struct CampaignQuery {
    /// The campaign's label (`2027-06`: 1–40 letters, digits, `.`, `_`, `-`), created on its
    /// first upload; default the plot's reference campaign (or the plot's `campaign`, else
    /// `default`, for its first).
    pub campaign: Option<String>,
}

/// The campaign `q` names for plot `plot` (checked), or the plot's default.
pub(super) async fn campaign_of(
    st: &AppState,
    plot: &PlotRow,
    q: &CampaignQuery,
) -> ApiResult<String> {
    if let Some(c) = &q.campaign {
        crate::plot::check_campaign(c).map_err(ApiError::from)?;
        return Ok(c.clone());
    }
    if let Some(r) = st.store.reference_campaign(&plot.id).await? {
        return Ok(r);
    }
    Ok(plot
        .meta()?
        .campaign
        .unwrap_or_else(|| DEFAULT_CAMPAIGN.to_string()))
}

/// The campaign's date when its label is one (`2027-06`), for a campaign made by an upload.
pub(super) fn date_of_label(label: &str) -> Option<&str> {
    crate::plot::campaign_date(label).map(|_| label)
}

/// Upload one LAS/LAZ scan as the raw request body or an HTML form (`multipart/form-data`).
/// Streamed to disk with its SHA-256; the header is checked before the scan is accepted. The
/// same bytes again return the same scan.
#[utoipa::path(post, path = "/v1/plots/{id}/scans", params(StationQuery, CampaignQuery, SensorQuery), request_body(content((Vec<u8> = "application/octet-stream"), (ScanForm = "multipart/form-data")), description = "the scan's bytes as the body (name in `X-Filename`), or an HTML form's file field"), responses(
    (status = 201, body = ScanRow, description = "new scan"), (status = 200, body = ScanRow, description = "these bytes were already uploaded"),
    (status = 400, description = "empty body"), (status = 409, description = "these bytes are a scan of another campaign"), (status = 413, description = "larger than the upload limit"), (status = 422, description = "not a valid LAS/LAZ file, or a bad station or campaign")))]
// One extractor per query group (station, campaign, sensor), as axum takes them.
#[allow(clippy::too_many_arguments)]
pub async fn upload_scan(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    Query(station): Query<StationQuery>,
    Query(campaign): Query<CampaignQuery>,
    Query(sensor): Query<SensorQuery>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<(StatusCode, Json<ScanRow>)> {
    caller.need(Role::Submit)?;
    let plot = plot_or_404(&st, &id).await?;
    let max = st.config.max_upload_bytes;
    let declared = headers
        .get(axum::http::header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    let mut body = body;
    let station = match station.to_json() {
        Ok(s) => s,
        Err(e) => {
            drain(&mut body).await;
            return Err(e);
        }
    };
    let campaign = match campaign_of(&st, &plot, &campaign).await {
        Ok(c) => c,
        Err(e) => {
            drain(&mut body).await;
            return Err(e);
        }
    };
    if declared.is_some_and(|n| n > max) {
        drain(&mut body).await;
        return Err(too_big(max));
    }
    let form = headers
        .get(axum::http::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .filter(|v| v.starts_with("multipart/form-data"))
        .map(str::to_string);
    let mut spool = Spool::new(&st).await?;
    let name = match form {
        Some(ct) => spool_form(&mut spool, &ct, body).await?,
        None => {
            spool_body(&mut spool, &mut body).await?;
            headers
                .get("x-filename")
                .and_then(|v| v.to_str().ok())
                .map(str::to_string)
        }
    };
    let (tmp, sha, total) = spool.finish().await?;
    let arrival = Arrival {
        file: name.as_deref(),
        station,
        campaign: &campaign,
        sensor: sensor.sensor,
    };
    let (row, created) =
        accept_scan(&st, &id, tmp.path(), &sha, total, arrival, &caller.token_id).await?;
    Ok((
        if created {
            StatusCode::CREATED
        } else {
            StatusCode::OK
        },
        Json(row),
    ))
}

fn too_big(max: u64) -> ApiError {
    ApiError::new(
        StatusCode::PAYLOAD_TOO_LARGE,
        "too_large",
        format!("uploads are limited to {max} bytes"),
    )
}

/// An upload on its way to disk: a temp file (deleted on drop, so an aborted, oversized or
/// invalid upload leaves nothing behind; a killed process leaves a `.tmp*` file that the next
/// start removes), its SHA-256 and its size against the limit.
struct Spool {
    tmp: tempfile::NamedTempFile,
    file: tokio::io::BufWriter<tokio::fs::File>,
    hasher: Sha256,
    total: u64,
    max: u64,
}

impl Spool {
    async fn new(st: &AppState) -> ApiResult<Spool> {
        let dir = st.config.uploads_dir();
        tokio::fs::create_dir_all(&dir).await?;
        let tmp = tempfile::NamedTempFile::new_in(&dir)?;
        let file =
            tokio::io::BufWriter::with_capacity(1 << 20, tokio::fs::File::from_std(tmp.reopen()?));
        Ok(Spool {
            tmp,
            file,
            hasher: Sha256::new(),
            total: 0,
            max: st.config.max_upload_bytes,
        })
    }

    async fn push(&mut self, chunk: &[u8]) -> ApiResult<()> {
        self.total += chunk.len() as u64;
        if self.total > self.max {
            return Err(too_big(self.max));
        }
        self.hasher.update(chunk);
        Ok(self.file.write_all(chunk).await?)
    }

    /// The synced file, its SHA-256 (hex) and size; an empty upload is refused.
    async fn finish(mut self) -> ApiResult<(tempfile::NamedTempFile, String, u64)> {
        self.file.flush().await?;
        self.file.into_inner().sync_all().await?;
        if self.total == 0 {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "empty",
                "the upload is empty; send the scan's bytes (raw body or a multipart `scan` field)",
            ));
        }
        Ok((self.tmp, hex::encode(self.hasher.finalize()), self.total))
    }
}

/// A raw body into the spool. On a refusal the rest of the body is read (up to 64 MiB) so the
/// client gets the answer (a 413 or a full disk's 507) rather than a reset.
async fn spool_body(spool: &mut Spool, body: &mut Body) -> ApiResult<()> {
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "upload_aborted",
                format!("reading the body failed: {e}"),
            )
        })?;
        if let Ok(chunk) = frame.into_data()
            && let Err(e) = spool.push(&chunk).await
        {
            drain(body).await;
            return Err(e);
        }
    }
    Ok(())
}

/// The file part of an HTML form (`multipart/form-data`, field `scan` or the first part with
/// a file name) into the spool; returns the file name the browser gave.
async fn spool_form(
    spool: &mut Spool,
    content_type: &str,
    body: Body,
) -> ApiResult<Option<String>> {
    let bad = |e: multer::Error| ApiError::bad_request(format!("multipart body: {e}"));
    let boundary = multer::parse_boundary(content_type).map_err(bad)?;
    // multer directly, not axum's extractor: that one applies the 2 MB default body limit,
    // and a scan is gigabytes (the spool enforces `max_upload_bytes`).
    let mut form = multer::Multipart::new(body.into_data_stream(), boundary);
    while let Some(mut field) = form.next_field().await.map_err(bad)? {
        if field.name() != Some("scan") && field.file_name().is_none() {
            continue;
        }
        let name = field.file_name().map(str::to_string);
        while let Some(chunk) = field.chunk().await.map_err(bad)? {
            spool.push(&chunk).await?;
        }
        return Ok(name);
    }
    Err(ApiError::bad_request(
        "the form has no file part: send the scan in a field named `scan`",
    ))
}

/// The station a scan is, as its upload names it: `?station=NAME`, and optionally its field
/// pose `&x=&y=&yaw_deg=` (all three) with `&tolerance_m=&yaw_tolerance_deg=` — a prior for
/// the marker-free registration, checked, not trusted (as `registration.stations` in the plot).
#[derive(Deserialize, IntoParams)]
pub struct StationQuery {
    /// The station's name, shown per scan in the registration report.
    pub station: Option<String>,
    /// Scanner position in the plot frame (m).
    pub x: Option<f64>,
    /// See `x`.
    pub y: Option<f64>,
    /// Heading of the scan frame, counter-clockwise from the plot frame's axes (degrees).
    pub yaw_deg: Option<f64>,
    /// How far the position may be off (m; default 5).
    pub tolerance_m: Option<f64>,
    /// How far the heading may be off (degrees; default 15).
    pub yaw_tolerance_deg: Option<f64>,
}

impl StationQuery {
    /// The station as stored with the scan, or a 422 naming the bad field.
    fn to_json(&self) -> ApiResult<Option<serde_json::Value>> {
        let bad = |m: String| Err(ApiError::unprocessable(m));
        if self
            .station
            .as_ref()
            .is_some_and(|n| n.is_empty() || n.len() > 100)
        {
            return bad("station: a name of 1 to 100 characters".into());
        }
        let pose = [self.x, self.y, self.yaw_deg];
        let prior = match pose {
            [None, None, None] => None,
            [Some(x), Some(y), Some(yaw_deg)] => {
                // Scan 0 stands for "this upload": the job numbers the scans.
                let prior = StationPrior {
                    scan: 0,
                    x,
                    y,
                    yaw_deg,
                    tolerance_m: self.tolerance_m.unwrap_or_else(prior_tolerance_m),
                    yaw_tolerance_deg: self.yaw_tolerance_deg.unwrap_or_else(prior_tolerance_deg),
                };
                if !prior.is_valid() || prior.yaw_tolerance_deg > 180.0 {
                    return bad("x, y, yaw_deg: finite numbers; tolerance_m > 0 and 0 < yaw_tolerance_deg <= 180".into());
                }
                Some(serde_json::to_value(&prior).map_err(crate::error::Error::from)?)
            }
            _ => {
                return bad("x, y and yaw_deg: give all three for a station prior, or none".into());
            }
        };
        if self.station.is_none() && prior.is_none() {
            return Ok(None);
        }
        Ok(Some(
            serde_json::json!({"name": self.station, "prior": prior}),
        ))
    }
}

/// What an upload says of its scan beside the bytes.
pub(super) struct Arrival<'a> {
    /// The client's file name.
    pub file: Option<&'a str>,
    /// The station (`StationQuery`), as stored in the scan's `info_json.station`.
    pub station: Option<serde_json::Value>,
    /// The campaign it is a scan of (checked).
    pub campaign: &'a str,
    /// The sensor, as stored in the scan's `info_json.sensor`.
    pub sensor: Option<crate::plot::Sensor>,
}

/// Checks an uploaded file and stores it as a scan of the plot (moving it from `src`); the
/// same bytes uploaded before return the earlier scan (`false`). Shared by raw and resumable
/// uploads, so both accept exactly the same files.
pub(super) async fn accept_scan(
    st: &AppState,
    plot: &str,
    src: &std::path::Path,
    sha: &str,
    bytes: u64,
    arrival: Arrival<'_>,
    token: &str,
) -> ApiResult<(ScanRow, bool)> {
    let (name, campaign) = (arrival.file, arrival.campaign);
    if let Some(existing) = st.store.scan_by_sha(plot, sha).await? {
        return same_campaign(existing, campaign).map(|s| (s, false));
    }
    let path = src.to_path_buf();
    // The most points a job could hold: a larger scan could never be processed.
    let most = st.config.job_memory.max_points(crate::jobs::Load::STEM_MAP);
    let (format, info) = tokio::task::spawn_blocking(move || crate::io::inspect(&path, most))
        .await
        .map_err(|e| {
            ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", e.to_string())
        })??;
    crate::crs::check_scan(&plot_or_404(st, plot).await?.crs, info.epsg)?;
    // 128 bits of the hash name the file: keys stay under 128 bytes, which file-system-backed
    // S3 servers (whose metadata file names carry the key) need.
    let stored_as = format!(
        "{plot}/{}.{}",
        &sha[..32],
        format.extension(info.compressed)
    );
    let location = st.blobs.put_file(src, &stored_as).await?;
    let info_json = scan_info(&info, arrival)?;
    let inserted = async {
        st.store
            .ensure_campaign(plot, campaign, date_of_label(campaign))
            .await?;
        st.store
            .insert_scan(
                plot,
                campaign,
                sha,
                &location,
                bytes as i64,
                info.point_count as i64,
                &info_json,
            )
            .await
    }
    .await;
    let (row, created) = match inserted {
        Ok(r) => r,
        Err(e) => {
            // The row is the acknowledgement: without it the file must not stay.
            st.blobs.remove(&location).await;
            return Err(e.into());
        }
    };
    if created {
        st.store
            .audit(
                Some(token),
                "scan.upload",
                &row.id,
                Some(&format!(
                    "plot {plot}, campaign {campaign}, {bytes} bytes, {} points{}",
                    info.point_count,
                    name.map_or(String::new(), |n| format!(", {n}"))
                )),
            )
            .await?;
    }
    tracing::info!(plot = %plot, scan = %row.id, bytes, points = info.point_count, created, "scan stored");
    Ok((row, created))
}

/// The earlier scan with the same bytes, when it is of the same campaign; else a 409 naming
/// the campaign that holds them.
fn same_campaign(existing: ScanRow, campaign: &str) -> ApiResult<ScanRow> {
    if existing.campaign == campaign {
        return Ok(existing);
    }
    Err(ApiError::new(
        StatusCode::CONFLICT,
        "other_campaign",
        format!(
            "these bytes are scan {} of campaign {}, not a scan of campaign {campaign}",
            existing.id, existing.campaign
        ),
    ))
}

/// The scan's stored `info_json`: its header, the client's file name and the station.
fn scan_info(
    info: &crate::io::lasio::ScanInfo,
    arrival: Arrival<'_>,
) -> ApiResult<serde_json::Value> {
    let mut json = serde_json::to_value(info).map_err(crate::error::Error::from)?;
    if let Some(o) = json.as_object_mut() {
        if let Some(f) = arrival.file {
            o.insert("filename".into(), f.into());
        }
        if let Some(s) = arrival.station {
            o.insert("station".into(), s);
        }
        if let Some(s) = arrival.sensor {
            o.insert(
                "sensor".into(),
                serde_json::to_value(s).map_err(crate::error::Error::from)?,
            );
        }
    }
    Ok(json)
}

/// Reads and discards up to 64 MiB of a refused body, so that a client still sending gets the
/// error response instead of a reset connection; larger bodies are cut off.
async fn drain(body: &mut Body) {
    let mut left: i64 = 64 << 20;
    while left > 0 {
        match body.frame().await {
            Some(Ok(f)) => left -= f.data_ref().map_or(0, |d| d.len() as i64),
            _ => break,
        }
    }
}

/// The plot's scans.
#[utoipa::path(get, path = "/v1/plots/{id}/scans", responses((status = 200, body = Vec<ScanRow>, description = "the plot's scans in upload order")))]
pub async fn list_scans(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> ApiResult<Json<Vec<ScanRow>>> {
    caller.need(Role::Read)?;
    plot_or_404(&st, &id).await?;
    Ok(Json(st.store.scans(&id, None).await?))
}

/// The plot's own wood density table (GWDD-style CSV: family, genus, species, wd), used by
/// its jobs instead of the server's table. Replaces an earlier one.
#[utoipa::path(post, path = "/v1/plots/{id}/wood_density", request_body(content = String, content_type = "text/csv"), responses(
    (status = 201, description = "stored; body gives the species count"), (status = 422, description = "not a usable wood density table")))]
pub async fn put_wood_density(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    body: Bytes,
) -> ApiResult<(StatusCode, Json<serde_json::Value>)> {
    caller.need(Role::Submit)?;
    plot_or_404(&st, &id).await?;
    let table = crate::io::tables::wood_density_bytes(&body, "plot upload")?;
    let sha = hex::encode(Sha256::digest(&body));
    st.store
        .put_wood_density(
            &id,
            &String::from_utf8_lossy(&body),
            &sha,
            table.taxa() as i64,
        )
        .await?;
    st.store
        .audit(Some(&caller.token_id), "plot.wood_density", &id, Some(&sha))
        .await?;
    Ok((
        StatusCode::CREATED,
        Json(serde_json::json!({"plot_id": id, "species": table.taxa(), "sha256": sha})),
    ))
}

/// Field inventory as CSV (columns tree_id, x, y, dbh_cm, height_m, species; common aliases
/// accepted). Replaces an earlier one; used by `/validation`.
#[utoipa::path(post, path = "/v1/plots/{id}/inventory", request_body(content = String, content_type = "text/csv"), responses(
    (status = 201, description = "stored; body gives the tree count"), (status = 422, description = "not a usable tree table")))]
pub async fn put_inventory(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
    body: Bytes,
) -> ApiResult<(StatusCode, Json<serde_json::Value>)> {
    caller.need(Role::Submit)?;
    plot_or_404(&st, &id).await?;
    let trees = crate::io::tables::inventory(&body)?;
    let text = String::from_utf8_lossy(&body).into_owned();
    st.store
        .put_inventory(&id, &text, trees.len() as i64)
        .await?;
    st.store
        .audit(
            Some(&caller.token_id),
            "plot.inventory",
            &id,
            Some(&format!("{} trees", trees.len())),
        )
        .await?;
    Ok((
        StatusCode::CREATED,
        Json(serde_json::json!({"plot_id": id, "trees": trees.len()})),
    ))
}
