//! What each delineated crown measures: its apex, size, height distribution, volume, gaps and
//! outline.
use super::{Crown, CrownsParams};
use crate::cloud::Cloud;
use crate::geometry::raster::Raster;

/// One crown's returns and cells while it is measured.
#[derive(Default)]
struct Tally {
    hags: Vec<f32>,
    /// The highest return: local x, y, z and its height above ground.
    apex: Option<[f32; 4]>,
    cells: Vec<(usize, usize)>,
}

/// The crowns of cell `labels` (of `ntops` tops) measured on `cloud`'s returns and the CHM
/// `chm`, numbered west to east then south to north; and each point's crown id (0 = none).
/// A top whose crown holds no return is dropped.
pub fn crowns(
    cloud: &Cloud,
    hag: &[f32],
    chm: &Raster,
    labels: &[u32],
    ntops: usize,
    p: &CrownsParams,
) -> (Vec<Crown>, Vec<u32>) {
    let mut tally: Vec<Tally> = (0..ntops).map(|_| Tally::default()).collect();
    for (k, l) in labels.iter().enumerate() {
        if *l > 0 {
            tally[*l as usize - 1].cells.push((k % chm.nx, k / chm.nx));
        }
    }
    let mut of_point = vec![0u32; cloud.len()];
    for (n, (q, h)) in cloud.xyz.iter().zip(hag).enumerate() {
        let (i, j) = chm.index(q[0], q[1]);
        let l = labels[j * chm.nx + i];
        if l == 0 || !h.is_finite() {
            continue;
        }
        of_point[n] = l;
        let t = &mut tally[l as usize - 1];
        t.hags.push(*h);
        if t.apex.is_none_or(|a| *h > a[3]) {
            t.apex = Some([q[0], q[1], q[2], *h]);
        }
    }
    let o = cloud.origin;
    let mut out: Vec<(u32, Crown)> = tally
        .into_iter()
        .enumerate()
        .filter_map(|(k, t)| Some((k as u32 + 1, measure(t, chm, o, p)?)))
        .collect();
    out.sort_by(|a, b| a.1.x.total_cmp(&b.1.x).then(a.1.y.total_cmp(&b.1.y)));
    let mut new = vec![0u32; ntops + 1];
    for (n, (old, c)) in out.iter_mut().enumerate() {
        c.crown_id = n as u32 + 1;
        new[*old as usize] = c.crown_id;
    }
    for l in &mut of_point {
        *l = new[*l as usize];
    }
    (out.into_iter().map(|(_, c)| c).collect(), of_point)
}

/// The `q`-th quantile of sorted `v` (nearest rank).
fn quantile(v: &[f32], q: f64) -> f64 {
    let k = ((v.len() as f64 - 1.0) * q).round() as usize;
    v[k.min(v.len() - 1)] as f64
}

/// One crown's figures, in the frame of `origin`; `None` without returns.
fn measure(mut t: Tally, chm: &Raster, o: [f64; 3], p: &CrownsParams) -> Option<Crown> {
    let apex = t.apex?;
    let gap = p.gap_height_m as f32;
    let n = t.hags.len();
    let gaps = t.hags.iter().filter(|h| **h < gap).count();
    let mut veg: Vec<f32> = t.hags.iter().copied().filter(|h| *h >= gap).collect();
    if veg.is_empty() {
        veg = std::mem::take(&mut t.hags);
    }
    veg.sort_by(f32::total_cmp);
    let base = quantile(&veg, 0.10);
    let a = (chm.cell as f64).powi(2);
    let volume = t
        .cells
        .iter()
        .map(|&(i, j)| (chm.get(i, j) as f64 - base).max(0.0) * a)
        .filter(|v| v.is_finite())
        .sum();
    let area = t.cells.len() as f64 * a;
    Some(Crown {
        crown_id: 0,
        x: o[0] + apex[0] as f64,
        y: o[1] + apex[1] as f64,
        z: o[2] + apex[2] as f64,
        height_m: apex[3] as f64,
        area_m2: area,
        diameter_m: 2.0 * (area / std::f64::consts::PI).sqrt(),
        p25_m: quantile(&veg, 0.25),
        p50_m: quantile(&veg, 0.50),
        p75_m: quantile(&veg, 0.75),
        p95_m: quantile(&veg, 0.95),
        volume_m3: volume,
        gap_fraction: gaps as f64 / n as f64,
        points: n,
        edge: t.cells.iter().any(|&(i, j)| at_edge(chm, i, j)),
        outline: outline(&t.cells, chm, o),
    })
}

/// Whether cell (i, j) lies on the raster's side or beside a cell no return reached.
fn at_edge(chm: &Raster, i: usize, j: usize) -> bool {
    if i == 0 || j == 0 || i + 1 == chm.nx || j + 1 == chm.ny {
        return true;
    }
    [(i - 1, j), (i + 1, j), (i, j - 1), (i, j + 1)]
        .iter()
        .any(|&(u, t)| !chm.get(u, t).is_finite())
}

/// The convex hull of the cells' corners, counter-clockwise, in the frame of `o`.
fn outline(cells: &[(usize, usize)], chm: &Raster, o: [f64; 3]) -> Vec<[f64; 2]> {
    let c = chm.cell as f64;
    let mut corners: Vec<(f64, f64)> = cells
        .iter()
        .flat_map(|&(i, j)| {
            let (x, y) = (chm.x0 as f64 + i as f64 * c, chm.y0 as f64 + j as f64 * c);
            [(x, y), (x + c, y), (x, y + c), (x + c, y + c)]
        })
        .collect();
    crate::geometry::hull::hull(&mut corners)
        .into_iter()
        .map(|(x, y)| [o[0] + x, o[1] + y])
        .collect()
}
