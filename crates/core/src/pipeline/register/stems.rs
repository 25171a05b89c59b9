//! Marker-free coarse registration, the forest way: each scan's own stem map (breast-height
//! centres and diameters from the plot's stem detection) is matched to the stems of the scans
//! already tied, by rotation- and translation-invariant triangles of stems of similar diameter,
//! scored one-to-one on all stems; a layout that a different motion explains nearly as well is
//! refused as ambiguous. ICP on stable surfaces refines what this finds.
use nalgebra::Vector3;

use super::matching::{self, Match};
use super::rigid::Similarity;
use crate::cloud::Cloud;
use crate::params::Params;
use crate::pipeline::survey::Survey;
use crate::pipeline::{clean, dbh, ground, stems};

/// One scan's stems: breast-height centres in the registration's working frame and diameters.
#[derive(Clone, Debug, Default)]
pub(crate) struct StemMap {
    pub centres: Vec<Vector3<f64>>,
    pub dbh_m: Vec<f64>,
}

/// The stems of one scan through the plot's own chain (clean → ground → stems → DBH), so the
/// stems a scan contributes are those its processing would find. A scan whose chain fails
/// (too few points, no ground) has no stems.
pub(crate) fn stem_map(mut scan: Cloud, p: &Params) -> StemMap {
    // Its intensity and colour would only be averaged by the subsampling and dropped.
    scan.attrs = Default::default();
    let Ok((cleaned, _)) = clean::run(scan, &p.clean, &p.noise, &Survey::default()) else {
        return StemMap::default();
    };
    let Some(index) = cleaned.index.as_ref() else {
        return StemMap::default();
    };
    let cloud = &cleaned.cloud;
    let Ok((g, _)) = ground::run(cloud, &p.ground, &Survey::default()) else {
        return StemMap::default();
    };
    let (cands, sm) = stems::detect(cloud, &g.hag, index, &cleaned.strict, &p.stems, None);
    let ctx = dbh::Context::new(cloud, &g, index, (&p.dbh, &p.stems), sm.spacing_m);
    let (found, _) = dbh::fit_all(&cands, &ctx);
    let mut map = StemMap::default();
    for s in found.iter().filter(|s| s.dbh.diameter_cm > 0.0) {
        map.centres
            .push(Vector3::new(s.dbh.x, s.dbh.y, s.z_ground + s.dbh.height_m));
        map.dbh_m.push(s.dbh.diameter_cm / 100.0);
    }
    map
}

/// Why a scan's stems could not tie it.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Refusal {
    /// Fewer common stems than the minimum (count found in the scan, best match).
    TooFew { found: usize, matched: usize },
    /// Two different motions explain the stems nearly equally (matches of each).
    Ambiguous { best: usize, rival: usize },
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Refusal::TooFew { found, matched } => write!(
                f,
                "too few common stems ({matched} matched of {found} found in the scan)"
            ),
            Refusal::Ambiguous { best, rival } => write!(
                f,
                "ambiguous stem layout: two different motions match {best} and {rival} stems"
            ),
        }
    }
}

/// Matches `scan`'s stems onto `map` (stems in the reference frame), in plan: scanners are
/// levelled, and the height of breast height above each scan's own terrain differs by
/// decimetres. Diameters agree within `max(3 cm, 30 %)` — a single scan sees half a stem (less
/// of a big one), so its diameter is rougher than the plot's.
pub(crate) fn tie(
    map: &StemMap,
    scan: &StemMap,
    tol: f64,
    min_matches: usize,
    accept: &dyn Fn(&Similarity) -> bool,
) -> Result<Match, Refusal> {
    let same = |i: usize, j: usize| {
        let (a, b) = (map.dbh_m[i], scan.dbh_m[j]);
        (a - b).abs() <= 0.03f64.max(0.3 * a.max(b))
    };
    let rules = matching::Rules {
        same: &same,
        level: true,
        accept,
    };
    let found = matching::search_all(&map.centres, &scan.centres, tol, &rules);
    let matched = found.best.as_ref().map_or(0, |m| m.pairs.len());
    let Some(best) = found.best.filter(|m| m.pairs.len() >= min_matches) else {
        return Err(Refusal::TooFew {
            found: scan.centres.len(),
            matched,
        });
    };
    // A chance motion puts 3 stems on 3 others; a rival that comes within one stem of the best
    // (and is itself above chance) means the layout cannot tell the two apart.
    if let Some(r) = found
        .rival
        .filter(|r| r.pairs.len() > 3 && r.pairs.len() + 1 >= matched)
    {
        return Err(Refusal::Ambiguous {
            best: matched,
            rival: r.pairs.len(),
        });
    }
    Ok(best)
}

impl StemMap {
    /// Adds the stems of a tied scan (moved by `t`) that match none already in the map.
    pub(crate) fn extend(&mut self, scan: &StemMap, t: &Similarity, matched: &[(usize, usize)]) {
        for (j, (c, d)) in scan.centres.iter().zip(&scan.dbh_m).enumerate() {
            if matched.iter().all(|m| m.1 != j) {
                self.centres.push(t.apply(c));
                self.dbh_m.push(*d);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    fn plot() -> StemMap {
        let mut m = StemMap::default();
        for k in 0..14 {
            let f = k as f64;
            m.centres.push(Vector3::new(
                (f * 2.3).sin() * 12.0 + f * 0.4,
                (f * 1.7).cos() * 11.0,
                1.3 + 0.05 * f,
            ));
            m.dbh_m.push(0.12 + 0.03 * (k % 7) as f64);
        }
        m
    }

    fn moved(m: &StemMap, t: &Similarity, keep: impl Fn(usize) -> bool) -> StemMap {
        let inv = super::super::icp::inverse(t);
        let mut out = StemMap::default();
        for (k, (c, d)) in m.centres.iter().zip(&m.dbh_m).enumerate() {
            if keep(k) {
                out.centres
                    .push(inv.apply(c) + Vector3::new(0.01, -0.01, 0.0));
                out.dbh_m.push(d * 1.1);
            }
        }
        out
    }

    #[test]
    fn a_turned_subset_of_stems_ties_to_the_map() {
        let map = plot();
        let t = Similarity {
            rotation: *Rotation3::from_euler_angles(0.002, -0.001, 2.4).matrix(),
            translation: Vector3::new(-14.0, 6.0, 0.3),
            scale: 1.0,
        };
        let scan = moved(&map, &t, |k| k % 4 != 0);
        let m = tie(&map, &scan, 0.1, 4, &|_| true).unwrap();
        assert_eq!(m.pairs.len(), scan.centres.len());
        let p = Vector3::new(20.0, 0.0, 1.3);
        assert!((m.transform.apply(&p) - t.apply(&p)).norm() < 0.05);
    }

    #[test]
    fn too_few_or_symmetric_stems_are_refused() {
        let map = plot();
        let t = Similarity::default();
        let few = moved(&map, &t, |k| k < 3);
        assert!(matches!(
            tie(&map, &few, 0.1, 4, &|_| true),
            Err(Refusal::TooFew { found: 3, .. })
        ));
        // Six equal stems on a regular hexagon: every turn by 60° fits them all.
        let mut hex = StemMap::default();
        for k in 0..6 {
            let a = k as f64 * std::f64::consts::FRAC_PI_3;
            hex.centres
                .push(Vector3::new(5.0 * a.cos(), 5.0 * a.sin(), 1.3));
            hex.dbh_m.push(0.3);
        }
        assert!(matches!(
            tie(&hex, &hex.clone(), 0.1, 4, &|_| true),
            Err(Refusal::Ambiguous { best: 6, rival: 6 })
        ));
    }
}
