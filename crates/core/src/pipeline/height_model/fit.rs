//! Fitting the plot's height–diameter model and giving its heights (the stage).
use serde::{Deserialize, Serialize};

use super::{HdModel, HdParams, HeightSource};
use crate::pipeline::flag::Flag;
use crate::pipeline::output::TreeRow;
use crate::pipeline::stage::{Merge, Scope, Spec, Stage, StageMetrics};

/// Why the scan's height of `t` is not used, if it is not.
fn unseen(t: &TreeRow) -> Option<&'static str> {
    if t.height_source == Some(HeightSource::Uav) {
        // The crown's apex seen from above: the best height the plot has.
        None
    } else if t.height_m.is_none() {
        Some("no height measured")
    } else if t.flags.contains(&Flag::TopOccluded) {
        Some("top occluded by another crown")
    } else if t.flags.contains(&Flag::HeightFromChm) {
        Some("too few points of its own at the top")
    } else if t.flags.contains(&Flag::TopUnseen) {
        Some("top not in view of any scanner station")
    } else {
        None
    }
}

/// The well-measured trees: a DBH and a seen top above breast height.
fn candidates(trees: &[TreeRow]) -> Vec<[f64; 2]> {
    trees
        .iter()
        // A top other crowns hid (`top_hidden`) counts: under a neighbour's crown a
        // suppressed tree's top is most often the one the scan has, and the robust fit trims
        // the rest.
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
    for t in trees.iter_mut().filter(|t| t.height_source.is_none()) {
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
    for t in trees
        .iter_mut()
        .filter(|t| t.height_source != Some(HeightSource::Uav))
    {
        let Some(d) = t.dbh_cm.filter(|d| m.covers(*d, p.range_margin)) else {
            continue;
        };
        let model = m.height(d);
        let why = unseen(t);
        let reason = match t.height_m {
            None => Some("no height measured".to_string()),
            // A top that nothing puts in doubt is the scan's measurement: the model, fitted
            // on the plot's mixed social classes, reports its disagreement but does not
            // overrule it (it made a seen 13.7 m tree 9.6 m on a plot of suppressed trees).
            Some(_) if why.is_none() && !t.flags.contains(&Flag::TopHidden) && p.doubted_only => {
                None
            }
            Some(h) => {
                let k = if why.is_some() { p.k_unseen } else { p.k_sigma };
                // Out of every station's view the measured top is a lower bound: the model
                // is the better guess when it is well above it, never when it is lower.
                // Where crowns merge (`top_occluded`) which points are the tree's own is
                // uncertain, and so is what hid its top: no bound then.
                let bound =
                    t.flags.contains(&Flag::TopUnseen) && !t.flags.contains(&Flag::TopOccluded);
                if bound && model <= h * (k * m.sd_log).exp() {
                    // Never lowered (the tree reaches at least as high as its points), and
                    // raised only when the bound lies well below the model: a top hidden by
                    // its own crown is often within the model's scatter.
                    None
                } else if bound {
                    Some(format!(
                        "top not in view of any scanner station: measured {h:.1} m is a lower bound below the height–diameter model's"
                    ))
                } else {
                    ((h.ln() - model.ln()).abs() > k * m.sd_log).then(|| {
                        format!(
                            "measured {h:.1} m is implausible against the height–diameter model{}",
                            why.map_or(String::new(), |w| format!(" ({w})"))
                        )
                    })
                }
            }
        };
        if let Some(why) = reason {
            // Rounded as the scan's heights are reported (cm, mm).
            let cm = |v: f64| (v * 100.0).round() / 100.0;
            t.height_measured_m = t.height_m;
            t.height_sd_m = Some((model * m.sd_log * 1000.0).round() / 1000.0);
            if let Some(c) = reaches(t, model, p.k_unseen * m.sd_log) {
                t.height_m = Some(c);
                t.height_source = Some(HeightSource::Uav);
                t.height_reason = Some(format!(
                    "{why}; no aerial apex of its own, but the aerial canopy over its top ({c:.1} m) lies within the height–diameter model's reach ({model:.1} m)"
                ));
                continue;
            }
            t.height_m = Some(cm(model));
            t.height_source = Some(HeightSource::HdModel);
            t.height_reason = Some(why);
            t.flags.push(Flag::HeightModelled);
            m.modelled += 1;
        }
    }
    Some(m)
}

/// The aerial canopy over `t`'s top when the tree plausibly reaches it: no higher than the
/// model's height times e^`band` (log scale: the model's scatter), no lower than the tree's
/// own points. Seen from above, a tree beside taller crowns may have no apex of its own, but
/// its top is under that surface; a suppressed tree's surface is a taller neighbour's crown,
/// well above its model height.
fn reaches(t: &TreeRow, model: f64, band: f64) -> Option<f64> {
    t.canopy_m
        .filter(|c| c.ln() - model.ln() <= band && *c >= t.height_m.unwrap_or(0.0))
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

    /// 20 trees of 10–48 cm on a Näslund curve, their heights ± `scatter` (alternating).
    fn on_a_curve(scatter: f64) -> (HdModel, Vec<TreeRow>) {
        let truth = HdModel {
            a: 1.6,
            b: 0.16,
            ..Default::default()
        };
        let trees = (0..20)
            .map(|k| {
                let d = 10.0 + 2.0 * k as f64;
                let e = if k % 2 == 0 {
                    1.0 + scatter
                } else {
                    1.0 - scatter
                };
                tree(d, Some(truth.height(d) * e), vec![])
            })
            .collect();
        (truth, trees)
    }

    #[test]
    fn a_curve_fitted_on_seen_tops_gives_the_unseen_their_height() {
        let (truth, mut trees) = on_a_curve(0.03);
        trees.push(tree(30.0, Some(40.0), vec![Flag::TopOccluded]));
        trees.push(tree(24.0, None, vec![]));
        trees.push(tree(36.0, Some(9.0), vec![]));
        // Nothing puts the 9 m top in doubt: by default the model leaves it as measured.
        let mut kept = trees.clone();
        let m = apply(&mut kept, &HdParams::default()).unwrap();
        assert_eq!(m.modelled, 2);
        assert_eq!(
            (kept[22].height_m, kept[22].height_source),
            (Some(9.0), Some(HeightSource::Tls))
        );
        let every = HdParams {
            doubted_only: false,
            ..Default::default()
        };
        let m = apply(&mut trees, &every).unwrap();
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

    /// Under a fused aerial canopy: an unseen top whose canopy lies within the model's reach
    /// takes the canopy (beside taller crowns it had no apex of its own); one whose canopy
    /// is a taller neighbour's crown, far above, takes the model's height.
    #[test]
    fn an_unseen_top_takes_the_canopy_over_it_when_the_model_reaches_it() {
        let (truth, mut trees) = on_a_curve(0.05);
        let model = truth.height(30.0);
        for canopy in [model * 1.05, model * 1.6] {
            let mut t = tree(30.0, Some(8.0), vec![Flag::TopOccluded]);
            t.canopy_m = Some(canopy);
            trees.push(t);
        }
        let m = apply(&mut trees, &HdParams::default()).unwrap();
        let (codominant, suppressed) = (&trees[20], &trees[21]);
        assert_eq!(codominant.height_source, Some(HeightSource::Uav));
        assert_eq!(codominant.height_m, Some(model * 1.05));
        assert!(!codominant.flags.contains(&Flag::HeightModelled));
        assert_eq!(suppressed.height_source, Some(HeightSource::HdModel));
        assert!((suppressed.height_m.unwrap() - m.height(30.0)).abs() < 0.01);
        assert_eq!(m.modelled, 1);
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
