//! Multi-scan registration and georeferencing: sphere targets → constellation matching →
//! least-squares adjustment of all scans → point-to-plane ICP on stable surfaces → optional
//! Helmert from ground control points; merges the scans keeping the scan id per point and
//! reports every residual so a verification team can audit the alignment.
pub mod features;
pub mod icp;
pub mod matching;
pub mod params;
pub mod rigid;
pub mod stems;
pub mod targets;

use std::collections::{BTreeSet, HashMap};

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::stage::StageMetrics;
use super::stage::{Merge, Scope, Spec, Stage};
use crate::cloud::Cloud;
use crate::error::{Error, Result};
use crate::geometry::hash::FastHash;
use crate::params::Params;
pub use crate::plot::control::{
    Registration, StationPrior, TargetIn, prior_tolerance_deg, prior_tolerance_m,
};
pub use params::{RegisterParams, RegistrationMode};
use rigid::{GeorefReport, Similarity};
use targets::Sphere;

/// What put a scan into the reference frame.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum TieMethod {
    /// The reference scan itself.
    Reference,
    /// Common sphere targets.
    Targets,
    /// Common stems (marker-free).
    Stems,
    /// Surface descriptors (FPFH, marker-free), the motion confirmed by ICP.
    Features,
    /// The scan's coordinates as uploaded, refined by ICP.
    AsGiven,
    /// Not tied: left out of the merged cloud (see `reason`).
    Untied,
}

/// A station prior's pose: scan frame → plot frame.
fn pose(prior: &StationPrior) -> Similarity {
    Similarity {
        rotation: *nalgebra::Rotation3::from_axis_angle(
            &Vector3::z_axis(),
            prior.yaw_deg.to_radians(),
        )
        .matrix(),
        translation: Vector3::new(prior.x, prior.y, 0.0),
        scale: 1.0,
    }
}

/// How two station priors constrain the motion of one scan into the other's frame.
#[derive(Clone, Copy, Debug)]
struct Expected {
    /// The priors' motion, in the registration's local coordinates.
    motion: Similarity,
    /// Where the scan's scanner is, local coordinates.
    scanner: Vector3<f64>,
    tolerance_m: f64,
    tolerance_deg: f64,
}

impl Expected {
    /// `(position, heading)` disagreement of a motion with the priors (m, degrees).
    fn miss(&self, t: &Similarity) -> (f64, f64) {
        let d = (t.apply(&self.scanner) - self.motion.apply(&self.scanner))
            .xy()
            .norm();
        let turn = rigid::angle_deg(&(t.rotation * self.motion.rotation.transpose()));
        (d, turn)
    }

    fn admits(&self, t: &Similarity) -> bool {
        let (d, turn) = self.miss(t);
        d <= self.tolerance_m && turn <= self.tolerance_deg
    }
}

impl StageMetrics for RegistrationReport {
    fn points_out(&self) -> usize {
        self.scans.iter().map(|s| s.points).sum()
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ScanReport {
    pub scan: u16,
    /// The station's name, when its upload gave one.
    #[serde(default)]
    pub station: Option<String>,
    pub points: usize,
    /// What tied the scan; an untied scan is left out of the merged cloud.
    pub method: TieMethod,
    /// Why the scan is untied.
    pub reason: Option<String>,
    pub targets_found: usize,
    pub targets_matched: usize,
    /// Stems found in the scan by itself (marker-free registration only).
    pub stems_found: usize,
    /// Of those, stems matched to the other scans'.
    pub stems_matched: usize,
    /// RMS distance of the matched stems' centres to the others' after the final transform
    /// (m): independent of ICP's surfaces, so a check on it.
    pub stem_rmse_m: Option<f64>,
    /// Descriptor correspondences the surface-feature tie explained (0 when another cue tied
    /// the scan).
    #[serde(default)]
    pub feature_pairs: usize,
    /// Row-major 4×4, scan coordinates → frame of the reference scan.
    pub matrix: [[f64; 4]; 4],
    pub rotation_deg: f64,
    pub translation_m: [f64; 3],
    /// RMS target residual of this scan after adjustment (m).
    pub target_rmse_m: Option<f64>,
    /// RMS distance of this scan's targets, under its final transform, from their adjusted
    /// positions (m): what ICP moved them by, a check of targets against surfaces.
    #[serde(default)]
    pub target_final_m: Option<f64>,
    pub icp: Option<icp::IcpReport>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TargetResidual {
    /// Adjusted target id (shared by every scan that saw it).
    pub target: usize,
    pub scan: u16,
    pub dx: f64,
    pub dy: f64,
    pub dz: f64,
    pub d: f64,
    /// Sphere fit of this sighting (absent for user-supplied centres).
    pub fit: Option<Sphere>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RegistrationReport {
    pub mode: RegistrationMode,
    pub reference_scan: u16,
    pub scans: Vec<ScanReport>,
    /// Residuals of targets seen from two or more scans.
    pub targets: Vec<TargetResidual>,
    pub target_mean_m: Option<f64>,
    pub target_max_m: Option<f64>,
    pub target_rmse_m: Option<f64>,
    pub georef: Option<GeorefReport>,
    pub threshold_m: f64,
    pub pass: bool,
    /// Why `pass` is false.
    pub reasons: Vec<String>,
    /// What the passing QC does not show: scans left out untied (the trees only they saw are
    /// missing from the plot, so its stock is low).
    #[serde(default)]
    pub warnings: Vec<String>,
}

/// Registers the scans of `cloud` (told apart by `cloud.scan`) and merges them; scans that
/// nothing ties are left out and named (the others still register).
pub fn run(
    cloud: Cloud,
    reg: &Registration,
    params: &Params,
) -> Result<(Cloud, RegistrationReport)> {
    let p = &params.register;
    let ids: Vec<u16> = cloud
        .scan
        .iter()
        .copied()
        .collect::<BTreeSet<_>>()
        .into_iter()
        .collect();
    let n = ids.len();
    let mut report = RegistrationReport {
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
    };
    let o = Vector3::from(cloud.origin);
    let priors = ids
        .iter()
        .map(|id| reg.stations.iter().find(|st| st.scan == *id).cloned())
        .collect();
    let mut ties = Ties::new(n, p.mode, priors, o);
    ties.fixed_reference = !reg.gcps.is_empty();
    if p.mode.uses_targets() && n > 1 {
        let t = register_targets(&cloud, &ids, reg, o, p);
        ties.take_targets(&t);
        report.targets = t.residuals;
        let d: Vec<f64> = report.targets.iter().map(|r| r.d).collect();
        if !d.is_empty() {
            report.target_mean_m = Some(d.iter().sum::<f64>() / d.len() as f64);
            report.target_max_m = d.iter().copied().reduce(f64::max);
            report.target_rmse_m =
                Some((d.iter().map(|v| v * v).sum::<f64>() / d.len() as f64).sqrt());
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
    }
    let maps = if matches!(p.mode, RegistrationMode::Stems | RegistrationMode::Auto)
        && ties.untied().next().is_some()
    {
        let maps = stem_maps(&cloud, &ids, params);
        ties.take_stems(&maps, p);
        maps
    } else {
        Vec::new()
    };
    if p.mode.refines() && n > 1 {
        let scans = surfaces(&cloud, &ids, p);
        if p.mode == RegistrationMode::Auto && ties.untied().next().is_some() {
            ties.take_features(&keypoints(&cloud, &ids, p), &scans, p);
        }
        refine_all(&scans, &ids, &mut ties, p);
    }
    ties.check_stems(&maps, p.stem_match_tolerance_m);
    ties.check_targets(p.target_agreement_m);
    ties.check_priors();
    report.reference_scan = ids[ties.reference];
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
    let world: Vec<Similarity> = ties.local.iter().map(|t| to_world(t, &o)).collect();
    for (k, id) in ids.iter().enumerate() {
        let t = &world[k];
        report.scans.push(ScanReport {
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
    let mut map = Similarity::default();
    if !reg.gcps.is_empty() {
        let (t, g) = rigid::georeference(&reg.gcps, p.gcp_scale, p.gcp_gross_m)
            .map_err(|e| Error::stage("register", e))?;
        map = t;
        report.georef = Some(g);
    }
    judge(&mut report, p);
    if !report.pass && !p.allow_fail {
        return Err(Error::stage(
            "register",
            format!("registration QC failed: {}", report.reasons.join("; ")),
        ));
    }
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
    Ok((transform_cloud(cloud, |s| &full[slot[&s]]), report))
}

/// Per scan: its transform into the reference scan's frame (local coordinates) and what tied it.
struct Ties {
    /// The scan whose frame the others are put in: the first, unless marker-free registration
    /// starts from the scan with the most stems.
    reference: usize,
    /// Control points are given in the first scan's frame: it stays the reference.
    fixed_reference: bool,
    local: Vec<Similarity>,
    method: Vec<TieMethod>,
    reason: Vec<Option<String>>,
    targets_found: Vec<usize>,
    targets_matched: Vec<usize>,
    target_rmse: Vec<Option<f64>>,
    /// Each target sighting that tied scans: `(scan, adjusted centre, centre in the scan)`.
    target_ties: Vec<(usize, Vector3<f64>, Vector3<f64>)>,
    target_final: Vec<Option<f64>>,
    /// Matched stems `(map stem, scan stem)` and the map they were matched in.
    stem_pairs: Vec<Vec<(usize, usize)>>,
    stem_map: stems::StemMap,
    stem_rmse: Vec<Option<f64>>,
    feature_pairs: Vec<usize>,
    icp: Vec<Option<icp::IcpReport>>,
    /// Field priors per scan, and the local frame's origin they are converted with.
    priors: Vec<Option<StationPrior>>,
    origin: Vector3<f64>,
}

impl Ties {
    /// Mode `icp` starts every scan from its pose as given; the others from nothing.
    fn new(
        n: usize,
        mode: RegistrationMode,
        priors: Vec<Option<StationPrior>>,
        origin: Vector3<f64>,
    ) -> Ties {
        let start = if mode == RegistrationMode::Icp {
            TieMethod::AsGiven
        } else {
            TieMethod::Untied
        };
        let mut method = vec![start; n];
        if let Some(m) = method.first_mut() {
            *m = TieMethod::Reference;
        }
        Ties {
            reference: 0,
            fixed_reference: false,
            local: vec![Similarity::default(); n],
            method,
            reason: vec![None; n],
            targets_found: vec![0; n],
            targets_matched: vec![0; n],
            target_rmse: vec![None; n],
            target_ties: Vec::new(),
            target_final: vec![None; n],
            stem_pairs: vec![Vec::new(); n],
            stem_map: stems::StemMap::default(),
            stem_rmse: vec![None; n],
            feature_pairs: vec![0; n],
            icp: vec![None; n],
            priors,
            origin,
        }
    }

    /// What the priors of scan `s` and of the reference say about `s`'s motion (both needed).
    fn expected(&self, s: usize) -> Option<Expected> {
        let (ps, pr) = (
            self.priors[s].as_ref()?,
            self.priors[self.reference].as_ref()?,
        );
        let world = icp::inverse(&pose(pr)).compose(&pose(ps));
        let o = self.origin;
        Some(Expected {
            // Local coordinates are world minus the origin: L(q) = W(q + o) − o.
            motion: Similarity {
                translation: world.rotation * o + world.translation - o,
                ..world
            },
            scanner: -o,
            tolerance_m: ps.tolerance_m + pr.tolerance_m,
            tolerance_deg: ps.yaw_tolerance_deg + pr.yaw_tolerance_deg,
        })
    }

    /// Scans registered outside their field prior: the prior or the registration is wrong.
    fn check_priors(&mut self) {
        for s in 0..self.method.len() {
            if !self.tied(s) || s == self.reference {
                continue;
            }
            let Some(e) = self.expected(s) else { continue };
            let (d, turn) = e.miss(&self.local[s]);
            if !e.admits(&self.local[s]) {
                self.fault(s, format!(
                    "registered {d:.1} m and {turn:.1}° from its field prior (tolerance {:.1} m, {:.0}°): the prior or the registration is wrong",
                    e.tolerance_m, e.tolerance_deg
                ));
            }
        }
    }

    /// Adds a QC fault to a tied scan's reason (the QC fails it).
    fn fault(&mut self, s: usize, why: String) {
        self.reason[s] = Some(match self.reason[s].take() {
            Some(r) => format!("{r}; {why}"),
            None => why,
        });
    }

    fn untied(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.method.len()).filter(|&s| self.method[s] == TieMethod::Untied)
    }

    fn tied(&self, s: usize) -> bool {
        self.method[s] != TieMethod::Untied
    }

    fn take_targets(&mut self, t: &TargetSolution) {
        for s in 0..self.method.len() {
            self.targets_found[s] = t.found[s].len();
            self.targets_matched[s] = t.matched[s];
            self.target_rmse[s] = t.per_scan_rmse[s];
            if s > 0 && t.done[s] {
                self.method[s] = TieMethod::Targets;
                self.local[s] = t.transforms[s];
            }
        }
        self.target_ties = t.ties.clone();
    }

    /// Faults a scan whose targets its final transform puts more than `tol` RMS from their
    /// adjusted positions. The adjusted targets are in scan 0's frame, the reference whenever
    /// targets tied anything.
    fn check_targets(&mut self, tol: f64) {
        if self.reference != 0 {
            return;
        }
        for s in 0..self.local.len() {
            let d2: Vec<f64> = self
                .target_ties
                .iter()
                .filter(|t| t.0 == s)
                .map(|(_, x, q)| (x - self.local[s].apply(q)).norm_squared())
                .collect();
            if d2.is_empty() || !self.tied(s) {
                continue;
            }
            let rms = (d2.iter().sum::<f64>() / d2.len() as f64).sqrt();
            self.target_final[s] = Some(rms);
            if rms > tol {
                self.fault(s, format!(
                    "its targets sit {:.0} mm from their adjusted positions after ICP (more than {:.0} mm): the targets and the surfaces disagree",
                    rms * 1e3,
                    tol * 1e3
                ));
            }
        }
    }

    /// Ties the untied scans by their stems, one at a time (the best-matched first) onto the
    /// stems of the scans tied so far.
    fn take_stems(&mut self, maps: &[stems::StemMap], p: &RegisterParams) {
        if self.untied().count() + 1 == maps.len() && !self.fixed_reference {
            // Nothing tied yet: start from the scan with the most stems (the first on a tie).
            let best = (0..maps.len())
                .max_by_key(|&s| (maps[s].centres.len(), std::cmp::Reverse(s)))
                .unwrap_or(0);
            self.method[self.reference] = TieMethod::Untied;
            self.method[best] = TieMethod::Reference;
            self.reference = best;
        }
        for (s, map) in maps.iter().enumerate() {
            if self.tied(s) {
                self.stem_map.extend(map, &self.local[s], &[]);
            }
        }
        loop {
            let mut best: Option<(usize, matching::Match)> = None;
            for s in self.untied().collect::<Vec<_>>() {
                // Within the field prior first; a tie found only outside it is kept and then
                // fails the prior check, so a wrong prior is reported, not obeyed.
                let prior = self.expected(s);
                let admits = |t: &Similarity| prior.as_ref().is_none_or(|e| e.admits(t));
                let tie = |accept: &dyn Fn(&Similarity) -> bool| {
                    stems::tie(
                        &self.stem_map,
                        &maps[s],
                        p.stem_match_tolerance_m,
                        p.stem_min_matches,
                        accept,
                    )
                };
                let found = match tie(&admits) {
                    Err(_) if prior.is_some() => tie(&|_| true),
                    other => other,
                };
                match found {
                    Ok(m)
                        if best
                            .as_ref()
                            .is_none_or(|b| m.pairs.len() > b.1.pairs.len()) =>
                    {
                        best = Some((s, m))
                    }
                    Ok(_) => {}
                    Err(why) => self.reason[s] = Some(format!("not tied: {why}")),
                }
            }
            let Some((s, m)) = best else { break };
            self.method[s] = TieMethod::Stems;
            self.reason[s] = None;
            self.local[s] = m.transform;
            self.stem_map.extend(&maps[s], &m.transform, &m.pairs);
            self.stem_pairs[s] = m.pairs;
        }
        for s in self.untied().collect::<Vec<_>>() {
            self.reason[s].get_or_insert_with(|| "not tied: no common targets or stems".into());
        }
    }

    /// Ties the scans still untied by surface descriptors, one at a time (the one whose best
    /// motion explains most correspondences first) onto the keypoints of the scans tied so far;
    /// a motion counts only once ICP confirms it.
    fn take_features(
        &mut self,
        kps: &[features::Keypoints],
        scans: &[icp::Surface],
        p: &RegisterParams,
    ) {
        let n = kps.len();
        let mut others = icp::Surface::default();
        for s in (0..n).filter(|&s| self.tied(s)) {
            others.append(scans[s].moved(&self.local[s]));
        }
        // Per untied scan: its correspondences to the tied scans (their side moved into the
        // reference frame), each pair of scans matched once.
        let mut pairs: Vec<Vec<features::Pair>> = vec![Vec::new(); n];
        let mut matched = vec![vec![false; n]; n];
        let mut failed: Vec<Option<String>> = vec![None; n];
        loop {
            let untied: Vec<usize> = self.untied().collect();
            for &s in &untied {
                let new: Vec<usize> = (0..n).filter(|&k| self.tied(k) && !matched[s][k]).collect();
                for k in new {
                    matched[s][k] = true;
                    let t = self.local[k];
                    let found = features::correspond(&kps[k], &kps[s]);
                    pairs[s].extend(found.into_iter().map(|(a, b)| (t.apply(&a), b)));
                }
            }
            let mut tries: Vec<(usize, Vec<features::Hypothesis>)> = untied
                .iter()
                .map(|&s| (s, self.hypotheses(s, &pairs[s], p)))
                .collect();
            tries.sort_by_key(|t| std::cmp::Reverse(t.1.first().map_or(0, |h| h.inliers)));
            let mut tied = None;
            for (s, hyps) in tries {
                match tracing::info_span!("features", scan = s)
                    .in_scope(|| confirm(&hyps, &scans[s], &others, p))
                {
                    Ok(t) => {
                        tied = Some((s, t));
                        break;
                    }
                    Err(why) => {
                        failed[s] = Some(format!(
                            "surface features: {} correspondences, {why}",
                            pairs[s].len()
                        ))
                    }
                }
            }
            let Some((s, (t, report, explained))) = tied else {
                break;
            };
            self.method[s] = TieMethod::Features;
            self.reason[s] = None;
            self.local[s] = t;
            self.icp[s] = Some(report);
            self.feature_pairs[s] = explained;
            others.append(scans[s].moved(&t));
        }
        for s in self.untied().collect::<Vec<_>>() {
            if let Some(why) = failed[s].take() {
                self.fault_untied(s, why);
            }
        }
    }

    /// Motions for scan `s` from its correspondences, within its field prior first (as for
    /// stems: a motion found only outside it is kept, and fails the prior check).
    fn hypotheses(
        &self,
        s: usize,
        pairs: &[features::Pair],
        p: &RegisterParams,
    ) -> Vec<features::Hypothesis> {
        let prior = self.expected(s);
        let admits = |t: &Similarity| prior.as_ref().is_none_or(|e| e.admits(t));
        let found = features::hypotheses(pairs, p, 3, &admits);
        if found.is_empty() && prior.is_some() {
            return features::hypotheses(pairs, p, 3, &|_| true);
        }
        found
    }

    /// Adds to an untied scan's reason why one more cue could not tie it.
    fn fault_untied(&mut self, s: usize, why: String) {
        self.reason[s] = Some(match self.reason[s].take() {
            Some(r) => format!("{r}; {why}"),
            None => format!("not tied: {why}"),
        });
    }

    /// RMS distance of each stem-tied scan's matched stems to the map after the final
    /// transform: stems and ICP are independent cues, they must agree.
    fn check_stems(&mut self, maps: &[stems::StemMap], tol: f64) {
        for (s, map) in maps.iter().enumerate() {
            let Some(rmse) = self.stem_rmse_of(s, map) else {
                continue;
            };
            self.stem_rmse[s] = Some(rmse);
            if rmse > tol {
                self.fault(s, format!(
                    "its stems sit {:.0} mm from the others' after ICP (more than {:.0} mm): the cues disagree",
                    rmse * 1e3,
                    tol * 1e3
                ));
            }
        }
    }

    /// RMS plan distance of scan `s`'s matched stems (its own `map`) to the map's; none when
    /// no stem tied it. In plan: each scan's own terrain puts breast height decimetres apart.
    fn stem_rmse_of(&self, s: usize, map: &stems::StemMap) -> Option<f64> {
        let pairs = &self.stem_pairs[s];
        if pairs.is_empty() {
            return None;
        }
        let d2: f64 = pairs
            .iter()
            .map(|&(i, j)| {
                let q = self.local[s].apply(&map.centres[j]);
                (self.stem_map.centres[i].xy() - q.xy()).norm_squared()
            })
            .sum();
        Some((d2 / pairs.len() as f64).sqrt())
    }
}

/// Each scan's stem map, one scan at a time (its points copied out and dropped after).
fn stem_maps(cloud: &Cloud, ids: &[u16], params: &Params) -> Vec<stems::StemMap> {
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
fn refine_all(scans: &[icp::Surface], ids: &[u16], ties: &mut Ties, p: &RegisterParams) {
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

fn judge(r: &mut RegistrationReport, p: &RegisterParams) {
    let limit = p.max_rmse_m;
    if let Some(v) = r.target_rmse_m.filter(|v| *v > limit) {
        r.reasons.push(format!(
            "target RMSE {:.1} mm exceeds {:.1} mm",
            v * 1e3,
            limit * 1e3
        ));
    }
    for s in &r.scans {
        match (&s.reason, s.method) {
            (Some(why), TieMethod::Untied) => r.warnings.push(format!(
                "scan {}{} left out of the plot ({why}): trees only it saw are missing",
                s.scan,
                s.station
                    .as_ref()
                    .map_or(String::new(), |n| format!(" ({n})"))
            )),
            (Some(why), _) => r.reasons.push(format!("scan {}: {why}", s.scan)),
            (None, _) => {}
        }
        let Some(i) = s.icp.as_ref() else { continue };
        if !i.converged {
            r.reasons.push(format!(
                "ICP of scan {} did not converge ({} iterations)",
                s.scan, i.iterations
            ));
        } else if i.stem_overlap < p.icp_min_stem_overlap {
            r.reasons.push(format!(
                "scan {}: only {:.0} % of its stem surfaces meet the other scans after ICP (below {:.0} %): the alignment is wrong or the scans hardly overlap",
                s.scan,
                100.0 * i.stem_overlap,
                100.0 * p.icp_min_stem_overlap
            ));
        }
    }
    if let Some(g) = &r.georef {
        let (what, e) = if g.check.n > 0 {
            ("check", &g.check)
        } else {
            ("control", &g.control)
        };
        if e.xyz > limit {
            r.reasons.push(format!(
                "georeferencing {what}-point RMSE {:.1} mm exceeds {:.1} mm",
                e.xyz * 1e3,
                limit * 1e3
            ));
        }
    }
    r.pass = r.reasons.is_empty();
}

/// The first of `hyps` (best first) that ICP confirms — converged, with the scan's stems on
/// the others' — as `(transform, ICP report, correspondences explained)`. A rival motion
/// nearly as well supported that ICP also confirms elsewhere makes the tie ambiguous.
fn confirm(
    hyps: &[features::Hypothesis],
    scan: &icp::Surface,
    others: &icp::Surface,
    p: &RegisterParams,
) -> std::result::Result<(Similarity, icp::IcpReport, usize), String> {
    let Some(top) = hyps.first() else {
        return Err(format!(
            "no motion explains {} of them",
            p.feature_min_inliers
        ));
    };
    let check = |h: &features::Hypothesis| {
        let (t, r) = icp::refine(scan, others, h.transform, p);
        (r.converged && r.stem_overlap >= p.icp_min_stem_overlap).then_some((t, r, h.inliers))
    };
    for (k, h) in hyps.iter().enumerate() {
        let Some(found) = check(h) else { continue };
        let rival = hyps[k + 1..]
            .iter()
            .filter(|r| 10 * r.inliers >= 7 * h.inliers)
            .filter_map(&check)
            .find(|r| moves_apart(&r.0, &found.0));
        if let Some(r) = rival {
            return Err(format!(
                "ambiguous: two motions ICP confirms explain {} and {} of them",
                h.inliers, r.2
            ));
        }
        return Ok(found);
    }
    Err(format!(
        "ICP confirmed none of {} motions (the best explains {})",
        hyps.len(),
        top.inliers
    ))
}

/// Whether two motions put a point 20 m out more than 5 cm apart.
fn moves_apart(a: &Similarity, b: &Similarity) -> bool {
    let q = Vector3::new(20.0, 20.0, 0.0);
    (a.apply(&q) - b.apply(&q)).norm() > 0.05
}

/// Each scan's keypoints for the descriptor tie, one scan's points at a time.
fn keypoints(cloud: &Cloud, ids: &[u16], p: &RegisterParams) -> Vec<features::Keypoints> {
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
fn surfaces(cloud: &Cloud, ids: &[u16], p: &RegisterParams) -> Vec<icp::Surface> {
    ids.iter()
        .map(|id| icp::Surface::of(&points_of(cloud, *id), p))
        .collect()
}

/// The scanner of a scan, local coordinates being the world's minus `o`: at the frame's
/// origin when that lies inside the scan's plan extent and within 5 m of its height range (a
/// scan exported in its scanner's own frame, as TLS software writes single scans), else —
/// a scan delivered in a project frame — 1.5 m over the foot of the scan's densest 1 m column:
/// a terrestrial scanner samples the ground around its tripod most densely. Decimetres off
/// change a far target's expected hits by a few per cent.
fn scanner_at(points: &[Vector3<f64>], o: Vector3<f64>) -> Option<Vector3<f64>> {
    let at = -o;
    let mut lo = Vector3::repeat(f64::INFINITY);
    let mut hi = Vector3::repeat(f64::NEG_INFINITY);
    for q in points {
        lo = lo.inf(q);
        hi = hi.sup(q);
    }
    let inside = at.x > lo.x && at.x < hi.x && at.y > lo.y && at.y < hi.y;
    if inside && at.z > lo.z - 5.0 && at.z < hi.z + 5.0 {
        return Some(at);
    }
    // Only a scan in a project frame pays for the column count.
    let mut cols: HashMap<(i64, i64), (u32, f64), FastHash> = HashMap::with_hasher(FastHash);
    for q in points {
        let e = cols
            .entry((q.x.floor() as i64, q.y.floor() as i64))
            .or_insert((0, f64::INFINITY));
        e.0 += 1;
        e.1 = e.1.min(q.z);
    }
    cols.into_iter()
        .max_by_key(|(k, v)| (v.0, std::cmp::Reverse(*k)))
        .map(|((x, y), (_, z))| Vector3::new(x as f64 + 0.5, y as f64 + 0.5, z + 1.5))
}

/// The scanner of a scan ([`scanner_at`]) with its angular density.
fn scanner(points: &[Vector3<f64>], o: Vector3<f64>) -> Option<targets::Scanner> {
    let at = scanner_at(points, o)?;
    let per_sr = targets::angular_density(points, &at)?;
    Some(targets::Scanner { at, per_sr })
}

/// One scan's points in the merged cloud's local frame (f64), copied out one scan at a time.
fn points_of(cloud: &Cloud, id: u16) -> Vec<Vector3<f64>> {
    cloud
        .xyz
        .iter()
        .zip(&cloud.scan)
        .filter(|(_, s)| **s == id)
        .map(|(q, _)| Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64))
        .collect()
}

/// A local-frame transform (coordinates minus `o`) as a world-frame one.
fn to_world(t: &Similarity, o: &Vector3<f64>) -> Similarity {
    Similarity {
        translation: t.translation + o - t.scale * (t.rotation * o),
        ..*t
    }
}

/// Applies a world-frame transform per scan, in place; the new origin is the floored minimum
/// of the result, as for any cloud, so the local coordinates keep their precision.
fn transform_cloud<'a>(mut cloud: Cloud, by_scan: impl Fn(u16) -> &'a Similarity) -> Cloud {
    let o = Vector3::from(cloud.origin);
    let world = |q: &[f32; 3], s: u16| {
        by_scan(s).apply(&(o + Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)))
    };
    let origin = crate::cloud::floor_min(
        cloud
            .xyz
            .iter()
            .zip(&cloud.scan)
            .map(|(q, s)| world(q, *s).into()),
    );
    for (q, s) in cloud.xyz.iter_mut().zip(&cloud.scan) {
        let w = world(q, *s);
        *q = [
            (w.x - origin[0]) as f32,
            (w.y - origin[1]) as f32,
            (w.z - origin[2]) as f32,
        ];
    }
    cloud.origin = origin;
    cloud
}

struct TargetSolution {
    /// Whether targets tied the scan (the reference always).
    done: Vec<bool>,
    transforms: Vec<Similarity>,
    found: Vec<Vec<Sphere>>,
    matched: Vec<usize>,
    per_scan_rmse: Vec<Option<f64>>,
    residuals: Vec<TargetResidual>,
    /// `(scan, adjusted centre, centre in the scan)` per sighting that tied scans.
    ties: Vec<(usize, Vector3<f64>, Vector3<f64>)>,
}

/// Targets per scan, scans joined one at a time to the growing target map (the scan with the
/// most matches first), then all ties adjusted together.
fn register_targets(
    cloud: &Cloud,
    ids: &[u16],
    reg: &Registration,
    o: Vector3<f64>,
    p: &RegisterParams,
) -> TargetSolution {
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
            let scanner = scanner(&points, o);
            let s = tracing::info_span!("targets", scan = id)
                .in_scope(|| targets::detect(&points, scanner.as_ref(), p));
            centres.push(s.iter().map(|t| Vector3::from(t.centre)).collect());
            found.push(s);
        } else {
            centres.push(given);
            found.push(Vec::new());
        }
    }
    let n = ids.len();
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
    // Only targets seen twice or more tie scans together.
    let mut seen = vec![0usize; map.len()];
    for g in gid.iter().flatten().flatten() {
        seen[*g] += 1;
    }
    let ties: Vec<matching::Tie> = (0..n)
        .flat_map(|s| {
            gid[s]
                .iter()
                .enumerate()
                .filter_map(move |(j, g)| g.map(|g| (s, j, g)))
        })
        .filter(|(_, _, g)| seen[*g] > 1)
        .map(|(s, j, g)| (s, g, centres[s][j]))
        .collect();
    let x = matching::adjust(&ties, &mut transforms, 0, map.len());
    let mut residuals = Vec::new();
    let mut per_scan: Vec<Vec<f64>> = vec![Vec::new(); n];
    for (s, g, q) in &ties {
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
