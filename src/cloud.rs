//! The one point-cloud type every stage shares.
//!
//! Coordinates are stored as `f32` offsets from an `f64` origin. The origin is the data's
//! minimum corner floored to whole metres, so a cloud translated by whole kilometres yields
//! bit-identical local coordinates, and f32 keeps ~10 µm resolution over a 1 km plot.

#[derive(Clone, Debug, Default)]
pub struct Cloud {
    /// World coordinates of the local frame's zero (m).
    pub origin: [f64; 3],
    /// Local coordinates (m), `world = origin + xyz`.
    pub xyz: Vec<[f32; 3]>,
    /// Source scan index per point (0 for single-scan plots).
    pub scan: Vec<u16>,
    /// ASPRS classification per point as read (0 = never classified; 2 = ground, 7 = low
    /// noise, 18 = high noise): what the input says, used by `ground.source = "input"`.
    pub class: Vec<u8>,
}

/// ASPRS LAS classification codes the service reads and writes.
pub mod class {
    /// Created, never classified.
    pub const NEVER: u8 = 0;
    /// Unclassified.
    pub const UNCLASSIFIED: u8 = 1;
    pub const GROUND: u8 = 2;
    pub const LOW_VEGETATION: u8 = 3;
    pub const MEDIUM_VEGETATION: u8 = 4;
    pub const HIGH_VEGETATION: u8 = 5;
    /// Low point (noise).
    pub const LOW_NOISE: u8 = 7;
    pub const WATER: u8 = 9;
    /// High noise (air points).
    pub const HIGH_NOISE: u8 = 18;
}

impl Cloud {
    /// Builds a cloud from world coordinates, choosing the origin from their bounds.
    pub fn from_world(points: &[[f64; 3]], scan: u16) -> Cloud {
        let origin = floor_min(points.iter().copied());
        let xyz = points.iter().map(|p| local(p, &origin)).collect();
        Cloud {
            origin,
            xyz,
            scan: vec![scan; points.len()],
            class: vec![class::NEVER; points.len()],
        }
    }

    pub(crate) fn with_origin(origin: [f64; 3]) -> Cloud {
        Cloud {
            origin,
            ..Default::default()
        }
    }

    pub fn len(&self) -> usize {
        self.xyz.len()
    }

    pub fn is_empty(&self) -> bool {
        self.xyz.is_empty()
    }

    pub(crate) fn push_world(&mut self, p: [f64; 3], scan: u16, class: u8) {
        self.xyz.push(local(&p, &self.origin));
        self.scan.push(scan);
        self.class.push(class);
    }

    /// Appends point `i` of `other` (same origin).
    pub(crate) fn push_from(&mut self, other: &Cloud, i: usize) {
        self.xyz.push(other.xyz[i]);
        self.scan.push(other.scan[i]);
        self.class.push(other.class[i]);
    }

    /// The points at `ids`, as a cloud of their own (same origin).
    pub(crate) fn subset(&self, ids: &[u32]) -> Cloud {
        let mut c = Cloud::with_origin(self.origin);
        c.xyz = ids.iter().map(|&i| self.xyz[i as usize]).collect();
        c.scan = ids.iter().map(|&i| self.scan[i as usize]).collect();
        c.class = ids.iter().map(|&i| self.class[i as usize]).collect();
        c
    }

    /// Keeps the points whose mask entry is true.
    pub(crate) fn select(&self, keep: &[bool]) -> Cloud {
        let n = keep.iter().filter(|k| **k).count();
        let mut out = Cloud::with_origin(self.origin);
        out.xyz.reserve_exact(n);
        out.scan.reserve_exact(n);
        out.class.reserve_exact(n);
        for (i, _) in keep.iter().enumerate().filter(|(_, k)| **k) {
            out.push_from(self, i);
        }
        out
    }

    /// Appends another cloud, re-expressing its points in this cloud's frame.
    pub fn append(&mut self, other: &Cloud) {
        let d = [
            other.origin[0] - self.origin[0],
            other.origin[1] - self.origin[1],
            other.origin[2] - self.origin[2],
        ];
        for (p, s) in other.xyz.iter().zip(&other.scan) {
            self.xyz.push([
                (p[0] as f64 + d[0]) as f32,
                (p[1] as f64 + d[1]) as f32,
                (p[2] as f64 + d[2]) as f32,
            ]);
            self.scan.push(*s);
        }
        self.class.extend_from_slice(&other.class);
    }

    pub fn world(&self, i: usize) -> [f64; 3] {
        let p = self.xyz[i];
        [
            self.origin[0] + p[0] as f64,
            self.origin[1] + p[1] as f64,
            self.origin[2] + p[2] as f64,
        ]
    }

    /// Local bounds `(min, max)`; `None` for an empty cloud.
    pub fn bounds(&self) -> Option<([f32; 3], [f32; 3])> {
        let first = *self.xyz.first()?;
        let mut lo = first;
        let mut hi = first;
        for p in &self.xyz {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        Some((lo, hi))
    }
}

fn local(p: &[f64; 3], o: &[f64; 3]) -> [f32; 3] {
    [
        (p[0] - o[0]) as f32,
        (p[1] - o[1]) as f32,
        (p[2] - o[2]) as f32,
    ]
}

/// Per-axis minimum floored to whole metres (0 for an empty input).
pub(crate) fn floor_min(points: impl Iterator<Item = [f64; 3]>) -> [f64; 3] {
    let mut lo = [f64::INFINITY; 3];
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
        }
    }
    lo.map(|v| if v.is_finite() { v.floor() } else { 0.0 })
}
