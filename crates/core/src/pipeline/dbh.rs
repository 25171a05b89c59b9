//! Per-stem fitting: axis from circle centres in the slice, DBH at breast height above the
//! local DTM (circle fitted in the plane normal to the axis, so leaning stems are measured
//! across, not obliquely), and a stem curve tracked section by section up the visible stem.
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::flag::Flag;
use super::stage::StageMetrics;
use super::stage::{Merge, Scope, Spec, Stage};
use super::stems::Candidate;
use super::stems::StemParams;
use crate::cloud::Cloud;
use crate::geometry::Index;
use crate::geometry::circle::{self, RobustOpts};
use crate::geometry::raster::Raster;
use crate::params::check::Check;

/// Diameter fitting at breast height and along the stem.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct DbhParams {
    /// Breast height above local ground (m).
    pub height_m: f64,
    /// Half-thickness of the DBH band (m): 0.2 → 1.1–1.5 m.
    pub band_half_m: f64,
    /// RANSAC iterations per circle.
    pub ransac_iterations: usize,
    /// RANSAC inlier distance (m).
    pub inlier_m: f64,
    /// Arc coverage below this is flagged (degrees).
    pub min_arc_deg: f64,
    /// Fit RMSE above this fraction of the radius is flagged.
    pub max_rmse_frac: f64,
    /// Fewest points for a circle fit.
    pub min_points: usize,
    /// A breast-height section with more band points inside half its radius than this
    /// fraction of its circle's inliers is not a stem (stems are hollow; bushes, foliage
    /// clumps and regeneration that happen to fit a circle are not).
    pub max_inside_frac: f64,
    /// Stem-curve step (m).
    pub curve_step_m: f64,
    /// Stem-curve section half-thickness (m).
    pub curve_half_m: f64,
    /// Consecutive failed sections that end the stem curve.
    pub curve_max_gaps: usize,
    /// Height of the slice sections whose circles give the stem axis (m).
    pub section_m: f64,
    /// Consistent slice sections a stem needs.
    pub min_sections: usize,
    /// Sections of a candidate leaning more than this are cut across its lean (degrees).
    pub lean_project_deg: f64,
    /// Stems leaning more than this are flagged `leaning` (degrees).
    pub leaning_flag_deg: f64,
    /// The ground at a stem is the DTM on a ring this far outside its bark (m).
    pub ground_ring_m: f64,
    /// A stem-curve section further than this fraction (or 1 cm) from its neighbours' median
    /// is dropped (a branch whorl or a one-sided fit).
    pub taper_outlier_frac: f64,
    /// Neighbours of a section within this height take part in that median (m).
    pub taper_window_m: f64,
    /// The RANSAC inlier distance is at least this many point spacings.
    pub inlier_spacing_factor: f64,
    /// Points of the breast-height band kept for the report's cross-section (count): enough
    /// to draw the section, few enough for the page of a plot of thousands of trees.
    pub band_kept: usize,
}

impl Default for DbhParams {
    fn default() -> Self {
        DbhParams {
            height_m: 1.3,
            band_half_m: 0.2,
            ransac_iterations: 300,
            inlier_m: 0.01,
            min_arc_deg: 180.0,
            max_rmse_frac: 0.1,
            min_points: 15,
            max_inside_frac: 0.1,
            curve_step_m: 0.5,
            curve_half_m: 0.1,
            curve_max_gaps: 4,
            section_m: 0.25,
            min_sections: 3,
            lean_project_deg: 3.0,
            leaning_flag_deg: 15.0,
            ground_ring_m: 0.25,
            taper_outlier_frac: 0.08,
            taper_window_m: 1.0,
            inlier_spacing_factor: 0.3,
            band_kept: 400,
        }
    }
}

impl DbhParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("dbh.height_m", self.height_m, 0.5, 3.0);
        c.range("dbh.band_half_m", self.band_half_m, 0.02, 1.0);
        c.count("dbh.ransac_iterations", self.ransac_iterations, 10, 100_000);
        c.range("dbh.inlier_m", self.inlier_m, 0.0005, 0.2);
        c.range("dbh.min_arc_deg", self.min_arc_deg, 0.0, 360.0);
        c.range("dbh.max_rmse_frac", self.max_rmse_frac, 0.0, 1.0);
        c.count("dbh.min_points", self.min_points, 3, 1_000_000);
        c.range("dbh.max_inside_frac", self.max_inside_frac, 0.0, 1.0);
        c.range("dbh.curve_step_m", self.curve_step_m, 0.05, 5.0);
        c.range("dbh.curve_half_m", self.curve_half_m, 0.01, 1.0);
        c.count("dbh.curve_max_gaps", self.curve_max_gaps, 0, 100);
        c.range("dbh.section_m", self.section_m, 0.05, 2.0);
        c.count("dbh.min_sections", self.min_sections, 2, 100);
        c.range("dbh.lean_project_deg", self.lean_project_deg, 0.0, 80.0);
        c.range("dbh.leaning_flag_deg", self.leaning_flag_deg, 0.0, 90.0);
        c.range("dbh.ground_ring_m", self.ground_ring_m, 0.0, 5.0);
        c.range("dbh.taper_outlier_frac", self.taper_outlier_frac, 0.0, 1.0);
        c.range("dbh.taper_window_m", self.taper_window_m, 0.1, 10.0);
        c.range(
            "dbh.inlier_spacing_factor",
            self.inlier_spacing_factor,
            0.0,
            10.0,
        );
        c.count("dbh.band_kept", self.band_kept, 0, 100_000);
    }
}

/// One cross-section of a stem. Heights above local ground (m), positions local (m).
#[derive(Clone, Debug, Serialize)]
pub struct Section {
    pub height_m: f64,
    pub x: f64,
    pub y: f64,
    pub diameter_cm: f64,
    pub rmse_cm: f64,
    pub arc_deg: f64,
    pub points: usize,
    /// Band points well inside the circle (half the radius, less where the fit is noisy). A
    /// stem section is hollow; a bush or a clump of foliage that happens to fit a circle is not.
    #[serde(skip)]
    pub inside: usize,
    /// The band's points around the circle's centre, in the plane normal to the axis (m; at
    /// most `DbhParams::band_kept`): the breast-height section keeps them for the report,
    /// others none.
    #[serde(skip)]
    pub band: Vec<[f32; 2]>,
}

#[derive(Clone, Debug)]
pub struct Stem {
    pub x: f64,
    pub y: f64,
    pub z_ground: f64,
    pub dbh: Section,
    pub lean_deg: f64,
    /// Direction it leans to, degrees counter-clockwise from +x (0 for a vertical stem).
    pub lean_azimuth_deg: f64,
    pub curve: Vec<Section>,
    /// The stem curve's monotone taper fit: diameter (cm) and flags per section of `curve`
    /// (filled by the DBH stage; empty where a stem map needs no taper).
    pub taper: Vec<(f64, Vec<SectionFlag>)>,
    pub flags: Vec<Flag>,
}

pub struct Context<'a> {
    pub cloud: &'a Cloud,
    /// Height above ground per point (m).
    pub hag: &'a [f32],
    pub index: &'a Index,
    pub dtm: &'a Raster,
    pub dbh: &'a DbhParams,
    pub stems: &'a StemParams,
    /// RANSAC inlier distance: max(param, 0.3 × slice point spacing).
    pub inlier_m: f64,
}

impl<'a> Context<'a> {
    /// The plot's context after the ground and stem stages; `spacing_m` is the stem slice's
    /// point spacing, which widens the inlier distance on sparse scans.
    pub(crate) fn new(
        cloud: &'a Cloud,
        ground: &'a crate::pipeline::ground::Ground,
        index: &'a Index,
        (dbh, stems): (&'a DbhParams, &'a StemParams),
        spacing_m: f32,
    ) -> Context<'a> {
        Context {
            cloud,
            hag: &ground.hag,
            index,
            dtm: &ground.dtm,
            dbh,
            stems,
            inlier_m: dbh
                .inlier_m
                .max(dbh.inlier_spacing_factor * spacing_m as f64),
        }
    }
}

/// Straight axis: x = x0 + ax·(z − z0), y = y0 + ay·(z − z0), z local.
#[derive(Clone, Copy, Debug)]
struct Axis {
    x0: f64,
    y0: f64,
    z0: f64,
    ax: f64,
    ay: f64,
}

impl Axis {
    fn at(&self, z: f64) -> (f64, f64) {
        (
            self.x0 + self.ax * (z - self.z0),
            self.y0 + self.ay * (z - self.z0),
        )
    }

    fn lean_deg(&self) -> f64 {
        self.ax.hypot(self.ay).atan().to_degrees()
    }

    fn azimuth_deg(&self) -> f64 {
        self.ay.atan2(self.ax).to_degrees()
    }

    /// Least-squares line through centres (x, y, z); vertical through one centre.
    fn through(c: &[(f64, f64, f64)]) -> Option<Axis> {
        let n = c.len() as f64;
        if c.is_empty() {
            return None;
        }
        let zm = c.iter().map(|p| p.2).sum::<f64>() / n;
        let xm = c.iter().map(|p| p.0).sum::<f64>() / n;
        let ym = c.iter().map(|p| p.1).sum::<f64>() / n;
        let szz: f64 = c.iter().map(|p| (p.2 - zm).powi(2)).sum();
        let (ax, ay) = if c.len() >= 2 && szz > 0.04 {
            (
                c.iter().map(|p| (p.2 - zm) * (p.0 - xm)).sum::<f64>() / szz,
                c.iter().map(|p| (p.2 - zm) * (p.1 - ym)).sum::<f64>() / szz,
            )
        } else {
            (0.0, 0.0)
        };
        Some(Axis {
            x0: xm,
            y0: ym,
            z0: zm,
            ax,
            ay,
        })
    }
}

struct SlicePrior {
    axis: Axis,
    radius: f64,
    centres: Vec<(f64, f64, f64)>,
}

/// Metrics of the DBH stage.
#[derive(Clone, Debug, Default, Serialize)]
pub struct DbhMetrics {
    pub candidates: usize,
    /// Candidates without a measurable breast-height section (not stems).
    pub not_stems: usize,
    /// Candidates whose fit panicked (dropped; the rest went on).
    pub crashed: usize,
    pub stems: usize,
    /// RANSAC inlier distance used: max(`inlier_m`, `inlier_spacing_factor` × spacing).
    pub inlier_used_m: f64,
}

impl StageMetrics for DbhMetrics {
    fn points_out(&self) -> usize {
        self.stems
    }
}

/// Fits every candidate in parallel, each under `catch_unwind` (one bad tree never fails a
/// plot), and drops duplicates; stems come ordered west to east, then south to north.
pub(crate) fn fit_all(cands: &[Candidate], ctx: &Context) -> (Vec<Stem>, DbhMetrics) {
    let fitted: Vec<std::result::Result<Option<Stem>, ()>> = cands
        .par_iter()
        .map(|c| {
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| fit(c, ctx))).map_err(|_| ())
        })
        .collect();
    let crashed = fitted.iter().filter(|f| f.is_err()).count();
    let not_stems = fitted.iter().filter(|f| matches!(f, Ok(None))).count();
    let stems = dedupe(
        fitted
            .into_iter()
            .filter_map(|f| f.ok().flatten())
            .collect(),
    );
    let m = DbhMetrics {
        candidates: cands.len(),
        not_stems,
        crashed,
        stems: stems.len(),
        inlier_used_m: ctx.inlier_m,
    };
    (stems, m)
}

/// Drops stems whose breast-height centre lies inside a better-measured stem.
fn dedupe(mut stems: Vec<Stem>) -> Vec<Stem> {
    stems.sort_by(|a, b| {
        b.dbh
            .points
            .cmp(&a.dbh.points)
            .then(a.x.total_cmp(&b.x))
            .then(a.y.total_cmp(&b.y))
    });
    let mut kept: Vec<Stem> = Vec::new();
    for s in stems {
        let clash = kept.iter().any(|k| {
            let r = k.dbh.diameter_cm.max(s.dbh.diameter_cm) / 200.0;
            (k.x - s.x).hypot(k.y - s.y) < r.max(0.05)
        });
        if !clash {
            kept.push(s);
        }
    }
    // Ids follow position (west to east, then south to north), so they survive reordering.
    kept.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    kept
}

/// Fits one candidate; `None` when it is not a measurable stem.
pub fn fit(cand: &Candidate, ctx: &Context) -> Option<Stem> {
    let prior = slice_prior(cand, ctx)?;
    let mut axis = prior.axis;
    if axis.lean_deg() > ctx.stems.max_lean_deg {
        return None;
    }
    let p = ctx.dbh;
    let r = prior.radius;
    let z_ground = ground_under(&axis, ctx.dtm, r + p.ground_ring_m);
    let mut flags = Vec::new();
    // No circle at breast height: not a measurable stem (counted by the caller, not reported).
    let dbh = section_at(
        ctx,
        &axis,
        (z_ground, p.height_m),
        p.band_half_m,
        r,
        (0.6 * r, 1.5 * r + 0.02),
        true,
    )?;
    if dbh.inside as f64 > p.max_inside_frac * dbh.points as f64 {
        return None;
    }
    if dbh.arc_deg < p.min_arc_deg {
        flags.push(Flag::LowArc);
    }
    if !(dbh.rmse_cm <= p.max_rmse_frac * dbh.diameter_cm / 2.0) {
        flags.push(Flag::HighRmse);
    }
    if dbh.points < p.min_points {
        flags.push(Flag::FewPoints);
    }
    let mut centres = prior.centres.clone();
    centres.push((dbh.x, dbh.y, z_ground + p.height_m));
    axis = Axis::through(&centres).unwrap_or(axis);
    let curve = stem_curve(ctx, axis, z_ground, &dbh, centres);
    if axis.lean_deg() > p.leaning_flag_deg {
        flags.push(Flag::Leaning);
    }
    Some(Stem {
        x: dbh.x,
        y: dbh.y,
        z_ground,
        lean_deg: axis.lean_deg(),
        lean_azimuth_deg: axis.azimuth_deg(),
        dbh,
        curve,
        taper: Vec::new(),
        flags,
    })
}

/// Direction a candidate runs along (its principal axis) when it leans more than 3°.
/// Horizontal bands of a leaning stem are then projected along it, which turns each band into
/// the stem's cross-section circle; projected straight down, a 0.25 m band of a 20° stem is
/// smeared over 9 cm.
fn lean_direction(cand: &Candidate, ctx: &Context) -> Option<nalgebra::Vector3<f64>> {
    let shape = crate::geometry::Shape::of(cand.idx.iter().map(|&i| &ctx.cloud.xyz[i as usize]))?;
    let d = if shape.vectors[2].z < 0.0 {
        -shape.vectors[2]
    } else {
        shape.vectors[2]
    };
    let tilt = d.z.clamp(-1.0, 1.0).acos().to_degrees();
    (tilt > ctx.dbh.lean_project_deg && tilt <= ctx.stems.max_lean_deg).then_some(d)
}

/// Circles through the candidate's own points in 0.25 m sections of the slice, in the plane
/// normal to its lean when it leans.
fn slice_prior(cand: &Candidate, ctx: &Context) -> Option<SlicePrior> {
    let fits = slice_fits(cand, ctx);
    if fits.len() < ctx.dbh.min_sections {
        return None;
    }
    agreed(&fits, ctx.dbh.min_sections)
}

/// A candidate's lean as (direction, and the two axes of the plane normal to it).
type Frame = (
    nalgebra::Vector3<f64>,
    nalgebra::Vector3<f64>,
    nalgebra::Vector3<f64>,
);

/// Circles fitted to the slice's sections (`section_m` high, across the candidate's lean
/// when it leans), each with its band's mean height; sections with too few points, too few
/// inliers or too short an arc give none.
fn slice_fits(cand: &Candidate, ctx: &Context) -> Vec<(circle::Circle, f64)> {
    let s = ctx.stems;
    let opts = RobustOpts {
        iterations: ctx.dbh.ransac_iterations,
        inlier_m: ctx.inlier_m * 1.5,
        r_min: s.min_diameter_m / 2.0,
        r_max: s.max_diameter_m / 2.0,
        seed: 1,
    };
    let frame = lean_direction(cand, ctx).map(|d| {
        let (e1, e2) = crate::geometry::basis(&d);
        (d, e1, e2)
    });
    let mut fits = Vec::new();
    let half = ctx.dbh.section_m / 2.0;
    let mut h = s.slice_min_m + half;
    while h <= s.slice_max_m - half + 1e-9 {
        let (pts, zsum) = section_points(cand, ctx, h, half, &frame);
        if pts.len() >= ctx.dbh.min_points
            && let Some(f) = circle::robust(&thin(&pts, 800), &opts)
            && f.inliers as f64 >= 0.5 * f.points as f64
            && f.arc_deg >= 60.0
        {
            let z = zsum / pts.len() as f64;
            fits.push((on_axis(f.circle, z, &frame), z));
        }
        h += ctx.dbh.section_m;
    }
    fits
}

/// The candidate's points within `half` of height `h` above ground, in plan (or in the
/// plane across the lean), and the sum of their z.
fn section_points(
    cand: &Candidate,
    ctx: &Context,
    h: f64,
    half: f64,
    frame: &Option<Frame>,
) -> (Vec<[f64; 2]>, f64) {
    cand.idx
        .iter()
        .filter(|&&i| (ctx.hag[i as usize] as f64 - h).abs() <= half)
        .fold((Vec::new(), 0.0), |(mut v, z), &i| {
            let q = ctx.cloud.xyz[i as usize];
            let p = nalgebra::Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64);
            v.push(match frame {
                None => [p.x, p.y],
                Some((_, e1, e2)) => [p.dot(e1), p.dot(e2)],
            });
            (v, z + p.z)
        })
}

/// A section's circle in plan: as fitted, or, across a lean, centred on the axis point at the
/// band's mean height `z`.
fn on_axis(c: circle::Circle, z: f64, frame: &Option<Frame>) -> circle::Circle {
    match frame {
        None => c,
        Some((d, e1, e2)) => {
            let on = e1 * c.cx + e2 * c.cy;
            let at = on + d * ((z - on.z) / d.z);
            circle::Circle {
                cx: at.x,
                cy: at.y,
                r: c.r,
            }
        }
    }
}

/// The prior from the sections that agree: the radius most sections agree with (on a tie the
/// lower sections win, since a crown or fork widens the slice upwards, never downwards), its
/// group's median, and the axis through the centres of the sections near that median;
/// `None` with fewer than `min_sections` of them.
fn agreed(fits: &[(circle::Circle, f64)], min_sections: usize) -> Option<SlicePrior> {
    let agree = |r: f64| {
        fits.iter()
            .filter(|(c, _)| (c.r - r).abs() <= 0.3 * r + 0.01)
            .count()
    };
    let mut best = fits[0].0.r;
    for (c, _) in fits {
        if agree(c.r) > agree(best) {
            best = c.r;
        }
    }
    let mut group: Vec<f64> = fits
        .iter()
        .map(|(c, _)| c.r)
        .filter(|r| (r - best).abs() <= 0.3 * best + 0.01)
        .collect();
    group.sort_by(|a, b| a.total_cmp(b));
    let med = group[group.len() / 2];
    let centres: Vec<(f64, f64, f64)> = fits
        .iter()
        .filter(|(c, _)| (c.r - med).abs() <= 0.3 * med + 0.01)
        .map(|(c, z)| (c.cx, c.cy, *z))
        .collect();
    if centres.len() < min_sections {
        return None;
    }
    Some(SlicePrior {
        axis: Axis::through(&centres)?,
        radius: med,
        centres,
    })
}

/// Ground height at the stem: the median of the DTM on a ring just outside the stem, since
/// the terrain under the stem is unseen and root-collar points tend to lift the DTM there.
/// On a planar slope the ring median equals the height at the centre.
fn ground_under(axis: &Axis, dtm: &Raster, ring: f64) -> f64 {
    let mut z = dtm.sample(axis.x0 as f32, axis.y0 as f32) as f64;
    for _ in 0..3 {
        let (x, y) = axis.at(z);
        let mut v: Vec<f64> = (0..16)
            .map(|k| {
                let t = k as f64 * std::f64::consts::PI / 8.0;
                dtm.sample((x + ring * t.cos()) as f32, (y + ring * t.sin()) as f32) as f64
            })
            .collect();
        v.sort_by(|a, b| a.total_cmp(b));
        z = (v[7] + v[8]) / 2.0;
    }
    z
}

fn thin(pts: &[[f64; 2]], max: usize) -> Vec<[f64; 2]> {
    if pts.len() <= max {
        return pts.to_vec();
    }
    let step = pts.len() as f64 / max as f64;
    (0..max).map(|k| pts[(k as f64 * step) as usize]).collect()
}

/// Circle fit in the plane normal to the axis, from all points in a horizontal band `half`
/// thick either side of `h` above the ground at `z_ground`.
fn section_at(
    ctx: &Context,
    axis: &Axis,
    (z_ground, h): (f64, f64),
    half: f64,
    r_guess: f64,
    r_range: (f64, f64),
    keep_band: bool,
) -> Option<Section> {
    let zc = z_ground + h;
    let (cx, cy) = axis.at(zc);
    let reach = r_guess * 1.6 + 0.05;
    let q = [cx as f32, cy as f32, zc as f32];
    let found = ctx
        .index
        .within(&q, (reach * reach + half * half).sqrt() as f32);
    // Plane basis normal to the axis direction a.
    let a = nalgebra::Vector3::new(axis.ax, axis.ay, 1.0).normalize();
    let e1 = (nalgebra::Vector3::x() - a * a.x).normalize();
    let e2 = a.cross(&e1);
    let mut pts: Vec<(u32, [f64; 2])> = found
        .into_iter()
        .filter_map(|i| {
            let p = ctx.cloud.xyz[i as usize];
            let d = nalgebra::Vector3::new(p[0] as f64 - cx, p[1] as f64 - cy, p[2] as f64 - zc);
            (d.z.abs() <= half && d.x.hypot(d.y) <= reach).then(|| (i, [d.dot(&e1), d.dot(&e2)]))
        })
        .collect();
    if pts.len() < ctx.dbh.min_points {
        return None;
    }
    pts.sort_unstable_by_key(|(i, _)| *i);
    let uv: Vec<[f64; 2]> = pts.iter().map(|(_, p)| *p).collect();
    let opts = RobustOpts {
        iterations: ctx.dbh.ransac_iterations,
        inlier_m: ctx.inlier_m,
        r_min: r_range.0.max(ctx.stems.min_diameter_m / 2.0),
        r_max: r_range.1.min(ctx.stems.max_diameter_m / 2.0),
        seed: 2,
    };
    let f = circle::robust(&thin(&uv, 1000), &opts)?;
    let c = nalgebra::Vector3::new(cx, cy, zc) + e1 * f.circle.cx + e2 * f.circle.cy;
    // Hollow test zone: inside half the radius, shrunk so that range noise (3 × the fit's
    // RMSE) on a thin stem cannot reach it.
    let hollow = f.circle.r - (0.5 * f.circle.r).max(3.0 * f.rmse);
    let inside = uv
        .iter()
        .filter(|p| {
            (p[0] - f.circle.cx).powi(2) + (p[1] - f.circle.cy).powi(2) < hollow.max(0.0).powi(2)
        })
        .count();
    Some(Section {
        height_m: h,
        x: c.x,
        y: c.y,
        diameter_cm: 200.0 * f.circle.r,
        rmse_cm: 100.0 * f.rmse,
        arc_deg: f.arc_deg,
        points: f.inliers,
        inside,
        band: if keep_band {
            thin(&uv, ctx.dbh.band_kept)
                .iter()
                .map(|q| [(q[0] - f.circle.cx) as f32, (q[1] - f.circle.cy) as f32])
                .collect()
        } else {
            Vec::new()
        },
    })
}

fn accept(s: &Section, p: &DbhParams) -> bool {
    s.points >= p.min_points && s.arc_deg >= 90.0 && s.rmse_cm <= 0.25 * s.diameter_cm / 2.0 + 0.3
}

/// Sections every `curve_step_m`, down to the base and up until `curve_max_gaps` misses,
/// each bounded by its neighbour below (taper) and centred on the axis refitted to the
/// latest accepted centres.
fn stem_curve(
    ctx: &Context,
    start_axis: Axis,
    z_ground: f64,
    dbh: &Section,
    mut centres: Vec<(f64, f64, f64)>,
) -> Vec<Section> {
    let p = ctx.dbh;
    let step = p.curve_step_m;
    let mut curve = Vec::new();
    // Downwards: butt swell allowed.
    let mut r_prev = dbh.diameter_cm / 200.0;
    let mut h = (p.height_m / step).ceil() * step - step;
    while h >= step * 0.5 {
        if let Some(s) = section_at(
            ctx,
            &start_axis,
            (z_ground, h),
            p.curve_half_m,
            r_prev,
            (0.8 * r_prev, 1.6 * r_prev + 0.01),
            false,
        ) && accept(&s, p)
        {
            r_prev = s.diameter_cm / 200.0;
            curve.push(s);
        }
        h -= step;
    }
    curve.reverse();
    curve.push(Section {
        band: Vec::new(),
        ..dbh.clone()
    });
    // Upwards.
    let mut axis = start_axis;
    let mut r_prev = dbh.diameter_cm / 200.0;
    let mut gaps = 0;
    let mut h = (p.height_m / step).floor() * step + step;
    while gaps < p.curve_max_gaps && h < 100.0 {
        let got = section_at(
            ctx,
            &axis,
            (z_ground, h),
            p.curve_half_m,
            r_prev,
            (0.6 * r_prev, 1.15 * r_prev + 0.005),
            false,
        );
        match got.filter(|s| accept(s, p)) {
            Some(s) => {
                gaps = 0;
                r_prev = s.diameter_cm / 200.0;
                centres.push((s.x, s.y, z_ground + s.height_m));
                let recent = &centres[centres.len().saturating_sub(6)..];
                if let Some(a) = Axis::through(recent)
                    && a.lean_deg() <= ctx.stems.max_lean_deg
                {
                    axis = a;
                }
                curve.push(s);
            }
            None => gaps += 1,
        }
        h += step;
    }
    drop_taper_outliers(curve, p)
}

/// Removes sections that break the taper: more than `taper_outlier_frac` (or 1 cm) from the
/// median of the sections within ±`taper_window_m` — typically a branch whorl or a one-sided
/// fit. The DBH section stays.
fn drop_taper_outliers(curve: Vec<Section>, p: &DbhParams) -> Vec<Section> {
    let dbh_h = p.height_m;
    let keep: Vec<bool> = curve
        .iter()
        .map(|s| {
            if (s.height_m - dbh_h).abs() < 1e-9 {
                return true;
            }
            let mut near: Vec<f64> = curve
                .iter()
                .filter(|o| (o.height_m - s.height_m).abs() <= p.taper_window_m + 1e-9)
                .map(|o| o.diameter_cm)
                .collect();
            near.sort_by(|a, b| a.total_cmp(b));
            let med = near[near.len() / 2];
            near.len() < 3 || (s.diameter_cm - med).abs() <= (p.taper_outlier_frac * med).max(1.0)
        })
        .collect();
    curve
        .into_iter()
        .zip(keep)
        .filter(|(_, k)| *k)
        .map(|(s, _)| s)
        .collect()
}

/// How well a stem-curve section is supported by its points.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum SectionFlag {
    /// The circle covers less than half the stem's outline.
    LowArc,
    /// Fewer than twice `dbh.min_points` inliers.
    FewPoints,
    /// The fit's RMSE is above a tenth of the radius (plus 2 mm of scanner noise).
    HighRmse,
    /// Further from the taper fit than `dbh.taper_outlier_frac` (or 1 cm): a whorl, a branch
    /// base or a one-sided fit; the taper value stands for it.
    OffTaper,
}

impl SectionFlag {
    /// The name used in CSV and the database.
    pub fn as_str(&self) -> &'static str {
        match self {
            SectionFlag::LowArc => "low_arc",
            SectionFlag::FewPoints => "few_points",
            SectionFlag::HighRmse => "high_rmse",
            SectionFlag::OffTaper => "off_taper",
        }
    }

    /// Parses the CSV/database name.
    pub fn parse(s: &str) -> Option<SectionFlag> {
        [
            SectionFlag::LowArc,
            SectionFlag::FewPoints,
            SectionFlag::HighRmse,
            SectionFlag::OffTaper,
        ]
        .into_iter()
        .find(|f| f.as_str() == s)
    }
}

/// The stem curve's taper: a diameter per section (cm) from a weighted non-increasing fit
/// over height (a stem does not thicken upward), sections weighted by their support (arc,
/// points, residual); sections off that fit are flagged, left out, and take the refit's
/// value at their height. Returns (taper diameter, flags) per section.
pub fn taper(curve: &[Section], p: &DbhParams) -> Vec<(f64, Vec<SectionFlag>)> {
    if curve.is_empty() {
        return Vec::new();
    }
    let weight = |s: &Section| {
        (s.arc_deg / 360.0).clamp(0.05, 1.0)
            * (s.points as f64 / (2 * p.min_points.max(1)) as f64).min(1.0)
            / (1.0 + s.rmse_cm)
    };
    let d: Vec<f64> = curve.iter().map(|s| s.diameter_cm).collect();
    let w: Vec<f64> = curve.iter().map(weight).collect();
    let first = crate::geometry::taper::non_increasing(&d, &w);
    let off: Vec<bool> = d
        .iter()
        .zip(&first)
        .map(|(d, f)| (d - f).abs() > (p.taper_outlier_frac * f).max(1.0))
        .collect();
    let kept: Vec<usize> = (0..curve.len()).filter(|&i| !off[i]).collect();
    let refit = crate::geometry::taper::non_increasing(
        &kept.iter().map(|&i| d[i]).collect::<Vec<_>>(),
        &kept.iter().map(|&i| w[i]).collect::<Vec<_>>(),
    );
    let hs: Vec<f64> = kept.iter().map(|&i| curve[i].height_m).collect();
    let at = |h: f64| -> f64 {
        match hs.iter().position(|&k| k >= h) {
            None => refit.last().copied().unwrap_or(f64::NAN),
            Some(0) => refit[0],
            Some(j) => {
                let t = (h - hs[j - 1]) / (hs[j] - hs[j - 1]).max(1e-9);
                refit[j - 1] + t * (refit[j] - refit[j - 1])
            }
        }
    };
    curve
        .iter()
        .enumerate()
        .map(|(i, s)| {
            let mut flags = Vec::new();
            if s.arc_deg < 180.0 {
                flags.push(SectionFlag::LowArc);
            }
            if s.points < 2 * p.min_points {
                flags.push(SectionFlag::FewPoints);
            }
            if s.rmse_cm > 0.1 * s.diameter_cm / 2.0 + 0.2 {
                flags.push(SectionFlag::HighRmse);
            }
            if off[i] {
                flags.push(SectionFlag::OffTaper);
            }
            let fit = if kept.is_empty() {
                d[i]
            } else {
                at(s.height_m)
            };
            (fit, flags)
        })
        .collect()
}

/// The DBH stage: a circle at breast height and a stem curve per candidate.
pub struct DbhStage;

impl Stage for DbhStage {
    const SPEC: Spec = Spec {
        name: "dbh",
        scope: Scope::Tile,
        share: 0.10,
        output: "stems: DBH, stem curve and its taper, lean, flags",
        merge: Merge::ByStem,
    };
    type Params<'a> = (&'a DbhParams, &'a StemParams);
    /// The candidates and the context they were found in (cloud, terrain, index, the stem
    /// slice's point spacing).
    type Input<'a> = (
        &'a [Candidate],
        &'a Cloud,
        &'a crate::pipeline::ground::Ground,
        &'a Index,
        f32,
    );
    type Output = Vec<Stem>;
    type Metrics = DbhMetrics;
    fn run(
        (cands, cloud, ground, index, spacing_m): Self::Input<'_>,
        p: Self::Params<'_>,
    ) -> crate::error::Result<(Vec<Stem>, DbhMetrics)> {
        let ctx = Context::new(cloud, ground, index, p, spacing_m);
        let (mut stems, m) = fit_all(cands, &ctx);
        for s in &mut stems {
            s.taper = taper(&s.curve, p.0);
        }
        Ok((stems, m))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stem surface of radius `r0` with radial noise up to ±`noise` (uniform), or the same
    /// outline filled like a bush, 0–3 m over flat ground.
    fn fit_column(r0: f64, noise: f64, filled: bool) -> Option<Stem> {
        fit_leaning(r0, noise, filled, 0.0, 0.02)
    }

    /// As `fit_column`, the axis leaning `lean_deg` towards +x, points `step` apart.
    fn fit_leaning(r0: f64, noise: f64, filled: bool, lean_deg: f64, step: f64) -> Option<Stem> {
        let (sin, cos) = lean_deg.to_radians().sin_cos();
        let (d, e1, e2) = ([sin, 0.0, cos], [cos, 0.0, -sin], [0.0, 1.0, 0.0]);
        let mut pts = Vec::new();
        let mut k = 0u32;
        let (levels, around) = (
            (3.0 / step) as usize,
            ((std::f64::consts::TAU * r0 / step).ceil() as usize).max(12),
        );
        for iz in 0..levels {
            for ia in 0..around {
                k = k.wrapping_mul(1_103_515_245).wrapping_add(12_345);
                let t = ia as f64 / around as f64 * std::f64::consts::TAU;
                // Bush: every third point anywhere inside the outline.
                let u = (k >> 8) as f64 / (1u32 << 24) as f64;
                let r = if filled && ia % 3 == 0 {
                    r0 * u.sqrt()
                } else {
                    r0 + noise * (2.0 * u - 1.0)
                };
                let (s, a, b) = (iz as f64 * step / cos, r * t.cos(), r * t.sin());
                pts.push([
                    10.0 + d[0] * s + e1[0] * a + e2[0] * b,
                    10.0 + d[1] * s + e1[1] * a + e2[1] * b,
                    d[2] * s + e1[2] * a + e2[2] * b,
                ]);
            }
        }
        let cloud = Cloud::from_world(&pts, 0);
        let hag: Vec<f32> = (0..cloud.len()).map(|i| cloud.world(i)[2] as f32).collect();
        let index = Index::new(&cloud.xyz).unwrap();
        let mut dtm = Raster::covering([-5.0, -5.0], [25.0, 25.0], 0.5);
        let z0 = -cloud.origin[2] as f32;
        dtm.data.iter_mut().for_each(|v| *v = z0);
        let idx: Vec<u32> = (0..cloud.len() as u32)
            .filter(|&i| (1.0..=3.0).contains(&hag[i as usize]))
            .collect();
        let (dbh, stems) = (DbhParams::default(), StemParams::default());
        let ctx = Context {
            cloud: &cloud,
            hag: &hag,
            index: &index,
            dtm: &dtm,
            dbh: &dbh,
            stems: &stems,
            inlier_m: 0.01,
        };
        fit(&Candidate { idx }, &ctx)
    }

    #[test]
    fn a_hollow_section_is_a_stem_and_a_filled_one_is_not() {
        let stem = fit_column(0.15, 0.0, false).expect("a stem");
        assert!(
            (stem.dbh.diameter_cm - 30.0).abs() < 0.1,
            "{}",
            stem.dbh.diameter_cm
        );
        assert_eq!(stem.dbh.inside, 0);
        assert!(
            fit_column(0.15, 0.0, true).is_none(),
            "a filled outline passed as a stem"
        );
        // A 10 cm stem under ±3.5 cm noise (handheld scanners): its noise reaches half the
        // radius, which must not make it a bush.
        let thin = fit_column(0.05, 0.035, false).expect("a noisy thin stem");
        assert!(
            (thin.dbh.diameter_cm - 10.0).abs() < 1.5,
            "{}",
            thin.dbh.diameter_cm
        );
    }

    #[test]
    fn a_stem_leaning_25_degrees_is_measured_across() {
        // Sparse (4 cm, as a thinned plot scan) and noisy.
        let s = fit_leaning(0.15, 0.01, false, 25.0, 0.04).expect("a leaning stem");
        assert!(
            (s.dbh.diameter_cm - 30.0).abs() < 0.3,
            "{}",
            s.dbh.diameter_cm
        );
        assert!((s.lean_deg - 25.0).abs() < 1.0, "{}", s.lean_deg);
    }
}
