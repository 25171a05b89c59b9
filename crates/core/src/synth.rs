//! Synthetic forest plots with exact truth, for tests and benchmarks.
//!
//! Terrain: a tilted plane plus smooth bumps. Stems: tapered, some leaning, sampled on
//! their surface with radial noise; seen from one scanner (only the facing side, like a
//! single TLS station) or from all sides. Branches, crowns and shrubs add clutter.
//! The defects of real scans on request: suppressed trees under dominant crowns,
//! below-ground multipath returns (isolated and clustered), air noise, mixed-pixel ghosts
//! behind stem edges, and an airborne mode (no stems, ground thinned under crowns). Every
//! defect draws its random numbers only when asked for, after everything else, so a scene
//! without it keeps its random sequence.
pub mod landscape;

use rand::rngs::SmallRng;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, Normal};

#[derive(Clone, Debug)]
pub struct SceneSpec {
    pub seed: u64,
    /// Square plot edge (m); the plot spans [0, size]².
    pub size: f64,
    pub trees: usize,
    /// Terrain slope (degrees) along x.
    pub slope_deg: f64,
    /// Amplitude of the terrain bumps (m).
    pub bumps_m: f64,
    /// Spacing of surface samples on stems (m).
    pub stem_spacing: f64,
    /// Spacing of ground samples (m).
    pub ground_spacing: f64,
    /// Radial noise SD (m).
    pub noise_m: f64,
    /// One scanner at the plot centre (one-sided stems) instead of full coverage.
    pub single_scan: bool,
    /// Share of trees leaning 5–15°.
    pub leaning_share: f64,
    pub shrubs: usize,
    /// Share of trees with a shrub against the stem base (clutter in the DBH band).
    pub base_shrub_share: f64,
    /// Crown points per tree.
    pub crown_points: usize,
    /// Share of trees forked below breast height (0.5–0.9 m) into two stems leaning 8–15°
    /// apart from each other; each stem is a tree of the truth.
    pub forked_share: f64,
    /// Suppressed trees (5–10 m tall, 8–20 cm) under dominant crowns, as a share of `trees`.
    pub suppressed_share: f64,
    /// Isolated below-ground returns, as a share of all points: 0.2–2 m under the terrain.
    pub low_noise_share: f64,
    /// Clustered below-ground returns, as a share of all points: clusters of 50 within
    /// 0.3 m, 0.2–2 m under the terrain.
    pub low_cluster_share: f64,
    /// Air points, as a share of all points: uniform from 1 to 40 m above the terrain.
    pub air_noise_share: f64,
    /// Share of stem points that also leave a mixed-pixel ghost 0.05–2 m behind the stem
    /// along the beam from the scanner (plot centre, 1.5 m up).
    pub mixed_pixel_share: f64,
    /// Airborne: no stem or branch returns, ground kept with probability 0.3 under crowns.
    pub airborne: bool,
    /// Heights on a Näslund height–diameter curve (H = 1.3 + D² / (1.8 + 0.17 D)², D in cm)
    /// with this log-normal scatter (SD of ln H), as a stand's dominant and co-dominant trees
    /// follow one; `None`: heights drawn independently of the DBH, 14–30 m. Suppressed trees
    /// stay below the curve.
    pub hd_scatter: Option<f64>,
    /// Each crown ends in a leader: points every 2 cm along its last `leader_m` up to the
    /// apex (a conifer's terminal shoot). Without one (0), a crown of uniformly sampled points
    /// has none within some decimetres of its apex, and no sensor can see the true height.
    pub leader_m: f64,
}

impl Default for SceneSpec {
    fn default() -> Self {
        SceneSpec {
            seed: 1,
            size: 30.0,
            trees: 20,
            slope_deg: 10.0,
            bumps_m: 0.3,
            stem_spacing: 0.015,
            ground_spacing: 0.05,
            noise_m: 0.003,
            single_scan: false,
            leaning_share: 0.25,
            shrubs: 15,
            base_shrub_share: 0.0,
            crown_points: 30_000,
            forked_share: 0.0,
            suppressed_share: 0.0,
            low_noise_share: 0.0,
            low_cluster_share: 0.0,
            air_noise_share: 0.0,
            mixed_pixel_share: 0.0,
            airborne: false,
            hd_scatter: None,
            leader_m: 0.0,
        }
    }
}

#[derive(Clone, Debug)]
pub struct TrueTree {
    /// Position of the axis at breast height (m).
    pub x: f64,
    pub y: f64,
    pub z_ground: f64,
    pub dbh_cm: f64,
    pub height_m: f64,
    pub lean_deg: f64,
    /// Another tree's crown lies above this tree's top (no canopy model can see the top).
    pub overtopped: bool,
}

pub struct Scene {
    pub spec: SceneSpec,
    pub points: Vec<[f64; 3]>,
    pub trees: Vec<TrueTree>,
}

impl Scene {
    pub fn ground(&self, x: f64, y: f64) -> f64 {
        ground_z(&self.spec, x, y)
    }
}

fn ground_z(s: &SceneSpec, x: f64, y: f64) -> f64 {
    s.slope_deg.to_radians().tan() * x
        + s.bumps_m * ((x * 0.45).sin() * (y * 0.37).cos() + 0.5 * (x * 0.9 + y * 0.6).sin())
}

struct Stem {
    base: [f64; 3],
    dir: [f64; 3],
    r0: f64,
    taper: f64,
    height: f64,
}

impl Stem {
    fn radius(&self, s: f64) -> f64 {
        (self.r0 - self.taper * s).max(0.01)
    }

    /// `p` lies inside the visible part of this solid.
    fn contains(&self, p: &[f64; 3]) -> bool {
        let v = [
            p[0] - self.base[0],
            p[1] - self.base[1],
            p[2] - self.base[2],
        ];
        let s = v[0] * self.dir[0] + v[1] * self.dir[1] + v[2] * self.dir[2];
        if s < 0.0 || s > self.height * 0.6 / self.dir[2] {
            return false;
        }
        let radial = [
            v[0] - self.dir[0] * s,
            v[1] - self.dir[1] * s,
            v[2] - self.dir[2] * s,
        ];
        (radial[0] * radial[0] + radial[1] * radial[1] + radial[2] * radial[2]).sqrt()
            < self.radius(s)
    }
}

/// Drops the points from `from` on that lie inside another solid standing within 1.5 m of
/// `own`: the stems of a fork and their trunk are fused, and a scanner sees only the surface
/// of the union.
fn hide_fused(points: &mut Vec<[f64; 3]>, from: usize, own: &Stem, solids: &[&Stem]) {
    let near: Vec<&&Stem> = solids
        .iter()
        .filter(|o| {
            !std::ptr::eq(**o, own)
                && (o.base[0] - own.base[0]).hypot(o.base[1] - own.base[1]) < 1.5
        })
        .collect();
    if near.is_empty() {
        return;
    }
    let tail = points.split_off(from);
    points.extend(
        tail.into_iter()
            .filter(|p| !near.iter().any(|o| o.contains(p))),
    );
}

/// Generates the scene of `spec`: its trees placed and drawn, their stems, crowns, the
/// ground, shrubs and defects sampled, all from one random sequence seeded by `spec.seed`.
pub fn generate(spec: &SceneSpec) -> Scene {
    let mut rng = SmallRng::seed_from_u64(spec.seed);
    let noise = Normal::new(0.0, spec.noise_m.max(1e-9)).unwrap_or_else(|_| unreachable!());
    let mut points = Vec::new();
    let scanner = [spec.size / 2.0, spec.size / 2.0];
    let Planted {
        mut stems,
        mut trees,
        trunks,
    } = plant(spec, &mut rng, scanner);
    if spec.suppressed_share > 0.0 {
        add_suppressed(spec, &mut rng, &mut stems, &mut trees);
    }
    let tops: Vec<([f64; 3], f64, f64)> = stems.iter().map(crown_of).collect();
    mark_overtopped(&mut trees, &tops);
    let solids: Vec<&Stem> = stems.iter().chain(&trunks).collect();
    let mut stem_points = Vec::new();
    for st in &stems {
        let from = points.len();
        sample_stem(spec, st, &mut rng, &noise, scanner, &mut points);
        hide_fused(&mut points, from, st, &solids);
        stem_points.push(from..points.len());
        sample_crown(spec, st, &mut rng, &mut points);
    }
    for st in &trunks {
        let from = points.len();
        sample_stem(spec, st, &mut rng, &noise, scanner, &mut points);
        hide_fused(&mut points, from, st, &solids);
    }
    sample_ground(spec, &mut rng, &noise, &mut points);
    sample_shrubs(spec, &mut rng, &stems, &mut points);
    defects(spec, &mut rng, &tops, &stem_points, &mut points);
    Scene {
        spec: spec.clone(),
        points,
        trees,
    }
}

/// The trees placed so far: stems with crowns (and their truth), and the trunks below forks.
struct Planted {
    stems: Vec<Stem>,
    trees: Vec<TrueTree>,
    trunks: Vec<Stem>,
}

/// Places `spec.trees` trees at random (at most 10 000 draws), 2.5 m apart and 2 m from the
/// scanner, each straight or leaning, some forked.
fn plant(spec: &SceneSpec, rng: &mut SmallRng, scanner: [f64; 2]) -> Planted {
    let mut out = Planted {
        stems: Vec::new(),
        trees: Vec::new(),
        trunks: Vec::new(),
    };
    let margin = 2.0;
    let mut attempts = 0;
    while out.trees.len() < spec.trees && attempts < 10_000 {
        attempts += 1;
        let (x, y) = (
            rng.random_range(margin..spec.size - margin),
            rng.random_range(margin..spec.size - margin),
        );
        if out
            .stems
            .iter()
            .any(|t| (t.base[0] - x).hypot(t.base[1] - y) < 2.5)
            || (x - scanner[0]).hypot(y - scanner[1]) < 2.0
        {
            continue;
        }
        let dbh = rng.random_range(0.12..0.6);
        let mut height = rng.random_range(14.0..30.0);
        // Drawn only when asked for, so plots without the curve keep their random sequence.
        if let Some(sd) = spec.hd_scatter {
            let e: f64 = rand_distr::Normal::new(0.0, sd.max(1e-9)).map_or(0.0, |n| n.sample(rng));
            height = (naslund_height(dbh * 100.0) * e.exp()).clamp(8.0, 40.0);
        }
        let lean = if rng.random_range(0.0..1.0) < spec.leaning_share {
            rng.random_range(5.0f64..15.0)
        } else {
            0.0
        };
        let az = rng.random_range(0.0..std::f64::consts::TAU);
        let dir = [
            lean.to_radians().sin() * az.cos(),
            lean.to_radians().sin() * az.sin(),
            lean.to_radians().cos(),
        ];
        let zg = ground_z(spec, x, y);
        // Taper: radius falls linearly to ~1 cm at the top.
        let s13 = 1.3 / dir[2];
        let taper = dbh / 2.0 / (height / dir[2]) * 0.9;
        let r0 = dbh / 2.0 + taper * s13;
        // Drawn only when asked for, so plots without forks keep their random sequence.
        if spec.forked_share > 0.0 && rng.random_range(0.0..1.0) < spec.forked_share {
            add_fork(rng, [x, y, zg], (dbh, height, az), &mut out);
            continue;
        }
        let stem = Stem {
            base: [x, y, zg],
            dir,
            r0,
            taper,
            height,
        };
        out.trees.push(TrueTree {
            x: x + dir[0] * s13,
            y: y + dir[1] * s13,
            z_ground: zg,
            dbh_cm: dbh * 100.0,
            height_m: height,
            lean_deg: lean,
            overtopped: false,
        });
        out.stems.push(stem);
    }
    out
}

/// A forked tree at `base`: a short trunk, then two stems from the fork, each ~0.7 of the
/// trunk's radius, leaning apart in the plane of `az`.
fn add_fork(
    rng: &mut SmallRng,
    [x, y, zg]: [f64; 3],
    (dbh, height, az): (f64, f64, f64),
    out: &mut Planted,
) {
    let fork = rng.random_range(0.5..0.9);
    let rf = dbh / 2.0 * 1.15;
    out.trunks.push(Stem {
        base: [x, y, zg],
        dir: [0.0, 0.0, 1.0],
        r0: rf,
        taper: 0.0,
        height: fork / 0.6,
    });
    let half = rng.random_range(4.0f64..7.5).to_radians();
    for side in [1.0, -1.0] {
        let a = az
            + if side > 0.0 {
                0.0
            } else {
                std::f64::consts::PI
            };
        let d = [half.sin() * a.cos(), half.sin() * a.sin(), half.cos()];
        // The branch stems start inside the trunk, offset toward their side.
        let start = [x + a.cos() * rf * 0.3, y + a.sin() * rf * 0.3, zg + fork];
        let r = 0.7 * rf;
        let h = height - fork;
        let taper = r / (h / d[2]) * 0.9;
        let s = (1.3 - fork) / d[2];
        let st = Stem {
            base: start,
            dir: d,
            r0: r,
            taper,
            height: h,
        };
        out.trees.push(TrueTree {
            x: start[0] + d[0] * s,
            y: start[1] + d[1] * s,
            z_ground: zg,
            dbh_cm: 200.0 * st.radius(s),
            height_m: height,
            lean_deg: half.to_degrees(),
            overtopped: false,
        });
        out.stems.push(st);
    }
}

/// Marks each tree whose apex lies under another tree's crown cone (`tops`: apex, crown
/// radius, crown depth per tree).
fn mark_overtopped(trees: &mut [TrueTree], tops: &[([f64; 3], f64, f64)]) {
    for (k, t) in trees.iter_mut().enumerate() {
        let (apex, _, _) = tops[k];
        t.overtopped = tops.iter().enumerate().any(|(o, &(a, rad, depth))| {
            let d = (apex[0] - a[0]).hypot(apex[1] - a[1]);
            o != k && d < rad && a[2] - depth * d / rad > apex[2]
        });
    }
}

/// Shrubs: `spec.shrubs` anywhere, and one at the foot of a `base_shrub_share` of the stems,
/// each a cylinder of 3000 candidate points up to 1.6 m.
fn sample_shrubs(spec: &SceneSpec, rng: &mut SmallRng, stems: &[Stem], points: &mut Vec<[f64; 3]>) {
    let mut shrubs: Vec<(f64, f64, f64)> = (0..spec.shrubs)
        .map(|_| {
            (
                rng.random_range(1.0..spec.size - 1.0),
                rng.random_range(1.0..spec.size - 1.0),
                rng.random_range(0.3..0.9),
            )
        })
        .collect();
    for st in stems {
        if rng.random_range(0.0..1.0) < spec.base_shrub_share {
            let az: f64 = rng.random_range(0.0..std::f64::consts::TAU);
            let r: f64 = rng.random_range(0.3..0.6);
            let off = st.r0 + r * 0.8;
            shrubs.push((st.base[0] + off * az.cos(), st.base[1] + off * az.sin(), r));
        }
    }
    for (cx, cy, r) in shrubs {
        let zg = ground_z(spec, cx, cy);
        for _ in 0..3000 {
            let (dx, dy, dz): (f64, f64, f64) = (
                rng.random_range(-r..r),
                rng.random_range(-r..r),
                rng.random_range(0.0..1.6),
            );
            if dx.hypot(dy) <= r {
                points.push([cx + dx, cy + dy, zg + dz]);
            }
        }
    }
}

/// Suppressed trees: each beside a dominant (≥ 20 m) at 1.6 m to 80 % of its crown radius,
/// no nearer than 1.6 m to any stem, so its top stands under the dominant's crown.
fn add_suppressed(
    spec: &SceneSpec,
    rng: &mut SmallRng,
    stems: &mut Vec<Stem>,
    trees: &mut Vec<TrueTree>,
) {
    let dominants: Vec<usize> = (0..stems.len())
        .filter(|&k| stems[k].height >= 20.0)
        .collect();
    let want = (spec.trees as f64 * spec.suppressed_share).round() as usize;
    let (mut added, mut attempts) = (0, 0);
    while added < want && !dominants.is_empty() && attempts < 10_000 {
        attempts += 1;
        let d = &stems[dominants[rng.random_range(0..dominants.len())]];
        let (_, rad, _) = crown_of(d);
        let (dist, az) = (
            rng.random_range(1.6..(0.8 * rad).max(1.7)),
            rng.random_range(0.0..std::f64::consts::TAU),
        );
        let (x, y) = (d.base[0] + dist * az.cos(), d.base[1] + dist * az.sin());
        if x < 1.0
            || y < 1.0
            || x > spec.size - 1.0
            || y > spec.size - 1.0
            || stems
                .iter()
                .any(|t| (t.base[0] - x).hypot(t.base[1] - y) < 1.6)
        {
            continue;
        }
        let (dbh, mut height) = (rng.random_range(0.08..0.2), rng.random_range(5.0..10.0));
        // On the curve, a fifth below it (suppressed), still under the dominant's crown.
        if let Some(sd) = spec.hd_scatter {
            let e: f64 = Normal::new(0.0, sd.max(1e-9)).map_or(0.0, |n| n.sample(rng));
            height = (0.8 * naslund_height(dbh * 100.0) * e.exp()).clamp(4.0, 10.0);
        }
        let zg = ground_z(spec, x, y);
        let taper = dbh / 2.0 / height * 0.9;
        stems.push(Stem {
            base: [x, y, zg],
            dir: [0.0, 0.0, 1.0],
            r0: dbh / 2.0 + taper * 1.3,
            taper,
            height,
        });
        trees.push(TrueTree {
            x,
            y,
            z_ground: zg,
            dbh_cm: dbh * 100.0,
            height_m: height,
            lean_deg: 0.0,
            overtopped: false,
        });
        added += 1;
    }
}

/// Below-ground, air and mixed-pixel noise, and the airborne thinning of the ground.
fn defects(
    spec: &SceneSpec,
    rng: &mut SmallRng,
    crowns: &[([f64; 3], f64, f64)],
    stems: &[std::ops::Range<usize>],
    points: &mut Vec<[f64; 3]>,
) {
    let size = spec.size;
    if spec.mixed_pixel_share > 0.0 {
        let scanner = [
            size / 2.0,
            size / 2.0,
            ground_z(spec, size / 2.0, size / 2.0) + 1.5,
        ];
        let mut ghosts = Vec::new();
        for r in stems {
            for p in &points[r.clone()] {
                if rng.random_range(0.0..1.0) < spec.mixed_pixel_share {
                    let d = [p[0] - scanner[0], p[1] - scanner[1], p[2] - scanner[2]];
                    let k = 1.0
                        + rng.random_range(0.05..2.0)
                            / (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(0.1);
                    ghosts.push([
                        scanner[0] + d[0] * k,
                        scanner[1] + d[1] * k,
                        scanner[2] + d[2] * k,
                    ]);
                }
            }
        }
        points.extend(ghosts);
    }
    let n = points.len() as f64;
    for _ in 0..(n * spec.low_noise_share) as usize {
        let (x, y) = (rng.random_range(0.0..size), rng.random_range(0.0..size));
        points.push([x, y, ground_z(spec, x, y) - rng.random_range(0.2..2.0)]);
    }
    if spec.low_cluster_share > 0.0 {
        for _ in 0..(n * spec.low_cluster_share) as usize / 50 {
            let (cx, cy, depth) = (
                rng.random_range(0.0..size),
                rng.random_range(0.0..size),
                rng.random_range(0.2..2.0),
            );
            for _ in 0..50 {
                let (x, y) = (
                    cx + rng.random_range(-0.3..0.3),
                    cy + rng.random_range(-0.3..0.3),
                );
                points.push([
                    x,
                    y,
                    ground_z(spec, x, y) - depth + rng.random_range(-0.1..0.1),
                ]);
            }
        }
    }
    if spec.air_noise_share > 0.0 {
        for _ in 0..(n * spec.air_noise_share) as usize {
            let (x, y) = (rng.random_range(0.0..size), rng.random_range(0.0..size));
            points.push([x, y, ground_z(spec, x, y) + rng.random_range(1.0..40.0)]);
        }
    }
    if spec.airborne {
        let under = |p: &[f64; 3]| {
            crowns
                .iter()
                .any(|(apex, rad, _)| (p[0] - apex[0]).hypot(p[1] - apex[1]) < *rad)
        };
        let ground = |p: &[f64; 3]| (p[2] - ground_z(spec, p[0], p[1])).abs() < 0.05;
        points.retain(|p| !(ground(p) && under(p)) || rng.random_range(0.0..1.0) < 0.3);
    }
}

fn sample_stem(
    spec: &SceneSpec,
    st: &Stem,
    rng: &mut SmallRng,
    noise: &Normal<f64>,
    scanner: [f64; 2],
    out: &mut Vec<[f64; 3]>,
) {
    if spec.airborne {
        return;
    }
    // Visible stem up to 60 % of the height; the crown hides the rest.
    let len = st.height * 0.6 / st.dir[2];
    let d = st.dir;
    // Orthonormal frame around the axis.
    let e1 = normalize([d[2], 0.0, -d[0]]);
    let e2 = cross(d, e1);
    let mut s = -0.2;
    while s < len {
        let r = st.radius(s.max(0.0));
        let n_around = ((std::f64::consts::TAU * r) / spec.stem_spacing).ceil() as usize;
        for k in 0..n_around {
            let t =
                k as f64 / n_around as f64 * std::f64::consts::TAU + rng.random_range(0.0..0.01);
            let nrm = [
                e1[0] * t.cos() + e2[0] * t.sin(),
                e1[1] * t.cos() + e2[1] * t.sin(),
                e1[2] * t.cos() + e2[2] * t.sin(),
            ];
            let c = [
                st.base[0] + d[0] * s,
                st.base[1] + d[1] * s,
                st.base[2] + d[2] * s,
            ];
            if spec.single_scan {
                let to = [scanner[0] - c[0], scanner[1] - c[1]];
                if nrm[0] * to[0] + nrm[1] * to[1] <= 0.0 {
                    continue;
                }
            }
            let rr = r + noise.sample(rng);
            out.push([c[0] + nrm[0] * rr, c[1] + nrm[1] * rr, c[2] + nrm[2] * rr]);
        }
        s += spec.stem_spacing;
    }
    // A few branches above 4 m.
    for b in 0..6 {
        let s0 = 4.0 + b as f64 * (len - 4.0).max(1.0) / 6.0;
        let az = rng.random_range(0.0..std::f64::consts::TAU);
        let c = [
            st.base[0] + d[0] * s0,
            st.base[1] + d[1] * s0,
            st.base[2] + d[2] * s0,
        ];
        for i in 0..300 {
            let u = i as f64 / 300.0 * 2.0;
            out.push([
                c[0] + az.cos() * u + rng.random_range(-0.03..0.03),
                c[1] + az.sin() * u + rng.random_range(-0.03..0.03),
                c[2] + 0.4 * u + rng.random_range(-0.03..0.03),
            ]);
        }
    }
}

/// Apex, radius and depth of the cone-shaped crown.
fn crown_of(st: &Stem) -> ([f64; 3], f64, f64) {
    let top_s = st.height / st.dir[2];
    let top = [
        st.base[0] + st.dir[0] * top_s,
        st.base[1] + st.dir[1] * top_s,
        st.base[2] + st.height,
    ];
    (top, st.height * 0.12 + 0.5, st.height * 0.4)
}

fn sample_crown(spec: &SceneSpec, st: &Stem, rng: &mut SmallRng, out: &mut Vec<[f64; 3]>) {
    let (top, rad, depth) = crown_of(st);
    let mut n = 0;
    while n < spec.crown_points {
        let (dx, dy, dz) = (
            rng.random_range(-rad..rad),
            rng.random_range(-rad..rad),
            rng.random_range(-depth..0.0),
        );
        // Cone-shaped crown whose apex is the tree top.
        let allowed = rad * (-dz / depth);
        if dx.hypot(dy) <= allowed {
            out.push([top[0] + dx, top[1] + dy, top[2] + dz]);
            n += 1;
        }
    }
    let steps = (spec.leader_m / 0.02).round() as usize;
    for k in 0..steps {
        out.push([top[0], top[1], top[2] - k as f64 * 0.02]);
    }
}

fn sample_ground(
    spec: &SceneSpec,
    rng: &mut SmallRng,
    noise: &Normal<f64>,
    out: &mut Vec<[f64; 3]>,
) {
    let n = (spec.size / spec.ground_spacing) as usize;
    for i in 0..n {
        for j in 0..n {
            let x = (i as f64 + rng.random_range(0.0..1.0)) * spec.ground_spacing;
            let y = (j as f64 + rng.random_range(0.0..1.0)) * spec.ground_spacing;
            out.push([x, y, ground_z(spec, x, y) + noise.sample(rng)]);
        }
    }
}

fn normalize(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Points of a sphere surface (Fibonacci lattice, ~`spacing` apart): a registration target.
pub fn sphere(centre: [f64; 3], radius: f64, spacing: f64) -> Vec<[f64; 3]> {
    let n = ((4.0 * std::f64::consts::PI * radius * radius) / (spacing * spacing)).ceil() as usize;
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let r = (1.0 - z * z).sqrt();
            let t = golden * i as f64;
            [
                centre[0] + radius * r * t.cos(),
                centre[1] + radius * r * t.sin(),
                centre[2] + radius * z,
            ]
        })
        .collect()
}

/// What one scanner station at `station` would record of a scene. Occlusion: per 0.25° cell
/// of directions only points within 5 cm of the cell's nearest survive (the scene's points are
/// sparser than a beam, so the test is coarser than the sampling). Sampling: per `step_deg`
/// cell only the nearest survivor is kept, so density falls with range². Then Gaussian range
/// noise of `noise_m`. Returns the kept points in scene coordinates.
pub fn station_view(
    scene: &[[f64; 3]],
    station: [f64; 3],
    step_deg: f64,
    noise_m: f64,
    seed: u64,
) -> Vec<[f64; 3]> {
    let polar = |p: &[f64; 3]| {
        let d = [p[0] - station[0], p[1] - station[1], p[2] - station[2]];
        let range = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let el = (d[2] / range.max(1e-9)).asin();
        (range, d[1].atan2(d[0]), el, d)
    };
    // Azimuth cells widen with 1/cos(elevation), as on a real scanner's sphere of directions.
    let cell = |az: f64, el: f64, step: f64| {
        (
            (az * el.cos().max(0.05) / step).floor() as i64,
            (el / step).floor() as i64,
        )
    };
    let coarse = 0.25f64.to_radians().max(step_deg.to_radians());
    let fine = step_deg.to_radians();
    let mut front: std::collections::HashMap<(i64, i64), f64> = std::collections::HashMap::new();
    for p in scene {
        let (range, az, el, _) = polar(p);
        if range >= 0.5 {
            let e = front.entry(cell(az, el, coarse)).or_insert(f64::INFINITY);
            *e = e.min(range);
        }
    }
    let mut nearest: std::collections::HashMap<(i64, i64), (f64, usize)> =
        std::collections::HashMap::new();
    for (i, p) in scene.iter().enumerate() {
        let (range, az, el, _) = polar(p);
        if range < 0.5
            || front
                .get(&cell(az, el, coarse))
                .is_some_and(|f| range > f + 0.05)
        {
            continue;
        }
        let e = nearest
            .entry(cell(az, el, fine))
            .or_insert((f64::INFINITY, usize::MAX));
        if range < e.0 || (range == e.0 && i < e.1) {
            *e = (range, i);
        }
    }
    let mut kept: Vec<usize> = nearest.into_values().map(|v| v.1).collect();
    kept.sort_unstable();
    let mut rng = SmallRng::seed_from_u64(seed);
    let noise = Normal::new(0.0, noise_m.max(1e-12)).ok();
    kept.into_iter()
        .map(|i| {
            let (range, _, _, d) = polar(&scene[i]);
            let k = (range + noise.map_or(0.0, |n| n.sample(&mut rng))) / range;
            [
                station[0] + d[0] * k,
                station[1] + d[1] * k,
                station[2] + d[2] * k,
            ]
        })
        .collect()
}

/// What a UAV lidar flown over a scene would record, nadir: pulses on a jittered grid at
/// `density` per m², each with a footprint of 0.1 m radius. The first return is the highest
/// scene point in the footprint; half the pulses also return from the highest point at least
/// 2 m below it (a gap in the crown: a lower crown, a stem or the ground). Gaussian noise of
/// `noise_m` on every coordinate. A scene sampled more sparsely than the footprint leaves
/// pulses without a return, as gaps do.
pub fn uav_view(scene: &[[f64; 3]], density: f64, noise_m: f64, seed: u64) -> Vec<[f64; 3]> {
    const FOOT: f64 = 0.1;
    let key = |x: f64, y: f64| ((x / FOOT).floor() as i64, (y / FOOT).floor() as i64);
    let mut cells: std::collections::HashMap<(i64, i64), Vec<usize>> =
        std::collections::HashMap::new();
    for (i, p) in scene.iter().enumerate() {
        cells.entry(key(p[0], p[1])).or_default().push(i);
    }
    let (lo, hi) = scene
        .iter()
        .fold(([f64::MAX; 2], [f64::MIN; 2]), |(lo, hi), p| {
            (
                [lo[0].min(p[0]), lo[1].min(p[1])],
                [hi[0].max(p[0]), hi[1].max(p[1])],
            )
        });
    let step = 1.0 / density.max(1e-6).sqrt();
    let mut rng = SmallRng::seed_from_u64(seed);
    let noise = Normal::new(0.0, noise_m.max(1e-12)).unwrap_or_else(|_| unreachable!());
    let mut out = Vec::new();
    let (nx, ny) = (
        ((hi[0] - lo[0]) / step) as usize,
        ((hi[1] - lo[1]) / step) as usize,
    );
    for i in 0..=nx {
        for j in 0..=ny {
            let x = lo[0] + (i as f64 + rng.random_range(0.0..1.0)) * step;
            let y = lo[1] + (j as f64 + rng.random_range(0.0..1.0)) * step;
            let (ci, cj) = key(x, y);
            let mut hit: Vec<[f64; 3]> = (ci - 1..=ci + 1)
                .flat_map(|a| (cj - 1..=cj + 1).map(move |b| (a, b)))
                .filter_map(|c| cells.get(&c))
                .flatten()
                .map(|&k| scene[k])
                .filter(|p| (p[0] - x).hypot(p[1] - y) <= FOOT)
                .collect();
            hit.sort_by(|a, b| b[2].total_cmp(&a[2]));
            let Some(first) = hit.first().copied() else {
                continue;
            };
            let mut returns = vec![first];
            if rng.random_range(0.0..1.0) < 0.5
                && let Some(last) = hit.iter().find(|p| p[2] < first[2] - 2.0)
            {
                returns.push(*last);
            }
            for r in returns {
                out.push([
                    r[0] + noise.sample(&mut rng),
                    r[1] + noise.sample(&mut rng),
                    r[2] + noise.sample(&mut rng),
                ]);
            }
        }
    }
    out
}

/// Points of a flat disc at `spacing` (concentric rings).
fn disc(c: [f64; 3], normal: [f64; 3], r: f64, spacing: f64, out: &mut Vec<[f64; 3]>) {
    let Some(n) = nalgebra::Vector3::from(normal).try_normalize(1e-9) else {
        return;
    };
    let (u, v) = crate::geometry::basis(&n);
    out.push(c);
    let mut rr = spacing;
    while rr <= r {
        let k = ((std::f64::consts::TAU * rr / spacing).ceil() as usize).max(6);
        for j in 0..k {
            let t = j as f64 / k as f64 * std::f64::consts::TAU;
            let p = nalgebra::Vector3::from(c) + rr * (u * t.cos() + v * t.sin());
            out.push([p.x, p.y, p.z]);
        }
        rr += spacing;
    }
}

/// A ring of points of radius `r` across `axis` at `c`, `spacing` apart (at least six).
fn ring(c: [f64; 3], axis: [f64; 3], r: f64, spacing: f64, out: &mut Vec<[f64; 3]>) {
    let a = nalgebra::Vector3::from(axis).normalize();
    let (u, v) = crate::geometry::basis(&a);
    let n = ((std::f64::consts::TAU * r / spacing).ceil() as usize).max(6);
    for k in 0..n {
        let t = k as f64 / n as f64 * std::f64::consts::TAU;
        let p = nalgebra::Vector3::from(c) + r * (u * t.cos() + v * t.sin());
        out.push([p.x, p.y, p.z]);
    }
}

/// A vertical stem tapering linearly from radius `r0` at the ground to `rt` at `height` (m).
#[derive(Clone, Copy, Debug)]
pub struct Frustum {
    /// Height (m).
    pub height: f64,
    /// Radius at the ground (m).
    pub r0: f64,
    /// Radius at the top (m).
    pub rt: f64,
}

impl Frustum {
    fn radius_at(&self, z: f64) -> f64 {
        self.r0 + (self.rt - self.r0) * z / self.height
    }

    /// The true stem diameter `z` above the ground (cm), for stem-curve checks.
    pub fn diameter_cm_at(&self, z: f64) -> f64 {
        200.0 * self.radius_at(z)
    }

    /// Its bark surface, rings every `spacing`.
    fn surface(&self, spacing: f64) -> Vec<[f64; 3]> {
        let mut out = Vec::new();
        let r = |z: f64| self.radius_at(z);
        rod([0.0; 3], [0.0, 0.0, 1.0], self.height, r, spacing, &mut out);
        out
    }

    fn volume_m3(&self) -> f64 {
        let (h, a, b) = (self.height, self.r0, self.rt);
        std::f64::consts::PI * h * (a * a + a * b + b * b) / 3.0
    }
}

/// Rings every `spacing` along `dir` from `start` over `len`, of radius `radius(s)` at
/// distance `s`: the surface of a stem or a branch.
fn rod(
    start: [f64; 3],
    dir: [f64; 3],
    len: f64,
    radius: impl Fn(f64) -> f64,
    spacing: f64,
    out: &mut Vec<[f64; 3]>,
) {
    let mut s = 0.0;
    while s < len {
        let c = [
            start[0] + dir[0] * s,
            start[1] + dir[1] * s,
            start[2] + dir[2] * s,
        ];
        ring(c, dir, radius(s), spacing, out);
        s += spacing;
    }
}

/// A synthetic conifer with exact wood volume: a stem tapering linearly to a 1 cm leader at
/// the top, whorls of 4–6 thin, near-horizontal branches every 0.4–0.7 m over the upper 60 %
/// (shorter and thinner toward the top), and `needles` points per metre of branch scattered
/// in a 6 cm sleeve around each branch (needle clumps: volume, no wood). Seen from three
/// stations 6 m away at 120° with an angular step of `step_deg` and `noise_m` range noise.
/// Ground at z = 0.
pub fn conifer(seed: u64, spacing: f64, step_deg: f64, noise_m: f64, needles: usize) -> SynthTree {
    let model = conifer_surface(seed, spacing, needles);
    let stations: Vec<[f64; 3]> = (0..3)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / 3.0 + 0.3;
            [6.0 * a.cos(), 6.0 * a.sin(), 1.5]
        })
        .collect();
    let points = scans(&model.points, &stations, step_deg, noise_m, seed * 11);
    SynthTree { points, ..model }
}

/// The surface of `conifer` (wood and needles, unscanned) with its truth.
fn conifer_surface(seed: u64, spacing: f64, needles: usize) -> SynthTree {
    use std::f64::consts::{PI, TAU};
    let mut rng = SmallRng::seed_from_u64(seed);
    let (height, r0, rt) = (
        rng.random_range(12.0..20.0),
        rng.random_range(0.10..0.18),
        0.005,
    );
    let stem = Frustum { height, r0, rt };
    let radius_at = |z: f64| stem.radius_at(z);
    let mut surface = stem.surface(spacing);
    let stem_volume_m3 = stem.volume_m3();
    let mut branch_volume_m3 = 0.0;
    let mut sleeves = Vec::new();
    let mut zb = 0.4 * height;
    while zb < height - 0.5 {
        let rel = (height - zb) / (0.6 * height);
        let count = rng.random_range(4..=6);
        let turn: f64 = rng.random_range(0.0..TAU);
        for k in 0..count {
            let az = turn + TAU * k as f64 / count as f64;
            let droop: f64 = rng.random_range(-15.0f64..10.0).to_radians();
            let dir = [az.cos() * droop.cos(), az.sin() * droop.cos(), droop.sin()];
            let rb = (radius_at(zb) * rng.random_range(0.15..0.25) * rel.sqrt()).max(0.006);
            let len = 0.3 + 2.2 * rel * rng.random_range(0.8..1.2);
            let rs = radius_at(zb);
            let start = [dir[0] * rs, dir[1] * rs, zb];
            rod(start, dir, len, |_| rb, spacing, &mut surface);
            branch_volume_m3 += PI * rb * rb * len;
            sleeves.push((start, dir, len));
        }
        zb += rng.random_range(0.4..0.7);
    }
    // Needles after the wood, so a tree without them keeps its random sequence.
    for &(start, dir, len) in &sleeves {
        let n = (needles as f64 * len) as usize;
        for _ in 0..n {
            let s = rng.random_range(0.1..1.0) * len;
            let off = [
                rng.random_range(-0.06..0.06),
                rng.random_range(-0.06..0.06),
                rng.random_range(-0.06..0.06),
            ];
            surface.push([
                start[0] + dir[0] * s + off[0],
                start[1] + dir[1] * s + off[1],
                start[2] + dir[2] * s + off[2],
            ]);
        }
    }
    SynthTree {
        points: surface,
        stem_volume_m3,
        branch_volume_m3,
        dbh_cm: 200.0 * radius_at(1.3),
        stem,
    }
}

/// A synthetic tree with exact wood volume: a linearly tapered stem (a cone frustum) and
/// straight cylindrical branches starting at its surface.
pub struct SynthTree {
    /// The scanned points (the surface, for the unscanned models).
    pub points: Vec<[f64; 3]>,
    /// Exact stem volume (m³).
    pub stem_volume_m3: f64,
    /// Exact branch volume (m³).
    pub branch_volume_m3: f64,
    /// Exact DBH (cm).
    pub dbh_cm: f64,
    /// The stem's exact shape.
    pub stem: Frustum,
}

/// Samples a tree at `spacing` on every surface, seen from two opposite stations 6 m away
/// with an angular step of `step_deg` (occlusion, range thinning, `noise_m` range noise).
/// `leaves` flat leaves (discs of 2–4 cm radius, random orientation) hang around the outer
/// half of the branches and hide wood as real foliage does; they hold no wood volume.
/// Ground is at z = 0.
pub fn tree(seed: u64, spacing: f64, step_deg: f64, noise_m: f64, leaves: usize) -> SynthTree {
    let model = tree_surface(seed, spacing, leaves, 0);
    let stations = [[6.0, 0.5, 1.5], [-6.0, -0.5, 1.5]];
    let points = scans(&model.points, &stations, step_deg, noise_m, seed * 7);
    SynthTree { points, ..model }
}

/// The surface of `tree` (wood and leaves, unscanned) with its truth; `clumps` leaf clumps
/// on thin twigs (see `leaf_clumps`) beside the `leaves` scattered ones.
fn tree_surface(seed: u64, spacing: f64, leaves: usize, clumps: usize) -> SynthTree {
    let mut rng = SmallRng::seed_from_u64(seed);
    let (height, r0, rt) = (
        rng.random_range(10.0..16.0),
        rng.random_range(0.10..0.20),
        0.03,
    );
    let stem = Frustum { height, r0, rt };
    let radius_at = |z: f64| stem.radius_at(z);
    let mut surface = stem.surface(spacing);
    let stem_volume_m3 = stem.volume_m3();
    let mut branch_volume_m3 = 0.0;
    let mut twigs = Vec::new();
    let branches = rng.random_range(6..10);
    for b in 0..branches {
        let zb = height * (0.35 + 0.5 * b as f64 / branches as f64);
        let az: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let rise: f64 = rng.random_range(30.0f64..60.0).to_radians();
        let dir = [az.cos() * rise.cos(), az.sin() * rise.cos(), rise.sin()];
        let rb = (radius_at(zb) * rng.random_range(0.3..0.5)).max(0.012);
        let len = rng.random_range(1.0..2.5);
        let rs = radius_at(zb);
        let start = [dir[0] * rs, dir[1] * rs, zb + dir[2] * rs];
        rod(start, dir, len, |_| rb, spacing, &mut surface);
        branch_volume_m3 += std::f64::consts::PI * rb * rb * len;
        twigs.push((start, dir, len));
    }
    // Drawn after the wood, so a tree without leaves keeps its random sequence.
    for _ in 0..leaves {
        let (start, dir, len) = twigs[rng.random_range(0..twigs.len())];
        let s = rng.random_range(0.5..1.1) * len;
        let off = [
            rng.random_range(-0.25..0.25),
            rng.random_range(-0.25..0.25),
            rng.random_range(-0.15..0.25),
        ];
        let c = [
            start[0] + dir[0] * s + off[0],
            start[1] + dir[1] * s + off[1],
            start[2] + dir[2] * s + off[2],
        ];
        leaf(&mut rng, c, spacing, &mut surface);
    }
    // Drawn last, so a tree without clumps keeps its random sequence.
    for _ in 0..clumps {
        branch_volume_m3 += leaf_clump(&mut rng, &twigs, spacing, &mut surface);
    }
    SynthTree {
        points: surface,
        stem_volume_m3,
        branch_volume_m3,
        dbh_cm: 200.0 * radius_at(1.3),
        stem,
    }
}

/// A flat leaf at `c`: a disc of 2–4 cm radius, tilted at random.
fn leaf(rng: &mut SmallRng, c: [f64; 3], spacing: f64, surface: &mut Vec<[f64; 3]>) {
    let normal = [
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
        rng.random_range(-1.0..1.0),
    ];
    disc(c, normal, rng.random_range(0.02..0.04), spacing, surface);
}

/// One clump of a dense crown, as real leafy shoots are: a 3–5 mm twig 0.2–0.6 m long off
/// the outer part of a branch, and at its end 25–60 leaves (discs of 2–4 cm radius) packed
/// within 0.15–0.3 m, hiding the twig and each other. Its wood volume (the twig's, m³).
fn leaf_clump(
    rng: &mut SmallRng,
    twigs: &[([f64; 3], [f64; 3], f64)],
    spacing: f64,
    surface: &mut Vec<[f64; 3]>,
) -> f64 {
    let (start, dir, len) = twigs[rng.random_range(0..twigs.len())];
    let s = rng.random_range(0.4..1.0) * len;
    let base = [
        start[0] + dir[0] * s,
        start[1] + dir[1] * s,
        start[2] + dir[2] * s,
    ];
    let out = nalgebra::Vector3::new(
        dir[0] + rng.random_range(-1.0..1.0),
        dir[1] + rng.random_range(-1.0..1.0),
        dir[2] + rng.random_range(0.0..1.0),
    )
    .normalize();
    let (tl, tr) = (rng.random_range(0.2..0.6), rng.random_range(0.003..0.005));
    rod(base, out.into(), tl, |_| tr, spacing, surface);
    let end = nalgebra::Vector3::from(base) + out * tl;
    let reach = rng.random_range(0.15..0.3);
    for _ in 0..rng.random_range(25..60) {
        let off = nalgebra::Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ) * reach;
        let c = end + off;
        leaf(rng, c.into(), spacing, surface);
    }
    std::f64::consts::PI * tr * tr * tl
}

/// A plot of broadleaf (`tree`) and conifer (`conifer`) trees with exact wood volumes,
/// scanned together: every station sees the whole scene, so trees hide each other, the
/// understory hides stem bases and the slope hides what is behind it.
#[derive(Clone, Debug)]
pub struct WoodPlotSpec {
    /// Random seed of the layout, the trees and the scans.
    pub seed: u64,
    /// Trees, on a 5 m grid jittered by up to 1 m, row by row.
    pub trees: usize,
    /// Share of the trees that are conifers (the rest broadleaf).
    pub conifer_share: f64,
    /// Terrain slope along x (degrees).
    pub slope_deg: f64,
    /// Shrubs (0.3–0.8 m wide, 0.4–1.5 m tall clouds of twigs and leaves).
    pub shrubs: usize,
    /// Scanner stations: one at the centre, the rest on a circle around it.
    pub stations: usize,
    /// Angular step of the scans (degrees).
    pub step_deg: f64,
    /// Range noise SD (m): 0.002 for TLS, 0.01–0.02 for handheld scanners.
    pub noise_m: f64,
    /// Leaves per broadleaf tree.
    pub leaves: usize,
    /// Leaf clumps per broadleaf tree (a crown in full leaf: 150 clumps hold ≈ 6 000
    /// leaves packed around thin twigs; 0 keeps only the scattered `leaves`).
    pub leaf_clumps: usize,
    /// Needle points per metre of conifer branch.
    pub needles: usize,
}

impl Default for WoodPlotSpec {
    fn default() -> Self {
        WoodPlotSpec {
            seed: 1,
            trees: 16,
            conifer_share: 0.5,
            slope_deg: 10.0,
            shrubs: 30,
            stations: 5,
            step_deg: 0.05,
            noise_m: 0.002,
            leaves: 500,
            leaf_clumps: 0,
            needles: 300,
        }
    }
}

/// One tree of a `WoodPlot`: where it stands and its exact wood.
#[derive(Clone, Debug)]
pub struct WoodTruth {
    /// Stem position (m).
    pub x: f64,
    /// Stem position (m).
    pub y: f64,
    /// A conifer (else broadleaf).
    pub conifer: bool,
    /// Exact DBH (cm).
    pub dbh_cm: f64,
    /// Exact stem volume (m³).
    pub stem_volume_m3: f64,
    /// Exact branch volume (m³).
    pub branch_volume_m3: f64,
    /// The stem's exact shape (heights above the ground at the stem).
    pub stem: Frustum,
}

/// A scanned `WoodPlotSpec` plot and its trees' truth.
pub struct WoodPlot {
    /// The points of all stations.
    pub points: Vec<[f64; 3]>,
    /// The trees.
    pub trees: Vec<WoodTruth>,
}

/// Generates and scans a `WoodPlotSpec` plot.
pub fn wood_plot(spec: &WoodPlotSpec) -> WoodPlot {
    let (scene, trees, stations) = wood_scene(spec);
    let points = scans(
        &scene,
        &stations,
        spec.step_deg,
        spec.noise_m,
        spec.seed * 97,
    );
    WoodPlot { points, trees }
}

/// A `WoodPlotSpec` plot walked with a handheld laser scanner instead of its stations:
/// `positions` views on a loop through the plot at 1.3 m above the ground (range noise
/// `spec.noise_m`, angular step `spec.step_deg`), each moved off the true path by a drift
/// that grows along the walk as a SLAM trajectory's does — up to `drift_m` in plan (a third
/// of it in height) and `drift_deg` in heading at the loop's end — so a stem seen from two
/// ends of the walk is seen twice, a little apart.
pub fn wood_walk(spec: &WoodPlotSpec, positions: usize, drift_m: f64, drift_deg: f64) -> WoodPlot {
    let (scene, trees, stations) = wood_scene(spec);
    let Some(&[cx, cy, _]) = stations.first() else {
        return WoodPlot {
            points: Vec::new(),
            trees,
        };
    };
    let tilt = spec.slope_deg.to_radians().tan();
    let mut rng = SmallRng::seed_from_u64(spec.seed * 131);
    let away: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let n = positions.max(1);
    let mut points = Vec::new();
    for k in 0..n {
        let a = std::f64::consts::TAU * k as f64 / n as f64;
        let (x, y) = (cx + 0.6 * cx * a.cos(), cy + 0.6 * cy * a.sin());
        let at = [x, y, x * tilt + 1.3];
        let f = k as f64 / (n - 1).max(1) as f64;
        let (sin, cos) = (drift_deg * f).to_radians().sin_cos();
        let shift = [
            drift_m * f * away.cos(),
            drift_m * f * away.sin(),
            drift_m * f / 3.0,
        ];
        let view = station_view(
            &scene,
            at,
            spec.step_deg,
            spec.noise_m,
            spec.seed * 97 + k as u64,
        );
        points.extend(view.iter().map(|p| {
            let (dx, dy) = (p[0] - at[0], p[1] - at[1]);
            [
                at[0] + cos * dx - sin * dy + shift[0],
                at[1] + sin * dx + cos * dy + shift[1],
                p[2] + shift[2],
            ]
        }));
    }
    WoodPlot { points, trees }
}

/// A `WoodPlotSpec` plot's surfaces, its trees and its stations (1.5 m above the ground).
fn wood_scene(spec: &WoodPlotSpec) -> (Vec<[f64; 3]>, Vec<WoodTruth>, Vec<[f64; 3]>) {
    let mut rng = SmallRng::seed_from_u64(spec.seed);
    let cols = (spec.trees as f64).sqrt().ceil().max(1.0) as usize;
    let rows = spec.trees.div_ceil(cols);
    let (w, h) = (5.0 * cols as f64 + 4.0, 5.0 * rows as f64 + 4.0);
    let tilt = spec.slope_deg.to_radians().tan();
    let ground = |x: f64| x * tilt;
    let mut scene = Vec::new();
    let mut trees = Vec::new();
    for k in 0..spec.trees {
        let conifer = (k as f64 + 0.5) / spec.trees as f64 <= spec.conifer_share;
        let seed = spec.seed * 1000 + k as u64;
        let model = if conifer {
            conifer_surface(seed, 0.01, spec.needles)
        } else {
            tree_surface(seed, 0.01, spec.leaves, spec.leaf_clumps)
        };
        let (x, y) = (
            4.5 + 5.0 * (k % cols) as f64 + rng.random_range(-1.0..1.0),
            4.5 + 5.0 * (k / cols) as f64 + rng.random_range(-1.0..1.0),
        );
        let z = ground(x);
        scene.extend(model.points.iter().map(|p| [p[0] + x, p[1] + y, p[2] + z]));
        trees.push(WoodTruth {
            x,
            y,
            conifer,
            dbh_cm: model.dbh_cm,
            stem_volume_m3: model.stem_volume_m3,
            branch_volume_m3: model.branch_volume_m3,
            stem: model.stem,
        });
    }
    for i in 0..(w / 0.03) as usize {
        for j in 0..(h / 0.03) as usize {
            let (x, y) = (i as f64 * 0.03, j as f64 * 0.03);
            scene.push([x, y, ground(x)]);
        }
    }
    shrubs(&mut rng, spec.shrubs, [w, h], ground, &mut scene);
    let stations: Vec<[f64; 3]> = (0..spec.stations)
        .map(|k| {
            let (cx, cy) = if k == 0 {
                (w / 2.0, h / 2.0)
            } else {
                let a = std::f64::consts::TAU * k as f64 / (spec.stations - 1) as f64 + 0.4;
                (w / 2.0 + 0.3 * w * a.cos(), h / 2.0 + 0.3 * h * a.sin())
            };
            [cx, cy, ground(cx) + 1.5]
        })
        .collect();
    (scene, trees, stations)
}

/// A multi-station campaign as a crew brings it back: a `WoodPlotSpec` plot with sphere
/// targets, each station's scan in its own scanner frame (origin at the scanner, a random
/// heading, a small tilt), not registered.
#[derive(Clone, Debug)]
pub struct CampaignSpec {
    /// The plot, its stations, angular step and range noise.
    pub plot: WoodPlotSpec,
    /// Sphere targets, 1.0–1.8 m above the ground, anywhere in the plot 2 m or more from the
    /// stations (0 for none).
    pub spheres: usize,
    /// Their radius (m).
    pub sphere_radius_m: f64,
    /// Largest scanner tilt (degrees; levelled scanners stay below 0.2).
    pub tilt_deg: f64,
    /// Stations kept, by index into the plot's (all when empty): a subset leaves little overlap.
    pub keep: Vec<usize>,
    /// Points beyond this range are dropped (m; 0 for none): a short-range or quick scan.
    pub max_range_m: f64,
}

impl Default for CampaignSpec {
    fn default() -> Self {
        CampaignSpec {
            plot: WoodPlotSpec::default(),
            spheres: 6,
            sphere_radius_m: 0.0725,
            tilt_deg: 0.2,
            keep: Vec::new(),
            max_range_m: 0.0,
        }
    }
}

/// A scanned campaign and its truth.
pub struct Campaign {
    /// Each station's points in its own scanner frame.
    pub scans: Vec<Vec<[f64; 3]>>,
    /// Truth per scan: scanner frame → plot frame.
    pub to_plot: Vec<crate::pipeline::register::rigid::Similarity>,
    /// Sphere centres in the plot frame.
    pub spheres: Vec<[f64; 3]>,
    /// The plot's trees.
    pub trees: Vec<WoodTruth>,
}

/// Generates a `CampaignSpec` campaign.
pub fn campaign(spec: &CampaignSpec) -> Campaign {
    use crate::pipeline::register::rigid::Similarity;
    use nalgebra::{Rotation3, Vector3};
    let (mut scene, trees, stations) = wood_scene(&spec.plot);
    let mut rng = SmallRng::seed_from_u64(spec.plot.seed * 31 + 7);
    let (w, h) = stations
        .iter()
        .fold((0.0f64, 0.0f64), |a, s| (a.0.max(s[0]), a.1.max(s[1])));
    let tilt = spec.plot.slope_deg.to_radians().tan();
    let mut spheres = Vec::new();
    while spheres.len() < spec.spheres {
        let (x, y) = (
            rng.random_range(1.0..w * 1.3),
            rng.random_range(1.0..h * 1.3),
        );
        // Clear of the stems, and 2 m or more from every station.
        let clear = trees.iter().all(|t| (t.x - x).hypot(t.y - y) > 0.8)
            && stations
                .iter()
                .all(|st| (st[0] - x).hypot(st[1] - y) >= 2.0);
        if clear {
            let c = [x, y, x * tilt + rng.random_range(1.0..1.8)];
            scene.extend(sphere(c, spec.sphere_radius_m, 0.003));
            spheres.push(c);
        }
    }
    let keep: Vec<usize> = if spec.keep.is_empty() {
        (0..stations.len()).collect()
    } else {
        spec.keep.clone()
    };
    let mut scans = Vec::new();
    let mut to_plot = Vec::new();
    for &k in &keep {
        let st = stations[k];
        let view = station_view(
            &scene,
            st,
            spec.plot.step_deg,
            spec.plot.noise_m,
            spec.plot.seed * 97 + k as u64,
        );
        let t = spec.tilt_deg.to_radians();
        let rot = Rotation3::from_euler_angles(
            rng.random_range(-t..=t),
            rng.random_range(-t..=t),
            rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
        );
        let pose = Similarity {
            rotation: *rot.matrix(),
            translation: Vector3::from(st),
            scale: 1.0,
        };
        let inv = crate::pipeline::register::icp::inverse(&pose);
        let reach = |p: &&[f64; 3]| {
            spec.max_range_m <= 0.0
                || (Vector3::from(**p) - pose.translation).norm() <= spec.max_range_m
        };
        scans.push(
            view.iter()
                .filter(reach)
                .map(|p| inv.apply(&Vector3::from(*p)).into())
                .collect(),
        );
        to_plot.push(pose);
    }
    Campaign {
        scans,
        to_plot,
        spheres,
        trees,
    }
}

/// The scene as seen from each station in turn (`station_view`, the k-th with seed
/// `seed + k`), all points together.
fn scans(
    scene: &[[f64; 3]],
    stations: &[[f64; 3]],
    step_deg: f64,
    noise_m: f64,
    seed: u64,
) -> Vec<[f64; 3]> {
    let mut points = Vec::new();
    for (k, &station) in stations.iter().enumerate() {
        points.extend(station_view(
            scene,
            station,
            step_deg,
            noise_m,
            seed + k as u64,
        ));
    }
    points
}

/// `n` shrubs over `[0, size[0]] × [0, size[1]]` on the terrain `ground(x)`: clouds of 3 000
/// points (twigs and leaves), 0.3–0.8 m in radius and 0.4–1.5 m tall.
pub fn shrubs(
    rng: &mut SmallRng,
    n: usize,
    size: [f64; 2],
    ground: impl Fn(f64) -> f64,
    out: &mut Vec<[f64; 3]>,
) {
    for _ in 0..n {
        let (cx, cy) = (
            rng.random_range(0.0..size[0]),
            rng.random_range(0.0..size[1]),
        );
        let (r, top) = (rng.random_range(0.3..0.8), rng.random_range(0.4..1.5));
        for _ in 0..3000 {
            let (a, d, z): (f64, f64, f64) = (
                rng.random_range(0.0..std::f64::consts::TAU),
                r * rng.random_range(0.0f64..1.0).sqrt(),
                rng.random_range(0.05..top),
            );
            let (x, y) = (cx + d * a.cos(), cy + d * a.sin());
            out.push([x, y, ground(x) + z]);
        }
    }
}

/// A permanent plot scanned in two campaigns `years` apart: the trees grown (DBH 0.2–1 cm
/// yr⁻¹, height 0.1–0.3 m yr⁻¹), some dead (gone), some felled (a 0.6 m stump left), new
/// trees grown in past the 10 cm threshold; the later campaign delivered in another frame
/// (a turn of a few degrees, a small tilt, a shift), its monuments measured there, one of
/// them moved. Stems are sampled all round (every campaign's stations merged), on a sloping
/// terrain, with conical crowns of points.
#[derive(Clone, Debug)]
pub struct RegrowthSpec {
    /// Random seed.
    pub seed: u64,
    /// The circular plot's radius (m); the earlier frame has its centre at the origin.
    pub radius_m: f64,
    /// Trees of the earlier campaign.
    pub trees: usize,
    /// Years between the campaigns.
    pub years: f64,
    /// Of those, trees that died (absent from the later campaign).
    pub died: usize,
    /// Trees felled (a stump in the later campaign).
    pub felled: usize,
    /// New trees in the later campaign.
    pub ingrowth: usize,
    /// Monuments measured in both campaigns.
    pub monuments: usize,
    /// How far the first monument moved between the campaigns (m).
    pub moved_m: f64,
    /// SD of a monument's measured position per axis (m).
    pub monument_sd_m: f64,
    /// Range noise SD of the points (m).
    pub noise_m: f64,
    /// Spacing of the stem and ground samples (m).
    pub spacing_m: f64,
}

impl Default for RegrowthSpec {
    fn default() -> Self {
        RegrowthSpec {
            seed: 7,
            radius_m: 10.0,
            trees: 14,
            years: 5.0,
            died: 1,
            felled: 1,
            ingrowth: 2,
            monuments: 5,
            moved_m: 0.02,
            monument_sd_m: 0.0003,
            noise_m: 0.002,
            spacing_m: 0.02,
        }
    }
}

/// One tree of a `Regrowth` and its truth in both campaigns (earlier frame).
#[derive(Clone, Debug)]
pub struct GrownTree {
    /// Stem position (m).
    pub x: f64,
    /// See `x`.
    pub y: f64,
    /// `survivor`, `died`, `felled` or `ingrowth`.
    pub fate: &'static str,
    /// DBH in the earlier campaign (cm).
    pub dbh_from_cm: Option<f64>,
    /// DBH in the later campaign (cm).
    pub dbh_to_cm: Option<f64>,
    /// Height in the earlier campaign (m).
    pub height_from_m: Option<f64>,
    /// Height in the later campaign (m).
    pub height_to_m: Option<f64>,
}

/// A `RegrowthSpec` plot's two campaigns and their truth.
pub struct Regrowth {
    /// The earlier campaign's points (its frame).
    pub from: Vec<[f64; 3]>,
    /// The later campaign's points (its own frame).
    pub to: Vec<[f64; 3]>,
    /// The true transform, later frame → earlier.
    pub to_from: crate::pipeline::register::rigid::Similarity,
    /// The trees.
    pub trees: Vec<GrownTree>,
    /// Monuments as measured in the earlier campaign: `(id, position)`.
    pub monuments_from: Vec<(String, [f64; 3])>,
    /// Monuments as measured in the later campaign (its frame).
    pub monuments_to: Vec<(String, [f64; 3])>,
    /// The monument that moved.
    pub moved: String,
}

/// Radius taper of the regrowth stems (m of radius per m of height).
const REGROWTH_TAPER: f64 = 0.005;

/// The height–diameter curve of `SceneSpec::hd_scatter` (m at `dbh_cm`).
pub fn naslund_height(dbh_cm: f64) -> f64 {
    let s = 1.8 + 0.17 * dbh_cm;
    1.3 + dbh_cm * dbh_cm / (s * s)
}

/// Generates a `RegrowthSpec` plot's two campaigns.
pub fn regrowth(spec: &RegrowthSpec) -> Regrowth {
    use crate::pipeline::register::rigid::Similarity;
    use nalgebra::{Rotation3, Vector3};
    let mut rng = SmallRng::seed_from_u64(spec.seed);
    let ground = |x: f64, y: f64| 0.08 * x + 0.3 * (0.3 * x).sin() * (0.25 * y).cos();
    let r_in = spec.radius_m - 1.5;
    let mut at: Vec<(f64, f64)> = Vec::new();
    let mut place = |rng: &mut SmallRng, gap: f64| {
        for _ in 0..10_000 {
            let (x, y) = (rng.random_range(-r_in..r_in), rng.random_range(-r_in..r_in));
            if x.hypot(y) < r_in && at.iter().all(|&(a, b)| (a - x).hypot(b - y) > gap) {
                at.push((x, y));
                return (x, y);
            }
        }
        (0.0, 0.0)
    };
    let mut trees = Vec::new();
    for k in 0..spec.trees {
        let (x, y) = place(&mut rng, 3.5);
        let d: f64 = rng.random_range(18.0..40.0);
        let h = 12.0 + 0.35 * d + rng.random_range(-2.0..2.0);
        let fate = if k < spec.died {
            "died"
        } else if k < spec.died + spec.felled {
            "felled"
        } else {
            "survivor"
        };
        let grown = (fate == "survivor").then(|| {
            (
                d + rng.random_range(0.2..1.0) * spec.years,
                h + rng.random_range(0.1..0.3) * spec.years,
            )
        });
        trees.push(GrownTree {
            x,
            y,
            fate,
            dbh_from_cm: Some(d),
            dbh_to_cm: grown.map(|g| g.0),
            height_from_m: Some(h),
            height_to_m: grown.map(|g| g.1),
        });
    }
    for _ in 0..spec.ingrowth {
        let (x, y) = place(&mut rng, 2.5);
        trees.push(GrownTree {
            x,
            y,
            fate: "ingrowth",
            dbh_from_cm: None,
            dbh_to_cm: Some(rng.random_range(10.5..13.0)),
            height_from_m: None,
            height_to_m: Some(rng.random_range(8.0..10.0)),
        });
    }
    let mut from = Vec::new();
    let mut to = Vec::new();
    // The later campaign samples the terrain elsewhere than the earlier one: a rescan never
    // hits the same spots, so ICP cannot pair identical samples.
    regrowth_ground(spec, &ground, [0.0, 0.0], &mut from);
    regrowth_ground(spec, &ground, [0.37, 0.61], &mut to);
    for t in &trees {
        let z = ground(t.x, t.y);
        if let (Some(d), Some(h)) = (t.dbh_from_cm, t.height_from_m) {
            regrowth_tree([t.x, t.y, z], d, h, spec, &mut rng, &mut from);
        }
        match (t.dbh_to_cm, t.height_to_m, t.fate) {
            (Some(d), Some(h), _) => regrowth_tree([t.x, t.y, z], d, h, spec, &mut rng, &mut to),
            (_, _, "felled") => {
                let r0 = t.dbh_from_cm.unwrap_or(30.0) / 200.0 + REGROWTH_TAPER * 1.3;
                rod(
                    [t.x, t.y, z - 0.1],
                    [0.0, 0.0, 1.0],
                    0.7,
                    |_| r0,
                    spec.spacing_m,
                    &mut to,
                );
                disc(
                    [t.x, t.y, z + 0.6],
                    [0.0, 0.0, 1.0],
                    r0,
                    spec.spacing_m,
                    &mut to,
                );
            }
            _ => {}
        }
    }
    jitter(&mut from, spec.noise_m, &mut rng);
    jitter(&mut to, spec.noise_m, &mut rng);
    let rot = Rotation3::from_euler_angles(0.0015, -0.001, 3.0f64.to_radians());
    let to_from = Similarity {
        rotation: *rot.matrix(),
        translation: Vector3::new(14.2, -6.3, 1.1),
        scale: 1.0,
    };
    let from_to = crate::pipeline::register::icp::inverse(&to_from);
    let into_later = |p: &[f64; 3]| -> [f64; 3] { from_to.apply(&Vector3::from(*p)).into() };
    let to: Vec<[f64; 3]> = to.iter().map(into_later).collect();
    let sd = Normal::new(0.0, spec.monument_sd_m.max(1e-12)).ok();
    let measure =
        |p: [f64; 3], rng: &mut SmallRng| p.map(|c| c + sd.map_or(0.0, |n| n.sample(rng)));
    let (mut monuments_from, mut monuments_to) = (Vec::new(), Vec::new());
    for k in 0..spec.monuments {
        let a = std::f64::consts::TAU * k as f64 / spec.monuments as f64 + 0.4;
        let r = spec.radius_m * if k % 2 == 0 { 0.9 } else { 0.55 };
        let (x, y) = (r * a.cos(), r * a.sin());
        let p = [x, y, ground(x, y) + 0.05];
        let id = format!("M{}", k + 1);
        monuments_from.push((id.clone(), measure(p, &mut rng)));
        let later = if k == 0 {
            [p[0] + spec.moved_m, p[1], p[2]]
        } else {
            p
        };
        monuments_to.push((id, measure(into_later(&later), &mut rng)));
    }
    Regrowth {
        from,
        to,
        to_from,
        trees,
        monuments_from,
        monuments_to,
        moved: "M1".into(),
    }
}

/// The terrain of a regrowth plot, sampled on a grid over the plot and 2 m beyond, the grid
/// shifted by `phase` of its step.
fn regrowth_ground(
    spec: &RegrowthSpec,
    ground: &dyn Fn(f64, f64) -> f64,
    phase: [f64; 2],
    out: &mut Vec<[f64; 3]>,
) {
    let r = spec.radius_m + 2.0;
    let step = spec.spacing_m * 2.5;
    let n = (2.0 * r / step) as i64;
    for i in 0..=n {
        for j in 0..=n {
            let (x, y) = (
                -r + (i as f64 + phase[0]) * step,
                -r + (j as f64 + phase[1]) * step,
            );
            if x.hypot(y) <= r {
                out.push([x, y, ground(x, y)]);
            }
        }
    }
}

/// A regrowth tree at `base`: a stem of DBH `d` (cm) tapering up to 60 % of its height `h`
/// (m), and a narrow conical crown of points above 55 % of it (a conifer's, 8 % of the
/// height in radius) with its apex at `h`.
fn regrowth_tree(
    base: [f64; 3],
    d: f64,
    h: f64,
    spec: &RegrowthSpec,
    rng: &mut SmallRng,
    out: &mut Vec<[f64; 3]>,
) {
    let r0 = d / 200.0 + REGROWTH_TAPER * 1.3;
    let start = [base[0], base[1], base[2] - 0.1];
    let radius = |s: f64| (r0 - REGROWTH_TAPER * (s - 0.1)).max(0.01);
    rod(
        start,
        [0.0, 0.0, 1.0],
        0.6 * h + 0.1,
        radius,
        spec.spacing_m,
        out,
    );
    let (z0, depth, width) = (0.55 * h, 0.45 * h, 0.08 * h);
    out.push([base[0], base[1], base[2] + h]);
    for _ in 0..4000 {
        let s: f64 = rng.random_range(0.0..1.0);
        let rr = width * (1.0 - s) * rng.random_range(0.0f64..1.0).sqrt();
        let a = rng.random_range(0.0..std::f64::consts::TAU);
        out.push([
            base[0] + rr * a.cos(),
            base[1] + rr * a.sin(),
            base[2] + z0 + s * depth,
        ]);
    }
}

/// Adds Gaussian noise of `sd` (m) to every coordinate.
fn jitter(points: &mut [[f64; 3]], sd: f64, rng: &mut SmallRng) {
    if let Ok(n) = Normal::new(0.0, sd.max(1e-12)) {
        for p in points {
            for c in p.iter_mut() {
                *c += n.sample(rng);
            }
        }
    }
}

/// Two epochs of a rough terrain patch for surface-change tests (M3C2), with exact truth.
#[derive(Clone, Debug)]
pub struct SurfaceSpec {
    /// Random seed (the same seed gives the same epochs).
    pub seed: u64,
    /// Square patch edge (m); the patch spans [0, size]².
    pub size: f64,
    /// Mean spacing of the samples (m): size²/spacing² points per epoch.
    pub spacing: f64,
    /// Noise SD per axis of each point (m), independent in each epoch.
    pub noise_m: f64,
    /// The second epoch's displacement along the surface normal (m; positive up).
    pub shift_m: f64,
}

impl Default for SurfaceSpec {
    fn default() -> Self {
        SurfaceSpec {
            seed: 1,
            size: 8.0,
            spacing: 0.05,
            noise_m: 0.002,
            shift_m: 0.0,
        }
    }
}

/// The terrain of [`surface_pair`]: an 8.5° slope along x, 0.4 m undulations of 7–9 m
/// wavelength and 1 cm micro-relief of 1.2–1.5 m: its height and its upward unit normal.
pub fn rough_terrain(x: f64, y: f64) -> (f64, [f64; 3]) {
    let z = 0.15 * x
        + 0.4 * (0.9 * x).sin() * (0.7 * y).cos()
        + 0.01 * (5.3 * x + 1.0).sin() * (4.1 * y + 2.0).sin();
    let zx = 0.15
        + 0.36 * (0.9 * x).cos() * (0.7 * y).cos()
        + 0.053 * (5.3 * x + 1.0).cos() * (4.1 * y + 2.0).sin();
    let zy = -0.28 * (0.9 * x).sin() * (0.7 * y).sin()
        + 0.041 * (5.3 * x + 1.0).sin() * (4.1 * y + 2.0).cos();
    let norm = (zx * zx + zy * zy + 1.0).sqrt();
    (z, [-zx / norm, -zy / norm, 1.0 / norm])
}

/// Two independent noisy samplings of [`rough_terrain`] (uniform in plan), the second moved by
/// `shift_m` along the surface normal: the M3C2 distance is `shift_m` everywhere.
pub fn surface_pair(spec: &SurfaceSpec) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    let mut rng = SmallRng::seed_from_u64(spec.seed);
    let n = ((spec.size / spec.spacing).powi(2)).round() as usize;
    let noise = Normal::new(0.0, spec.noise_m.max(1e-12)).unwrap_or_else(|_| unreachable!());
    let mut epoch = |shift: f64| -> Vec<[f64; 3]> {
        (0..n)
            .map(|_| {
                let (x, y) = (
                    rng.random_range(0.0..spec.size),
                    rng.random_range(0.0..spec.size),
                );
                let (z, nrm) = rough_terrain(x, y);
                let p = [x, y, z];
                std::array::from_fn(|a| p[a] + shift * nrm[a] + noise.sample(&mut rng))
            })
            .collect()
    };
    let first = epoch(0.0);
    (first, epoch(spec.shift_m))
}
