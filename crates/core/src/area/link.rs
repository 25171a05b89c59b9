//! UAV or airborne crowns linked to the TLS trees of the same plots, and the crown-to-tree
//! model that carries the trees' biomass to every crown: ln AGB = a + b ln(H × CD), the
//! crown's height times its diameter (Jucker et al. 2017's predictor of the stem's size).
//!
//! **Linking** (spatial intersection, then a one-to-one assignment): a tree may own a crown
//! when its stem stands inside the crown's outline or within `max_offset_m` of its apex (a
//! leaning stem), and it is tall enough to be the crown's tree (`min_height_share` of the
//! crown's height: the trees under a crown are not the crown). Pairs are taken nearest first
//! (plan distance plus height difference), each crown and tree once. A link is `ambiguous`
//! when another candidate of its crown or its tree comes within `ambiguity_m` of its cost;
//! the model learns from the links that are not.
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

use super::model::ols;
use crate::error::{Error, Result};
use crate::pipeline::crowns::Crown;

/// Linking crowns to trees and the crown model (`area.link`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct LinkParams {
    /// A stem outside a crown's outline may still own it within this plan distance of its
    /// apex (m; default 2.5).
    pub max_offset_m: f64,
    /// The tree's height over the crown's, at least (default 0.7).
    pub min_height_share: f64,
    /// A rival pair within this much of a link's cost makes it ambiguous (m; default 1).
    pub ambiguity_m: f64,
}

impl Default for LinkParams {
    fn default() -> Self {
        LinkParams {
            max_offset_m: 2.5,
            min_height_share: 0.7,
            ambiguity_m: 1.0,
        }
    }
}

/// A TLS (or field) tree of a calibration plot.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct TreeRef {
    /// Its plot.
    pub plot: String,
    /// Its id in the plot's run.
    pub tree_id: u32,
    /// Stem position (CRS m).
    pub x: f64,
    /// North.
    pub y: f64,
    /// Its height (m), when known.
    pub height_m: Option<f64>,
    /// Its AGB (kg).
    pub agb_kg: f64,
}

/// One crown–tree link.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Link {
    /// The crown.
    pub crown_id: u32,
    /// The tree's plot.
    pub plot: String,
    /// The tree.
    pub tree_id: u32,
    /// Plan distance from the stem to the apex (m).
    pub distance_m: f64,
    /// Crown height − tree height (m; `null` without the tree's).
    pub height_diff_m: Option<f64>,
    /// Another pair came close (module doc): left out of the model.
    pub ambiguous: bool,
}

/// The crown-to-tree model.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CrownFit {
    /// Intercept a.
    pub a: f64,
    /// Slope b on ln(H × CD).
    pub b: f64,
    /// Their standard errors.
    pub se: [f64; 2],
    /// Residual SD in log space.
    pub rse: f64,
    /// R² in log space.
    pub r2: f64,
    /// Links fitted (unambiguous).
    pub n: usize,
    /// Leave-one-out RMSE of a tree's AGB (kg).
    pub loo_rmse_kg: f64,
    /// The same over the mean AGB (%).
    pub loo_rmse_pct: f64,
    /// Leave-one-out mean error (kg).
    pub loo_bias_kg: f64,
}

impl CrownFit {
    /// AGB (kg) of a crown, bias corrected.
    pub fn predict(&self, c: &Crown) -> f64 {
        (self.a + self.b * size(c) + self.rse * self.rse / 2.0).exp()
    }
}

/// ln(H × CD) of a crown.
fn size(c: &Crown) -> f64 {
    (c.height_m.max(0.5) * c.diameter_m.max(0.1)).ln()
}

/// The links of `crowns` and `trees`.
pub fn link(crowns: &[Crown], trees: &[TreeRef], p: &LinkParams) -> Vec<Link> {
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (ci, c) in crowns.iter().enumerate() {
        for (ti, t) in trees.iter().enumerate() {
            let d = (c.x - t.x).hypot(c.y - t.y);
            if d > p.max_offset_m && !within(&c.outline, t.x, t.y) {
                continue;
            }
            let dh = t.height_m.map(|h| c.height_m - h);
            if t.height_m
                .is_some_and(|h| h < p.min_height_share * c.height_m)
            {
                continue;
            }
            pairs.push((d + dh.map_or(0.0, f64::abs), ci, ti));
        }
    }
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut used_c, mut used_t) = (vec![false; crowns.len()], vec![false; trees.len()]);
    let mut out = Vec::new();
    for &(cost, ci, ti) in &pairs {
        if used_c[ci] || used_t[ti] {
            continue;
        }
        (used_c[ci], used_t[ti]) = (true, true);
        let rival = pairs
            .iter()
            .any(|&(o, cj, tj)| (cj == ci) != (tj == ti) && o - cost < p.ambiguity_m);
        let (c, t) = (&crowns[ci], &trees[ti]);
        out.push(Link {
            crown_id: c.crown_id,
            plot: t.plot.clone(),
            tree_id: t.tree_id,
            distance_m: (c.x - t.x).hypot(c.y - t.y),
            height_diff_m: t.height_m.map(|h| c.height_m - h),
            ambiguous: rival,
        });
    }
    out
}

/// Whether (x, y) lies inside a crown's outline (none: no).
fn within(outline: &[[f64; 2]], x: f64, y: f64) -> bool {
    outline.len() >= 3 && crate::plot::point_in_polygon(outline, x, y)
}

/// Fewest unambiguous links the model takes.
pub const MIN_LINKS: usize = 5;

/// Fits the crown model on the unambiguous `links`.
pub fn fit(crowns: &[Crown], trees: &[TreeRef], links: &[Link]) -> Result<CrownFit> {
    let find_c = |id: u32| crowns.iter().find(|c| c.crown_id == id);
    let find_t = |l: &Link| {
        trees
            .iter()
            .find(|t| t.plot == l.plot && t.tree_id == l.tree_id)
    };
    let used: Vec<(&Crown, &TreeRef)> = links
        .iter()
        .filter(|l| !l.ambiguous)
        .filter_map(|l| Some((find_c(l.crown_id)?, find_t(l)?)))
        .filter(|(_, t)| t.agb_kg > 0.0)
        .collect();
    if used.len() < MIN_LINKS {
        return Err(Error::invalid(format!(
            "a crown-to-tree model needs at least {MIN_LINKS} crowns linked to TLS trees without ambiguity; {} linked",
            used.len()
        )));
    }
    let rows: Vec<f64> = used.iter().flat_map(|(c, _)| [1.0, size(c)]).collect();
    let x = DMatrix::from_row_slice(used.len(), 2, &rows);
    let y: Vec<f64> = used.iter().map(|(_, t)| t.agb_kg).collect();
    let o = ols(&x, &y).ok_or_else(|| {
        Error::invalid("a crown-to-tree model needs crowns of more than one size")
    })?;
    Ok(CrownFit {
        a: o.beta[0],
        b: o.beta[1],
        se: [o.cov[(0, 0)].sqrt(), o.cov[(1, 1)].sqrt()],
        rse: o.s2.sqrt(),
        r2: o.r2,
        n: used.len(),
        loo_rmse_kg: o.loo_rmse,
        loo_rmse_pct: o.loo_pct,
        loo_bias_kg: o.loo_bias,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn crown(id: u32, x: f64, h: f64, d: f64) -> Crown {
        Crown {
            crown_id: id,
            x,
            y: 0.0,
            z: h,
            height_m: h,
            area_m2: d * d * 0.785,
            diameter_m: d,
            p25_m: 0.0,
            p50_m: 0.0,
            p75_m: 0.0,
            p95_m: 0.0,
            volume_m3: 0.0,
            gap_fraction: 0.0,
            points: 10,
            edge: false,
            outline: vec![
                [x - d / 2.0, -d / 2.0],
                [x + d / 2.0, -d / 2.0],
                [x + d / 2.0, d / 2.0],
                [x - d / 2.0, d / 2.0],
            ],
        }
    }

    fn tree(id: u32, x: f64, h: f64, agb: f64) -> TreeRef {
        TreeRef {
            plot: "p".into(),
            tree_id: id,
            x,
            y: 0.3,
            height_m: Some(h),
            agb_kg: agb,
        }
    }

    #[test]
    fn crowns_link_one_to_one_and_the_model_recovers_its_law() {
        let crowns: Vec<Crown> = (0..8)
            .map(|k| {
                crown(
                    k + 1,
                    k as f64 * 10.0,
                    12.0 + 2.0 * k as f64,
                    3.0 + 0.5 * k as f64,
                )
            })
            .collect();
        // Each crown's own tree (AGB = 0.05 (H·CD)^1.6), a suppressed tree under crown 3, and
        // a second tall stem right beside crown 6's tree (ambiguous).
        let mut trees: Vec<TreeRef> = crowns
            .iter()
            .map(|c| {
                tree(
                    c.crown_id,
                    c.x + 0.4,
                    c.height_m - 0.5,
                    0.05 * (c.height_m * c.diameter_m).powf(1.6),
                )
            })
            .collect();
        trees.push(tree(20, 20.5, 7.0, 30.0));
        trees.push(tree(21, 50.2, 21.8, 400.0));
        let links = link(&crowns, &trees, &LinkParams::default());
        assert_eq!(links.len(), 8);
        assert!(links.iter().all(|l| l.tree_id < 20 || l.ambiguous));
        assert_eq!(links.iter().filter(|l| l.ambiguous).count(), 1, "{links:?}");
        let f = fit(&crowns, &trees, &links).unwrap_or_else(|e| panic!("{e}"));
        assert!(
            (f.b - 1.6).abs() < 1e-6 && (f.a - 0.05f64.ln()).abs() < 1e-6,
            "{f:?}"
        );
        assert_eq!(f.n, 7);
        let e = fit(&crowns, &trees, &links[..3])
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("at least 5"), "{e}");
    }
}
