//! The terrain's change between the campaigns (the soil-change method of the source
//! documents): M3C2 on the ground of the two runs' stable clouds, the later one brought into
//! the earlier's frame by the co-registration, whose error (at least
//! `m3c2.registration_error_m`) joins every level of detection.
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::Epoch;
use super::m3c2::{self, M3c2, M3c2Metrics, M3c2Params};
use crate::cloud::class;
use crate::error::Result;
use crate::geometry::raster::Raster;
use crate::pipeline::register::rigid::Similarity;

/// The terrain's change: M3C2's statistics and its DoD raster, in the earlier campaign's
/// frame.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SurfaceChange {
    /// Counts, share significant and distance statistics (positive: the later ground is
    /// higher).
    pub metrics: M3c2Metrics,
    /// The co-registration error every level of detection carries (m): the co-registration's
    /// own at the error radius, never below `m3c2.registration_error_m`.
    pub registration_error_m: f64,
    /// World coordinates of the frame's zero the DoD's cells are local to.
    pub origin: [f64; 3],
    /// Mean distance per cell of the measured core points (m; NaN: none), local to `origin`.
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub dod: Raster,
    /// The core points (written to change_m3c2.laz and its CSV; not in the JSON).
    #[serde(skip)]
    pub core: Vec<m3c2::CorePoint>,
}

/// M3C2 from `from`'s ground to `to`'s, `to` taken into `from`'s frame by `to_from`; `None`
/// when a campaign kept no ground (no stable cloud).
pub fn terrain(
    from: &Epoch,
    to: &Epoch,
    to_from: &Similarity,
    coregistration_error_m: Option<f64>,
    p: &M3c2Params,
) -> Result<Option<SurfaceChange>> {
    let (Some(a), Some(b)) = (&from.cloud, &to.cloud) else {
        return Ok(None);
    };
    let ground = |c: &crate::cloud::Cloud| -> Vec<usize> {
        (0..c.len())
            .filter(|&i| c.class[i] == class::GROUND)
            .collect()
    };
    let (ga, gb) = (ground(a), ground(b));
    if ga.is_empty() || gb.is_empty() {
        return Ok(None);
    }
    let reference: Vec<[f32; 3]> = ga.iter().map(|&i| a.xyz[i]).collect();
    let o = Vector3::from(a.origin);
    let compared: Vec<[f32; 3]> = gb
        .iter()
        .map(|&i| {
            let w = to_from.apply(&Vector3::from(b.world(i))) - o;
            [w.x as f32, w.y as f32, w.z as f32]
        })
        .collect();
    // A floor: a formal or jackknife error of a few hundredths of a millimetre (a clean
    // synthetic plot) would make every level of detection the roughness's alone, and
    // real co-registrations are not that good.
    let registration_error_m =
        coregistration_error_m.map_or(p.registration_error_m, |e| e.max(p.registration_error_m));
    let p = M3c2Params {
        registration_error_m,
        ..p.clone()
    };
    let (M3c2 { core, dod }, metrics) = m3c2::run(&reference, &compared, None, &p)?;
    Ok(Some(SurfaceChange {
        metrics,
        registration_error_m,
        origin: a.origin,
        dod,
        core,
    }))
}
