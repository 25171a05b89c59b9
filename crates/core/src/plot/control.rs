//! Field control data: what the crew measured to tie the scans together and to the map —
//! target centres from the scanner's software, ground control and check points, approximate
//! station poses, station names. It is part of the plot metadata; how the scans are tied is
//! `params.register` (the registration stage's parameters).
use serde::{Deserialize, Serialize};

/// One ground control or check point: its coordinates in the scan frame and on the map.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Gcp {
    pub id: String,
    pub scan: [f64; 3],
    pub map: [f64; 3],
    /// Held out of the fit and used only to check it.
    #[serde(default)]
    pub check: bool,
}

/// A target centre measured by the scanner's own software, in that scan's coordinates.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct TargetIn {
    /// Scan index (0 = first scan uploaded / listed).
    pub scan: u16,
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// What was measured in the field to tie the scans (part of the plot metadata); how they are
/// tied is `params.register`.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Registration {
    /// Target centres from the scanner software; scans listed here skip detection.
    #[serde(default)]
    pub targets: Vec<TargetIn>,
    /// Control and check points, scan coordinates in the frame of scan 0.
    #[serde(default)]
    pub gcps: Vec<Gcp>,
    /// Approximate station poses from the field (GNSS, compass), per scan.
    #[serde(default)]
    pub stations: Vec<StationPrior>,
    /// Station name per scan index (uploads named with `?station=`); empty for none.
    #[serde(default)]
    pub names: Vec<String>,
}

/// A station's approximate pose measured in the field (a GNSS antenna over the scanner, a
/// compass): it restricts the marker-free search to motions within its tolerances, and the
/// registered pose is checked against it — never trusted: a scan registered outside its prior
/// fails the QC, naming both.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct StationPrior {
    /// Scan index (0 = first scan uploaded / listed).
    pub scan: u16,
    /// Scanner position in the plot frame (m); the scanner is the origin of its scan's frame.
    pub x: f64,
    /// See `x`.
    pub y: f64,
    /// Turn of the scan frame about the vertical, counter-clockwise from the plot frame's
    /// axes (degrees).
    pub yaw_deg: f64,
    /// How far the position may be off (m; a handheld GNSS under canopy: 5).
    #[serde(default = "prior_tolerance_m")]
    pub tolerance_m: f64,
    /// How far the heading may be off (degrees; a compass near a steel tripod: 15).
    #[serde(default = "prior_tolerance_deg")]
    pub yaw_tolerance_deg: f64,
}

pub fn prior_tolerance_m() -> f64 {
    5.0
}

pub fn prior_tolerance_deg() -> f64 {
    15.0
}

impl StationPrior {
    /// Finite position and heading, positive finite tolerances.
    pub fn is_valid(&self) -> bool {
        [self.x, self.y, self.yaw_deg].iter().all(|v| v.is_finite())
            && [self.tolerance_m, self.yaw_tolerance_deg]
                .iter()
                .all(|t| *t > 0.0 && t.is_finite())
    }
}
