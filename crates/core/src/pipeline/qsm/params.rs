//! The QSM's parameters: `QsmParams`, its defaults, their range checks and their adaptation
//! to a scan's point spacing and bark noise.
use serde::{Deserialize, Serialize};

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
    /// QC: a tree seen over less than this arc at breast height (degrees; default 200: one
    /// station's side) whose top is in doubt (`top_unseen`, `top_hidden`, `top_occluded`) is
    /// `partial`: its far half and upper stem are missing from the model, and its height is
    /// no check of its stem's length (one-station leaf-on broadleaves passed at −24 … −30 %).
    pub qc_one_sided_arc_deg: f64,
    /// Patches a cut-off piece needs to be bridged back into the model: fewer are noise, or a
    /// leaf or needle clump.
    pub bridge_min_patches: usize,
    /// A bridge rises at least this share of its length: the pieces are the leader above an
    /// occlusion, not leaves beside a twig (fraction).
    pub bridge_min_rise: f64,
    /// … and the piece is elongated (its middle spread below this share of its longest), as a
    /// stem or branch piece is and a leaf or a clump is not (fraction).
    pub bridge_max_flatness: f64,
    /// Stem nodes that give the stem's own line (≈ 1 m of 8 cm shells).
    pub line_nodes: usize,
    /// A node continues the stem when its centre is within this fraction of the stem radius of
    /// the stem's line …
    pub line_tolerance: f64,
    /// … or within this distance, for thin tops and centres of one-sided arcs (m) …
    pub line_min_tolerance_m: f64,
    /// … plus this much per metre along the line: the stem bends a little (m per m).
    pub line_spread: f64,
    /// A node at the edge of that tolerance counts as this many shells further up than one on
    /// the line (shells).
    pub line_edge_shells: f64,
    /// Longest occlusion gap in the stem that is bridged straight up (m).
    pub stem_gap_m: f64,
    /// Radius scale of the stem-continuation score before the sections have circles (m).
    pub stem_min_radius_m: f64,
    /// Shells a stem may step beside its axis at a whorl before it is back on it.
    pub stem_lookahead: usize,
    /// Largest turn of the stem from its own axis over ≈ 0.6 m, and from the vertical
    /// (degrees).
    pub stem_max_turn_deg: f64,
    /// Nodes spanned by the directions that decide a continuation (≈ 0.3 m of 8 cm shells).
    pub turn_reach: usize,
    /// How far an unfitted branch radius may exceed the pipe model's: real branches scatter
    /// around it (factor).
    pub pipe_slack: f64,
    /// The same for a fitted circle, which is evidence and answers to a looser bound (factor).
    pub pipe_fitted_slack: f64,
    /// How far a stem's end radius may exceed a straight taper to the top for its unseen top to
    /// be completed (factor) …
    pub top_taper_slack: f64,
    /// … unless the unseen part is within this top share of the tree height: the cone there
    /// holds little volume however thick the stem's last section (fraction).
    pub top_free_share: f64,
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
            qc_one_sided_arc_deg: 200.0,
            bridge_min_patches: 8,
            bridge_min_rise: 0.7,
            bridge_max_flatness: 0.5,
            line_nodes: 12,
            line_tolerance: 0.6,
            line_min_tolerance_m: 0.02,
            line_spread: 0.1,
            line_edge_shells: 4.0,
            stem_gap_m: 1.0,
            stem_min_radius_m: 0.03,
            stem_lookahead: 8,
            stem_max_turn_deg: 40.0,
            turn_reach: 4,
            pipe_slack: 1.25,
            pipe_fitted_slack: 2.0,
            top_taper_slack: 1.5,
            top_free_share: 0.25,
        }
    }
}

impl QsmParams {
    /// Checks every field's range into `c`.
    pub(crate) fn validate(&self, c: &mut Check) {
        self.validate_model(c);
        self.validate_qc(c);
        self.validate_stem(c);
    }

    /// The patch graph, shell, circle fit and taper ranges.
    fn validate_model(&self, c: &mut Check) {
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
    }

    /// The QC thresholds.
    fn validate_qc(&self, c: &mut Check) {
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
        c.range(
            "qsm.qc_one_sided_arc_deg",
            self.qc_one_sided_arc_deg,
            0.0,
            360.0,
        );
    }

    /// The bridging, stem following, pipe model and top completion ranges.
    fn validate_stem(&self, c: &mut Check) {
        c.count(
            "qsm.bridge_min_patches",
            self.bridge_min_patches,
            1,
            100_000,
        );
        c.range("qsm.bridge_min_rise", self.bridge_min_rise, 0.0, 1.0);
        c.range(
            "qsm.bridge_max_flatness",
            self.bridge_max_flatness,
            0.0,
            1.0,
        );
        c.count("qsm.line_nodes", self.line_nodes, 2, 1000);
        c.range("qsm.line_tolerance", self.line_tolerance, 0.0, 10.0);
        c.range(
            "qsm.line_min_tolerance_m",
            self.line_min_tolerance_m,
            0.001,
            1.0,
        );
        c.range("qsm.line_spread", self.line_spread, 0.0, 2.0);
        c.range("qsm.line_edge_shells", self.line_edge_shells, 0.0, 100.0);
        c.range("qsm.stem_gap_m", self.stem_gap_m, 0.0, 10.0);
        c.range("qsm.stem_min_radius_m", self.stem_min_radius_m, 0.001, 1.0);
        c.count("qsm.stem_lookahead", self.stem_lookahead, 0, 100);
        c.range("qsm.stem_max_turn_deg", self.stem_max_turn_deg, 0.0, 90.0);
        c.count("qsm.turn_reach", self.turn_reach, 1, 100);
        c.range("qsm.pipe_slack", self.pipe_slack, 0.1, 10.0);
        c.range("qsm.pipe_fitted_slack", self.pipe_fitted_slack, 0.1, 10.0);
        c.range("qsm.top_taper_slack", self.top_taper_slack, 0.0, 10.0);
        c.range("qsm.top_free_share", self.top_free_share, 0.0, 1.0);
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_pass_their_checks() {
        let mut c = Check::default();
        QsmParams::default().validate(&mut c);
        assert!(c.finish("params").is_ok());
        // The bridge's rise was an f32 constant: the f64 default narrows to the same value.
        assert_eq!(QsmParams::default().bridge_min_rise as f32, 0.7f32);
    }
}
