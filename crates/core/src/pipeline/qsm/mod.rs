//! Quantitative structure model of one tree from its wood points: cover patches → a patch
//! graph → geodesic distance from the stem base → level-set shells split into connected
//! components (the skeleton nodes, as in Verroust & Lazarus 2000 and the level-set QSMs) →
//! a node tree (each node's parent is where its shortest paths come from) → one cylinder per
//! node, its radius from a robust circle fit across the local axis → stem (the heaviest path
//! from the base) and branches with their order → taper correction of implausible radii.
//!
//! `params` holds the parameters, `skeleton` the patch graph and its nodes, `stem` the stem
//! following, `sections` the circle fits, `cylinders` the cylinders and their corrections,
//! `top` the completion of an unseen stem top and `qc` the model's checks.
use serde::{Deserialize, Serialize};

use crate::geometry::{Index, graph, voxel};

mod cylinders;
mod params;
mod qc;
mod sections;
mod skeleton;
mod stem;
mod top;

pub use params::QsmParams;
pub use qc::{QsmQc, QsmStatus};
pub(crate) use qc::{View, qc};
pub(crate) use top::complete_top;

use cylinders::{coverage, cylinders, pipe_cap, summarise, taper};
use sections::{centre_on_wood, fit_sections, refit_forks};
use skeleton::{merge_split_sections, prune_foliage, skeleton, stem_base, tree_graph, weigh};
use stem::choose_main;

/// One cylinder of a tree's model.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Cylinder {
    /// Its index in the model.
    pub id: u32,
    /// The cylinder it grows from (none for the stem's first).
    pub parent: Option<u32>,
    /// Start point (local frame until the pipeline turns it into world coordinates).
    pub start: [f64; 3],
    /// Unit axis direction, start → end.
    pub axis: [f64; 3],
    /// Length (m).
    pub length_m: f64,
    /// Radius (m).
    pub radius_m: f64,
    /// 0 for the stem; branches numbered from 1.
    pub branch: u32,
    /// 0 stem, 1 branches on the stem, 2 branches on those, …
    pub order: u32,
    /// Radius from a circle fit (true) or set by taper correction (false).
    pub fitted: bool,
}

impl Cylinder {
    /// Its volume (m³).
    pub fn volume_m3(&self) -> f64 {
        std::f64::consts::PI * self.radius_m * self.radius_m * self.length_m
    }
}

/// A tree's cylinder model and its totals.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Qsm {
    /// The cylinders, parents before children.
    pub cylinders: Vec<Cylinder>,
    /// Whole-tree wood volume (m³).
    pub volume_m3: f64,
    /// Stem volume, completed top included (m³).
    pub stem_volume_m3: f64,
    /// Branch volume (m³).
    pub branch_volume_m3: f64,
    /// Stem length, completed top included (m).
    pub stem_length_m: f64,
    /// Summed branch length (m).
    pub branch_length_m: f64,
    /// Branches per order, index 0 = first order.
    pub branches_by_order: Vec<usize>,
    /// Diameter of the stem cylinder at breast height above the base (cm).
    pub dbh_cm: Option<f64>,
    /// Share of the tree's wood points on the surface of their cylinder.
    #[serde(default)]
    pub coverage: Option<f64>,
    /// Stem length completed along the taper above the last section seen, up to the tree's
    /// height (m; 0 when the stem was seen to its top or ends in a fork): see `complete_top`.
    #[serde(default)]
    pub top_m: f64,
}

/// Builds the QSM of one tree; `base_z` is the ground height at the stem (local z) and
/// `stem_xy` its position, if known (roots are taken near it). The graph runs over all
/// points, so that forks the leaf/wood features miss still connect; `wood` decides which
/// nodes become cylinders (a node is dropped when it and everything above it is mostly
/// foliage) and which points the circles are fitted to.
pub fn build(
    points: &[[f32; 3]],
    wood: &[bool],
    base_z: f64,
    stem_xy: Option<[f64; 2]>,
    breast_m: f64,
    p: &QsmParams,
) -> Option<Qsm> {
    let (centres, members) = voxel::patches(points, p.patch_m);
    let (adj, piece, tree) = tree_graph(&centres, &members, wood, stem_xy, p)?;
    let (zmin, roots) = stem_base(&centres, &piece, tree, stem_xy, p.shell_m);
    let paths = graph::shortest_paths(&adj, &roots);
    let mut nodes = skeleton(&adj, &paths, &members, p.shell_m);
    if nodes.is_empty() {
        return None;
    }
    weigh(&mut nodes, wood);
    nodes = prune_foliage(nodes, wood, p.min_fit_points);
    centre_on_wood(&mut nodes, points, wood);
    nodes = choose_main(nodes, p);
    let wood_idx: Vec<u32> = (0..points.len() as u32)
        .filter(|&i| wood[i as usize])
        .collect();
    let wood_pts: Vec<[f32; 3]> = wood_idx.iter().map(|&i| points[i as usize]).collect();
    let all = Index::new(&wood_pts)?;
    fit_sections(&mut nodes, points, &wood_idx, &wood_pts, &all, p);
    let nodes = merge_split_sections(nodes);
    let mut nodes = choose_main(nodes, p);
    refit_forks(&mut nodes, points, &wood_idx, &wood_pts, &all, p);
    let base = base_z.min(zmin);
    let mut cyl = cylinders(&nodes, base);
    taper(&mut cyl, p);
    pipe_cap(&mut cyl, p);
    let coverage = coverage(&nodes, &cyl, points, wood, p.fit_inlier_m);
    let mut q = summarise(cyl, base, breast_m);
    q.coverage = Some(coverage);
    Some(q)
}

/// Stem volume between two heights of the local frame (m³).
pub fn stem_volume_between(q: &Qsm, z0: f64, z1: f64) -> f64 {
    // Integrated over height (1 cm steps, radius of the stem cylinder spanning each step), so
    // a stem path that wanders sideways inside one height band is not counted twice.
    let stem: Vec<(f64, f64, f64)> = q
        .cylinders
        .iter()
        .filter(|c| c.branch == 0)
        .map(|c| {
            let (a, b) = (c.start[2], c.start[2] + c.axis[2] * c.length_m);
            (a.min(b), a.max(b), c.radius_m)
        })
        .collect();
    let steps = ((z1 - z0) / 0.01).ceil().max(1.0) as usize;
    let dz = (z1 - z0) / steps as f64;
    (0..steps)
        .filter_map(|k| {
            let z = z0 + (k as f64 + 0.5) * dz;
            stem.iter()
                .filter(|s| s.0 <= z && s.1 >= z)
                .map(|s| s.2)
                .reduce(f64::max)
        })
        .map(|r| std::f64::consts::PI * r * r * dz)
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A straight vertical stem of 1 m cylinders from the ground, radius `r(z)` at each
    /// cylinder's middle.
    pub(super) fn stem(top: f64, r: impl Fn(f64) -> f64) -> Qsm {
        let cylinders = (0..top as u32)
            .map(|k| Cylinder {
                id: k,
                parent: k.checked_sub(1),
                start: [0.0, 0.0, k as f64],
                axis: [0.0, 0.0, 1.0],
                length_m: 1.0,
                radius_m: r(k as f64 + 0.5),
                branch: 0,
                order: 0,
                fitted: true,
            })
            .collect();
        summarise(cylinders, 0.0, 1.3)
    }
}
