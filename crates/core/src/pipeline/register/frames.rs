//! Coordinate frames: one scan's points out of the merged cloud, local-frame transforms as
//! world-frame ones, and the scans moved into one frame.
use nalgebra::Vector3;

use super::rigid::Similarity;
use crate::cloud::Cloud;

/// One scan's points in the merged cloud's local frame (f64), copied out one scan at a time.
pub(super) fn points_of(cloud: &Cloud, id: u16) -> Vec<Vector3<f64>> {
    cloud
        .xyz
        .iter()
        .zip(&cloud.scan)
        .filter(|(_, s)| **s == id)
        .map(|(q, _)| Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64))
        .collect()
}

/// A local-frame transform (coordinates minus `o`) as a world-frame one.
pub(super) fn to_world(t: &Similarity, o: &Vector3<f64>) -> Similarity {
    Similarity {
        translation: t.translation + o - t.scale * (t.rotation * o),
        ..*t
    }
}

/// Applies a world-frame transform per scan, in place; the new origin is the floored minimum
/// of the result, as for any cloud, so the local coordinates keep their precision.
pub(super) fn transform_cloud<'a>(
    mut cloud: Cloud,
    by_scan: impl Fn(u16) -> &'a Similarity,
) -> Cloud {
    let o = Vector3::from(cloud.origin);
    let world = |q: &[f32; 3], s: u16| {
        by_scan(s).apply(&(o + Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)))
    };
    let origin = crate::cloud::floor_min(
        cloud
            .xyz
            .iter()
            .zip(&cloud.scan)
            .map(|(q, s)| world(q, *s).into()),
    );
    for (q, s) in cloud.xyz.iter_mut().zip(&cloud.scan) {
        let w = world(q, *s);
        *q = [
            (w.x - origin[0]) as f32,
            (w.y - origin[1]) as f32,
            (w.z - origin[2]) as f32,
        ];
    }
    cloud.origin = origin;
    cloud
}
