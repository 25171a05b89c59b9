//! The memory model of a job: what the pipeline holds per input point (measured by
//! `bench pipeline`, not tunables: changing them changes no result, only which plots are
//! refused), the budget a job may use on this machine, and the worker's address-space backstop.
use crate::error::{Error, Result};

/// Memory a job may use, and what the pipeline needs per input point.
#[derive(Clone, Copy, Debug)]
pub struct Budget {
    /// Bytes a job may hold.
    pub bytes: u64,
}

// The memory model. These are measurements of the code as it is (re-measure with `bench
// pipeline` when a stage's data structures change), not parameters: they decide which plots are
// refused for memory, never a result.

/// Peak memory per input point, measured by `bench pipeline` on 10 M points: 48.2–48.7 bytes
/// for the stem map and 110.5–110.9 with the QSM stage; rounded up.
const BYTES_PER_POINT_STEM_MAP: u64 = 50;
/// See [`BYTES_PER_POINT_STEM_MAP`]: with the QSM stage.
const BYTES_PER_POINT_QSM: u64 = 120;
/// Carrying the input's intensity and GPS time to exported clouds: 65.9–66.8 bytes for the
/// stem map, 119.6–119.8 with the QSM stage (same benchmark with the clouds kept); rounded up.
const BYTES_PER_POINT_STEM_MAP_EXPORT: u64 = 70;
/// See [`BYTES_PER_POINT_STEM_MAP_EXPORT`]: with the QSM stage.
const BYTES_PER_POINT_QSM_EXPORT: u64 = 130;
/// The process itself, its libraries and thread stacks.
const BASE_BYTES: u64 = 96 << 20;
/// The machine's memory when /proc/meminfo cannot be read (bytes): a small machine.
const FALLBACK_MACHINE_BYTES: u64 = 4 << 30;
/// What glibc's arenas and rayon's stacks reserve without using, on top of twice the budget
/// (bytes): address space, not memory, so the backstop only catches a runaway allocation.
const BACKSTOP_SLACK_BYTES: u64 = 2 << 30;

/// What a job holds per input point beyond its coordinates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Load {
    /// The QSM stage runs (its graphs are the largest structure).
    pub qsm: bool,
    /// Point clouds are written, so the input's attributes are carried through every stage.
    pub export: bool,
}

impl Load {
    /// The stem map alone, nothing exported.
    pub const STEM_MAP: Load = Load {
        qsm: false,
        export: false,
    };

    /// The load of a job run with these parameters.
    pub fn of(p: &crate::params::Params) -> Load {
        Load {
            qsm: p.qsm.enabled,
            export: p.segment.export_points,
        }
    }
}

impl Budget {
    /// 80 % of the machine's memory shared by `workers` jobs at once.
    pub fn from_machine(workers: usize) -> Budget {
        let total = std::fs::read_to_string("/proc/meminfo")
            .ok()
            .and_then(|s| {
                s.lines()
                    .find(|l| l.starts_with("MemTotal:"))
                    .and_then(|l| l.split_whitespace().nth(1))
                    .and_then(|v| v.parse::<u64>().ok())
            })
            .map_or(FALLBACK_MACHINE_BYTES, |kb| kb * 1024);
        Budget {
            bytes: total / 5 * 4 / workers.max(1) as u64,
        }
    }

    pub(crate) fn from_mb(mb: u64) -> Budget {
        Budget {
            bytes: mb.saturating_mul(1 << 20),
        }
    }

    fn per_point(load: Load) -> u64 {
        match (load.qsm, load.export) {
            (false, false) => BYTES_PER_POINT_STEM_MAP,
            (true, false) => BYTES_PER_POINT_QSM,
            (false, true) => BYTES_PER_POINT_STEM_MAP_EXPORT,
            (true, true) => BYTES_PER_POINT_QSM_EXPORT,
        }
    }

    /// Points a job can hold within the budget.
    pub fn max_points(&self, load: Load) -> u64 {
        self.bytes.saturating_sub(BASE_BYTES) / Self::per_point(load)
    }

    /// Refuses, before anything is read, a job whose declared points need more than the budget.
    pub fn check(&self, points: u64, load: Load) -> Result<()> {
        let need = points
            .saturating_mul(Self::per_point(load))
            .saturating_add(BASE_BYTES);
        if need <= self.bytes {
            return Ok(());
        }
        let mb = |b: u64| b >> 20;
        let hint = if load.qsm {
            "; turn the QSM off (params.qsm.enabled = false) to need less than half"
        } else {
            ""
        };
        Err(Error::stage(
            "read",
            format!(
                "the plot's {points} points need about {} MiB, above the job memory budget of {} MiB (--job-memory-mb){hint}, or cut it into smaller tiles (params.tiles.size_m)",
                mb(need),
                mb(self.bytes)
            ),
        ))
    }

    /// The worker's address-space limit: twice the budget plus room for what glibc and
    /// rayon reserve without using.
    pub(crate) fn backstop(&self) -> u64 {
        self.bytes
            .saturating_mul(2)
            .saturating_add(BACKSTOP_SLACK_BYTES)
    }
}

/// Resident and peak resident memory (bytes) of a process, from /proc.
pub fn rss(pid: u32) -> (u64, u64) {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    let field = |k: &str| {
        s.lines()
            .find(|l| l.starts_with(k))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0)
            * 1024
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// Caps the worker's address space, so a runaway allocation fails inside the worker.
pub(super) fn limit_memory(bytes: u64) {
    let lim = libc::rlimit {
        rlim_cur: bytes as libc::rlim_t,
        rlim_max: bytes as libc::rlim_t,
    };
    // SAFETY: setrlimit reads the struct we pass; it affects only this process.
    if unsafe { libc::setrlimit(libc::RLIMIT_AS, &lim) } != 0 {
        eprintln!("could not set the worker's memory limit");
    }
}
