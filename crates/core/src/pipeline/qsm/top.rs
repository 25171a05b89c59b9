//! Top completion: a stem whose top was not seen is completed along its taper up to the
//! tree's height, unless it ends in a fork or ends thick and low in a broadleaf crown.
use nalgebra::Vector3;

use super::{Cylinder, Qsm, QsmParams};

/// Completes a stem whose top was not seen — occluded by the crown below it, or lost among
/// needles — from its last cylinder up to the tree top at local height `top_z`, along a
/// straight taper to zero, as unfitted cylinders of about `shell_m` length whose volumes sum to
/// the cone's. Not where the stem ends in a fork (a child half as thick as its end), and below
/// the top `top_free_share` of the height (ground at local `ground_z`) only where its end
/// radius is within `top_taper_slack` of a straight taper from its breast-height radius to
/// zero at the top: a broadleaf stem that ends low in its crown ends in branches the model
/// already holds. Sets `top_m`.
pub(crate) fn complete_top(q: &mut Qsm, ground_z: f64, top_z: f64, breast_m: f64, p: &QsmParams) {
    let shell = p.shell_m;
    let breast_z = ground_z + breast_m;
    let Some(end) = q.cylinders.iter().rposition(|c| c.branch == 0) else {
        return;
    };
    let e = &q.cylinders[end];
    let tip = Vector3::from(e.start) + Vector3::from(e.axis) * e.length_m;
    let (r_end, id) = (e.radius_m, e.id);
    let rise = top_z - tip.z;
    let r_bh = q.dbh_cm.unwrap_or(0.0) / 200.0;
    if rise <= shell || top_z <= breast_z || r_bh <= 0.0 || r_end <= 0.0 {
        return;
    }
    let expected = r_bh * rise / (top_z - breast_z);
    let forked = q
        .cylinders
        .iter()
        .any(|c| c.parent == Some(id) && c.radius_m >= 0.5 * r_end);
    let low = rise > p.top_free_share * (top_z - ground_z);
    if forked || (low && r_end > p.top_taper_slack * expected) {
        return;
    }
    let pieces = (rise / shell).ceil() as usize;
    let h = rise / pieces as f64;
    let next_id = q.cylinders.iter().map(|c| c.id).max().unwrap_or(0) + 1;
    for k in 0..pieces {
        let (a, b) = (
            r_end * (1.0 - k as f64 / pieces as f64),
            r_end * (1.0 - (k + 1) as f64 / pieces as f64),
        );
        let c = Cylinder {
            id: next_id + k as u32,
            parent: Some(if k == 0 { id } else { next_id + k as u32 - 1 }),
            start: (tip + Vector3::z() * (h * k as f64)).into(),
            axis: [0.0, 0.0, 1.0],
            length_m: h,
            // The frustum's volume as a cylinder's.
            radius_m: ((a * a + a * b + b * b) / 3.0).sqrt(),
            branch: 0,
            order: 0,
            fitted: false,
        };
        let v = c.volume_m3();
        q.volume_m3 += v;
        q.stem_volume_m3 += v;
        q.stem_length_m += h;
        q.cylinders.push(c);
    }
    q.top_m = rise;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pipeline::qsm::qc::{QsmStatus, View, qc};
    use crate::pipeline::qsm::tests::stem;

    /// The defaults with 10 cm shells, the length of the completed pieces.
    fn tenth_shells() -> QsmParams {
        QsmParams {
            shell_m: 0.1,
            ..QsmParams::default()
        }
    }

    #[test]
    fn an_unseen_conifer_top_is_completed_as_a_cone() {
        // Seen to 10 m of a 15 m tree, ending at 5.5 cm: a straight taper from breast height
        // would give 5 cm there.
        let mut q = stem(10.0, |z| 0.15 - 0.01 * z);
        let shells = tenth_shells();
        let (v0, r_end) = (q.stem_volume_m3, q.cylinders[9].radius_m);
        complete_top(&mut q, 0.0, 15.0, 1.3, &shells);
        let cone = std::f64::consts::PI * r_end * r_end * 5.0 / 3.0;
        assert!((q.top_m - 5.0).abs() < 1e-9, "{}", q.top_m);
        assert!((q.stem_volume_m3 - v0 - cone).abs() < 1e-9 * cone.max(1.0));
        assert!((q.stem_length_m - 15.0).abs() < 1e-9);
        assert!(
            q.cylinders
                .iter()
                .skip(10)
                .all(|c| !c.fitted && c.branch == 0)
        );
        let qc = qc(
            Some(&q),
            q.dbh_cm.unwrap(),
            15.0,
            View::FULL,
            &QsmParams::default(),
        );
        assert_eq!(qc.status, QsmStatus::Ok, "{qc:?}");
        // The same top held to a tighter share of the stem volume: partial, and said.
        let strict = QsmParams {
            qc_max_completed_top_share: 0.01,
            ..QsmParams::default()
        };
        let qc = crate::pipeline::qsm::qc(Some(&q), q.dbh_cm.unwrap(), 15.0, View::FULL, &strict);
        assert_eq!(qc.status, QsmStatus::Partial);
        assert!(qc.reason.unwrap().contains("completed top"));
    }

    #[test]
    fn a_stem_ending_in_a_fork_or_thick_and_low_is_not_completed() {
        let shells = tenth_shells();
        let mut forked = stem(10.0, |z| 0.15 - 0.01 * z);
        let end = forked.cylinders[9].clone();
        forked.cylinders.push(Cylinder {
            id: 10,
            parent: Some(9),
            branch: 1,
            order: 1,
            radius_m: 0.6 * end.radius_m,
            start: [0.0, 0.0, 10.0],
            axis: [0.6, 0.0, 0.8],
            ..end
        });
        complete_top(&mut forked, 0.0, 15.0, 1.3, &shells);
        assert_eq!(forked.top_m, 0.0);
        // A broadleaf stem ending at 6 m, 14 cm thick, under a 15 m crown top.
        let mut low = stem(6.0, |_| 0.145);
        complete_top(&mut low, 0.0, 15.0, 1.3, &shells);
        assert_eq!(low.top_m, 0.0);
    }
}
