//! ICP between two campaigns on the surfaces that do not move: the ground and the lower
//! stems (a band above the terrain under each stem). Crowns move with wind and growth, so
//! nothing above the band takes part. Point-to-plane, normals from local PCA of voxel
//! centroids (ground normals up, stem normals out from the stem's centre), correspondences
//! trimmed at a robust multiple of their spread. A stem grows between the campaigns: its
//! surface moves out along its normals by the same amount all round, so each stem carries its
//! own radial offset, eliminated from the normal equations (its pairs centred on their mean)
//! rather than taken for a motion. The transform's
//! uncertainty is the normal equations' covariance scaled by the residual variance, beside a
//! jackknife over azimuth sectors (what correlated residuals hide from the formal one), and a
//! QC that fails on too few correspondences, a high residual, no convergence or a correction
//! that slid away from the initial guess.
use nalgebra::{Matrix3, Matrix6, Rotation3, Unit, Vector3, Vector6};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::Epoch;
use crate::cloud::class;
use crate::geometry::lsq::Normal;
use crate::geometry::{Index, Shape, voxel};
use crate::params::check::Check;
use crate::pipeline::register::icp::inverse;
use crate::pipeline::register::rigid::Similarity;

/// ICP on ground and lower stems, after the stems' (or monuments') initial transform.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct IcpParams {
    /// Refine a marker-free co-registration by ICP when both runs kept their ground and
    /// lower stems (stable.laz), and check a monument fit against it (default true).
    pub enabled: bool,
    /// Lowest stem point used, above the terrain under its stem (m; default 0.3 — below it,
    /// litter, roots and the ground filter's margin).
    pub stem_min_m: f64,
    /// Highest stem point used (m; default 3 — below branches and crowns, which move).
    pub stem_max_m: f64,
    /// A point is on a stem when within its DBH radius plus this of its centre in plan (m;
    /// default 0.1: taper and buttresses, not the neighbour's shrubs).
    pub stem_margin_m: f64,
    /// Voxel of the ground samples (m; default 0.1: the terrain is smooth at that scale and
    /// a hectare stays at 10⁵ samples).
    pub ground_voxel_m: f64,
    /// Voxel of the stem samples (m; default 0.02: a 20 cm stem keeps its curvature).
    pub stem_voxel_m: f64,
    /// Neighbours of a sample whose PCA gives its normal (default 12).
    pub neighbours: usize,
    /// Largest surface variation (smallest eigenvalue over their sum) of a sample's
    /// neighbourhood: above it the sample is no surface (leaves, twigs; default 0.05).
    pub max_variation: f64,
    /// Farthest nearest neighbour taken as a correspondence (m; default 0.1: a ground voxel's
    /// half diagonal plus the stems' guess, within a centimetre at the plot's edge, plus a
    /// stem's radial growth).
    pub max_distance_m: f64,
    /// Correspondences whose point-to-plane residual exceeds this many robust SDs (1.4826 ×
    /// median |residual|) are trimmed (default 3).
    pub trim_sd: f64,
    /// The trimming cut never falls below this (m; default 0.003: below the range noise,
    /// a tight cut keeps only the lucky pairs and biases nothing but the RMS).
    pub min_cut_m: f64,
    /// Least |cos| between the normals of a correspondence (default 0.8).
    pub min_normal_cos: f64,
    /// Most iterations (default 30).
    pub max_iterations: usize,
    /// Converged when an iteration moves a point at `error_radius_m` by less than this (m;
    /// default 1e-5).
    pub tolerance_m: f64,
    /// QC: fewest ground and fewest stem correspondences, each (default 200: the ground
    /// fixes height and tilt, the stems the plan position and heading).
    pub min_pairs: usize,
    /// QC: largest RMS point-to-plane residual (m; default 0.01).
    pub max_rmse_m: f64,
    /// QC: largest move of a point at `error_radius_m` away from the initial transform (m;
    /// default 0.05: more is ICP sliding, not refining).
    pub max_correction_m: f64,
    /// Azimuth sectors of the jackknife (default 8).
    pub sectors: usize,
    /// With monuments: the surfaces' transform replaces the monuments' when its QC passes and
    /// it lies within this many of the monument fit's error (`error_at_radius_m`, jackknife)
    /// of it — a few monuments measured to a millimetre extrapolate worse to the plot's edge
    /// than thousands of ground and stem pairs; 0 keeps the monuments' transform (ICP a check).
    pub monument_agreement: f64,
}

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams {
            enabled: true,
            stem_min_m: 0.3,
            stem_max_m: 3.0,
            stem_margin_m: 0.1,
            ground_voxel_m: 0.1,
            stem_voxel_m: 0.02,
            neighbours: 12,
            max_variation: 0.05,
            max_distance_m: 0.1,
            trim_sd: 3.0,
            min_cut_m: 0.003,
            min_normal_cos: 0.8,
            max_iterations: 30,
            tolerance_m: 1e-5,
            min_pairs: 200,
            max_rmse_m: 0.01,
            max_correction_m: 0.05,
            sectors: 8,
            monument_agreement: 3.0,
        }
    }
}

impl IcpParams {
    /// Range checks into `c`, each field under `icp.`.
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("icp.stem_min_m", self.stem_min_m, 0.0, 20.0);
        c.range("icp.stem_max_m", self.stem_max_m, self.stem_min_m, 50.0);
        c.range("icp.stem_margin_m", self.stem_margin_m, 0.0, 2.0);
        c.range("icp.ground_voxel_m", self.ground_voxel_m, 0.001, 5.0);
        c.range("icp.stem_voxel_m", self.stem_voxel_m, 0.001, 1.0);
        c.count("icp.neighbours", self.neighbours, 4, 200);
        c.range("icp.max_variation", self.max_variation, 0.0, 1.0 / 3.0);
        c.range("icp.max_distance_m", self.max_distance_m, 1e-4, 5.0);
        c.range("icp.trim_sd", self.trim_sd, 0.5, 100.0);
        c.range("icp.min_cut_m", self.min_cut_m, 0.0, 1.0);
        c.range("icp.min_normal_cos", self.min_normal_cos, 0.0, 1.0);
        c.count("icp.max_iterations", self.max_iterations, 1, 1000);
        c.range("icp.tolerance_m", self.tolerance_m, 1e-9, 1.0);
        c.count("icp.min_pairs", self.min_pairs, 6, 100_000_000);
        c.range("icp.max_rmse_m", self.max_rmse_m, 1e-5, 1.0);
        c.range("icp.max_correction_m", self.max_correction_m, 1e-5, 100.0);
        c.count("icp.sectors", self.sectors, 3, 360);
        c.range(
            "icp.monument_agreement",
            self.monument_agreement,
            0.0,
            100.0,
        );
    }
}

/// What ICP found, and whether to trust it.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct SurfaceIcp {
    /// Ground samples of the earlier and the later campaign.
    pub ground_samples: [usize; 2],
    /// Lower-stem samples of the earlier and the later campaign.
    pub stem_samples: [usize; 2],
    /// Iterations run.
    pub iterations: usize,
    /// The last iteration moved a point at the error radius by less than the tolerance.
    pub converged: bool,
    /// Ground correspondences kept in the last iteration.
    pub ground_pairs: usize,
    /// Stem correspondences kept in the last iteration.
    pub stem_pairs: usize,
    /// RMS point-to-plane residual of the kept correspondences (m).
    pub rmse_m: f64,
    /// The trimming cut of the last iteration (m).
    pub cut_m: f64,
    /// How far ICP moved a point at the error radius from the initial transform, the largest
    /// over four directions (m). With monuments, their fit is the initial transform: this is
    /// how far the surfaces disagree with it.
    pub correction_m: f64,
    /// Formal SD of the rotation about x, y, z (degrees): the normal equations' covariance
    /// scaled by the residual variance.
    pub sd_rotation_deg: [f64; 3],
    /// Formal SD of the translation along x, y, z (m), about the correspondences' centroid.
    pub sd_translation_m: [f64; 3],
    /// Formal SD of where the transform puts a point at the error radius from the
    /// correspondences' centroid, the largest over four directions (m).
    pub formal_error_at_radius_m: f64,
    /// Jackknife SD of the same, leaving out one azimuth sector of correspondences at a time
    /// (m); `null` when a sector left too few to solve.
    pub sector_error_at_radius_m: Option<f64>,
    /// QC verdict.
    pub pass: bool,
    /// Why `pass` is false.
    pub reasons: Vec<String>,
}

impl SurfaceIcp {
    /// The larger of the formal and the sector error (m): correlated residuals make the
    /// formal one optimistic.
    pub fn error_at_radius_m(&self) -> f64 {
        self.sector_error_at_radius_m
            .map_or(self.formal_error_at_radius_m, |s| {
                s.max(self.formal_error_at_radius_m)
            })
    }
}

/// A campaign's stable surfaces: samples local to `origin` with unit normals (ground up,
/// stems out), the first `ground` of them ground, the rest lower stems with the index of
/// their stem in `tree`.
pub(crate) struct Surface {
    origin: Vector3<f64>,
    points: Vec<Vector3<f64>>,
    normals: Vec<Vector3<f64>>,
    ground: usize,
    /// Per stem sample (after the ground ones), its stem.
    tree: Vec<u32>,
}

impl Surface {
    /// The ground (class 2) and lower-stem samples of `e`'s classified cloud; `None`
    /// without one.
    pub(crate) fn of(e: &Epoch, p: &IcpParams) -> Option<Surface> {
        let cloud = e.cloud.as_ref()?;
        let origin = Vector3::from(cloud.origin);
        let stems = Stems::of(e, origin, p);
        let kinds: Vec<(bool, Vector3<f64>)> = cloud
            .xyz
            .par_iter()
            .zip(&cloud.class)
            .filter_map(|(q, &cl)| {
                let v = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
                if cl == class::GROUND {
                    Some((true, v))
                } else {
                    stems.as_ref()?.holds(&v, p).then_some((false, v))
                }
            })
            .collect();
        let (ground, stem): (Vec<_>, Vec<_>) = kinds.into_iter().partition(|k| k.0);
        let strip = |v: Vec<(bool, Vector3<f64>)>| v.into_iter().map(|k| k.1).collect::<Vec<_>>();
        let (mut points, mut normals) = sampled(&strip(ground), p.ground_voxel_m, p);
        for n in &mut normals {
            if n.z < 0.0 {
                *n = -*n;
            }
        }
        let n_ground = points.len();
        let (sp, mut sn) = sampled(&strip(stem), p.stem_voxel_m, p);
        let mut tree = Vec::with_capacity(sp.len());
        if let Some(stems) = &stems {
            for (q, n) in sp.iter().zip(&mut sn) {
                let (j, axis) = stems.nearest(q);
                if n.x * (q.x - axis[0] as f64) + n.y * (q.y - axis[1] as f64) < 0.0 {
                    *n = -*n;
                }
                tree.push(j);
            }
        }
        points.extend(sp);
        normals.extend(sn);
        Some(Surface {
            origin,
            points,
            normals,
            ground: n_ground,
            tree,
        })
    }

    fn counts(&self) -> (usize, usize) {
        (self.ground, self.points.len() - self.ground)
    }

    /// The stem of sample `i`, `None` for a ground sample.
    fn stem_of(&self, i: usize) -> Option<u32> {
        i.checked_sub(self.ground)
            .and_then(|k| self.tree.get(k).copied())
    }
}

/// The stems of a campaign in plan, local to its cloud's origin: where the lower-stem band is.
struct Stems {
    index: Index,
    plan: Vec<[f32; 3]>,
    /// Per stem: terrain height under it (local) and its radius of reach (m).
    at: Vec<(f64, f64)>,
}

impl Stems {
    fn of(e: &Epoch, origin: Vector3<f64>, p: &IcpParams) -> Option<Stems> {
        let (plan, at): (Vec<[f32; 3]>, Vec<(f64, f64)>) = e
            .trees
            .iter()
            .filter_map(|t| {
                let d = t.row.dbh_cm?;
                let (x, y) = (t.row.x - origin.x, t.row.y - origin.y);
                Some((
                    [x as f32, y as f32, 0.0],
                    (t.row.z_ground - origin.z, d / 200.0 + p.stem_margin_m),
                ))
            })
            .unzip();
        Some(Stems {
            index: Index::new(&plan)?,
            plan,
            at,
        })
    }

    /// The stem nearest `v` in plan: its index and its centre.
    fn nearest(&self, v: &Vector3<f64>) -> (u32, [f32; 3]) {
        let (j, _) = self.index.nearest(&[v.x as f32, v.y as f32, 0.0]);
        (j, self.plan[j as usize])
    }

    /// `v` is in the lower-stem band of its nearest stem.
    fn holds(&self, v: &Vector3<f64>, p: &IcpParams) -> bool {
        let (j, d2) = self.index.nearest(&[v.x as f32, v.y as f32, 0.0]);
        let (zg, reach) = self.at[j as usize];
        let h = v.z - zg;
        (d2 as f64) <= reach * reach && (p.stem_min_m..=p.stem_max_m).contains(&h)
    }
}

/// Voxel centroids of `points` that lie on a surface, with their PCA normals.
fn sampled(
    points: &[Vector3<f64>],
    cell: f64,
    p: &IcpParams,
) -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
    let sample = voxel::centroids(points, cell);
    let Some(index) = Index::new(&sample) else {
        return (Vec::new(), Vec::new());
    };
    let kept: Vec<(Vector3<f64>, Vector3<f64>)> = sample
        .par_iter()
        .filter_map(|q| {
            let nb = index.knn(q, p.neighbours);
            if nb.len() < p.neighbours {
                return None;
            }
            let s = Shape::of(nb.iter().map(|(i, _)| &sample[*i as usize]))?;
            let variation = s.values[0] / s.values.iter().sum::<f64>().max(1e-18);
            let v = Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            (variation <= p.max_variation).then_some((v, s.normal()))
        })
        .collect();
    kept.into_iter().unzip()
}

/// `t` (world → world) as a transform of `b`'s local coordinates into `a`'s.
fn localised(t: &Similarity, a: &Surface, b: &Surface) -> Similarity {
    Similarity {
        rotation: t.rotation,
        translation: t.scale * (t.rotation * b.origin) + t.translation - a.origin,
        scale: t.scale,
    }
}

/// The inverse of [`localised`].
fn globalised(l: &Similarity, a: &Surface, b: &Surface) -> Similarity {
    Similarity {
        rotation: l.rotation,
        translation: l.translation + a.origin - l.scale * (l.rotation * b.origin),
        scale: l.scale,
    }
}

/// One iteration's kept correspondences: their normal equations (whole and per sector)
/// about `centre`, and their statistics.
struct Step {
    centre: Vector3<f64>,
    whole: Normal<6>,
    sectors: Vec<Normal<6>>,
    pairs: [usize; 2],
    /// Stems whose radial offsets were eliminated (degrees of freedom they took).
    stems: usize,
    sum_sq: f64,
    cut: f64,
}

/// Refines `init` (later campaign's world coordinates → earlier's) on the campaigns' stable
/// surfaces. Returns the refined transform and the report; a report that fails its QC comes
/// with `init` unchanged.
pub(crate) fn refine(
    a: &Surface,
    b: &Surface,
    init: &Similarity,
    radius: f64,
    p: &IcpParams,
) -> (Similarity, SurfaceIcp) {
    let (ga, sa) = a.counts();
    let (gb, sb) = b.counts();
    let mut report = SurfaceIcp {
        ground_samples: [ga, gb],
        stem_samples: [sa, sb],
        ..Default::default()
    };
    let pts: Vec<[f32; 3]> = a
        .points
        .iter()
        .map(|v| [v.x as f32, v.y as f32, v.z as f32])
        .collect();
    let Some(index) = Index::new(&pts) else {
        return failed(
            report,
            init,
            "the earlier campaign has no ground or stem samples",
        );
    };
    let start = localised(init, a, b);
    let mut t = start;
    let mut last = None;
    for _ in 0..p.max_iterations {
        report.iterations += 1;
        let Some(step) = correspond(a, b, &index, &t, p) else {
            break;
        };
        let Some(x) = solve(&step.whole) else {
            return failed(
                report,
                init,
                "the correspondences do not fix all six parameters",
            );
        };
        t = increment(&x, &step.centre).compose(&t);
        let moved = rotation_part(&x).norm() * radius + translation_part(&x).norm();
        last = Some(step);
        if moved < p.tolerance_m {
            report.converged = true;
            break;
        }
    }
    let Some(step) = last else {
        return failed(report, init, "no correspondences within reach");
    };
    summarise(&mut report, &step, &start, &t, radius, p);
    if report.pass {
        (globalised(&t, a, b), report)
    } else {
        (*init, report)
    }
}

/// `report` failed for `why`, the transform left at `init`.
fn failed(mut report: SurfaceIcp, init: &Similarity, why: &str) -> (Similarity, SurfaceIcp) {
    report.pass = false;
    report.reasons.push(why.to_string());
    (*init, report)
}

/// One correspondence: `b`'s sample, `a`'s, the point-to-plane residual (m).
type Pair = (u32, u32, f64);

/// Correspondences of `b`'s samples under `t` with `a`'s nearest of the same kind within
/// reach and with agreeing normals, trimmed at the robust cut (on a stem's pairs, about
/// their median: its growth); `None` with fewer than six.
fn correspond(
    a: &Surface,
    b: &Surface,
    index: &Index,
    t: &Similarity,
    p: &IcpParams,
) -> Option<Step> {
    let reach2 = p.max_distance_m * p.max_distance_m;
    let found: Vec<Pair> = (0..b.points.len())
        .into_par_iter()
        .filter_map(|i| {
            let q = t.apply(&b.points[i]);
            let (j, d2) = index.nearest(&[q.x as f32, q.y as f32, q.z as f32]);
            let j = j as usize;
            let same_kind = (i < b.ground) == (j < a.ground);
            let n = a.normals[j];
            let agree = (t.rotation * b.normals[i]).dot(&n) >= p.min_normal_cos;
            ((d2 as f64) <= reach2 && same_kind && agree)
                .then(|| (i as u32, j as u32, n.dot(&(q - a.points[j]))))
        })
        .collect();
    let offsets = stem_medians(b, &found);
    let centred = |f: &Pair| f.2 - b.stem_of(f.0 as usize).map_or(0.0, |k| offsets[k as usize]);
    let mut abs: Vec<f64> = found.iter().map(|f| centred(f).abs()).collect();
    if abs.len() < 6 {
        return None;
    }
    let mid = abs.len() / 2;
    let median = *abs.select_nth_unstable_by(mid, f64::total_cmp).1;
    let cut = (p.trim_sd * 1.4826 * median).max(p.min_cut_m);
    let kept: Vec<Pair> = found
        .into_iter()
        .filter(|f| centred(f).abs() <= cut)
        .collect();
    if kept.len() < 6 {
        return None;
    }
    let centre = kept
        .iter()
        .map(|f| a.points[f.1 as usize])
        .sum::<Vector3<f64>>()
        / kept.len() as f64;
    Some(accumulate(a, b, t, &kept, centre, cut, p.sectors))
}

/// Median residual of each of `b`'s stems over `found` (0 for a stem without pairs).
fn stem_medians(b: &Surface, found: &[Pair]) -> Vec<f64> {
    let stems = b.tree.iter().map(|&k| k as usize + 1).max().unwrap_or(0);
    let mut per: Vec<Vec<f64>> = vec![Vec::new(); stems];
    for f in found {
        if let Some(k) = b.stem_of(f.0 as usize) {
            per[k as usize].push(f.2);
        }
    }
    per.into_iter()
        .map(|mut r| {
            if r.is_empty() {
                return 0.0;
            }
            let mid = r.len() / 2;
            *r.select_nth_unstable_by(mid, f64::total_cmp).1
        })
        .collect()
}

/// One stem's sums: Σ J, Σ r, Σ a-point, count, and its raw JᵀJ, Jᵀr, Σ r².
#[derive(Clone)]
struct StemSums {
    j: Vector6<f64>,
    r: f64,
    at: Vector3<f64>,
    n: usize,
    jtj: Matrix6<f64>,
    jtr: Vector6<f64>,
    rr: f64,
}

impl Default for StemSums {
    fn default() -> Self {
        StemSums {
            j: Vector6::zeros(),
            r: 0.0,
            at: Vector3::zeros(),
            n: 0,
            jtj: Matrix6::zeros(),
            jtr: Vector6::zeros(),
            rr: 0.0,
        }
    }
}

/// The normal equations of the kept pairs about `centre`, whole and per azimuth sector: the
/// ground pairs as they are, each stem's pairs with its radial offset eliminated (a stem
/// falls in the sector of its pairs' mean).
fn accumulate(
    a: &Surface,
    b: &Surface,
    t: &Similarity,
    kept: &[Pair],
    centre: Vector3<f64>,
    cut: f64,
    sectors: usize,
) -> Step {
    let mut step = Step {
        centre,
        whole: Normal::zeros(),
        sectors: (0..sectors).map(|_| Normal::zeros()).collect(),
        pairs: [0, 0],
        stems: 0,
        sum_sq: 0.0,
        cut,
    };
    let mut stems: Vec<StemSums> =
        vec![StemSums::default(); b.tree.iter().map(|&k| k as usize + 1).max().unwrap_or(0)];
    for &(i, j, r) in kept {
        let (q, n, at) = (
            t.apply(&b.points[i as usize]),
            a.normals[j as usize],
            a.points[j as usize],
        );
        let c = (q - centre).cross(&n);
        let jac = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z);
        match b.stem_of(i as usize) {
            None => {
                step.sectors[sector(&(at - centre), sectors)].add(&jac, r, 1.0);
                step.sum_sq += r * r;
                step.pairs[0] += 1;
            }
            Some(k) => {
                let s = &mut stems[k as usize];
                s.j += jac;
                s.r += r;
                s.at += at;
                s.n += 1;
                s.jtj += jac * jac.transpose();
                s.jtr += jac * r;
                s.rr += r * r;
                step.pairs[1] += 1;
            }
        }
    }
    for s in stems.iter().filter(|s| s.n > 1) {
        let n = s.n as f64;
        let k = sector(&(s.at / n - centre), sectors);
        step.sectors[k].jtj += s.jtj - s.j * s.j.transpose() / n;
        step.sectors[k].jtr += s.jtr - s.j * (s.r / n);
        step.sum_sq += (s.rr - s.r * s.r / n).max(0.0);
        step.stems += 1;
    }
    for s in &step.sectors {
        step.whole.jtj += s.jtj;
        step.whole.jtr += s.jtr;
    }
    step
}

/// The azimuth sector of offset `d` among `n`.
fn sector(d: &Vector3<f64>, n: usize) -> usize {
    let turn = (d.y.atan2(d.x) / std::f64::consts::TAU).rem_euclid(1.0);
    ((turn * n as f64) as usize).min(n - 1)
}

/// The Gauss–Newton step (rotation vector, translation) of normal equations `n`.
fn solve(n: &Normal<6>) -> Option<Vector6<f64>> {
    n.jtj.lu().solve(&(-n.jtr))
}

fn rotation_part(x: &Vector6<f64>) -> Vector3<f64> {
    Vector3::new(x[0], x[1], x[2])
}

fn translation_part(x: &Vector6<f64>) -> Vector3<f64> {
    Vector3::new(x[3], x[4], x[5])
}

/// The rigid motion of step `x`: rotation about `centre`, then the translation.
fn increment(x: &Vector6<f64>, centre: &Vector3<f64>) -> Similarity {
    let w = rotation_part(x);
    let rotation = match Unit::try_new(w, 1e-15) {
        Some(axis) => *Rotation3::from_axis_angle(&axis, w.norm()).matrix(),
        None => Matrix3::identity(),
    };
    Similarity {
        rotation,
        translation: translation_part(x) + centre - rotation * centre,
        scale: 1.0,
    }
}

/// The four probes `radius` from `centre` (east, north, west, south).
fn probes(centre: &Vector3<f64>, radius: f64) -> [Vector3<f64>; 4] {
    [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)]
        .map(|(x, y)| centre + Vector3::new(x * radius, y * radius, 0.0))
}

/// How a small step `x` about `centre` moves `q`: the 3×6 Jacobian [−[q − c]ₓ | I].
fn lever(q: &Vector3<f64>, centre: &Vector3<f64>) -> nalgebra::Matrix3x6<f64> {
    let d = q - centre;
    let mut m = nalgebra::Matrix3x6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&(-d.cross_matrix()));
    m.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&Matrix3::identity());
    m
}

/// Fills the report from the last iteration: residuals, correction, formal and sector
/// errors, and the QC.
fn summarise(
    report: &mut SurfaceIcp,
    step: &Step,
    start: &Similarity,
    t: &Similarity,
    radius: f64,
    p: &IcpParams,
) {
    let n = step.pairs[0] + step.pairs[1];
    [report.ground_pairs, report.stem_pairs] = step.pairs;
    report.rmse_m = (step.sum_sq / n as f64).sqrt();
    report.cut_m = step.cut;
    let at = probes(&step.centre, radius);
    let back = inverse(t);
    report.correction_m = at
        .iter()
        .map(|q| (start.apply(&back.apply(q)) - q).norm())
        .fold(0.0, f64::max);
    let dof = n.saturating_sub(6 + step.stems).max(1) as f64;
    let cov = step
        .whole
        .jtj
        .try_inverse()
        .map(|inv| inv * (step.sum_sq / dof));
    if let Some(cov) = cov {
        let sd = |k: usize| cov[(k, k)].max(0.0).sqrt();
        report.sd_rotation_deg = [0, 1, 2].map(|k| sd(k).to_degrees());
        report.sd_translation_m = [3, 4, 5].map(sd);
        report.formal_error_at_radius_m = at
            .iter()
            .map(|q| {
                let l = lever(q, &step.centre);
                (l * cov * l.transpose()).trace().max(0.0).sqrt()
            })
            .fold(0.0, f64::max);
    }
    report.sector_error_at_radius_m = sector_jackknife(step, &at);
    qc(report, cov.is_some(), p);
}

/// Jackknife SD at the probes, each sector's correspondences left out in turn (one
/// Gauss–Newton step from the converged transform: the problem is linear there).
fn sector_jackknife(step: &Step, at: &[Vector3<f64>; 4]) -> Option<f64> {
    let k = step.sectors.len();
    let mut moves: Vec<[Vector3<f64>; 4]> = Vec::with_capacity(k);
    for s in &step.sectors {
        let rest = Normal::<6> {
            jtj: step.whole.jtj - s.jtj,
            jtr: step.whole.jtr - s.jtr,
        };
        let x = solve(&rest)?;
        moves.push(at.map(|q| lever(&q, &step.centre) * x));
    }
    let worst = (0..4)
        .map(|i| {
            let mean = moves.iter().map(|m| m[i]).sum::<Vector3<f64>>() / k as f64;
            let ss: f64 = moves.iter().map(|m| (m[i] - mean).norm_squared()).sum();
            (ss * (k - 1) as f64 / k as f64).sqrt()
        })
        .fold(0.0, f64::max);
    Some(worst)
}

/// The QC on a summarised report.
fn qc(report: &mut SurfaceIcp, solvable: bool, p: &IcpParams) {
    let mut reasons = Vec::new();
    for (what, n) in [("ground", report.ground_pairs), ("stem", report.stem_pairs)] {
        if n < p.min_pairs {
            reasons.push(format!(
                "{n} {what} correspondences, at least {} needed",
                p.min_pairs
            ));
        }
    }
    if report.rmse_m > p.max_rmse_m {
        reasons.push(format!(
            "RMS point-to-plane residual {:.4} m exceeds {} m",
            report.rmse_m, p.max_rmse_m
        ));
    }
    if !report.converged {
        reasons.push(format!("not converged in {} iterations", report.iterations));
    }
    if report.correction_m > p.max_correction_m {
        reasons.push(format!(
            "moved {:.4} m from the initial transform at the error radius (at most {} m)",
            report.correction_m, p.max_correction_m
        ));
    }
    if !solvable {
        reasons.push("singular normal equations: no covariance".to_string());
    }
    report.pass = reasons.is_empty();
    report.reasons = reasons;
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tilted, undulating plane and four vertical cylinders (radius 0.15 m plus `grown`, the
    /// k-th grown k times that) about `base`, mapped by `map` (world → the campaign's frame)
    /// and local to `origin`.
    fn scene(base: Vector3<f64>, map: &Similarity, origin: Vector3<f64>, grown: f64) -> Surface {
        let (mut points, mut normals, mut tree) = (Vec::new(), Vec::new(), Vec::new());
        let mut ground = 0;
        for i in -60..=60 {
            for j in -60..=60 {
                let (x, y) = (i as f64 * 0.2, j as f64 * 0.2);
                let z = 0.05 * x + 0.02 * y + 0.2 * (0.3 * x).sin();
                points.push(Vector3::new(x, y, z));
                let n = Vector3::new(-0.05 - 0.06 * (0.3 * x).cos(), -0.02, 1.0).normalize();
                normals.push(n);
                ground += 1;
            }
        }
        for (s, (cx, cy)) in [(5.0, 1.0), (-4.0, 6.0), (-3.0, -5.0), (2.0, -7.0)]
            .into_iter()
            .enumerate()
        {
            for k in 0..72 {
                let a = k as f64 * 5f64.to_radians();
                for h in 0..20 {
                    let n = Vector3::new(a.cos(), a.sin(), 0.0);
                    let r = 0.15 + grown * (s + 1) as f64;
                    points.push(Vector3::new(cx, cy, 0.5 + 0.1 * h as f64) + r * n);
                    normals.push(n);
                    tree.push(s as u32);
                }
            }
        }
        Surface {
            origin,
            points: points
                .iter()
                .map(|q| map.apply(&(base + q)) - origin)
                .collect(),
            normals: normals.iter().map(|n| map.rotation * n).collect(),
            ground,
            tree,
        }
    }

    fn shift(d: Vector3<f64>) -> Similarity {
        Similarity {
            translation: d,
            ..Default::default()
        }
    }

    #[test]
    fn icp_recovers_a_small_motion_and_reports_a_tiny_error() {
        let base = Vector3::new(500_000.0, 6_000_000.0, 200.0);
        let a = scene(base, &Similarity::default(), base, 0.0);
        let local = Similarity {
            rotation: *Rotation3::from_euler_angles(0.0002, -0.0003, 0.001).matrix(),
            translation: Vector3::new(0.004, -0.003, 0.002),
            scale: 1.0,
        };
        // The truth (later frame → earlier) turns about the scene, not the CRS's zero.
        let truth = shift(base).compose(&local).compose(&shift(-base));
        let ob = base + Vector3::new(10.0, -10.0, 1.0);
        // The stems grew 4, 8, 12 and 16 mm in radius: no motion for ICP to find in that.
        let b = scene(base, &inverse(&truth), ob, 0.004);
        let (t, r) = refine(&a, &b, &Similarity::default(), 20.0, &IcpParams::default());
        assert!(r.pass && r.converged, "{r:?}");
        let probe = base + Vector3::new(20.0, 0.0, 0.0);
        let err = (t.apply(&probe) - truth.apply(&probe)).norm();
        assert!(err < 1e-5, "{err} {r:?}");
        assert!(r.ground_pairs > 1000 && r.stem_pairs > 1000, "{r:?}");
        assert!(r.formal_error_at_radius_m < 1e-4, "{r:?}");
    }

    #[test]
    fn too_few_stems_fail_the_qc_and_keep_the_initial_transform() {
        let o = Vector3::zeros();
        let a = scene(o, &Similarity::default(), o, 0.0);
        let keep = a.ground + 100;
        let a = Surface {
            points: a.points[..keep].to_vec(),
            normals: a.normals[..keep].to_vec(),
            tree: a.tree[..100].to_vec(),
            ..a
        };
        let b = scene(o, &Similarity::default(), o, 0.0);
        let init = Similarity {
            translation: Vector3::new(0.001, 0.0, 0.0),
            ..Default::default()
        };
        let (t, r) = refine(&a, &b, &init, 20.0, &IcpParams::default());
        assert!(!r.pass, "{r:?}");
        assert!(
            r.reasons.iter().any(|s| s.contains("stem correspondences")),
            "{r:?}"
        );
        assert_eq!(t, init);
    }
}
