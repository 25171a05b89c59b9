//! The registration stage's parameters: how scans are tied (targets, stems, surface
//! features, ICP) and georeferenced, with their defaults and ranges.
use serde::{Deserialize, Serialize};

use crate::params::check::Check;

/// Scan registration and georeferencing (used when the plot's `registration.mode` asks).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct RegisterParams {
    /// Nominal radius of the sphere targets (m); 0.0725 m for the common 145 mm spheres.
    pub target_radius_m: f64,
    /// Largest |free-fit − nominal| radius, and centre shift between fits, of a target (m).
    pub target_radius_tol_m: f64,
    /// Half-width of the inlier shell around a sphere's surface (m).
    pub target_inlier_m: f64,
    /// Fewest inlier points for a sphere to count as a target; a far target in a scan taken
    /// in the scanner's own frame needs only `target_expected_share` of the hits its range and
    /// the scan's density give it, and at least `target_least_points`.
    pub target_min_points: usize,
    /// Share of its expected hits (π r² / range² × the scan's points per steradian) a target
    /// must have as inliers: occlusion and grazing rays lose some, clutter rarely fits that many.
    pub target_expected_share: f64,
    /// Fewest inliers of any target, however far: fewer cannot reject a chance fit.
    pub target_least_points: usize,
    /// Highest a sparse target's centre (fewer than `target_min_points` inliers, or found from
    /// a range seed) may sit over the floor within 1–2 m of it (m): targets stand on tripods,
    /// poles or stumps, and round clumps of foliage in the crowns fit a dozen points as well as
    /// a far sphere does.
    pub target_max_height_m: f64,
    /// Width of the range bands the scanner's angular density is measured in (m): the hits a
    /// far target may expect are read from its band.
    pub target_range_band_m: f64,
    /// Fewest centre votes of a peak worth verifying: a quick scan's far target has few points
    /// to vote (the fit then asks the inliers the scanner's density gives it).
    pub target_min_votes: usize,
    /// Largest inlier RMS of a target's fit, as a share of the inlier band
    /// (`target_inlier_m`): a sphere's residuals gather at zero, clutter fills the band evenly
    /// (RMS ≈ 0.58 of it).
    pub target_max_band_rms: f64,
    /// Vote peaks verified per scan, most votes first: a leafy plot's curved patches make
    /// hundreds, and a sparse target's peak must still be among those verified.
    pub target_max_peaks: usize,
    /// Two target constellations agree when their pairwise distances differ by less (m).
    pub match_tolerance_m: f64,
    /// QC pass/fail threshold on the target RMSE and the georeferencing check RMSE (m).
    pub max_rmse_m: f64,
    /// QC: a target-tied scan whose targets, under its final transform (after ICP), sit
    /// farther than this RMS from their adjusted positions fails: the targets and the
    /// surfaces disagree (a wrong centre, a moved tripod, a wrong ICP minimum) (m).
    pub target_agreement_m: f64,
    /// Finest ICP voxel (m); coarser levels double it.
    pub icp_voxel_m: f64,
    /// Correspondence distance of the coarsest ICP level (m); each finer level divides it by 3.
    pub icp_max_distance_m: f64,
    /// ICP levels, coarse to fine.
    pub icp_levels: usize,
    /// Iteration cap per level.
    pub icp_max_iterations: usize,
    /// Fraction of correspondences kept (smallest residuals) each iteration.
    pub icp_trim: f64,
    /// A level stops when the RMSE changes by less than this between iterations (m).
    pub icp_tolerance_m: f64,
    /// Surface variation λ₀/Σλ below which a patch is stable (ground, stem bark); foliage is above.
    pub icp_max_variation: f64,
    /// QC: after ICP, a scan with less than this share of its stem surfaces within
    /// `icp_overlap_m` of the others' fails (a converged ICP can sit in a wrong minimum: the ground matches under any
    /// turn about the vertical, the stems do not). Measured 0.53 for a right two-station
    /// alignment of real TLS, 0.00 for wrong ones.
    pub icp_min_stem_overlap: f64,
    /// How near a stem surface must come to another scan's, after ICP, to count towards
    /// `icp_min_stem_overlap` (m).
    pub icp_overlap_m: f64,
    /// A stem surface this near any of the other scans' stable surfaces is in their reach
    /// (m); only those count in `icp_min_stem_overlap`, stems the others never saw say nothing.
    pub icp_reach_m: f64,
    /// Fewest stem samples in the others' reach for the stem overlap to confirm an alignment
    /// (fewer give an overlap of 0).
    pub icp_min_common: usize,
    /// Two stem maps agree when the stems' breast-height centres are this close after the
    /// motion (m): single-scan circle fits and each scan's own terrain differ by centimetres.
    pub stem_match_tolerance_m: f64,
    /// Fewest common stems that tie a scan without targets (3 fix a motion; the fourth checks it).
    pub stem_min_matches: usize,
    /// Voxel of the sample surface descriptors are computed on, for scans neither targets nor
    /// stems tie (m).
    pub feature_voxel_m: f64,
    /// Radius of the neighbourhood an FPFH descriptor describes (m): a few stems' widths, so a
    /// stem's foot, a fork or a log tells itself apart from open ground.
    pub feature_radius_m: f64,
    /// One keypoint per voxel of this size (m).
    pub feature_keypoint_m: f64,
    /// Nearest samples a keypoint normal is fitted to.
    pub feature_normal_k: usize,
    /// Most neighbours (within `feature_radius_m`) a descriptor histogram is built from.
    pub feature_histogram_k: usize,
    /// Fewest neighbours within `feature_radius_m` for a keypoint's descriptor to be worth
    /// matching.
    pub feature_min_neighbours: usize,
    /// Two correspondences closer in plan than this fix a RANSAC draw's turn too loosely and
    /// are not drawn together (m).
    pub feature_min_span_m: f64,
    /// Most keypoints per scan (the most distinctive half is kept, at most this many).
    pub feature_keypoints: usize,
    /// RANSAC draws of two correspondences per scan.
    pub feature_iterations: usize,
    /// A correspondence agrees with a motion when its two points land this close (m); the
    /// keypoints of two scans are sampled independently, so they sit up to a voxel apart.
    pub feature_inlier_m: f64,
    /// Fewest agreeing correspondences for a motion to be tried by ICP.
    pub feature_min_inliers: usize,
    /// A control point whose leave-one-out residual exceeds this is a gross error (m).
    pub gcp_gross_m: f64,
    /// Fit scale too (7-parameter Helmert); false gives the 6-parameter rigid transform.
    pub gcp_scale: bool,
    /// Whether and how the scans are put into one frame.
    pub mode: RegistrationMode,
    /// Process on even when the QC thresholds fail (the report still says `pass: false`).
    pub allow_fail: bool,
}

impl Default for RegisterParams {
    fn default() -> Self {
        RegisterParams {
            target_radius_m: 0.0725,
            target_radius_tol_m: 0.01,
            target_inlier_m: 0.005,
            target_min_points: 30,
            target_expected_share: 0.5,
            target_least_points: 8,
            target_max_height_m: 3.0,
            target_range_band_m: 2.0,
            target_min_votes: 8,
            target_max_band_rms: 0.45,
            target_max_peaks: 2000,
            match_tolerance_m: 0.02,
            max_rmse_m: 0.01,
            target_agreement_m: 0.02,
            icp_voxel_m: 0.02,
            icp_max_distance_m: 1.0,
            icp_levels: 4,
            icp_max_iterations: 30,
            icp_min_stem_overlap: 0.2,
            icp_overlap_m: 0.05,
            icp_reach_m: 1.0,
            icp_min_common: 50,
            icp_trim: 0.9,
            icp_tolerance_m: 1e-4,
            icp_max_variation: 0.02,
            stem_match_tolerance_m: 0.15,
            stem_min_matches: 4,
            feature_voxel_m: 0.1,
            feature_radius_m: 0.5,
            feature_keypoint_m: 0.3,
            feature_normal_k: 16,
            feature_histogram_k: 40,
            feature_min_neighbours: 8,
            feature_min_span_m: 2.0,
            feature_keypoints: 20_000,
            feature_iterations: 400_000,
            feature_inlier_m: 0.3,
            feature_min_inliers: 12,
            gcp_gross_m: 0.05,
            gcp_scale: true,
            mode: RegistrationMode::Registered,
            allow_fail: false,
        }
    }
}

impl RegisterParams {
    /// `(voxel, correspondence distance)` per ICP level, coarse to fine.
    pub(crate) fn icp_levels(&self) -> Vec<(f64, f64)> {
        (0..self.icp_levels)
            .map(|k| {
                let up = (self.icp_levels - 1 - k) as i32;
                (
                    self.icp_voxel_m * 2f64.powi(up),
                    self.icp_max_distance_m / 3f64.powi(k as i32),
                )
            })
            .collect()
    }
}

impl RegisterParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        self.validate_targets(c);
        self.validate_icp(c);
        self.validate_stems_and_features(c);
        self.validate_gcps(c);
    }

    /// Sphere detection, constellation matching and the target QC.
    fn validate_targets(&self, c: &mut Check) {
        c.range("register.target_radius_m", self.target_radius_m, 0.005, 1.0);
        c.range(
            "register.target_radius_tol_m",
            self.target_radius_tol_m,
            0.0,
            0.5,
        );
        c.range(
            "register.target_inlier_m",
            self.target_inlier_m,
            0.0005,
            0.1,
        );
        c.count(
            "register.target_min_points",
            self.target_min_points,
            3,
            1_000_000,
        );
        c.range(
            "register.target_expected_share",
            self.target_expected_share,
            0.0,
            1.0,
        );
        c.range(
            "register.target_max_height_m",
            self.target_max_height_m,
            0.0,
            100.0,
        );
        c.count(
            "register.target_least_points",
            self.target_least_points,
            5,
            1_000_000,
        );
        c.range(
            "register.match_tolerance_m",
            self.match_tolerance_m,
            0.001,
            1.0,
        );
        c.range("register.max_rmse_m", self.max_rmse_m, 0.0001, 10.0);
        c.range(
            "register.target_agreement_m",
            self.target_agreement_m,
            0.0001,
            10.0,
        );
        c.range(
            "register.target_range_band_m",
            self.target_range_band_m,
            0.1,
            100.0,
        );
        c.count(
            "register.target_min_votes",
            self.target_min_votes,
            1,
            1_000_000,
        );
        c.range(
            "register.target_max_band_rms",
            self.target_max_band_rms,
            0.05,
            1.0,
        );
        c.count(
            "register.target_max_peaks",
            self.target_max_peaks,
            1,
            10_000_000,
        );
    }

    /// ICP and its stem-overlap QC.
    fn validate_icp(&self, c: &mut Check) {
        c.range("register.icp_voxel_m", self.icp_voxel_m, 0.001, 2.0);
        c.range(
            "register.icp_max_distance_m",
            self.icp_max_distance_m,
            0.001,
            100.0,
        );
        c.count("register.icp_levels", self.icp_levels, 1, 10);
        c.count(
            "register.icp_max_iterations",
            self.icp_max_iterations,
            1,
            1000,
        );
        c.range("register.icp_trim", self.icp_trim, 0.05, 1.0);
        c.range("register.icp_tolerance_m", self.icp_tolerance_m, 1e-7, 1.0);
        c.range(
            "register.icp_max_variation",
            self.icp_max_variation,
            0.0,
            1.0 / 3.0,
        );
        c.range(
            "register.icp_min_stem_overlap",
            self.icp_min_stem_overlap,
            0.0,
            1.0,
        );
        c.range("register.icp_overlap_m", self.icp_overlap_m, 0.001, 1.0);
        c.range(
            "register.icp_reach_m",
            self.icp_reach_m,
            self.icp_overlap_m,
            100.0,
        );
        c.count(
            "register.icp_min_common",
            self.icp_min_common,
            1,
            100_000_000,
        );
    }

    /// The marker-free ties: stem maps and surface descriptors.
    fn validate_stems_and_features(&self, c: &mut Check) {
        c.range(
            "register.stem_match_tolerance_m",
            self.stem_match_tolerance_m,
            0.005,
            2.0,
        );
        c.count("register.stem_min_matches", self.stem_min_matches, 3, 1000);
        c.range("register.feature_voxel_m", self.feature_voxel_m, 0.01, 2.0);
        c.range(
            "register.feature_radius_m",
            self.feature_radius_m,
            self.feature_voxel_m,
            10.0,
        );
        c.range(
            "register.feature_keypoint_m",
            self.feature_keypoint_m,
            self.feature_voxel_m,
            10.0,
        );
        c.count(
            "register.feature_keypoints",
            self.feature_keypoints,
            10,
            1_000_000,
        );
        c.count(
            "register.feature_iterations",
            self.feature_iterations,
            1000,
            100_000_000,
        );
        c.range(
            "register.feature_inlier_m",
            self.feature_inlier_m,
            0.005,
            5.0,
        );
        c.count(
            "register.feature_min_inliers",
            self.feature_min_inliers,
            3,
            1_000_000,
        );
        c.count("register.feature_normal_k", self.feature_normal_k, 3, 1000);
        c.count(
            "register.feature_histogram_k",
            self.feature_histogram_k,
            1,
            10_000,
        );
        c.count(
            "register.feature_min_neighbours",
            self.feature_min_neighbours,
            1,
            self.feature_histogram_k,
        );
        c.range(
            "register.feature_min_span_m",
            self.feature_min_span_m,
            0.0,
            100.0,
        );
    }

    /// Georeferencing from ground control points.
    fn validate_gcps(&self, c: &mut Check) {
        c.range("register.gcp_gross_m", self.gcp_gross_m, 0.0001, 100.0);
    }
}

#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum RegistrationMode {
    /// Scans already share one frame (the scanner software registered them).
    #[default]
    Registered,
    /// Sphere targets (detected, or given in `targets`) tie the scans.
    Targets,
    /// Targets, then ICP refinement on ground and stems.
    TargetsIcp,
    /// ICP only, from scans that are already roughly aligned (decimetres, a few degrees).
    Icp,
    /// Marker-free: each scan's stem map matched to the others', then ICP.
    Stems,
    /// Per scan: targets where they tie it, else its stems, else surface descriptors (FPFH)
    /// if ICP confirms the motion they give, else its pose as given if ICP confirms it; then
    /// ICP. The report says which tied each scan.
    Auto,
}

impl RegistrationMode {
    pub(crate) fn uses_targets(self) -> bool {
        matches!(self, Self::Targets | Self::TargetsIcp | Self::Auto)
    }

    pub(crate) fn refines(self) -> bool {
        !matches!(self, Self::Registered | Self::Targets)
    }
}
