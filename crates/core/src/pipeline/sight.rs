//! Lines of sight from the scanner stations: was the space just above a tree's measured top
//! in a scanner's view? From below, a tall crown hides its own top: the highest point the scan
//! holds is then where the view ended, not where the tree does, and nothing in the tree's
//! points says so. A top counts as seen only when, from some station, the line to a probe
//! point on the tree's axis `probe_m` (and twice that) above the measured top crosses at most
//! `max_blocking` occupied voxels, and the probe's own voxel holds no point: had the tree gone
//! on there, that scanner would have hit it. A top its own crown hid from every station is
//! flagged `top_unseen`: its height is a lower bound (the height–diameter model may replace
//! it, the fusion takes the aerial apex). A top hidden by other trees' crowns is flagged
//! `top_hidden`, not taken for a lower bound: under a neighbour's crown a suppressed tree's top
//! is most often the one the scan has, and a model fitted on the canopy trees would make it
//! taller than it is.
//!
//! The stations: the plot's `scanner_positions`, else the origins of scans registered from
//! their own scanner frames, else — for each static scan — where its stems' visible arcs face
//! (each stem is seen from one side; the lines through the stems along those sides meet at
//! the scanner). A scan whose stems are seen all round (several stations merged into one
//! file) and a handheld walk place none: candidate stations on a grid over the plot then
//! stand in for them, and a top none of them sees is flagged `top_hidden` — in doubt, not a
//! lower bound, since no scanner need have stood there.
//! Listing the positions (a handheld trajectory, sampled every few metres, stands in for its
//! stations) gives the full test. Seen from above (UAV, airborne) the tops are not tested.
use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use crate::cloud::Cloud;
use crate::geometry::raster::Raster;
use crate::geometry::voxel::VoxelKey;
use crate::params::check::Check;
use crate::pipeline::dbh::Stem;

/// The top visibility test (`params.height.sight`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct SightParams {
    /// Test whether each tree's top was in view (default true).
    pub enabled: bool,
    /// The scanner stood this high above the ground at its station (m; default 1.5).
    pub instrument_height_m: f64,
    /// Edge of the occupancy voxels the lines are traced through (m; default 0.3).
    pub voxel_m: f64,
    /// Points lower than this above the ground do not occlude (m; default 0.5: the lines
    /// start above the ground the scanner stood on).
    pub occluder_min_m: f64,
    /// The probes stand this far and twice this far above the measured top, on the tree's
    /// axis (m; default 1).
    pub probe_m: f64,
    /// A hidden top under a canopy model standing more than this above its upper probe was
    /// hidden by that canopy (`top_hidden`), not by its own crown (m; default 1).
    pub overtopped_m: f64,
    /// A line crossing more occupied voxels than this is blocked (default 2: a line through a
    /// leaf or two would still have reached the top).
    pub max_blocking: usize,
    /// The last stretch of a line before its probe is not tested (m; default 0.5): it passes
    /// the measured top's own points.
    pub end_clearance_m: f64,
    /// A stem's breast-height points face one station when their mean direction from its
    /// centre has at least this length (default 0.4; a half circle seen gives 0.64, a full
    /// one 0).
    pub min_resultant: f64,
    /// Stems facing one station needed to place it (default 5).
    pub min_stems: usize,
    /// The placed station is kept when the stems' bearings miss it by at most this (degrees,
    /// median; default 12): a scan from several stations points nowhere.
    pub max_bearing_deg: f64,
    /// With no station known or placed (a ground-based scan merged from several stations, a
    /// handheld walk), candidate stations stand on a grid this fine over the stems' extent,
    /// and a top none of them sees is flagged `top_hidden`, in doubt but no lower bound (m;
    /// default 3; 0 tests no top then). A finer grid flags fewer tops: more candidates, more
    /// chances of a view no real station had.
    pub anywhere_m: f64,
}

impl Default for SightParams {
    fn default() -> Self {
        SightParams {
            enabled: true,
            instrument_height_m: 1.5,
            voxel_m: 0.3,
            occluder_min_m: 0.5,
            probe_m: 1.0,
            overtopped_m: 1.0,
            max_blocking: 2,
            end_clearance_m: 0.5,
            min_resultant: 0.4,
            min_stems: 5,
            max_bearing_deg: 12.0,
            anywhere_m: 3.0,
        }
    }
}

impl SightParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        let k = |f: &str| format!("height.sight.{f}");
        c.range(
            &k("instrument_height_m"),
            self.instrument_height_m,
            0.0,
            10.0,
        );
        c.range(&k("voxel_m"), self.voxel_m, 0.05, 2.0);
        c.range(&k("occluder_min_m"), self.occluder_min_m, 0.0, 10.0);
        c.range(&k("probe_m"), self.probe_m, 0.1, 10.0);
        c.range(&k("overtopped_m"), self.overtopped_m, 0.0, 50.0);
        c.count(&k("max_blocking"), self.max_blocking, 0, 1000);
        c.range(&k("end_clearance_m"), self.end_clearance_m, 0.0, 5.0);
        c.range(&k("min_resultant"), self.min_resultant, 0.0, 1.0);
        c.count(&k("min_stems"), self.min_stems, 2, 100_000);
        c.range(&k("max_bearing_deg"), self.max_bearing_deg, 0.1, 90.0);
        if self.anywhere_m != 0.0 {
            c.range(&k("anywhere_m"), self.anywhere_m, 0.5, 50.0);
        }
    }
}

/// Where the stations of a test came from.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum StationSource {
    /// The plot's `scanner_positions`.
    Given,
    /// The registered scans' origins.
    Registration,
    /// Where the stems' visible arcs face, one station per static scan.
    StemArcs,
    /// None known or placed (a ground-based scan merged from several stations, a walk):
    /// candidates every `anywhere_m` over the stems' extent; a top none of them sees is
    /// flagged `top_hidden` (in doubt, not a lower bound).
    Anywhere,
    /// None known, seen from above: the tops were not tested.
    #[default]
    Unknown,
}

/// The stations a test runs from (local plan coordinates, m) and where they came from.
#[derive(Clone, Debug, Default)]
pub struct Stations {
    /// Each station's position (local m).
    pub xy: Vec<[f64; 2]>,
    /// Where they came from.
    pub source: StationSource,
}

/// The stations of the scans in `cloud`, one per scan whose stems face one place: for each
/// scan, the least-squares meeting point of the lines from each stem's centre along the mean
/// direction of that scan's breast-height points. Several scans uploaded already in one frame
/// (their files' origins are no stations) are each a single static scan; a scan whose stems
/// are seen all round (stations merged into one file, a handheld walk) places none.
pub fn from_arcs(
    cloud: &Cloud,
    stems: &[Stem],
    members: &[Vec<u32>],
    hag: &[f32],
    p: &SightParams,
) -> Vec<[f64; 2]> {
    let mut scans = vec![false; usize::from(u16::MAX) + 1];
    for &i in members.iter().flatten() {
        scans[usize::from(cloud.scan[i as usize])] = true;
    }
    (0..=u16::MAX)
        .filter(|&k| scans[usize::from(k)])
        .filter_map(|scan| {
            let bearings: Vec<([f64; 2], [f64; 2])> = stems
                .iter()
                .zip(members)
                .filter_map(|(s, ids)| facing(cloud, s, ids, hag, scan, p))
                .collect();
            placed(&bearings, p)
        })
        .collect()
}

/// Candidate stations every `anywhere_m` over the stems' extent (local plan m), none within
/// half a metre of a stem's surface: where a scanner could have stood.
pub fn anywhere(stems: &[Stem], p: &SightParams) -> Vec<[f64; 2]> {
    let step = p.anywhere_m;
    if step <= 0.0 {
        return Vec::new();
    }
    let Some((lo, hi)) = stems.iter().map(|s| [s.dbh.x, s.dbh.y]).fold(None, |b, c| {
        let (lo, hi): ([f64; 2], [f64; 2]) = b.unwrap_or((c, c));
        Some((
            [lo[0].min(c[0]), lo[1].min(c[1])],
            [hi[0].max(c[0]), hi[1].max(c[1])],
        ))
    }) else {
        return Vec::new();
    };
    let (nx, ny) = (
        ((hi[0] - lo[0]) / step).floor() as usize + 1,
        ((hi[1] - lo[1]) / step).floor() as usize + 1,
    );
    (0..nx * ny)
        .map(|k| {
            [
                lo[0] + (k % nx) as f64 * step,
                lo[1] + (k / nx) as f64 * step,
            ]
        })
        .filter(|q| {
            stems
                .iter()
                .all(|s| (q[0] - s.dbh.x).hypot(q[1] - s.dbh.y) > s.dbh.diameter_cm / 200.0 + 0.5)
        })
        .collect()
}

/// The meeting point of one scan's stem bearings; `None` when too few stems face one way or
/// their bearings miss the point.
fn placed(bearings: &[([f64; 2], [f64; 2])], p: &SightParams) -> Option<[f64; 2]> {
    if bearings.len() < p.min_stems {
        return None;
    }
    let mut used = bearings.to_vec();
    let mut at = meeting_point(&used)?;
    for _ in 0..2 {
        let miss: Vec<f64> = bearings.iter().map(|b| miss_deg(b, at)).collect();
        let cut = (3.0 * crate::geometry::median(&miss)?).max(p.max_bearing_deg);
        used = bearings
            .iter()
            .zip(&miss)
            .filter(|(_, m)| **m <= cut)
            .map(|(b, _)| *b)
            .collect();
        if used.len() < p.min_stems {
            return None;
        }
        at = meeting_point(&used)?;
    }
    let miss: Vec<f64> = used.iter().map(|b| miss_deg(b, at)).collect();
    (crate::geometry::median(&miss)? <= p.max_bearing_deg).then_some(at)
}

/// A stem's centre and the unit direction the breast-height points of `scan` lie in from it,
/// when they lie to one side.
fn facing(
    cloud: &Cloud,
    s: &Stem,
    ids: &[u32],
    hag: &[f32],
    scan: u16,
    p: &SightParams,
) -> Option<([f64; 2], [f64; 2])> {
    let c = [s.dbh.x, s.dbh.y];
    let reach = s.dbh.diameter_cm / 100.0 * 0.75 + 0.05;
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for &i in ids.iter().filter(|&&i| cloud.scan[i as usize] == scan) {
        let h = hag[i as usize] as f64;
        if (h - s.dbh.height_m).abs() > 0.3 {
            continue;
        }
        let q = cloud.xyz[i as usize];
        let (dx, dy) = (q[0] as f64 - c[0], q[1] as f64 - c[1]);
        let d = dx.hypot(dy);
        if d > 1e-6 && d <= reach {
            sx += dx / d;
            sy += dy / d;
            n += 1;
        }
    }
    let r = sx.hypot(sy) / n.max(1) as f64;
    (n >= 10 && r >= p.min_resultant).then(|| (c, [sx / (r * n as f64), sy / (r * n as f64)]))
}

/// The point nearest, in least squares, to every line (centre, direction).
fn meeting_point(lines: &[([f64; 2], [f64; 2])]) -> Option<[f64; 2]> {
    let (mut a, mut b) = ([[0.0; 2]; 2], [0.0; 2]);
    for (c, u) in lines {
        // I − u uᵀ projects onto the line's normal.
        let m = [
            [1.0 - u[0] * u[0], -u[0] * u[1]],
            [-u[0] * u[1], 1.0 - u[1] * u[1]],
        ];
        for r in 0..2 {
            for k in 0..2 {
                a[r][k] += m[r][k];
            }
            b[r] += m[r][0] * c[0] + m[r][1] * c[1];
        }
    }
    let det = a[0][0] * a[1][1] - a[0][1] * a[1][0];
    (det.abs() > 1e-9).then(|| {
        [
            (b[0] * a[1][1] - b[1] * a[0][1]) / det,
            (a[0][0] * b[1] - a[1][0] * b[0]) / det,
        ]
    })
}

/// How far (degrees) a stem's bearing misses `at` (180 when `at` lies behind it).
fn miss_deg((c, u): &([f64; 2], [f64; 2]), at: [f64; 2]) -> f64 {
    let (dx, dy) = (at[0] - c[0], at[1] - c[1]);
    let d = dx.hypot(dy);
    if d < 1e-9 {
        return 0.0;
    }
    ((dx * u[0] + dy * u[1]) / d)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// One line to test: from a station to a probe.
struct Line {
    from: [f64; 3],
    to: [f64; 3],
}

/// What a station saw of the space above a tree's top.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum View {
    /// Some station had both probes in view: the top is where the scan has it.
    Seen,
    /// Every line was cut, mostly by the tree's own points (or points no tree was given):
    /// its crown hid its top, which may stand higher.
    HiddenByItself,
    /// Every line was cut, mostly by other trees' points (a suppressed tree under a
    /// neighbour's crown, or a top behind one).
    HiddenByOthers,
}

/// Owner of a voxel's points: no tree yet, one tree, or several.
const NOBODY: u32 = u32::MAX;
const SEVERAL: u32 = u32::MAX - 1;

/// For each tree's probes (local points, two per tree, `None` for a tree not tested), what
/// the stations saw of them: the lines' voxels are collected first, then the cloud is read
/// once to mark which of them hold a point and whose (`members`, one list per tree).
pub fn probes_seen(
    cloud: &Cloud,
    hag: &[f32],
    dtm: &Raster,
    members: &[Vec<u32>],
    stations: &[[f64; 2]],
    probes: &[Option<[[f64; 3]; 2]>],
    p: &SightParams,
) -> Vec<Option<View>> {
    let ground = |q: [f64; 2]| {
        let v = dtm.sample(q[0] as f32, q[1] as f32);
        v.is_finite().then_some(v as f64)
    };
    let from: Vec<[f64; 3]> = stations
        .iter()
        .filter_map(|s| Some([s[0], s[1], ground(*s)? + p.instrument_height_m]))
        .collect();
    if from.is_empty() {
        return vec![None; probes.len()];
    }
    // Each tree's lines as voxel lists, the probe's voxel last: both probes from every
    // station.
    let paths: Vec<Option<Vec<Vec<VoxelKey>>>> = probes
        .iter()
        .map(|pr| {
            pr.map(|pair| {
                pair.iter()
                    .flat_map(|to| from.iter().map(move |f| Line { from: *f, to: *to }))
                    .map(|l| voxels(&l, p))
                    .collect()
            })
        })
        .collect();
    let mut cells: HashMap<VoxelKey, (bool, u32)> = HashMap::new();
    for k in paths.iter().flatten().flatten().flatten() {
        cells.insert(*k, (false, NOBODY));
    }
    for (i, q) in cloud.xyz.iter().enumerate() {
        if (hag[i] as f64) >= p.occluder_min_m
            && let Some(c) = cells.get_mut(&VoxelKey::of_f32(q, p.voxel_m))
        {
            c.0 = true;
        }
    }
    for (tree, ids) in members.iter().enumerate() {
        for &i in ids {
            if let Some(c) = cells.get_mut(&VoxelKey::of_f32(&cloud.xyz[i as usize], p.voxel_m)) {
                c.1 = match c.1 {
                    NOBODY => tree as u32,
                    o if o == tree as u32 => o,
                    _ => SEVERAL,
                };
            }
        }
    }
    let n = from.len();
    paths
        .iter()
        .enumerate()
        .map(|(tree, path)| Some(view(path.as_ref()?, n, tree as u32, &cells, p)))
        .collect()
}

/// The view of one tree's probes along its lines (`n` stations per probe).
fn view(
    lines: &[Vec<VoxelKey>],
    n: usize,
    tree: u32,
    cells: &HashMap<VoxelKey, (bool, u32)>,
    p: &SightParams,
) -> View {
    let hit = |k: &VoxelKey| cells.get(k).is_some_and(|c| c.0);
    // Per line: whether it reached its probe, and its blocking voxels (own, others').
    let judged: Vec<(bool, usize, usize)> = lines
        .iter()
        .map(|line| {
            let Some((probe, rest)) = line.split_last() else {
                return (false, 0, 0);
            };
            let blocking: Vec<&VoxelKey> = rest.iter().filter(|k| hit(k)).collect();
            // Points no tree was given (crown the segmentation left unassigned) count as
            // the tree's own: only another tree's points are another crown.
            let own = blocking
                .iter()
                .filter(|k| matches!(cells[**k].1, NOBODY) || cells[**k].1 == tree)
                .count();
            let clear = !hit(probe) && blocking.len() <= p.max_blocking;
            (clear, own, blocking.len() - own)
        })
        .collect();
    if judged.chunks(n).all(|per| per.iter().any(|l| l.0)) {
        return View::Seen;
    }
    // Judged by the least blocked line: what stood in the best view.
    let best = judged
        .iter()
        .filter(|l| !l.0)
        .min_by_key(|l| l.1 + l.2)
        .copied()
        .unwrap_or_default();
    if best.1 >= best.2 {
        View::HiddenByItself
    } else {
        View::HiddenByOthers
    }
}

/// The distinct voxels a line crosses, from its station (the first metre left out: the
/// scanner's own tripod) to `end_clearance_m` before its probe, then the probe's voxel.
fn voxels(l: &Line, p: &SightParams) -> Vec<VoxelKey> {
    let d = [
        l.to[0] - l.from[0],
        l.to[1] - l.from[1],
        l.to[2] - l.from[2],
    ];
    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let step = p.voxel_m / 3.0;
    let mut out: Vec<VoxelKey> = Vec::new();
    let mut s = 1.0;
    while s < len - p.end_clearance_m {
        let t = s / len;
        let k = VoxelKey::of(
            [
                l.from[0] + d[0] * t,
                l.from[1] + d[1] * t,
                l.from[2] + d[2] * t,
            ],
            p.voxel_m,
        );
        if out.last() != Some(&k) {
            out.push(k);
        }
        s += step;
    }
    out.sort_unstable_by_key(|k| k.0);
    out.dedup();
    out.push(VoxelKey::of(l.to, p.voxel_m));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_from_stems_facing_a_station_meet_there() {
        let at: [f64; 2] = [3.0, -2.0];
        let lines: Vec<([f64; 2], [f64; 2])> = [[10.0, 0.0], [0.0, 9.0], [-7.0, -7.0]]
            .iter()
            .map(|c| {
                let (dx, dy) = (at[0] - c[0], at[1] - c[1]);
                let d = dx.hypot(dy);
                (*c, [dx / d, dy / d])
            })
            .collect();
        let m = meeting_point(&lines).unwrap();
        assert!(
            (m[0] - at[0]).abs() < 1e-9 && (m[1] - at[1]).abs() < 1e-9,
            "{m:?}"
        );
        assert!(lines.iter().all(|l| miss_deg(l, m) < 1e-6));
        // Behind a stem, its bearing misses by most of a half-turn.
        assert!(miss_deg(&lines[0], [20.0, 0.0]) > 150.0);
    }
}
