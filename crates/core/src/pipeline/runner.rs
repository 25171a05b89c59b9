//! The stage runner: the one place that owns progress, cancellation, the tracing span, timing,
//! memory release and the metrics record of every stage, so that a stage is just a function
//! from its input and parameters to its output and typed metrics.
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::stage::{READ, Scope, Stage, StageMetrics};
use crate::error::{Error, Result};

/// Progress and cancellation, shared with the job runner.
pub struct Hooks<'a> {
    /// Called with a stage name and the job's fraction done as each stage starts.
    pub progress: &'a (dyn Fn(&str, f64) + Sync),
    /// Set to stop the run at the next stage boundary.
    pub cancel: &'a AtomicBool,
}

impl Hooks<'_> {
    fn check(&self) -> Result<()> {
        if self.cancel.load(Ordering::Relaxed) {
            Err(Error::Cancelled)
        } else {
            Ok(())
        }
    }
}

/// What one stage did, as recorded with the run.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct StageReport {
    pub name: String,
    pub seconds: f64,
    pub points_in: usize,
    pub points_out: usize,
    /// The stage's typed metrics, serialised.
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub metrics: serde_json::Value,
}

/// Watches stages run (the benchmark samples memory this way).
pub trait Observer: Sync {
    /// A stage is about to start.
    fn started(&self, _name: &str) {}
    /// A stage ended.
    fn finished(&self, _report: &StageReport) {}
}

/// Runs stages in order and keeps their reports.
pub struct Runner<'a> {
    hooks: &'a Hooks<'a>,
    observer: Option<&'a dyn Observer>,
    /// The phase of the run: which [`Scope`] of stage may run now.
    phase: Scope,
    /// Reports of the stages run so far.
    pub stages: Vec<StageReport>,
}

impl<'a> Runner<'a> {
    pub fn new(hooks: &'a Hooks<'a>) -> Runner<'a> {
        Runner {
            hooks,
            observer: None,
            phase: Scope::Plot,
            stages: Vec::new(),
        }
    }

    /// The same, reporting to `observer`.
    pub fn observed(hooks: &'a Hooks<'a>, observer: &'a dyn Observer) -> Runner<'a> {
        Runner {
            hooks,
            observer: Some(observer),
            phase: Scope::Plot,
            stages: Vec::new(),
        }
    }

    /// Enters a phase: the whole plot (before tiling), one tile's chain, or the merged plot.
    pub fn enter(&mut self, phase: Scope) {
        self.phase = phase;
    }

    /// Runs stage `S` on `input` with its parameters `p`: progress at its place in the chain,
    /// a span, its time and metrics recorded. A stage outside the chain, or of another phase
    /// than the one entered, is an internal error.
    pub fn run<S: Stage>(
        &mut self,
        input: S::Input<'_>,
        p: S::Params<'_>,
        points_in: usize,
    ) -> Result<(S::Output, S::Metrics)> {
        let name = S::SPEC.name;
        let Some((_, at)) = super::position(name) else {
            return Err(Error::internal(format!("stage {name} is not in the chain")));
        };
        if S::SPEC.scope != self.phase {
            return Err(Error::internal(format!(
                "stage {name} runs {:?}, not in the {:?} phase",
                S::SPEC.scope,
                self.phase
            )));
        }
        self.stage(name, at, points_in, || S::run(input, p))
    }

    /// The input stage: reading the scans (the whole plot, or one tile's window).
    pub fn read<T, M: StageMetrics>(
        &mut self,
        f: impl FnOnce() -> Result<(T, M)>,
    ) -> Result<(T, M)> {
        self.stage(READ.name, 0.0, 0, f)
    }

    /// Runs one stage: reports progress `at` (0–1 of the job), runs `f` in a span, records
    /// its time and metrics, hands freed memory back, and stops if cancellation was asked.
    fn stage<T, M: StageMetrics>(
        &mut self,
        name: &'static str,
        at: f64,
        points_in: usize,
        f: impl FnOnce() -> Result<(T, M)>,
    ) -> Result<(T, M)> {
        (self.hooks.progress)(name, at);
        if let Some(o) = self.observer {
            o.started(name);
        }
        let t = Instant::now();
        let (out, metrics) = tracing::info_span!("stage", name).in_scope(f)?;
        let seconds = t.elapsed().as_secs_f64();
        let report = StageReport {
            name: name.into(),
            seconds,
            points_in,
            points_out: metrics.points_out(),
            metrics: serde_json::to_value(&metrics)?,
        };
        tracing::info!(
            stage = name,
            seconds,
            points_in,
            points_out = report.points_out,
            "stage done"
        );
        release_free_memory();
        if let Some(o) = self.observer {
            o.finished(&report);
        }
        self.stages.push(report);
        self.hooks.check()?;
        Ok((out, metrics))
    }

    /// Reports the end of the run.
    pub fn done(&self) {
        (self.hooks.progress)("done", 1.0);
    }
}

/// Hands memory freed by a stage (the input cloud, sort buffers) back to the OS: glibc keeps
/// large freed blocks in its heap otherwise, and the next stages' peak would include them.
pub(crate) fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free heap pages; it touches no live allocation.
    unsafe {
        libc::malloc_trim(0);
    }
}
