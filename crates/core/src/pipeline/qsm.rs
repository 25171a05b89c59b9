//! Quantitative structure model of one tree from its wood points: cover patches → a patch
//! graph → geodesic distance from the stem base → level-set shells split into connected
//! components (the skeleton nodes, as in Verroust & Lazarus 2000 and the level-set QSMs) →
//! a node tree (each node's parent is where its shortest paths come from) → one cylinder per
//! node, its radius from a robust circle fit across the local axis → stem (the heaviest path
//! from the base) and branches with their order → taper correction of implausible radii.
use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::circle::{self, RobustOpts};
use crate::geometry::graph::{self, NONE};
use crate::geometry::{Index, Shape, voxel};
use crate::params::check::Check;

/// The cylinder model (QSM).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct QsmParams {
    /// Build segmentation, wood masks and QSMs at all (they cost more than the stem map).
    pub enabled: bool,
    /// Scale the patch, shell, gap and fit sizes (here and in `leafwood`) up to the scan's
    /// point spacing and each tree's bark noise (its breast-height fit RMSE), so that sparse
    /// or noisy scans (handheld, quick TLS) still give patches with neighbours and surfaces
    /// that read as wood; the defaults are the floor.
    pub adapt_to_scan: bool,
    /// Cover patch (voxel) edge of the QSM graph (m).
    pub patch_m: f64,
    /// Longest gap the QSM graph bridges within a tree (m).
    pub max_gap_m: f64,
    /// Patches within this many patch edges are linked.
    pub link_patches: f64,
    /// Nearest patches (within `max_gap_m`) a patch is also linked to.
    pub bridge_neighbours: usize,
    /// Pieces of the tree cut off by a longer gap than that, up to this long, join the model
    /// through their nearest patch: occlusion by the lower crown cuts the upper stem of a
    /// conifer into such pieces (m).
    pub bridge_gap_m: f64,
    /// Width of the geodesic shells whose pieces become cylinders (m): the cylinder length.
    pub shell_m: f64,
    /// Points a shell piece needs for a circle fit; fewer take the taper line.
    pub min_fit_points: usize,
    /// Inlier half-width of the cylinder circle fits (m).
    pub fit_inlier_m: f64,
    /// Arc a circle fit must cover to be trusted (degrees).
    pub min_arc_deg: f64,
    /// A circle fit is trusted only with an RMSE below this fraction of its radius.
    pub max_rmse_frac: f64,
    /// Smallest cylinder radius (m): twigs are thinner than the scan can resolve.
    pub min_radius_m: f64,
    /// A branch radius further than this fraction from its branch's taper line is replaced.
    pub taper_tolerance: f64,
    /// The same on the stem (long and well sampled, so trusted more tightly).
    pub stem_taper_tolerance: f64,
    /// QC: a model whose stem is shorter than this fraction of the tree height is `partial`
    /// (the stem was lost in the crown), below half of it `failed`.
    pub qc_min_stem_length_frac: f64,
    /// QC: a model whose cylinders have fewer than this share of the tree's wood points on
    /// their surface explains too little of the wood: `partial`.
    pub qc_min_coverage: f64,
    /// QC: where the stem's unseen top was completed along its taper, a completed part
    /// holding more than this share of the stem volume makes the model `partial`.
    pub qc_max_completed_top_share: f64,
    /// QC: a stem longer than this fraction of the tree height wandered into branches.
    pub qc_max_stem_length_frac: f64,
    /// QC: branch volume above this multiple of the stem volume is implausible (foliage or
    /// noise modelled as wood): `partial`, the whole-tree volume is not used.
    pub qc_max_branch_stem_ratio: f64,
    /// QC: the model's DBH further than this fraction from the breast-height fit is `partial`,
    /// twice as far `failed`.
    pub qc_max_dbh_diff_frac: f64,
    /// QC: stem cylinders with a fitted radius (not set by taper), as a share of the stem
    /// length, below which the stem is `partial`.
    pub qc_min_fitted_stem_share: f64,
}

impl Default for QsmParams {
    fn default() -> Self {
        QsmParams {
            enabled: true,
            adapt_to_scan: true,
            patch_m: 0.02,
            max_gap_m: 0.15,
            link_patches: 1.8,
            bridge_neighbours: 6,
            bridge_gap_m: 1.0,
            shell_m: 0.08,
            min_fit_points: 12,
            fit_inlier_m: 0.01,
            min_arc_deg: 120.0,
            max_rmse_frac: 0.3,
            min_radius_m: 0.003,
            taper_tolerance: 0.35,
            stem_taper_tolerance: 0.35 / 3.0,
            qc_min_stem_length_frac: 0.8,
            qc_min_coverage: 0.4,
            qc_max_completed_top_share: 0.1,
            qc_max_stem_length_frac: 1.15,
            qc_max_branch_stem_ratio: 1.5,
            qc_max_dbh_diff_frac: 0.1,
            qc_min_fitted_stem_share: 0.3,
        }
    }
}

impl QsmParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("qsm.patch_m", self.patch_m, 0.002, 0.5);
        c.range("qsm.max_gap_m", self.max_gap_m, 0.0, 2.0);
        c.range("qsm.link_patches", self.link_patches, 1.0, 5.0);
        c.count("qsm.bridge_neighbours", self.bridge_neighbours, 0, 64);
        c.range("qsm.bridge_gap_m", self.bridge_gap_m, 0.0, 5.0);
        c.range("qsm.shell_m", self.shell_m, 0.01, 2.0);
        c.count("qsm.min_fit_points", self.min_fit_points, 3, 100_000);
        c.range("qsm.fit_inlier_m", self.fit_inlier_m, 0.0005, 0.2);
        c.range("qsm.min_arc_deg", self.min_arc_deg, 0.0, 360.0);
        c.range("qsm.max_rmse_frac", self.max_rmse_frac, 0.0, 1.0);
        c.range("qsm.min_radius_m", self.min_radius_m, 0.0, 0.5);
        c.range("qsm.taper_tolerance", self.taper_tolerance, 0.0, 5.0);
        c.range(
            "qsm.stem_taper_tolerance",
            self.stem_taper_tolerance,
            0.0,
            5.0,
        );
        c.range(
            "qsm.qc_min_stem_length_frac",
            self.qc_min_stem_length_frac,
            0.0,
            1.0,
        );
        c.range("qsm.qc_min_coverage", self.qc_min_coverage, 0.0, 1.0);
        c.range(
            "qsm.qc_max_completed_top_share",
            self.qc_max_completed_top_share,
            0.0,
            1.0,
        );
        c.range(
            "qsm.qc_max_stem_length_frac",
            self.qc_max_stem_length_frac,
            1.0,
            5.0,
        );
        c.range(
            "qsm.qc_max_branch_stem_ratio",
            self.qc_max_branch_stem_ratio,
            0.0,
            100.0,
        );
        c.range(
            "qsm.qc_max_dbh_diff_frac",
            self.qc_max_dbh_diff_frac,
            0.0,
            1.0,
        );
        c.range(
            "qsm.qc_min_fitted_stem_share",
            self.qc_min_fitted_stem_share,
            0.0,
            1.0,
        );
    }
}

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

impl QsmParams {
    /// These parameters scaled to a scan of point spacing `spacing` and bark noise `noise`
    /// (both m): links must reach the next point, a shell must hold a few rings of points
    /// for its circle, and the circle's inlier band must hold the noise.
    pub(crate) fn adapted(&self, spacing: f64, noise: f64) -> QsmParams {
        if !self.adapt_to_scan {
            return self.clone();
        }
        QsmParams {
            patch_m: self.patch_m.max(spacing),
            max_gap_m: self.max_gap_m.max(3.0 * spacing),
            shell_m: self.shell_m.max(3.0 * spacing),
            fit_inlier_m: self.fit_inlier_m.max(1.5 * noise),
            ..self.clone()
        }
    }
}

/// Whether a tree's cylinder model can be used.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum QsmStatus {
    /// Every check passed: the whole-tree volume can carry the biomass.
    Ok,
    /// The stem is usable but something else is not (see the reason): the whole-tree volume
    /// is reported for inspection, not used.
    Partial,
    /// No usable model: its volumes are null.
    Failed,
}

impl QsmStatus {
    /// The name used in CSV.
    pub fn as_str(&self) -> &'static str {
        match self {
            QsmStatus::Ok => "ok",
            QsmStatus::Partial => "partial",
            QsmStatus::Failed => "failed",
        }
    }
}

/// The QC of one tree's model against the tree's own measurements.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct QsmQc {
    pub status: QsmStatus,
    /// Every check that did not pass, `; `-joined.
    pub reason: Option<String>,
    /// Branch volume / stem volume.
    pub branch_stem_ratio: Option<f64>,
    /// Stem length / tree height.
    pub stem_length_ratio: Option<f64>,
}

/// Checks a model against the tree's breast-height diameter (cm) and height (m).
pub(crate) fn qc(model: Option<&Qsm>, dbh_cm: f64, height_m: f64, p: &QsmParams) -> QsmQc {
    let failed = |why: &str| QsmQc {
        status: QsmStatus::Failed,
        reason: Some(why.to_string()),
        branch_stem_ratio: None,
        stem_length_ratio: None,
    };
    let Some(q) = model else {
        return failed("no model: the tree's wood points did not form a connected graph");
    };
    if q.cylinders.is_empty() || q.stem_volume_m3 <= 0.0 {
        return failed("no stem cylinders");
    }
    let ratio = q.branch_volume_m3 / q.stem_volume_m3;
    let length = (height_m > 0.0).then(|| q.stem_length_m / height_m);
    let mut out = QsmQc {
        status: QsmStatus::Ok,
        reason: None,
        branch_stem_ratio: Some(ratio),
        stem_length_ratio: length,
    };
    let mut why: Vec<String> = Vec::new();
    let mut worst = QsmStatus::Ok;
    let mut fail = |status: QsmStatus, text: String| {
        worst = worst.max(status);
        why.push(text);
    };
    match q.dbh_cm {
        None => fail(
            QsmStatus::Failed,
            "no stem cylinder at breast height".into(),
        ),
        Some(d) if dbh_cm > 0.0 => {
            let diff = (d / dbh_cm - 1.0).abs();
            let status = if diff > 2.0 * p.qc_max_dbh_diff_frac {
                Some(QsmStatus::Failed)
            } else {
                (diff > p.qc_max_dbh_diff_frac).then_some(QsmStatus::Partial)
            };
            if let Some(st) = status {
                fail(st, format!("model DBH {d:.1} cm vs fitted {dbh_cm:.1} cm"));
            }
        }
        Some(_) => {}
    }
    if let Some(l) = length {
        // The stem as seen, without its completed top.
        let seen = (q.stem_length_m - q.top_m) / height_m;
        let top_share = completed_share(q);
        let status = if seen < 0.5 * p.qc_min_stem_length_frac {
            Some(QsmStatus::Failed)
        } else if q.top_m > 0.0 {
            (top_share > p.qc_max_completed_top_share || l > p.qc_max_stem_length_frac)
                .then_some(QsmStatus::Partial)
        } else {
            (l < p.qc_min_stem_length_frac || l > p.qc_max_stem_length_frac)
                .then_some(QsmStatus::Partial)
        };
        if let Some(st) = status {
            let text = if q.top_m > 0.0 {
                format!(
                    "stem seen to {:.0} % of the tree height (completed top: {:.0} % of the stem volume)",
                    100.0 * seen,
                    100.0 * top_share
                )
            } else {
                format!("stem {:.0} % of the tree height", 100.0 * l)
            };
            fail(st, text);
        }
    }
    if let Some(c) = q.coverage.filter(|c| *c < p.qc_min_coverage) {
        fail(
            QsmStatus::Partial,
            format!("{:.0} % of the wood points on the cylinders", 100.0 * c),
        );
    }
    if ratio > p.qc_max_branch_stem_ratio {
        fail(
            QsmStatus::Partial,
            format!("branch volume {ratio:.1} × the stem: foliage likely modelled as wood"),
        );
    }
    let stem_len = q.stem_length_m;
    let fitted: f64 = q
        .cylinders
        .iter()
        .filter(|c| c.branch == 0 && c.fitted)
        .map(|c| c.length_m)
        .sum();
    // (An empty float sum is −0.0, which would print as "-0 %".)
    let share = (fitted / stem_len).max(0.0);
    if stem_len > 0.0 && share < p.qc_min_fitted_stem_share {
        fail(
            QsmStatus::Partial,
            format!("{:.0} % of the stem fitted", 100.0 * share),
        );
    }
    out.status = worst;
    out.reason = (!why.is_empty()).then(|| why.join("; "));
    out
}

/// A fitted section: its centre and radius.
type Section = (Vector3<f64>, f64);

/// A skeleton node: the points of one connected piece of one geodesic shell.
struct Node {
    parent: u32,
    points: Vec<u32>,
    centre: Vector3<f64>,
    radius: f64,
    fitted: bool,
    weight: usize,
    /// Wood points in the subtree.
    wood: usize,
    main_child: u32,
    /// Geodesic shell index.
    bin: i64,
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
    let index = Index::new(&centres)?;
    let adj = graph::neighbours(
        &centres,
        &index,
        (p.link_patches * p.patch_m) as f32,
        p.bridge_neighbours,
        p.max_gap_m as f32,
    );
    // The tree is the largest connected piece that reaches the stem: a stray patch below the
    // base (a ground remnant, a root, noise) must not become the root of a one-node model.
    let (piece, sizes) = graph::components(&adj);
    let tree = (0..centres.len())
        .filter(|&i| near_stem(&centres[i], stem_xy))
        .map(|i| piece[i])
        .max_by_key(|&c| (sizes[c as usize], u32::MAX - c))?;
    let mut adj = adj;
    graph::bridge(
        &centres,
        &mut adj,
        &piece,
        tree,
        p.bridge_gap_m as f32,
        BRIDGE_MIN_RISE,
        |piece| {
            piece.len() >= BRIDGE_MIN_PATCHES
                && mostly_wood(piece, &members, wood)
                && Shape::values_of(piece.iter().map(|&k| &centres[k as usize]))
                    .is_some_and(|v| v[1] < BRIDGE_MAX_FLATNESS * v[2])
        },
    );
    let base_patch = |i: usize| piece[i] == tree && near_stem(&centres[i], stem_xy);
    let zmin = (0..centres.len())
        .filter(|&i| base_patch(i))
        .map(|i| centres[i][2] as f64)
        .fold(f64::INFINITY, f64::min);
    let roots: Vec<(u32, u32)> = (0..centres.len())
        .filter(|&i| base_patch(i) && (centres[i][2] as f64) <= zmin + p.shell_m)
        .map(|i| (i as u32, 0))
        .collect();
    let paths = graph::shortest_paths(&adj, &roots);
    let mut nodes = skeleton(&adj, &paths, &members, p.shell_m);
    if nodes.is_empty() {
        return None;
    }
    let xyz = |i: u32| {
        let q = points[i as usize];
        Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)
    };
    weigh(&mut nodes, wood);
    nodes = prune_foliage(nodes, wood, p.min_fit_points);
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
    nodes = choose_main(nodes);
    let axes: Vec<Vector3<f64>> = (0..nodes.len()).map(|i| axis(&nodes, i)).collect();
    let wood_idx: Vec<u32> = (0..points.len() as u32)
        .filter(|&i| wood[i as usize])
        .collect();
    let wood_pts: Vec<[f32; 3]> = wood_idx.iter().map(|&i| points[i as usize]).collect();
    let all = Index::new(&wood_pts)?;
    let fits: Vec<Option<(Vector3<f64>, f64)>> = nodes
        .par_iter()
        .zip(&axes)
        .enumerate()
        .map(|(i, (n, a))| {
            let own: Vec<Vector3<f64>> = n.points.iter().map(|&k| xyz(k)).collect();
            let d: Vec<Vector3<f64>> = disc(&wood_pts, &all, &own, n.centre, a, p.shell_m / 2.0)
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
    let nodes = merge_split_sections(nodes);
    let mut nodes = choose_main(nodes);
    refit_forks(&mut nodes, points, &wood_idx, &wood_pts, &all, p);
    let base = base_z.min(zmin);
    let mut cyl = cylinders(&nodes, base);
    taper(&mut cyl, p);
    pipe_cap(&mut cyl);
    let coverage = coverage(&nodes, &cyl, points, wood, p.fit_inlier_m);
    let mut q = summarise(cyl, base, breast_m);
    q.coverage = Some(coverage);
    Some(q)
}

/// Share of the tree's wood points on the surface of their node's cylinder (within twice the
/// fit's inlier band, or 30 % of the radius): how much of the wood the model explains.
fn coverage(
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

/// Refits the sections next to a fork without the points of nodes centred outside the
/// section (the side branch's base, which the first fit's disc also held and which widens
/// the circle); pieces of the same section (far-side arcs) are centred inside and stay.
fn refit_forks(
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

fn near_stem(c: &[f32; 3], stem_xy: Option<[f64; 2]>) -> bool {
    stem_xy.is_none_or(|s| (c[0] as f64 - s[0]).hypot(c[1] as f64 - s[1]) < 1.0)
}

/// Shells of geodesic distance `shell` split into connected pieces; a piece's parent is the
/// piece holding the predecessor of its nearest-to-base patch.
// Patch ids index several parallel arrays (bins, adjacency, paths, union-find).
#[allow(clippy::needless_range_loop)]
fn skeleton(
    adj: &[Vec<(u32, f32)>],
    paths: &graph::Paths,
    members: &[Vec<u32>],
    shell: f64,
) -> Vec<Node> {
    let n = adj.len();
    let bin: Vec<i64> = paths
        .dist
        .iter()
        .map(|d| {
            if d.is_finite() {
                (*d as f64 / shell).floor() as i64
            } else {
                -1
            }
        })
        .collect();
    let mut uf: Vec<u32> = (0..n as u32).collect();
    fn find(uf: &mut [u32], mut x: u32) -> u32 {
        while uf[x as usize] != x {
            uf[x as usize] = uf[uf[x as usize] as usize];
            x = uf[x as usize];
        }
        x
    }
    for u in 0..n {
        if bin[u] < 0 {
            continue;
        }
        for &(v, _) in &adj[u] {
            if bin[v as usize] == bin[u] {
                let (a, b) = (find(&mut uf, u as u32), find(&mut uf, v));
                if a != b {
                    uf[a.max(b) as usize] = a.min(b);
                }
            }
        }
    }
    // Nodes in order of their nearest patch's distance, so parents come before children.
    let mut first: Vec<(f32, u32, u32)> = Vec::new();
    let mut node_of_root = vec![NONE; n];
    for u in 0..n {
        if bin[u] < 0 {
            continue;
        }
        let r = find(&mut uf, u as u32) as usize;
        if node_of_root[r] == NONE {
            node_of_root[r] = first.len() as u32;
            first.push((paths.dist[u], u as u32, r as u32));
        } else {
            let k = node_of_root[r] as usize;
            if (paths.dist[u], u as u32) < (first[k].0, first[k].1) {
                first[k] = (paths.dist[u], u as u32, r as u32);
            }
        }
    }
    let mut order: Vec<usize> = (0..first.len()).collect();
    order.sort_by(|&a, &b| {
        first[a]
            .0
            .total_cmp(&first[b].0)
            .then(first[a].1.cmp(&first[b].1))
    });
    let mut rank = vec![0u32; first.len()];
    for (k, &i) in order.iter().enumerate() {
        rank[i] = k as u32;
    }
    let mut nodes: Vec<Node> = order
        .iter()
        .map(|&i| {
            let pred = paths.pred[first[i].1 as usize];
            let parent = if pred == NONE {
                NONE
            } else {
                rank[node_of_root[find(&mut uf, pred) as usize] as usize]
            };
            Node {
                parent,
                points: Vec::new(),
                centre: Vector3::zeros(),
                radius: 0.0,
                fitted: false,
                weight: 0,
                wood: 0,
                main_child: NONE,
                bin: bin[first[i].1 as usize],
            }
        })
        .collect();
    for u in 0..n {
        if bin[u] >= 0 {
            let k = rank[node_of_root[find(&mut uf, u as u32) as usize] as usize];
            nodes[k as usize].points.extend_from_slice(&members[u]);
        }
    }
    nodes
}

/// Joins pieces of one shell that are one section seen in parts: occlusion can cut a stem's
/// ring into disconnected arcs, each of which would otherwise grow its own chain up the
/// stem. Their circle fits (each gathers the whole disc) then share a centre. Returns the
/// nodes re-ordered parents first, with subtree weights recomputed.
fn merge_split_sections(mut nodes: Vec<Node>) -> Vec<Node> {
    let mut into: Vec<u32> = (0..nodes.len() as u32).collect();
    let mut by_bin: std::collections::BTreeMap<i64, Vec<usize>> = std::collections::BTreeMap::new();
    for (i, n) in nodes.iter().enumerate() {
        if n.fitted {
            by_bin.entry(n.bin).or_default().push(i);
        }
    }
    // Same shell, or the next one (the arcs of one ring can straddle a shell boundary).
    let bins: Vec<i64> = by_bin.keys().copied().collect();
    for b in bins {
        let mut ids = by_bin[&b].clone();
        let same = ids.len();
        ids.extend(by_bin.get(&(b + 1)).into_iter().flatten());
        for a in 0..same {
            let i = ids[a];
            for &j in &ids[a + 1..] {
                let (ri, rj) = (into[i] as usize, into[j] as usize);
                let linked = |x: usize, y: usize| {
                    nodes[y].parent != NONE
                        && into[nodes[y].parent as usize] as usize == into[x] as usize
                };
                if ri == rj || linked(i, j) || linked(j, i) {
                    continue;
                }
                let (ni, nj) = (&nodes[ri], &nodes[rj]);
                if (ni.centre - nj.centre).norm() < 0.5 * ni.radius.max(nj.radius) {
                    let (keep, gone) = if ni.points.len() >= nj.points.len() {
                        (ri, rj)
                    } else {
                        (rj, ri)
                    };
                    let moved = std::mem::take(&mut nodes[gone].points);
                    nodes[keep].points.extend(moved);
                    for v in into.iter_mut().filter(|v| **v as usize == gone) {
                        *v = keep as u32;
                    }
                }
            }
        }
    }
    // Parents through the merge map; a node merged into its own parent's group would loop.
    let kept: Vec<usize> = (0..nodes.len())
        .filter(|&i| into[i] as usize == i)
        .collect();
    let mut compact = vec![NONE; nodes.len()];
    for (k, &i) in kept.iter().enumerate() {
        compact[i] = k as u32;
    }
    let mut slots: Vec<Option<Node>> = nodes.into_iter().map(Some).collect();
    let out: Vec<Node> = kept
        .iter()
        .filter_map(|&i| {
            let mut node = slots[i].take()?;
            let p = node.parent;
            let p = if p == NONE { NONE } else { into[p as usize] };
            node.parent = if p == NONE || p as usize == i {
                NONE
            } else {
                compact[p as usize]
            };
            node.main_child = NONE;
            Some(node)
        })
        .collect();
    parents_first(out)
}

/// The nodes re-ordered depth first from the roots, so that parents precede children, with
/// parents and main children re-numbered and subtree weights recomputed.
fn parents_first(nodes: Vec<Node>) -> Vec<Node> {
    let n = nodes.len();
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut roots = Vec::new();
    for (i, node) in nodes.iter().enumerate() {
        if node.parent == NONE {
            roots.push(i);
        } else {
            children[node.parent as usize].push(i);
        }
    }
    let mut order = Vec::with_capacity(n);
    let mut stack: Vec<usize> = roots.into_iter().rev().collect();
    while let Some(i) = stack.pop() {
        order.push(i);
        stack.extend(children[i].iter().rev());
    }
    let mut new_id = vec![NONE; n];
    for (k, &i) in order.iter().enumerate() {
        new_id[i] = k as u32;
    }
    let renumber = |x: u32| if x == NONE { NONE } else { new_id[x as usize] };
    let mut slots: Vec<Option<Node>> = nodes.into_iter().map(Some).collect();
    let mut out: Vec<Node> = order
        .iter()
        .filter_map(|&i| slots[i].take())
        .map(|mut node| {
            node.parent = renumber(node.parent);
            node.main_child = renumber(node.main_child);
            node.weight = 0;
            node
        })
        .collect();
    for i in (0..out.len()).rev() {
        out[i].weight += out[i].points.len();
        let p = out[i].parent;
        if p != NONE {
            let w = out[i].weight;
            out[p as usize].weight += w;
        }
    }
    out
}

/// Subtree point and wood counts. Parents precede children in `nodes`, so one reverse pass
/// sums them.
fn weigh(nodes: &mut [Node], wood: &[bool]) {
    for i in (0..nodes.len()).rev() {
        nodes[i].weight += nodes[i].points.len();
        nodes[i].wood += nodes[i]
            .points
            .iter()
            .filter(|&&k| wood[k as usize])
            .count();
        let p = nodes[i].parent;
        if p != NONE {
            let (w, d) = (nodes[i].weight, nodes[i].wood);
            nodes[p as usize].weight += w;
            nodes[p as usize].wood += d;
        }
    }
}

/// Drops nodes that are foliage themselves and carry mostly foliage above them (their
/// subtrees go with them, so parents still precede children). A node of bark under a leafy
/// crown stays: in a broadleaf or a handheld scan the whole tree is mostly foliage, and the
/// stem must not go with it.
fn prune_foliage(nodes: Vec<Node>, wood: &[bool], min_wood: usize) -> Vec<Node> {
    let mut new_id = vec![NONE; nodes.len()];
    let mut out: Vec<Node> = Vec::with_capacity(nodes.len());
    for (i, mut n) in nodes.into_iter().enumerate() {
        let parent_kept = n.parent == NONE || new_id[n.parent as usize] != NONE;
        let own_wood = n.points.iter().filter(|&&k| wood[k as usize]).count();
        let foliage = 2 * n.wood < n.weight && 2 * own_wood < n.points.len() && own_wood < min_wood;
        if !parent_kept || foliage {
            continue;
        }
        n.parent = if n.parent == NONE {
            NONE
        } else {
            new_id[n.parent as usize]
        };
        new_id[i] = out.len() as u32;
        out.push(n);
    }
    out
}

/// Each node's continuation: the child with the most points above it, discounted by the
/// squared cosine of its turn, so that a heavy side branch (or a foliage clump) does not take
/// over the stem at a whorl. Directions span several nodes: a fork's own centroid sits
/// between stem and branch and would bend any one-step direction toward the branch.
fn choose_main(mut nodes: Vec<Node>) -> Vec<Node> {
    let back = |mut i: usize, k: usize| {
        for _ in 0..k {
            if nodes[i].parent == NONE {
                break;
            }
            i = nodes[i].parent as usize;
        }
        i
    };
    let mut best: Vec<(f64, u32)> = vec![(f64::NEG_INFINITY, NONE); nodes.len()];
    for i in 0..nodes.len() {
        let p = nodes[i].parent;
        if p == NONE {
            continue;
        }
        let a = back(p as usize, TURN_REACH);
        let b = back(a, TURN_REACH);
        let incoming = if a == b {
            Vector3::z()
        } else {
            nodes[a].centre - nodes[b].centre
        };
        let out = nodes[i].centre - nodes[a].centre;
        let cos = if incoming.norm() > 1e-9 && out.norm() > 1e-9 {
            incoming.normalize().dot(&out.normalize()).max(0.1)
        } else {
            1.0
        };
        let score = nodes[i].weight as f64 * cos * cos;
        if score > best[p as usize].0 {
            best[p as usize] = (score, i as u32);
        }
    }
    for (n, b) in nodes.iter_mut().zip(best) {
        n.main_child = b.1;
    }
    follow_stem(&mut nodes);
    parents_first(nodes)
}

/// The stem continues only upward and straight: from the base, each stem node's continuation
/// is the next node on the stem's own line (`on_line`: across whorls and occlusions, whatever
/// node the graph hangs it from); where none lies on it (the first shells, a fork, a bend),
/// the heaviest child whose subtree comes back within `STEM_MAX_TURN_DEG` of the stem's own
/// recent axis within `STEM_LOOKAHEAD` shells — at a whorl the first node back on the axis is
/// re-attached to the stem directly and the pieces beside it stay a branch; else the seen
/// stem ends there and its children are branches. Without this the heaviest-subtree rule walks
/// the stem out along a crown branch (stems longer than the tree).
fn follow_stem(nodes: &mut [Node]) {
    let Some(mut i) = stem_root(nodes) else {
        return;
    };
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); nodes.len()];
    for (k, n) in nodes.iter().enumerate() {
        if n.parent != NONE {
            children[n.parent as usize].push(k);
        }
    }
    let heaviest = |nodes: &[Node], children: &[Vec<usize>], k: usize| {
        children[k]
            .iter()
            .copied()
            .max_by_key(|&c| (nodes[c].weight, usize::MAX - c))
    };
    let min_cos = STEM_MAX_TURN_DEG.to_radians().cos();
    let mut chain = vec![i];
    loop {
        let from = chain[chain.len().saturating_sub(2 * TURN_REACH + 1)];
        let stem_axis = if from == i {
            Vector3::z()
        } else {
            (nodes[i].centre - nodes[from].centre).normalize()
        };
        let reach = nodes[chain[chain.len().saturating_sub(TURN_REACH + 1)]].centre;
        let on_axis = |k: usize| {
            let d = nodes[k].centre - reach;
            d.norm() > 1e-9 && {
                let d = d.normalize();
                d.dot(&stem_axis) >= min_cos && d.z >= min_cos
            }
        };
        // Per child: the first node of its heaviest line back on the axis, scored by the
        // child's weight discounted by that node's distance beside the stem's axis line, in
        // stem radii: at a whorl the leader and a branch base both lie within the turn limit,
        // the leader on the line and the branch a radius or more off it.
        let scale = nodes[i].radius.max(STEM_MIN_RADIUS_M);
        let score = |c: usize, k: usize| {
            let off = nodes[k].centre - nodes[i].centre;
            let beside = (off - stem_axis * off.dot(&stem_axis)).norm() / scale;
            nodes[c].weight as f64 / (1.0 + beside * beside)
        };
        let next = children[i]
            .iter()
            .filter_map(|&c| {
                let mut k = c;
                for _ in 0..=STEM_LOOKAHEAD {
                    if on_axis(k) {
                        return Some((score(c, k), c, k));
                    }
                    k = heaviest(nodes, &children, k)?;
                }
                None
            })
            .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)))
            .map(|(_, _, k)| k);
        let Some(k) = on_line(nodes, &chain).or(next) else {
            nodes[i].main_child = NONE;
            break;
        };
        // A node found past a whorl or across a gap hangs from another node: move it here.
        if nodes[k].parent != i as u32 {
            if nodes[k].parent != NONE {
                let old = nodes[k].parent as usize;
                children[old].retain(|&x| x != k);
                if nodes[old].main_child == k as u32 {
                    nodes[old].main_child = NONE;
                }
            }
            nodes[k].parent = i as u32;
            children[i].push(k);
        }
        nodes[i].main_child = k as u32;
        chain.push(k);
        i = k;
    }
}

/// The root node the stem grows from: the heaviest root (the first of equals).
fn stem_root(nodes: &[Node]) -> Option<usize> {
    (0..nodes.len())
        .filter(|&i| nodes[i].parent == NONE)
        .max_by_key(|&i| (nodes[i].weight, usize::MAX - i))
}

/// The next node up the stem's own line: the stem's recent centres (`LINE_NODES` of them)
/// give a line, and the node of the lowest shell above the top, within `STEM_GAP_M` along
/// it and inside the stem's cross-section beside it, continues the stem, whatever the graph
/// says: at a whorl the graph hangs the leader from a piece that joins the ring with the
/// branch bases (its centre beside the stem), and past an occlusion it reaches the leader only
/// through a branch. Nodes of the chain itself are not candidates (that would close a loop).
fn on_line(nodes: &[Node], chain: &[usize]) -> Option<usize> {
    let i = *chain.last()?;
    let recent = &chain[chain.len().saturating_sub(LINE_NODES)..];
    let mean = |ids: &[usize]| {
        ids.iter().map(|&k| nodes[k].centre).sum::<Vector3<f64>>() / ids.len().max(1) as f64
    };
    // Too short a chain for a line (at the base, where the root's shell may hold a shrub or
    // a buttress): the graph's own continuation leads.
    if recent.len() < LINE_NODES / 2 {
        return None;
    }
    let (lower, upper) = recent.split_at(recent.len() / 2);
    let dir = {
        let d = mean(upper) - mean(lower);
        let min_cos = STEM_MAX_TURN_DEG.to_radians().cos();
        if d.norm() > 1e-9 && d.normalize().z >= min_cos {
            d.normalize()
        } else {
            Vector3::z()
        }
    };
    // The line through the upper half's mean, read at the top node's height along it.
    let through = mean(upper);
    let top = through + dir * (nodes[i].centre - through).dot(&dir);
    let mut radii: Vec<f64> = recent.iter().map(|&k| nodes[k].radius).collect();
    radii.sort_by(f64::total_cmp);
    let r = radii[radii.len() / 2];
    let tol = (LINE_TOLERANCE * r).max(LINE_MIN_TOLERANCE_M);
    let in_chain: std::collections::HashSet<usize> = chain.iter().copied().collect();
    let shells = |k: usize| (nodes[k].bin - nodes[i].bin) as f64;
    (0..nodes.len())
        .filter(|&k| nodes[k].bin > nodes[i].bin && !in_chain.contains(&k))
        .filter_map(|k| {
            let d = nodes[k].centre - top;
            let along = d.dot(&dir);
            let beside = (d - dir * along).norm() / (tol + LINE_SPREAD * along);
            // The lowest shell up the line, a node on it preferred to one at its edge.
            (along > 0.0 && along <= STEM_GAP_M && beside <= 1.0)
                .then(|| (shells(k) + LINE_EDGE_SHELLS * beside * beside, k))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
        .map(|t| t.1)
}

/// Stem nodes that give the stem's own line (≈ 1 m of 8 cm shells).
const LINE_NODES: usize = 12;

/// A node continues the stem when its centre is within this fraction of the stem radius of
/// the stem's line …
const LINE_TOLERANCE: f64 = 0.6;

/// … or within this distance (m), for thin tops and centres of one-sided arcs …
const LINE_MIN_TOLERANCE_M: f64 = 0.02;

/// A node at the edge of that tolerance counts as this many shells further up than one on
/// the line.
const LINE_EDGE_SHELLS: f64 = 4.0;

/// … plus this much per metre along the line (the stem bends a little).
const LINE_SPREAD: f64 = 0.1;

/// Patches a cut-off piece needs to be bridged back into the model: fewer are noise, or a
/// leaf or needle clump.
const BRIDGE_MIN_PATCHES: usize = 8;

/// A bridge rises at least this share of its length: the pieces are the leader above an
/// occlusion, not leaves beside a twig.
const BRIDGE_MIN_RISE: f32 = 0.7;

/// … and the piece is elongated (its middle spread below this share of its longest), as a
/// stem or branch piece is and a leaf or a clump is not.
const BRIDGE_MAX_FLATNESS: f64 = 0.5;

/// Whether most points of these patches are wood.
fn mostly_wood(patches: &[u32], members: &[Vec<u32>], wood: &[bool]) -> bool {
    let (mut all, mut w) = (0, 0);
    for &k in patches {
        all += members[k as usize].len();
        w += members[k as usize]
            .iter()
            .filter(|&&i| wood[i as usize])
            .count();
    }
    2 * w > all
}

/// Longest occlusion gap in the stem that is bridged straight up (m).
const STEM_GAP_M: f64 = 1.0;

/// Radius scale of the stem-continuation score before the sections have circles (m).
const STEM_MIN_RADIUS_M: f64 = 0.03;

/// Shells a stem may step beside its axis at a whorl before it is back on it.
const STEM_LOOKAHEAD: usize = 8;

/// Largest turn of the stem from its own axis over ≈ 0.6 m, and from the vertical (degrees).
const STEM_MAX_TURN_DEG: f64 = 40.0;

/// Nodes spanned by the directions that decide a continuation (≈ 0.3 m of 8 cm shells).
const TURN_REACH: usize = 4;

/// Local axis: from the parent's centre to the main child's (one-sided at the ends). Longer
/// reaches smooth the stem but bend the axes of short, curved branches.
fn axis(nodes: &[Node], i: usize) -> Vector3<f64> {
    let n = &nodes[i];
    let back = if n.parent == NONE {
        n.centre
    } else {
        nodes[n.parent as usize].centre
    };
    let ahead = if n.main_child == NONE {
        n.centre
    } else {
        nodes[n.main_child as usize].centre
    };
    let d = ahead - back;
    if d.norm() > 1e-9 {
        d.normalize()
    } else {
        Vector3::z()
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

/// One cylinder per node, from its parent's centre (a branch's first cylinder starts at the
/// parent's surface, not inside it) to its own.
fn cylinders(nodes: &[Node], base_z: f64) -> Vec<Cylinder> {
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
fn taper(cyl: &mut [Cylinder], p: &QsmParams) {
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
/// above a cylinder, with `PIPE_FITTED_SLACK` for fitted circles. Unfitted nodes take their
/// points' spread as the radius, and in a conifer crown that spread — or a circle through a
/// needle clump — is the clump's, not the twig's; the cap keeps such nodes as thin as the
/// wood they hang from allows. Parents precede children.
fn pipe_cap(cyl: &mut [Cylinder]) {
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
            PIPE_FITTED_SLACK
        } else {
            PIPE_SLACK
        };
        // Never thicker than the parent, whatever the slack.
        let cap = cyl[p].radius_m * (slack * (supported[i] / supported[p]).sqrt()).min(1.0);
        cyl[i].radius_m = cyl[i].radius_m.min(cap);
    }
}

/// How far a branch radius may exceed the pipe model's: real branches scatter around it, and
/// a fitted circle is evidence, so it answers to a looser bound.
const PIPE_SLACK: f64 = 1.25;
const PIPE_FITTED_SLACK: f64 = 2.0;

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

fn summarise(cylinders: Vec<Cylinder>, base: f64, breast_m: f64) -> Qsm {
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

/// Completes a stem whose top was not seen — occluded by the crown below it, or lost among
/// needles — from its last cylinder up to the tree top at local height `top_z`, along a
/// straight taper to zero, as unfitted cylinders of about `shell` length whose volumes sum to
/// the cone's. Not where the stem ends in a fork (a child half as thick as its end), and below
/// the top `TOP_FREE_SHARE` of the height (ground at local `ground_z`) only where its end
/// radius is within `TOP_TAPER_SLACK` of a straight taper from its breast-height radius to
/// zero at the top: a broadleaf stem that ends low in its crown ends in branches the model
/// already holds. Sets `top_m`.
pub(crate) fn complete_top(q: &mut Qsm, ground_z: f64, top_z: f64, breast_m: f64, shell: f64) {
    let breast_z = ground_z + breast_m;
    let Some(end) = q.cylinders.iter().rposition(|c| c.branch == 0) else {
        return;
    };
    let e = &q.cylinders[end];
    let tip = Vector3::from(e.start) + Vector3::from(e.axis) * e.length_m;
    let (r_end, id) = (e.radius_m, e.id);
    let rise = top_z - tip.z;
    let r_bh = q.dbh_cm.unwrap_or(0.0) / 200.0;
    if rise <= shell || top_z <= breast_z || r_bh <= 0.0 || r_end <= 0.0 {
        return;
    }
    let expected = r_bh * rise / (top_z - breast_z);
    let forked = q
        .cylinders
        .iter()
        .any(|c| c.parent == Some(id) && c.radius_m >= 0.5 * r_end);
    let low = rise > TOP_FREE_SHARE * (top_z - ground_z);
    if forked || (low && r_end > TOP_TAPER_SLACK * expected) {
        return;
    }
    let pieces = (rise / shell).ceil() as usize;
    let h = rise / pieces as f64;
    let next_id = q.cylinders.iter().map(|c| c.id).max().unwrap_or(0) + 1;
    for k in 0..pieces {
        let (a, b) = (
            r_end * (1.0 - k as f64 / pieces as f64),
            r_end * (1.0 - (k + 1) as f64 / pieces as f64),
        );
        let c = Cylinder {
            id: next_id + k as u32,
            parent: Some(if k == 0 { id } else { next_id + k as u32 - 1 }),
            start: (tip + Vector3::z() * (h * k as f64)).into(),
            axis: [0.0, 0.0, 1.0],
            length_m: h,
            // The frustum's volume as a cylinder's.
            radius_m: ((a * a + a * b + b * b) / 3.0).sqrt(),
            branch: 0,
            order: 0,
            fitted: false,
        };
        let v = c.volume_m3();
        q.volume_m3 += v;
        q.stem_volume_m3 += v;
        q.stem_length_m += h;
        q.cylinders.push(c);
    }
    q.top_m = rise;
}

/// How far a stem's end radius may exceed a straight taper to the top for its unseen top to
/// be completed …
const TOP_TAPER_SLACK: f64 = 1.5;

/// … unless the unseen part is within this top share of the tree height (the cone there holds
/// little volume however thick the stem's last section).
const TOP_FREE_SHARE: f64 = 0.25;

/// Share of the stem volume in the completed top.
fn completed_share(q: &Qsm) -> f64 {
    if q.top_m <= 0.0 || q.stem_volume_m3 <= 0.0 {
        return 0.0;
    }
    let mut left = q.top_m;
    let mut v = 0.0;
    for c in q.cylinders.iter().rev().filter(|c| c.branch == 0) {
        if left <= 1e-9 {
            break;
        }
        v += c.volume_m3();
        left -= c.length_m;
    }
    v / q.stem_volume_m3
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
    fn stem(top: f64, r: impl Fn(f64) -> f64) -> Qsm {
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

    #[test]
    fn an_unseen_conifer_top_is_completed_as_a_cone() {
        // Seen to 10 m of a 15 m tree, ending at 5.5 cm: a straight taper from breast height
        // would give 5 cm there.
        let mut q = stem(10.0, |z| 0.15 - 0.01 * z);
        let (v0, r_end) = (q.stem_volume_m3, q.cylinders[9].radius_m);
        complete_top(&mut q, 0.0, 15.0, 1.3, 0.1);
        let cone = std::f64::consts::PI * r_end * r_end * 5.0 / 3.0;
        assert!((q.top_m - 5.0).abs() < 1e-9, "{}", q.top_m);
        assert!((q.stem_volume_m3 - v0 - cone).abs() < 1e-9 * cone.max(1.0));
        assert!((q.stem_length_m - 15.0).abs() < 1e-9);
        assert!(
            q.cylinders
                .iter()
                .skip(10)
                .all(|c| !c.fitted && c.branch == 0)
        );
        let qc = qc(Some(&q), q.dbh_cm.unwrap(), 15.0, &QsmParams::default());
        assert_eq!(qc.status, QsmStatus::Ok, "{qc:?}");
        // The same top held to a tighter share of the stem volume: partial, and said.
        let strict = QsmParams {
            qc_max_completed_top_share: 0.01,
            ..QsmParams::default()
        };
        let qc = super::qc(Some(&q), q.dbh_cm.unwrap(), 15.0, &strict);
        assert_eq!(qc.status, QsmStatus::Partial);
        assert!(qc.reason.unwrap().contains("completed top"));
    }

    #[test]
    fn a_stem_ending_in_a_fork_or_thick_and_low_is_not_completed() {
        let mut forked = stem(10.0, |z| 0.15 - 0.01 * z);
        let end = forked.cylinders[9].clone();
        forked.cylinders.push(Cylinder {
            id: 10,
            parent: Some(9),
            branch: 1,
            order: 1,
            radius_m: 0.6 * end.radius_m,
            start: [0.0, 0.0, 10.0],
            axis: [0.6, 0.0, 0.8],
            ..end
        });
        complete_top(&mut forked, 0.0, 15.0, 1.3, 0.1);
        assert_eq!(forked.top_m, 0.0);
        // A broadleaf stem ending at 6 m, 14 cm thick, under a 15 m crown top.
        let mut low = stem(6.0, |_| 0.145);
        complete_top(&mut low, 0.0, 15.0, 1.3, 0.1);
        assert_eq!(low.top_m, 0.0);
    }

    #[test]
    fn a_model_that_explains_little_of_the_wood_is_partial() {
        let mut q = stem(10.0, |z| 0.15 - 0.01 * z);
        q.coverage = Some(0.2);
        let qc = qc(Some(&q), q.dbh_cm.unwrap(), 10.0, &QsmParams::default());
        assert_eq!(qc.status, QsmStatus::Partial);
        assert!(qc.reason.unwrap().contains("20 % of the wood points"));
    }
}
