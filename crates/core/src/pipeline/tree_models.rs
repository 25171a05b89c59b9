//! Whole trees: point-level segmentation seeded by the stems, leaf/wood separation and a
//! cylinder model per tree. A tree whose model fails (or panics) just has none.
use rayon::prelude::*;
use serde::Serialize;

use super::height::TreeHeight;
use super::segment::{self, SegmentMetrics, SegmentParams};
use super::stage::StageMetrics;
use super::stage::{Merge, Scope, Spec, Stage};
use super::{biomass, dbh, leafwood, qsm};
use crate::cloud::Cloud;
use crate::geometry::graph::NONE;
use crate::params::Params;

/// Metrics of the tree-model stage.
#[derive(Clone, Debug, Default, Serialize)]
pub struct TreeModelMetrics {
    pub enabled: bool,
    /// Point spacing the patch and feature sizes were scaled to (m).
    pub spacing_m: f64,
    /// Median over trees of the bark noise (breast-height fit RMSE) the sizes were scaled to (m).
    pub noise_m: f64,
    pub wood_points: usize,
    /// Wood patches the leaf/wood piece test made foliage (single flat leaves).
    pub leaf_patches: usize,
    pub models: usize,
    pub failed: usize,
}

impl StageMetrics for TreeModelMetrics {
    fn points_out(&self) -> usize {
        self.models
    }
}

impl StageMetrics for SegmentMetrics {
    fn points_out(&self) -> usize {
        self.assigned_points
    }
}

/// Each stem's tree as point indices: the plot segmented by the detected stems.
/// Not run when nothing needs it (neither the tree models nor heights from own points).
pub(crate) fn segment_trees(
    cloud: &Cloud,
    hag: &[f32],
    stems: &[dbh::Stem],
    p: &Params,
) -> (Vec<Vec<u32>>, SegmentMetrics) {
    let needed = p.qsm.enabled || p.height.from_own_points || p.segment.export_points;
    if stems.is_empty() || !needed {
        return (Vec::new(), SegmentMetrics::default());
    }
    let (labels, sm) = labels(cloud, hag, stems, p.dbh.height_m, &p.segment);
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); stems.len()];
    for (i, l) in labels.iter().enumerate() {
        if let Some(m) = members.get_mut(*l as usize) {
            m.push(i as u32);
        }
    }
    (members, sm)
}

/// Each tree's model and, when the tree clouds are exported, its wood/leaf label per point
/// (in `members` order; empty otherwise).
pub struct Models {
    /// One per stem.
    pub trees: Vec<TreeModel>,
    /// One per stem when `segment.export_points`, else none.
    pub wood: Vec<Vec<bool>>,
}

/// What the chain knows of one tree's wood volume once its model is judged.
pub struct TreeModel {
    /// The cylinder model, its stem completed up to the tree's height; `None` where it failed
    /// or its QC failed it.
    pub qsm: Option<qsm::Qsm>,
    /// The model's QC; `None` when tree models are off.
    pub qc: Option<qsm::QsmQc>,
    /// Stem volume (m³): the model's stem where it reaches `qsm.qc_min_stem_length_frac` of
    /// the tree's height, else the taper curve's to the tree's height, else the model's stem.
    pub stem_volume_m3: Option<f64>,
    /// Whether `stem_volume_m3` is the model's (else the taper curve's).
    pub stem_from_model: bool,
}

/// How the scan saw a tree, for its model's QC.
fn view(s: &dbh::Stem, h: &TreeHeight) -> qsm::View {
    use crate::pipeline::flag::Flag;
    let doubted = [Flag::TopUnseen, Flag::TopHidden, Flag::TopOccluded];
    qsm::View {
        arc_deg: s.dbh.arc_deg,
        top_seen: !h.flags.iter().any(|f| doubted.contains(f)),
    }
}

/// Each model completed to its tree's height and judged: QC, usable or not, and which stem
/// volume the tree reports (`built`, `stems` and `heights` are in stem order).
fn judged(
    built: Vec<Option<qsm::Qsm>>,
    stems: &[dbh::Stem],
    heights: &[TreeHeight],
    p: &Params,
) -> Vec<TreeModel> {
    let q = &p.qsm;
    let judge = |(mut model, (s, h)): (Option<qsm::Qsm>, (&dbh::Stem, &TreeHeight))| {
        if let Some(m) = model.as_mut() {
            qsm::complete_top(m, s.z_ground, s.z_ground + h.m, p.dbh.height_m, q);
        }
        let qc = q
            .enabled
            .then(|| qsm::qc(model.as_ref(), s.dbh.diameter_cm, h.m, view(s, h), q));
        let usable = qc
            .as_ref()
            .is_some_and(|c| c.status != qsm::QsmStatus::Failed);
        let model = model.filter(|_| usable);
        let reaches = qc
            .as_ref()
            .and_then(|c| c.stem_length_ratio)
            .is_some_and(|r| r >= q.qc_min_stem_length_frac);
        let curve: Vec<(f64, f64)> = s
            .curve
            .iter()
            .zip(&s.taper)
            .map(|(c, t)| (c.height_m, t.0))
            .collect();
        let own = model.as_ref().map(|m| m.stem_volume_m3);
        let (stem_volume_m3, stem_from_model) = match own.filter(|_| reaches) {
            Some(v) => (Some(v), true),
            None => match biomass::curve_volume(&curve, h.m) {
                Some(v) => (Some(v), false),
                None => (own, own.is_some()),
            },
        };
        TreeModel {
            qsm: model,
            qc,
            stem_volume_m3,
            stem_from_model,
        }
    };
    built
        .into_iter()
        .zip(stems.iter().zip(heights))
        .map(judge)
        .collect()
}

/// Separates wood in each tree and models it (one model per stem, `None` where it failed);
/// `spacing` is the scan's point spacing (m) the sizes are scaled to.
pub fn models(
    cloud: &Cloud,
    stems: &[dbh::Stem],
    members: &[Vec<u32>],
    heights: &[TreeHeight],
    spacing: f64,
    p: &Params,
) -> (Models, TreeModelMetrics) {
    if !p.qsm.enabled || members.len() != stems.len() {
        let none = stems.iter().map(|_| None).collect();
        let trees = judged(none, stems, heights, p);
        let wood = Vec::new();
        return (Models { trees, wood }, TreeModelMetrics::default());
    }
    let keep_wood = p.segment.export_points;
    let breast = p.dbh.height_m;
    let noise = |s: &dbh::Stem| (s.dbh.rmse_cm / 100.0).max(0.0);
    let built: Vec<(Option<qsm::Qsm>, leafwood::WoodMetrics, Vec<bool>)> = stems
        .par_iter()
        .zip(members)
        .map(|(s, ids)| {
            let pts: Vec<[f32; 3]> = ids.iter().map(|&i| cloud.xyz[i as usize]).collect();
            let lw = if p.qsm.adapt_to_scan {
                p.leafwood.adapted(spacing, noise(s))
            } else {
                p.leafwood.clone()
            };
            let qp = p.qsm.adapted(spacing, noise(s));
            let (wood, wm) = leafwood::wood_mask(&pts, &lw);
            let q = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                qsm::build(&pts, &wood, s.z_ground, Some([s.x, s.y]), breast, &qp)
            }))
            .ok()
            .flatten();
            (q, wm, if keep_wood { wood } else { Vec::new() })
        })
        .collect();
    let failed = built.iter().filter(|b| b.0.is_none()).count();
    let mut noises: Vec<f64> = stems.iter().map(noise).collect();
    noises.sort_by(f64::total_cmp);
    let m = TreeModelMetrics {
        enabled: true,
        spacing_m: spacing,
        noise_m: noises.get(noises.len() / 2).copied().unwrap_or(0.0),
        wood_points: built.iter().map(|b| b.1.wood_points).sum(),
        leaf_patches: built.iter().map(|b| b.1.leaf_patches).sum(),
        models: built.len() - failed,
        failed,
    };
    let (mut qsm, mut wood) = (Vec::with_capacity(built.len()), Vec::new());
    for (q, _, w) in built {
        qsm.push(q);
        if keep_wood {
            wood.push(w);
        }
    }
    let trees = judged(qsm, stems, heights, p);
    (Models { trees, wood }, m)
}

/// Where tree `k` grows from: its breast-height section, and with `along` every section of
/// its stem curve as well, each at its distance from the breast-height centre.
fn seeds(k: u32, s: &dbh::Stem, breast: f64, along: bool) -> Vec<segment::Seed> {
    let at = |x: f64, y: f64, h: f64, d_cm: f64| segment::Seed {
        tree: k,
        along_m: (x - s.x).hypot(y - s.y).hypot(h - breast),
        x,
        y,
        z: s.z_ground + h,
        radius: d_cm / 200.0,
    };
    let mut out = vec![at(s.x, s.y, breast, s.dbh.diameter_cm)];
    if along {
        out.extend(
            s.curve
                .iter()
                .map(|c| at(c.x, c.y, c.height_m, c.diameter_cm)),
        );
    }
    out
}

/// Tree index per point: graph segmentation, or the whole cloud for a plot of one tree.
fn labels(
    cloud: &Cloud,
    hag: &[f32],
    stems: &[dbh::Stem],
    breast: f64,
    p: &SegmentParams,
) -> (Vec<u32>, SegmentMetrics) {
    if p.whole_cloud && stems.len() == 1 {
        let labels: Vec<u32> = hag
            .iter()
            .map(|h| if *h as f64 >= p.min_height_m { 0 } else { NONE })
            .collect();
        let n = labels.iter().filter(|l| **l == 0).count();
        return (
            labels,
            SegmentMetrics {
                voxels: 0,
                assigned_points: n,
                unassigned_points: 0,
            },
        );
    }
    let seeds: Vec<segment::Seed> = stems
        .iter()
        .enumerate()
        .flat_map(|(k, s)| seeds(k as u32, s, breast, p.seed_stem_curve))
        .collect();
    segment::segment(cloud, hag, &seeds, p)
}

/// The segmentation stage: the plot's points shared out among the detected stems.
pub struct SegmentStage;

impl Stage for SegmentStage {
    const SPEC: Spec = Spec {
        name: "segment",
        scope: Scope::Tile,
        share: 0.05,
        output: "each tree's points",
        merge: Merge::ByStem,
    };
    /// The whole tree: whether anything needs the segmentation is the QSM's, the height's and
    /// the export's say; the seeds sit at `dbh.height_m`.
    type Params<'a> = &'a Params;
    /// The cloud, its heights above ground and the stems.
    type Input<'a> = (&'a Cloud, &'a [f32], &'a [dbh::Stem]);
    type Output = Vec<Vec<u32>>;
    type Metrics = SegmentMetrics;
    fn run(
        (cloud, hag, stems): Self::Input<'_>,
        p: &Params,
    ) -> crate::error::Result<(Vec<Vec<u32>>, SegmentMetrics)> {
        Ok(segment_trees(cloud, hag, stems, p))
    }
}

/// The tree-model stage: leaf/wood separation and a cylinder model (QSM) per tree.
pub struct QsmStage;

impl Stage for QsmStage {
    const SPEC: Spec = Spec {
        name: "qsm",
        scope: Scope::Tile,
        share: 0.05,
        output: "a cylinder model per tree completed to its height, its QC, the stem volume, wood points",
        merge: Merge::ByStem,
    };
    /// The whole tree: `qsm`, `leafwood` and `segment` (export).
    type Params<'a> = &'a Params;
    /// The cloud, the stems, each tree's points, the trees' heights and the stem slice's
    /// point spacing.
    type Input<'a> = (
        &'a Cloud,
        &'a [dbh::Stem],
        &'a [Vec<u32>],
        &'a [TreeHeight],
        f64,
    );
    type Output = Models;
    type Metrics = TreeModelMetrics;
    fn run(
        (cloud, stems, members, heights, spacing): Self::Input<'_>,
        p: &Params,
    ) -> crate::error::Result<(Models, TreeModelMetrics)> {
        Ok(models(cloud, stems, members, heights, spacing, p))
    }
}
