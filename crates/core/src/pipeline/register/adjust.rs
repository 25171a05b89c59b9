//! Target adjustment: sphere targets per scan (detected, or given in the control data), the
//! scans joined one at a time to the growing target map by constellation matching, then all
//! ties adjusted together, with each sighting's residual.
use nalgebra::Vector3;

use super::frames::points_of;
use super::matching;
use super::params::RegisterParams;
use super::report::TargetResidual;
use super::rigid::Similarity;
use super::scanner::scanner;
use super::targets::{self, Sphere};
use crate::cloud::Cloud;
use crate::plot::control::Registration;

pub(super) struct TargetSolution {
    /// Whether targets tied the scan (the reference always).
    pub(super) done: Vec<bool>,
    pub(super) transforms: Vec<Similarity>,
    pub(super) found: Vec<Vec<Sphere>>,
    pub(super) matched: Vec<usize>,
    pub(super) per_scan_rmse: Vec<Option<f64>>,
    pub(super) residuals: Vec<TargetResidual>,
    /// `(scan, adjusted centre, centre in the scan)` per sighting that tied scans.
    pub(super) ties: Vec<(usize, Vector3<f64>, Vector3<f64>)>,
}

/// Targets per scan, scans joined one at a time to the growing target map (the scan with the
/// most matches first), then all ties adjusted together.
pub(super) fn register_targets(
    cloud: &Cloud,
    ids: &[u16],
    reg: &Registration,
    o: Vector3<f64>,
    p: &RegisterParams,
) -> TargetSolution {
    let (found, centres) = sightings(cloud, ids, reg, o, p);
    let n = ids.len();
    let Joined {
        done,
        mut transforms,
        gid,
        targets,
    } = join(&centres, p);
    let ties = shared(&gid, &centres, targets);
    let x = matching::adjust(&ties, &mut transforms, 0, targets);
    let (residuals, per_scan) = residuals(&ties, &x, &transforms, &centres, &found, ids, o);
    let matched = (0..n)
        .map(|s| ties.iter().filter(|t| t.0 == s).count())
        .collect();
    let per_scan_rmse = per_scan
        .iter()
        .map(|v| (!v.is_empty()).then(|| (v.iter().sum::<f64>() / v.len() as f64).sqrt()))
        .collect();
    TargetSolution {
        done,
        transforms,
        found,
        matched,
        per_scan_rmse,
        residuals,
        ties: ties.iter().map(|(s, g, q)| (*s, x[*g], *q)).collect(),
    }
}

/// Per scan: the targets detected in it (none where the control data gives its centres) and
/// the target centres it ties by, local coordinates.
fn sightings(
    cloud: &Cloud,
    ids: &[u16],
    reg: &Registration,
    o: Vector3<f64>,
    p: &RegisterParams,
) -> (Vec<Vec<Sphere>>, Vec<Vec<Vector3<f64>>>) {
    let mut found: Vec<Vec<Sphere>> = Vec::with_capacity(ids.len());
    let mut centres: Vec<Vec<Vector3<f64>>> = Vec::with_capacity(ids.len());
    for &id in ids {
        let given: Vec<Vector3<f64>> = reg
            .targets
            .iter()
            .filter(|t| t.scan == id)
            .map(|t| Vector3::new(t.x, t.y, t.z) - o)
            .collect();
        if given.is_empty() {
            let points = points_of(cloud, id);
            let scanner = scanner(&points, o, p);
            let s = tracing::info_span!("targets", scan = id)
                .in_scope(|| targets::detect(&points, scanner.as_ref(), p));
            centres.push(s.iter().map(|t| Vector3::from(t.centre)).collect());
            found.push(s);
        } else {
            centres.push(given);
            found.push(Vec::new());
        }
    }
    (found, centres)
}

/// The scans joined to the target map: which were, their first transforms, the map target of
/// each sighting, and how many targets the map holds.
struct Joined {
    done: Vec<bool>,
    transforms: Vec<Similarity>,
    gid: Vec<Vec<Option<usize>>>,
    targets: usize,
}

/// Joins the scans one at a time to the target map started from the first scan's, the scan
/// whose constellation matches most targets first; a joined scan's unmatched targets extend
/// the map.
fn join(centres: &[Vec<Vector3<f64>>], p: &RegisterParams) -> Joined {
    let n = centres.len();
    let mut transforms = vec![Similarity::default(); n];
    let mut gid: Vec<Vec<Option<usize>>> = centres.iter().map(|c| vec![None; c.len()]).collect();
    let mut map: Vec<Vector3<f64>> = centres[0].clone();
    for (i, g) in gid[0].iter_mut().enumerate() {
        *g = Some(i);
    }
    let mut done = vec![false; n];
    done[0] = true;
    while let Some((s, m)) = (0..n)
        .filter(|&s| !done[s])
        .filter_map(|s| {
            matching::constellation(&map, &centres[s], p.match_tolerance_m).map(|m| (s, m))
        })
        .max_by(|a, b| a.1.pairs.len().cmp(&b.1.pairs.len()).then(b.0.cmp(&a.0)))
    {
        done[s] = true;
        transforms[s] = m.transform;
        for &(g, j) in &m.pairs {
            gid[s][j] = Some(g);
        }
        for (j, c) in centres[s].iter().enumerate() {
            if gid[s][j].is_none() {
                gid[s][j] = Some(map.len());
                map.push(m.transform.apply(c));
            }
        }
    }
    Joined {
        done,
        transforms,
        gid,
        targets: map.len(),
    }
}

/// The sightings `(scan, map target, centre in the scan)` of targets seen twice or more: only
/// those tie scans together.
fn shared(
    gid: &[Vec<Option<usize>>],
    centres: &[Vec<Vector3<f64>>],
    targets: usize,
) -> Vec<matching::Tie> {
    let mut seen = vec![0usize; targets];
    for g in gid.iter().flatten().flatten() {
        seen[*g] += 1;
    }
    (0..gid.len())
        .flat_map(|s| {
            gid[s]
                .iter()
                .enumerate()
                .filter_map(move |(j, g)| g.map(|g| (s, j, g)))
        })
        .filter(|(_, _, g)| seen[*g] > 1)
        .map(|(s, j, g)| (s, g, centres[s][j]))
        .collect()
}

/// Each tie's residual after the adjustment `x` (its sphere fit reported in world
/// coordinates), and the squared residuals per scan.
fn residuals(
    ties: &[matching::Tie],
    x: &[Vector3<f64>],
    transforms: &[Similarity],
    centres: &[Vec<Vector3<f64>>],
    found: &[Vec<Sphere>],
    ids: &[u16],
    o: Vector3<f64>,
) -> (Vec<TargetResidual>, Vec<Vec<f64>>) {
    let mut residuals = Vec::new();
    let mut per_scan: Vec<Vec<f64>> = vec![Vec::new(); ids.len()];
    for (s, g, q) in ties {
        let r = x[*g] - transforms[*s].apply(q);
        let j = centres[*s].iter().position(|c| c == q);
        per_scan[*s].push(r.norm_squared());
        residuals.push(TargetResidual {
            target: *g,
            scan: ids[*s],
            dx: r.x,
            dy: r.y,
            dz: r.z,
            d: r.norm(),
            fit: j.and_then(|j| found[*s].get(j).cloned()),
        });
    }
    // Reported in world coordinates.
    for r in residuals.iter_mut() {
        if let Some(f) = r.fit.as_mut() {
            f.centre = [f.centre[0] + o.x, f.centre[1] + o.y, f.centre[2] + o.z];
        }
    }
    (residuals, per_scan)
}
