//! Li et al. (2012)'s point-based region growing: trees segmented from the point cloud one at
//! a time, from the highest point down, without a CHM's tops.
//!
//! The cloud is thinned to its highest return per CHM cell above `min_height_m` (the points a
//! canopy seen from above shows; one per cell, so the grid is the points' index). Then, while
//! points are left: the highest is a new tree's seed; every point left within `li_reach_m` of
//! it, highest first, joins the tree (set P) or not (set N) by the spacing rule — a local
//! maximum (no higher point within `li_radius_m`) farther than dt from P is another tree's top
//! and goes to N; any other point goes to the nearer of P and N. dt is `li_dt1_m` above
//! `li_zu_m` and `li_dt2_m` below it (tall crowns are wider apart). A point farther than
//! 2 × dt₂ from P is not this tree's (a bound on the search). The tree's points leave the
//! set; N's points wait for a later seed. Each cell takes its point's tree.
use super::CrownsParams;
use crate::cloud::Cloud;
use crate::geometry::raster::Raster;

/// A thinned point: plan position (local m), height above ground, and its cell.
#[derive(Clone, Copy)]
struct Pt {
    x: f32,
    y: f32,
    h: f32,
    cell: usize,
}

/// The trees of `cloud` on the cells of `chm` (1-based labels per cell, 0 none) and their
/// count.
pub fn segment(cloud: &Cloud, hag: &[f32], chm: &Raster, p: &CrownsParams) -> (Vec<u32>, usize) {
    let pts = thinned(cloud, hag, chm, p.min_height_m as f32);
    let mut at = vec![usize::MAX; chm.nx * chm.ny];
    for (k, q) in pts.iter().enumerate() {
        at[q.cell] = k;
    }
    let peak = local_maxima(&pts, &at, chm, p.li_radius_m as f32);
    let mut tree = vec![0u32; pts.len()];
    let mut not = vec![0u32; pts.len()];
    let reach = (p.li_reach_m as f32 / chm.cell).ceil() as i64;
    let cap = 2.0 * p.li_dt2_m as f32;
    let mut trees = 0u32;
    for seed in 0..pts.len() {
        if tree[seed] != 0 {
            continue;
        }
        trees += 1;
        tree[seed] = trees;
        let s = pts[seed];
        let (si, sj) = (s.cell % chm.nx, s.cell / chm.nx);
        let mut cand: Vec<usize> = Vec::new();
        for dj in -reach..=reach {
            for di in -reach..=reach {
                let Some((i, j)) = chm.offset(si, sj, di, dj) else {
                    continue;
                };
                let k = at[j * chm.nx + i];
                if k != usize::MAX && tree[k] == 0 {
                    cand.push(k);
                }
            }
        }
        // Highest first: the points' order is by height already.
        cand.sort_unstable();
        for u in cand {
            let q = pts[u];
            let dt = if q.h > p.li_zu_m as f32 {
                p.li_dt1_m
            } else {
                p.li_dt2_m
            } as f32;
            let d1 = nearest(&pts, &at, chm, q, cap, |k| tree[k] == trees);
            let d2 = nearest(&pts, &at, chm, q, cap, |k| not[k] == trees);
            let joins = if peak[u] && d1 > dt {
                false
            } else {
                d1 <= cap && d1 <= d2
            };
            if joins {
                tree[u] = trees;
            } else {
                not[u] = trees;
            }
        }
    }
    let mut labels = vec![0u32; chm.nx * chm.ny];
    for (k, q) in pts.iter().enumerate() {
        labels[q.cell] = tree[k];
    }
    (labels, trees as usize)
}

/// The highest return above `min_h` in each cell of `chm`, highest first.
fn thinned(cloud: &Cloud, hag: &[f32], chm: &Raster, min_h: f32) -> Vec<Pt> {
    let mut best: Vec<Option<Pt>> = vec![None; chm.nx * chm.ny];
    for (q, h) in cloud.xyz.iter().zip(hag) {
        if !h.is_finite() || *h < min_h {
            continue;
        }
        let (i, j) = chm.index(q[0], q[1]);
        let cell = j * chm.nx + i;
        if best[cell].is_none_or(|b| *h > b.h) {
            best[cell] = Some(Pt {
                x: q[0],
                y: q[1],
                h: *h,
                cell,
            });
        }
    }
    let mut pts: Vec<Pt> = best.into_iter().flatten().collect();
    pts.sort_by(|a, b| b.h.total_cmp(&a.h).then(a.cell.cmp(&b.cell)));
    pts
}

/// Whether each point is the highest within `r` of it in plan.
fn local_maxima(pts: &[Pt], at: &[usize], chm: &Raster, r: f32) -> Vec<bool> {
    let w = (r / chm.cell).ceil() as i64;
    pts.iter()
        .map(|q| {
            let (ci, cj) = (q.cell % chm.nx, q.cell / chm.nx);
            !(-w..=w).any(|dj| {
                (-w..=w).any(|di| {
                    chm.offset(ci, cj, di, dj).is_some_and(|(i, j)| {
                        let k = at[j * chm.nx + i];
                        k != usize::MAX
                            && pts[k].h > q.h
                            && (pts[k].x - q.x).hypot(pts[k].y - q.y) <= r
                    })
                })
            })
        })
        .collect()
}

/// The plan distance from `q` to the nearest point `member` accepts, searched ring by ring out
/// to `cap` (beyond it: infinity).
fn nearest(
    pts: &[Pt],
    at: &[usize],
    chm: &Raster,
    q: Pt,
    cap: f32,
    member: impl Fn(usize) -> bool,
) -> f32 {
    let (ci, cj) = (q.cell % chm.nx, q.cell / chm.nx);
    let rings = (cap / chm.cell).ceil() as i64 + 1;
    let mut best = f32::INFINITY;
    for r in 0..=rings {
        // Every cell of ring r lies at least (r − 1) cells away.
        if best <= (r - 1).max(0) as f32 * chm.cell {
            break;
        }
        for dj in -r..=r {
            for di in -r..=r {
                if di.abs() != r && dj.abs() != r {
                    continue;
                }
                let Some((i, j)) = chm.offset(ci, cj, di, dj) else {
                    continue;
                };
                let k = at[j * chm.nx + i];
                if k != usize::MAX && member(k) {
                    best = best.min((pts[k].x - q.x).hypot(pts[k].y - q.y));
                }
            }
        }
    }
    if best > cap { f32::INFINITY } else { best }
}
