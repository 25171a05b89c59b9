//! One job, one process: the runner on the server's side (`run`: request, spawn, progress
//! lines, death) and the worker's side (`child_main`, `perform`). The server writes the job's
//! request into its working directory and starts `tlscarbon worker-run DIR`; the worker prints
//! `progress <stage> <fraction>` lines and leaves `result.json` (exit 0) or `error.json`
//! (exit 2). Anything else (an abort, a signal, the kernel's OOM killer) is the worker dying,
//! which fails that job with what was seen — and nothing more: the server, its other jobs and
//! its uploads go on. The memory model the request's limits come from is `budget`.
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::sync::Notify;

use super::budget::{limit_memory, rss};
use super::{Failure, RunResult};
use crate::app::{self, RunPlan};
use crate::error::{CoreError, Error, Result};
use crate::io;
use crate::pipeline::tiles::{Part, Parts, Tile};
use crate::pipeline::{Hooks, Runner};
use crate::plot::PlotMeta;
use tlscarbon_core::error::Result as CoreResult;

/// What a worker is asked to do.
#[derive(Serialize, Deserialize)]
pub(super) struct Request {
    pub scans: Vec<PathBuf>,
    pub meta: PlotMeta,
    /// The job's parameter overrides (resolved with the plot into a run plan here).
    pub overrides: Option<serde_json::Value>,
    /// The server's wood density table; the plot's own (if any) is `wood.csv` beside this.
    pub wood_density: Option<PathBuf>,
    pub threads: usize,
    /// Readers refuse scans holding more points than this.
    pub max_points: u64,
    /// Address-space limit of the worker (bytes): the last line of defence.
    pub memory_limit: u64,
    /// The whole plot, one of its tiles, or the merge of its tiles.
    #[serde(default)]
    pub task: Task,
    /// An area's job: its request and calibration plots. The plot's (or the merge's) result
    /// then carries the area's model, total and cells.
    #[serde(default)]
    pub area: Option<(crate::area::request::AreaRequest, Vec<app::area::Known>)>,
}

/// What part of a plot's job a worker process runs.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub(super) enum Task {
    /// Read, analyse and summarise the plot: `result.json` holds a [`RunResult`].
    #[default]
    Plot,
    /// Read and analyse this tile of the plot's layout: `result.json` holds a [`TileResult`].
    Tile(usize),
    /// Merge these tiles' results (tile index, file) and summarise: a [`RunResult`].
    Merge(Vec<(usize, PathBuf)>),
}

/// What one tile leaves for the merge.
#[derive(Serialize, Deserialize)]
pub(super) struct TileResult {
    /// The points the tile read (core and buffer).
    pub points: usize,
    /// Peak resident memory of its worker process (bytes).
    pub peak_bytes: u64,
    /// Its stages, for the plot's record.
    pub stages: Vec<crate::pipeline::StageReport>,
    /// `None` when the tile's core holds none of the plot's points.
    pub(crate) part: Option<crate::pipeline::tiles::Part>,
}

#[derive(Serialize, Deserialize)]
struct WorkerError {
    message: String,
    cancelled: bool,
}

/// Starts the worker for `dir`, follows it, and returns the file of its results (`result.json`)
/// or why it has none.
/// `progress` is called for every stage line and every `beat_every` (the heartbeat); `stop`
/// kills the worker (cancellation).
pub(super) async fn run<F, Fut>(
    dir: &Path,
    req: &Request,
    plot_wood: Option<&str>,
    progress: F,
    beat_every: Duration,
    stop: Arc<Notify>,
) -> std::result::Result<PathBuf, Failure>
where
    F: Fn(String, f64) -> Fut,
    Fut: std::future::Future<Output = ()>,
{
    write_request(dir, req, plot_wood)?;
    let mut child = spawn(dir)?;
    let lines = BufReader::new(
        child
            .stdout
            .take()
            .ok_or_else(|| Failure::failed("worker has no stdout"))?,
    )
    .lines();
    let stderr = child
        .stderr
        .take()
        .ok_or_else(|| Failure::failed("worker has no stderr"))?;
    let tail = tokio::spawn(stderr_tail(stderr));
    let ended = follow(&mut child, lines, progress, beat_every, stop).await;
    let last_words = tail.await.unwrap_or_default();
    if ended.cancelled {
        return Err(Error::Core(CoreError::Cancelled).into());
    }
    let status = ended
        .status
        .map_err(|e| Failure::failed(format!("waiting for the worker failed: {e}")))?;
    outcome(dir, status, &ended.stage, &last_words)
}

/// Puts the job's request (and the plot's own wood density table) into its working directory.
fn write_request(dir: &Path, req: &Request, plot_wood: Option<&str>) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(Error::from)?;
    if let Some(csv) = plot_wood {
        std::fs::write(dir.join("wood.csv"), csv).map_err(Error::from)?;
    }
    write_atomic(
        &dir.join("request.json"),
        &serde_json::to_vec(req).map_err(Error::from)?,
    )
}

/// Starts `tlscarbon worker-run DIR`, its stdout and stderr piped to us.
fn spawn(dir: &Path) -> std::result::Result<tokio::process::Child, Failure> {
    let exe = std::env::current_exe().map_err(Error::from)?;
    let mut cmd = tokio::process::Command::new(exe);
    // SAFETY: prctl is async-signal-safe; it only asks the kernel to kill the child when this
    // process dies (a SIGKILLed worker must not leave a plot computing for nobody).
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            Ok(())
        });
    }
    cmd.arg("worker-run")
        .arg(dir)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true)
        .spawn()
        .map_err(|e| Failure::failed(format!("could not start a worker process: {e}")))
}

/// How a followed worker ended.
struct Ended {
    /// Its exit status, or why waiting for it failed.
    status: std::io::Result<std::process::ExitStatus>,
    /// The last stage it reported.
    stage: String,
    /// It was killed because the job was stopped.
    cancelled: bool,
}

/// Relays the worker's progress lines (and the heartbeat) to `progress` until it closes its
/// stdout, killing it when `stop` is notified; how it ended.
async fn follow<F, Fut>(
    child: &mut tokio::process::Child,
    mut lines: tokio::io::Lines<BufReader<tokio::process::ChildStdout>>,
    progress: F,
    beat_every: Duration,
    stop: Arc<Notify>,
) -> Ended
where
    F: Fn(String, f64) -> Fut,
    Fut: std::future::Future<Output = ()>,
{
    let (mut stage, mut fraction) = (String::from("start"), 0.0);
    let mut cancelled = false;
    // Long stages print nothing for minutes; the heartbeat says the worker still lives.
    let mut beat = tokio::time::interval(beat_every);
    let status = loop {
        tokio::select! {
            line = lines.next_line() => match line {
                Ok(Some(l)) => {
                    let l: String = l;
                    if let Some((s, f)) = parse_progress(&l) {
                        (stage, fraction) = (s.to_string(), f);
                        progress(stage.clone(), f).await;
                    }
                }
                // The worker closed its stdout: it is ending.
                _ => break child.wait().await,
            },
            _ = stop.notified() => {
                cancelled = true;
                let _ = child.start_kill();
            }
            _ = beat.tick() => progress(stage.clone(), fraction).await,
        }
    };
    Ended {
        status,
        stage,
        cancelled,
    }
}

/// What the worker's exit means: its results (0), the failure it recorded (2), or its death.
fn outcome(
    dir: &Path,
    status: std::process::ExitStatus,
    stage: &str,
    last_words: &str,
) -> std::result::Result<PathBuf, Failure> {
    match status.code() {
        Some(0) => Ok(dir.join("result.json")),
        Some(2) => {
            let e: WorkerError = std::fs::read(dir.join("error.json"))
                .ok()
                .and_then(|b| serde_json::from_slice(&b).ok())
                .unwrap_or(WorkerError {
                    message: format!("the worker failed without a reason; it said: {last_words}"),
                    cancelled: false,
                });
            let state = if e.cancelled {
                crate::store::JobState::Cancelled
            } else {
                crate::store::JobState::Failed
            };
            Err(Failure {
                state,
                reason: e.message,
            })
        }
        code => Err(Failure::failed(died(
            code,
            std::os::unix::process::ExitStatusExt::signal(&status),
            stage,
            last_words,
        ))),
    }
}

fn died(code: Option<i32>, signal: Option<i32>, stage: &str, last_words: &str) -> String {
    let how = match (code, signal) {
        (_, Some(6)) => {
            "aborted (SIGABRT: a failed allocation or an internal assertion)".to_string()
        }
        (_, Some(9)) => "was killed (SIGKILL: out of memory?)".to_string(),
        (_, Some(11)) => "crashed (SIGSEGV)".to_string(),
        (_, Some(s)) => format!("died from signal {s}"),
        (Some(c), None) => format!("exited with status {c}"),
        (None, None) => "vanished".to_string(),
    };
    let said = if last_words.is_empty() {
        String::new()
    } else {
        format!("; its last words: {last_words}")
    };
    format!(
        "the worker process {how} during stage `{stage}`{said}. The job is not retried; the service is unaffected"
    )
}

fn parse_progress(line: &str) -> Option<(&str, f64)> {
    let mut w = line.strip_prefix("progress ")?.split_whitespace();
    Some((w.next()?, w.next()?.parse().ok()?))
}

/// Forwards the worker's log lines to the server's log and keeps the last one.
async fn stderr_tail(err: tokio::process::ChildStderr) -> String {
    let mut lines = BufReader::new(err).lines();
    let mut last = String::new();
    while let Ok(Some(l)) = lines.next_line().await {
        eprintln!("{l}");
        if !l.trim().is_empty() {
            last = l.chars().take(400).collect();
        }
    }
    last
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// The worker's side (`tlscarbon worker-run DIR`); returns the exit code.
pub fn child_main(dir: &Path) -> i32 {
    die_with_parent();
    let req: Request = match std::fs::read(dir.join("request.json"))
        .map_err(Error::from)
        .and_then(|b| Ok(serde_json::from_slice(&b)?))
    {
        Ok(r) => r,
        Err(e) => {
            return fail(
                dir,
                &Error::internal(format!("unreadable job request: {e}")),
            );
        }
    };
    limit_memory(req.memory_limit);
    if let Err(e) = rayon::ThreadPoolBuilder::new()
        .num_threads(req.threads.max(1))
        .thread_name(|i| format!("pipeline-{i}"))
        .build_global()
    {
        return fail(dir, &Error::internal(format!("worker pool: {e}")));
    }
    let wood = match plot_or_server_wood(dir, &req) {
        Ok(w) => w,
        Err(e) => return fail(dir, &e),
    };
    crate::fault::point("worker.start");
    let report = |stage: &str, f: f64| {
        println!("progress {stage} {f}");
        crate::fault::point(&format!("worker.{stage}"));
    };
    let cancel = AtomicBool::new(false);
    let hooks = Hooks {
        progress: &report,
        cancel: &cancel,
    };
    let mut runner = Runner::new(&hooks);
    match RunPlan::resolve(&req.meta, req.overrides.as_ref(), None)
        .map_err(Error::from)
        .and_then(|plan| perform(dir, &req, &plan, &wood, &mut runner))
        .and_then(|b| write_atomic(&dir.join("result.json"), &b))
    {
        Ok(()) => 0,
        Err(e) => fail(dir, &e),
    }
}

/// Runs the request's task in `dir`; the bytes of its `result.json`. A plot's result names
/// the surfaces it left in `dir` for the server to keep.
fn perform(
    dir: &Path,
    req: &Request,
    plan: &RunPlan,
    wood: &crate::pipeline::biomass::WoodDensity,
    runner: &mut Runner,
) -> Result<Vec<u8>> {
    let layout = || {
        app::layout(&req.scans, plan)?
            .ok_or_else(|| Error::internal("the plot is not read in tiles with these parameters"))
    };
    match &req.task {
        Task::Plot => {
            let o = app::process(&req.scans, plan, wood, runner, req.max_points)?;
            result_with_surfaces(dir, o, req, plan)
        }
        Task::Tile(k) => {
            let layout = layout()?;
            if *k >= layout.len() {
                return Err(Error::internal(format!("no tile {k} in {}", layout.len())));
            }
            let part = app::tile(&req.scans, &layout, *k, plan, runner, req.max_points)?;
            let r = TileResult {
                points: runner.stages.first().map_or(0, |s| s.points_out),
                peak_bytes: rss(std::process::id()).1,
                stages: std::mem::take(&mut runner.stages),
                part,
            };
            Ok(serde_json::to_vec(&r)?)
        }
        Task::Merge(files) => {
            let layout = layout()?;
            let mut parts = Files {
                files,
                tiles: &layout.tiles,
                stages: Vec::new(),
                read: 0,
            };
            let o = app::merged(&mut parts, &layout, &req.scans, plan, wood, runner)?;
            result_with_surfaces(dir, o, req, plan)
        }
    }
}

/// The tiles' parts in the files they left (tile index, file), read one at a time; their
/// stages, read on the first pass, go to the merge's runner before the plot's own.
struct Files<'a> {
    files: &'a [(usize, PathBuf)],
    tiles: &'a [Tile],
    stages: Vec<crate::pipeline::StageReport>,
    /// Files read once already (the merge reads them in order, twice).
    read: usize,
}

impl Files<'_> {
    fn load(&mut self, k: usize) -> CoreResult<Option<(Tile, Part)>> {
        let Some((t, f)) = self.files.get(k) else {
            return Ok(None);
        };
        let r: TileResult = serde_json::from_slice(&std::fs::read(f)?)?;
        if k >= self.read {
            self.stages.extend(r.stages);
            self.read = k + 1;
        }
        Ok(self.tiles.get(*t).copied().zip(r.part))
    }
}

impl Parts for Files<'_> {
    fn len(&self) -> usize {
        self.files.len()
    }

    fn look(&mut self, k: usize, f: &mut dyn FnMut(&Tile, &Part)) -> CoreResult<()> {
        if let Some((t, p)) = self.load(k)? {
            f(&t, &p);
        }
        Ok(())
    }

    fn take(&mut self, k: usize) -> CoreResult<Option<(Tile, Part)>> {
        self.load(k)
    }

    fn stages(&mut self) -> Vec<crate::pipeline::StageReport> {
        std::mem::take(&mut self.stages)
    }
}

/// The bytes of a plot's `result.json`, its surfaces written beside it; an area's job's with
/// the area's figures.
fn result_with_surfaces(
    dir: &Path,
    o: crate::pipeline::Output,
    req: &Request,
    plan: &RunPlan,
) -> Result<Vec<u8>> {
    let names = io::outputs::write_surfaces(dir, &o)?;
    let area = match &req.area {
        Some((ask, known)) => {
            let grid = &plan.params.grid;
            let (result, cells, crown_agb) =
                app::area::fit(ask, known.clone(), &o.grid, &o.crowns, grid)?;
            Some(crate::store::AreaOutcome {
                result,
                cells,
                crown_agb,
            })
        }
        None => None,
    };
    let mut r = RunResult::from(o);
    r.area = area;
    r.surfaces = crate::store::RunSurfaces::named(&names);
    Ok(serde_json::to_vec(&r)?)
}

fn plot_or_server_wood(dir: &Path, req: &Request) -> Result<crate::pipeline::biomass::WoodDensity> {
    let own = dir.join("wood.csv");
    if own.is_file() {
        return Ok(io::tables::wood_density_bytes(
            &std::fs::read(own)?,
            "plot upload",
        )?);
    }
    Ok(io::tables::wood_density_or_bundled(
        req.wood_density.as_deref(),
    )?)
}

fn fail(dir: &Path, e: &Error) -> i32 {
    // Also the worker's last words, in case error.json cannot be written (a full disk).
    eprintln!("job failed: {e}");
    let body = WorkerError {
        message: e.to_string(),
        cancelled: matches!(e, Error::Core(CoreError::Cancelled)),
    };
    let _ = serde_json::to_vec(&body)
        .map_err(Error::from)
        .and_then(|b| write_atomic(&dir.join("error.json"), &b));
    2
}

/// The worker ends with the server: an orphan would hold a whole plot in memory for nothing.
fn die_with_parent() {
    #[cfg(target_os = "linux")]
    // SAFETY: prctl(PR_SET_PDEATHSIG) only sets a flag of this process.
    unsafe {
        libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
    }
    // The parent may have died before the call.
    // SAFETY: getppid has no preconditions.
    if unsafe { libc::getppid() } == 1 {
        std::process::exit(3);
    }
}
