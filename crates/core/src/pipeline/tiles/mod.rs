//! Big plots in buffered tiles, the way lidR's LAScatalog processes a catalogue: the plot's
//! plan is cut into a grid of cores; each tile is its core plus a buffer at least the largest
//! crown radius, processed on its own (clean → ground → stems → DBH → trees → QSM); a tree is
//! kept by the tile whose core holds its stem, so trees on tile edges are counted once. Points,
//! raster cells and noise are kept by the core they fall in. The plot's summary and Monte
//! Carlo run once, after the merge. What one tile's stages hold is bounded by the tile's size,
//! not the plot's.
use serde::{Deserialize, Serialize};

use crate::cloud::{Cloud, Window};
use crate::params::check::Check;

pub mod merge;

pub use merge::{Held, Part, Parts, merge, merge_from};

/// Cutting a plot into tiles.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct TileParams {
    /// Plots wider or longer than this are cut into tiles of about this size (m); 0 never cuts.
    pub size_m: f64,
    /// Points this far outside a tile's core are processed with it (m): at least the largest
    /// crown radius, so every tree whose stem is in the core is whole in its tile.
    pub buffer_m: f64,
    /// Two stems this close in plan are the same tree seen from two tiles (m): well under the
    /// spacing of two stems, well over the scatter of one stem's fitted centre between tiles.
    pub same_tree_m: f64,
    /// A tree a tile keeps whose points come this close to the side of what the tile read,
    /// where the plot goes on, may be cut there (m): the tile is read again with its buffer
    /// doubled, up to `widen_rounds` times.
    pub edge_margin_m: f64,
    /// Times a tile's buffer is doubled for a tree that reaches its side.
    pub widen_rounds: u32,
    /// Cell of the merged plot's DTM, DSM and CHM (m); 0 keeps the tiles' own (`ground`'s).
    /// A coarser cell takes the mean of the tiles' terrain cells within it and the highest of
    /// their surface and canopy cells. An area's run sets 1 m: its surfaces at the stem map's
    /// 0.25 m would be 1.3 GB per raster over 2 000 ha.
    pub merged_cell_m: f64,
}

impl Default for TileParams {
    fn default() -> Self {
        TileParams {
            size_m: 0.0,
            buffer_m: 12.0,
            same_tree_m: 0.3,
            edge_margin_m: 0.3,
            widen_rounds: 2,
            merged_cell_m: 0.0,
        }
    }
}

impl TileParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        if self.size_m != 0.0 {
            c.range("tiles.size_m", self.size_m, 5.0, 10_000.0);
        }
        c.range("tiles.buffer_m", self.buffer_m, 1.0, 200.0);
        c.range("tiles.same_tree_m", self.same_tree_m, 0.01, 5.0);
        c.range("tiles.edge_margin_m", self.edge_margin_m, 0.0, 10.0);
        c.range("tiles.widen_rounds", self.widen_rounds as f64, 0.0, 6.0);
        if self.merged_cell_m != 0.0 {
            c.range("tiles.merged_cell_m", self.merged_cell_m, 0.05, 100.0);
        }
    }

    /// The buffer to read a tile with again after `part`, read with `buffer` (m), kept a tree
    /// or a crown reaching the side of its window inside the plot's plan extent `(lo, hi)`;
    /// `None` when every tree and crown it keeps is whole, or the buffer was doubled `widen_rounds` times already.
    pub(crate) fn wider(
        &self,
        part: &Part,
        tile: &Tile,
        origin: [f64; 3],
        buffer: f64,
        (lo, hi): ([f32; 2], [f32; 2]),
    ) -> Option<f64> {
        if buffer >= self.buffer_m * 2f64.powi(self.widen_rounds as i32) {
            return None;
        }
        let w = tile.window(origin, buffer as f32);
        let m = self.edge_margin_m as f32;
        let cut = part.trees.iter().zip(&part.reach).any(|(t, r)| {
            let (x, y) = ((t.x - origin[0]) as f32, (t.y - origin[1]) as f32);
            tile.holds(x, y)
                && ((r[0] < w.lo[0] + m && w.lo[0] > lo[0])
                    || (r[1] < w.lo[1] + m && w.lo[1] > lo[1])
                    || (r[2] > w.hi[0] - m && w.hi[0] < hi[0])
                    || (r[3] > w.hi[1] - m && w.hi[1] < hi[1]))
        });
        // A crown kept by the core whose outline reaches the side where the plot goes on.
        let crown_cut = part.crowns.iter().any(|c| {
            let (x, y) = ((c.x - origin[0]) as f32, (c.y - origin[1]) as f32);
            tile.holds(x, y)
                && c.outline.iter().any(|q| {
                    let (u, v) = ((q[0] - origin[0]) as f32, (q[1] - origin[1]) as f32);
                    (u < w.lo[0] + m && w.lo[0] > lo[0])
                        || (v < w.lo[1] + m && w.lo[1] > lo[1])
                        || (u > w.hi[0] - m && w.hi[0] < hi[0])
                        || (v > w.hi[1] - m && w.hi[1] < hi[1])
                })
        });
        (cut || crown_cut).then_some(buffer * 2.0)
    }
}

/// A tile's core in local plan coordinates, half-open `[lo, hi)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tile {
    /// Lower-left corner of the core (local m).
    pub(crate) lo: [f32; 2],
    /// Upper-right corner of the core, excluded (local m).
    pub(crate) hi: [f32; 2],
}

impl Tile {
    /// Whether `(x, y)` lies in the core.
    pub(crate) fn holds(&self, x: f32, y: f32) -> bool {
        self.near(x, y, 0.0)
    }

    /// Whether `(x, y)` lies within `m` of the core.
    pub(crate) fn near(&self, x: f32, y: f32, m: f32) -> bool {
        x >= self.lo[0] - m && x < self.hi[0] + m && y >= self.lo[1] - m && y < self.hi[1] + m
    }

    /// The core and its buffer in the frame of `origin`: the points this tile processes.
    pub(crate) fn window(&self, origin: [f64; 3], buffer: f32) -> Window {
        Window {
            origin,
            lo: [self.lo[0] - buffer, self.lo[1] - buffer],
            hi: [self.hi[0] + buffer, self.hi[1] + buffer],
        }
    }
}

/// The tiles of `cloud`: none when tiling is off or the plot fits one tile, else an equal
/// grid of cores covering the plan extent.
pub(crate) fn plan(cloud: &Cloud, p: &TileParams) -> Vec<Tile> {
    match cloud.bounds() {
        Some((lo, hi)) => grid([lo[0], lo[1]], [hi[0], hi[1]], p),
        None => Vec::new(),
    }
}

/// The tiles of a plot whose points span `lo..=hi` in plan (local m): none when tiling is off
/// or the plot fits one tile, else an equal grid of cores covering the extent (the outer
/// cores reach to infinity, so no point falls outside every core).
pub(crate) fn grid(lo: [f32; 2], hi: [f32; 2], p: &TileParams) -> Vec<Tile> {
    let size = p.size_m as f32;
    let (w, h) = (hi[0] - lo[0], hi[1] - lo[1]);
    if size <= 0.0 || (w <= size && h <= size) {
        return Vec::new();
    }
    let (nx, ny) = ((w / size).ceil().max(1.0), (h / size).ceil().max(1.0));
    let (dx, dy) = (w / nx, h / ny);
    let edge = |k: f32, n: f32, lo: f32, d: f32| {
        // The last core reaches past the extent so the farthest point is in it.
        if k >= n {
            f32::INFINITY
        } else if k <= 0.0 {
            f32::NEG_INFINITY
        } else {
            lo + k * d
        }
    };
    let mut tiles = Vec::new();
    for j in 0..ny as usize {
        for i in 0..nx as usize {
            let (i, j) = (i as f32, j as f32);
            tiles.push(Tile {
                lo: [edge(i, nx, lo[0], dx), edge(j, ny, lo[1], dy)],
                hi: [edge(i + 1.0, nx, lo[0], dx), edge(j + 1.0, ny, lo[1], dy)],
            });
        }
    }
    tiles
}

/// The points of `cloud` that `tile` processes: its core and a `buffer` (m).
pub(crate) fn cut(cloud: &Cloud, tile: &Tile, buffer: f64) -> Cloud {
    let w = tile.window(cloud.origin, buffer as f32);
    let keep: Vec<bool> = cloud.xyz.iter().map(|q| w.holds(*q)).collect();
    cloud.select(&keep)
}
