//! The model QC: a tree's cylinder model checked against the tree's own breast-height
//! diameter and height, its coverage of the wood, its branch/stem balance and how much of
//! its stem was fitted, into a `QsmStatus` and the reasons.
use serde::{Deserialize, Serialize};

use super::{Qsm, QsmParams};

/// Whether a tree's cylinder model can be used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum QsmStatus {
    /// Every check passed: the whole-tree volume can carry the biomass.
    Ok,
    /// The stem is usable but something else is not (see the reason): the whole-tree volume
    /// is reported for inspection, not used.
    Partial,
    /// No usable model: its volumes are null.
    Failed,
}

impl QsmStatus {
    /// The name used in CSV.
    pub fn as_str(&self) -> &'static str {
        match self {
            QsmStatus::Ok => "ok",
            QsmStatus::Partial => "partial",
            QsmStatus::Failed => "failed",
        }
    }
}

/// The QC of one tree's model against the tree's own measurements.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct QsmQc {
    /// The worst outcome of the checks.
    pub status: QsmStatus,
    /// Every check that did not pass, `; `-joined.
    pub reason: Option<String>,
    /// Branch volume / stem volume.
    pub branch_stem_ratio: Option<f64>,
    /// Stem length / tree height.
    pub stem_length_ratio: Option<f64>,
}

/// The checks that did not pass so far: the worst status and the reasons, in order.
struct Findings {
    worst: QsmStatus,
    why: Vec<String>,
}

impl Findings {
    /// Records a check that did not pass.
    fn fail(&mut self, status: QsmStatus, text: String) {
        self.worst = self.worst.max(status);
        self.why.push(text);
    }
}

/// How the scan saw the tree: the arc of its breast-height circle covered by points
/// (degrees) and whether its top was seen.
#[derive(Clone, Copy, Debug)]
pub(crate) struct View {
    pub arc_deg: f64,
    pub top_seen: bool,
}

impl View {
    /// Seen all round, top included.
    #[cfg(test)]
    pub(crate) const FULL: View = View {
        arc_deg: 360.0,
        top_seen: true,
    };
}

/// Checks a model against the tree's breast-height diameter (cm) and height (m), and how
/// the scan saw it.
pub(crate) fn qc(
    model: Option<&Qsm>,
    dbh_cm: f64,
    height_m: f64,
    view: View,
    p: &QsmParams,
) -> QsmQc {
    let failed = |why: &str| QsmQc {
        status: QsmStatus::Failed,
        reason: Some(why.to_string()),
        branch_stem_ratio: None,
        stem_length_ratio: None,
    };
    let Some(q) = model else {
        return failed("no model: the tree's wood points did not form a connected graph");
    };
    if q.cylinders.is_empty() || q.stem_volume_m3 <= 0.0 {
        return failed("no stem cylinders");
    }
    let ratio = q.branch_volume_m3 / q.stem_volume_m3;
    let length = (height_m > 0.0).then(|| q.stem_length_m / height_m);
    let mut out = QsmQc {
        status: QsmStatus::Ok,
        reason: None,
        branch_stem_ratio: Some(ratio),
        stem_length_ratio: length,
    };
    let mut f = Findings {
        worst: QsmStatus::Ok,
        why: Vec::new(),
    };
    check_dbh(q, dbh_cm, p, &mut f);
    if let Some(l) = length {
        check_stem_length(q, height_m, l, p, &mut f);
    }
    if let Some(c) = q.coverage.filter(|c| *c < p.qc_min_coverage) {
        f.fail(
            QsmStatus::Partial,
            format!("{:.0} % of the wood points on the cylinders", 100.0 * c),
        );
    }
    if ratio > p.qc_max_branch_stem_ratio {
        f.fail(
            QsmStatus::Partial,
            format!("branch volume {ratio:.1} × the stem: foliage likely modelled as wood"),
        );
    }
    check_fitted_share(q, p, &mut f);
    if view.arc_deg < p.qc_one_sided_arc_deg && !view.top_seen {
        f.fail(
            QsmStatus::Partial,
            format!(
                "seen from one side ({:.0}° at breast height) with its top unseen: the far side and upper stem are missing",
                view.arc_deg
            ),
        );
    }
    out.status = f.worst;
    out.reason = (!f.why.is_empty()).then(|| f.why.join("; "));
    out
}

/// The model's DBH against the breast-height fit's `dbh_cm`.
fn check_dbh(q: &Qsm, dbh_cm: f64, p: &QsmParams, f: &mut Findings) {
    match q.dbh_cm {
        None => f.fail(
            QsmStatus::Failed,
            "no stem cylinder at breast height".into(),
        ),
        Some(d) if dbh_cm > 0.0 => {
            let diff = (d / dbh_cm - 1.0).abs();
            let status = if diff > 2.0 * p.qc_max_dbh_diff_frac {
                Some(QsmStatus::Failed)
            } else {
                (diff > p.qc_max_dbh_diff_frac).then_some(QsmStatus::Partial)
            };
            if let Some(st) = status {
                f.fail(st, format!("model DBH {d:.1} cm vs fitted {dbh_cm:.1} cm"));
            }
        }
        Some(_) => {}
    }
}

/// The stem's length (`l`, a fraction of the tree height `height_m`), as seen and with its
/// completed top.
fn check_stem_length(q: &Qsm, height_m: f64, l: f64, p: &QsmParams, f: &mut Findings) {
    // The stem as seen, without its completed top.
    let seen = (q.stem_length_m - q.top_m) / height_m;
    let top_share = completed_share(q);
    let status = if seen < 0.5 * p.qc_min_stem_length_frac {
        Some(QsmStatus::Failed)
    } else if q.top_m > 0.0 {
        (top_share > p.qc_max_completed_top_share || l > p.qc_max_stem_length_frac)
            .then_some(QsmStatus::Partial)
    } else {
        (l < p.qc_min_stem_length_frac || l > p.qc_max_stem_length_frac)
            .then_some(QsmStatus::Partial)
    };
    if let Some(st) = status {
        let text = if q.top_m > 0.0 {
            format!(
                "stem seen to {:.0} % of the tree height (completed top: {:.0} % of the stem volume)",
                100.0 * seen,
                100.0 * top_share
            )
        } else {
            format!("stem {:.0} % of the tree height", 100.0 * l)
        };
        f.fail(st, text);
    }
}

/// The share of the stem length whose radius was fitted (not set by taper).
fn check_fitted_share(q: &Qsm, p: &QsmParams, f: &mut Findings) {
    let stem_len = q.stem_length_m;
    let fitted: f64 = q
        .cylinders
        .iter()
        .filter(|c| c.branch == 0 && c.fitted)
        .map(|c| c.length_m)
        .sum();
    // (An empty float sum is −0.0, which would print as "-0 %".)
    let share = (fitted / stem_len).max(0.0);
    if stem_len > 0.0 && share < p.qc_min_fitted_stem_share {
        f.fail(
            QsmStatus::Partial,
            format!("{:.0} % of the stem fitted", 100.0 * share),
        );
    }
}

/// Share of the stem volume in the completed top.
fn completed_share(q: &Qsm) -> f64 {
    if q.top_m <= 0.0 || q.stem_volume_m3 <= 0.0 {
        return 0.0;
    }
    let mut left = q.top_m;
    let mut v = 0.0;
    for c in q.cylinders.iter().rev().filter(|c| c.branch == 0) {
        if left <= 1e-9 {
            break;
        }
        v += c.volume_m3();
        left -= c.length_m;
    }
    v / q.stem_volume_m3
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::qsm::tests::stem;

    #[test]
    fn a_model_that_explains_little_of_the_wood_is_partial() {
        let mut q = stem(10.0, |z| 0.15 - 0.01 * z);
        q.coverage = Some(0.2);
        let qc = qc(
            Some(&q),
            q.dbh_cm.unwrap(),
            10.0,
            View::FULL,
            &QsmParams::default(),
        );
        assert_eq!(qc.status, QsmStatus::Partial);
        assert!(qc.reason.unwrap().contains("20 % of the wood points"));
    }

    #[test]
    fn a_tree_seen_from_one_side_with_its_top_in_doubt_is_partial() {
        let q = stem(10.0, |z| 0.15 - 0.01 * z);
        let p = QsmParams::default();
        let of = |arc_deg: f64, top_seen: bool| {
            qc(
                Some(&q),
                q.dbh_cm.unwrap(),
                10.0,
                View { arc_deg, top_seen },
                &p,
            )
        };
        let one_sided = of(150.0, false);
        assert_eq!(one_sided.status, QsmStatus::Partial);
        assert!(
            one_sided
                .reason
                .unwrap()
                .contains("seen from one side (150°")
        );
        // Its top seen, or seen all round: the model stands.
        assert_eq!(of(150.0, true).status, QsmStatus::Ok);
        assert_eq!(of(300.0, false).status, QsmStatus::Ok);
    }
}
