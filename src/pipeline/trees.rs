//! Whole trees: point-level segmentation seeded by the stems, leaf/wood separation and a
//! cylinder model per tree. A tree whose model fails (or panics) just has none.
use std::time::Instant;

use rayon::prelude::*;
use serde::Serialize;

use super::runner::StageMetrics;
use super::segment::{self, SegmentMetrics, SegmentParams};
use super::{dbh, leafwood, qsm};
use crate::cloud::Cloud;
use crate::geometry::graph::NONE;
use crate::params::Params;

/// Metrics of the tree-model stage.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TreeModelMetrics {
    pub enabled: bool,
    pub segmentation: SegmentMetrics,
    pub segmentation_s: f64,
    pub models_s: f64,
    pub wood_points: usize,
    pub models: usize,
    pub failed: usize,
}

impl StageMetrics for TreeModelMetrics {
    fn points_out(&self) -> usize {
        self.models
    }
}

/// The models (one per stem, `None` where it failed) and each tree's point indices.
pub type Models = (Vec<Option<qsm::Qsm>>, Vec<Vec<u32>>);

/// Segments the plot by the detected stems, separates wood, and models each tree.
pub fn models(cloud: &Cloud, hag: &[f32], stems: &[dbh::Stem], p: &Params) -> (Models, TreeModelMetrics) {
    if !p.qsm.enabled {
        return ((stems.iter().map(|_| None).collect(), Vec::new()), TreeModelMetrics::default());
    }
    let t = Instant::now();
    let breast = p.dbh.height_m;
    let (labels, sm) = labels(cloud, hag, stems, breast, &p.segment);
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); stems.len()];
    for (i, l) in labels.iter().enumerate() {
        if let Some(m) = members.get_mut(*l as usize) {
            m.push(i as u32);
        }
    }
    drop(labels);
    let segment_s = t.elapsed().as_secs_f64();
    let built: Vec<(Option<qsm::Qsm>, usize)> = stems
        .par_iter()
        .zip(&members)
        .map(|(s, ids)| {
            let pts: Vec<[f32; 3]> = ids.iter().map(|&i| cloud.xyz[i as usize]).collect();
            let (wood, wm) = leafwood::wood_mask(&pts, &p.leafwood);
            let q = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| qsm::build(&pts, &wood, s.z_ground, Some([s.x, s.y]), breast, &p.qsm))).ok().flatten();
            (q, wm.wood_points)
        })
        .collect();
    let failed = built.iter().filter(|b| b.0.is_none()).count();
    let m = TreeModelMetrics {
        enabled: true,
        segmentation: sm,
        segmentation_s: segment_s,
        models_s: t.elapsed().as_secs_f64() - segment_s,
        wood_points: built.iter().map(|b| b.1).sum(),
        models: built.len() - failed,
        failed,
    };
    let members = if p.segment.export_points { members } else { Vec::new() };
    ((built.into_iter().map(|b| b.0).collect(), members), m)
}

/// Tree index per point: graph segmentation, or the whole cloud for a plot of one tree.
fn labels(cloud: &Cloud, hag: &[f32], stems: &[dbh::Stem], breast: f64, p: &SegmentParams) -> (Vec<u32>, SegmentMetrics) {
    if p.whole_cloud && stems.len() == 1 {
        let labels: Vec<u32> = hag.iter().map(|h| if *h as f64 >= p.min_height_m { 0 } else { NONE }).collect();
        let n = labels.iter().filter(|l| **l == 0).count();
        return (labels, SegmentMetrics { voxels: 0, assigned_points: n, unassigned_points: 0 });
    }
    let seeds: Vec<segment::Seed> = stems.iter().map(|s| segment::Seed { x: s.x, y: s.y, z: s.z_ground + breast, radius: s.dbh.diameter_cm / 200.0 }).collect();
    segment::segment(cloud, hag, &seeds, p)
}
