//! Spherical targets of known radius: Hough-style centre votes along surface normals, then a
//! robust geometric sphere fit on the raw points around each vote peak, with shape tests that
//! reject stems, poles and flat surfaces.
use std::collections::HashMap;

use nalgebra::{Vector3, Vector4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::hash::FastHash;
use crate::geometry::lsq::{self, Normal};
use crate::geometry::voxel::{self, VoxelKey};
use crate::geometry::{Index, Shape};
use crate::params::RegisterParams;

/// A fitted sphere target, in the frame of the points it came from.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Sphere {
    pub centre: [f64; 3],
    /// Free-radius fit (m); compare with the nominal radius.
    pub radius_m: f64,
    /// RMS of |p − c| − R over inliers at the nominal radius (m).
    pub rmse_m: f64,
    pub points: usize,
    /// Distance from the scanner (m): its frame's origin for a scan in its own frame, else
    /// where the scan's densest ground column puts it (decimetres).
    pub range_m: Option<f64>,
}

/// The scanner a scan was taken from, as far as the inlier count of a target depends on it.
#[derive(Clone, Debug)]
pub(crate) struct Scanner {
    /// Its position, in the points' frame.
    pub at: Vector3<f64>,
    /// Points it recorded per steradian, per `target_range_band_m` of range
    /// (`angular_density`).
    pub per_sr: Vec<f64>,
}

impl Scanner {
    /// Inliers a target at `c` needs: the share `p.target_expected_share` of the hits a sphere
    /// of radius r at range ρ receives (π r² / ρ² sr of the scanner's directions), between
    /// `p.target_least_points` and `p.target_min_points`.
    fn needs(&self, c: &Vector3<f64>, p: &RegisterParams) -> usize {
        let r = p.target_radius_m;
        let range = (c - self.at).norm().max(r);
        let band =
            ((range / p.target_range_band_m) as usize).min(self.per_sr.len().saturating_sub(1));
        let per_sr = self.per_sr.get(band).copied().unwrap_or(0.0);
        let expected = per_sr * std::f64::consts::PI * r * r / (range * range);
        ((p.target_expected_share * expected).ceil() as usize).clamp(
            p.target_least_points,
            p.target_min_points.max(p.target_least_points),
        )
    }
}

/// Points per steradian a scanner at `at` recorded, per range band of `band_m`: the upper quartile of the
/// counts in the band's non-empty 0.5° cells of the sphere of directions (cells partly covered,
/// at silhouettes, fall below it; a full cell holds one point per beam, or fewer where the
/// cloud was thinned in space). A band with fewer than 50 cells takes the nearer band's value.
pub(crate) fn angular_density(
    points: &[Vector3<f64>],
    at: &Vector3<f64>,
    band_m: f64,
) -> Option<Vec<f64>> {
    let a = 0.5f64.to_radians();
    let mut cells: HashMap<(u32, i64, i64), u32, FastHash> = HashMap::with_hasher(FastHash);
    for q in points {
        let d = q - at;
        let range = d.norm();
        if !(1.0..1000.0).contains(&range) {
            continue;
        }
        let el = (d.z / range).asin();
        let az = d.y.atan2(d.x);
        // Equal-area cells: azimuth cells widen with 1 / cos(elevation).
        let key = (
            (range / band_m) as u32,
            (az * el.cos().max(0.05) / a).floor() as i64,
            (el / a).floor() as i64,
        );
        *cells.entry(key).or_insert(0) += 1;
    }
    let bands = cells.keys().map(|k| k.0 as usize + 1).max()?;
    let mut counts: Vec<Vec<u32>> = vec![Vec::new(); bands];
    for ((b, _, _), n) in cells {
        counts[b as usize].push(n);
    }
    let mut per_sr: Vec<f64> = Vec::with_capacity(bands);
    for mut c in counts {
        let value = if c.len() >= 50 {
            let k = c.len() * 3 / 4;
            *c.select_nth_unstable(k).1 as f64 / (a * a)
        } else {
            per_sr.last().copied().unwrap_or(0.0)
        };
        per_sr.push(value);
    }
    per_sr.iter().any(|v| *v > 0.0).then_some(per_sr)
}

/// Finds sphere targets of radius `p.target_radius_m` among `points`; with the scanner known
/// a far target needs fewer inliers (`Scanner::needs`), else `p.target_min_points`.
pub(crate) fn detect(
    points: &[Vector3<f64>],
    scanner: Option<&Scanner>,
    p: &RegisterParams,
) -> Vec<Sphere> {
    let r = p.target_radius_m;
    let voxel = (r / 6.0).max(0.004);
    let sample = voxel::centroids(points, voxel);
    let Some(index) = Index::new(&sample) else {
        return Vec::new();
    };
    let normals: Vec<Option<Vector3<f64>>> = sample
        .par_iter()
        .map(|q| {
            let nb = index.knn(q, 12);
            let s = Shape::of(nb.iter().map(|(i, _)| &sample[*i as usize]))?;
            // Flat patches (ground, walls) vote everywhere; only curved ones can be a sphere.
            let curvature = s.values[0] / (s.values.iter().sum::<f64>()).max(1e-18);
            (curvature > 0.002).then(|| s.normal())
        })
        .collect();
    let mut peaks = vote_peaks(&sample, &normals, r, p.target_min_votes, p.target_max_peaks);
    let voted = peaks.len();
    if let Some(s) = scanner {
        peaks.extend(range_seeds(&sample, &index, &s.at, p));
    }
    let near = gather(points, &peaks, 1.6 * r);
    // Only a sparse or seeded candidate is held to the floor, and only a known scanner lowers
    // the inlier bar below `target_min_points` or seeds: without one the floor is never asked.
    let floor = scanner.map(|_| Floor::of(points));
    let mut found: Vec<Sphere> = (0..peaks.len())
        .into_par_iter()
        .filter_map(|k| {
            let c = &peaks[k];
            let least = scanner.map_or(p.target_min_points, |s| s.needs(c, p));
            let mut t = verify(&near[k], c, least, p)?;
            // A target its normals voted for with the full `target_min_points` stands on its
            // fit anywhere; a sparse or seeded one, which a round clump of foliage can mimic,
            // must stand near the ground as targets do.
            let full = k < voted && t.points >= p.target_min_points;
            let height = |f: &Floor| f.height(&Vector3::from(t.centre));
            if !full
                && floor
                    .as_ref()
                    .is_some_and(|f| height(f) > p.target_max_height_m)
            {
                return None;
            }
            t.range_m = scanner.map(|s| (Vector3::from(t.centre) - s.at).norm());
            Some(t)
        })
        .collect();
    found.sort_by(|a, b| {
        b.points
            .cmp(&a.points)
            .then(a.centre[0].total_cmp(&b.centre[0]))
    });
    let mut kept: Vec<Sphere> = Vec::new();
    for s in found {
        if kept.iter().all(|k| dist(&k.centre, &s.centre) > r) {
            kept.push(s);
        }
    }
    kept.sort_by(|a, b| {
        a.centre[0]
            .total_cmp(&b.centre[0])
            .then(a.centre[1].total_cmp(&b.centre[1]))
    });
    kept
}

/// The floor per 1 m plan cell: the lowest height with 5 points within 0.2 m above it, so
/// that sparse below-ground returns (multipath) do not count as the ground.
struct Floor(HashMap<(i64, i64), f64, FastHash>);

impl Floor {
    fn of(points: &[Vector3<f64>]) -> Floor {
        let mut cells: HashMap<(i64, i64), Vec<f32>, FastHash> = HashMap::with_hasher(FastHash);
        for q in points {
            cells
                .entry((q.x.floor() as i64, q.y.floor() as i64))
                .or_default()
                .push(q.z as f32);
        }
        let floors = cells
            .into_iter()
            .filter_map(|(k, mut z)| {
                z.sort_unstable_by(f32::total_cmp);
                let low = z.windows(5).find(|w| w[4] - w[0] <= 0.2)?[0];
                Some((k, low as f64))
            })
            .collect();
        Floor(floors)
    }

    /// Height of `c` over the lowest floor of the 3 × 3 cells around it.
    fn height(&self, c: &Vector3<f64>) -> f64 {
        let (x, y) = (c.x.floor() as i64, c.y.floor() as i64);
        let low = (-1..=1)
            .flat_map(|dx| (-1..=1).map(move |dy| (x + dx, y + dy)))
            .filter_map(|k| self.0.get(&k))
            .fold(f64::INFINITY, |a, b| a.min(*b));
        c.z - low
    }
}

fn key(v: &Vector3<f64>, cell: f64) -> u64 {
    VoxelKey::of([v.x, v.y, v.z], cell).0
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Centre candidates of targets too sparse for normals (a quick scan's far sphere has a dozen
/// points, and 12 neighbours reach beyond it): each point nearest the scanner among its
/// neighbours within r, pushed r further along its ray — the centre, for a sphere's front
/// point — if the sample around it looks like an isolated cap: enough points near the shell
/// and few beyond it.
fn range_seeds(
    sample: &[[f32; 3]],
    index: &Index,
    at: &Vector3<f64>,
    p: &RegisterParams,
) -> Vec<Vector3<f64>> {
    let r = p.target_radius_m;
    let v = |q: &[f32; 3]| Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
    let range = |q: &[f32; 3]| (v(q) - at).norm();
    sample
        .par_iter()
        .filter_map(|q| {
            let rho = range(q);
            let front = index
                .within(q, r as f32)
                .iter()
                .all(|&i| range(&sample[i as usize]) >= rho);
            if !front {
                return None;
            }
            let c = v(q) + r * (v(q) - at) / rho.max(1e-9);
            let c32 = [c.x as f32, c.y as f32, c.z as f32];
            let (mut shell, mut beyond) = (0usize, 0usize);
            for i in index.within(&c32, (1.6 * r) as f32) {
                let d = (v(&sample[i as usize]) - c).norm();
                if (d - r).abs() <= r / 3.0 {
                    shell += 1;
                } else if d > r {
                    beyond += 1;
                }
            }
            (shell >= p.target_least_points && 2 * beyond <= shell).then_some(c)
        })
        .collect()
}

/// Vote cells (edge r/3) holding ≥ `min_votes` centre votes and more than any neighbour; each
/// peak is the mean of the votes in its 3×3×3 block; the `most` with the most votes kept.
fn vote_peaks(
    sample: &[[f32; 3]],
    normals: &[Option<Vector3<f64>>],
    r: f64,
    min_votes: usize,
    most: usize,
) -> Vec<Vector3<f64>> {
    let cell = r / 3.0;
    let mut votes: HashMap<u64, (Vector3<f64>, usize), FastHash> = HashMap::with_hasher(FastHash);
    for (q, n) in sample.iter().zip(normals) {
        let Some(n) = n else { continue };
        let q = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
        // The normal's sign is unknown without the scanner position: vote both ways.
        for c in [q + r * n, q - r * n] {
            let e = votes.entry(key(&c, cell)).or_insert((Vector3::zeros(), 0));
            e.0 += c;
            e.1 += 1;
        }
    }
    let neighbours = |k: u64| {
        let (x, y, z) = (
            (k >> 42) as i64,
            ((k >> 21) & 0x1f_ffff) as i64,
            (k & 0x1f_ffff) as i64,
        );
        (-1..=1).flat_map(move |dx| {
            (-1..=1).flat_map(move |dy| {
                (-1..=1).map(move |dz| {
                    (((x + dx) as u64) << 42) | (((y + dy) as u64) << 21) | (z + dz) as u64
                })
            })
        })
    };
    let mut peaks: Vec<(usize, u64, Vector3<f64>)> = Vec::new();
    for (&k, &(_, n)) in &votes {
        // Half the votes of a hemisphere land in one cell; the rest spread over its neighbours.
        if n * 3 < min_votes {
            continue;
        }
        let mut sum = Vector3::zeros();
        let mut total = 0;
        let mut top = true;
        for nk in neighbours(k) {
            if let Some(&(s, m)) = votes.get(&nk) {
                sum += s;
                total += m;
                top &= nk == k || m < n || (m == n && nk > k);
            }
        }
        if top && total >= min_votes {
            peaks.push((total, k, sum / total as f64));
        }
    }
    peaks.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
    peaks.into_iter().take(most).map(|p| p.2).collect()
}

/// The raw points within `radius` of each centre, in one pass: every centre is entered in the
/// grid cells (edge 2·radius) its ball touches, so a point needs a single lookup.
fn gather(
    points: &[Vector3<f64>],
    centres: &[Vector3<f64>],
    radius: f64,
) -> Vec<Vec<Vector3<f64>>> {
    let cell = 2.0 * radius;
    let mut grid: HashMap<u64, Vec<usize>, FastHash> = HashMap::with_hasher(FastHash);
    for (i, c) in centres.iter().enumerate() {
        let mut keys: Vec<u64> = (0..8)
            .map(|corner| {
                let o = Vector3::new(
                    [-1.0, 1.0][corner & 1],
                    [-1.0, 1.0][(corner >> 1) & 1],
                    [-1.0, 1.0][corner >> 2],
                );
                key(&(c + radius * o), cell)
            })
            .collect();
        keys.sort_unstable();
        keys.dedup();
        for k in keys {
            grid.entry(k).or_default().push(i);
        }
    }
    let mut near = vec![Vec::new(); centres.len()];
    let r2 = radius * radius;
    for v in points {
        if let Some(list) = grid.get(&key(v, cell)) {
            for &i in list {
                if (v - centres[i]).norm_squared() <= r2 {
                    near[i].push(*v);
                }
            }
        }
    }
    near
}

/// Fits a sphere of the nominal radius near `start` and accepts it only if it looks like a
/// target: enough inliers, a free-fit radius near nominal, a cap of the sphere (not a patch),
/// and little surface just outside (a stem or wall would continue there).
fn verify(
    near: &[Vector3<f64>],
    start: &Vector3<f64>,
    least: usize,
    p: &RegisterParams,
) -> Option<Sphere> {
    let r = p.target_radius_m;
    let tol = p.target_inlier_m;
    let mut c = *start;
    // Shrinking inlier band: wide first so a rough start can move, then the working tolerance.
    for band in [4.0 * tol, 2.0 * tol, tol, tol] {
        let shell: Vec<Vector3<f64>> = near
            .iter()
            .filter(|q| ((*q - c).norm() - r).abs() <= band)
            .copied()
            .collect();
        if shell.len() < least {
            return None;
        }
        c = fit_fixed(&shell, c, r)?;
    }
    let inliers: Vec<Vector3<f64>> = near
        .iter()
        .filter(|q| ((*q - c).norm() - r).abs() <= tol)
        .copied()
        .collect();
    if inliers.len() < least {
        return None;
    }
    let outside = near
        .iter()
        .filter(|q| {
            let d = (*q - c).norm();
            d > r + 2.0 * tol && d < 1.6 * r
        })
        .count();
    let cap = inliers
        .iter()
        .map(|q| (q - c).normalize())
        .sum::<Vector3<f64>>()
        .norm()
        / inliers.len() as f64;
    if outside as f64 > 0.3 * inliers.len() as f64 || cap > 0.85 {
        return None;
    }
    let (cf, rf) = fit_free(&inliers, c, r)?;
    if (rf - r).abs() > p.target_radius_tol_m || (cf - c).norm() > p.target_radius_tol_m {
        return None;
    }
    let rmse = (inliers
        .iter()
        .map(|q| ((q - c).norm() - r).powi(2))
        .sum::<f64>()
        / inliers.len() as f64)
        .sqrt();
    // A sphere's residuals gather at zero (range noise); clutter that happens to fit — twigs,
    // leaves, needles — fills the inlier band evenly (RMS ≈ band / √3 = 0.58 band).
    if rmse > p.target_max_band_rms * tol {
        return None;
    }
    Some(Sphere {
        centre: [c.x, c.y, c.z],
        radius_m: rf,
        rmse_m: rmse,
        points: inliers.len(),
        range_m: None,
    })
}

/// Gauss–Newton on Σ(|p − c| − r)² with r fixed.
pub(crate) fn fit_fixed(pts: &[Vector3<f64>], c: Vector3<f64>, r: f64) -> Option<Vector3<f64>> {
    let normal = |c: &Vector3<f64>| {
        let mut n = Normal::zeros();
        for q in pts {
            let d = q - c;
            let l = d.norm();
            if l >= 1e-12 {
                n.add(&(-d / l), l - r, 1.0);
            }
        }
        Some(n)
    };
    let out = lsq::gauss_newton(c, 30, 1e-9, normal);
    (!out.singular && out.x.iter().all(|v| v.is_finite())).then_some(out.x)
}

/// Gauss–Newton on Σ(|p − c| − r)² over centre and radius.
pub(crate) fn fit_free(
    pts: &[Vector3<f64>],
    c: Vector3<f64>,
    r: f64,
) -> Option<(Vector3<f64>, f64)> {
    let normal = |x: &Vector4<f64>| {
        let (c, r) = (x.xyz(), x.w);
        let mut n = Normal::zeros();
        for q in pts {
            let d = q - c;
            let l = d.norm();
            if l >= 1e-12 {
                n.add(
                    &Vector4::new(-d.x / l, -d.y / l, -d.z / l, -1.0),
                    l - r,
                    1.0,
                );
            }
        }
        Some(n)
    };
    let out = lsq::gauss_newton(Vector4::new(c.x, c.y, c.z, r), 30, 1e-9, normal);
    let (c, r) = (out.x.xyz(), out.x.w);
    (!out.singular && c.iter().all(|v| v.is_finite()) && r > 0.0).then_some((c, r))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A hemisphere facing +x, sampled on a regular angular grid.
    fn cap(c: Vector3<f64>, r: f64, step_deg: f64) -> Vec<Vector3<f64>> {
        let mut v = Vec::new();
        let mut el = -80.0f64;
        while el <= 80.0 {
            let mut az = -85.0f64;
            while az <= 85.0 {
                let (e, a) = (el.to_radians(), az.to_radians());
                let q = c + r * Vector3::new(-e.cos() * a.cos(), e.cos() * a.sin(), e.sin());
                v.push(q);
                az += step_deg;
            }
            el += step_deg;
        }
        v
    }

    #[test]
    fn fits_recover_a_partial_sphere() {
        let c = Vector3::new(3.0, 4.0, 1.5);
        let pts = cap(c, 0.07, 3.0);
        let f = fit_fixed(&pts, c + Vector3::new(0.02, -0.01, 0.01), 0.07).unwrap();
        assert!((f - c).norm() < 1e-5, "{}", (f - c).norm());
        let (g, r) = fit_free(&pts, c + Vector3::new(0.02, 0.0, 0.0), 0.06).unwrap();
        assert!((g - c).norm() < 1e-5 && (r - 0.07).abs() < 1e-5);
    }

    #[test]
    fn detects_spheres_but_not_a_stem_or_the_ground() {
        let p = RegisterParams::default();
        let r = p.target_radius_m;
        let mut pts = Vec::new();
        let centres = [Vector3::new(2.0, 1.0, 1.2), Vector3::new(-3.0, 4.0, 0.8)];
        for c in centres {
            pts.extend(cap(c, r, 2.0));
        }
        // Ground plane and a stem of the same radius as the targets.
        for i in 0..200 {
            for j in 0..200 {
                pts.push(Vector3::new(
                    -5.0 + 0.05 * i as f64,
                    -5.0 + 0.05 * j as f64,
                    0.0,
                ));
            }
        }
        for k in 0..300 {
            for a in 0..60 {
                let t = (a as f64 * 3.0 - 90.0).to_radians();
                pts.push(Vector3::new(
                    4.0 + r * t.cos(),
                    -2.0 + r * t.sin(),
                    0.01 * k as f64,
                ));
            }
        }
        let found = detect(&pts, None, &p);
        assert_eq!(found.len(), 2, "{found:?}");
        for s in &found {
            let c = Vector3::from(s.centre);
            assert!(centres.iter().any(|t| (t - c).norm() < 1e-3), "{s:?}");
            assert!((s.radius_m - r).abs() < 1e-3);
        }
    }
}
