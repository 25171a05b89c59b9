//! The TLS put into the aerial cloud's frame before the chain runs: a TLS plot is often in
//! its scanner's local frame, a UAV or airborne cloud in a map projection. Both see crowns:
//! the TLS canopy height model (seen from below: lower, but its crowns and gaps where the
//! aerial's are) is correlated with the aerial one over both handednesses, every heading and
//! every shift of a coarse grid, so no start is needed and a mirror or a half-turn cannot
//! pass for the answer; the distinct peaks are polished on the fine grid, the runner-up that
//! is another solution gives the ambiguity, and the height shift comes from the ground both
//! clouds see. The crown apices paired under the fit are a check it never saw.
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{CoregParams, FusionParams};
use crate::cloud::{Cloud, floor_min, local};
use crate::geometry::raster::Raster;

/// A plan rotation (after an optional mirror, x → −x), a shift and a height shift, about
/// the source's centre: `to + R·M·(p − from)` in plan, `z + dz_m` in height (world m).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct PlanMotion {
    /// The source cloud's centre (world m).
    pub from: [f64; 2],
    /// Where it goes (world m of the target).
    pub to: [f64; 2],
    /// Rotation, counter-clockwise (degrees).
    pub heading_deg: f64,
    /// Whether x is flipped first (a mirrored scan; never applied, only found).
    pub mirrored: bool,
    /// Height shift (m).
    pub dz_m: f64,
}

impl PlanMotion {
    /// The world position of a source world point.
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let (s, c) = self.heading_deg.to_radians().sin_cos();
        let mut x = p[0] - self.from[0];
        let y = p[1] - self.from[1];
        if self.mirrored {
            x = -x;
        }
        [
            self.to[0] + c * x - s * y,
            self.to[1] + s * x + c * y,
            p[2] + self.dz_m,
        ]
    }

    /// `c` moved whole: the same points, scans, classes and attributes in the new frame.
    pub fn moved(&self, c: &Cloud) -> Cloud {
        let world: Vec<[f64; 3]> = (0..c.len()).map(|i| self.apply(c.world(i))).collect();
        let origin = floor_min(world.iter().copied());
        Cloud {
            origin,
            xyz: world.iter().map(|p| local(p, &origin)).collect(),
            scan: c.scan.clone(),
            class: c.class.clone(),
            attrs: c.attrs.clone(),
        }
    }
}

/// What the co-registration found and its QC (`summary.fusion.coregistration`).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CoregReport {
    /// The motion found (applied when the QC passed).
    pub motion: Option<PlanMotion>,
    /// Shift of the TLS centre (m: east, north, up).
    pub shift_m: Option<[f64; 3]>,
    /// Its standard errors (m; plan: a jackknife over the four quadrants of the TLS canopy or
    /// the apex pairs' formal error, whichever is larger; height: the ground differences'
    /// spread over their count).
    pub shift_sd_m: Option<[f64; 3]>,
    /// Standard error of the heading (degrees; as the plan's).
    pub heading_sd_deg: Option<f64>,
    /// Correlation of the two canopy height models under the motion.
    pub correlation: Option<f64>,
    /// The TLS canopy cells (of `cell_m`) the correlation is taken over.
    pub cells: usize,
    /// The best correlation of another solution (another heading, the mirror or another
    /// shift) over the best's: near 1, two solutions explain the canopies equally.
    pub ambiguity: Option<f64>,
    /// That runner-up: heading (degrees), whether mirrored, and its correlation.
    pub runner_up: Option<(f64, bool, f64)>,
    /// The best correlation without the mirror.
    pub unmirrored: Option<f64>,
    /// Crown apices of the TLS canopy (with the aerial ones and their pairs below: residuals
    /// on the crowns, a check the fit never saw).
    pub tls_apices: usize,
    /// Crown apices of the aerial canopy.
    pub aerial_apices: usize,
    /// TLS–aerial apex pairs within `pair_m` under the motion.
    pub apex_pairs: usize,
    /// Their plan RMS (m).
    pub apex_rmse_m: Option<f64>,
    /// Ground cells both clouds see within `ground_band_m` of the height shift: residuals on
    /// the ground.
    pub ground_cells: usize,
    /// The RMS of their height differences about the height shift (m).
    pub ground_rmse_m: Option<f64>,
    /// Largest move of the TLS canopy's cells under the motion (m).
    pub largest_move_m: Option<f64>,
    /// Whether the TLS was moved into the aerial frame: not when no cell moves by more than
    /// `min_move_m` or twice the motion's standard error there (the frames already agree).
    pub moved: bool,
    /// Whether the fit can be trusted (the fusion goes on).
    pub pass: bool,
    /// Why not.
    pub reason: Option<String>,
}

/// A crown apex or a canopy cell: plan position relative to its cloud's centre (m) and
/// height above ground.
type Cell = [f64; 3];

/// One candidate fit: handedness, heading (rad), where the TLS centre goes (relative to the
/// aerial centre, m) and the canopies' correlation under it.
#[derive(Clone, Copy, Debug)]
struct Fit {
    mirrored: bool,
    heading: f64,
    shift: [f64; 2],
    ncc: f64,
}

/// The motion taking `tls` into `aerial`'s frame, with its report; `None` when the QC fails.
pub fn coregister(
    tls: &Cloud,
    aerial: &Cloud,
    p: &CoregParams,
    f: &FusionParams,
) -> (Option<PlanMotion>, CoregReport) {
    let (t, a) = (Surfaces::of(tls, p), Surfaces::of(aerial, p));
    let cells = t.cells(&t.chm);
    let mut r = CoregReport {
        cells: cells.len(),
        ..Default::default()
    };
    let fits = search(&t, &cells, &a, p);
    let Some(best) = fits.first().copied() else {
        r.reason = Some(format!(
            "the TLS canopy ({} cells) overlaps the aerial one by {:.0} % at most anywhere: are they of one plot?",
            cells.len(),
            p.min_overlap * 100.0
        ));
        return (None, r);
    };
    let other = fits
        .iter()
        .find(|g| distinct(g, &best, p.distinct_deg, p.distinct_m))
        .copied();
    r.correlation = Some(best.ncc);
    r.ambiguity = other.map(|o| o.ncc.max(0.0) / best.ncc.max(1e-9));
    r.runner_up = other.map(|o| (o.heading.to_degrees().rem_euclid(360.0), o.mirrored, o.ncc));
    r.unmirrored = fits.iter().find(|g| !g.mirrored).map(|g| g.ncc);
    let mut m = PlanMotion {
        from: t.centre,
        to: [a.centre[0] + best.shift[0], a.centre[1] + best.shift[1]],
        heading_deg: best.heading.to_degrees().rem_euclid(360.0),
        mirrored: best.mirrored,
        dz_m: 0.0,
    };
    let ground = height_shift(&t, &a, &m, p);
    if let Some((dz, rmse, n)) = ground {
        m.dz_m = dz;
        r.ground_cells = n;
        r.ground_rmse_m = Some(rmse);
    }
    let (ta, aa) = (t.apices(p, f), a.apices(p, f));
    let pairs = pair(&ta, &aa, &best, p);
    r.tls_apices = ta.len();
    r.aerial_apices = aa.len();
    r.apex_pairs = pairs.len();
    r.apex_rmse_m = (!pairs.is_empty())
        .then(|| (pairs.iter().map(|q| q.2 * q.2).sum::<f64>() / pairs.len() as f64).sqrt());
    // The plan errors: the jackknife's, or the apex pairs' formal ones where larger (four
    // quadrants are few; the pairs are a check the fit never saw).
    let (jx, jy, jh) = jackknife(&cells, &a, &best, p);
    let (px, ph) = pair_errors(&ta, &pairs, r.apex_rmse_m);
    let (sx, sy, sh) = (jx.max(px), jy.max(px), jh.max(ph));
    r.shift_m = Some([m.to[0] - m.from[0], m.to[1] - m.from[1], m.dz_m]);
    r.shift_sd_m = Some([
        sx,
        sy,
        ground.map_or(f64::NAN, |(_, s, k)| 1.25 * s / (k.max(1) as f64).sqrt()),
    ]);
    r.heading_sd_deg = Some(sh.to_degrees());
    r.motion = Some(m);
    r.reason = qc(&r, &best, p);
    r.pass = r.reason.is_none();
    let (moves, sd) = largest_move(&cells, &t, &m, [sx, sy, sh]);
    r.largest_move_m = Some(moves);
    let dz_sd = r.shift_sd_m.map_or(0.0, |s| s[2]);
    r.moved = r.pass
        && (moves > p.min_move_m.max(2.0 * sd) || m.dz_m.abs() > p.min_move_m.max(2.0 * dz_sd));
    (r.moved.then_some(m), r)
}

/// The largest plan move of the TLS canopy `cells` under `m`, and the standard error of the
/// motion at the farthest cell (shift and heading errors added).
fn largest_move(cells: &[Cell], t: &Surfaces, m: &PlanMotion, sd: [f64; 3]) -> (f64, f64) {
    let (mut far, mut reach) = (0.0f64, 0.0f64);
    for c in cells {
        let w = [c[0] + t.centre[0], c[1] + t.centre[1], 0.0];
        let q = m.apply(w);
        far = far.max((q[0] - w[0]).hypot(q[1] - w[1]));
        reach = reach.max(c[0].hypot(c[1]));
    }
    (far, sd[0].hypot(sd[1]) + reach * sd[2])
}

/// Why the fit cannot be trusted, if it cannot.
fn qc(r: &CoregReport, best: &Fit, p: &CoregParams) -> Option<String> {
    if best.ncc < p.min_correlation {
        return Some(format!(
            "the canopies correlate at {:.2} at best (at least {}): is the aerial cloud of this plot?",
            best.ncc, p.min_correlation
        ));
    }
    if best.mirrored {
        return Some(format!(
            "the TLS canopy matches the aerial one only mirrored (correlation {:.2}; unmirrored at best {:.2}): one of its axes is flipped",
            best.ncc,
            r.unmirrored.unwrap_or(f64::NAN)
        ));
    }
    if let (Some(amb), Some((h, mir, c))) = (r.ambiguity, r.runner_up)
        && amb > p.max_ambiguity
    {
        return Some(format!(
            "ambiguous: a fit at heading {h:.0}°{} correlates at {c:.2} against the best's {:.2} (ratio {amb:.2}, at most {})",
            if mir { " mirrored" } else { "" },
            best.ncc,
            p.max_ambiguity
        ));
    }
    match r.ground_rmse_m {
        None => Some("no ground seen by both clouds: no height shift".to_string()),
        Some(_) if r.ground_cells < p.min_ground_cells => Some(format!(
            "{} ground cells seen by both clouds (at least {})",
            r.ground_cells, p.min_ground_cells
        )),
        _ => None,
    }
}

/// Whether `g` is another solution than `best`: the mirror, a heading more than `deg` off or
/// a shift more than `m` off.
fn distinct(g: &Fit, best: &Fit, deg: f64, m: f64) -> bool {
    let turn = (g.heading - best.heading).to_degrees().rem_euclid(360.0);
    let turn = turn.min(360.0 - turn);
    let moved = (g.shift[0] - best.shift[0]).hypot(g.shift[1] - best.shift[1]);
    g.mirrored != best.mirrored || turn > deg || moved > m
}

/// The ground and the canopy top of one cloud on a grid (its local frame).
struct Surfaces {
    /// Lowest supported point per cell (NaN: none).
    low: Raster,
    /// Highest supported point per cell, above the ground under it.
    chm: Raster,
    origin: [f64; 3],
    /// Plan centre of the grid (world m): apices are relative to it.
    centre: [f64; 2],
}

impl Surfaces {
    fn of(c: &Cloud, p: &CoregParams) -> Surfaces {
        let (lo, hi) = c.bounds().unwrap_or(([0.0; 3], [0.0; 3]));
        let cell = p.cell_m as f32;
        let mut low = Raster::covering([lo[0], lo[1]], [hi[0], hi[1]], cell);
        let mut top = low.clone();
        let mut keyed: Vec<(u32, f32)> = c
            .xyz
            .iter()
            .map(|q| {
                let (i, j) = low.index(q[0], q[1]);
                ((j * low.nx + i) as u32, q[2])
            })
            .collect();
        keyed.sort_unstable_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
        let support = p.support_m as f32;
        for run in keyed.chunk_by(|a, b| a.0 == b.0) {
            let z: Vec<f32> = run.iter().map(|k| k.1).collect();
            let k = run[0].0 as usize;
            // A lone point far from any other of its cell is noise (multipath below, air
            // above), not the ground nor a top.
            let lowest = z.windows(2).find(|w| w[1] - w[0] <= support).map(|w| w[0]);
            let highest = z
                .windows(2)
                .rev()
                .find(|w| w[1] - w[0] <= support)
                .map(|w| w[1]);
            low.data[k] = lowest.unwrap_or(f32::NAN);
            top.data[k] = highest.unwrap_or(f32::NAN);
        }
        let ground = ground_under(&low, (p.ground_window_m / p.cell_m).ceil() as usize);
        for (t, g) in top.data.iter_mut().zip(&ground.data) {
            *t -= *g;
        }
        let (cx, cy) = (
            (lo[0] + hi[0]) as f64 / 2.0 + c.origin[0],
            (lo[1] + hi[1]) as f64 / 2.0 + c.origin[1],
        );
        Surfaces {
            low,
            chm: top,
            origin: c.origin,
            centre: [cx.round(), cy.round()],
        }
    }

    /// The grid centre relative to the local frame (m).
    fn offset(&self) -> (f64, f64) {
        (
            self.centre[0] - self.origin[0],
            self.centre[1] - self.origin[1],
        )
    }

    /// The cells of `r` (a grid of this cloud's frame) that hold a value, centred.
    fn cells(&self, r: &Raster) -> Vec<Cell> {
        let (ox, oy) = self.offset();
        (0..r.ny)
            .flat_map(|j| (0..r.nx).map(move |i| (i, j)))
            .filter_map(|(i, j)| {
                let v = r.get(i, j);
                let (x, y) = r.center(i, j);
                v.is_finite()
                    .then_some([x as f64 - ox, y as f64 - oy, v as f64])
            })
            .collect()
    }

    /// The canopy's apices (the fusion's detector) at least `min_height_m` high.
    fn apices(&self, p: &CoregParams, f: &FusionParams) -> Vec<Cell> {
        let f = FusionParams {
            min_height_m: p.min_height_m,
            ..f.clone()
        };
        let mut found = super::apex::apices(&self.chm, &f);
        found.sort_by(|x, y| y.2.total_cmp(&x.2));
        found.truncate(p.max_apices);
        found
            .into_iter()
            .map(|(x, y, h)| {
                let (ox, oy) = self.offset();
                [x as f64 - ox, y as f64 - oy, h]
            })
            .collect()
    }
}

/// The ground under every cell: the lowest of the cells within `r` cells (canopy cells have
/// no ground point of their own), holes filled from the nearest ground within 4 r.
fn ground_under(low: &Raster, r: usize) -> Raster {
    let mut g = low.clone();
    for reach in [r, 4 * r] {
        let src = g.clone();
        for j in 0..g.ny {
            for i in 0..g.nx {
                if reach > r && src.get(i, j).is_finite() {
                    continue;
                }
                let (i0, j0) = (i.saturating_sub(reach), j.saturating_sub(reach));
                let (i1, j1) = ((i + reach).min(g.nx - 1), (j + reach).min(g.ny - 1));
                let mut m = f32::NAN;
                for v in (j0..=j1).flat_map(|b| (i0..=i1).map(move |a| (a, b))) {
                    let o = if reach > r {
                        src.get(v.0, v.1)
                    } else {
                        low.get(v.0, v.1)
                    };
                    if !(o >= m) {
                        m = if m.is_nan() { o } else { m.min(o) };
                    }
                }
                g.set(i, j, m);
            }
        }
    }
    g
}

/// Fits, best first: every handedness, heading and shift on a coarse grid (the TLS canopy's
/// cells pooled to `search_cell_m`, coarser still when the aerial cloud is large), the
/// best shift of each heading kept, the distinct peaks among them polished on the fine grid.
fn search(t: &Surfaces, fine: &[Cell], a: &Surfaces, p: &CoregParams) -> Vec<Fit> {
    let steps = (360.0 / p.heading_step_deg).round().max(1.0) as usize;
    let span = |r: &Raster| (r.nx as f64 * r.cell as f64, r.ny as f64 * r.cell as f64);
    let (w, h) = span(&a.chm);
    let mut k = (p.search_cell_m / p.cell_m).round().max(1.0) as usize;
    let cost = |k: usize| {
        let c = p.cell_m * k as f64;
        let cells = fine.len() as f64 / (k * k) as f64;
        cells * (w / c) * (h / c) * 2.0 * steps as f64
    };
    while cost(k) > p.max_evaluations && k < 64 {
        k *= 2;
    }
    let (tc, ac) = (pool(&t.chm, k), pool(&a.chm, k));
    let coarse = t.cells(&tc);
    let step = p.cell_m * k as f64;
    let (ox, oy) = a.offset();
    let x0 = ac.x0 as f64 - ox;
    let y0 = ac.y0 as f64 - oy;
    let (nx, ny) = (
        (ac.nx as f64 * ac.cell as f64 / step).ceil() as usize,
        (ac.ny as f64 * ac.cell as f64 / step).ceil() as usize,
    );
    let mut peaks: Vec<Fit> = (0..2 * steps)
        .into_par_iter()
        .filter_map(|s| {
            let (mirrored, heading) = (
                s >= steps,
                ((s % steps) as f64 * p.heading_step_deg).to_radians(),
            );
            (0..nx * ny)
                .filter_map(|q| {
                    let shift = [x0 + (q % nx) as f64 * step, y0 + (q / nx) as f64 * step];
                    let fit = Fit {
                        mirrored,
                        heading,
                        shift,
                        ncc: 0.0,
                    };
                    correlation(&coarse, a, &ac, &fit, p).map(|ncc| Fit { ncc, ..fit })
                })
                .max_by(|x, y| x.ncc.total_cmp(&y.ncc))
        })
        .collect();
    peaks.sort_by(|x, y| y.ncc.total_cmp(&x.ncc));
    // Peaks within a few search steps of a better one are its shoulders.
    let (near_deg, near_m) = (2.5 * p.heading_step_deg, 2.0 * step);
    let mut chosen: Vec<Fit> = Vec::new();
    for f in peaks {
        if chosen.len() < p.refined && chosen.iter().all(|c| distinct(&f, c, near_deg, near_m)) {
            chosen.push(f);
        }
    }
    let mut fits: Vec<Fit> = chosen
        .par_iter()
        .map(|f| {
            polish(
                fine,
                a,
                f,
                p.heading_step_deg.to_radians() / 2.0,
                step / 2.0,
                p,
            )
        })
        .collect();
    fits.sort_by(|x, y| y.ncc.total_cmp(&x.ncc));
    fits
}

/// `f` improved by local grid searches of shrinking steps (heading `dh` rad, shift `ds` m).
fn polish(cells: &[Cell], a: &Surfaces, f: &Fit, dh: f64, ds: f64, p: &CoregParams) -> Fit {
    let mut best = Fit {
        ncc: correlation(cells, a, &a.chm, f, p).unwrap_or(f64::NEG_INFINITY),
        ..*f
    };
    let (mut dh, mut ds) = (dh, ds);
    while ds > p.cell_m / 20.0 {
        let centre = best;
        for (i, j, k) in
            (-3..=3).flat_map(|i| (-3..=3).flat_map(move |j| (-3..=3).map(move |k| (i, j, k))))
        {
            let g = Fit {
                heading: centre.heading + i as f64 * dh / 3.0,
                shift: [
                    centre.shift[0] + j as f64 * ds / 3.0,
                    centre.shift[1] + k as f64 * ds / 3.0,
                ],
                ..centre
            };
            if let Some(ncc) = correlation(cells, a, &a.chm, &g, p)
                && ncc > best.ncc
            {
                best = Fit { ncc, ..g };
            }
        }
        dh /= 3.0;
        ds /= 3.0;
    }
    best
}

/// Standard errors of the plan shift and the heading: the fit polished again without each
/// quadrant of the TLS canopy in turn (a jackknife; what correlated residuals hide).
fn jackknife(cells: &[Cell], a: &Surfaces, best: &Fit, p: &CoregParams) -> (f64, f64, f64) {
    let fits: Vec<Fit> = (0..4)
        .into_par_iter()
        .map(|q| {
            let kept: Vec<Cell> = cells
                .iter()
                .filter(|c| usize::from(c[0] >= 0.0) + 2 * usize::from(c[1] >= 0.0) != q)
                .copied()
                .collect();
            polish(
                &kept,
                a,
                best,
                p.heading_step_deg.to_radians() / 4.0,
                p.cell_m,
                p,
            )
        })
        .collect();
    let spread = |v: [f64; 4]| {
        let m = v.iter().sum::<f64>() / 4.0;
        (0.75 * v.iter().map(|x| (x - m).powi(2)).sum::<f64>()).sqrt()
    };
    let pick = |g: fn(&Fit) -> f64| spread([g(&fits[0]), g(&fits[1]), g(&fits[2]), g(&fits[3])]);
    (
        pick(|f| f.shift[0]),
        pick(|f| f.shift[1]),
        pick(|f| f.heading),
    )
}

/// Pearson correlation of the TLS canopy `cells` (centred) with the aerial canopy `chm`
/// (a grid of `a`'s frame) under `f`, over the cells both have; `None` below `min_overlap`.
fn correlation(
    cells: &[Cell],
    a: &Surfaces,
    chm: &Raster,
    f: &Fit,
    p: &CoregParams,
) -> Option<f64> {
    let (ox, oy) = a.offset();
    let (sn, cs) = f.heading.sin_cos();
    let (mut n, mut sx, mut sy, mut sxx, mut syy, mut sxy) = (0usize, 0.0, 0.0, 0.0, 0.0, 0.0);
    for c in cells {
        let x = if f.mirrored { -c[0] } else { c[0] };
        let u = cs * x - sn * c[1] + f.shift[0] + ox;
        let v = sn * x + cs * c[1] + f.shift[1] + oy;
        let Some(b) = bilinear(chm, u, v) else {
            continue;
        };
        n += 1;
        sx += c[2];
        sy += b;
        sxx += c[2] * c[2];
        syy += b * b;
        sxy += c[2] * b;
    }
    if (n as f64) < p.min_overlap * cells.len() as f64 || n < 3 {
        return None;
    }
    let k = n as f64;
    let (vx, vy) = (sxx - sx * sx / k, syy - sy * sy / k);
    (vx > 0.0 && vy > 0.0).then(|| (sxy - sx * sy / k) / (vx * vy).sqrt())
}

/// `r` between its cell centres at local `(u, v)`, so that the correlation changes smoothly
/// with the motion; the nearest cell where a neighbour has no value; `None` outside or empty.
fn bilinear(r: &Raster, u: f64, v: f64) -> Option<f64> {
    let fx = (u - r.x0 as f64) / r.cell as f64 - 0.5;
    let fy = (v - r.y0 as f64) / r.cell as f64 - 0.5;
    if fx < -0.5 || fy < -0.5 || fx >= r.nx as f64 - 0.5 || fy >= r.ny as f64 - 0.5 {
        return None;
    }
    let (i, j) = (fx.floor().max(0.0) as usize, fy.floor().max(0.0) as usize);
    let (i1, j1) = ((i + 1).min(r.nx - 1), (j + 1).min(r.ny - 1));
    let (tx, ty) = (
        (fx - i as f64).clamp(0.0, 1.0),
        (fy - j as f64).clamp(0.0, 1.0),
    );
    let q = [r.get(i, j), r.get(i1, j), r.get(i, j1), r.get(i1, j1)].map(f64::from);
    if q.iter().all(|v| v.is_finite()) {
        let low = q[0] + (q[1] - q[0]) * tx;
        let high = q[2] + (q[3] - q[2]) * tx;
        return Some(low + (high - low) * ty);
    }
    let near = r.get(
        (fx + 0.5).floor().clamp(0.0, (r.nx - 1) as f64) as usize,
        (fy + 0.5).floor().clamp(0.0, (r.ny - 1) as f64) as usize,
    ) as f64;
    near.is_finite().then_some(near)
}

/// The highest value of each `k` × `k` block (NaN: none).
fn pool(r: &Raster, k: usize) -> Raster {
    let (nx, ny) = (r.nx.div_ceil(k), r.ny.div_ceil(k));
    let mut out = Raster::nan(r.x0, r.y0, r.cell * k as f32, nx, ny);
    for j in 0..r.ny {
        for i in 0..r.nx {
            let v = r.get(i, j);
            let o = out.get(i / k, j / k);
            if v.is_finite() && !(o >= v) {
                out.set(i / k, j / k, v);
            }
        }
    }
    out
}

/// The formal errors of a plan fit to the apex `pairs` (of the TLS apices `t`): per axis
/// RMS/√(2n), heading RMS/√(2 Σ r²) with r the apices' distances from their mean (0, 0 for
/// fewer than three pairs).
fn pair_errors(t: &[Cell], pairs: &[(usize, usize, f64)], rmse: Option<f64>) -> (f64, f64) {
    let (Some(rmse), true) = (rmse, pairs.len() >= 3) else {
        return (0.0, 0.0);
    };
    let n = pairs.len() as f64;
    let (mx, my) = pairs.iter().fold((0.0, 0.0), |(x, y), q| {
        (x + t[q.0][0] / n, y + t[q.0][1] / n)
    });
    let spread: f64 = pairs
        .iter()
        .map(|q| (t[q.0][0] - mx).powi(2) + (t[q.0][1] - my).powi(2))
        .sum();
    let axis = rmse / std::f64::consts::SQRT_2;
    (axis / n.sqrt(), axis / spread.max(1e-9).sqrt())
}

/// TLS–aerial apex pairs under `fit`, one to one, nearest first, within `pair_m`, with
/// their plan distance.
fn pair(t: &[Cell], a: &[Cell], fit: &Fit, p: &CoregParams) -> Vec<(usize, usize, f64)> {
    let (sn, cs) = fit.heading.sin_cos();
    let mut near: Vec<(f64, usize, usize)> = Vec::new();
    for (i, s) in t.iter().enumerate() {
        let x = if fit.mirrored { -s[0] } else { s[0] };
        let q = [
            cs * x - sn * s[1] + fit.shift[0],
            sn * x + cs * s[1] + fit.shift[1],
        ];
        for (j, d) in a.iter().enumerate() {
            let dist = (d[0] - q[0]).hypot(d[1] - q[1]);
            if dist <= p.pair_m {
                near.push((dist, i, j));
            }
        }
    }
    crate::geometry::nearest_pairs(near, t.len(), a.len())
}

/// The height shift from the ground both clouds see under the plan motion: the densest
/// `ground_band_m` of the cell differences (aerial cells under a closed canopy hold no ground
/// and read high; they fall outside it), its median, the RMS within the band and the count.
fn height_shift(
    t: &Surfaces,
    a: &Surfaces,
    m: &PlanMotion,
    p: &CoregParams,
) -> Option<(f64, f64, usize)> {
    let mut d = Vec::new();
    for j in 0..t.low.ny {
        for i in 0..t.low.nx {
            let g = t.low.get(i, j);
            if !g.is_finite() {
                continue;
            }
            let (x, y) = t.low.center(i, j);
            let w = m.apply([
                x as f64 + t.origin[0],
                y as f64 + t.origin[1],
                g as f64 + t.origin[2],
            ]);
            let (u, v) = ((w[0] - a.origin[0]) as f32, (w[1] - a.origin[1]) as f32);
            let inside = u >= a.low.x0
                && v >= a.low.y0
                && u < a.low.x0 + a.low.nx as f32 * a.low.cell
                && v < a.low.y0 + a.low.ny as f32 * a.low.cell;
            if !inside {
                continue;
            }
            let (ai, aj) = a.low.index(u, v);
            let h = a.low.get(ai, aj);
            if h.is_finite() {
                d.push(h as f64 + a.origin[2] - w[2]);
            }
        }
    }
    if d.is_empty() {
        return None;
    }
    d.sort_by(f64::total_cmp);
    let band = p.ground_band_m;
    // The window of width `band` holding the most differences.
    let (mut best, mut lo) = ((0, 0), 0);
    for hi in 0..d.len() {
        while d[hi] - d[lo] > band {
            lo += 1;
        }
        if hi + 1 - lo > best.1 - best.0 {
            best = (lo, hi + 1);
        }
    }
    let inside = &d[best.0..best.1];
    let dz = inside[inside.len() / 2];
    let rmse = (inside.iter().map(|v| (v - dz).powi(2)).sum::<f64>() / inside.len() as f64).sqrt();
    Some((dz, rmse, inside.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stand of cone crowns on a gentle slope, as points (ground and crowns).
    fn stand() -> Vec<[f64; 3]> {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand::rngs::SmallRng::seed_from_u64(5);
        let crowns: Vec<[f64; 4]> = (0..40)
            .map(|_| {
                [
                    rng.random_range(0.0..40.0),
                    rng.random_range(0.0..40.0),
                    rng.random_range(8.0..30.0),
                    rng.random_range(1.5..3.5),
                ]
            })
            .collect();
        let mut pts = Vec::new();
        for i in 0..200 {
            for j in 0..200 {
                let (x, y) = (i as f64 * 0.2, j as f64 * 0.2);
                let ground = 0.05 * x;
                pts.push([x, y, ground]);
                let top = crowns
                    .iter()
                    .map(|c| c[2] - 3.0 * (x - c[0]).hypot(y - c[1]) / c[3] * 1.5)
                    .fold(0.0, f64::max);
                if top > 2.0 {
                    pts.push([x, y, ground + top]);
                    pts.push([x, y, ground + top - 0.2]);
                }
            }
        }
        pts
    }

    #[test]
    fn the_search_finds_a_turn_and_a_shift_and_tells_the_mirror() {
        let p = CoregParams::default();
        let f = FusionParams::default();
        let pts = stand();
        let tls = Cloud::from_world(&pts, 0);
        let m = PlanMotion {
            from: [20.0, 20.0],
            to: [500_004.0, 4_000_007.0],
            heading_deg: 137.0,
            mirrored: false,
            dz_m: 1200.0,
        };
        let moved: Vec<[f64; 3]> = pts.iter().map(|q| m.apply(*q)).collect();
        let aerial = Cloud::from_world(&moved, 0);
        let (found, r) = coregister(&tls, &aerial, &p, &f);
        let found = found.unwrap_or_else(|| panic!("{r:?}"));
        let check = |q: [f64; 3]| {
            let (a, b) = (found.apply(q), m.apply(q));
            (a[0] - b[0]).hypot(a[1] - b[1]).max((a[2] - b[2]).abs())
        };
        assert!(
            check([0.0, 0.0, 0.0]) < 0.1 && check([40.0, 40.0, 2.0]) < 0.1,
            "{r:?}"
        );
        // Mirrored, the same canopy matches only in the mirror branch: the QC says so.
        let flipped: Vec<[f64; 3]> = pts.iter().map(|q| [40.0 - q[0], q[1], q[2]]).collect();
        let (none, r) = coregister(&Cloud::from_world(&flipped, 0), &aerial, &p, &f);
        assert!(
            none.is_none() && r.reason.as_deref().unwrap().contains("mirrored"),
            "{r:?}"
        );
    }
}
