//! Where a scan's scanner stood, and its angular density: what a far target's expected hits
//! depend on, and what keypoint normals are turned towards.
use std::collections::HashMap;

use nalgebra::Vector3;

use super::params::RegisterParams;
use super::targets;
use crate::geometry::hash::FastHash;

/// The scanner of a scan, local coordinates being the world's minus `o`: at the frame's
/// origin when that lies inside the scan's plan extent and within 5 m of its height range (a
/// scan exported in its scanner's own frame, as TLS software writes single scans), else —
/// a scan delivered in a project frame — 1.5 m over the foot of the scan's densest 1 m column:
/// a terrestrial scanner samples the ground around its tripod most densely. Decimetres off
/// change a far target's expected hits by a few per cent.
pub(super) fn scanner_at(points: &[Vector3<f64>], o: Vector3<f64>) -> Option<Vector3<f64>> {
    let at = -o;
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for q in points {
        lo = lo.inf(q);
        hi = hi.sup(q);
    }
    let inside = at.x > lo.x && at.x < hi.x && at.y > lo.y && at.y < hi.y;
    if inside && at.z > lo.z - 5.0 && at.z < hi.z + 5.0 {
        return Some(at);
    }
    // Only a scan in a project frame pays for the column count.
    let mut cols: HashMap<(i64, i64), (u32, f64), FastHash> = HashMap::with_hasher(FastHash);
    for q in points {
        let e = cols
            .entry((q.x.floor() as i64, q.y.floor() as i64))
            .or_insert((0, f64::INFINITY));
        e.0 += 1;
        e.1 = e.1.min(q.z);
    }
    cols.into_iter()
        .max_by_key(|(k, v)| (v.0, std::cmp::Reverse(*k)))
        .map(|((x, y), (_, z))| Vector3::new(x as f64 + 0.5, y as f64 + 0.5, z + 1.5))
}

/// The scanner of a scan ([`scanner_at`]) with its angular density.
pub(super) fn scanner(
    points: &[Vector3<f64>],
    o: Vector3<f64>,
    p: &RegisterParams,
) -> Option<targets::Scanner> {
    let at = scanner_at(points, o)?;
    let per_sr = targets::angular_density(points, &at, p.target_range_band_m)?;
    Some(targets::Scanner { at, per_sr })
}
