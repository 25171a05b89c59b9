//! What registration reports: how each scan was tied, its transform and residuals, the
//! residuals of the shared targets, the georeferencing and the QC verdict.
use serde::{Deserialize, Serialize};

use super::icp;
use super::params::RegistrationMode;
use super::rigid::GeorefReport;
use super::targets::Sphere;
use crate::pipeline::stage::StageMetrics;

/// What put a scan into the reference frame.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum TieMethod {
    /// The reference scan itself.
    Reference,
    /// Common sphere targets.
    Targets,
    /// Common stems (marker-free).
    Stems,
    /// Surface descriptors (FPFH, marker-free), the motion confirmed by ICP.
    Features,
    /// The scan's coordinates as uploaded, refined by ICP.
    AsGiven,
    /// Not tied: left out of the merged cloud (see `reason`).
    Untied,
}

impl StageMetrics for RegistrationReport {
    fn points_out(&self) -> usize {
        self.scans.iter().map(|s| s.points).sum()
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ScanReport {
    pub scan: u16,
    /// The station's name, when its upload gave one.
    #[serde(default)]
    pub station: Option<String>,
    pub points: usize,
    /// What tied the scan; an untied scan is left out of the merged cloud.
    pub method: TieMethod,
    /// Why the scan is untied.
    pub reason: Option<String>,
    pub targets_found: usize,
    pub targets_matched: usize,
    /// Stems found in the scan by itself (marker-free registration only).
    pub stems_found: usize,
    /// Of those, stems matched to the other scans'.
    pub stems_matched: usize,
    /// RMS distance of the matched stems' centres to the others' after the final transform
    /// (m): independent of ICP's surfaces, so a check on it.
    pub stem_rmse_m: Option<f64>,
    /// Descriptor correspondences the surface-feature tie explained (0 when another cue tied
    /// the scan).
    #[serde(default)]
    pub feature_pairs: usize,
    /// Row-major 4×4, scan coordinates → frame of the reference scan.
    pub matrix: [[f64; 4]; 4],
    pub rotation_deg: f64,
    pub translation_m: [f64; 3],
    /// RMS target residual of this scan after adjustment (m).
    pub target_rmse_m: Option<f64>,
    /// RMS distance of this scan's targets, under its final transform, from their adjusted
    /// positions (m): what ICP moved them by, a check of targets against surfaces.
    #[serde(default)]
    pub target_final_m: Option<f64>,
    pub icp: Option<icp::IcpReport>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TargetResidual {
    /// Adjusted target id (shared by every scan that saw it).
    pub target: usize,
    pub scan: u16,
    pub dx: f64,
    pub dy: f64,
    pub dz: f64,
    pub d: f64,
    /// Sphere fit of this sighting (absent for user-supplied centres).
    pub fit: Option<Sphere>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RegistrationReport {
    pub mode: RegistrationMode,
    pub reference_scan: u16,
    pub scans: Vec<ScanReport>,
    /// Residuals of targets seen from two or more scans.
    pub targets: Vec<TargetResidual>,
    pub target_mean_m: Option<f64>,
    pub target_max_m: Option<f64>,
    pub target_rmse_m: Option<f64>,
    pub georef: Option<GeorefReport>,
    pub threshold_m: f64,
    pub pass: bool,
    /// Why `pass` is false.
    pub reasons: Vec<String>,
    /// What the passing QC does not show: scans left out untied (the trees only they saw are
    /// missing from the plot, so its stock is low).
    #[serde(default)]
    pub warnings: Vec<String>,
}
