//! Cleaning: voxel-centroid and minimum-distance subsampling, isolated-point and statistical
//! outlier removal. Subsampling also sorts the cloud by voxel key, which makes every later
//! stage independent of the input point order.
//!
//! Two levels: points isolated at the canopy radius are dropped outright (ghosts, birds,
//! sky returns); the strict filters (fine isolation radius, SOR) only mark points, because
//! sparse upper crowns fail them yet carry the tree tops. Stems and DBH use marked points only.
use std::collections::HashMap;

use rayon::prelude::*;
use serde::Serialize;

use super::geom::Index;
use crate::cloud::Cloud;
use crate::error::{Error, Result};
use crate::params::CleanParams;

#[derive(Clone, Debug, Default, Serialize)]
pub struct CleanMetrics {
    pub input_points: usize,
    pub after_voxel: usize,
    pub after_min_distance: usize,
    pub canopy_isolated_removed: usize,
    pub isolated_removed: usize,
    pub sor_removed: usize,
    pub output_points: usize,
    /// Median nearest-neighbour distance after subsampling (m).
    pub spacing_m: f32,
    /// Isolated-point radius actually used: max(param, 3 × spacing).
    pub isolated_radius_used_m: f32,
}

/// The cleaned cloud and, per point, whether it passed the strict filters.
pub fn run(cloud: &Cloud, p: &CleanParams) -> Result<(Cloud, Vec<bool>, CleanMetrics)> {
    let mut m = CleanMetrics { input_points: cloud.len(), ..Default::default() };
    let mut c = voxel(cloud, p.voxel_m)?;
    m.after_voxel = c.len();
    if p.min_distance_m > 0.0 {
        c = min_distance(&c, p.min_distance_m);
    }
    m.after_min_distance = c.len();
    if p.canopy_isolated_radius_m > 0.0 {
        let keep = not_isolated(&c, p.canopy_isolated_radius_m as f32, 1);
        m.canopy_isolated_removed = keep.iter().filter(|k| !**k).count();
        c = c.select(&keep);
    }
    let mut strict = vec![true; c.len()];
    if p.isolated_radius_m > 0.0 && p.isolated_min_neighbours > 0 {
        if let Some(idx) = Index::new(&c.xyz) {
            m.spacing_m = super::geom::spacing(&c.xyz, &idx, 5000);
        }
        m.isolated_radius_used_m = (p.isolated_radius_m as f32).max(3.0 * m.spacing_m);
        let keep = not_isolated(&c, m.isolated_radius_used_m, p.isolated_min_neighbours);
        m.isolated_removed = keep.iter().filter(|k| !**k).count();
        strict.iter_mut().zip(&keep).for_each(|(s, k)| *s &= *k);
    }
    if p.sor_k > 0 && p.sor_sigma > 0.0 {
        let keep = statistical_outliers(&c, p.sor_k, p.sor_sigma);
        m.sor_removed = keep.iter().filter(|k| !**k).count();
        strict.iter_mut().zip(&keep).for_each(|(s, k)| *s &= *k);
    }
    m.output_points = c.len();
    Ok((c, strict, m))
}

const BITS: u32 = 21;

fn voxel_key(p: &[f32; 3], inv: f64) -> Option<u64> {
    let mut key = 0u64;
    for &v in p {
        let i = (v as f64 * inv).floor().max(0.0);
        if i >= (1u64 << BITS) as f64 {
            return None;
        }
        key = (key << BITS) | i as u64;
    }
    Some(key)
}

/// Replaces the points of each voxel by their centroid; output sorted by voxel key.
/// `size == 0` only sorts (by the exact coordinates).
pub fn voxel(cloud: &Cloud, size: f64) -> Result<Cloud> {
    let inv = if size > 0.0 { 1.0 / size } else { 1.0 / 1e-5 };
    let mut keys: Vec<(u64, u32)> = cloud
        .xyz
        .par_iter()
        .enumerate()
        .map(|(i, p)| voxel_key(p, inv).map(|k| (k, i as u32)))
        .collect::<Option<Vec<_>>>()
        .ok_or_else(|| Error::stage("clean", "cloud extent exceeds 2^21 voxels per axis; raise clean.voxel_m"))?;
    keys.par_sort_unstable();
    let mut out = Cloud::with_origin(cloud.origin);
    let mut start = 0;
    while start < keys.len() {
        let mut end = start + 1;
        while end < keys.len() && keys[end].0 == keys[start].0 {
            end += 1;
        }
        let mut s = [0f64; 3];
        let mut scan = u16::MAX;
        for &(_, i) in &keys[start..end] {
            let p = cloud.xyz[i as usize];
            for a in 0..3 {
                s[a] += p[a] as f64;
            }
            scan = scan.min(cloud.scan[i as usize]);
        }
        let n = (end - start) as f64;
        out.xyz.push([(s[0] / n) as f32, (s[1] / n) as f32, (s[2] / n) as f32]);
        out.scan.push(scan);
        start = end;
    }
    Ok(out)
}

/// Greedy Poisson-disk thinning in the cloud's (sorted) order: keeps a point when no kept
/// point lies within `d`.
pub fn min_distance(cloud: &Cloud, d: f64) -> Cloud {
    let d = d as f32;
    let cell = |p: &[f32; 3]| [(p[0] / d).floor() as i64, (p[1] / d).floor() as i64, (p[2] / d).floor() as i64];
    let mut grid: HashMap<[i64; 3], Vec<[f32; 3]>> = HashMap::new();
    let mut keep = vec![false; cloud.len()];
    for (i, p) in cloud.xyz.iter().enumerate() {
        let c = cell(p);
        let mut free = true;
        'scan: for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(v) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) {
                        if v.iter().any(|q| dist2(p, q) < d * d) {
                            free = false;
                            break 'scan;
                        }
                    }
                }
            }
        }
        if free {
            keep[i] = true;
            grid.entry(c).or_default().push(*p);
        }
    }
    cloud.select(&keep)
}

pub fn dist2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

/// True for points with at least `min_n` other points within `r`.
pub fn not_isolated(cloud: &Cloud, r: f32, min_n: usize) -> Vec<bool> {
    let Some(idx) = Index::new(&cloud.xyz) else { return Vec::new() };
    cloud
        .xyz
        .par_iter()
        .map(|p| {
            let nn = idx.knn(p, min_n + 1);
            nn.len() == min_n + 1 && nn[min_n].1 <= r * r
        })
        .collect()
}

/// True for inliers: mean distance to the `k` nearest neighbours ≤ global mean + `sigma`·SD.
pub fn statistical_outliers(cloud: &Cloud, k: usize, sigma: f64) -> Vec<bool> {
    let Some(idx) = Index::new(&cloud.xyz) else { return Vec::new() };
    let mean_d: Vec<f64> = cloud
        .xyz
        .par_iter()
        .map(|p| {
            let nn = idx.knn(p, k + 1);
            let n = nn.len().saturating_sub(1).max(1);
            nn.iter().skip(1).map(|(_, d2)| (*d2 as f64).sqrt()).sum::<f64>() / n as f64
        })
        .collect();
    let n = mean_d.len() as f64;
    let mu = mean_d.iter().sum::<f64>() / n;
    let sd = (mean_d.iter().map(|d| (d - mu).powi(2)).sum::<f64>() / n).sqrt();
    let limit = mu + sigma * sd;
    mean_d.iter().map(|d| *d <= limit).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_cloud() -> Cloud {
        let mut pts = Vec::new();
        for i in 0..20 {
            for j in 0..20 {
                pts.push([i as f64 * 0.01, j as f64 * 0.01, 0.0]);
            }
        }
        pts.push([5.0, 5.0, 5.0]);
        Cloud::from_world(&pts, 0)
    }

    #[test]
    fn voxel_averages_and_is_order_free() {
        let c = Cloud::from_world(&[[0.001, 0.001, 0.0], [0.003, 0.005, 0.0], [0.5, 0.5, 0.5]], 0);
        let v = voxel(&c, 0.01).unwrap();
        assert_eq!(v.len(), 2);
        assert!((v.xyz[0][0] - 0.002).abs() < 1e-6 && (v.xyz[0][1] - 0.003).abs() < 1e-6);
        let r = Cloud::from_world(&[[0.5, 0.5, 0.5], [0.003, 0.005, 0.0], [0.001, 0.001, 0.0]], 0);
        assert_eq!(voxel(&r, 0.01).unwrap().xyz, v.xyz);
    }

    #[test]
    fn outliers_are_removed() {
        let c = grid_cloud();
        let keep = not_isolated(&c, 0.05, 2);
        assert_eq!(keep.iter().filter(|k| !**k).count(), 1);
        assert!(!keep[400]);
        let keep = statistical_outliers(&c, 8, 3.0);
        assert!(!keep[400]);
        assert!(keep[..400].iter().all(|k| *k));
    }

    #[test]
    fn min_distance_spacing_holds() {
        let c = grid_cloud();
        let t = min_distance(&c, 0.025);
        for (i, a) in t.xyz.iter().enumerate() {
            for b in &t.xyz[i + 1..] {
                assert!(dist2(a, b) >= 0.025f32.powi(2) * 0.999);
            }
        }
        assert!(t.len() < c.len() / 4 && t.len() > 40);
    }
}
