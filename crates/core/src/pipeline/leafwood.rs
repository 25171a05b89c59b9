//! Leaf/wood separation from multi-scale eigenvalue features. Bark and branches are surfaces
//! or lines at the scale of a few centimetres (one or two dominant eigenvalues); foliage is a
//! volume (all three comparable). A patch is wood when its scattering λ₃/λ₁ is low at any of
//! the scales, and every point takes its patch's class.
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::geometry::{Index, Shape};
use crate::params::check::Check;

/// Leaf/wood separation.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct LeafWoodParams {
    /// Neighbourhood radii of the features, smallest first (m).
    pub radii_m: Vec<f64>,
    /// A patch is wood when its scattering λ₃/λ₁ stays below this at some scale.
    pub max_scattering: f64,
    /// Patches are the smallest radius divided by this.
    pub patch_divisor: f64,
}

impl Default for LeafWoodParams {
    fn default() -> Self {
        LeafWoodParams {
            radii_m: vec![0.05, 0.1],
            max_scattering: 0.12,
            patch_divisor: 2.5,
        }
    }
}

impl LeafWoodParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.count("leafwood.radii_m (count)", self.radii_m.len(), 1, 8);
        for (k, r) in self.radii_m.iter().enumerate() {
            c.range(&format!("leafwood.radii_m[{k}]"), *r, 0.005, 2.0);
        }
        c.range("leafwood.max_scattering", self.max_scattering, 0.0, 1.0);
        c.range("leafwood.patch_divisor", self.patch_divisor, 1.0, 20.0);
    }
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct WoodMetrics {
    pub points: usize,
    pub wood_points: usize,
    pub patches: usize,
}

impl LeafWoodParams {
    /// The radii scaled so that the smallest is at least five point spacings and eight times
    /// the bark noise (m): below that, noise alone makes a bark surface scatter like foliage
    /// (λ₃/λ₁ ≈ 4σ²/r² for a disc of radius r).
    pub(crate) fn adapted(&self, spacing: f64, noise: f64) -> LeafWoodParams {
        let smallest = self.radii_m.iter().copied().fold(f64::INFINITY, f64::min);
        if !smallest.is_finite() || smallest <= 0.0 {
            return self.clone();
        }
        let k = (5.0 * spacing / smallest)
            .max(8.0 * noise / smallest)
            .max(1.0);
        LeafWoodParams {
            radii_m: self.radii_m.iter().map(|r| r * k).collect(),
            ..self.clone()
        }
    }
}

/// Wood flag per point.
pub fn wood_mask(points: &[[f32; 3]], p: &LeafWoodParams) -> (Vec<bool>, WoodMetrics) {
    let smallest = p.radii_m.iter().copied().fold(f64::INFINITY, f64::min);
    if points.is_empty() || !smallest.is_finite() {
        return (
            vec![true; points.len()],
            WoodMetrics {
                points: points.len(),
                wood_points: points.len(),
                patches: 0,
            },
        );
    }
    let (centres, members) = crate::geometry::voxel::patches(points, smallest / p.patch_divisor);
    let mut patch_of = vec![0u32; points.len()];
    for (k, m) in members.iter().enumerate() {
        for &i in m {
            patch_of[i as usize] = k as u32;
        }
    }
    let Some(index) = Index::new(&centres) else {
        return (vec![true; points.len()], WoodMetrics::default());
    };
    let wood_patch: Vec<bool> = centres
        .par_iter()
        .map(|c| {
            p.radii_m.iter().any(|&r| {
                let nb = index.within(c, r as f32);
                nb.len() >= 5
                    && Shape::values_of(nb.iter().map(|&j| &centres[j as usize]))
                        .is_some_and(|v| v[0] < p.max_scattering * v[2].max(1e-18))
            })
        })
        .collect();
    let mask: Vec<bool> = patch_of.iter().map(|&k| wood_patch[k as usize]).collect();
    let wood_points = mask.iter().filter(|w| **w).count();
    (
        mask,
        WoodMetrics {
            points: points.len(),
            wood_points,
            patches: centres.len(),
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stems_are_wood_and_a_leaf_cloud_is_not() {
        let mut pts = Vec::new();
        // A stem surface (r = 0.15 m) and a 0.5 m cube of scattered "leaves" (a crown clump).
        for k in 0..200 {
            for a in 0..60 {
                let t = a as f32 * std::f32::consts::TAU / 60.0;
                pts.push([0.15 * t.cos(), 0.15 * t.sin(), k as f32 * 0.01]);
            }
        }
        let n_stem = pts.len();
        let mut s = 12345u64;
        let mut u = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 33) as f32 / (1u64 << 31) as f32) - 0.5
        };
        for _ in 0..20000 {
            pts.push([3.0 + 0.5 * u(), 3.0 + 0.5 * u(), 1.0 + 0.5 * u()]);
        }
        let (mask, m) = wood_mask(&pts, &LeafWoodParams::default());
        let stem_wood = mask[..n_stem].iter().filter(|w| **w).count() as f64 / n_stem as f64;
        let leaf_wood =
            mask[n_stem..].iter().filter(|w| **w).count() as f64 / (pts.len() - n_stem) as f64;
        assert!(
            stem_wood > 0.95 && leaf_wood < 0.05,
            "{stem_wood} {leaf_wood} {m:?}"
        );
    }
}
