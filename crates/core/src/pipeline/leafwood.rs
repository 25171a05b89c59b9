//! Leaf/wood separation from multi-scale eigenvalue features and connectivity. Bark and
//! branches are surfaces or lines at the scale of a few centimetres (one or two dominant
//! eigenvalues); foliage is a volume (all three comparable). A patch is wood when its
//! scattering λ₃/λ₁ is low at any of the scales — but a single leaf is a flat disc, as low
//! in scattering as bark: wood is also what connects, so the wood patches are linked into
//! pieces and a flat piece shorter than `min_piece_m` that does not stand upright (a leaf, a
//! few leaves side by side) is foliage. Every point takes its patch's class.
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
    /// A connected piece of wood patches (linked within the smallest radius) that is flat,
    /// not upright and spans less than this along its longest axis is a leaf (m; default
    /// 0.1: a leaf is 4–8 cm across, twigs and branches run on; 0 keeps every wood patch).
    pub min_piece_m: f64,
}

impl Default for LeafWoodParams {
    fn default() -> Self {
        LeafWoodParams {
            radii_m: vec![0.05, 0.1],
            max_scattering: 0.12,
            patch_divisor: 2.5,
            min_piece_m: 0.1,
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
        c.range("leafwood.min_piece_m", self.min_piece_m, 0.0, 5.0);
    }
}

#[derive(Clone, Debug, Default, Serialize)]
pub struct WoodMetrics {
    pub points: usize,
    pub wood_points: usize,
    pub patches: usize,
    /// Wood patches turned foliage: their piece was a leaf (short, flat, not upright).
    #[serde(default)]
    pub leaf_patches: usize,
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
                ..Default::default()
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
    let (wood_patch, leaf_patches) = drop_leaf_pieces(&centres, &index, wood_patch, smallest, p);
    let mask: Vec<bool> = patch_of.iter().map(|&k| wood_patch[k as usize]).collect();
    let wood_points = mask.iter().filter(|w| **w).count();
    (
        mask,
        WoodMetrics {
            points: points.len(),
            wood_points,
            patches: centres.len(),
            leaf_patches,
        },
    )
}

/// The wood patches linked (within `link` m) into pieces; a piece shorter than `min_piece_m`
/// along its longest axis, flat and not upright is a leaf and becomes foliage. The mask and
/// how many patches changed.
fn drop_leaf_pieces(
    centres: &[[f32; 3]],
    index: &Index,
    mut wood: Vec<bool>,
    link: f64,
    p: &LeafWoodParams,
) -> (Vec<bool>, usize) {
    if p.min_piece_m <= 0.0 {
        return (wood, 0);
    }
    let adj: Vec<Vec<(u32, f32)>> = centres
        .par_iter()
        .enumerate()
        .map(|(i, c)| {
            if !wood[i] {
                return Vec::new();
            }
            index
                .within(c, link as f32)
                .into_iter()
                .filter(|&j| j as usize != i && wood[j as usize])
                .map(|j| (j, 0.0))
                .collect()
        })
        .collect();
    let (label, sizes) = crate::geometry::graph::components(&adj);
    let mut members: Vec<Vec<u32>> = vec![Vec::new(); sizes.len()];
    for (i, &l) in label.iter().enumerate() {
        if wood[i] {
            members[l as usize].push(i as u32);
        }
    }
    let mut dropped = 0;
    for m in members.iter().filter(|m| !m.is_empty()) {
        // A leaf is short and flat; a twig is a line, and a glimpse of bark between leaves
        // or whorls is curved or, on a thick stem, upright (a vertical surface). (A uniform
        // segment of length L has variance L²/12 along it.)
        let leaf = Shape::of(m.iter().map(|&j| &centres[j as usize])).is_some_and(|s| {
            let v = s.values;
            (12.0 * v[2]).sqrt() < p.min_piece_m
                && v[0] < 0.05 * v[1]
                && v[1] > 0.2 * v[2]
                && s.normal().z.abs() > 0.35
        });
        if leaf {
            for &j in m {
                wood[j as usize] = false;
            }
            dropped += m.len();
        }
    }
    (wood, dropped)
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

    /// Single flat leaves (3 cm discs, 1 cm spacing, each tilted its own way, 20 cm apart)
    /// are as low in scattering as bark: the piece test makes them foliage, and keeps a thin
    /// twig (a line) and the stem.
    #[test]
    fn a_flat_leaf_is_foliage_and_a_twig_is_wood() {
        let mut pts: Vec<[f32; 3]> = Vec::new();
        for k in 0..200 {
            for a in 0..60 {
                let t = a as f32 * std::f32::consts::TAU / 60.0;
                pts.push([0.15 * t.cos(), 0.15 * t.sin(), k as f32 * 0.01]);
            }
        }
        let n_stem = pts.len();
        for k in 0..60 {
            // A 4 mm twig, 40 cm long, away from the stem.
            for a in 0..8 {
                let t = a as f32 * std::f32::consts::TAU / 8.0;
                pts.push([
                    1.0 + 0.004 * t.cos(),
                    0.004 * t.sin(),
                    1.0 + k as f32 * 0.007,
                ]);
            }
        }
        let n_wood = pts.len();
        for l in 0..100 {
            let c = [2.0 + 0.2 * (l % 10) as f32, 0.2 * (l / 10) as f32, 1.0];
            // Tilted 0–52° from the horizontal: an upright leaf stays wood (bark on a stem is
            // upright too).
            let tilt = (l % 10) as f32 * 0.1;
            let (u, v) = ([tilt.cos(), 0.0, tilt.sin()], [0.0f32, 1.0, 0.0]);
            for i in -3i32..=3 {
                for j in -3i32..=3 {
                    let (a, b) = (i as f32 * 0.01, j as f32 * 0.01);
                    if a.hypot(b) <= 0.03 {
                        pts.push([
                            c[0] + a * u[0] + b * v[0],
                            c[1] + a * u[1] + b * v[1],
                            c[2] + a * u[2] + b * v[2],
                        ]);
                    }
                }
            }
        }
        let share = |mask: &[bool], r: std::ops::Range<usize>| {
            let n = r.len() as f64;
            mask[r].iter().filter(|w| **w).count() as f64 / n
        };
        let (mask, m) = wood_mask(&pts, &LeafWoodParams::default());
        let (stem, twig, leaves) = (
            share(&mask, 0..n_stem),
            share(&mask, n_stem..n_wood),
            share(&mask, n_wood..pts.len()),
        );
        assert!(
            stem > 0.95 && twig > 0.9 && leaves < 0.1,
            "{stem} {twig} {leaves} {m:?}"
        );
        let all = LeafWoodParams {
            min_piece_m: 0.0,
            ..Default::default()
        };
        let (mask, _) = wood_mask(&pts, &all);
        assert!(
            share(&mask, n_wood..pts.len()) > 0.5,
            "without the piece test a leaf is wood"
        );
    }
}
