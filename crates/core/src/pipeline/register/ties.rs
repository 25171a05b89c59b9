//! Tie bookkeeping: per scan, its transform into the reference scan's frame, what tied it
//! (targets, stems, surface features, its pose as given) or why nothing did; the cues taken in
//! turn, and the QC checks of the cues against each other and against the field priors.
use nalgebra::Vector3;

use super::adjust::TargetSolution;
use super::confirm::confirm;
use super::icp;
use super::params::{RegisterParams, RegistrationMode};
use super::report::TieMethod;
use super::rigid::{self, Similarity};
use super::{features, matching, stems};
use crate::plot::control::StationPrior;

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

/// Per scan: its transform into the reference scan's frame (local coordinates) and what tied it.
pub(super) struct Ties {
    /// The scan whose frame the others are put in: the first, unless marker-free registration
    /// starts from the scan with the most stems.
    pub(super) reference: usize,
    /// Control points are given in the first scan's frame: it stays the reference.
    pub(super) fixed_reference: bool,
    pub(super) local: Vec<Similarity>,
    pub(super) method: Vec<TieMethod>,
    pub(super) reason: Vec<Option<String>>,
    pub(super) targets_found: Vec<usize>,
    pub(super) targets_matched: Vec<usize>,
    pub(super) target_rmse: Vec<Option<f64>>,
    /// Each target sighting that tied scans: `(scan, adjusted centre, centre in the scan)`.
    pub(super) target_ties: Vec<(usize, Vector3<f64>, Vector3<f64>)>,
    pub(super) target_final: Vec<Option<f64>>,
    /// Matched stems `(map stem, scan stem)` and the map they were matched in.
    pub(super) stem_pairs: Vec<Vec<(usize, usize)>>,
    pub(super) stem_map: stems::StemMap,
    pub(super) stem_rmse: Vec<Option<f64>>,
    pub(super) feature_pairs: Vec<usize>,
    pub(super) icp: Vec<Option<icp::IcpReport>>,
    /// Field priors per scan, and the local frame's origin they are converted with.
    pub(super) priors: Vec<Option<StationPrior>>,
    pub(super) origin: Vector3<f64>,
}

impl Ties {
    /// Mode `icp` starts every scan from its pose as given; the others from nothing.
    pub(super) fn new(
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
    pub(super) fn check_priors(&mut self) {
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

    pub(super) fn untied(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.method.len()).filter(|&s| self.method[s] == TieMethod::Untied)
    }

    pub(super) fn tied(&self, s: usize) -> bool {
        self.method[s] != TieMethod::Untied
    }

    pub(super) fn take_targets(&mut self, t: &TargetSolution) {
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
    pub(super) fn check_targets(&mut self, tol: f64) {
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
    pub(super) fn take_stems(&mut self, maps: &[stems::StemMap], p: &RegisterParams) {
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
    pub(super) fn take_features(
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
    pub(super) fn check_stems(&mut self, maps: &[stems::StemMap], tol: f64) {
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
