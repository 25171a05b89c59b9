//! Point-level tree segmentation seeded by the detected stems (after Tao et al. 2015): a
//! voxel graph of everything above the ground, multi-source shortest paths from each stem's
//! breast-height section, and every voxel goes to the stem it is nearest to *along* the graph,
//! so interlocking crowns split where their branches meet rather than by plan distance.
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::cloud::Cloud;
use crate::geometry::Index;
use crate::geometry::graph::{self, NONE};
use crate::geometry::voxel::{self, VoxelKey};
use crate::params::check::Check;

/// Point-level tree segmentation.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct SegmentParams {
    /// Voxel edge of the plot graph that assigns points to trees (m).
    pub voxel_m: f64,
    /// Longest jump the plot graph makes across empty space (m).
    pub gap_m: f64,
    /// Points below this height above ground belong to no tree (m).
    pub min_height_m: f64,
    /// Voxels within this many voxel edges are linked.
    pub link_cells: f64,
    /// Nearest voxels (within `gap_m`) a voxel is also linked to, bridging occlusion gaps.
    pub bridge_neighbours: usize,
    /// Grow each tree from every section of its stem curve, not from breast height only (each
    /// section starting at its distance up the stem): a small tree whose crown touches a big
    /// stem cannot climb that stem into the big crown.
    pub seed_stem_curve: bool,
    /// A plot of one tree gives it every point above `min_height_m` (the `single_tree` preset).
    pub whole_cloud: bool,
    /// Keep each tree's points for export (`trees/tree_<id>.laz` from `process`).
    pub export_points: bool,
}

impl Default for SegmentParams {
    fn default() -> Self {
        SegmentParams {
            voxel_m: 0.1,
            gap_m: 0.3,
            min_height_m: 0.2,
            link_cells: 1.8,
            bridge_neighbours: 8,
            seed_stem_curve: true,
            whole_cloud: false,
            export_points: false,
        }
    }
}

impl SegmentParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("segment.voxel_m", self.voxel_m, 0.01, 2.0);
        c.range("segment.gap_m", self.gap_m, 0.0, 5.0);
        c.range("segment.min_height_m", self.min_height_m, 0.0, 10.0);
        c.range("segment.link_cells", self.link_cells, 1.0, 5.0);
        c.count("segment.bridge_neighbours", self.bridge_neighbours, 0, 64);
    }
}

/// A piece of a tree's stem the tree grows from: its tree (index), the local x, y, z of a
/// stem section's centre, the section's radius (m), and how far along the stem it lies from
/// breast height (m) — the graph distance a path up the stem would have reached it with.
#[derive(Clone, Copy, Debug)]
pub struct Seed {
    pub tree: u32,
    pub along_m: f64,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub radius: f64,
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct SegmentMetrics {
    pub voxels: usize,
    pub assigned_points: usize,
    pub unassigned_points: usize,
}

/// Tree index (`Seed::tree`) per point, `NONE` for ground and unassigned points.
pub fn segment(
    cloud: &Cloud,
    hag: &[f32],
    seeds: &[Seed],
    p: &SegmentParams,
) -> (Vec<u32>, SegmentMetrics) {
    let cell = p.voxel_m;
    let above: Vec<u32> = (0..cloud.len() as u32)
        .filter(|&i| hag[i as usize] as f64 >= p.min_height_m)
        .collect();
    let mut keyed: Vec<(u64, u32)> = above
        .par_iter()
        .map(|&i| (VoxelKey::of_f32(&cloud.xyz[i as usize], cell).0, i))
        .collect();
    keyed.par_sort_unstable();
    let groups: Vec<&[(u64, u32)]> = voxel::runs(&keyed).collect();
    let centres: Vec<[f32; 3]> = groups
        .par_iter()
        .map(|g| voxel::centroid(&cloud.xyz, g))
        .collect();
    let mut labels = vec![NONE; cloud.len()];
    let Some(index) = Index::new(&centres) else {
        return (labels, SegmentMetrics::default());
    };
    let adj = graph::neighbours(
        &centres,
        &index,
        (p.link_cells * cell) as f32,
        p.bridge_neighbours,
        p.gap_m as f32,
    );
    let sources: Vec<(u32, u32, f32)> = seeds
        .iter()
        .flat_map(|s| {
            let reach = s.radius + 1.5 * cell;
            index
                .within(&[s.x as f32, s.y as f32, s.z as f32], reach as f32)
                .into_iter()
                .map(move |v| (v, s.tree, s.along_m as f32))
        })
        .collect();
    let paths = graph::shortest_paths_from(&adj, &sources);
    let mut assigned = 0;
    for (g, &l) in groups.iter().zip(&paths.label) {
        if l != NONE {
            for (_, i) in g.iter() {
                labels[*i as usize] = l;
            }
            assigned += g.len();
        }
    }
    (
        labels,
        SegmentMetrics {
            voxels: centres.len(),
            assigned_points: assigned,
            unassigned_points: above.len() - assigned,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_touching_trees_split_along_their_branches() {
        // Two vertical stems 2 m apart, each with a branch reaching 1.2 m toward the other
        // (the tips overlap in plan): every branch point must go to its own stem.
        let mut pts = Vec::new();
        let mut truth = Vec::new();
        for (tree, x0, dir, top) in [(0u32, 0.0f64, 1.0f64, 4.0f64), (1, 2.0, -1.0, 4.3)] {
            let mut z = 0.0;
            while z < top {
                for a in 0..12 {
                    let t = a as f64 * std::f64::consts::TAU / 12.0;
                    pts.push([x0 + 0.1 * t.cos(), 0.1 * t.sin(), z]);
                    truth.push(tree);
                }
                z += 0.02;
            }
            for k in 0..60 {
                pts.push([x0 + dir * k as f64 * 0.02, 0.0, top]);
                truth.push(tree);
            }
        }
        let cloud = Cloud::from_world(&pts, 0);
        let hag: Vec<f32> = cloud.xyz.iter().map(|q| q[2]).collect();
        let o = cloud.origin;
        let seeds = [
            Seed {
                tree: 0,
                along_m: 0.0,
                x: -o[0],
                y: -o[1],
                z: 1.3 - o[2],
                radius: 0.1,
            },
            Seed {
                tree: 1,
                along_m: 0.0,
                x: 2.0 - o[0],
                y: -o[1],
                z: 1.3 - o[2],
                radius: 0.1,
            },
        ];
        let (labels, m) = segment(
            &cloud,
            &hag,
            &seeds,
            &SegmentParams {
                voxel_m: 0.05,
                ..Default::default()
            },
        );
        assert_eq!(m.unassigned_points, 0);
        for (i, p) in pts.iter().enumerate().filter(|(_, p)| p[2] >= 0.2) {
            assert_eq!(labels[i], truth[i], "{p:?}");
        }
    }
}
