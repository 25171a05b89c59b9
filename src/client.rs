//! `tlscarbon push`: uploads a folder of scans to a plot over tus, for field laptops on bad
//! networks. Each file goes in checksummed chunks; where each upload stands is kept in
//! `DIR/.tlscarbon-push.json`, so a run that is cut (network, battery, kill) resumes where the
//! server says it stopped instead of starting over, and a file already sent is not sent again.
use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use base64::Engine;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::io::CloudFormat;

/// How `push` behaves.
#[derive(Clone, Debug)]
pub struct PushOptions {
    /// Bytes per PATCH.
    pub chunk_bytes: u64,
    /// Consecutive failed attempts on one file before it is given up.
    pub retries: u32,
    /// Average upload rate cap (bytes/s); 0 = none.
    pub max_rate: u64,
    /// Timeout of one request.
    pub timeout: Duration,
}

impl Default for PushOptions {
    fn default() -> Self {
        PushOptions {
            chunk_bytes: 8 << 20,
            retries: 8,
            max_rate: 0,
            timeout: Duration::from_secs(300),
        }
    }
}

/// What happened to one file.
#[derive(Debug)]
pub struct Pushed {
    pub file: PathBuf,
    pub scan_id: Option<String>,
    pub error: Option<String>,
    /// Byte the upload resumed from (0: from the start).
    pub resumed_at: u64,
    /// Sent by an earlier run; nothing was sent now.
    pub already: bool,
}

#[derive(Default, Serialize, Deserialize)]
struct State {
    server: String,
    plot: String,
    files: BTreeMap<String, FileState>,
}

#[derive(Clone, Default, Serialize, Deserialize)]
struct FileState {
    size: u64,
    modified: u64,
    location: Option<String>,
    scan_id: Option<String>,
}

const STATE_FILE: &str = ".tlscarbon-push.json";

fn net(e: impl std::fmt::Display) -> Error {
    Error::from(std::io::Error::other(e.to_string()))
}

/// Installs the TLS crypto provider that HTTP clients of this process use (idempotent).
pub fn init_tls() {
    // ring rather than aws-lc-rs: no C/assembly toolchain needed to build the client; it lacks
    // only the post-quantum key exchange.
    #[allow(deprecated)]
    let _ = rustls::crypto::ring::default_provider().install_default();
}

/// Uploads every scan file of `dir` to `plot` on `server`; one entry per file.
pub async fn push(
    dir: &Path,
    server: &str,
    plot: &str,
    token: &str,
    opts: &PushOptions,
) -> Result<Vec<Pushed>> {
    init_tls();
    let http = reqwest::Client::builder()
        .timeout(opts.timeout)
        .connect_timeout(Duration::from_secs(20))
        .build()
        .map_err(net)?;
    let server = server.trim_end_matches('/').to_string();
    let state_path = dir.join(STATE_FILE);
    let mut state: State = std::fs::read(&state_path)
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or_default();
    if state.server != server || state.plot != plot {
        state = State {
            server: server.clone(),
            plot: plot.to_string(),
            files: BTreeMap::new(),
        };
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_file() && CloudFormat::of(p).is_ok())
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::invalid(format!(
            "{}: no scan files (las, laz, e57, ply, xyz, txt, pts, csv)",
            dir.display()
        )));
    }
    let c = Conn {
        http,
        server,
        token: token.to_string(),
    };
    let mut out = Vec::new();
    for f in files {
        let r = push_file(&c, plot, &f, &mut state, &state_path, opts).await;
        out.push(match r {
            Ok((scan, resumed_at)) => Pushed {
                file: f,
                scan_id: Some(scan),
                error: None,
                already: resumed_at.is_none(),
                resumed_at: resumed_at.unwrap_or(0),
            },
            Err(e) => Pushed {
                file: f,
                scan_id: None,
                error: Some(e.to_string()),
                resumed_at: 0,
                already: false,
            },
        });
    }
    Ok(out)
}

struct Conn {
    http: reqwest::Client,
    server: String,
    token: String,
}

impl Conn {
    fn req(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        self.http
            .request(method, format!("{}{path}", self.server))
            .bearer_auth(&self.token)
            .header("Tus-Resumable", "1.0.0")
    }
}

fn save(path: &Path, state: &State) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(state)?)?;
    std::fs::rename(tmp, path)?;
    Ok(())
}

/// One file, resumed or new; returns its scan id and the offset it resumed from (`None`: it
/// was sent by an earlier run).
async fn push_file(
    c: &Conn,
    plot: &str,
    path: &Path,
    state: &mut State,
    state_path: &Path,
    opts: &PushOptions,
) -> Result<(String, Option<u64>)> {
    let meta = std::fs::metadata(path)?;
    let modified = meta
        .modified()
        .ok()
        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
        .map_or(0, |d| d.as_secs());
    let key = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let mut fs = state
        .files
        .get(&key)
        .cloned()
        .filter(|f| f.size == meta.len() && f.modified == modified)
        .unwrap_or(FileState {
            size: meta.len(),
            modified,
            ..Default::default()
        });
    if let Some(scan) = &fs.scan_id {
        return Ok((scan.clone(), None));
    }
    let mut failures = 0u32;
    let mut resumed_at = None;
    loop {
        match step(c, plot, path, &key, &mut fs, opts, &mut resumed_at).await {
            Ok(Some(scan)) => {
                fs.scan_id = Some(scan.clone());
                state.files.insert(key, fs);
                save(state_path, state)?;
                return Ok((scan, Some(resumed_at.unwrap_or(0))));
            }
            Ok(None) => failures = 0,
            Err(Fatal(e)) => {
                state.files.remove(&key);
                save(state_path, state)?;
                return Err(e);
            }
            Err(Retry(e)) => {
                failures += 1;
                if failures > opts.retries {
                    return Err(Error::invalid(format!(
                        "{key}: giving up after {failures} failed attempts: {e}"
                    )));
                }
                let wait = Duration::from_millis(500 * 2u64.pow(failures.min(6)));
                eprintln!("{key}: {e}; retrying in {:.1} s", wait.as_secs_f64());
                tokio::time::sleep(wait).await;
            }
        }
        state.files.insert(key.clone(), fs.clone());
        save(state_path, state)?;
    }
}

enum StepError {
    /// Worth trying again (network, 5xx, a lost race).
    Retry(Error),
    /// The server refused the file for good (4xx): not a scan, too large, no such plot.
    Fatal(Error),
}
use StepError::{Fatal, Retry};

async fn refusal(r: reqwest::Response) -> StepError {
    let status = r.status();
    let text = r.text().await.unwrap_or_default();
    let msg = serde_json::from_str::<serde_json::Value>(&text)
        .ok()
        .and_then(|v| v["message"].as_str().map(str::to_string))
        .unwrap_or(text);
    let e = Error::invalid(format!("server answered {status}: {msg}"));
    if status.is_server_error()
        || status == reqwest::StatusCode::TOO_MANY_REQUESTS
        || status == reqwest::StatusCode::CONFLICT
    {
        Retry(e)
    } else {
        Fatal(e)
    }
}

fn header_u64(r: &reqwest::Response, name: &str) -> Option<u64> {
    r.headers().get(name)?.to_str().ok()?.parse().ok()
}

/// Creates or finds the upload, then sends one chunk. `Some(scan)` once the file is a scan.
async fn step(
    c: &Conn,
    plot: &str,
    path: &Path,
    key: &str,
    fs: &mut FileState,
    opts: &PushOptions,
    resumed_at: &mut Option<u64>,
) -> std::result::Result<Option<String>, StepError> {
    let offset = match &fs.location {
        None => create(c, plot, key, fs, resumed_at).await?,
        Some(loc) => match resume(c, loc, resumed_at).await? {
            Resume::At(at) => at,
            Resume::Gone => {
                // Expired or removed on the server: start over.
                fs.location = None;
                return Ok(None);
            }
            Resume::Done(scan) => return Ok(Some(scan)),
        },
    };
    let Some(loc) = fs.location.clone() else {
        return Ok(None);
    };
    send_chunk(c, &loc, path, offset, fs.size, opts).await
}

/// Creates the upload on the server (`POST`) and keeps its location; the offset to send from.
async fn create(
    c: &Conn,
    plot: &str,
    key: &str,
    fs: &mut FileState,
    resumed_at: &mut Option<u64>,
) -> std::result::Result<u64, StepError> {
    let name = base64::engine::general_purpose::STANDARD.encode(key);
    let r = c
        .req(reqwest::Method::POST, &format!("/v1/plots/{plot}/uploads"))
        .header("Upload-Length", fs.size)
        .header("Upload-Metadata", format!("filename {name}"))
        .send()
        .await
        .map_err(|e| Retry(net(e)))?;
    if r.status() != reqwest::StatusCode::CREATED {
        return Err(refusal(r).await);
    }
    let loc = r
        .headers()
        .get("location")
        .and_then(|v| v.to_str().ok())
        .ok_or_else(|| Fatal(Error::invalid("the server gave no upload Location")))?;
    fs.location = Some(loc.to_string());
    resumed_at.get_or_insert(0);
    Ok(0)
}

/// Where an upload the server knows stands.
enum Resume {
    /// Go on from this byte.
    At(u64),
    /// The server no longer has it.
    Gone,
    /// It is complete: this scan.
    Done(String),
}

/// Asks the server where the upload at `loc` stands (`HEAD`).
async fn resume(
    c: &Conn,
    loc: &str,
    resumed_at: &mut Option<u64>,
) -> std::result::Result<Resume, StepError> {
    let r = c
        .req(reqwest::Method::HEAD, loc)
        .send()
        .await
        .map_err(|e| Retry(net(e)))?;
    match r.status() {
        reqwest::StatusCode::OK => {}
        reqwest::StatusCode::NOT_FOUND | reqwest::StatusCode::GONE => return Ok(Resume::Gone),
        _ => return Err(refusal(r).await),
    }
    if let Some(scan) = r
        .headers()
        .get("upload-scan-id")
        .and_then(|v| v.to_str().ok())
    {
        return Ok(Resume::Done(scan.to_string()));
    }
    let at = header_u64(&r, "upload-offset")
        .ok_or_else(|| Retry(Error::invalid("HEAD gave no Upload-Offset")))?;
    resumed_at.get_or_insert(at);
    Ok(Resume::At(at))
}

/// Sends the chunk of the file (`size` bytes) at `offset` (`PATCH`), checksummed, within the
/// rate cap. `Some(scan)` when it was the last.
async fn send_chunk(
    c: &Conn,
    loc: &str,
    path: &Path,
    offset: u64,
    size: u64,
    opts: &PushOptions,
) -> std::result::Result<Option<String>, StepError> {
    let n = opts.chunk_bytes.min(size - offset);
    let mut buf = vec![0u8; n as usize];
    let mut f = std::fs::File::open(path).map_err(|e| Fatal(e.into()))?;
    f.seek(SeekFrom::Start(offset))
        .and_then(|_| f.read_exact(&mut buf))
        .map_err(|e| Fatal(e.into()))?;
    let digest = base64::engine::general_purpose::STANDARD.encode(Sha256::digest(&buf));
    let started = Instant::now();
    let r = c
        .req(reqwest::Method::PATCH, loc)
        .header("Content-Type", "application/offset+octet-stream")
        .header("Upload-Offset", offset)
        .header("Upload-Checksum", format!("sha256 {digest}"))
        .body(buf)
        .send()
        .await
        .map_err(|e| Retry(net(e)))?;
    if r.status() != reqwest::StatusCode::NO_CONTENT {
        return Err(refusal(r).await);
    }
    if opts.max_rate > 0 {
        let due = Duration::from_secs_f64(n as f64 / opts.max_rate as f64);
        if let Some(rest) = due.checked_sub(started.elapsed()) {
            tokio::time::sleep(rest).await;
        }
    }
    Ok(r.headers()
        .get("upload-scan-id")
        .and_then(|v| v.to_str().ok())
        .map(str::to_string))
}
