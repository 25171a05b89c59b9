//! Marker-free coarse registration from the surfaces themselves, for scans whose stem maps are
//! too poor to tie them (a few big stems seen from one side, a clearing, a plantation row):
//! FPFH descriptors (Rusu et al. 2009, "Fast Point Feature Histograms") on a voxel-thinned
//! cloud, matched mutually in descriptor space, then RANSAC over pairs of correspondences for
//! the levelled motion (a turn about the vertical and a shift), scored on all correspondences.
//! The motions found are only hypotheses: ICP on stable surfaces must confirm one.

use nalgebra::{DMatrix, Vector3};
use rand::rngs::SmallRng;
use rand::{RngExt, SeedableRng};
use rayon::prelude::*;

use super::matching::fit_level;
use super::rigid::Similarity;
use crate::geometry::voxel::{self, VoxelKey};
use crate::geometry::{Index, Shape};
use crate::params::RegisterParams;

/// Bins per angle of the pair features; three angles make the 33-bin FPFH. Structural: the
/// descriptor's definition (Rusu et al. 2009), and `DIM` sizes the descriptor arrays.
const BINS: usize = 11;
const DIM: usize = 3 * BINS;
/// RANSAC draws are split into this many chunks, each with its own seeded generator: the
/// same scans give the same hypotheses on any number of threads. Structural, like the seed:
/// it fixes the reproducible random stream, not how the method works (the draws' number is
/// `feature_iterations`).
const CHUNKS: usize = 64;

/// A scan's descriptive points: positions (registration frame) and their FPFH.
#[derive(Clone, Debug, Default)]
pub(crate) struct Keypoints {
    pub points: Vec<Vector3<f64>>,
    pub descriptors: Vec<[f32; DIM]>,
}

/// The keypoints of one scan: one per `feature_keypoint_m` voxel of the `feature_voxel_m`
/// sample, with its FPFH over `feature_radius_m`, the most distinctive `feature_keypoints`
/// kept (those farthest from the scan's mean descriptor: flat ground and open sky look alike
/// everywhere and would only crowd out the matches that tell). Normals are turned towards
/// `view`, the scanner.
pub(crate) fn keypoints(
    points: &[Vector3<f64>],
    view: &Vector3<f64>,
    p: &RegisterParams,
) -> Keypoints {
    let sample = voxel::centroids(points, p.feature_voxel_m);
    let Some(index) = Index::new(&sample) else {
        return Keypoints::default();
    };
    let normals: Vec<Option<Vector3<f64>>> = sample
        .par_iter()
        .map(|q| normal(&sample, &index, q, view, p.feature_normal_k))
        .collect();
    let r = p.feature_radius_m as f32;
    let near = |q: &[f32; 3]| -> Vec<(u32, f32)> {
        let mut nb = index.knn(q, p.feature_histogram_k + 1);
        nb.retain(|(_, d2)| *d2 <= r * r && *d2 > 0.0);
        nb
    };
    let spfh: Vec<Option<[f32; DIM]>> = (0..sample.len())
        .into_par_iter()
        .map(|i| simple_histogram(&sample, &normals, i, &near(&sample[i])))
        .collect();
    let seeds = one_per_voxel(&sample, p.feature_keypoint_m);
    let mut found: Vec<(Vector3<f64>, [f32; DIM])> = seeds
        .par_iter()
        .filter_map(|&i| {
            let nb = near(&sample[i as usize]);
            let own = spfh[i as usize]?;
            (nb.len() >= p.feature_min_neighbours).then_some(())?;
            let q = sample[i as usize];
            let at = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            Some((at, fast_histogram(&own, &nb, &spfh)))
        })
        .collect();
    keep_distinctive(&mut found, p.feature_keypoints);
    let (points, descriptors) = found.into_iter().unzip();
    Keypoints {
        points,
        descriptors,
    }
}

/// The unit normal at `q` from its `k` nearest samples, turned towards `view`.
fn normal(
    sample: &[[f32; 3]],
    index: &Index,
    q: &[f32; 3],
    view: &Vector3<f64>,
    k: usize,
) -> Option<Vector3<f64>> {
    let nb = index.knn(q, k);
    let s = Shape::of(nb.iter().map(|(i, _)| &sample[*i as usize]))?;
    let n = s.normal();
    let to_view = view - Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
    Some(if n.dot(&to_view) < 0.0 { -n } else { n })
}

/// The bins of the three Darboux-frame angles between two oriented points: the frame is
/// built on the normal that makes the smaller angle with the line joining them, so the
/// result does not depend on which point comes first.
fn pair_bins(
    ps: &Vector3<f64>,
    ns: &Vector3<f64>,
    pt: &Vector3<f64>,
    nt: &Vector3<f64>,
) -> Option<[usize; 3]> {
    let d = pt - ps;
    let len = d.norm();
    if len < 1e-9 {
        return None;
    }
    let d = d / len;
    let (u, n2, d, phi) = if ns.dot(&d).abs() >= nt.dot(&d).abs() {
        (ns, nt, d, ns.dot(&d))
    } else {
        (nt, ns, -d, -nt.dot(&d))
    };
    let v = d.cross(u);
    let vn = v.norm();
    if vn < 1e-9 {
        return None;
    }
    let v = v / vn;
    let w = u.cross(&v);
    let theta = w.dot(n2).atan2(u.dot(n2));
    let alpha = v.dot(n2);
    let bin = |x: f64, lo: f64, hi: f64| {
        (((x - lo) / (hi - lo) * BINS as f64).floor().max(0.0) as usize).min(BINS - 1)
    };
    Some([
        bin(theta, -std::f64::consts::PI, std::f64::consts::PI),
        bin(alpha, -1.0, 1.0),
        bin(phi, -1.0, 1.0),
    ])
}

/// SPFH of sample `i`: the pair features to its neighbours `nb`, each angle's histogram
/// summing to 100.
fn simple_histogram(
    sample: &[[f32; 3]],
    normals: &[Option<Vector3<f64>>],
    i: usize,
    nb: &[(u32, f32)],
) -> Option<[f32; DIM]> {
    let at = |k: usize| {
        let q = sample[k];
        Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)
    };
    let ns = normals[i]?;
    let ps = at(i);
    let mut h = [0f32; DIM];
    let mut n = 0usize;
    for (k, _) in nb {
        let Some(nt) = normals[*k as usize] else {
            continue;
        };
        let Some(b) = pair_bins(&ps, &ns, &at(*k as usize), &nt) else {
            continue;
        };
        for (a, bin) in b.iter().enumerate() {
            h[a * BINS + bin] += 1.0;
        }
        n += 1;
    }
    if n == 0 {
        return None;
    }
    h.iter_mut().for_each(|v| *v *= 100.0 / n as f32);
    Some(h)
}

/// FPFH: the point's own SPFH plus its neighbours' weighted by inverse distance, the
/// neighbours' part scaled so each angle's histogram sums to 100 again.
fn fast_histogram(own: &[f32; DIM], nb: &[(u32, f32)], spfh: &[Option<[f32; DIM]>]) -> [f32; DIM] {
    let mut sum = [0f32; DIM];
    for (k, d2) in nb {
        if let Some(h) = &spfh[*k as usize] {
            let w = 1.0 / d2.sqrt();
            sum.iter_mut().zip(h).for_each(|(s, v)| *s += w * v);
        }
    }
    for a in 0..3 {
        let part = &mut sum[a * BINS..(a + 1) * BINS];
        let total: f32 = part.iter().sum();
        if total > 0.0 {
            part.iter_mut().for_each(|v| *v *= 100.0 / total);
        }
    }
    let mut out = *own;
    out.iter_mut().zip(sum).for_each(|(o, s)| *o += s);
    out
}

/// The first sample (in voxel-key order) of each `cell` voxel.
fn one_per_voxel(sample: &[[f32; 3]], cell: f64) -> Vec<u32> {
    let mut keyed: Vec<(u64, u32)> = sample
        .iter()
        .enumerate()
        .map(|(i, q)| (VoxelKey::of_f32(q, cell).0, i as u32))
        .collect();
    keyed.sort_unstable();
    keyed.dedup_by_key(|k| k.0);
    keyed.into_iter().map(|k| k.1).collect()
}

/// Keeps the half of the keypoints farthest (L1) from their mean descriptor, at most `most`.
fn keep_distinctive(found: &mut Vec<(Vector3<f64>, [f32; DIM])>, most: usize) {
    if found.is_empty() {
        return;
    }
    let mut mean = [0f32; DIM];
    for (_, h) in found.iter() {
        mean.iter_mut().zip(h).for_each(|(m, v)| *m += v);
    }
    mean.iter_mut().for_each(|m| *m /= found.len() as f32);
    let far = |h: &[f32; DIM]| -> f32 { h.iter().zip(&mean).map(|(a, b)| (a - b).abs()).sum() };
    found.sort_by(|a, b| far(&b.1).total_cmp(&far(&a.1)));
    found.truncate((found.len() / 2).max(1).min(most));
}

/// A correspondence: a point of the tied side and the untied scan's point it matches.
pub(crate) type Pair = (Vector3<f64>, Vector3<f64>);

/// A motion that a RANSAC draw proposed, with the correspondences it explains.
#[derive(Clone, Debug)]
pub(crate) struct Hypothesis {
    pub transform: Similarity,
    pub inliers: usize,
}

/// Correspondences `(a point, b point)`: keypoints whose descriptors are each other's nearest
/// neighbours. Exhaustive: in 33 dimensions a k-d tree visits nearly every leaf, while the
/// distances of a block of `b` to all of `a` are one matrix product (`|x|² + |y|² − 2 x·y`).
pub(crate) fn correspond(a: &Keypoints, b: &Keypoints) -> Vec<Pair> {
    mutual_nearest(&a.descriptors, &b.descriptors)
        .into_iter()
        .map(|(i, j)| (a.points[i], b.points[j]))
        .collect()
}

/// A squared descriptor distance and the index it was found at.
type Nearest = (f32, usize);

/// Rows of `b` per block of the distance matrix. Structural: a memory size (a block's
/// distances to all of `a`); the search is exhaustive, the result the same for any block.
const BLOCK: usize = 512;

/// Pairs `(i, j)` where `a[i]` is `b[j]`'s nearest descriptor and `b[j]` is `a[i]`'s.
fn mutual_nearest(a: &[[f32; DIM]], b: &[[f32; DIM]]) -> Vec<(usize, usize)> {
    if a.is_empty() || b.is_empty() {
        return Vec::new();
    }
    let am = DMatrix::<f32>::from_fn(a.len(), DIM, |i, k| a[i][k]);
    let norm = |h: &[f32; DIM]| h.iter().map(|v| v * v).sum::<f32>();
    let an: Vec<f32> = a.iter().map(norm).collect();
    // Per block: each row's nearest column, and each column's nearest row.
    let blocks: Vec<(Vec<usize>, Vec<Nearest>)> = b
        .par_chunks(BLOCK)
        .enumerate()
        .map(|(c, rows)| {
            let bm = DMatrix::<f32>::from_fn(DIM, rows.len(), |k, j| rows[j][k]);
            // Column j holds row j's products with every `a`, contiguous.
            let dots = &am * bm;
            let dots = dots.as_slice();
            let mut row_best = Vec::with_capacity(rows.len());
            let mut col_best = vec![(f32::INFINITY, 0usize); a.len()];
            for (j, h) in rows.iter().enumerate() {
                let bn = norm(h);
                let mut best = (f32::INFINITY, 0usize);
                let column = &dots[j * a.len()..(j + 1) * a.len()];
                for (i, (col, dot)) in col_best.iter_mut().zip(column).enumerate() {
                    let d = bn + an[i] - 2.0 * dot;
                    if d < best.0 {
                        best = (d, i);
                    }
                    if d < col.0 {
                        *col = (d, c * BLOCK + j);
                    }
                }
                row_best.push(best.1);
            }
            (row_best, col_best)
        })
        .collect();
    let mut col_best = vec![(f32::INFINITY, 0usize); a.len()];
    let mut row_best = Vec::with_capacity(b.len());
    for (rows, cols) in blocks {
        row_best.extend(rows);
        for (best, c) in col_best.iter_mut().zip(cols) {
            if c.0 < best.0 {
                *best = c;
            }
        }
    }
    row_best
        .into_iter()
        .enumerate()
        .filter(|&(j, i)| col_best[i].1 == j)
        .map(|(j, i)| (i, j))
        .collect()
}

/// The best distinct levelled motions that put the scan's side of `pairs` on the map's
/// (best first, at most `keep`), each explaining at least `least` correspondences within
/// `tol`, and admitted by `accept` (a station's field prior).
pub(crate) fn hypotheses(
    pairs: &[Pair],
    p: &RegisterParams,
    keep: usize,
    accept: &(dyn Fn(&Similarity) -> bool + Sync),
) -> Vec<Hypothesis> {
    let tol = p.feature_inlier_m;
    if pairs.len() < 2 {
        return Vec::new();
    }
    let per_chunk = p.feature_iterations.div_ceil(CHUNKS);
    let found: Vec<Hypothesis> = (0..CHUNKS)
        .into_par_iter()
        .flat_map_iter(|c| {
            let mut rng =
                SmallRng::seed_from_u64(0x5eed_f00d ^ (c as u64).wrapping_mul(0x9e37_79b9));
            let mut best: Vec<Hypothesis> = Vec::new();
            for _ in 0..per_chunk {
                let (i, j) = (
                    rng.random_range(0..pairs.len()),
                    rng.random_range(0..pairs.len()),
                );
                let Some(t) = draw(pairs, i, j, tol, p.feature_min_span_m) else {
                    continue;
                };
                let inliers = count(pairs, &t, tol);
                if inliers >= p.feature_min_inliers && accept(&t) {
                    offer(
                        &mut best,
                        Hypothesis {
                            transform: t,
                            inliers,
                        },
                        tol,
                        keep,
                    );
                }
            }
            best
        })
        .collect();
    let mut out = Vec::new();
    for h in found {
        offer(&mut out, h, tol, keep);
    }
    out.into_iter()
        .map(|h| refit(pairs, h, tol))
        .filter(|h| h.inliers >= p.feature_min_inliers)
        .collect()
}

/// The levelled motion of correspondences `i` and `j`, when they are a rigid pair: the same
/// plan distance and height difference on both sides, at least `span` (m) apart in plan to
/// fix the turn.
fn draw(pairs: &[Pair], i: usize, j: usize, tol: f64, span: f64) -> Option<Similarity> {
    let (a, b) = (pairs[i].0 - pairs[j].0, pairs[i].1 - pairs[j].1);
    let (la, lb) = (a.xy().norm(), b.xy().norm());
    if la < span || (la - lb).abs() > tol || (a.z - b.z).abs() > tol {
        return None;
    }
    fit_level(&[pairs[i].1, pairs[j].1], &[pairs[i].0, pairs[j].0])
}

fn count(pairs: &[Pair], t: &Similarity, tol: f64) -> usize {
    let tol2 = tol * tol;
    pairs
        .iter()
        .filter(|(a, b)| (t.apply(b) - a).norm_squared() <= tol2)
        .count()
}

/// Keeps `h` among the `keep` best distinct motions: two are the same when they put a point
/// 20 m out within `2·tol` of each other.
fn offer(best: &mut Vec<Hypothesis>, h: Hypothesis, tol: f64, keep: usize) {
    let probe = [
        Vector3::new(20.0, 0.0, 0.0),
        Vector3::new(0.0, 20.0, 0.0),
        Vector3::zeros(),
    ];
    let same = |x: &Similarity, y: &Similarity| {
        probe
            .iter()
            .all(|q| (x.apply(q) - y.apply(q)).norm() <= 2.0 * tol)
    };
    if let Some(k) = best.iter().position(|b| same(&b.transform, &h.transform)) {
        if h.inliers > best[k].inliers {
            best[k] = h;
        }
    } else {
        best.push(h);
    }
    best.sort_by_key(|h| std::cmp::Reverse(h.inliers));
    best.truncate(keep);
}

/// Refits a hypothesis on the correspondences it explains, twice.
fn refit(pairs: &[Pair], mut h: Hypothesis, tol: f64) -> Hypothesis {
    for _ in 0..2 {
        let (to, from): (Vec<_>, Vec<_>) = pairs
            .iter()
            .filter(|(a, b)| (h.transform.apply(b) - a).norm() <= tol)
            .cloned()
            .unzip();
        let Some(t) = fit_level(&from, &to) else {
            break;
        };
        let inliers = count(pairs, &t, tol);
        if inliers < h.inliers {
            break;
        }
        h = Hypothesis {
            transform: t,
            inliers,
        };
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    #[test]
    fn pair_features_do_not_depend_on_the_order_of_the_points() {
        let (p, q) = (Vector3::new(0.0, 0.0, 0.0), Vector3::new(0.3, 0.1, 0.05));
        let np = Vector3::new(0.1, 0.2, 1.0).normalize();
        let nq = Vector3::new(0.7, -0.2, 0.3).normalize();
        assert_eq!(pair_bins(&p, &np, &q, &nq), pair_bins(&q, &nq, &p, &np));
    }

    /// A scene of boxes, steps and a cylinder on a plane, seen in two frames a levelled
    /// motion apart: the keypoints of both correspond, and RANSAC finds the motion.
    #[test]
    fn a_turned_scene_is_found_from_its_descriptors() {
        let mut pts = Vec::new();
        let mut k = 0u64;
        let mut jitter = || {
            k = k
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((k >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.004
        };
        for ix in 0..300 {
            for iy in 0..300 {
                let (x, y) = (ix as f64 * 0.05 - 7.5, iy as f64 * 0.05 - 7.5);
                let z = if x > 2.0 && y > 1.0 && x < 3.5 && y < 4.0 {
                    0.6
                } else {
                    0.0
                } + if x < -3.0 {
                    0.3 * ((x + 3.0) * 2.0).sin() * (y * 0.7).cos()
                } else {
                    0.0
                };
                // The scanner stands 1.5 m over the ground, at the frame's origin.
                pts.push(Vector3::new(x, y, z - 1.5 + jitter()));
            }
        }
        for (cx, cy, r) in [(-1.0, 2.0, 0.25), (4.0, -3.0, 0.4), (-5.0, -5.0, 0.15)] {
            for h in 0..60 {
                for a in 0..60 {
                    let t = a as f64 * std::f64::consts::TAU / 60.0;
                    pts.push(Vector3::new(
                        cx + r * t.cos(),
                        cy + r * t.sin(),
                        h as f64 * 0.05 - 1.5,
                    ));
                }
            }
        }
        let truth = Similarity {
            rotation: *Rotation3::from_euler_angles(0.0, 0.0, 2.1).matrix(),
            translation: Vector3::new(3.0, -1.5, 0.2),
            scale: 1.0,
        };
        let inv = super::super::icp::inverse(&truth);
        let moved: Vec<Vector3<f64>> = pts.iter().map(|q| inv.apply(q)).collect();
        let p = RegisterParams::default();
        let (a, b) = (
            keypoints(&pts, &Vector3::zeros(), &p),
            keypoints(&moved, &inv.apply(&Vector3::zeros()), &p),
        );
        let pairs = correspond(&a, &b);
        let h = hypotheses(&pairs, &p, 2, &|_| true);
        let best = h.first().expect("a hypothesis");
        let q = Vector3::new(10.0, 10.0, 0.0);
        let miss = (best.transform.apply(&q) - truth.apply(&q)).norm();
        assert!(
            miss < 0.2,
            "{miss} m off, {} inliers of {}",
            best.inliers,
            pairs.len()
        );
    }
}
