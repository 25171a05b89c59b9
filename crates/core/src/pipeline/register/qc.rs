//! The registration QC: the report's residuals and the scans' faults against the thresholds,
//! into `pass` and its reasons, and the warnings a pass does not show.
use super::params::RegisterParams;
use super::report::{RegistrationReport, TieMethod};

/// Fills `pass`, `reasons` and `warnings` of a report from its residuals and the scans' faults.
pub(super) fn judge(r: &mut RegistrationReport, p: &RegisterParams) {
    let limit = p.max_rmse_m;
    if let Some(v) = r.target_rmse_m.filter(|v| *v > limit) {
        r.reasons.push(format!(
            "target RMSE {:.1} mm exceeds {:.1} mm",
            v * 1e3,
            limit * 1e3
        ));
    }
    for s in &r.scans {
        match (&s.reason, s.method) {
            (Some(why), TieMethod::Untied) => r.warnings.push(format!(
                "scan {}{} left out of the plot ({why}): trees only it saw are missing",
                s.scan,
                s.station
                    .as_ref()
                    .map_or(String::new(), |n| format!(" ({n})"))
            )),
            (Some(why), _) => r.reasons.push(format!("scan {}: {why}", s.scan)),
            (None, _) => {}
        }
        let Some(i) = s.icp.as_ref() else { continue };
        if !i.converged {
            r.reasons.push(format!(
                "ICP of scan {} did not converge ({} iterations)",
                s.scan, i.iterations
            ));
        } else if i.stem_overlap < p.icp_min_stem_overlap {
            r.reasons.push(format!(
                "scan {}: only {:.0} % of its stem surfaces meet the other scans after ICP (below {:.0} %): the alignment is wrong or the scans hardly overlap",
                s.scan,
                100.0 * i.stem_overlap,
                100.0 * p.icp_min_stem_overlap
            ));
        }
    }
    if let Some(g) = &r.georef {
        let (what, e) = if g.check.n > 0 {
            ("check", &g.check)
        } else {
            ("control", &g.control)
        };
        if e.xyz > limit {
            r.reasons.push(format!(
                "georeferencing {what}-point RMSE {:.1} mm exceeds {:.1} mm",
                e.xyz * 1e3,
                limit * 1e3
            ));
        }
    }
    r.pass = r.reasons.is_empty();
}
