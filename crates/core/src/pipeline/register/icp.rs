//! Point-to-plane ICP on stable surfaces only (ground and stems: low surface variation, normal
//! near vertical or near horizontal), trimmed, coarse to fine. Foliage moves in the wind and
//! has no surface, so it is never used for correspondences.
use nalgebra::{Matrix6, Rotation3, Unit, Vector3, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::rigid::Similarity;
use crate::geometry::voxel::{self, VoxelKey};
use crate::geometry::{Index, Shape};
use crate::params::RegisterParams;

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct IcpReport {
    pub iterations: usize,
    /// Correspondences used in the last iteration.
    pub pairs: usize,
    /// RMS point-to-plane distance of the kept correspondences in the last iteration (m).
    pub rmse_m: f64,
    pub converged: bool,
    /// Change that ICP applied on top of the initial transform.
    pub correction_m: f64,
    pub correction_deg: f64,
    /// Share of the scan's vertical stable surfaces (stems) within `icp_overlap_m` of the
    /// others' after the transform, with agreeing normals, among those in the others' reach
    /// (within `icp_reach_m` of any of their stable surfaces): ground matches under any turn about the
    /// vertical, stems only where the scans really meet; stems the others never saw say
    /// nothing either way.
    #[serde(default)]
    pub stem_overlap: f64,
}

/// Surface samples with their normals, in single precision (local coordinates within a few
/// hundred metres keep tens of micrometres; the samples are half what f64 would take, and
/// the target side indexes them as they are).
#[derive(Clone, Debug, Default)]
pub(crate) struct Surface {
    points: Vec<[f32; 3]>,
    normals: Vec<[f32; 3]>,
}

impl Surface {
    /// The stable surfaces of a scan at the finest ICP voxel: what ICP matches, computed once
    /// per scan (a few % of a dense scan's points).
    pub(crate) fn of(points: &[Vector3<f64>], p: &RegisterParams) -> Surface {
        stable(points, p.icp_voxel_m, p)
    }

    /// The samples moved by `t` (normals turned).
    pub(crate) fn moved(&self, t: &Similarity) -> Surface {
        Surface {
            points: (0..self.len())
                .map(|i| single(&t.apply(&self.point(i))))
                .collect(),
            normals: (0..self.len())
                .map(|i| single(&(t.rotation * self.normal(i))))
                .collect(),
        }
    }

    pub(crate) fn append(&mut self, other: Surface) {
        self.points.extend(other.points);
        self.normals.extend(other.normals);
    }

    fn len(&self) -> usize {
        self.points.len()
    }

    fn point(&self, i: usize) -> Vector3<f64> {
        double(&self.points[i])
    }

    fn normal(&self, i: usize) -> Vector3<f64> {
        double(&self.normals[i])
    }
}

fn single(v: &Vector3<f64>) -> [f32; 3] {
    [v.x as f32, v.y as f32, v.z as f32]
}

fn double(v: &[f32; 3]) -> Vector3<f64> {
    Vector3::new(v[0] as f64, v[1] as f64, v[2] as f64)
}

/// Voxel centroids of `points` that lie on stable surfaces, with normals.
fn stable(points: &[Vector3<f64>], voxel: f64, p: &RegisterParams) -> Surface {
    let sample = voxel::centroids(points, voxel);
    let Some(index) = Index::new(&sample) else {
        return Surface::default();
    };
    let kept: Vec<([f32; 3], [f32; 3])> = sample
        .par_iter()
        .filter_map(|q| {
            let nb = index.knn(q, 12);
            let s = Shape::of(nb.iter().map(|(i, _)| &sample[*i as usize]))?;
            let variation = s.values[0] / s.values.iter().sum::<f64>().max(1e-18);
            let nz = s.normal().z.abs();
            let ok = variation < p.icp_max_variation && !(0.25..=0.9).contains(&nz);
            ok.then(|| (*q, single(&s.normal())))
        })
        .collect();
    let (points, normals) = kept.into_iter().unzip();
    Surface { points, normals }
}

/// Refines `init` (source → target frame) on the scans' stable surfaces ([`Surface::of`]).
/// Levels shrink voxel and correspondence distance together so a coarse level can absorb
/// decimetres and the last one resolves millimetres; each level thins the source (normals
/// there are local, the level only sets how far a correspondence may be).
pub(crate) fn refine(
    all_src: &Surface,
    tgt: &Surface,
    init: Similarity,
    p: &RegisterParams,
) -> (Similarity, IcpReport) {
    let mut t = init;
    let mut report = IcpReport::default();
    let Some(index) = Index::new(&tgt.points) else {
        return (t, report);
    };
    for (voxel, max_d) in p.icp_levels() {
        let src = thin(all_src, voxel);
        let mut last = f64::INFINITY;
        for _ in 0..p.icp_max_iterations {
            report.iterations += 1;
            let Some((step, rmse, pairs)) =
                iterate(all_src, &src, tgt, &index, &t, max_d, p.icp_trim)
            else {
                break;
            };
            t = step.compose(&t);
            report.rmse_m = rmse;
            report.pairs = pairs;
            report.converged = (last - rmse).abs() < p.icp_tolerance_m;
            if report.converged {
                break;
            }
            last = rmse;
        }
    }
    report.stem_overlap = stem_overlap(all_src, tgt, &index, &t, p);
    let delta = t.compose(&inverse(&init));
    report.correction_deg = delta.angle_deg();
    report.correction_m = delta.translation.norm();
    (t, report)
}

/// `IcpReport::stem_overlap` of `src` under `t`.
fn stem_overlap(
    src: &Surface,
    tgt: &Surface,
    index: &Index,
    t: &Similarity,
    p: &RegisterParams,
) -> f64 {
    let (overlap, reach) = (p.icp_overlap_m, p.icp_reach_m);
    let (near, all) = (0..src.len())
        .into_par_iter()
        .filter(|&i| src.normals[i][2].abs() < 0.25)
        .filter_map(|i| {
            let q = t.apply(&src.point(i));
            let (j, d2) = index.nearest(&single(&q));
            let agree = (t.rotation * src.normal(i))
                .dot(&tgt.normal(j as usize))
                .abs()
                > 0.8;
            ((d2 as f64) <= reach * reach).then_some((
                usize::from((d2 as f64) <= overlap * overlap && agree),
                1usize,
            ))
        })
        .reduce(|| (0, 0), |a, b| (a.0 + b.0, a.1 + b.1));
    if all < p.icp_min_common {
        0.0
    } else {
        near as f64 / all as f64
    }
}

/// One surface sample per `cell` voxel (the first in voxel-key order), as indices.
fn thin(s: &Surface, cell: f64) -> Vec<u32> {
    let mut keyed: Vec<(u64, u32)> = s
        .points
        .iter()
        .enumerate()
        .map(|(i, q)| (VoxelKey::of(double(q).into(), cell).0, i as u32))
        .collect();
    keyed.sort_unstable();
    keyed.dedup_by_key(|k| k.0);
    keyed.into_iter().map(|k| k.1).collect()
}

pub fn inverse(t: &Similarity) -> Similarity {
    let r = t.rotation.transpose();
    Similarity {
        rotation: r,
        translation: -(r * t.translation) / t.scale,
        scale: 1.0 / t.scale,
    }
}

/// One linearised point-to-plane step: correspondences of the `keep` samples of `src` to the
/// nearest stable target point within `max_d` and with agreeing normals, the `trim` fraction
/// with the smallest residuals kept, 6×6 normal equations solved about the correspondences'
/// centroid. Correspondences are held as indices and residual (12 bytes, not 56).
fn iterate(
    src: &Surface,
    keep: &[u32],
    tgt: &Surface,
    index: &Index,
    t: &Similarity,
    max_d: f64,
    trim: f64,
) -> Option<(Similarity, f64, usize)> {
    let mut found: Vec<(u32, u32, f32)> = keep
        .par_iter()
        .filter_map(|&i| {
            let q = t.apply(&src.point(i as usize));
            let (j, d2) = index.nearest(&single(&q));
            let (tp, tn) = (tgt.point(j as usize), tgt.normal(j as usize));
            let agree = (t.rotation * src.normal(i as usize)).dot(&tn).abs() > 0.8;
            ((d2 as f64) <= max_d * max_d && agree).then(|| (i, j, tn.dot(&(q - tp)) as f32))
        })
        .collect();
    if found.len() < 50 {
        return None;
    }
    let kept = ((found.len() as f64 * trim).ceil() as usize).clamp(50, found.len());
    found.select_nth_unstable_by(kept - 1, |a, b| a.2.abs().total_cmp(&b.2.abs()));
    found.truncate(kept);
    // The kept pairs recomputed where needed rather than stored.
    let pair = |&(i, j, _): &(u32, u32, f32)| {
        let q = t.apply(&src.point(i as usize));
        let (tp, tn) = (tgt.point(j as usize), tgt.normal(j as usize));
        (q, tn, tn.dot(&(q - tp)))
    };
    let centre = found.iter().map(|f| pair(f).0).sum::<Vector3<f64>>() / kept as f64;
    let mut a = Matrix6::zeros();
    let mut b = Vector6::zeros();
    let mut sq = 0.0;
    for (q, n, r) in found.iter().map(pair) {
        let c = (q - centre).cross(&n);
        let j = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z);
        a += j * j.transpose();
        b -= j * r;
        sq += r * r;
    }
    let x = a.lu().solve(&b)?;
    let rmse = (sq / kept as f64).sqrt();
    let w = Vector3::new(x[0], x[1], x[2]);
    let rot = match Unit::try_new(w, 1e-15) {
        Some(axis) => *Rotation3::from_axis_angle(&axis, w.norm()).matrix(),
        None => nalgebra::Matrix3::identity(),
    };
    // Rotation about the centroid, then the translation.
    let tr = Vector3::new(x[3], x[4], x[5]) + centre - rot * centre;
    Some((
        Similarity {
            rotation: rot,
            translation: tr,
            scale: 1.0,
        },
        rmse,
        kept,
    ))
}
