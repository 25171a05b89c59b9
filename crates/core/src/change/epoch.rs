//! Epoch co-registration: the later campaign put into the frame of the earlier one. With
//! monuments measured in both, a rigid fit of their positions (a 7-parameter similarity beside
//! it as a check), a monument that moved beyond `monument_tolerance_m` named and left out;
//! without them, marker-free from the stems (breast-height centres stay where they are while a
//! tree grows), then ICP on the ground and lower stems when both runs wrote their classified
//! cloud (`icp`). The uncertainty is the jackknife spread of the fit at `error_radius_m`, or
//! ICP's own (formal and by sector) when it refined the stems' transform.
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::icp::{self, Surface, SurfaceIcp};
use super::{ChangeParams, Epoch, Monument};
use crate::error::{Error, Result};
use crate::pipeline::register::matching::constellation;
use crate::pipeline::register::rigid::{self, Similarity};

/// What tied the two campaigns.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Monuments measured in both campaigns.
    Monuments,
    /// Monuments measured in both campaigns (moved ones named and left out), refined by ICP on
    /// the ground and lower stems, which agreed with them within their error.
    MonumentsIcp,
    /// The stems' breast-height centres (marker-free).
    Stems,
    /// The stems' breast-height centres, refined by ICP on the ground and lower stems
    /// (marker-free).
    StemsIcp,
}

/// One monument's movement between the campaigns: its later position under the fit minus its
/// earlier one (m).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct MonumentMove {
    /// The monument.
    pub id: String,
    /// Movement east (m).
    pub dx: f64,
    /// Movement north (m).
    pub dy: f64,
    /// Movement up (m).
    pub dz: f64,
    /// Its length (m).
    pub d: f64,
    /// It moved beyond the tolerance and was left out of the fit.
    pub moved: bool,
}

/// How the later campaign was put into the frame of the earlier one, and whether to trust it.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Coregistration {
    /// Monuments or stems.
    pub method: Method,
    /// Row-major 4×4, later campaign's coordinates → earlier campaign's.
    pub matrix: [[f64; 4]; 4],
    /// Rotation of the transform (degrees).
    pub rotation_deg: f64,
    /// Translation of the transform (m).
    pub translation_m: [f64; 3],
    /// Monuments or stems the fit used.
    pub used: usize,
    /// RMS residual of those (m).
    pub rmse_m: f64,
    /// Scale of the 7-parameter similarity fit on the same pairs, as a check (ppm; a rigid
    /// pair of campaigns shows a few ppm).
    pub similarity_scale_ppm: Option<f64>,
    /// RMS residual of that similarity (m).
    pub similarity_rmse_m: Option<f64>,
    /// Jackknife SD of where the transform puts a point `params.error_radius_m` from the centre
    /// of the fit, the largest over four directions (m).
    pub error_at_radius_m: Option<f64>,
    /// Every monument found in both campaigns with its movement (empty marker-free).
    pub monuments: Vec<MonumentMove>,
    /// Monuments left out as moved.
    pub moved: Vec<String>,
    /// Monuments measured in one campaign only.
    pub unpaired: Vec<String>,
    /// ICP on the ground and lower stems from this transform: the refinement of a
    /// marker-free one (it failed its QC when `method` is still `stems`), a check of a
    /// monument one; `null` when a run wrote no classified cloud or ICP is off.
    #[serde(default)]
    pub icp: Option<SurfaceIcp>,
    /// QC verdict.
    pub pass: bool,
    /// Why `pass` is false.
    pub reasons: Vec<String>,
}

/// `c`'s transform set to `t` (the figures that describe it; the residuals stay those of
/// the fit that made `c`).
fn set_transform(c: &mut Coregistration, t: &Similarity) {
    c.matrix = t.matrix();
    c.rotation_deg = t.angle_deg();
    c.translation_m = t.translation.into();
}

/// Co-registers `to` into the frame of `from`: monuments when enough are measured in both,
/// else the stems. The transform takes `to`'s coordinates into `from`'s. No tie at all is an
/// error naming what was missing.
pub fn coregister(
    from: &Epoch,
    to: &Epoch,
    p: &ChangeParams,
) -> Result<(Coregistration, Similarity)> {
    let (pairs, unpaired) = monument_pairs(&from.monuments, &to.monuments);
    let surfaces = surfaces(from, to, p);
    if pairs.len() >= p.min_monuments {
        let (mut c, t) = by_monuments(&pairs, unpaired, p)?;
        // The monuments are the primary tie: ICP starts from their fit, and its transform
        // replaces theirs only when it passes and agrees with them within their own error.
        let Some((sa, sb)) = &surfaces else {
            return Ok((c, t));
        };
        let (refined, r) = icp::refine(sa, sb, &t, p.error_radius_m, &p.icp);
        let bound = p.icp.monument_agreement * c.error_at_radius_m.unwrap_or(0.0);
        let agrees = r.pass && r.correction_m <= bound;
        if agrees {
            c.method = Method::MonumentsIcp;
            c.error_at_radius_m = Some(r.error_at_radius_m());
            set_transform(&mut c, &refined);
        }
        c.icp = Some(r);
        return Ok((c, if agrees { refined } else { t }));
    }
    let (a, b) = (stems(from), stems(to));
    // The coarse match on the largest stems only: the constellation search grows with a high
    // power of the stems, and the refits below pair all of them.
    let (ca, cb) = (largest(from, p.coarse_stems), largest(to, p.coarse_stems));
    let Some(m) = constellation(&ca, &cb, p.stem_tolerance_m) else {
        return Err(Error::invalid(format!(
            "the campaigns could not be co-registered: {} monuments in both (at least {} needed) and no common stem pattern ({} and {} stems)",
            pairs.len(),
            p.min_monuments,
            a.len(),
            b.len()
        )));
    };
    let (on_stems, used) = refine_on_stems(&a, &b, m.transform, p);
    // A refinement that fails its QC leaves the stems' transform as it was.
    let (t, icp) = match &surfaces {
        Some((sa, sb)) => {
            let (t, r) = icp::refine(sa, sb, &on_stems, p.error_radius_m, &p.icp);
            (t, Some(r))
        }
        None => (on_stems, None),
    };
    let refined = icp.as_ref().filter(|r| r.pass);
    let method = refined.map_or(Method::Stems, |_| Method::StemsIcp);
    let (from_pts, to_pts): (Vec<_>, Vec<_>) = used.iter().map(|&(i, j)| (a[i], b[j])).unzip();
    let mut c = report(method, &t, &from_pts, &to_pts, p);
    if let Some(r) = refined {
        c.error_at_radius_m = Some(r.error_at_radius_m());
    }
    c.icp = icp;
    c.unpaired = unpaired;
    if used.len() < p.min_stems {
        c.pass = false;
        c.reasons.push(format!(
            "{} stems matched, at least {} needed",
            used.len(),
            p.min_stems
        ));
    }
    Ok((c, t))
}

/// Both campaigns' stable surfaces for ICP, when it is on and both runs wrote their
/// classified cloud.
fn surfaces(from: &Epoch, to: &Epoch, p: &ChangeParams) -> Option<(Surface, Surface)> {
    if !p.icp.enabled {
        return None;
    }
    Some((Surface::of(from, &p.icp)?, Surface::of(to, &p.icp)?))
}

/// Monuments measured in both campaigns (earlier, later position), and the ids seen in one.
type Pairs = Vec<(String, Vector3<f64>, Vector3<f64>)>;

fn monument_pairs(a: &[Monument], b: &[Monument]) -> (Pairs, Vec<String>) {
    let mut pairs = Vec::new();
    let mut unpaired = Vec::new();
    for m in a {
        match b.iter().find(|n| n.id == m.id) {
            Some(n) => pairs.push((m.id.clone(), m.xyz.into(), n.xyz.into())),
            None => unpaired.push(m.id.clone()),
        }
    }
    unpaired.extend(
        b.iter()
            .filter(|n| a.iter().all(|m| m.id != n.id))
            .map(|n| n.id.clone()),
    );
    (pairs, unpaired)
}

/// The rigid fit on the monuments, dropping the one with the worst leave-one-out residual
/// while it exceeds the tolerance and enough remain.
fn by_monuments(
    pairs: &Pairs,
    unpaired: Vec<String>,
    p: &ChangeParams,
) -> Result<(Coregistration, Similarity)> {
    let mut kept: Vec<usize> = (0..pairs.len()).collect();
    let fit_of = |idx: &[usize]| {
        let (a, b): (Vec<_>, Vec<_>) = idx.iter().map(|&i| (pairs[i].1, pairs[i].2)).unzip();
        rigid::fit(&b, &a, false)
    };
    while kept.len() > p.min_monuments {
        let worst = kept
            .iter()
            .filter_map(|&i| {
                let others: Vec<usize> = kept.iter().copied().filter(|&k| k != i).collect();
                let t = fit_of(&others)?;
                Some((i, (t.apply(&pairs[i].2) - pairs[i].1).norm()))
            })
            .max_by(|x, y| x.1.total_cmp(&y.1));
        match worst {
            Some((i, d)) if d > p.monument_tolerance_m => kept.retain(|&k| k != i),
            _ => break,
        }
    }
    let t = fit_of(&kept).ok_or_else(|| {
        Error::invalid("the monuments measured in both campaigns are collinear: no fit")
    })?;
    let (a, b): (Vec<_>, Vec<_>) = kept.iter().map(|&i| (pairs[i].1, pairs[i].2)).unzip();
    let mut c = report(Method::Monuments, &t, &a, &b, p);
    for (i, (id, pa, pb)) in pairs.iter().enumerate() {
        let v = t.apply(pb) - pa;
        let moved = !kept.contains(&i);
        if moved {
            c.moved.push(id.clone());
        } else if v.norm() > p.monument_tolerance_m {
            c.pass = false;
            c.reasons.push(format!(
                "monument {id} is off by {:.4} m but too few others remain to leave it out",
                v.norm()
            ));
        }
        c.monuments.push(MonumentMove {
            id: id.clone(),
            dx: v.x,
            dy: v.y,
            dz: v.z,
            d: v.norm(),
            moved,
        });
    }
    c.unpaired = unpaired;
    Ok((c, t))
}

/// Breast-height stem centres of a campaign (m): the DBH height above the terrain under each
/// stem, so a tree's growth does not move it.
fn stems(e: &Epoch) -> Vec<Vector3<f64>> {
    let bh = e.summary.provenance.params.dbh.height_m;
    e.trees
        .iter()
        .filter(|t| t.row.dbh_cm.is_some())
        .map(|t| Vector3::new(t.row.x, t.row.y, t.row.z_ground + bh))
        .collect()
}

/// The breast-height centres (as [`stems`]) of the `k` stems of largest DBH.
fn largest(e: &Epoch, k: usize) -> Vec<Vector3<f64>> {
    let bh = e.summary.provenance.params.dbh.height_m;
    let mut by_dbh: Vec<(f64, Vector3<f64>)> = e
        .trees
        .iter()
        .filter_map(|t| {
            let d = t.row.dbh_cm?;
            Some((d, Vector3::new(t.row.x, t.row.y, t.row.z_ground + bh)))
        })
        .collect();
    by_dbh.sort_by(|x, y| y.0.total_cmp(&x.0));
    by_dbh.into_iter().take(k).map(|s| s.1).collect()
}

/// Iterates nearest stems within the tolerance and a rigid refit, twice tightening to a
/// third of the residual spread; returns the transform and the pairs it rests on.
fn refine_on_stems(
    a: &[Vector3<f64>],
    b: &[Vector3<f64>],
    mut t: Similarity,
    p: &ChangeParams,
) -> (Similarity, Vec<(usize, usize)>) {
    let mut tol = p.stem_tolerance_m;
    let mut pairs = Vec::new();
    for _ in 0..5 {
        let near = nearest_pairs(a, b, &t, tol);
        if near.len() < 3 {
            break;
        }
        let (pa, pb): (Vec<_>, Vec<_>) = near.iter().map(|&(i, j, _)| (a[i], b[j])).unzip();
        let Some(next) = rigid::fit(&pb, &pa, false) else {
            break;
        };
        t = next;
        let res: Vec<Vector3<f64>> = near
            .iter()
            .map(|&(i, j, _)| t.apply(&b[j]) - a[i])
            .collect();
        tol = (3.0 * rigid::rmse(&res)).clamp(0.005, p.stem_tolerance_m);
        pairs = near.iter().map(|&(i, j, _)| (i, j)).collect();
    }
    (t, pairs)
}

/// Each `b` stem under `t` with its nearest `a` stem within `tol`, one to one (mutual nearest).
fn nearest_pairs(
    a: &[Vector3<f64>],
    b: &[Vector3<f64>],
    t: &Similarity,
    tol: f64,
) -> Vec<(usize, usize, f64)> {
    let moved: Vec<Vector3<f64>> = b.iter().map(|q| t.apply(q)).collect();
    let nearest = |q: &Vector3<f64>, set: &[Vector3<f64>]| {
        set.iter()
            .enumerate()
            .map(|(i, s)| (i, (s - q).norm()))
            .min_by(|x, y| x.1.total_cmp(&y.1))
    };
    moved
        .iter()
        .enumerate()
        .filter_map(|(j, q)| {
            let (i, d) = nearest(q, a)?;
            let (back, _) = nearest(&a[i], &moved)?;
            (back == j && d <= tol).then_some((i, j, d))
        })
        .collect()
}

/// The report of transform `t` fitted on `b` → `a`: residuals, the similarity check, the
/// jackknife error at the radius, the QC on the residual.
fn report(
    method: Method,
    t: &Similarity,
    a: &[Vector3<f64>],
    b: &[Vector3<f64>],
    p: &ChangeParams,
) -> Coregistration {
    let res: Vec<Vector3<f64>> = a.iter().zip(b).map(|(pa, pb)| t.apply(pb) - pa).collect();
    let rmse_m = rigid::rmse(&res);
    let similarity = rigid::fit(b, a, true);
    let sim_rmse = similarity.as_ref().map(|s| {
        let r: Vec<Vector3<f64>> = a.iter().zip(b).map(|(pa, pb)| s.apply(pb) - pa).collect();
        rigid::rmse(&r)
    });
    let mut reasons = Vec::new();
    if rmse_m > p.max_rmse_m {
        reasons.push(format!(
            "residual RMS {rmse_m:.4} m over {} {:?} exceeds {} m",
            a.len(),
            method,
            p.max_rmse_m
        ));
    }
    Coregistration {
        method,
        matrix: t.matrix(),
        rotation_deg: t.angle_deg(),
        translation_m: t.translation.into(),
        used: a.len(),
        rmse_m,
        similarity_scale_ppm: similarity.as_ref().map(|s| (s.scale - 1.0) * 1e6),
        similarity_rmse_m: sim_rmse,
        error_at_radius_m: jackknife(t, a, b, p.error_radius_m),
        monuments: Vec::new(),
        moved: Vec::new(),
        unpaired: Vec::new(),
        icp: None,
        pass: reasons.is_empty(),
        reasons,
    }
}

/// Jackknife SD of `t`'s image of four points `radius` from the centroid of `a` (east,
/// north, west, south), the largest; `None` with fewer than four pairs.
fn jackknife(t: &Similarity, a: &[Vector3<f64>], b: &[Vector3<f64>], radius: f64) -> Option<f64> {
    let n = a.len();
    if n < 4 {
        return None;
    }
    let c = a.iter().sum::<Vector3<f64>>() / n as f64;
    let probes = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)]
        .map(|(x, y)| c + Vector3::new(x * radius, y * radius, 0.0));
    let inv = crate::pipeline::register::icp::inverse(t);
    let mut worst: f64 = 0.0;
    for q in probes {
        // The probe in the later frame, so each leave-one-out fit maps the same point.
        let qb = inv.apply(&q);
        let mut ss = 0.0;
        for k in 0..n {
            let (ka, kb): (Vec<_>, Vec<_>) =
                (0..n).filter(|&i| i != k).map(|i| (a[i], b[i])).unzip();
            let tk = rigid::fit(&kb, &ka, false)?;
            ss += (tk.apply(&qb) - q).norm_squared();
        }
        worst = worst.max((ss * (n - 1) as f64 / n as f64).sqrt());
    }
    Some(worst)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Rotation3;

    #[test]
    fn a_moved_monument_is_named_and_left_out() {
        let t = Similarity {
            rotation: *Rotation3::from_euler_angles(0.001, -0.002, 0.5).matrix(),
            translation: Vector3::new(10.0, -4.0, 0.5),
            scale: 1.0,
        };
        let inv = crate::pipeline::register::icp::inverse(&t);
        let at = [
            [8.0, 0.0, 0.1],
            [0.0, 7.0, 0.3],
            [-8.0, 1.0, 0.0],
            [1.0, -9.0, 0.2],
            [4.0, 4.0, 0.5],
        ];
        let pairs: Pairs = at
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let a = Vector3::from(*p);
                let moved = if k == 2 {
                    Vector3::new(0.0, 0.02, 0.0)
                } else {
                    Vector3::zeros()
                };
                (format!("M{k}"), a, inv.apply(&(a + moved)))
            })
            .collect();
        let (c, fit) = by_monuments(&pairs, Vec::new(), &ChangeParams::default()).unwrap();
        assert_eq!(c.moved, vec!["M2".to_string()]);
        assert!(c.pass && c.used == 4 && c.rmse_m < 1e-9, "{c:?}");
        let m2 = &c.monuments[2];
        assert!(m2.moved && (m2.dy - 0.02).abs() < 1e-9, "{m2:?}");
        let q = Vector3::new(20.0, 0.0, 0.0);
        assert!((fit.apply(&inv.apply(&q)) - q).norm() < 1e-9);
    }
}
