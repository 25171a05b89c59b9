//! The surfaces that stay put between campaigns — the ground and the trees' lower stems — kept
//! from every run, thinned, so that a later campaign can be co-registered to this one by ICP
//! and its terrain compared by M3C2 (`change`) without storing the whole cloud.
use serde::{Deserialize, Serialize};

use crate::cloud::{Cloud, class};
use crate::error::Result;
use crate::params::check::Check;

/// What a run keeps of its stable surfaces (`stable.laz`; the service stores it beside the run).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct StableParams {
    /// Keep them (default true; off, a later change has no ICP refinement, stumps or M3C2).
    pub enabled: bool,
    /// A point within this of the DTM is ground (m; default 0.15: litter and the DTM's own
    /// error, not the shrubs the ground class of 0.25 m still holds).
    pub ground_m: f64,
    /// A segmented tree's points up to this above the ground are its lower stem (m; default
    /// 3.5: the ICP band reaches 3 m, and a later campaign's terrain may sit a little lower).
    pub top_m: f64,
    /// Voxel of the kept ground (m; default 0.05: ~80 points in an M3C2 cylinder of 0.25 m,
    /// and a hectare stays at 4 × 10⁶ points at most).
    pub ground_voxel_m: f64,
    /// Voxel of the kept stem points (m; default 0.01: a 10 cm stem keeps its curvature).
    pub stem_voxel_m: f64,
}

impl Default for StableParams {
    fn default() -> Self {
        StableParams {
            enabled: true,
            ground_m: 0.15,
            top_m: 3.5,
            ground_voxel_m: 0.05,
            stem_voxel_m: 0.01,
        }
    }
}

impl StableParams {
    /// Range checks naming each field that fails (under `stable.`).
    pub fn validate(&self, c: &mut Check) {
        c.range("stable.ground_m", self.ground_m, 0.01, 1.0);
        c.range("stable.top_m", self.top_m, 0.5, 10.0);
        c.range("stable.ground_voxel_m", self.ground_voxel_m, 0.0, 1.0);
        c.range("stable.stem_voxel_m", self.stem_voxel_m, 0.0, 0.2);
    }
}

/// The ground (class 2; no tree's point) and the segmented trees' lower stems (class 5) of
/// the cleaned `cloud`, each thinned to its voxel; empty when `p.enabled` is off. `hag` is the height above the
/// DTM per point, `members` the trees' point indices.
pub(crate) fn surfaces(
    cloud: &Cloud,
    hag: &[f32],
    members: &[Vec<u32>],
    p: &StableParams,
) -> Result<Cloud> {
    let mut out = Cloud::with_origin(cloud.origin);
    if !p.enabled || cloud.is_empty() {
        return Ok(out);
    }
    // A tree's foot is no ground: it grows between campaigns, and the terrain's change
    // must not read a stem's growth as soil.
    let mut stem = vec![false; cloud.len()];
    for &i in members.iter().flatten() {
        stem[i as usize] = hag[i as usize] <= p.top_m as f32;
    }
    let ground: Vec<bool> = (0..cloud.len())
        .map(|i| hag[i].abs() <= p.ground_m as f32 && !stem[i])
        .collect();
    for (keep, voxel, code) in [
        (&ground, p.ground_voxel_m, class::GROUND),
        (&stem, p.stem_voxel_m, class::HIGH_VEGETATION),
    ] {
        let part = cloud.select(keep);
        if part.is_empty() {
            continue;
        }
        let mut part = super::clean::voxel(&part, voxel)?;
        part.class.fill(code);
        part.attrs = Default::default();
        out.append(&part);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ground_and_lower_stems_are_kept_thinned_and_the_rest_left_out() {
        let mut pts = Vec::new();
        // A 1 m square of ground at 1 cm, a stem column at 5 mm steps to 6 m, a shrub.
        for i in 0..100 {
            for j in 0..100 {
                pts.push([i as f64 * 0.01, j as f64 * 0.01, 0.0]);
            }
        }
        for k in 0..1200 {
            pts.push([2.0, 2.0, k as f64 * 0.005]);
        }
        pts.push([3.0, 3.0, 1.0]);
        let cloud = Cloud::from_world(&pts, 0);
        let hag: Vec<f32> = cloud.xyz.iter().map(|q| q[2]).collect();
        let members = vec![(10_000..11_200).collect::<Vec<u32>>()];
        let s = surfaces(&cloud, &hag, &members, &StableParams::default()).unwrap();
        let ground = s.class.iter().filter(|&&c| c == class::GROUND).count();
        let stem: Vec<f32> = (0..s.len())
            .filter(|&i| s.class[i] == class::HIGH_VEGETATION)
            .map(|i| s.xyz[i][2])
            .collect();
        // A 1 m square at 5 cm voxels; the stem's foot is no ground.
        assert_eq!(ground, 400);
        assert!(stem.iter().all(|&z| z <= 3.5 + 0.01));
        assert!((349..=352).contains(&stem.len()), "{}", stem.len());
        assert!(
            !s.xyz.iter().any(|q| (q[0] - 3.0).abs() < 0.01),
            "the shrub"
        );
        let off = StableParams {
            enabled: false,
            ..Default::default()
        };
        assert!(surfaces(&cloud, &hag, &members, &off).unwrap().is_empty());
    }
}
