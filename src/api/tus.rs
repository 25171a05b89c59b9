//! Resumable uploads, the tus 1.0.0 protocol (<https://tus.io/protocols/resumable-upload>):
//! core (`HEAD` for the offset, `PATCH` to append), and the creation, checksum (`sha256`, `sha1`),
//! termination and expiration extensions. A field laptop on a bad network sends a scan in
//! pieces and, after any cut, asks where to go on. The scan is created exactly once, when the
//! last byte lands, through the same checks as a raw upload.
//!
//! Durability: the data file only ever holds bytes the server has acknowledged or is about to;
//! `received` in the database is advanced after the bytes are synced, and every `PATCH` first
//! cuts the file back to it, so a crash mid-write can never leave bytes the client was not told
//! about (the client resends from the offset `HEAD` reports).
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, SystemTime};

use axum::body::Body;
use axum::extract::{Path as UrlPath, Query, State};
use axum::http::{HeaderMap, HeaderName, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use base64::Engine;
use http_body_util::BodyExt;
use sha2::{Digest, Sha256};
use tokio::io::{AsyncSeekExt, AsyncWriteExt};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ApiResult};
use super::plots::{accept_scan, plot_or_404};
use crate::store::{Role, UploadRow, timestamp};

const VERSION: &str = "1.0.0";
const EXTENSIONS: &str = "creation,checksum,termination,expiration";

fn h(name: &'static str) -> HeaderName {
    HeaderName::from_static(name)
}

fn tus_headers(extra: &[(&'static str, String)]) -> HeaderMap {
    let mut m = HeaderMap::new();
    m.insert(h("tus-resumable"), HeaderValue::from_static(VERSION));
    m.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    for (k, v) in extra {
        if let Ok(v) = HeaderValue::from_str(v) {
            m.insert(h(k), v);
        }
    }
    m
}

fn header_str<'a>(headers: &'a HeaderMap, name: &str) -> Option<&'a str> {
    headers
        .get(name)
        .and_then(|v| v.to_str().ok())
        .map(str::trim)
}

/// Every request but `OPTIONS` must speak our version.
fn check_version(headers: &HeaderMap) -> ApiResult<()> {
    match header_str(headers, "tus-resumable") {
        Some(VERSION) => Ok(()),
        Some(other) => Err(ApiError::new(
            StatusCode::PRECONDITION_FAILED,
            "tus_version",
            format!("Tus-Resumable {other:?} is not supported; this server speaks {VERSION}"),
        )),
        None => Err(ApiError::new(
            StatusCode::PRECONDITION_FAILED,
            "tus_version",
            format!("Tus-Resumable: {VERSION} header required"),
        )),
    }
}

/// Uploads being written to, so two `PATCH`es never interleave on one file.
#[derive(Default)]
pub struct Busy(Mutex<HashMap<String, Arc<tokio::sync::Mutex<()>>>>);

impl Busy {
    fn lock_of(&self, id: &str) -> Arc<tokio::sync::Mutex<()>> {
        let mut m = self.0.lock().unwrap_or_else(|p| p.into_inner());
        m.retain(|_, v| Arc::strong_count(v) > 1);
        m.entry(id.to_string()).or_default().clone()
    }
}

/// Server capabilities (no token needed).
pub async fn options(State(st): State<AppState>) -> Response {
    let max = st.config.max_upload_bytes.to_string();
    let headers = tus_headers(&[
        ("tus-version", VERSION.into()),
        ("tus-extension", EXTENSIONS.into()),
        ("tus-max-size", max),
        ("tus-checksum-algorithm", "sha1,sha256".into()),
    ]);
    (StatusCode::NO_CONTENT, headers).into_response()
}

/// Creates an upload of `Upload-Length` bytes for the plot; the reply's `Location` is where
/// the bytes go.
#[utoipa::path(post, path = "/v1/plots/{id}/uploads", tag = "uploads", operation_id = "create_upload", params(
    ("id" = String, Path, description = "plot id"),
    ("Tus-Resumable" = String, Header, description = "1.0.0"),
    ("Upload-Length" = u64, Header, description = "size of the scan in bytes"),
    ("Upload-Metadata" = Option<String>, Header, description = "`filename <base64>`, `campaign <base64>` (the campaign the scan goes to; or `?campaign=`), `sensor <base64>` (`TLS`, `HMLS`, `ULS`, `ALS`; or `?sensor=`)"),
    super::plots::CampaignQuery,
    super::plots::SensorQuery,
), responses(
    (status = 201, description = "created; `Location` names the upload, `Upload-Expires` when it lapses"),
    (status = 400, description = "no or bad Upload-Length"), (status = 412, description = "unsupported Tus-Resumable"), (status = 413, description = "larger than the upload limit")))]
pub async fn create(
    State(st): State<AppState>,
    caller: Caller,
    UrlPath(plot): UrlPath<String>,
    Query(mut q): Query<super::plots::CampaignQuery>,
    Query(sensor): Query<super::plots::SensorQuery>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    caller.need(Role::Submit)?;
    check_version(&headers)?;
    let plot_row = plot_or_404(&st, &plot).await?;
    let length = upload_length(&headers, st.config.max_upload_bytes)?;
    let meta = header_str(&headers, "upload-metadata");
    let filename = meta.and_then(|m| metadata_value(m, "filename"));
    if q.campaign.is_none() {
        q.campaign = meta.and_then(|m| metadata_value(m, "campaign"));
    }
    let campaign = super::plots::campaign_of(&st, &plot_row, &q).await?;
    let sensor = match sensor.sensor {
        Some(s) => Some(s),
        None => meta
            .and_then(|m| metadata_value(m, "sensor"))
            .map(|v| {
                crate::plot::Sensor::from_name(&v).ok_or_else(|| {
                    ApiError::unprocessable(format!("sensor {v:?}: one of TLS, HMLS, ULS, ALS"))
                })
            })
            .transpose()?,
    };
    let sensor_name = sensor.map(|s| s.name());
    let path = new_data_path(&st).await?;
    let expires = SystemTime::now() + st.config.upload_expiry;
    let row = match st
        .store
        .create_upload(
            &plot,
            length as i64,
            &path.to_string_lossy(),
            filename.as_deref(),
            Some(&caller.token_id),
            &timestamp(expires),
            &campaign,
            sensor_name,
        )
        .await
    {
        Ok(r) => r,
        Err(e) => {
            let _ = tokio::fs::remove_file(&path).await;
            return Err(e.into());
        }
    };
    st.store
        .audit(
            Some(&caller.token_id),
            "upload.create",
            &row.id,
            Some(&format!("plot {plot}, {length} bytes")),
        )
        .await?;
    created(&row.id, expires)
}

/// The upload's `Upload-Length`: given (deferring it is not supported), within `max`, not 0.
fn upload_length(headers: &HeaderMap, max: u64) -> ApiResult<u64> {
    if header_str(headers, "upload-defer-length").is_some() {
        return Err(ApiError::bad_request(
            "Upload-Defer-Length is not supported; send Upload-Length",
        ));
    }
    let length: u64 = header_str(headers, "upload-length")
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| ApiError::bad_request("Upload-Length must be a non-negative integer"))?;
    if length > max {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too_large",
            format!("uploads are limited to {max} bytes"),
        ));
    }
    if length == 0 {
        return Err(ApiError::bad_request("an empty scan cannot be uploaded"));
    }
    Ok(length)
}

/// Where a new upload's bytes go: its chunks' prefix in the bucket, or a new empty file in
/// the uploads directory.
async fn new_data_path(st: &AppState) -> ApiResult<PathBuf> {
    let dir = st.config.uploads_dir();
    tokio::fs::create_dir_all(&dir).await?;
    let id = uuid::Uuid::new_v4().simple().to_string();
    // With a bucket the chunks go there (any API node takes the next one); else to one file.
    let path = if st.blobs.is_bucket() {
        PathBuf::from(chunks_dir(&id))
    } else {
        dir.join(format!("tus-{id}.part"))
    };
    if !st.blobs.is_bucket() {
        tokio::fs::File::create(&path).await?;
    }
    Ok(path)
}

/// The `201 Created` of upload `id`: its `Location`, when it lapses, offset 0.
fn created(id: &str, expires: SystemTime) -> ApiResult<Response> {
    let location = format!("/v1/uploads/{id}");
    let mut headers = tus_headers(&[
        ("upload-expires", httpdate::fmt_http_date(expires)),
        ("upload-offset", "0".into()),
    ]);
    headers.insert(
        header::LOCATION,
        HeaderValue::from_str(&location).map_err(|e| {
            ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", e.to_string())
        })?,
    );
    Ok((StatusCode::CREATED, headers).into_response())
}

/// The value of `key` from `Upload-Metadata: key base64,key base64`.
fn metadata_value(meta: &str, key: &str) -> Option<String> {
    meta.split(',').find_map(|pair| {
        let (k, v) = pair.trim().split_once(' ')?;
        (k == key)
            .then(|| {
                base64::engine::general_purpose::STANDARD
                    .decode(v.trim())
                    .ok()
            })
            .flatten()
            .map(|b| String::from_utf8_lossy(&b).chars().take(255).collect())
    })
}

async fn upload_or_404(st: &AppState, id: &str) -> ApiResult<UploadRow> {
    let row = st
        .store
        .upload(id)
        .await?
        .ok_or_else(|| ApiError::not_found("upload"))?;
    if row.expires_at < timestamp(SystemTime::now()) && row.scan_id.is_none() {
        return Err(ApiError::new(
            StatusCode::GONE,
            "expired",
            "this upload expired; create a new one",
        ));
    }
    Ok(row)
}

fn offset_headers(row: &UploadRow) -> HeaderMap {
    let mut extra = vec![
        ("upload-offset", row.received.to_string()),
        ("upload-length", row.length.to_string()),
    ];
    if let Some(scan) = &row.scan_id {
        extra.push(("upload-scan-id", scan.clone()));
    }
    tus_headers(&extra)
}

/// Where an upload stands: `Upload-Offset` bytes of `Upload-Length` are stored.
#[utoipa::path(head, path = "/v1/uploads/{id}", tag = "uploads", params(("id" = String, Path, description = "upload id"), ("Tus-Resumable" = String, Header, description = "1.0.0")), responses(
    (status = 200, description = "`Upload-Offset`, `Upload-Length`; `Upload-Scan-Id` once complete"), (status = 404, description = "no such upload"), (status = 410, description = "expired")))]
pub async fn head(
    State(st): State<AppState>,
    caller: Caller,
    UrlPath(id): UrlPath<String>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    caller.need(Role::Submit)?;
    check_version(&headers)?;
    let row = upload_or_404(&st, &id).await?;
    Ok((StatusCode::OK, offset_headers(&row)).into_response())
}

/// Appends the body at `Upload-Offset`. A body cut short is kept up to where it broke (unless
/// it carried a checksum, which can then not be verified). The last byte creates the scan.
#[utoipa::path(patch, path = "/v1/uploads/{id}", tag = "uploads", params(("id" = String, Path, description = "upload id"), 
    ("Tus-Resumable" = String, Header, description = "1.0.0"),
    ("Upload-Offset" = u64, Header, description = "must equal the stored offset"),
    ("Upload-Checksum" = Option<String>, Header, description = "`sha256 <base64 digest of this request's body>` (or `sha1 …`, as stock tus clients send)"),
), request_body(content = Vec<u8>, content_type = "application/offset+octet-stream"), responses(
    (status = 204, description = "stored; `Upload-Offset` is the new offset, `Upload-Scan-Id` once complete"),
    (status = 409, description = "offset mismatch, or another PATCH is in progress"), (status = 415, description = "wrong Content-Type"),
    (status = 422, description = "complete, but not a valid scan (the upload is removed)"), (status = 460, description = "checksum mismatch; the chunk was discarded")))]
pub async fn patch(
    State(st): State<AppState>,
    caller: Caller,
    UrlPath(id): UrlPath<String>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    caller.need(Role::Submit)?;
    check_version(&headers)?;
    if header_str(&headers, "content-type") != Some("application/offset+octet-stream") {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "PATCH bodies must be Content-Type: application/offset+octet-stream",
        ));
    }
    let offset: i64 = header_str(&headers, "upload-offset")
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| ApiError::bad_request("Upload-Offset must be a non-negative integer"))?;
    let checksum = header_str(&headers, "upload-checksum")
        .map(parse_checksum)
        .transpose()?;
    let lock = st.tus.lock_of(&id);
    let Ok(_guard) = lock.try_lock() else {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "busy",
            "another PATCH to this upload is in progress",
        ));
    };
    let row = upload_or_404(&st, &id).await?;
    if row.scan_id.is_some() {
        return Ok((StatusCode::NO_CONTENT, offset_headers(&row)).into_response());
    }
    if offset != row.received {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "offset_mismatch",
            format!(
                "Upload-Offset {offset} differs from the stored offset {}; HEAD the upload and resume from there",
                row.received
            ),
        ));
    }
    let (n, cut) = if st.blobs.is_bucket() {
        put_chunk(&st, &row, body, checksum.as_ref()).await?
    } else {
        let (path, at) = (PathBuf::from(&row.path), row.received as u64);
        let got = append(&path, at, row.length as u64, body, checksum.as_ref()).await;
        let got = received_or_refused(got, row.length)?;
        // A cut body's bytes are kept, so the client can resume from there.
        st.store
            .set_received(&id, row.received + got.0 as i64)
            .await?;
        got
    };
    if cut {
        return Err(ApiError::bad_request(
            "the body was cut short; HEAD the upload and resume",
        ));
    }
    let received = row.received + n as i64;
    let mut row = UploadRow { received, ..row };
    if received == row.length {
        row.scan_id = Some(complete(&st, &caller, &row).await?);
    }
    Ok((StatusCode::NO_CONTENT, offset_headers(&row)).into_response())
}

/// Where a bucket keeps an upload's chunks, one object per PATCH named by its offset.
fn chunks_dir(id: &str) -> String {
    format!("uploads/{id}")
}

/// The bytes a PATCH appended and whether its body was cut short, or why it was refused.
fn received_or_refused(got: Result<u64, Append>, length: i64) -> ApiResult<(u64, bool)> {
    match got {
        Ok(n) => Ok((n, false)),
        Err(Append::Cut(n)) => Ok((n, true)),
        Err(Append::Mismatch) => Err(ApiError::new(
            StatusCode::from_u16(460).unwrap_or(StatusCode::BAD_REQUEST),
            "checksum_mismatch",
            "the body's digest differs from Upload-Checksum; the chunk was discarded",
        )),
        Err(Append::TooLong) => Err(ApiError::bad_request(format!(
            "the body runs past Upload-Length {length}"
        ))),
        Err(Append::Io(e)) => Err(e.into()),
    }
}

/// Stores a PATCH body as the upload's next chunk in the bucket and advances the offset, for
/// this offset only: when another API node took a chunk at the same offset meanwhile, this
/// one is dropped (409). The bytes and whether the body was cut short.
async fn put_chunk(
    st: &AppState,
    row: &UploadRow,
    body: Body,
    checksum: Option<&Checksum>,
) -> ApiResult<(u64, bool)> {
    let tmp = st
        .config
        .uploads_dir()
        .join(format!("tus-{}-{}.chunk", row.id, row.received));
    tokio::fs::File::create(&tmp).await?;
    let left = (row.length - row.received) as u64;
    let got = received_or_refused(append(&tmp, 0, left, body, checksum).await, row.length);
    let (n, cut) = match got {
        Ok((n, cut)) if n > 0 => (n, cut),
        other => {
            let _ = tokio::fs::remove_file(&tmp).await;
            return other;
        }
    };
    let name = format!("{}/{:020}", chunks_dir(&row.id), row.received);
    let at = st.blobs.put_file(&tmp, &name).await?;
    let to = row.received + n as i64;
    if !st.store.advance_received(&row.id, row.received, to).await? {
        st.blobs.remove(&at).await;
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "offset_mismatch",
            "another request stored a chunk at this offset meanwhile; HEAD the upload and resume from there",
        ));
    }
    Ok((n, cut))
}

/// The upload's chunks from the bucket, in order, joined into one local file.
async fn join_chunks(st: &AppState, row: &UploadRow) -> ApiResult<PathBuf> {
    let path = st.config.uploads_dir().join(format!("tus-{}.part", row.id));
    let mut out = tokio::fs::File::create(&path).await?;
    for at in st.blobs.list(&chunks_dir(&row.id)).await? {
        st.blobs.append_to(&at, &mut out).await?;
    }
    out.sync_all().await?;
    let size = out.metadata().await?.len();
    if size != row.length as u64 {
        let _ = tokio::fs::remove_file(&path).await;
        return Err(ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            format!(
                "the stored chunks hold {size} bytes, not the {} received",
                row.length
            ),
        ));
    }
    Ok(path)
}

/// Removes what an unfinished upload holds: its file, or its chunks in the bucket.
async fn discard(blobs: &crate::store::blobs::Blobs, row: &UploadRow) {
    if blobs.is_bucket() {
        for at in blobs.list(&chunks_dir(&row.id)).await.unwrap_or_default() {
            blobs.remove(&at).await;
        }
    } else {
        let _ = tokio::fs::remove_file(&row.path).await;
    }
}

/// An `Upload-Checksum`: the tus checksum extension's algorithms this server takes.
#[derive(Debug, PartialEq)]
enum Checksum {
    Sha1([u8; 20]),
    Sha256([u8; 32]),
}

/// The running digest of a body, of the algorithm its checksum names.
enum Hasher {
    Sha1(sha1::Sha1),
    Sha256(Sha256),
}

impl Hasher {
    fn of(c: Option<&Checksum>) -> Hasher {
        match c {
            Some(Checksum::Sha1(_)) => Hasher::Sha1(sha1::Sha1::new()),
            _ => Hasher::Sha256(Sha256::new()),
        }
    }

    fn update(&mut self, b: &[u8]) {
        match self {
            Hasher::Sha1(h) => h.update(b),
            Hasher::Sha256(h) => h.update(b),
        }
    }

    /// Whether the digest is `c`'s.
    fn matches(self, c: &Checksum) -> bool {
        match (self, c) {
            (Hasher::Sha1(h), Checksum::Sha1(d)) => h.finalize().as_slice() == d,
            (Hasher::Sha256(h), Checksum::Sha256(d)) => h.finalize().as_slice() == d,
            _ => false,
        }
    }
}

fn parse_checksum(v: &str) -> ApiResult<Checksum> {
    let (algo, digest) = v.split_once(' ').ok_or_else(|| {
        ApiError::bad_request("Upload-Checksum must be `<algorithm> <base64 digest>`")
    })?;
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(digest.trim())
        .ok();
    let size = |n: usize| {
        ApiError::bad_request(format!(
            "Upload-Checksum digest must be {n} bytes of base64 for {algo}"
        ))
    };
    if algo.eq_ignore_ascii_case("sha256") {
        bytes
            .and_then(|b| <[u8; 32]>::try_from(b).ok())
            .map(Checksum::Sha256)
            .ok_or_else(|| size(32))
    } else if algo.eq_ignore_ascii_case("sha1") {
        bytes
            .and_then(|b| <[u8; 20]>::try_from(b).ok())
            .map(Checksum::Sha1)
            .ok_or_else(|| size(20))
    } else {
        Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "checksum_algorithm",
            format!("checksum algorithm {algo:?} is not supported; use sha256 or sha1"),
        ))
    }
}

enum Append {
    Mismatch,
    TooLong,
    /// The body broke after this many bytes (kept).
    Cut(u64),
    Io(std::io::Error),
}

impl From<std::io::Error> for Append {
    fn from(e: std::io::Error) -> Append {
        Append::Io(e)
    }
}

/// Writes the body after the first `at` bytes of the file (cutting anything beyond them
/// first); returns the bytes appended, synced.
async fn append(
    path: &Path,
    at: u64,
    length: u64,
    mut body: Body,
    checksum: Option<&Checksum>,
) -> Result<u64, Append> {
    let file = tokio::fs::OpenOptions::new().write(true).open(path).await?;
    file.set_len(at).await?;
    let mut file = tokio::io::BufWriter::with_capacity(1 << 20, file);
    file.seek(std::io::SeekFrom::Start(at)).await?;
    let mut hasher = Hasher::of(checksum);
    let mut n = 0u64;
    let cut = loop {
        match body.frame().await {
            None => break false,
            Some(Err(_)) => break true,
            Some(Ok(frame)) => {
                let Ok(chunk) = frame.into_data() else {
                    continue;
                };
                if at + n + chunk.len() as u64 > length {
                    file.get_mut().set_len(at).await?;
                    return Err(Append::TooLong);
                }
                hasher.update(&chunk);
                file.write_all(&chunk).await?;
                n += chunk.len() as u64;
            }
        }
    };
    file.flush().await?;
    let file = file.into_inner();
    let bad_sum = checksum.is_some_and(|c| cut || !hasher.matches(c));
    if bad_sum {
        file.set_len(at).await?;
        file.sync_all().await?;
        return Err(if cut {
            Append::Cut(0)
        } else {
            Append::Mismatch
        });
    }
    file.sync_all().await?;
    if cut {
        return Err(Append::Cut(n));
    }
    Ok(n)
}

/// The last byte landed: the file becomes a scan through the raw upload's checks.
async fn complete(st: &AppState, caller: &Caller, row: &UploadRow) -> ApiResult<String> {
    let path = if st.blobs.is_bucket() {
        let joined = join_chunks(st, row).await;
        // The joined file (or the failure) replaces the chunks.
        discard(&st.blobs, row).await;
        joined?
    } else {
        PathBuf::from(&row.path)
    };
    let hashed = path.clone();
    let sha = tokio::task::spawn_blocking(move || -> std::io::Result<String> {
        use std::io::Read;
        let mut f = std::fs::File::open(hashed)?;
        let mut h = Sha256::new();
        let mut buf = vec![0u8; 1 << 20];
        loop {
            let n = f.read(&mut buf)?;
            if n == 0 {
                return Ok(hex::encode(h.finalize()));
            }
            h.update(&buf[..n]);
        }
    })
    .await
    .map_err(|e| ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", e.to_string()))??;
    match accept_scan(
        st,
        &row.plot_id,
        &path,
        &sha,
        row.length as u64,
        super::plots::Arrival {
            file: row.filename.as_deref(),
            station: None,
            campaign: &row.campaign,
            sensor: row
                .sensor
                .as_deref()
                .and_then(crate::plot::Sensor::from_name),
        },
        &caller.token_id,
    )
    .await
    {
        Ok((scan, created)) => {
            if !created {
                // The plot had these bytes already: the earlier scan is the answer, and this
                // upload's file (not moved into storage) would stay until a restart.
                let _ = tokio::fs::remove_file(&path).await;
            }
            st.store.complete_upload(&row.id, &scan.id).await?;
            Ok(scan.id)
        }
        Err(e) => {
            // Not a valid scan: nothing of it stays.
            let _ = tokio::fs::remove_file(&path).await;
            st.store.delete_upload(&row.id).await?;
            Err(e)
        }
    }
}

/// Abandons an upload (its bytes are deleted; a scan it already became stays).
#[utoipa::path(delete, path = "/v1/uploads/{id}", tag = "uploads", params(("id" = String, Path, description = "upload id"), ("Tus-Resumable" = String, Header, description = "1.0.0")), responses((status = 204, description = "gone"), (status = 404, description = "no such upload")))]
pub async fn terminate(
    State(st): State<AppState>,
    caller: Caller,
    UrlPath(id): UrlPath<String>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    caller.need(Role::Submit)?;
    check_version(&headers)?;
    let lock = st.tus.lock_of(&id);
    let _guard = lock.lock().await;
    let row = st
        .store
        .upload(&id)
        .await?
        .ok_or_else(|| ApiError::not_found("upload"))?;
    if row.scan_id.is_none() {
        discard(&st.blobs, &row).await;
    }
    st.store.delete_upload(&id).await?;
    st.store
        .audit(Some(&caller.token_id), "upload.terminate", &id, None)
        .await?;
    Ok((StatusCode::NO_CONTENT, tus_headers(&[])).into_response())
}

/// Deletes expired uploads and their bytes; returns how many.
pub async fn expire(
    st: &crate::store::Store,
    blobs: &crate::store::blobs::Blobs,
) -> crate::error::Result<usize> {
    let old = st.expired_uploads().await?;
    for u in &old {
        if u.scan_id.is_none() {
            discard(blobs, u).await;
        }
        st.delete_upload(&u.id).await?;
    }
    Ok(old.len())
}

/// How long an unfinished upload is kept by default.
pub const DEFAULT_EXPIRY: Duration = Duration::from_secs(24 * 3600);

#[cfg(test)]
mod tests {
    #[test]
    fn metadata_and_checksum_headers_parse() {
        assert_eq!(
            super::metadata_value("filename cGxvdDEubGF6,type YXBwbGljYXRpb24=", "filename"),
            Some("plot1.laz".into())
        );
        assert_eq!(super::metadata_value("type YQ==", "filename"), None);
        assert!(super::parse_checksum("sha1 AAAA").is_err());
        assert!(super::parse_checksum("md5 AAAA").is_err());
        let b64 = |b: &[u8]| base64::Engine::encode(&base64::engine::general_purpose::STANDARD, b);
        assert_eq!(
            super::parse_checksum(&format!("sha256 {}", b64(&[7u8; 32]))).unwrap(),
            super::Checksum::Sha256([7u8; 32])
        );
        assert_eq!(
            super::parse_checksum(&format!("SHA1 {}", b64(&[9u8; 20]))).unwrap(),
            super::Checksum::Sha1([9u8; 20])
        );
        // RFC 3174's first test vector: SHA-1 of "abc".
        let mut h = super::Hasher::of(Some(&super::Checksum::Sha1([0; 20])));
        h.update(b"abc");
        let abc = hex::decode("a9993e364706816aba3e25717850c26c9cd0d89d").unwrap();
        assert!(h.matches(&super::Checksum::Sha1(abc.try_into().unwrap())));
    }
}
