//! ICP's confirmation of the motions surface descriptors propose: the first motion that
//! converges with the scan's stems on the others', unless a rival is nearly as well supported.
use nalgebra::Vector3;

use super::params::RegisterParams;
use super::rigid::Similarity;
use super::{features, icp};

/// The first of `hyps` (best first) that ICP confirms — converged, with the scan's stems on
/// the others' — as `(transform, ICP report, correspondences explained)`. A rival motion
/// nearly as well supported that ICP also confirms elsewhere makes the tie ambiguous.
pub(super) fn confirm(
    hyps: &[features::Hypothesis],
    scan: &icp::Surface,
    others: &icp::Surface,
    p: &RegisterParams,
) -> std::result::Result<(Similarity, icp::IcpReport, usize), String> {
    let Some(top) = hyps.first() else {
        return Err(format!(
            "no motion explains {} of them",
            p.feature_min_inliers
        ));
    };
    let check = |h: &features::Hypothesis| {
        let (t, r) = icp::refine(scan, others, h.transform, p);
        (r.converged && r.stem_overlap >= p.icp_min_stem_overlap).then_some((t, r, h.inliers))
    };
    for (k, h) in hyps.iter().enumerate() {
        let Some(found) = check(h) else { continue };
        let rival = hyps[k + 1..]
            .iter()
            .filter(|r| 10 * r.inliers >= 7 * h.inliers)
            .filter_map(&check)
            .find(|r| moves_apart(&r.0, &found.0));
        if let Some(r) = rival {
            return Err(format!(
                "ambiguous: two motions ICP confirms explain {} and {} of them",
                h.inliers, r.2
            ));
        }
        return Ok(found);
    }
    Err(format!(
        "ICP confirmed none of {} motions (the best explains {})",
        hyps.len(),
        top.inliers
    ))
}

/// Whether two motions put a point 20 m out more than 5 cm apart.
fn moves_apart(a: &Similarity, b: &Similarity) -> bool {
    let q = Vector3::new(20.0, 20.0, 0.0);
    (a.apply(&q) - b.apply(&q)).norm() > 0.05
}
