//! The one point-cloud type every stage shares.
//!
//! Coordinates are stored as `f32` offsets from an `f64` origin. The origin is the data's
//! minimum corner floored to whole metres, so a cloud translated by whole kilometres yields
//! bit-identical local coordinates, and f32 keeps ~10 µm resolution over a 1 km plot.

#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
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
    /// Intensity, GPS time and colour as read, carried to the LAS outputs.
    pub attrs: Attrs,
}

/// Per-point attributes the pipeline does not use but carries from the input to the LAS
/// outputs, so a user's intensity, time stamps and colours survive processing. Each column is
/// either empty (the input had none) or holds one value per point of its cloud.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Attrs {
    /// Return strength as recorded (LAS `intensity`).
    pub intensity: Vec<u16>,
    /// Time stamp per point (LAS `gps_time`, s).
    pub gps_time: Vec<f64>,
    /// Colour, 16 bits per channel (LAS red, green, blue).
    pub rgb: Vec<[u16; 3]>,
}

impl Attrs {
    /// Empties the columns that carry nothing: an intensity of all zeros is the LAS default,
    /// not a measurement (and costs 2 bytes a point through every stage).
    pub fn drop_blank(&mut self) {
        if self.intensity.iter().all(|v| *v == 0) {
            self.intensity = Vec::new();
        }
        if self.gps_time.iter().all(|v| *v == 0.0) {
            self.gps_time = Vec::new();
        }
        if self.rgb.iter().all(|v| *v == [0; 3]) {
            self.rgb = Vec::new();
        }
    }

    fn push_from(&mut self, other: &Attrs, i: usize) {
        if let Some(v) = other.intensity.get(i) {
            self.intensity.push(*v);
        }
        if let Some(v) = other.gps_time.get(i) {
            self.gps_time.push(*v);
        }
        if let Some(v) = other.rgb.get(i) {
            self.rgb.push(*v);
        }
    }

    /// The values at `ids` (the columns `self` carries).
    fn gather(&self, ids: impl Iterator<Item = usize> + Clone) -> Attrs {
        fn pick<T: Copy>(col: &[T], ids: impl Iterator<Item = usize>) -> Vec<T> {
            if col.is_empty() {
                Vec::new()
            } else {
                ids.map(|i| col[i]).collect()
            }
        }
        Attrs {
            intensity: pick(&self.intensity, ids.clone()),
            gps_time: pick(&self.gps_time, ids.clone()),
            rgb: pick(&self.rgb, ids),
        }
    }

    /// One value standing for the points `ids` merged into one (a voxel's centroid): mean
    /// intensity and colour, earliest time.
    pub(crate) fn push_merged(&mut self, other: &Attrs, ids: impl Iterator<Item = usize> + Clone) {
        let n = ids.clone().count().max(1) as u64;
        if !other.intensity.is_empty() {
            let sum: u64 = ids.clone().map(|i| u64::from(other.intensity[i])).sum();
            self.intensity.push((sum / n) as u16);
        }
        if !other.gps_time.is_empty() {
            let first = ids
                .clone()
                .map(|i| other.gps_time[i])
                .fold(f64::INFINITY, f64::min);
            self.gps_time.push(first);
        }
        if !other.rgb.is_empty() {
            let mut sum = [0u64; 3];
            for i in ids {
                for (s, v) in sum.iter_mut().zip(other.rgb[i]) {
                    *s += u64::from(v);
                }
            }
            self.rgb.push(sum.map(|s| (s / n) as u16));
        }
    }

    /// Appends `other`'s columns after `n` points of `self`; a column only one side carries
    /// is filled with zeros on the other, so every column keeps one value per point.
    fn append(&mut self, n: usize, other: &Attrs, m: usize) {
        fn join<T: Copy + Default>(a: &mut Vec<T>, n: usize, b: &[T], m: usize) {
            if a.is_empty() && b.is_empty() {
                return;
            }
            a.resize(n, T::default());
            if b.is_empty() {
                a.resize(n + m, T::default());
            } else {
                a.extend_from_slice(b);
            }
        }
        join(&mut self.intensity, n, &other.intensity, m);
        join(&mut self.gps_time, n, &other.gps_time, m);
        join(&mut self.rgb, n, &other.rgb, m);
    }

    pub(crate) fn reserve_like(&mut self, other: &Attrs, n: usize) {
        if !other.intensity.is_empty() {
            self.intensity.reserve_exact(n);
        }
        if !other.gps_time.is_empty() {
            self.gps_time.reserve_exact(n);
        }
        if !other.rgb.is_empty() {
            self.rgb.reserve_exact(n);
        }
    }

    pub(crate) fn shrink_to_fit(&mut self) {
        self.intensity.shrink_to_fit();
        self.gps_time.shrink_to_fit();
        self.rgb.shrink_to_fit();
    }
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
            attrs: Attrs::default(),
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
        self.attrs.push_from(&other.attrs, i);
    }

    /// The points at `ids`, as a cloud of their own (same origin).
    pub(crate) fn subset(&self, ids: &[u32]) -> Cloud {
        let mut c = Cloud::with_origin(self.origin);
        c.xyz = ids.iter().map(|&i| self.xyz[i as usize]).collect();
        c.scan = ids.iter().map(|&i| self.scan[i as usize]).collect();
        c.class = ids.iter().map(|&i| self.class[i as usize]).collect();
        c.attrs = self.attrs.gather(ids.iter().map(|&i| i as usize));
        c
    }

    /// Keeps the points whose mask entry is true.
    pub(crate) fn select(&self, keep: &[bool]) -> Cloud {
        let n = keep.iter().filter(|k| **k).count();
        let mut out = Cloud::with_origin(self.origin);
        out.xyz.reserve_exact(n);
        out.scan.reserve_exact(n);
        out.class.reserve_exact(n);
        out.attrs.reserve_like(&self.attrs, n);
        for (i, _) in keep.iter().enumerate().filter(|(_, k)| **k) {
            out.push_from(self, i);
        }
        out
    }

    /// Appends another cloud, re-expressing its points in this cloud's frame.
    pub fn append(&mut self, other: &Cloud) {
        self.attrs
            .append(self.xyz.len(), &other.attrs, other.xyz.len());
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

/// The points one tile reads: a plan box (its core and buffer, half-open) in the local frame of
/// `origin`, the frame every tile of a plot shares. Tested on the local `f32` coordinates, so a
/// tile read through a window holds exactly the points the same box cuts from the whole cloud.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Window {
    /// World coordinates of the frame's zero (m).
    pub origin: [f64; 3],
    /// Lower-left corner (local m).
    pub lo: [f32; 2],
    /// Upper-right corner, excluded (local m).
    pub hi: [f32; 2],
}

impl Window {
    /// Whether the local point `q` lies in the box.
    pub fn holds(&self, q: [f32; 3]) -> bool {
        q[0] >= self.lo[0] && q[0] < self.hi[0] && q[1] >= self.lo[1] && q[1] < self.hi[1]
    }
}

pub(crate) fn local(p: &[f64; 3], o: &[f64; 3]) -> [f32; 3] {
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

#[cfg(test)]
mod tests {
    use super::*;

    fn coloured(points: &[[f64; 3]], scan: u16) -> Cloud {
        let mut c = Cloud::from_world(points, scan);
        c.attrs.intensity = (1..=points.len() as u16).collect();
        c.attrs.rgb = (0..points.len() as u16).map(|i| [i, i, i]).collect();
        c
    }

    /// A scan without colour appended to one with colour, and the reverse: every column keeps
    /// one value per point (zeros where a scan had none), so outputs never shift attributes
    /// onto the wrong points.
    #[test]
    fn append_keeps_one_value_per_point_when_scans_differ() {
        let mut a = coloured(&[[0.0; 3], [1.0, 0.0, 0.0]], 0);
        a.append(&Cloud::from_world(&[[2.0, 0.0, 0.0]], 1));
        assert_eq!(a.attrs.intensity, [1, 2, 0]);
        assert_eq!(a.attrs.rgb, [[0; 3], [1; 3], [0; 3]]);
        assert!(a.attrs.gps_time.is_empty());
        let mut b = Cloud::from_world(&[[2.0, 0.0, 0.0]], 1);
        b.append(&coloured(&[[0.0; 3], [1.0, 0.0, 0.0]], 0));
        assert_eq!(b.attrs.intensity, [0, 1, 2]);
        let picked = b.subset(&[2, 0]);
        assert_eq!(picked.attrs.intensity, [2, 0]);
        assert_eq!(picked.attrs.rgb, [[1; 3], [0; 3]]);
        let kept = b.select(&[false, true, true]);
        assert_eq!(kept.attrs.intensity, [1, 2]);
    }

    #[test]
    fn merged_points_keep_mean_intensity_colour_and_first_time() {
        let mut c = coloured(&[[0.0; 3], [0.0; 3], [0.0; 3]], 0);
        c.attrs.gps_time = vec![5.0, 3.0, 4.0];
        let mut out = Attrs::default();
        out.push_merged(&c.attrs, [0, 1, 2].into_iter());
        assert_eq!(out.intensity, [2]);
        assert_eq!(out.rgb, [[1; 3]]);
        assert_eq!(out.gps_time, [3.0]);
        let mut blank = Attrs {
            intensity: vec![0; 3],
            gps_time: vec![0.0; 3],
            rgb: vec![[1, 0, 0]; 3],
        };
        blank.drop_blank();
        assert!(blank.intensity.is_empty() && blank.gps_time.is_empty());
        assert_eq!(blank.rgb.len(), 3);
    }
}
