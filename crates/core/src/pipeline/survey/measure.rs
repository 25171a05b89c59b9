//! Measuring the survey's figures from the points of its blocks, as the stages would measure
//! them (the same subsampling, radii and filters).
use rayon::prelude::*;

use super::{Block, Survey, blocks};
use crate::cloud::Cloud;
use crate::geometry::Index;
use crate::params::Params;
use crate::pipeline::clean::{self, StrictFilter};

/// The survey of a plot held in memory: its blocks from its own extent, measured.
pub fn of_cloud(cloud: &Cloud, p: &Params) -> Survey {
    match cloud.bounds() {
        Some((lo, hi)) => {
            let b = blocks([lo[0], lo[1]], [hi[0], hi[1]], cloud.len(), &p.survey);
            measure(cloud, &b, p)
        }
        None => Survey::default(),
    }
}

/// One block's points, cleaned as the clean stage cleans them (voxel, minimum distance),
/// indexed, with an even sample of its inner points.
struct Sample {
    xyz: Vec<[f32; 3]>,
    index: Index,
    inner: Vec<u32>,
    inner_area_m2: f64,
    block: Block,
}

/// The figures from the points of `cloud` inside `blocks` (others are ignored).
pub fn measure(cloud: &Cloud, blocks: &[Block], p: &Params) -> Survey {
    let mut ids: Vec<Vec<u32>> = vec![Vec::new(); blocks.len()];
    for (i, q) in cloud.xyz.iter().enumerate() {
        if let Some(k) = blocks.iter().position(|b| b.holds(q)) {
            ids[k].push(i as u32);
        }
    }
    let held: Vec<f64> = (blocks.iter().zip(&ids))
        .filter(|(_, ids)| !ids.is_empty())
        .map(|(b, ids)| ids.len() as f64 / b.area_m2())
        .collect();
    let read_points_per_m2 =
        (!held.is_empty()).then(|| held.iter().sum::<f64>() / held.len() as f64);
    let samples: Vec<Sample> = blocks
        .par_iter()
        .zip(ids)
        .filter_map(|(b, ids)| sample(cloud, *b, &ids, p))
        .collect();
    let mut s = Survey {
        read_points_per_m2,
        blocks: samples.len(),
        points: samples.iter().map(|s| s.xyz.len()).sum(),
        ..Default::default()
    };
    if samples.is_empty() {
        return s;
    }
    s.spacing_m = median(
        samples.par_iter().flat_map_iter(nearest).collect(),
        f32::total_cmp,
    );
    s.points_per_m2 = median(
        samples
            .iter()
            .map(|b| b.xyz.iter().filter(|q| b.block.inner(q)).count() as f64 / b.inner_area_m2)
            .collect(),
        f64::total_cmp,
    );
    s.column_points = median(samples.iter().flat_map(columns).collect(), f64::total_cmp);
    let spacing = s.spacing_m.unwrap_or(0.0);
    let air = (p.noise.air_radius_m as f32).max(p.noise.air_spacing_factor as f32 * spacing);
    if p.clean.sor_k > 0 {
        let d: Vec<f64> = samples
            .par_iter()
            .flat_map_iter(|b| knn_means(b, p.clean.sor_k, air))
            .collect();
        if !d.is_empty() {
            let n = d.len() as f64;
            let mu = d.iter().sum::<f64>() / n;
            s.sor_mean_m = Some(mu);
            s.sor_sd_m = Some((d.iter().map(|x| (x - mu).powi(2)).sum::<f64>() / n).sqrt());
        }
    }
    let strict = strict_filter(&s, spacing, p);
    s.slice_spacing_m = median(
        samples
            .par_iter()
            .flat_map_iter(|b| slice_nearest(b, &strict, p))
            .collect(),
        f32::total_cmp,
    );
    s
}

fn sample(cloud: &Cloud, block: Block, ids: &[u32], p: &Params) -> Option<Sample> {
    let mut c = clean::voxel(&cloud.subset(ids), p.clean.voxel_m).ok()?;
    if p.clean.min_distance_m > 0.0 {
        c = clean::min_distance(&c, p.clean.min_distance_m);
    }
    if c.len() < p.survey.min_block_points {
        return None;
    }
    let index = Index::new(&c.xyz)?;
    let inner: Vec<u32> = (0..c.len() as u32)
        .filter(|&i| block.inner(&c.xyz[i as usize]))
        .collect();
    let step = (inner.len() / p.survey.sample_per_block.max(1)).max(1);
    let edge = (block.hi[0] - block.lo[0]) as f64 / 2.0;
    Some(Sample {
        inner: inner.into_iter().step_by(step).collect(),
        xyz: c.xyz,
        index,
        inner_area_m2: (edge * edge).max(1e-6),
        block,
    })
}

/// Nearest-neighbour distances of the block's sampled inner points.
fn nearest(b: &Sample) -> impl Iterator<Item = f32> + '_ {
    b.inner.iter().filter_map(|&i| {
        b.index
            .knn(&b.xyz[i as usize], 2)
            .get(1)
            .map(|r| r.1.sqrt())
    })
}

/// Points per occupied 0.5 m column (columns aligned to the local frame, wholly in the block).
fn columns(b: &Sample) -> Vec<f64> {
    let mut count = std::collections::HashMap::<(i64, i64), u32>::new();
    let cell = |v: f32| (v / 0.5).floor() as i64;
    let (i0, j0) = (cell(b.block.lo[0]) + 1, cell(b.block.lo[1]) + 1);
    let (i1, j1) = (cell(b.block.hi[0]) - 1, cell(b.block.hi[1]) - 1);
    for q in &b.xyz {
        let (i, j) = (cell(q[0]), cell(q[1]));
        if (i0..=i1).contains(&i) && (j0..=j1).contains(&j) {
            *count.entry((i, j)).or_default() += 1;
        }
    }
    count.into_values().map(f64::from).collect()
}

/// Mean distances to the `k` nearest neighbours of the sampled inner points that are not air
/// points (a neighbour within `air` m).
fn knn_means(b: &Sample, k: usize, air: f32) -> impl Iterator<Item = f64> + '_ {
    b.inner.iter().filter_map(move |&i| {
        let nn = b.index.knn(&b.xyz[i as usize], k + 1);
        let near = nn.get(1).is_some_and(|r| r.1 <= air * air);
        near.then(|| clean::mean_distance(&nn, k))
    })
}

/// The strict filter the clean stage will build from these figures.
fn strict_filter(s: &Survey, spacing: f32, p: &Params) -> StrictFilter {
    let c = &p.clean;
    let mut f = StrictFilter::default();
    if c.isolated_radius_m > 0.0 && c.isolated_min_neighbours > 0 {
        let r = (c.isolated_radius_m as f32).max(c.isolated_spacing_factor as f32 * spacing);
        f.isolated = Some((r, c.isolated_min_neighbours));
    }
    if let (Some(mu), Some(sd), true) = (s.sor_mean_m, s.sor_sd_m, c.sor_k > 0 && c.sor_sigma > 0.0)
    {
        f.sor = Some((c.sor_k, mu + c.sor_sigma * sd));
    }
    f
}

/// Nearest-neighbour distances of the block's inner stem-slice points that pass `strict`:
/// heights above the low floor (5th percentile) of each 0.5 m column.
fn slice_nearest<'a>(
    b: &'a Sample,
    strict: &'a StrictFilter,
    p: &Params,
) -> impl Iterator<Item = f32> + 'a {
    let key = |q: &[f32; 3]| ((q[0] / 0.5).floor() as i64, (q[1] / 0.5).floor() as i64);
    let mut zs = std::collections::HashMap::<(i64, i64), Vec<f32>>::new();
    for q in &b.xyz {
        zs.entry(key(q)).or_default().push(q[2]);
    }
    let floors: std::collections::HashMap<(i64, i64), f32> = zs
        .into_iter()
        .map(|(k, mut z)| {
            let at = z.len() / 20;
            (k, *z.select_nth_unstable_by(at, f32::total_cmp).1)
        })
        .collect();
    let (lo, hi) = (p.stems.slice_min_m as f32, p.stems.slice_max_m as f32);
    let slice: Vec<u32> = (0..b.xyz.len() as u32)
        .filter(|&i| {
            let q = &b.xyz[i as usize];
            let h = q[2] - floors.get(&key(q)).copied().unwrap_or(q[2]);
            b.block.inner(q) && (lo..=hi).contains(&h)
        })
        .collect();
    let step = (slice.len() / p.survey.sample_per_block.max(1)).max(1);
    slice.into_iter().step_by(step).filter_map(move |i| {
        let q = &b.xyz[i as usize];
        let nn = b.index.knn(q, strict.k().max(2));
        strict
            .passes(&nn)
            .then(|| nn.get(1).map(|r| r.1.sqrt()))
            .flatten()
    })
}

/// The middle value of `d` in the order `cmp`; `None` when empty.
fn median<T: Copy>(mut d: Vec<T>, cmp: fn(&T, &T) -> std::cmp::Ordering) -> Option<T> {
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    Some(*d.select_nth_unstable_by(mid, cmp).1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plane_sampled_at_2_cm_has_a_2_cm_spacing() {
        let mut pts = Vec::new();
        for i in 0..500 {
            for j in 0..500 {
                pts.push([i as f64 * 0.02, j as f64 * 0.02, 0.1 * i as f64 * 0.02]);
            }
        }
        let cloud = Cloud::from_world(&pts, 0);
        let s = of_cloud(&cloud, &Params::default());
        assert_eq!(s.blocks, 36);
        let sp = s.spacing_m.expect("spacing");
        assert!((sp - 0.02).abs() < 0.001, "{sp}");
        let d = s.points_per_m2.expect("density");
        assert!((d - 2500.0).abs() < 100.0, "{d}");
        assert!(
            s.slice_spacing_m.is_none(),
            "a bare plane has no stem slice"
        );
    }
}
