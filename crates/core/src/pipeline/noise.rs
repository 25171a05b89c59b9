//! Noise before ground: air points (birds, dust, multipath above the canopy) and low points
//! (below-ground returns of wet soil and water, mixed pixels) are taken out before any ground
//! filter sees them, because every ground filter trusts the lowest points.
//!
//! *Air noise*: points with no other point within max(`air_radius_m`, `air_spacing_factor` ×
//! the point spacing): isolated in the scan's own terms, dense TLS and sparse ALS alike.
//!
//! *Low noise*, in the spirit of the extended local minimum (PDAL `filters.elm`, LAStools
//! `lasnoise`) but robust to noise that is spread or clustered, not only isolated: the plot is
//! cut into columns; each column's floor is its lowest point with a dense band above it (stray
//! points spread through the depth below the ground cannot be it); a floor well below the
//! trimmed quadratic surface of its neighbours' floors (terrain bends within a few metres; a
//! plane's scatter on bumpy ground hid shallow clusters), while more of its points lie at the neighbours'
//! level than at its own, is a noise cluster, and the column takes the neighbours' level;
//! points further below the reference than `low_threshold_m` (plus the surface's scatter) are
//! low noise. A real pit keeps its floor (its points are at its own level, none at the
//! neighbours'), and so does a ravine (the window's rim is as low on two opposite sides and
//! its bed is a share of the column, not a few dozen points under a dense ground).
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::cloud::{Cloud, class};
use crate::geometry::raster::Raster;
use crate::params::check::Check;

/// Noise filters applied before the ground filter.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct NoiseParams {
    /// Remove air points at all.
    pub air: bool,
    /// Air points have no neighbour within this radius (m), or …
    pub air_radius_m: f64,
    /// … within this many point spacings, whichever is larger.
    pub air_spacing_factor: f64,
    /// Remove low points at all.
    pub low: bool,
    /// Column edge (m); at least two mean point spacings of the plot's footprint.
    pub low_cell_m: f64,
    /// A column's floor is its lowest point with this share of the column's points (at
    /// most `low_floor_band_max`) …
    pub low_floor_share: f64,
    /// … and at least `low_floor_rank` of them, within `low_threshold_m` above it.
    pub low_floor_rank: usize,
    /// Points further than this below the floor are low noise (m).
    pub low_threshold_m: f64,
    /// Columns within this many cells give the neighbour surface a floor is checked against.
    pub low_window_cells: usize,
    /// Points a column's floor band needs at most (count): dense columns hold thousands, and
    /// a floor needs a surface's worth of them, not a share that grows with the density.
    pub low_floor_band_max: usize,
    /// Floors within this of the neighbours' surface fit it (m, at least `low_threshold_m`):
    /// terrain bends within a window; the rest (branches, pits, noise) are trimmed one by one.
    pub low_surface_band_m: f64,
    /// A ravine's bed holds at least this share of its column's points at the neighbours'
    /// level (fraction): a noise cluster under dense ground holds a few per cent.
    pub low_ravine_bed_share: f64,
    /// Neighbour floors the surface needs to be a quadratic rather than a plane (count): six
    /// coefficients, and trimming to come.
    pub low_quadratic_min: usize,
    /// A sparse ground's floor: the lowest point with this many (count, itself included)
    /// within `low_threshold_m` above it. Ground seen at grazing range or thinned holds a few
    /// points per column under thousands of shrub and stem points, too few for the floor band.
    pub low_sparse_rank: usize,
    /// A column whose floor band is on shrubs takes the surface of its window's sparse floors
    /// where this share of them lie on it (fraction), its own among them and one a column
    /// whose reference passes through its sparse floor (the ground, grown column by column).
    pub low_sparse_agree: f64,
}

impl Default for NoiseParams {
    fn default() -> Self {
        NoiseParams {
            air: true,
            air_radius_m: 0.5,
            air_spacing_factor: 4.0,
            low: true,
            low_cell_m: 1.0,
            low_floor_share: 0.05,
            low_floor_rank: 1,
            low_threshold_m: 0.15,
            low_window_cells: 2,
            low_floor_band_max: 20,
            low_surface_band_m: 0.25,
            low_ravine_bed_share: 0.1,
            low_quadratic_min: 12,
            low_sparse_rank: 3,
            low_sparse_agree: 0.6,
        }
    }
}

impl NoiseParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("noise.air_radius_m", self.air_radius_m, 0.01, 50.0);
        c.range(
            "noise.air_spacing_factor",
            self.air_spacing_factor,
            0.0,
            50.0,
        );
        c.range("noise.low_cell_m", self.low_cell_m, 0.1, 50.0);
        c.range("noise.low_floor_share", self.low_floor_share, 0.0, 0.5);
        c.count("noise.low_floor_rank", self.low_floor_rank, 1, 1000);
        c.range("noise.low_threshold_m", self.low_threshold_m, 0.05, 10.0);
        c.count("noise.low_window_cells", self.low_window_cells, 1, 10);
        c.count(
            "noise.low_floor_band_max",
            self.low_floor_band_max,
            1,
            10_000,
        );
        c.holds(
            self.low_floor_rank <= self.low_floor_band_max,
            "noise.low_floor_rank must not exceed noise.low_floor_band_max",
        );
        c.range(
            "noise.low_surface_band_m",
            self.low_surface_band_m,
            0.0,
            10.0,
        );
        c.range(
            "noise.low_ravine_bed_share",
            self.low_ravine_bed_share,
            0.0,
            1.0,
        );
        c.count("noise.low_quadratic_min", self.low_quadratic_min, 6, 1000);
        c.count("noise.low_sparse_rank", self.low_sparse_rank, 1, 1000);
        c.range("noise.low_sparse_agree", self.low_sparse_agree, 0.0, 1.0);
    }
}

/// What the noise filters removed.
#[derive(Clone, Debug, Default, Serialize)]
pub struct NoiseMetrics {
    /// Air points removed (class 18).
    pub high_noise: usize,
    /// Low points removed (class 7).
    pub low_noise: usize,
    /// Air-point radius used (m).
    pub air_radius_used_m: f32,
    /// Column edge used for the low-noise floors (m).
    pub low_cell_used_m: f32,
    /// Columns whose floor was a noise cluster and took its neighbours' level.
    pub raised_floors: usize,
    /// Columns whose reference is a sparse ground under a dense floor band (shrubs, stems).
    pub sparse_floors: usize,
}

/// Splits off the noise: the kept cloud, and the removed points classified 7 (low) or 18
/// (air). `spacing` is the plot's point spacing (m), `density` its points per m² of plan (the
/// cloud's own over its extent when `None`).
pub fn split(
    cloud: Cloud,
    p: &NoiseParams,
    spacing: f32,
    density: Option<f64>,
) -> (Cloud, Cloud, NoiseMetrics) {
    let mut m = NoiseMetrics::default();
    let mut label = vec![class::NEVER; cloud.len()];
    if p.air {
        m.air_radius_used_m = (p.air_radius_m as f32).max(p.air_spacing_factor as f32 * spacing);
        let kept = crate::geometry::voxel::not_isolated(&cloud.xyz, m.air_radius_used_m, 1);
        for (l, k) in label.iter_mut().zip(kept) {
            if !k {
                *l = class::HIGH_NOISE;
            }
        }
    }
    if p.low {
        let (low, cell, raised, sparse) = low_points(&cloud, &label, p, density);
        m.low_cell_used_m = cell;
        m.raised_floors = raised;
        m.sparse_floors = sparse;
        for (l, is_low) in label.iter_mut().zip(low) {
            if is_low && *l == class::NEVER {
                *l = class::LOW_NOISE;
            }
        }
    }
    m.high_noise = label.iter().filter(|l| **l == class::HIGH_NOISE).count();
    m.low_noise = label.iter().filter(|l| **l == class::LOW_NOISE).count();
    if m.high_noise + m.low_noise == 0 {
        let empty = Cloud::with_origin(cloud.origin);
        return (cloud, empty, m);
    }
    let keep: Vec<bool> = label.iter().map(|l| *l == class::NEVER).collect();
    let mut noise = cloud.select(&keep.iter().map(|k| !k).collect::<Vec<_>>());
    noise.class = label
        .iter()
        .copied()
        .filter(|l| *l != class::NEVER)
        .collect();
    (cloud.select(&keep), noise, m)
}

/// Low points. Each column's floor (the point `low_floor_share` up its height order) is
/// checked against the surface of its neighbours' floors: a floor near that surface, or well
/// below it with more of its points at the neighbours' level (a noise cluster), leaves the
/// surface as the ground's reference; a floor well below with its points at its own level (a
/// pit) is its own reference. Points more than `low_threshold_m` plus twice the neighbours'
/// scatter about their surface below the reference are low. A column whose sparse floor (a
/// few points) lies under that reference, on one surface with most of its window's sparse
/// floors, takes that surface instead: sparse ground under dense shrubs. Returns the mask,
/// the column edge, the columns taken for noise clusters and those on a sparse ground.
fn low_points(
    cloud: &Cloud,
    label: &[u8],
    p: &NoiseParams,
    density: Option<f64>,
) -> (Vec<bool>, f32, usize, usize) {
    let Some((lo, hi)) = cloud.bounds() else {
        return (Vec::new(), 0.0, 0, 0);
    };
    let area = ((hi[0] - lo[0]) as f64 * (hi[1] - lo[1]) as f64).max(1.0);
    let density = density.unwrap_or(cloud.len() as f64 / area);
    let cell = p.low_cell_m.max(2.0 / density.sqrt()) as f32;
    let grid = Raster::covering([lo[0], lo[1]], [hi[0], hi[1]], cell);
    let columns = columns(cloud, label, &grid);
    let band = |col: &Vec<u32>| {
        ((p.low_floor_share * col.len() as f64).ceil() as usize)
            .clamp(p.low_floor_rank, p.low_floor_band_max)
    };
    let (floors, sparse): (Vec<Floor>, Vec<Floor>) = columns
        .par_iter()
        .map(|col| {
            let m = band(col);
            let [dense, sparse] = floors_of(cloud, col, [m, p.low_sparse_rank.min(m)], p);
            (dense, sparse)
        })
        .unzip();
    let nx = grid.nx;
    // Per column: the reference surface, its tolerance, and what replaced the column's own
    // floor.
    let mut refs: Vec<Option<(Surface, f64, Source)>> = (0..nx * grid.ny)
        .into_par_iter()
        .map(|c| reference(cloud, &columns, &floors, (nx, grid.ny), c, p))
        .collect();
    spread_sparse_ground(&mut refs, (&floors, &sparse), (nx, grid.ny), p);
    let count = |s: Source| refs.iter().flatten().filter(|r| r.2 == s).count();
    let (raised, on_sparse) = (count(Source::Neighbours), count(Source::Sparse));
    let low = cloud
        .xyz
        .par_iter()
        .map(|q| {
            let (i, j) = grid.index(q[0], q[1]);
            refs[j * nx + i]
                .is_some_and(|(s, tol, _)| (q[2] as f64) < s.z(q[0] as f64, q[1] as f64) - tol)
        })
        .collect();
    (low, cell, raised, on_sparse)
}

/// A column's floor (lowest point of its band), `None` for an empty column.
type Floor = Option<[f32; 3]>;

/// The plane of a window's sparse floors: the plane, its tolerance and the columns on it.
type SparsePlane = (Surface, f64, Vec<usize>);

/// What a column's reference surface is.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Source {
    /// Its neighbours' surface, through its own floor.
    Own,
    /// Its own floor, which its neighbours do not confirm: a pit, a ravine, a lone column.
    Alone,
    /// Its neighbours' surface, the floor a noise cluster under it.
    Neighbours,
    /// The surface of its window's sparse floors, under a dense band of shrubs or stems.
    Sparse,
}

/// A sparse ground under dense shrubs or stems, grown from the ground the floors found. A
/// column is *on the ground* where its floor and its sparse floor are one point and its
/// neighbours' surface passes through it; a column whose sparse floor lies under its
/// reference takes the surface of its window's sparse floors when that surface holds
/// `low_sparse_agree` of them, its own and a column on the ground among them; repeated until
/// no column joins. A noise layer (however flat its bottom) does not join: the floors found
/// the ground above it, never at its level.
fn spread_sparse_ground(
    refs: &mut [Option<(Surface, f64, Source)>],
    (floors, sparse): (&[Floor], &[Floor]),
    dims: (usize, usize),
    p: &NoiseParams,
) {
    let mut ground: Vec<bool> = (0..refs.len())
        .map(|c| {
            matches!(refs[c], Some((_, _, Source::Own)))
                && floors[c].is_some()
                && floors[c] == sparse[c]
        })
        .collect();
    let under = |c: usize| match (&refs[c], sparse[c]) {
        (Some((s, tol, _)), Some(f)) => (f[2] as f64) < s.z(f[0] as f64, f[1] as f64) - tol,
        _ => false,
    };
    let candidates: Vec<(usize, SparsePlane)> = (0..refs.len())
        .into_par_iter()
        .filter(|&c| under(c))
        .filter_map(|c| sparse_surface(sparse, dims, c, p).map(|s| (c, s)))
        .collect();
    let mut joined = true;
    while joined {
        joined = false;
        for (c, (surf, tol, kept)) in &candidates {
            if !ground[*c] && kept.iter().any(|k| ground[*k]) {
                ground[*c] = true;
                refs[*c] = Some((*surf, *tol, Source::Sparse));
                joined = true;
            }
        }
    }
}

/// The plane of the sparse floors around column `c` when it holds `low_sparse_agree` of
/// them and `c`'s own: the plane, its tolerance and the columns on it.
fn sparse_surface(
    sparse: &[Floor],
    dims: (usize, usize),
    c: usize,
    p: &NoiseParams,
) -> Option<SparsePlane> {
    let t = p.low_threshold_m;
    let f = sparse[c]?;
    let (near, _, ids) = neighbours(sparse, dims, c, p.low_window_cells as i64);
    let at = [f[0] as f64, f[1] as f64];
    // A plane: a quadratic bends over the window's rim enough to join a noise layer's bottom
    // to the ground beside it.
    let (surf, rms, kept) = robust_surface(&near, at, t, usize::MAX)?;
    let tol = t + 2.0 * rms;
    let agree = kept.len() as f64 >= p.low_sparse_agree * near.len() as f64 && kept.len() >= 3;
    (agree && (f[2] as f64 - surf.z(at[0], at[1])).abs() <= tol)
        .then(|| (surf, tol, kept.iter().map(|k| ids[*k]).collect()))
}

/// A column's floors for two band sizes `ms`: each the lowest point with `m - 1` more within
/// `low_threshold_m` above it: a surface sampled densely enough to be one (ground, or a noise
/// cluster the surface test sees), not stray points spread through the depth below the
/// ground. One sort of the column's lowest points serves both. `None` for an empty column.
fn floors_of(cloud: &Cloud, col: &[u32], ms: [usize; 2], p: &NoiseParams) -> [Floor; 2] {
    if col.is_empty() {
        return [None, None];
    }
    let ms = ms.map(|m| m.clamp(1, col.len()));
    let mut idx: Vec<u32> = col.to_vec();
    let z = |i: &u32| cloud.xyz[*i as usize][2];
    let band = p.low_threshold_m as f32;
    let find = |low: &[u32], m: usize| {
        (0..=low.len().saturating_sub(m)).find(|&i| z(&low[i + m - 1]) - z(&low[i]) <= band)
    };
    // The floors lie among the lowest few: sort those first, all only when one does not.
    let k = (8 * ms[0].max(ms[1]) + idx.len() / 20).min(idx.len());
    if k < idx.len() {
        idx.select_nth_unstable_by(k, |a, b| z(a).total_cmp(&z(b)));
    }
    idx[..k].sort_unstable_by(|a, b| z(a).total_cmp(&z(b)));
    let mut sorted = k;
    ms.map(|m| {
        let at = find(&idx[..k], m).unwrap_or_else(|| {
            if sorted < idx.len() {
                idx.sort_unstable_by(|a, b| z(a).total_cmp(&z(b)));
                sorted = idx.len();
            }
            find(&idx, m).unwrap_or(m - 1)
        });
        Some(cloud.xyz[idx[at] as usize])
    })
}

/// Column `c`'s reference: the surface of its neighbours' floors (with its tolerance, and
/// `true` when it replaced a noise cluster's floor), or its own floor; `None` without a floor.
fn reference(
    cloud: &Cloud,
    columns: &[Vec<u32>],
    floors: &[Option<[f32; 3]>],
    (nx, ny): (usize, usize),
    c: usize,
    p: &NoiseParams,
) -> Option<(Surface, f64, Source)> {
    let t = p.low_threshold_m;
    let f = floors[c]?;
    let (near, rim, _) = neighbours(floors, (nx, ny), c, p.low_window_cells as i64);
    let own = Surface::flat(f[2] as f64);
    // Terrain bends within a window: the surface keeps floors within a wider band.
    let Some((surf, rms, _)) = robust_surface(
        &near,
        [f[0] as f64, f[1] as f64],
        p.low_surface_band_m.max(t),
        p.low_quadratic_min,
    ) else {
        return Some((own, t, Source::Alone));
    };
    let tol = t + 2.0 * rms;
    let pred = surf.z(f[0] as f64, f[1] as f64);
    if (f[2] as f64) >= pred - tol {
        return Some((surf, tol, Source::Own));
    }
    // Well below the surface but as low as the window's rim on two opposite sides: a
    // ravine or a ditch running through keeps its own floor (a noise cluster is
    // smaller than the window).
    let opposite = low_on_opposite_sides(&rim, f[2] as f64 + t);
    let as_low = near.iter().filter(|q| q[2] <= f[2] as f64 + t).count();
    let (at_own, at_theirs) = levels(cloud, &columns[c], f, &surf, t, tol);
    // A ditch's bed is a share of its column; a noise cluster is a few dozen points
    // under a dense ground.
    if opposite && as_low >= 4 && at_own as f64 >= p.low_ravine_bed_share * at_theirs as f64 {
        return Some((own, t, Source::Alone));
    }
    // A floor well below its neighbours: noise if more of the column sits at their level.
    if at_theirs >= at_own.max(1) {
        Some((surf, tol, Source::Neighbours))
    } else {
        Some((own, t, Source::Alone))
    }
}

/// A neighbouring column's floor on the window's rim: its cell offset and height.
type RimFloor = (i64, i64, f64);

/// The floors of the columns within `w` cells of column `c` (not itself), those on the
/// window's rim, and the columns of the first.
fn neighbours(
    floors: &[Option<[f32; 3]>],
    (nx, ny): (usize, usize),
    c: usize,
    w: i64,
) -> (Vec<[f64; 3]>, Vec<RimFloor>, Vec<usize>) {
    let (i, j) = ((c % nx) as i64, (c / nx) as i64);
    let (mut near, mut rim, mut ids) = (Vec::new(), Vec::new(), Vec::new());
    for dj in -w..=w {
        for di in -w..=w {
            let (a, b) = (i + di, j + dj);
            if (di, dj) != (0, 0) && a >= 0 && b >= 0 && (a as usize) < nx && (b as usize) < ny {
                let k = b as usize * nx + a as usize;
                let Some(q) = floors[k] else {
                    continue;
                };
                near.push([q[0] as f64, q[1] as f64, q[2] as f64]);
                ids.push(k);
                if di.abs() == w || dj.abs() == w {
                    rim.push((di, dj, q[2] as f64));
                }
            }
        }
    }
    (near, rim, ids)
}

/// Whether rim floors at or below `z` lie on two opposite sides of the window (their
/// directions more than ~134° apart).
fn low_on_opposite_sides(rim: &[(i64, i64, f64)], z: f64) -> bool {
    let low_rim: Vec<(f64, f64)> = rim
        .iter()
        .filter(|r| r.2 <= z)
        .map(|r| (r.0 as f64, r.1 as f64))
        .collect();
    low_rim.iter().any(|a| {
        low_rim
            .iter()
            .any(|b| a.0 * b.0 + a.1 * b.1 < -0.7 * a.0.hypot(a.1) * b.0.hypot(b.1))
    })
}

/// How many of the column's points sit at its own floor's level (within `t`) and at the
/// neighbours' surface (within `tol`).
fn levels(
    cloud: &Cloud,
    col: &[u32],
    f: [f32; 3],
    surf: &Surface,
    t: f64,
    tol: f64,
) -> (usize, usize) {
    let (mut at_own, mut at_theirs) = (0, 0);
    for &k in col {
        let q = cloud.xyz[k as usize];
        at_own += usize::from(((q[2] - f[2]) as f64).abs() <= t);
        at_theirs += usize::from((q[2] as f64 - surf.z(q[0] as f64, q[1] as f64)).abs() <= tol);
    }
    (at_own, at_theirs)
}

/// Point indices of each column, row by row (points already labelled are left out).
fn columns(cloud: &Cloud, label: &[u8], grid: &Raster) -> Vec<Vec<u32>> {
    let mut cols: Vec<Vec<u32>> = vec![Vec::new(); grid.data.len()];
    for (k, (q, l)) in cloud.xyz.iter().zip(label).enumerate() {
        if *l == class::NEVER {
            let (i, j) = grid.index(q[0], q[1]);
            cols[j * grid.nx + i].push(k as u32);
        }
    }
    cols
}

/// The ground a column is checked against: z as a quadratic in x, y about `at` (a plane
/// when the neighbours are too few to bend it).
#[derive(Clone, Copy, Debug)]
struct Surface {
    at: [f64; 2],
    k: [f64; 6],
}

impl Surface {
    fn flat(z: f64) -> Surface {
        Surface {
            at: [0.0, 0.0],
            k: [z, 0.0, 0.0, 0.0, 0.0, 0.0],
        }
    }

    fn z(&self, x: f64, y: f64) -> f64 {
        let (u, v) = (x - self.at[0], y - self.at[1]);
        let k = &self.k;
        k[0] + k[1] * u + k[2] * v + k[3] * u * u + k[4] * u * v + k[5] * v * v
    }

    /// Least squares through `pts`: quadratic with at least `quadratic_min` points, else a
    /// plane; `None` with fewer than three.
    fn fit(pts: &[[f64; 3]], at: [f64; 2], quadratic_min: usize) -> Option<Surface> {
        if pts.len() >= quadratic_min {
            let mut a = nalgebra::SMatrix::<f64, 6, 6>::zeros();
            let mut r = nalgebra::SVector::<f64, 6>::zeros();
            for p in pts {
                let (u, v) = (p[0] - at[0], p[1] - at[1]);
                let j = nalgebra::SVector::<f64, 6>::from([1.0, u, v, u * u, u * v, v * v]);
                a += j * j.transpose();
                r += j * p[2];
            }
            if let Some(k) = a.cholesky().map(|c| c.solve(&r)) {
                return Some(Surface {
                    at,
                    k: [k[0], k[1], k[2], k[3], k[4], k[5]],
                });
            }
        }
        let pl = crate::geometry::lsq::plane_z(pts)?;
        Some(Surface {
            at: [0.0, 0.0],
            k: [pl[0], pl[1], pl[2], 0.0, 0.0, 0.0],
        })
    }
}

/// The surface most of `pts` agree on: fitted about `at`, then refitted without its worst
/// point while that point is off by more than `t` (a neighbour column without a ground return
/// has a branch for its floor, a pit or a noise cluster has one far below), and the RMS of the
/// kept points about it and their indices in `pts`; `None` with fewer than 3. A quadratic
/// from `quadratic_min` points.
fn robust_surface(
    pts: &[[f64; 3]],
    at: [f64; 2],
    t: f64,
    quadratic_min: usize,
) -> Option<(Surface, f64, Vec<usize>)> {
    let mut kept: Vec<[f64; 3]> = pts.to_vec();
    let mut which: Vec<usize> = (0..pts.len()).collect();
    let mut surf = Surface::fit(&kept, at, quadratic_min)?;
    while kept.len() > 3 {
        let (worst, r) = kept
            .iter()
            .enumerate()
            .map(|(k, p)| (k, (p[2] - surf.z(p[0], p[1])).abs()))
            .max_by(|a, b| a.1.total_cmp(&b.1))?;
        if r <= t {
            break;
        }
        kept.swap_remove(worst);
        which.swap_remove(worst);
        surf = Surface::fit(&kept, at, quadratic_min)?;
    }
    let rms = (kept
        .iter()
        .map(|p| (p[2] - surf.z(p[0], p[1])).powi(2))
        .sum::<f64>()
        / kept.len() as f64)
        .sqrt();
    Some((surf, rms, which))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 24 × 24 m slope sampled with 4 points per m² (grazing range, a thinned ground),
    /// under shrub thickets of thousands of points from 0.3 to 2.5 m, and open ground between
    /// them: the ground under the thickets stays (the floor band lies on the shrubs there),
    /// and a layer of low noise 0.2 to 2 m under the dense open ground goes.
    #[test]
    fn a_sparse_ground_under_shrubs_stays() {
        let z = |x: f64, y: f64| 0.2 * x - 0.05 * y;
        let thicket = |x: f64, y: f64| (x % 8.0) > 2.0 && (x % 8.0) < 6.5 && (y % 8.0) > 1.5;
        let mut pts = Vec::new();
        for i in 0..48 {
            for j in 0..48 {
                let (x, y) = (i as f64 * 0.5 + 0.13, j as f64 * 0.5 + 0.29);
                pts.push([x, y, z(x, y)]);
            }
        }
        let n_ground = pts.len();
        for k in 0..200_000u64 {
            let (x, y) = (
                (k * 7919 % 2400) as f64 / 100.0,
                (k * 104_729 % 2399) as f64 / 100.0,
            );
            if thicket(x, y) {
                pts.push([x, y, z(x, y) + 0.3 + (k % 23) as f64 * 0.1]);
            }
        }
        let cloud = Cloud::from_world(&pts, 0);
        let p = NoiseParams {
            air: false,
            ..Default::default()
        };
        let (kept, _, m) = split(cloud.clone(), &p, 0.05, None);
        let ground = (0..kept.len())
            .map(|i| kept.world(i))
            .filter(|w| (w[2] - z(w[0], w[1])).abs() < 1e-3)
            .count();
        assert!(
            ground + 10 >= n_ground,
            "{ground} of {n_ground} kept: {m:?}"
        );
        assert!(m.sparse_floors > 100, "{m:?}");
        // Without the sparse floors, the thickets' ground was low noise.
        let old = NoiseParams {
            low_sparse_rank: 1000,
            ..p.clone()
        };
        let (kept, _, _) = split(cloud, &old, 0.05, None);
        assert!(
            kept.len() + 300 < pts.len(),
            "the test's thickets hide no ground"
        );
    }

    /// A 20 × 20 m sloped plane sampled at 5 cm, with stray points and a cluster below it.
    #[test]
    fn stray_and_clustered_low_points_go_and_a_pit_stays() {
        let z = |x: f64, y: f64| {
            0.3 * x + 0.1 * y
                - if (x - 15.0).hypot(y - 15.0) < 1.0 {
                    0.8
                } else {
                    0.0
                }
        };
        let mut pts = Vec::new();
        for i in 0..400 {
            for j in 0..400 {
                let (x, y) = (i as f64 * 0.05, j as f64 * 0.05);
                pts.push([x, y, z(x, y)]);
            }
        }
        let n_ground = pts.len();
        // Stray low points everywhere, and a dense cluster 1.5 m down at (5, 5).
        for k in 0..2000 {
            let (x, y) = ((k * 37 % 400) as f64 * 0.05, (k * 91 % 400) as f64 * 0.05);
            pts.push([x, y, z(x, y) - 0.8 - (k % 13) as f64 * 0.1]);
        }
        for k in 0..196 {
            let (x, y) = (5.1 + (k % 14) as f64 * 0.02, 5.1 + (k / 14) as f64 * 0.02);
            pts.push([x, y, z(x, y) - 1.5]);
        }
        let cloud = Cloud::from_world(&pts, 0);
        let (kept, noise, m) = split(
            cloud,
            &NoiseParams {
                air: false,
                ..Default::default()
            },
            0.05,
            None,
        );
        // Every stray point and the cluster go, but for strays beside the pit's rim, where
        // "0.8 m below the rim" is the pit's own floor.
        let rim = |w: &[f64; 3]| ((w[0] - 15.0).hypot(w[1] - 15.0) - 1.0).abs() < 2.0;
        let left = (0..kept.len())
            .map(|i| kept.world(i))
            .filter(|w| w[2] < z(w[0], w[1]) - 0.01)
            .filter(|w| !rim(w))
            .count();
        assert_eq!(left, 0, "{m:?}");
        assert!(m.low_noise > 2180 && m.low_noise <= 2196, "{m:?}");
        assert!(noise.class.iter().all(|c| *c == class::LOW_NOISE));
        let is_ground = |w: &[f64; 3]| w[2] >= z(w[0], w[1]) - 0.01;
        let in_pit = |w: &[f64; 3]| (w[0] - 15.0).hypot(w[1] - 15.0) < 0.9;
        let ground: Vec<[f64; 3]> = (0..kept.len())
            .map(|i| kept.world(i))
            .filter(is_ground)
            .collect();
        assert!(
            ground.len() + 5 >= n_ground,
            "{} of {n_ground} ground points kept",
            ground.len()
        );
        let pit = pts[..n_ground].iter().filter(|w| in_pit(w)).count();
        // (≥: a few f32-rounded neighbours of the rim count in.)
        assert!(
            ground.iter().filter(|w| in_pit(w)).count() >= pit,
            "the pit stays"
        );
    }
}
