//! Range checks for parameters: every stage's `validate` reports into one [`Check`], which
//! names each field that fails by its path.
use crate::error::{Error, Result};

/// Range checks that collect the path of every field that fails.
#[derive(Default)]
pub struct Check {
    errors: Vec<String>,
}

impl Check {
    /// `v` must be finite and within `lo..=hi`.
    pub fn range(&mut self, field: &str, v: f64, lo: f64, hi: f64) {
        if !(v.is_finite() && v >= lo && v <= hi) {
            self.errors
                .push(format!("{field} = {v} must be within {lo}..{hi}"));
        }
    }

    /// A count within `lo..=hi`.
    pub fn count(&mut self, field: &str, v: usize, lo: usize, hi: usize) {
        if !(lo..=hi).contains(&v) {
            self.errors
                .push(format!("{field} = {v} must be within {lo}..{hi}"));
        }
    }

    /// A condition between fields.
    pub fn holds(&mut self, ok: bool, what: &str) {
        if !ok {
            self.errors.push(what.to_string());
        }
    }

    /// `Err` naming every failed field under `root`, or `Ok`.
    pub fn finish(self, root: &str) -> Result<()> {
        if self.errors.is_empty() {
            return Ok(());
        }
        let list: Vec<String> = self.errors.iter().map(|e| format!("{root}.{e}")).collect();
        Err(Error::invalid(list.join("; ")))
    }
}
