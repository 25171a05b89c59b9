//! Cleaning: voxel-centroid and minimum-distance subsampling, isolated-point and statistical
//! outlier removal. Subsampling also sorts the cloud by voxel key, which makes every later
//! stage independent of the input point order.
//!
//! Two levels: points isolated at the canopy radius are dropped outright (ghosts, birds,
//! sky returns); the strict filters (fine isolation radius, SOR) only mark points, because
//! sparse upper crowns fail them yet carry the tree tops. Stems and DBH use marked points only.
use std::collections::HashMap;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::noise::{NoiseMetrics, NoiseParams};
use super::stage::StageMetrics;
use super::stage::{Merge, Scope, Spec, Stage};
use super::survey::Survey;
use crate::cloud::Cloud;
use crate::error::{Error, Result};
use crate::geometry::Index;
use crate::geometry::voxel::{self, VoxelKey, dist2};
use crate::params::check::Check;

/// Cleaning and subsampling.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct CleanParams {
    /// Voxel-centroid subsampling edge (m); 0 disables. 1 cm keeps stem surfaces intact.
    pub voxel_m: f64,
    /// Minimum point spacing after voxelling (m); 0 disables.
    pub min_distance_m: f64,
    /// Statistical outlier removal: neighbours per point.
    pub sor_k: usize,
    /// Statistical outlier removal: drop points whose mean neighbour distance exceeds mean + n·σ.
    pub sor_sigma: f64,
    /// Strict isolated-point radius (m), raised to 3 × point spacing; 0 disables. Points
    /// failing it (or SOR) are kept for the canopy but not used for stems.
    pub isolated_radius_m: f64,
    /// Points (besides itself) a point needs within `isolated_radius_m` to be kept.
    pub isolated_min_neighbours: usize,
    /// The strict isolation radius is at least this many point spacings.
    pub isolated_spacing_factor: f64,
    /// SOR statistics come from at most this many evenly spread points.
    pub sor_sample: usize,
    /// The point spacing (which sets the strict isolation radius) is the median nearest-
    /// neighbour distance of about this many evenly spread points (count).
    pub spacing_sample: usize,
}

impl Default for CleanParams {
    fn default() -> Self {
        CleanParams {
            voxel_m: 0.01,
            min_distance_m: 0.0,
            sor_k: 8,
            sor_sigma: 3.0,
            isolated_radius_m: 0.1,
            isolated_min_neighbours: 2,
            isolated_spacing_factor: 3.0,
            sor_sample: 200_000,
            spacing_sample: 5000,
        }
    }
}

impl CleanParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("clean.voxel_m", self.voxel_m, 0.0, 0.5);
        c.range("clean.min_distance_m", self.min_distance_m, 0.0, 1.0);
        c.count("clean.sor_k", self.sor_k, 0, 100);
        c.range("clean.sor_sigma", self.sor_sigma, 0.0, 20.0);
        c.range("clean.isolated_radius_m", self.isolated_radius_m, 0.0, 1.0);
        c.count(
            "clean.isolated_min_neighbours",
            self.isolated_min_neighbours,
            0,
            100,
        );
        c.range(
            "clean.isolated_spacing_factor",
            self.isolated_spacing_factor,
            0.0,
            20.0,
        );
        c.count("clean.sor_sample", self.sor_sample, 1000, 100_000_000);
        c.count(
            "clean.spacing_sample",
            self.spacing_sample,
            100,
            100_000_000,
        );
    }
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct CleanMetrics {
    pub input_points: usize,
    pub after_voxel: usize,
    pub after_min_distance: usize,
    /// Air and low points taken out before the ground filter.
    pub noise: NoiseMetrics,
    /// SOR limit on the mean neighbour distance (m), from a sample of the cloud.
    pub sor_limit_m: f64,
    pub output_points: usize,
    /// Median nearest-neighbour distance after subsampling (m).
    pub spacing_m: f32,
    /// Isolated-point radius actually used: max(param, 3 × spacing).
    pub isolated_radius_used_m: f32,
}

/// The cleaned cloud, its neighbour index (built once, reused by the stem stages) and the
/// strict filter, whose statistics come from the whole cloud but which is evaluated only
/// where stems are looked for.
pub struct Cleaned {
    pub cloud: Cloud,
    pub index: Option<Index>,
    pub strict: StrictFilter,
    /// The points taken out as noise, classified 7 (low) or 18 (air), for export.
    pub noise: Cloud,
}

impl StageMetrics for CleanMetrics {
    fn points_out(&self) -> usize {
        self.output_points
    }
}

/// Isolated-point test (`n` others within `r`) and statistical outlier removal (mean distance
/// to the `k` nearest above `limit` = mean + σ·SD of that distance over the cloud).
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct StrictFilter {
    pub isolated: Option<(f32, usize)>,
    pub sor: Option<(usize, f64)>,
}

impl StrictFilter {
    /// Neighbours (the point itself included) the tests read.
    pub fn k(&self) -> usize {
        self.isolated
            .map_or(0, |i| i.1)
            .max(self.sor.map_or(0, |s| s.0))
            + 1
    }

    /// Both tests on a point's nearest neighbours, nearest first (at least `k()` when the
    /// cloud has them; more are ignored).
    pub fn passes(&self, nn: &[(u32, f32)]) -> bool {
        let iso = self
            .isolated
            .is_none_or(|(r, n)| nn.len() > n && nn[n].1 <= r * r);
        iso && self
            .sor
            .is_none_or(|(ks, limit)| mean_distance(nn, ks) <= limit)
    }
}

pub(crate) fn mean_distance(nn: &[(u32, f32)], k: usize) -> f64 {
    let used = &nn[1.min(nn.len())..nn.len().min(k + 1)];
    used.iter().map(|(_, d2)| (*d2 as f64).sqrt()).sum::<f64>() / used.len().max(1) as f64
}

/// Cleans `cloud`: subsampling, noise, then the strict filter, whose radii and limits come
/// from the plot's `survey` (the cloud's own figures where the survey has none).
pub fn run(
    cloud: Cloud,
    p: &CleanParams,
    noise_p: &NoiseParams,
    survey: &Survey,
) -> Result<(Cleaned, CleanMetrics)> {
    let mut m = CleanMetrics {
        input_points: cloud.len(),
        ..Default::default()
    };
    let mut c = voxel(&cloud, p.voxel_m)?;
    drop(cloud);
    m.after_voxel = c.len();
    if p.min_distance_m > 0.0 {
        c = min_distance(&c, p.min_distance_m);
    }
    m.after_min_distance = c.len();
    let spacing = survey
        .spacing_m
        .unwrap_or_else(|| crate::geometry::sampled_spacing(&c.xyz, 2.0));
    let (c, noise, nm) = super::noise::split(c, noise_p, spacing, survey.points_per_m2);
    m.noise = nm;
    let index = Index::new(&c.xyz);
    let mut strict = StrictFilter::default();
    if let Some(idx) = &index {
        m.spacing_m = survey
            .spacing_m
            .unwrap_or_else(|| crate::geometry::spacing(&c.xyz, idx, p.spacing_sample));
        m.isolated_radius_used_m =
            (p.isolated_radius_m as f32).max(p.isolated_spacing_factor as f32 * m.spacing_m);
        if p.isolated_radius_m > 0.0 && p.isolated_min_neighbours > 0 {
            strict.isolated = Some((m.isolated_radius_used_m, p.isolated_min_neighbours));
        }
        if let (Some(mu), Some(sd), true) = (
            survey.sor_mean_m,
            survey.sor_sd_m,
            p.sor_k > 0 && p.sor_sigma > 0.0,
        ) {
            m.sor_limit_m = mu + p.sor_sigma * sd;
            strict.sor = Some((p.sor_k, m.sor_limit_m));
        } else if p.sor_k > 0 && p.sor_sigma > 0.0 {
            let step = (c.len() / p.sor_sample.max(1)).max(1);
            let d: Vec<f64> = (0..c.len())
                .step_by(step)
                .collect::<Vec<_>>()
                .par_iter()
                .map(|&i| mean_distance(&idx.knn(&c.xyz[i], p.sor_k + 1), p.sor_k))
                .collect();
            let n = d.len().max(1) as f64;
            let mu = d.iter().sum::<f64>() / n;
            let sd = (d.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / n).sqrt();
            m.sor_limit_m = mu + p.sor_sigma * sd;
            strict.sor = Some((p.sor_k, m.sor_limit_m));
        }
    }
    m.output_points = c.len();
    Ok((
        Cleaned {
            cloud: c,
            index,
            strict,
            noise,
        },
        m,
    ))
}

/// Slabs of the voxel pass for clouds over a million points: the (key, index) pairs held at
/// once are a third of the cloud's (~5 bytes a point), for two more passes over it. A
/// memory-model size, not a parameter: slabs cut along x, the key's leading field, so the
/// output (sorted by key) is the same for any number of them.
const SLABS: u64 = 3;

/// Replaces the points of each voxel by their centroid; output sorted by voxel key.
/// `size == 0` keeps every point and only sorts (by 1 mm cells, then input coordinates).
/// Works slab by slab along x, so only a slab's (key, index) pairs are in memory beside the
/// input and the output.
pub fn voxel(cloud: &Cloud, size: f64) -> Result<Cloud> {
    let merge = size > 0.0;
    let cell = if merge { size } else { 0.001 };
    let too_wide = || {
        Error::stage(
            "clean",
            "cloud extent exceeds 2^20 voxels per axis; raise clean.voxel_m",
        )
    };
    let (_, hi) = cloud
        .bounds()
        .ok_or_else(|| Error::stage("clean", "empty cloud"))?;
    let top = VoxelKey::checked(&hi, cell).ok_or_else(too_wide)?;
    let columns = top.x().max(0) as u64 + 1;
    let slabs = if cloud.len() > 1_000_000 { SLABS } else { 1 };
    let width = columns.div_ceil(slabs) as i64;
    let mut out = Cloud::with_origin(cloud.origin);
    // Upper bound; pages are only committed as they are written, and the excess is returned.
    out.xyz.reserve_exact(cloud.len());
    out.scan.reserve_exact(cloud.len());
    out.class.reserve_exact(cloud.len());
    out.attrs.reserve_like(&cloud.attrs, cloud.len());
    for slab in 0..slabs {
        let (x0, x1) = (slab as i64 * width, (slab as i64 + 1) * width);
        let mut keys: Vec<(u64, u32)> = cloud
            .xyz
            .par_iter()
            .enumerate()
            .map(|(i, p)| (VoxelKey::of_f32(p, cell), i as u32))
            .filter(|(k, _)| (x0..x1).contains(&k.x()))
            .map(|(k, i)| (k.0, i))
            .collect();
        if merge {
            keys.par_sort_unstable();
            centroids(cloud, &keys, &mut out);
        } else {
            let at = |i: u32| cloud.xyz[i as usize].map(f32::to_bits);
            keys.par_sort_unstable_by_key(|&(k, i)| (k, at(i)));
            for &(_, i) in &keys {
                out.push_from(cloud, i as usize);
            }
        }
    }
    out.xyz.shrink_to_fit();
    out.scan.shrink_to_fit();
    out.class.shrink_to_fit();
    out.attrs.shrink_to_fit();
    Ok(out)
}

/// Appends the centroid of each voxel (run of equal keys); its scan is the lowest scan id, its
/// class the most frequent one (the lowest code on a tie), its attributes merged
/// ([`Attrs::push_merged`](crate::cloud::Attrs::push_merged)).
fn centroids(cloud: &Cloud, keys: &[(u64, u32)], out: &mut Cloud) {
    let mut classes: Vec<u8> = Vec::new();
    for run in voxel::runs(keys) {
        out.xyz.push(voxel::centroid(&cloud.xyz, run));
        out.scan.push(
            run.iter()
                .map(|&(_, i)| cloud.scan[i as usize])
                .min()
                .unwrap_or(u16::MAX),
        );
        classes.clear();
        classes.extend(run.iter().map(|&(_, i)| cloud.class[i as usize]));
        out.class.push(majority(&classes));
        out.attrs
            .push_merged(&cloud.attrs, run.iter().map(|&(_, i)| i as usize));
    }
}

/// The most frequent code, the lowest on a tie. Voxels hold a few points: counted pairwise
/// there (a 256-slot histogram per voxel cost more than the rest of the voxel pass).
fn majority(classes: &[u8]) -> u8 {
    match classes {
        [] => 0,
        [c] => *c,
        few if few.len() <= 16 => {
            let count = |c: u8| few.iter().filter(|&&x| x == c).count();
            few.iter()
                .map(|&c| (count(c), std::cmp::Reverse(c)))
                .max()
                .map_or(0, |(_, std::cmp::Reverse(c))| c)
        }
        many => {
            let mut count = [0u32; 256];
            for &c in many {
                count[c as usize] += 1;
            }
            // max_by_key keeps the last maximum: scan from the top so ties go to the lowest.
            (0..=255u8)
                .rev()
                .max_by_key(|&c| count[c as usize])
                .unwrap_or(0)
        }
    }
}

/// Greedy Poisson-disk thinning in the cloud's (sorted) order: keeps a point when no kept
/// point lies within `d`.
pub(crate) fn min_distance(cloud: &Cloud, d: f64) -> Cloud {
    let d = d as f32;
    let cell = |p: &[f32; 3]| {
        [
            (p[0] / d).floor() as i64,
            (p[1] / d).floor() as i64,
            (p[2] / d).floor() as i64,
        ]
    };
    let mut grid: HashMap<[i64; 3], Vec<[f32; 3]>> = HashMap::new();
    let mut keep = vec![false; cloud.len()];
    for (i, p) in cloud.xyz.iter().enumerate() {
        let c = cell(p);
        let mut free = true;
        'scan: for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    if let Some(v) = grid.get(&[c[0] + dx, c[1] + dy, c[2] + dz])
                        && v.iter().any(|q| dist2(p, q) < d * d)
                    {
                        free = false;
                        break 'scan;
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

/// The cleaning stage: noise split off, voxel subsampling, outliers; the k-d index built.
pub struct CleanStage;

impl Stage for CleanStage {
    const SPEC: Spec = Spec {
        name: "clean",
        scope: Scope::Tile,
        share: 0.20,
        output: "the cleaned cloud, its index and noise points",
        merge: Merge::ByCore,
    };
    type Params<'a> = (&'a CleanParams, &'a NoiseParams, &'a Survey);
    type Input<'a> = Cloud;
    type Output = Cleaned;
    type Metrics = CleanMetrics;
    fn run(cloud: Cloud, (p, noise, s): Self::Params<'_>) -> Result<(Cleaned, CleanMetrics)> {
        run(cloud, p, noise, s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::voxel::not_isolated;

    #[test]
    fn majority_takes_the_most_frequent_class_and_the_lowest_on_a_tie() {
        assert_eq!(majority(&[]), 0);
        assert_eq!(majority(&[7]), 7);
        assert_eq!(majority(&[5, 2, 5, 2]), 2);
        assert_eq!(majority(&[5, 2, 5]), 5);
        let many: Vec<u8> = (0..40).map(|k| if k % 3 == 0 { 9 } else { 4 }).collect();
        assert_eq!(majority(&many), 4);
        let tie: Vec<u8> = (0..40).map(|k| if k % 2 == 0 { 9 } else { 4 }).collect();
        assert_eq!(majority(&tie), 4);
    }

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
        let c = Cloud::from_world(
            &[[0.001, 0.001, 0.0], [0.003, 0.005, 0.0], [0.5, 0.5, 0.5]],
            0,
        );
        let v = voxel(&c, 0.01).unwrap();
        assert_eq!(v.len(), 2);
        assert!((v.xyz[0][0] - 0.002).abs() < 1e-6 && (v.xyz[0][1] - 0.003).abs() < 1e-6);
        let r = Cloud::from_world(
            &[[0.5, 0.5, 0.5], [0.003, 0.005, 0.0], [0.001, 0.001, 0.0]],
            0,
        );
        assert_eq!(voxel(&r, 0.01).unwrap().xyz, v.xyz);
    }

    #[test]
    fn outliers_are_removed() {
        let c = grid_cloud();
        let keep = not_isolated(&c.xyz, 0.05, 2);
        assert_eq!(keep.iter().filter(|k| !**k).count(), 1);
        assert!(!keep[400]);
        let quiet = NoiseParams {
            air: false,
            low: false,
            ..Default::default()
        };
        let (cleaned, _) = run(
            c.clone(),
            &CleanParams {
                voxel_m: 0.0,
                isolated_radius_m: 0.05,
                ..Default::default()
            },
            &quiet,
            &Survey::default(),
        )
        .unwrap();
        let idx = cleaned.index.as_ref().unwrap();
        let strict: Vec<bool> = cleaned
            .cloud
            .xyz
            .iter()
            .map(|q| cleaned.strict.passes(&idx.knn(q, cleaned.strict.k())))
            .collect();
        let far = cleaned.cloud.xyz.iter().position(|p| p[2] > 1.0).unwrap();
        assert!(!strict[far]);
        assert_eq!(strict.iter().filter(|k| !**k).count(), 1);
        // Two points 0.3 m apart: neighbours for r = 0.5 (same or adjacent cell, within r),
        // isolated for r = 0.25 (adjacent cells, farther than r).
        let pair = Cloud::from_world(&[[0.1, 0.1, 0.1], [0.4, 0.1, 0.1]], 0);
        assert_eq!(not_isolated(&pair.xyz, 0.5, 1), vec![true, true]);
        assert_eq!(not_isolated(&pair.xyz, 0.25, 1), vec![false, false]);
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
