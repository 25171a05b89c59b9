//! Tree crowns seen from above: individual tree detection and crown delineation on a UAV or
//! airborne lidar cloud (or any cloud whose canopy is seen from above). The chain:
//!
//! 1. a **pit-free canopy height model** ([`chm`]): the highest return per cell, each return
//!    spread over its footprint, holes inside the canopy closed, and pits (a cell far below
//!    the median of its neighbours: a pulse that went deep into a crown) raised to that median;
//! 2. **tree tops** ([`delineate::tops`]): local maxima within a circular window whose
//!    diameter grows with the height (a crown-width allometry, by default Popescu & Wynne
//!    2004's pooled conifer and broadleaf fit);
//! 3. **crowns** ([`delineate`]): grown from the tops over the CHM by a marker-controlled
//!    watershed (priority flood, highest cell first) or by Dalponte & Coomes (2016)'s region
//!    growing (a cell joins a crown while it is high enough against the crown's top and mean);
//!    or, without tops, by Li et al. (2012)'s point-based growing ([`li2012`]: trees taken one
//!    at a time from the highest point down, each point joining the nearer of the tree and
//!    the rest by a spacing rule);
//! 4. **per crown** ([`describe`]): apex (the crown's highest return), height, area,
//!    equivalent diameter, height percentiles of its returns, crown volume, gap fraction, and
//!    the outline (convex hull of its cells) for GeoJSON.
//!
//! Each point is labelled with its crown when the labelled cloud is asked for. A tile keeps the
//! crowns whose apex lies in its core (`tiles::merge`), so a crown crossing a tile edge is
//! whole (the tile's buffer holds it) and counted once.
use serde::{Deserialize, Serialize};

use crate::cloud::Cloud;
use crate::error::Result;
use crate::params::check::Check;
use crate::pipeline::stage::{Merge, Scope, Spec, Stage, StageMetrics};
use crate::pipeline::survey::Survey;

pub mod chm;
pub mod delineate;
pub mod describe;
pub mod li2012;

/// When the crown stage runs.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum CrownsWhen {
    /// On plots of a UAV or airborne sensor (their canopy is seen from above).
    #[default]
    Auto,
    /// On every plot (a TLS plot's crowns are seen from below: their tops are often missed).
    Always,
    /// Never.
    Never,
}

impl CrownsWhen {
    /// Whether a stage so set runs on a plot of `sensor`.
    pub fn runs(self, sensor: crate::plot::Sensor) -> bool {
        match self {
            CrownsWhen::Auto => sensor.aerial(),
            CrownsWhen::Always => true,
            CrownsWhen::Never => false,
        }
    }
}

/// How crowns are grown from their tops.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum CrownMethod {
    /// Marker-controlled watershed of the CHM (Meyer's priority flood from the tops).
    #[default]
    Watershed,
    /// Dalponte & Coomes (2016) region growing.
    Dalponte,
    /// Li et al. (2012)'s point-based region growing, highest point first (no CHM tops).
    Li2012,
}

/// Crown detection and delineation (`params.crowns`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct CrownsParams {
    /// When the stage runs (default `auto`: UAV and airborne plots).
    pub when: CrownsWhen,
    /// How crowns grow from their tops (default `watershed`).
    pub method: CrownMethod,
    /// CHM cell (m; a divisor of 1 m, so tiles share the plot's cells); 0 (default) picks it
    /// from the plot's density as read: the smallest of 0.25, 0.5 and 1 m holding one return
    /// on average (0.25 m at 16 pts/m² and more, 0.5 m at 4–16, else 1 m).
    pub cell_m: f64,
    /// Each return stands for a footprint of this radius on the CHM (m; default 0.15: a
    /// laser footprint and the spacing's jitter; fills the cells between sparse returns).
    pub footprint_m: f64,
    /// A cell this far below the median of its 8 neighbours is a pit and takes the median (m;
    /// default 1).
    pub pit_m: f64,
    /// Smoothing passes of a 3 × 3 binomial kernel on the CHM the tops and crowns are found
    /// on (default 1; heights come from the returns, not the smoothed CHM).
    pub smooth_passes: usize,
    /// No top below this height above ground (m; default 2).
    pub min_height_m: f64,
    /// The top-finding window's diameter at height h: a + b·h + c·h² (m; default half Popescu
    /// & Wynne 2004's pooled crown width, a = 1.2575, b = 0, c = 0.004505: interlocking
    /// crowns each keep a top, and a crown's own bumps are merged by `min_depth_m`) …
    pub window_a: f64,
    /// The window's linear term (m per m of height).
    pub window_b: f64,
    /// The window's quadratic term (m per m² of height).
    pub window_c: f64,
    /// … between these (m; defaults 1 and 8).
    pub window_min_m: f64,
    /// The window's largest diameter (m).
    pub window_max_m: f64,
    /// A crown reaches at most this many window diameters from its top (default 2: twice the
    /// expected crown radius).
    pub reach: f64,
    /// Watershed: a cell below this share of its top's height is not the crown's (ground,
    /// shrubs; default 0.45).
    pub floor_share: f64,
    /// Watershed: two crowns meeting less than this below the lower one's top are one crown
    /// (m; default 0.5: a bump of a crown is no tree; 1 m lost a fifth of the tops of the
    /// generated landscape at airborne density, 0.25 m split MixedConifer's crowns).
    pub min_depth_m: f64,
    /// Dalponte: a cell joins a crown above this share of the crown's mean height (default
    /// 0.55; its seed threshold is `floor_share`).
    pub mean_share: f64,
    /// Returns below this height above ground are gaps (m; default 2): a crown's gap fraction
    /// is their share of its returns; its percentiles and volume read the others.
    pub gap_height_m: f64,
    /// `li2012`: the spacing threshold dt above `li_zu_m` (m; default 1.5, lidR's).
    pub li_dt1_m: f64,
    /// `li2012`: the spacing threshold dt below `li_zu_m` (m; default 2).
    pub li_dt2_m: f64,
    /// `li2012`: the height that switches dt (m; default 15).
    pub li_zu_m: f64,
    /// `li2012`: a point is a local maximum when none is higher within this radius (m;
    /// default 2).
    pub li_radius_m: f64,
    /// `li2012`: a tree takes points within this plan distance of its seed (m; default 10:
    /// the widest crown, and what bounds the work per tree).
    pub li_reach_m: f64,
    /// The points labelled by crown (crowns.laz, extra byte `treeID`; default false).
    pub export_points: bool,
}

impl Default for CrownsParams {
    fn default() -> Self {
        CrownsParams {
            when: CrownsWhen::Auto,
            method: CrownMethod::Watershed,
            cell_m: 0.0,
            footprint_m: 0.15,
            pit_m: 1.0,
            smooth_passes: 1,
            min_height_m: 2.0,
            window_a: 1.2575,
            window_b: 0.0,
            window_c: 0.004505,
            window_min_m: 1.0,
            window_max_m: 8.0,
            reach: 2.0,
            floor_share: 0.45,
            min_depth_m: 0.5,
            mean_share: 0.55,
            gap_height_m: 2.0,
            li_dt1_m: 1.5,
            li_dt2_m: 2.0,
            li_zu_m: 15.0,
            li_radius_m: 2.0,
            li_reach_m: 10.0,
            export_points: false,
        }
    }
}

impl CrownsParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        if self.cell_m != 0.0 {
            c.range("crowns.cell_m", self.cell_m, 0.05, 5.0);
            let per_metre = 1.0 / self.cell_m;
            c.holds(
                (per_metre - per_metre.round()).abs() < 1e-9 || self.cell_m.fract() == 0.0,
                "crowns.cell_m must divide 1 m or be whole metres (tiles share the plot's cells)",
            );
        }
        c.range("crowns.footprint_m", self.footprint_m, 0.0, 2.0);
        c.range("crowns.pit_m", self.pit_m, 0.05, 50.0);
        c.count("crowns.smooth_passes", self.smooth_passes, 0, 5);
        c.range("crowns.min_height_m", self.min_height_m, 0.1, 100.0);
        c.range("crowns.window_a", self.window_a, -50.0, 50.0);
        c.range("crowns.window_b", self.window_b, -5.0, 5.0);
        c.range("crowns.window_c", self.window_c, -1.0, 1.0);
        c.range("crowns.window_min_m", self.window_min_m, 0.1, 50.0);
        c.range(
            "crowns.window_max_m",
            self.window_max_m,
            self.window_min_m,
            100.0,
        );
        c.range("crowns.reach", self.reach, 0.25, 5.0);
        c.range("crowns.floor_share", self.floor_share, 0.0, 1.0);
        c.range("crowns.min_depth_m", self.min_depth_m, 0.0, 50.0);
        c.range("crowns.mean_share", self.mean_share, 0.0, 1.0);
        c.range("crowns.gap_height_m", self.gap_height_m, 0.0, 50.0);
        c.range("crowns.li_dt1_m", self.li_dt1_m, 0.1, 20.0);
        c.range("crowns.li_dt2_m", self.li_dt2_m, 0.1, 20.0);
        c.range("crowns.li_zu_m", self.li_zu_m, 0.0, 150.0);
        c.range("crowns.li_radius_m", self.li_radius_m, 0.1, 20.0);
        c.range("crowns.li_reach_m", self.li_reach_m, 1.0, 50.0);
    }

    /// Whether the stage runs on a plot of `sensor`.
    pub fn runs(&self, sensor: crate::plot::Sensor) -> bool {
        self.when.runs(sensor)
    }

    /// The top-finding window's diameter at height `h` (m).
    pub fn window_m(&self, h: f64) -> f64 {
        (self.window_a + self.window_b * h + self.window_c * h * h)
            .clamp(self.window_min_m, self.window_max_m)
    }

    /// The CHM cell for a plot of `density` returns per m² (m).
    pub fn cell_for(&self, density: Option<f64>) -> f64 {
        if self.cell_m > 0.0 {
            return self.cell_m;
        }
        let d = density.filter(|d| *d > 0.0).unwrap_or(10.0);
        // A divisor of a metre: every tile's local frame is the plot's moved by whole metres,
        // so its cells are the plot's.
        let spacing = 1.0 / d.sqrt();
        [0.25, 0.5, 1.0]
            .into_iter()
            .find(|c| *c >= spacing)
            .unwrap_or(1.0)
    }
}

/// One crown (`crowns.csv`, `crowns.geojson`). Positions in the plot's CRS (m).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Crown {
    /// 1.. west to east, then south to north (the order of the trees' ids).
    pub crown_id: u32,
    /// The apex, the crown's highest return: its easting (m).
    pub x: f64,
    /// Its northing (m).
    pub y: f64,
    /// Its elevation (m).
    pub z: f64,
    /// Its height above ground (m).
    pub height_m: f64,
    /// The crown's cells' area (m²).
    pub area_m2: f64,
    /// The diameter of a circle of that area (m).
    pub diameter_m: f64,
    /// Percentiles of its returns' heights above `crowns.gap_height_m` (m).
    pub p25_m: f64,
    /// Their median (m).
    pub p50_m: f64,
    /// Their 75th percentile (m).
    pub p75_m: f64,
    /// Their 95th percentile (m).
    pub p95_m: f64,
    /// Between its surface (the CHM) and its base (the 10th percentile of those heights), m³.
    pub volume_m3: f64,
    /// Share of its returns below `crowns.gap_height_m`.
    pub gap_fraction: f64,
    /// Its returns.
    pub points: usize,
    /// The crown reaches the edge of the data: it may be cut.
    pub edge: bool,
    /// Its outline, counter-clockwise (convex hull of its cells' corners).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub outline: Vec<[f64; 2]>,
}

/// The points labelled by crown (`crowns.export_points`).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct CrownPoints {
    /// The cleaned points.
    pub cloud: Cloud,
    /// Per point, the id of its crown in the part (0 = none).
    pub crown: Vec<u32>,
}

/// What the stage makes.
#[derive(Clone, Debug, Default)]
pub struct Crowns {
    /// The crowns, west to east.
    pub crowns: Vec<Crown>,
    /// The points labelled by crown, when asked for.
    pub points: Option<CrownPoints>,
}

/// What the stage measured.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CrownsMetrics {
    /// The CHM cell used (m).
    pub cell_m: f64,
    /// Tree tops found.
    pub tops: usize,
    /// Crowns delineated (tops whose crown holds a return).
    pub crowns: usize,
    /// Pits raised to their neighbours' median.
    pub pits: usize,
}

impl StageMetrics for CrownsMetrics {
    fn points_out(&self) -> usize {
        self.crowns
    }
}

/// The crown stage (runs per tile after the ground stage; crowns kept by the core holding
/// their apex).
pub struct CrownsStage;

impl Stage for CrownsStage {
    const SPEC: Spec = Spec {
        name: "crowns",
        scope: Scope::Tile,
        share: 0.02,
        output: "tree tops and crowns from the canopy seen from above, per-crown metrics",
        merge: Merge::ByStem,
    };
    type Params<'a> = (&'a CrownsParams, &'a Survey);
    type Input<'a> = (&'a Cloud, &'a [f32]);
    type Output = Crowns;
    type Metrics = CrownsMetrics;
    fn run(
        (cloud, hag): Self::Input<'_>,
        (p, s): Self::Params<'_>,
    ) -> Result<(Crowns, CrownsMetrics)> {
        Ok(run(cloud, hag, p, s))
    }
}

/// Tops, crowns and their metrics of `cloud` (heights above ground `hag`).
pub fn run(
    cloud: &Cloud,
    hag: &[f32],
    p: &CrownsParams,
    survey: &Survey,
) -> (Crowns, CrownsMetrics) {
    let cell = p.cell_for(survey.read_points_per_m2) as f32;
    let Some((lo, hi)) = cloud.bounds() else {
        return (
            Crowns::default(),
            CrownsMetrics {
                cell_m: cell as f64,
                ..Default::default()
            },
        );
    };
    let (raw, pits) = chm::pit_free(cloud, hag, cell, [lo[0], lo[1]], [hi[0], hi[1]], p);
    let smooth = chm::smoothed(&raw, p.smooth_passes);
    let tops = delineate::tops(&smooth, p);
    let (labels, trees) = match p.method {
        CrownMethod::Watershed => (delineate::watershed(&smooth, &tops, p), tops.len()),
        CrownMethod::Dalponte => (delineate::dalponte(&smooth, &tops, p), tops.len()),
        CrownMethod::Li2012 => li2012::segment(cloud, hag, &raw, p),
    };
    let (crowns, point_crown) = describe::crowns(cloud, hag, &raw, &labels, trees, p);
    let metrics = CrownsMetrics {
        cell_m: cell as f64,
        tops: trees,
        crowns: crowns.len(),
        pits,
    };
    let points = p.export_points.then(|| CrownPoints {
        cloud: cloud.clone(),
        crown: point_crown,
    });
    (Crowns { crowns, points }, metrics)
}
