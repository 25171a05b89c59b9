//! Fault injection for the crash tests: `TLSCARBON_FAILPOINTS=name:action[,…]` makes the
//! named points misbehave, so a test can kill or starve the service at one exact place (inside
//! the result transaction, inside a worker) instead of at a random time. Actions: `abort`
//! (as a failed allocation does) and `sleepN` (N seconds: a window to kill the process or fill
//! its disk). Unset, a point is one look at an empty cached list.
use std::sync::OnceLock;
use std::time::Duration;

fn active() -> &'static [(String, String)] {
    static POINTS: OnceLock<Vec<(String, String)>> = OnceLock::new();
    POINTS.get_or_init(|| {
        std::env::var("TLSCARBON_FAILPOINTS")
            .unwrap_or_default()
            .split(',')
            .filter_map(|p| {
                p.trim()
                    .split_once(':')
                    .map(|(n, a)| (n.to_string(), a.to_string()))
            })
            .collect()
    })
}

/// Aborts when `name:abort` is armed; returns the sleep armed at `name`.
fn act(name: &str) -> Option<Duration> {
    let (_, action) = active().iter().find(|(n, _)| n == name)?;
    if action == "abort" {
        eprintln!("failpoint {name}: aborting");
        std::process::abort();
    }
    let secs = action
        .strip_prefix("sleep")
        .and_then(|s| s.parse::<u64>().ok())?;
    eprintln!("failpoint {name}: sleeping {secs} s");
    Some(Duration::from_secs(secs))
}

/// Runs the action armed at `name`, if any (in a thread of its own: it may block).
pub fn point(name: &str) {
    if let Some(d) = act(name) {
        std::thread::sleep(d);
    }
}

/// [`point`] on the async runtime: a sleep yields instead of blocking a runtime thread.
pub async fn point_async(name: &str) {
    if let Some(d) = act(name) {
        tokio::time::sleep(d).await;
    }
}
