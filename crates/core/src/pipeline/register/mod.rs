//! Multi-scan registration and georeferencing: sphere targets → constellation matching →
//! least-squares adjustment of all scans → point-to-plane ICP on stable surfaces → optional
//! Helmert from ground control points; merges the scans keeping the scan id per point and
//! reports every residual so a verification team can audit the alignment.
//!
//! This file is the stage's entry ([`run`], [`RegisterStage`]): the steps in order. The report
//! types are in `report`, the tie bookkeeping in `ties`, the target adjustment in `adjust`, the
//! per-scan cues and ICP of all scans in `solve`, the scanner's position in `scanner`, the QC
//! in `qc`.
mod adjust;
mod confirm;
pub mod features;
mod frames;
pub mod icp;
pub mod matching;
pub mod params;
mod qc;
mod report;
pub mod rigid;
mod scanner;
mod solve;
pub mod stems;
pub mod targets;
mod ties;

use std::collections::{BTreeSet, HashMap};

use nalgebra::Vector3;

use super::stage::{Merge, Scope, Spec, Stage};
use crate::cloud::Cloud;
use crate::error::{Error, Result};
use crate::params::Params;
pub use crate::plot::control::{
    Registration, StationPrior, TargetIn, prior_tolerance_deg, prior_tolerance_m,
};
use adjust::register_targets;
use frames::{to_world, transform_cloud};
pub use params::{RegisterParams, RegistrationMode};
use qc::judge;
pub use report::{RegistrationReport, ScanReport, TargetResidual, TieMethod};
use rigid::Similarity;
use solve::{keypoints, refine_all, stem_maps, surfaces};
use ties::Ties;

/// Registers the scans of `cloud` (told apart by `cloud.scan`) and merges them; scans that
/// nothing ties are left out and named (the others still register).
pub fn run(
    cloud: Cloud,
    reg: &Registration,
    params: &Params,
) -> Result<(Cloud, RegistrationReport)> {
    let p = &params.register;
    let ids = scan_ids(&cloud);
    let n = ids.len();
    let mut report = start_report(&ids, p);
    let o = Vector3::from(cloud.origin);
    let priors = ids
        .iter()
        .map(|id| reg.stations.iter().find(|st| st.scan == *id).cloned())
        .collect();
    let mut ties = Ties::new(n, p.mode, priors, o);
    ties.fixed_reference = !reg.gcps.is_empty();
    if p.mode.uses_targets() && n > 1 {
        tie_targets(&cloud, &ids, reg, o, p, &mut ties, &mut report)?;
    }
    let maps = tie_stems(&cloud, &ids, params, &mut ties);
    if p.mode.refines() && n > 1 {
        tie_surfaces(&cloud, &ids, p, &mut ties);
    }
    ties.check_stems(&maps, p.stem_match_tolerance_m);
    ties.check_targets(p.target_agreement_m);
    ties.check_priors();
    report.reference_scan = ids[ties.reference];
    any_tied(&ids, &ties)?;
    let world: Vec<Similarity> = ties.local.iter().map(|t| to_world(t, &o)).collect();
    report.scans = scan_reports(&cloud, &ids, reg, &ties, &maps, &world);
    let map = georeference(reg, p, &mut report)?;
    judge(&mut report, p);
    if !report.pass && !p.allow_fail {
        return Err(Error::stage(
            "register",
            format!("registration QC failed: {}", report.reasons.join("; ")),
        ));
    }
    Ok((merge(cloud, &ids, &ties, &world, &map), report))
}

/// The scan ids of `cloud`, ascending.
fn scan_ids(cloud: &Cloud) -> Vec<u16> {
    cloud
        .scan
        .iter()
        .copied()
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect()
}

/// The report before anything is tied: the first scan the reference, passing.
fn start_report(ids: &[u16], p: &RegisterParams) -> RegistrationReport {
    RegistrationReport {
        mode: p.mode,
        reference_scan: ids.first().copied().unwrap_or(0),
        scans: Vec::new(),
        targets: Vec::new(),
        target_mean_m: None,
        target_max_m: None,
        target_rmse_m: None,
        georef: None,
        threshold_m: p.max_rmse_m,
        pass: true,
        reasons: Vec::new(),
        warnings: Vec::new(),
    }
}

/// Ties the scans that share targets and reports the targets' residuals; outside mode `auto`
/// a scan they leave untied is an error.
fn tie_targets(
    cloud: &Cloud,
    ids: &[u16],
    reg: &Registration,
    o: Vector3<f64>,
    p: &RegisterParams,
    ties: &mut Ties,
    report: &mut RegistrationReport,
) -> Result<()> {
    let t = register_targets(cloud, ids, reg, o, p);
    ties.take_targets(&t);
    report.targets = t.residuals;
    let d: Vec<f64> = report.targets.iter().map(|r| r.d).collect();
    if !d.is_empty() {
        report.target_mean_m = Some(d.iter().sum::<f64>() / d.len() as f64);
        report.target_max_m = d.iter().copied().reduce(f64::max);
        report.target_rmse_m = Some((d.iter().map(|v| v * v).sum::<f64>() / d.len() as f64).sqrt());
    }
    if let Some(s) = ties
        .untied()
        .next()
        .filter(|_| p.mode != RegistrationMode::Auto)
    {
        return Err(Error::stage(
            "register",
            format!(
                "scan {} shares fewer than 3 targets with the others ({} found there); set registration.targets or use mode \"auto\"",
                ids[s],
                t.found[s].len()
            ),
        ));
    }
    Ok(())
}

/// In modes `stems` and `auto`, with a scan still untied: each scan's stem map, the untied
/// scans tied by their stems. No maps otherwise.
fn tie_stems(cloud: &Cloud, ids: &[u16], params: &Params, ties: &mut Ties) -> Vec<stems::StemMap> {
    let p = &params.register;
    if matches!(p.mode, RegistrationMode::Stems | RegistrationMode::Auto)
        && ties.untied().next().is_some()
    {
        let maps = stem_maps(cloud, ids, params);
        ties.take_stems(&maps, p);
        maps
    } else {
        Vec::new()
    }
}

/// Each scan's stable surfaces; in mode `auto` the scans still untied tied by surface
/// descriptors; then ICP of every tied scan.
fn tie_surfaces(cloud: &Cloud, ids: &[u16], p: &RegisterParams, ties: &mut Ties) {
    let scans = surfaces(cloud, ids, p);
    if p.mode == RegistrationMode::Auto && ties.untied().next().is_some() {
        ties.take_features(&keypoints(cloud, ids, p), &scans, p);
    }
    refine_all(&scans, ids, ties, p);
}

/// An error naming why each scan failed when, of two scans or more, none could be tied to the
/// reference.
fn any_tied(ids: &[u16], ties: &Ties) -> Result<()> {
    let n = ids.len();
    if n > 1 && ties.untied().count() == n - 1 {
        let why: Vec<String> = (0..n)
            .filter_map(|s| {
                ties.reason[s]
                    .as_ref()
                    .map(|r| format!("scan {}: {r}", ids[s]))
            })
            .collect();
        return Err(Error::stage(
            "register",
            format!(
                "no scan could be tied to scan {}: {}",
                ids[ties.reference],
                why.join("; ")
            ),
        ));
    }
    Ok(())
}

/// Each scan's report: what tied it, its cues' counts and residuals, its world transform.
fn scan_reports(
    cloud: &Cloud,
    ids: &[u16],
    reg: &Registration,
    ties: &Ties,
    maps: &[stems::StemMap],
    world: &[Similarity],
) -> Vec<ScanReport> {
    let mut scans = Vec::new();
    for (k, id) in ids.iter().enumerate() {
        let t = &world[k];
        scans.push(ScanReport {
            scan: *id,
            station: reg
                .names
                .get(*id as usize)
                .filter(|n| !n.is_empty())
                .cloned(),
            points: cloud.scan.iter().filter(|s| *s == id).count(),
            method: ties.method[k],
            reason: ties.reason[k].clone(),
            targets_found: ties.targets_found[k],
            targets_matched: ties.targets_matched[k],
            stems_found: maps.get(k).map_or(0, |m| m.centres.len()),
            stems_matched: ties.stem_pairs[k].len(),
            stem_rmse_m: ties.stem_rmse[k],
            feature_pairs: ties.feature_pairs[k],
            matrix: t.matrix(),
            rotation_deg: t.angle_deg(),
            translation_m: t.translation.into(),
            target_rmse_m: ties.target_rmse[k],
            target_final_m: ties.target_final[k],
            icp: ties.icp[k].clone(),
        });
    }
    scans
}

/// The Helmert transform from the control points onto the map, reported (the identity without
/// control points).
fn georeference(
    reg: &Registration,
    p: &RegisterParams,
    report: &mut RegistrationReport,
) -> Result<Similarity> {
    let mut map = Similarity::default();
    if !reg.gcps.is_empty() {
        let (t, g) = rigid::georeference(&reg.gcps, p.gcp_scale, p.gcp_gross_m)
            .map_err(|e| Error::stage("register", e))?;
        map = t;
        report.georef = Some(g);
    }
    Ok(map)
}

/// The tied scans' points moved by their world transforms, then `map`; the untied left out.
fn merge(cloud: Cloud, ids: &[u16], ties: &Ties, world: &[Similarity], map: &Similarity) -> Cloud {
    let slot: HashMap<u16, usize> = ids.iter().enumerate().map(|(k, id)| (*id, k)).collect();
    let full: Vec<Similarity> = world.iter().map(|t| map.compose(t)).collect();
    let kept: Vec<bool> = cloud
        .scan
        .iter()
        .map(|s| ties.method[slot[s]] != TieMethod::Untied)
        .collect();
    let cloud = if kept.iter().all(|k| *k) {
        cloud
    } else {
        cloud.select(&kept)
    };
    transform_cloud(cloud, |s| &full[slot[&s]])
}

/// The registration stage: the scans into one frame (and onto the map), with the QC report.
pub struct RegisterStage;

impl Stage for RegisterStage {
    const SPEC: Spec = Spec {
        name: "register",
        scope: Scope::Plot,
        share: 0.03,
        output: "the scans merged in one frame, the registration report",
        merge: Merge::Whole,
    };
    /// The whole tree: each scan's stem map runs the cleaning, terrain and stem stages.
    type Params<'a> = &'a Params;
    /// The scans (scan id per point) and the field control data.
    type Input<'a> = (Cloud, &'a Registration);
    type Output = Cloud;
    type Metrics = RegistrationReport;
    fn run((cloud, control): Self::Input<'_>, p: &Params) -> Result<(Cloud, RegistrationReport)> {
        run(cloud, control, p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rigid::Gcp;

    /// [`super::run`] with the default parameters but these registration ones.
    fn run(
        cloud: Cloud,
        reg: &Registration,
        p: &RegisterParams,
    ) -> Result<(Cloud, RegistrationReport)> {
        let params = Params {
            register: p.clone(),
            ..Default::default()
        };
        super::run(cloud, reg, &params)
    }

    fn gcps(t: &Similarity) -> Vec<Gcp> {
        (0..8)
            .map(|i| {
                let f = i as f64;
                let p = Vector3::new(
                    20.0 * (f * 1.3).sin(),
                    20.0 * (f * 0.7).cos(),
                    1.0 + f * 0.3,
                );
                let m = t.apply(&p) + Vector3::new(0.0, 0.0, 0.001 * (f * 2.1).sin());
                Gcp {
                    id: format!("p{i}"),
                    scan: p.into(),
                    map: m.into(),
                    check: i >= 5,
                }
            })
            .collect()
    }

    #[test]
    fn georeferencing_moves_the_cloud_and_qc_gates_the_job() {
        let t = Similarity {
            rotation: *nalgebra::Rotation3::from_euler_angles(0.0, 0.0, 1.1).matrix(),
            translation: Vector3::new(431_000.5, 5_411_000.25, 612.0),
            scale: 1.0,
        };
        let cloud = Cloud::from_world(&[[1.0, 2.0, 3.0], [-4.0, 5.0, 0.5]], 0);
        let reg = Registration {
            gcps: gcps(&t),
            ..Default::default()
        };
        let p = RegisterParams {
            gcp_scale: false,
            ..Default::default()
        };
        let (out, report) = run(cloud.clone(), &reg, &p).unwrap();
        let want = t.apply(&Vector3::new(-4.0, 5.0, 0.5));
        let got = Vector3::from(out.world(1));
        assert!((got - want).norm() < 0.002, "{got} vs {want}");
        let g = report.georef.as_ref().unwrap();
        assert_eq!((g.control.n, g.check.n, g.model.as_str()), (5, 3, "rigid6"));
        assert!(report.pass && g.check.z < 0.002);
        // A 0.1 mm threshold fails the millimetre check points: an error, unless overridden.
        let strict = RegisterParams {
            max_rmse_m: 1e-4,
            ..p
        };
        let e = run(cloud.clone(), &reg, &strict).unwrap_err().to_string();
        assert!(e.contains("check-point RMSE"), "{e}");
        let (_, report) = run(
            cloud,
            &reg,
            &RegisterParams {
                allow_fail: true,
                ..strict
            },
        )
        .unwrap();
        assert!(!report.pass && report.reasons.len() == 1);
    }

    #[test]
    fn a_scan_without_shared_targets_is_a_clear_error() {
        let mut cloud = Cloud::from_world(&[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 0);
        cloud.append(&Cloud::from_world(&[[5.0, 5.0, 0.0]], 1));
        let e = run(
            cloud,
            &Registration::default(),
            &RegisterParams {
                mode: RegistrationMode::Targets,
                ..Default::default()
            },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("scan 1 shares fewer than 3 targets"), "{e}");
    }
}
