//! The sections' circles: each node's points narrowed to its wood, a disc of wood points
//! across its local axis, a robust circle fit trusted only with enough arc and small
//! residuals (the points' spread stands in otherwise), and the refit of sections at forks.
use nalgebra::Vector3;
use rayon::prelude::*;

use super::QsmParams;
use super::skeleton::{Node, axis};
use crate::geometry::Index;
use crate::geometry::circle::{self, RobustOpts};
use crate::geometry::graph::NONE;

/// A fitted section: its centre and radius.
type Section = (Vector3<f64>, f64);

/// Narrows each node to its wood points (when it has any) and sets its centre to their
/// centroid and its radius to their spread.
pub(super) fn centre_on_wood(nodes: &mut [Node], points: &[[f32; 3]], wood: &[bool]) {
    let xyz = |i: u32| {
        let q = points[i as usize];
        Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)
    };
    for n in nodes.iter_mut() {
        let own: Vec<u32> = n
            .points
            .iter()
            .copied()
            .filter(|&k| wood[k as usize])
            .collect();
        if !own.is_empty() {
            n.points = own;
        }
        n.centre = n.points.iter().map(|&i| xyz(i)).sum::<Vector3<f64>>() / n.points.len() as f64;
        // The spread stands for the radius until (and unless) a circle is fitted.
        n.radius = spread(
            &n.points.iter().map(|&k| xyz(k)).collect::<Vec<_>>(),
            n.centre,
        );
    }
}

/// Fits each node's circle to the disc of wood points (`wood_idx` into `points`, their
/// coordinates `wood_pts`, indexed by `index`) across its axis.
pub(super) fn fit_sections(
    nodes: &mut [Node],
    points: &[[f32; 3]],
    wood_idx: &[u32],
    wood_pts: &[[f32; 3]],
    index: &Index,
    p: &QsmParams,
) {
    let xyz = |i: u32| {
        let q = points[i as usize];
        Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)
    };
    let axes: Vec<Vector3<f64>> = (0..nodes.len()).map(|i| axis(nodes, i)).collect();
    let fits: Vec<Option<(Vector3<f64>, f64)>> = nodes
        .par_iter()
        .zip(&axes)
        .enumerate()
        .map(|(i, (n, a))| {
            let own: Vec<Vector3<f64>> = n.points.iter().map(|&k| xyz(k)).collect();
            let d: Vec<Vector3<f64>> = disc(wood_pts, index, &own, n.centre, a, p.shell_m / 2.0)
                .iter()
                .map(|&k| xyz(wood_idx[k as usize]))
                .collect();
            fit_section(&d, n.centre, a, p, i as u64)
        })
        .collect();
    // A node without a trusted circle keeps the spread of its points as its radius.
    for (n, f) in nodes.iter_mut().zip(fits) {
        if let Some((c, r)) = f {
            n.centre = c;
            n.radius = r;
            n.fitted = true;
        }
    }
}

/// Refits the sections next to a fork without the points of nodes centred outside the
/// section (the side branch's base, which the first fit's disc also held and which widens
/// the circle); pieces of the same section (far-side arcs) are centred inside and stay.
pub(super) fn refit_forks(
    nodes: &mut [Node],
    points: &[[f32; 3]],
    wood_idx: &[u32],
    wood_pts: &[[f32; 3]],
    index: &Index,
    p: &QsmParams,
) {
    let mut node_of = vec![NONE; points.len()];
    let mut children = vec![0usize; nodes.len()];
    for (i, n) in nodes.iter().enumerate() {
        for &k in &n.points {
            node_of[k as usize] = i as u32;
        }
        if n.parent != NONE {
            children[n.parent as usize] += 1;
        }
    }
    let forked = |i: usize| {
        children[i] > 1 || (nodes[i].parent != NONE && children[nodes[i].parent as usize] > 1)
    };
    let targets: Vec<usize> = (0..nodes.len()).filter(|&i| forked(i)).collect();
    let xyz = |i: u32| {
        let q = points[i as usize];
        Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)
    };
    let fits: Vec<(usize, Option<Section>)> = targets
        .par_iter()
        .map(|&i| {
            let n = &nodes[i];
            let a = axis(nodes, i);
            let inside = |m: u32| {
                m == NONE || m as usize == i || {
                    let d = nodes[m as usize].centre - n.centre;
                    (d - a * d.dot(&a)).norm() < 0.7 * n.radius
                }
            };
            let own: Vec<Vector3<f64>> = n.points.iter().map(|&k| xyz(k)).collect();
            let d: Vec<Vector3<f64>> = disc(wood_pts, index, &own, n.centre, &a, p.shell_m / 2.0)
                .into_iter()
                .map(|k| wood_idx[k as usize])
                .filter(|&k| inside(node_of[k as usize]))
                .map(xyz)
                .collect();
            (i, fit_section(&d, n.centre, &a, p, i as u64))
        })
        .collect();
    // Dropping a branch base can only narrow a true section; a wider or new circle from the
    // thinned disc is not trusted over the first fit.
    for (i, f) in fits {
        if let Some((c, r)) = f.filter(|f| nodes[i].fitted && f.1 < nodes[i].radius) {
            nodes[i].centre = c;
            nodes[i].radius = r;
        }
    }
}

/// The points of a disc of half-height `half` across the axis at `c`, wide enough to reach the
/// far side of the section: a one-sided scan puts the node's centroid near the visible bark,
/// and sparse far-side points are often reached by another shell or none (the geodesic path
/// around a stem is long), yet they are what pins a circle's radius.
fn disc(
    points: &[[f32; 3]],
    index: &Index,
    own: &[Vector3<f64>],
    c: Vector3<f64>,
    a: &Vector3<f64>,
    half: f64,
) -> Vec<u32> {
    let r0 = own
        .iter()
        .map(|q| (q - c - a * (q - c).dot(a)).norm())
        .fold(0.0, f64::max);
    let reach = 2.0 * r0 + 0.02;
    let mut ids: Vec<u32> = index
        .within(
            &[c.x as f32, c.y as f32, c.z as f32],
            (reach * reach + half * half).sqrt() as f32,
        )
        .into_iter()
        .filter(|&k| {
            let q = points[k as usize];
            let d = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64) - c;
            let along = d.dot(a);
            along.abs() <= half && (d - a * along).norm() <= reach
        })
        .collect();
    ids.sort_unstable();
    ids
}

/// Circle across the axis; accepted only with enough arc and small residuals.
fn fit_section(
    pts: &[Vector3<f64>],
    c0: Vector3<f64>,
    a: &Vector3<f64>,
    p: &QsmParams,
    seed: u64,
) -> Option<(Vector3<f64>, f64)> {
    if pts.len() < p.min_fit_points {
        return None;
    }
    let (u, v) = crate::geometry::basis(a);
    let flat: Vec<[f64; 2]> = pts
        .iter()
        .map(|q| [(q - c0).dot(&u), (q - c0).dot(&v)])
        .collect();
    let extent = flat.iter().map(|f| f[0].hypot(f[1])).fold(0.0, f64::max);
    let o = RobustOpts {
        iterations: 150,
        inlier_m: p.fit_inlier_m,
        r_min: p.min_radius_m,
        r_max: (2.0 * extent).max(p.min_radius_m * 2.0),
        seed,
    };
    let f = circle::robust(&flat, &o)?;
    let ok = f.arc_deg >= p.min_arc_deg
        && f.rmse <= p.max_rmse_frac * f.circle.r
        && (f.circle.cx.hypot(f.circle.cy)) <= 2.0 * f.circle.r;
    ok.then(|| (c0 + f.circle.cx * u + f.circle.cy * v, f.circle.r))
}

/// Median distance to the centroid across the axis: the radius fallback for sparse nodes.
fn spread(pts: &[Vector3<f64>], c: Vector3<f64>) -> f64 {
    let mut d: Vec<f64> = pts.iter().map(|q| (q - c).xy().norm()).collect();
    if d.is_empty() {
        return 0.0;
    }
    let mid = d.len() / 2;
    *d.select_nth_unstable_by(mid, f64::total_cmp).1
}
