//! Fault injection for the crash tests: `TLSCARBON_FAILPOINTS=name[,name…]` makes the named
//! points misbehave, so a test can kill or starve the service at one exact place (inside the
//! result transaction, inside a worker) instead of at a random time. Unset, every point is one
//! relaxed load of a cached flag.
use std::sync::OnceLock;
use std::time::Duration;

fn active() -> &'static [String] {
    static NAMES: OnceLock<Vec<String>> = OnceLock::new();
    NAMES.get_or_init(|| std::env::var("TLSCARBON_FAILPOINTS").map(|v| v.split(',').map(|s| s.trim().to_string()).filter(|s| !s.is_empty()).collect()).unwrap_or_default())
}

/// Whether the point `name` is armed.
pub fn armed(name: &str) -> bool {
    active().iter().any(|a| a == name || a.strip_suffix(":abort").or_else(|| a.strip_suffix(":sleep")) == Some(name))
}

/// At an armed point: `name:abort` aborts the process (as a failed allocation does), `name`
/// or `name:sleep` sleeps 30 s (a window in which a test kills the process).
pub fn point(name: &str) {
    for a in active() {
        if a.strip_suffix(":abort") == Some(name) {
            eprintln!("failpoint {name}: aborting");
            std::process::abort();
        }
        if a == name || a.strip_suffix(":sleep") == Some(name) {
            eprintln!("failpoint {name}: sleeping");
            std::thread::sleep(Duration::from_secs(30));
        }
    }
}
