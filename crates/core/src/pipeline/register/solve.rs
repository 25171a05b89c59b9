//! Solving for the scans beyond their targets: each scan's stem map, keypoints and stable
//! surfaces (one scan's points at a time), and the ICP of every tied scan.
use nalgebra::Vector3;

use super::frames::points_of;
use super::params::{RegisterParams, RegistrationMode};
use super::report::TieMethod;
use super::scanner::scanner_at;
use super::ties::Ties;
use super::{features, icp, stems};
use crate::cloud::Cloud;
use crate::params::Params;

/// Each scan's stem map, one scan at a time (its points copied out and dropped after).
pub(super) fn stem_maps(cloud: &Cloud, ids: &[u16], params: &Params) -> Vec<stems::StemMap> {
    ids.iter()
        .map(|id| {
            tracing::info_span!("stem_map", scan = id).in_scope(|| {
                let mine: Vec<bool> = cloud.scan.iter().map(|s| s == id).collect();
                stems::stem_map(cloud.select(&mine), params)
            })
        })
        .collect()
}

/// ICP of every tied scan but the reference, in two rounds: first against the reference and
/// the scans refined before it (a coarse stem tie is centimetres off, a poor partner), then,
/// with three scans or more, against all the others refined. In mode `auto` a scan still
/// untied tries its pose as given and keeps it only if ICP converges onto the others' stems.
pub(super) fn refine_all(scans: &[icp::Surface], ids: &[u16], ties: &mut Ties, p: &RegisterParams) {
    if p.mode == RegistrationMode::Auto {
        for s in ties.untied().collect::<Vec<_>>() {
            ties.method[s] = TieMethod::AsGiven;
        }
    }
    let mut refined = vec![false; scans.len()];
    refined[ties.reference] = true;
    let rounds = if scans.len() > 2 { 2 } else { 1 };
    for round in 0..rounds {
        for s in 0..scans.len() {
            if !ties.tied(s) || s == ties.reference {
                continue;
            }
            let partner = |k: usize| k != s && ties.tied(k) && (round > 0 || refined[k]);
            let mut others = icp::Surface::default();
            for k in (0..scans.len()).filter(|&k| partner(k)) {
                others.append(scans[k].moved(&ties.local[k]));
            }
            let (t, r) = tracing::info_span!("icp", scan = ids[s], round)
                .in_scope(|| icp::refine(&scans[s], &others, ties.local[s], p));
            let confirmed = r.converged && r.stem_overlap >= p.icp_min_stem_overlap;
            if ties.method[s] == TieMethod::AsGiven
                && p.mode == RegistrationMode::Auto
                && !confirmed
            {
                // Nothing tied this scan, and as given it is off: left out, not an error.
                ties.method[s] = TieMethod::Untied;
                continue;
            }
            if ties.method[s] == TieMethod::AsGiven {
                ties.reason[s] = None;
            }
            ties.local[s] = t;
            ties.icp[s] = Some(r);
            refined[s] = true;
        }
    }
}

/// Each scan's keypoints for the descriptor tie, one scan's points at a time.
pub(super) fn keypoints(
    cloud: &Cloud,
    ids: &[u16],
    p: &RegisterParams,
) -> Vec<features::Keypoints> {
    let o = Vector3::from(cloud.origin);
    ids.iter()
        .map(|id| {
            tracing::info_span!("keypoints", scan = id).in_scope(|| {
                let points = points_of(cloud, *id);
                let view = scanner_at(&points, o).unwrap_or_default();
                features::keypoints(&points, &view, p)
            })
        })
        .collect()
}

/// Each scan's stable surfaces for ICP, one scan's points at a time.
pub(super) fn surfaces(cloud: &Cloud, ids: &[u16], p: &RegisterParams) -> Vec<icp::Surface> {
    ids.iter()
        .map(|id| icp::Surface::of(&points_of(cloud, *id), p))
        .collect()
}
