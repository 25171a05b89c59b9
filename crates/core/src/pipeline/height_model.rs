//! Heights where the scan cannot give them: a height–diameter model of the plot (Näslund 1936,
//! H = 1.3 + D² / (a + b·D)², D in cm, H in m), fitted robustly on the trees whose tops the
//! scan saw, gives the height of a tree that has none, or whose measured height is implausible
//! against the model: more than `k_sigma` residual SDs off in log height, or `k_unseen` for a
//! tree whose top the scan may not have seen (`top_occluded`, `height_from_chm`: such a height
//! is often right, so the flag alone does not replace it). Such a tree keeps its measured
//! height in `height_measured_m`, takes the model's, is flagged `height_modelled` with the
//! reason, and its height's SD (the model's prediction error) enters the Monte Carlo in place
//! of the measurement's. A plot with too few well-measured trees, or whose heights do not
//! follow a curve (residual SD above `max_sd_log`), gets no model: its heights stay as
//! measured and flagged.
//!
//! Merged scope: the model is fitted on every tree of the plot, after the tiles are merged.
use serde::{Deserialize, Serialize};

use super::flag::Flag;
use super::output::TreeRow;
use super::stage::{Merge, Scope, Spec, Stage, StageMetrics};
use crate::params::check::Check;

/// The plot's height–diameter model.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct HdParams {
    /// Fit a model and use it for the heights the scan did not see.
    pub enabled: bool,
    /// Well-measured trees (DBH and a seen top) a model needs (count).
    pub min_trees: usize,
    /// A measured height this many residual SDs (log height) off the model is implausible.
    pub k_sigma: f64,
    /// The same for a tree whose top the scan may not have seen (`top_occluded`,
    /// `height_from_chm`).
    pub k_unseen: f64,
    /// A model whose residual SD (log height) is above this is not used: the plot's heights
    /// do not follow one curve (mixed stands, or a scan that saw few tops).
    pub max_sd_log: f64,
    /// Trees further than this many robust SDs off the fit are left out of the next fit.
    pub trim_sigma: f64,
    /// Fit, trim, refit: this many rounds.
    pub rounds: usize,
    /// The model is used within the fitted DBH range widened by this share on each side
    /// (fraction): beyond it an extrapolated height is no better than the measured one.
    pub range_margin: f64,
}

impl Default for HdParams {
    fn default() -> Self {
        HdParams {
            enabled: true,
            min_trees: 8,
            k_sigma: 3.0,
            k_unseen: 2.0,
            max_sd_log: 0.2,
            trim_sigma: 2.5,
            rounds: 3,
            range_margin: 0.25,
        }
    }
}

impl HdParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.count("height_model.min_trees", self.min_trees, 3, 100_000);
        c.range("height_model.k_sigma", self.k_sigma, 1.0, 20.0);
        c.range("height_model.k_unseen", self.k_unseen, 0.5, 20.0);
        c.range("height_model.max_sd_log", self.max_sd_log, 0.01, 2.0);
        c.range("height_model.trim_sigma", self.trim_sigma, 1.0, 20.0);
        c.count("height_model.rounds", self.rounds, 1, 20);
        c.range("height_model.range_margin", self.range_margin, 0.0, 2.0);
    }
}

/// Where a tree's height came from.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum HeightSource {
    /// The scan: the tree's own top (or the canopy model above it, flagged).
    Tls,
    /// The plot's height–diameter model.
    HdModel,
}

impl HeightSource {
    /// Its name in CSV.
    pub fn as_str(&self) -> &'static str {
        match self {
            HeightSource::Tls => "tls",
            HeightSource::HdModel => "hd_model",
        }
    }
}

/// A fitted Näslund model, H = 1.3 + D² / (a + b·D)².
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct HdModel {
    /// `a` (cm m^-1/2).
    pub a: f64,
    /// `b` (m^-1/2).
    pub b: f64,
    /// Trees in the final fit.
    pub trees: usize,
    /// Well-measured trees offered to the fit (the rest were trimmed).
    pub candidates: usize,
    /// SD of the fit's residuals in log height (the relative height error of a modelled tree).
    pub sd_log: f64,
    /// RMSE of the fit's heights (m).
    pub rmse_m: f64,
    /// DBH range of the fitted trees (cm).
    pub dbh_range_cm: [f64; 2],
    /// Trees that took the model's height.
    pub modelled: usize,
    /// Whether its heights were used (`false`: its residual SD is above
    /// `height_model.max_sd_log`).
    pub used: bool,
    /// The fitted trees' DBH (cm) and height (m), for the report's curve.
    pub points: Vec<[f64; 2]>,
}

impl HdModel {
    /// The model's height at `dbh_cm` (m).
    pub fn height(&self, dbh_cm: f64) -> f64 {
        let s = self.a + self.b * dbh_cm;
        1.3 + dbh_cm * dbh_cm / (s * s)
    }

    /// Whether the model is used at `dbh_cm` (within the fitted range and its margin).
    fn covers(&self, dbh_cm: f64, margin: f64) -> bool {
        let [lo, hi] = self.dbh_range_cm;
        let w = (hi - lo).max(1.0) * margin;
        dbh_cm >= lo - w && dbh_cm <= hi + w
    }
}

/// Why the scan's height of `t` is not used, if it is not.
fn unseen(t: &TreeRow) -> Option<&'static str> {
    if t.height_m.is_none() {
        Some("no height measured")
    } else if t.flags.contains(&Flag::TopOccluded) {
        Some("top occluded by another crown")
    } else if t.flags.contains(&Flag::HeightFromChm) {
        Some("too few points of its own at the top")
    } else {
        None
    }
}

/// The well-measured trees: a DBH and a seen top above breast height.
fn candidates(trees: &[TreeRow]) -> Vec<[f64; 2]> {
    trees
        .iter()
        .filter(|t| unseen(t).is_none())
        .filter_map(|t| Some([t.dbh_cm?, t.height_m?]))
        .filter(|[d, h]| *d > 0.0 && *h > 1.8 && d.is_finite() && h.is_finite())
        .collect()
}

/// Least squares of D / √(H − 1.3) = a + b·D (Näslund's linear form).
fn fit_once(pts: &[[f64; 2]]) -> Option<(f64, f64)> {
    let n = pts.len() as f64;
    let xy: Vec<(f64, f64)> = pts
        .iter()
        .map(|[d, h]| (*d, d / (h - 1.3).sqrt()))
        .collect();
    let (mx, my) = (
        xy.iter().map(|p| p.0).sum::<f64>() / n,
        xy.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxx: f64 = xy.iter().map(|p| (p.0 - mx).powi(2)).sum();
    if sxx <= 1e-9 {
        return None;
    }
    let b = xy.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>() / sxx;
    let a = my - b * mx;
    Some((a, b))
}

/// The log-height residuals of `pts` under (a, b).
fn residuals(m: &HdModel, pts: &[[f64; 2]]) -> Vec<f64> {
    pts.iter()
        .map(|[d, h]| h.ln() - m.height(*d).ln())
        .collect()
}

/// The model of the plot's well-measured trees, `None` when there are too few or the fit is
/// not a height curve (not rising, not finite over the trees' DBH range).
pub fn fit(trees: &[TreeRow], p: &HdParams) -> Option<HdModel> {
    let all = candidates(trees);
    if all.len() < p.min_trees {
        return None;
    }
    let mut kept = all.clone();
    let mut m = HdModel::default();
    for _ in 0..p.rounds {
        let (a, b) = fit_once(&kept)?;
        m.a = a;
        m.b = b;
        let r = residuals(&m, &all);
        let mut abs: Vec<f64> = r.iter().map(|e| e.abs()).collect();
        abs.sort_by(f64::total_cmp);
        let sd = (1.4826 * abs[abs.len() / 2]).max(0.01);
        let next: Vec<[f64; 2]> = all
            .iter()
            .zip(&r)
            .filter(|(_, e)| e.abs() <= p.trim_sigma * sd)
            .map(|(q, _)| *q)
            .collect();
        if next.len() < p.min_trees {
            break;
        }
        kept = next;
    }
    let (a, b) = fit_once(&kept)?;
    m.a = a;
    m.b = b;
    let lo = kept.iter().map(|q| q[0]).fold(f64::MAX, f64::min);
    let hi = kept.iter().map(|q| q[0]).fold(f64::MIN, f64::max);
    // A height curve: positive denominators and rising heights over the fitted range.
    let rising = (0..=10).all(|k| {
        let d = lo + (hi - lo) * k as f64 / 10.0;
        let s = a + b * d;
        s > 0.0 && (a / (s * s * s)) > 0.0 && m.height(d).is_finite()
    });
    if !rising {
        return None;
    }
    let r = residuals(&m, &kept);
    let n = r.len() as f64;
    m.sd_log = (r.iter().map(|e| e * e).sum::<f64>() / (n - 2.0).max(1.0)).sqrt();
    m.rmse_m = (kept
        .iter()
        .map(|[d, h]| (h - m.height(*d)).powi(2))
        .sum::<f64>()
        / n)
        .sqrt();
    m.trees = kept.len();
    m.candidates = all.len();
    m.dbh_range_cm = [lo, hi];
    m.points = kept;
    Some(m)
}

/// Gives every tree its height source, and the model's height to those the scan did not see
/// or measured implausibly; the model, `None` when the plot has none.
pub fn apply(trees: &mut [TreeRow], p: &HdParams) -> Option<HdModel> {
    for t in trees.iter_mut() {
        t.height_source = t.height_m.map(|_| HeightSource::Tls);
    }
    if !p.enabled {
        return None;
    }
    let mut m = fit(trees, p)?;
    m.used = m.sd_log <= p.max_sd_log;
    if !m.used {
        return Some(m);
    }
    for t in trees.iter_mut() {
        let Some(d) = t.dbh_cm.filter(|d| m.covers(*d, p.range_margin)) else {
            continue;
        };
        let model = m.height(d);
        let why = unseen(t);
        let reason = match t.height_m {
            None => Some("no height measured".to_string()),
            Some(h) => {
                let k = if why.is_some() { p.k_unseen } else { p.k_sigma };
                ((h.ln() - model.ln()).abs() > k * m.sd_log).then(|| {
                    format!(
                        "measured {h:.1} m is implausible against the height–diameter model{}",
                        why.map_or(String::new(), |w| format!(" ({w})"))
                    )
                })
            }
        };
        if let Some(why) = reason {
            // Rounded as the scan's heights are reported (cm, mm).
            let cm = |v: f64| (v * 100.0).round() / 100.0;
            t.height_measured_m = t.height_m;
            t.height_m = Some(cm(model));
            t.height_sd_m = Some((model * m.sd_log * 1000.0).round() / 1000.0);
            t.height_source = Some(HeightSource::HdModel);
            t.height_reason = Some(why);
            t.flags.push(Flag::HeightModelled);
            m.modelled += 1;
        }
    }
    Some(m)
}

/// The height–diameter model stage.
pub struct HeightModelStage;

/// What the stage measured.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct HdMetrics {
    /// Trees it saw.
    pub trees: usize,
    /// Trees in the model's fit (0: no model).
    pub fitted: usize,
    /// Trees that took the model's height.
    pub modelled: usize,
}

impl StageMetrics for HdMetrics {
    fn points_out(&self) -> usize {
        self.trees
    }
}

impl Stage for HeightModelStage {
    const SPEC: Spec = Spec {
        name: "height_model",
        scope: Scope::Merged,
        share: 0.01,
        output: "heights from the plot's height–diameter model where the scan saw no top",
        merge: Merge::Whole,
    };
    type Params<'a> = &'a HdParams;
    type Input<'a> = &'a mut [TreeRow];
    type Output = Option<HdModel>;
    type Metrics = HdMetrics;
    fn run(
        trees: &mut [TreeRow],
        p: &HdParams,
    ) -> crate::error::Result<(Option<HdModel>, HdMetrics)> {
        let m = apply(trees, p);
        let metrics = HdMetrics {
            trees: trees.len(),
            fitted: m.as_ref().map_or(0, |m| m.trees),
            modelled: m.as_ref().map_or(0, |m| m.modelled),
        };
        Ok((m, metrics))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tree(d: f64, h: Option<f64>, flags: Vec<Flag>) -> TreeRow {
        TreeRow {
            dbh_cm: Some(d),
            height_m: h,
            flags,
            ..Default::default()
        }
    }

    #[test]
    fn a_curve_fitted_on_seen_tops_gives_the_unseen_their_height() {
        let truth = HdModel {
            a: 1.6,
            b: 0.16,
            ..Default::default()
        };
        let mut trees: Vec<TreeRow> = (0..20)
            .map(|k| {
                let d = 10.0 + 2.0 * k as f64;
                // ±3 % scatter, alternating.
                let e = if k % 2 == 0 { 1.03 } else { 0.97 };
                tree(d, Some(truth.height(d) * e), vec![])
            })
            .collect();
        trees.push(tree(30.0, Some(40.0), vec![Flag::TopOccluded]));
        trees.push(tree(24.0, None, vec![]));
        trees.push(tree(36.0, Some(9.0), vec![]));
        let m = apply(&mut trees, &HdParams::default()).unwrap();
        assert_eq!(m.modelled, 3);
        assert!(m.used);
        for t in &trees[20..] {
            let d = t.dbh_cm.unwrap();
            assert_eq!(t.height_source, Some(HeightSource::HdModel));
            assert!((t.height_m.unwrap() - truth.height(d)).abs() < 0.5, "{t:?}");
            assert!(t.flags.contains(&Flag::HeightModelled));
        }
        assert_eq!(trees[22].height_measured_m, Some(9.0));
        assert!(
            trees[..20]
                .iter()
                .all(|t| t.height_source == Some(HeightSource::Tls))
        );
    }

    #[test]
    fn too_few_trees_give_no_model() {
        let mut trees: Vec<TreeRow> = (0..5)
            .map(|k| tree(10.0 + k as f64, Some(12.0), vec![]))
            .collect();
        assert!(apply(&mut trees, &HdParams::default()).is_none());
        assert!(
            trees
                .iter()
                .all(|t| t.height_source == Some(HeightSource::Tls))
        );
    }
}
