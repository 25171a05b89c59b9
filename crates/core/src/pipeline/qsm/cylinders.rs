//! The cylinders: one per skeleton node, numbered into branches and orders, their radii
//! corrected along each branch's taper line and capped by the pipe model, the share of the
//! wood they explain, and the model's totals.
use nalgebra::Vector3;
use rayon::prelude::*;

use super::skeleton::{Node, axis};
use super::stem::stem_root;
use super::{Cylinder, Qsm, QsmParams};
use crate::geometry::graph::NONE;

/// One cylinder per node, from its parent's centre (a branch's first cylinder starts at the
/// parent's surface, not inside it) to its own.
pub(super) fn cylinders(nodes: &[Node], base_z: f64) -> Vec<Cylinder> {
    let mut out: Vec<Cylinder> = Vec::with_capacity(nodes.len());
    let mut branch_of = vec![0u32; nodes.len()];
    let mut order_of = vec![0u32; nodes.len()];
    let mut next_branch = 1;
    let stem_root = stem_root(nodes);
    for (i, n) in nodes.iter().enumerate() {
        let (start, parent) = if n.parent == NONE {
            (
                Vector3::new(n.centre.x, n.centre.y, base_z.min(n.centre.z)),
                None,
            )
        } else {
            let pn = &nodes[n.parent as usize];
            let continues = pn.main_child == i as u32;
            let mut s = pn.centre;
            if !continues {
                let d = n.centre - pn.centre;
                let pa = axis(nodes, n.parent as usize);
                let sin = d.normalize().cross(&pa).norm().max(0.3);
                s += d.normalize() * (pn.radius / sin).min(0.9 * d.norm());
            }
            (s, Some(n.parent))
        };
        match parent {
            None => {
                branch_of[i] = if Some(i) == stem_root { 0 } else { next_branch };
                order_of[i] = if Some(i) == stem_root { 0 } else { 1 };
                if Some(i) != stem_root {
                    next_branch += 1;
                }
            }
            Some(pi) => {
                let pi = pi as usize;
                if nodes[pi].main_child == i as u32 {
                    branch_of[i] = branch_of[pi];
                    order_of[i] = order_of[pi];
                } else {
                    branch_of[i] = next_branch;
                    order_of[i] = order_of[pi] + 1;
                    next_branch += 1;
                }
            }
        }
        let d = n.centre - start;
        let length = d.norm();
        let axis = if length > 1e-9 {
            d / length
        } else {
            Vector3::z()
        };
        out.push(Cylinder {
            id: i as u32,
            parent,
            start: start.into(),
            axis: axis.into(),
            length_m: length,
            radius_m: n.radius,
            branch: branch_of[i],
            order: order_of[i],
            fitted: n.fitted,
        });
    }
    out
}

/// Taper correction per branch: a robust straight line of radius against distance along the
/// branch, through the fitted cylinders, replaces radii that are unfitted or off the line by
/// more than `taper_tolerance`; no branch starts thicker than the cylinder it grows from.
pub(super) fn taper(cyl: &mut [Cylinder], p: &QsmParams) {
    let mut by_branch: std::collections::BTreeMap<u32, Vec<usize>> =
        std::collections::BTreeMap::new();
    for (i, c) in cyl.iter().enumerate() {
        by_branch.entry(c.branch).or_default().push(i);
    }
    for (branch, ids) in &by_branch {
        // The stem is long and well sampled: its taper line is trusted more tightly.
        let tolerance = if *branch == 0 {
            p.stem_taper_tolerance
        } else {
            p.taper_tolerance
        };
        let mut s = 0.0;
        let mut along = Vec::with_capacity(ids.len());
        for &i in ids {
            s += cyl[i].length_m / 2.0;
            along.push(s);
            s += cyl[i].length_m / 2.0;
        }
        let fitted: Vec<(f64, f64)> = ids
            .iter()
            .zip(&along)
            .filter(|(i, _)| cyl[**i].fitted)
            .map(|(i, s)| (*s, cyl[*i].radius_m))
            .collect();
        let line = robust_line(&fitted);
        // The cap from the parent applies at the branch base and along it.
        let cap = cyl[ids[0]]
            .parent
            .map_or(f64::INFINITY, |pi| cyl[pi as usize].radius_m);
        for (&i, &s) in ids.iter().zip(&along) {
            let c = &mut cyl[i];
            if let Some((a, b)) = line {
                let want = (a + b * s).max(p.min_radius_m);
                if !c.fitted || (c.radius_m - want).abs() > tolerance * want {
                    c.radius_m = want;
                    c.fitted = false;
                }
            }
            c.radius_m = c.radius_m.clamp(p.min_radius_m, cap.max(p.min_radius_m));
        }
    }
}

/// Caps each branch radius by the pipe model (a branch's cross-section is in proportion to
/// the length it supports): r ≤ r_parent · √(L / L_parent), L the cylinder length at and
/// above a cylinder, with `pipe_slack` (`pipe_fitted_slack` for fitted circles). Unfitted
/// nodes take their points' spread as the radius, and in a conifer crown that spread — or a
/// circle through a needle clump — is the clump's, not the twig's; the cap keeps such nodes
/// as thin as the wood they hang from allows. Parents precede children.
pub(super) fn pipe_cap(cyl: &mut [Cylinder], params: &QsmParams) {
    let mut supported: Vec<f64> = cyl.iter().map(|c| c.length_m).collect();
    for i in (0..cyl.len()).rev() {
        if let Some(p) = cyl[i].parent {
            supported[p as usize] += supported[i];
        }
    }
    for i in 0..cyl.len() {
        let Some(p) = cyl[i].parent else { continue };
        let p = p as usize;
        if cyl[i].branch == 0 || supported[p] <= 0.0 {
            continue;
        }
        let slack = if cyl[i].fitted {
            params.pipe_fitted_slack
        } else {
            params.pipe_slack
        };
        // Never thicker than the parent, whatever the slack.
        let cap = cyl[p].radius_m * (slack * (supported[i] / supported[p]).sqrt()).min(1.0);
        cyl[i].radius_m = cyl[i].radius_m.min(cap);
    }
}

/// Least squares with Tukey reweighting; a flat line when fewer than 3 points; slope ≤ 0
/// (radii do not grow toward the tip).
fn robust_line(pts: &[(f64, f64)]) -> Option<(f64, f64)> {
    if pts.is_empty() {
        return None;
    }
    let median = |mut v: Vec<f64>| {
        let m = v.len() / 2;
        *v.select_nth_unstable_by(m, f64::total_cmp).1
    };
    if pts.len() < 3 {
        return Some((median(pts.iter().map(|p| p.1).collect()), 0.0));
    }
    let mut w = vec![1.0; pts.len()];
    let (mut a, mut b) = (median(pts.iter().map(|p| p.1).collect()), 0.0);
    for _ in 0..10 {
        let sw: f64 = w.iter().sum();
        let (mx, my) = (
            pts.iter().zip(&w).map(|(p, w)| w * p.0).sum::<f64>() / sw,
            pts.iter().zip(&w).map(|(p, w)| w * p.1).sum::<f64>() / sw,
        );
        let sxx: f64 = pts
            .iter()
            .zip(&w)
            .map(|(p, w)| w * (p.0 - mx).powi(2))
            .sum();
        let sxy: f64 = pts
            .iter()
            .zip(&w)
            .map(|(p, w)| w * (p.0 - mx) * (p.1 - my))
            .sum();
        b = if sxx > 1e-12 {
            (sxy / sxx).min(0.0)
        } else {
            0.0
        };
        a = my - b * mx;
        let res: Vec<f64> = pts.iter().map(|p| (p.1 - a - b * p.0).abs()).collect();
        // 1.4826 scales a median absolute residual to a normal σ and 4.685 is Tukey's
        // biweight constant (95 % efficiency): statistical constants, not tunables.
        let scale = (median(res.clone()) * 1.4826).max(1e-4) * 4.685;
        for (wi, r) in w.iter_mut().zip(&res) {
            let u = r / scale;
            *wi = if u < 1.0 { (1.0 - u * u).powi(2) } else { 0.0 };
        }
        if w.iter().sum::<f64>() < 1e-9 {
            break;
        }
    }
    Some((a, b))
}

/// Share of the tree's wood points on the surface of their node's cylinder (within twice the
/// fit's inlier band, or 30 % of the radius): how much of the wood the model explains.
pub(super) fn coverage(
    nodes: &[Node],
    cyl: &[Cylinder],
    points: &[[f32; 3]],
    wood: &[bool],
    inlier: f64,
) -> f64 {
    let all = wood.iter().filter(|w| **w).count();
    if all == 0 {
        return 0.0;
    }
    let on: usize = nodes
        .par_iter()
        .zip(cyl)
        .map(|(n, c)| {
            let (s, a) = (Vector3::from(c.start), Vector3::from(c.axis));
            let tol = (2.0 * inlier).max(0.3 * c.radius_m);
            n.points
                .iter()
                .filter(|&&k| wood[k as usize])
                .filter(|&&k| {
                    let q = points[k as usize];
                    let d = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - s;
                    let t = d.dot(&a).clamp(0.0, c.length_m);
                    ((d - a * t).norm() - c.radius_m).abs() <= tol
                })
                .count()
        })
        .sum();
    on as f64 / all as f64
}

/// The model of these cylinders: its volumes, lengths, branches per order and the DBH of the
/// stem cylinder spanning breast height (`breast_m` above `base`).
pub(super) fn summarise(cylinders: Vec<Cylinder>, base: f64, breast_m: f64) -> Qsm {
    let mut q = Qsm::default();
    let breast = base + breast_m;
    for c in &cylinders {
        let v = c.volume_m3();
        q.volume_m3 += v;
        if c.branch == 0 {
            q.stem_volume_m3 += v;
            q.stem_length_m += c.length_m;
            let (z0, z1) = (c.start[2], c.start[2] + c.axis[2] * c.length_m);
            if q.dbh_cm.is_none() && z0.min(z1) <= breast && z0.max(z1) > breast {
                q.dbh_cm = Some(200.0 * c.radius_m);
            }
        } else {
            q.branch_volume_m3 += v;
            q.branch_length_m += c.length_m;
        }
    }
    let mut first: std::collections::BTreeMap<u32, u32> = std::collections::BTreeMap::new();
    for c in cylinders.iter().filter(|c| c.branch > 0) {
        first.entry(c.branch).or_insert(c.order);
    }
    for order in first.values() {
        let k = *order as usize - 1;
        if q.branches_by_order.len() <= k {
            q.branches_by_order.resize(k + 1, 0);
        }
        q.branches_by_order[k] += 1;
    }
    q.cylinders = cylinders;
    q
}
