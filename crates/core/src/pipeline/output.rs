//! What a run reports: one row per tree, the stem curves, the cylinder models and the plot
//! summary, built from the stages' outputs (rounding, world coordinates, flags). No stage
//! logic lives here.
use crate::pipeline::ground::DtmQc;
use serde::{Deserialize, Serialize};

use super::biomass::{PlotCarbon, TreeCarbon};
pub use super::flag::Flag;
use super::plan::PlotContext;
use super::runner::StageReport;
use super::tree_models::TreeModel;
use super::{biomass, dbh, height, inventory, qsm, register};
use crate::cloud::Cloud;
use crate::geometry::raster::Raster;
use crate::params::provenance::Provenance;

/// One tree as reported (world coordinates, units of the brief).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TreeRow {
    /// 1-based id within the run.
    pub tree_id: u32,
    /// Stem position at breast height, in the plot's CRS (m).
    pub x: f64,
    pub y: f64,
    /// Terrain height under the stem (m).
    pub z_ground: f64,
    /// Diameter at breast height (`dbh.height_m` above local ground) from the circle fit (cm).
    pub dbh_cm: Option<f64>,
    /// Tree height above local ground (m).
    pub height_m: Option<f64>,
    /// Where the height came from: `tls` (the scan) or `hd_model` (the plot's
    /// height–diameter model, when the scan did not see the top).
    #[serde(default)]
    pub height_source: Option<super::height_model::HeightSource>,
    /// The scan's height of a tree whose height is the model's (m).
    #[serde(default)]
    pub height_measured_m: Option<f64>,
    /// SD of a modelled height: the model's prediction error (m).
    #[serde(default)]
    pub height_sd_m: Option<f64>,
    /// Why the height is the model's.
    #[serde(default)]
    pub height_reason: Option<String>,
    /// The fused aerial canopy's height over where this tree's top stands (m, from a UAV or
    /// airborne cloud): the first surface seen from above, so no top of the tree is higher.
    #[serde(default)]
    pub canopy_m: Option<f64>,
    /// RMSE of the breast-height circle fit (cm).
    pub fit_rmse_cm: Option<f64>,
    /// Arc of the breast-height circle covered by points (degrees).
    pub arc_deg: Option<f64>,
    /// Inliers of the breast-height circle.
    pub n_points: usize,
    /// Lean of the stem axis from the vertical (degrees).
    pub lean_deg: Option<f64>,
    /// Direction the stem axis leans to, degrees counter-clockwise from +x (east).
    #[serde(default)]
    pub lean_azimuth_deg: Option<f64>,
    /// Quality flags (empty when clean); `|`-joined in CSV.
    pub flags: Vec<Flag>,
    /// The stem stands inside the plot geometry (counted in the plot's totals).
    pub inside_plot: bool,
    /// Whole-tree wood volume from the QSM (m³).
    pub volume_m3: Option<f64>,
    /// Stem volume (m³): the QSM's stem cylinders, else the stem curve.
    pub stem_volume_m3: Option<f64>,
    /// Branch volume from the QSM (m³).
    pub branch_volume_m3: Option<f64>,
    /// Cylinders in the tree's QSM (0 without one).
    pub qsm_cylinders: usize,
    /// DBH of the QSM's stem cylinder at breast height (cm).
    pub qsm_dbh_cm: Option<f64>,
    /// Stem and branch length of the QSM (m).
    pub qsm_stem_length_m: Option<f64>,
    pub qsm_branch_length_m: Option<f64>,
    /// Of the QSM's stem length, the top completed along its taper to the tree's height
    /// above the last section seen (m; 0 when seen to the top): crowns hide conifer leaders.
    #[serde(default)]
    pub qsm_top_m: Option<f64>,
    /// Share of the tree's wood points on the surface of their QSM cylinder.
    #[serde(default)]
    pub qsm_coverage: Option<f64>,
    /// QSM branches per order, first order first; `|`-joined in CSV.
    pub qsm_branches_by_order: Vec<usize>,
    /// Whether the cylinder model can be used (absent when no model was asked for); a
    /// `failed` model has null volumes, and only an `ok` one carries the biomass.
    #[serde(default)]
    pub qsm_status: Option<qsm::QsmStatus>,
    /// The QC checks the model did not pass.
    #[serde(default)]
    pub qsm_reason: Option<String>,
    /// QSM branch volume / stem volume.
    #[serde(default)]
    pub branch_stem_ratio: Option<f64>,
    /// Biomass and carbon of the tree, with its Monte Carlo interval and route.
    #[serde(flatten)]
    pub carbon: TreeCarbon,
}

/// One stem-curve section of a tree.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct CurveRow {
    /// The tree's id in the run.
    pub tree_id: u32,
    /// Height of the section above local ground (m).
    pub height_m: f64,
    /// The section's own circle (cm).
    pub diameter_cm: f64,
    /// RMSE of that circle (cm).
    pub fit_rmse_cm: f64,
    /// Arc of that circle covered by points (degrees).
    pub arc_deg: f64,
    /// Inliers of the section's circle.
    #[serde(default)]
    pub n_points: usize,
    /// The stem's taper at this height (cm): a weighted non-increasing fit over the sections,
    /// sections off it left out. The stem curve to use; `diameter_cm` is the evidence.
    #[serde(default)]
    pub taper_cm: Option<f64>,
    /// What the section's support lacks (empty when arc, points and residual are good).
    #[serde(default)]
    pub flags: Vec<dbh::SectionFlag>,
}

/// The plot-level result of a run: counts, stand values, status, stock, QC and provenance.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct PlotSummary {
    /// The plot's name.
    pub plot: String,
    /// The plot's CRS (`local` or `EPSG:n`), which the world coordinates are in.
    #[serde(default)]
    pub crs: String,
    /// Trees reported.
    pub trees: usize,
    /// Of those, standing inside the plot geometry.
    pub trees_inside: usize,
    /// Candidates that crashed or failed fitting and were dropped (the rest went on).
    pub trees_failed: usize,
    /// Crowns delineated from above (crowns.csv; 0 when the crown stage did not run).
    #[serde(default)]
    pub crowns: usize,
    /// The plot's outline in its CRS, as its metadata gave it (`null`: none given).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub geometry: Option<crate::plot::Geometry>,
    /// Plot area the per-hectare values use (ha); none without a geometry or hull.
    pub area_ha: Option<f64>,
    /// `geometry`, `cloud_hull` or `none`.
    pub area_source: String,
    /// Basal area of the trees inside (m² ha⁻¹).
    pub basal_area_m2_ha: Option<f64>,
    /// Stem density of the trees inside (ha⁻¹).
    pub stems_ha: Option<f64>,
    /// Whether the plot could be measured; `carbon` is absent unless `ok`.
    #[serde(default)]
    pub status: PlotStatus,
    /// Why the plot could not be measured.
    #[serde(default)]
    pub reason: Option<String>,
    /// Terrain QC.
    #[serde(default)]
    pub dtm: DtmQc,
    /// The plot's stock; `null` when `status` is not `ok` (never a 0 that reads as a bare plot).
    pub carbon: Option<PlotCarbon>,
    /// QC of the scan registration, when the plot asked for one.
    pub registration: Option<register::RegistrationReport>,
    /// The plot's height–diameter model, `null` when it has none (too few well-measured
    /// trees, or `height_model.enabled` off).
    #[serde(default)]
    pub height_model: Option<super::height_model::HdModel>,
    /// What the tops of the plot's UAV or airborne lidar scans did (`null` without one).
    #[serde(default)]
    pub fusion: Option<super::fusion::FusionReport>,
    /// The plot's data-derived figures every stage (and every tile) was scaled to.
    #[serde(default)]
    pub survey: crate::pipeline::survey::Survey,
    /// The campaign the run belongs to (the plot's `campaign`); `null` for a plot that names
    /// none (a single campaign).
    #[serde(default)]
    pub campaign: Option<crate::plot::CampaignTag>,
    /// Points read from the scans.
    pub input_points: usize,
    /// World coordinates of the cloud's local origin (m).
    pub origin: [f64; 3],
    /// Each stage's time, point counts and typed metrics, in order.
    pub stages: Vec<StageReport>,
    /// Resolved parameters, their SHA-256 and the software version.
    pub provenance: Provenance,
}

/// Whether a plot's numbers can be used.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum PlotStatus {
    /// Measured: the stock can be used.
    #[default]
    Ok,
    /// No stem could be measured at breast height: too sparse, or no trees.
    NoMeasurableStems,
    /// The terrain model failed its QC: heights above it cannot be trusted.
    DtmFailed,
}

impl PlotStatus {
    /// The name used in the database and logs.
    pub fn as_str(&self) -> &'static str {
        match self {
            PlotStatus::Ok => "ok",
            PlotStatus::NoMeasurableStems => "no_measurable_stems",
            PlotStatus::DtmFailed => "dtm_failed",
        }
    }
}

/// Points per m² below which a 1–3 m band cannot show a stem's cross-section: an airborne
/// or sparse UAV scan.
const STEM_BAND_MIN_DENSITY: f64 = 100.0;

/// The plot's status and why, from its terrain QC, its trees, and the point density (pts/m²)
/// 1–3 m above the ground.
pub fn status(dtm: &DtmQc, trees: &[TreeRow], band_density: f64) -> (PlotStatus, Option<String>) {
    if !dtm.pass {
        return (
            PlotStatus::DtmFailed,
            Some(format!(
                "terrain model failed its QC: {}",
                dtm.reasons.join("; ")
            )),
        );
    }
    if trees.iter().any(|t| t.dbh_cm.is_some()) {
        return (PlotStatus::Ok, None);
    }
    let why = if band_density < STEM_BAND_MIN_DENSITY {
        format!(
            "point density {band_density:.0} pts/m² at 1–3 m: too sparse for stems (at least {STEM_BAND_MIN_DENSITY:.0} needed)"
        )
    } else {
        format!(
            "no stem measurable at breast height (point density {band_density:.0} pts/m² at 1–3 m)"
        )
    };
    (PlotStatus::NoMeasurableStems, Some(why))
}

/// The cylinders of one tree, world coordinates.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TreeQsm {
    /// The tree's id in the run.
    pub tree_id: u32,
    /// Its cylinders, parents before children.
    pub cylinders: Vec<qsm::Cylinder>,
}

/// A tree's breast-height cross-section, for the report: the band's points around the
/// fitted circle's centre and the circle.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct CrossSection {
    /// The tree's id in the run.
    pub tree_id: u32,
    /// Fitted radius (m).
    pub radius_m: f64,
    /// RMSE of the fit (m).
    pub rmse_m: f64,
    /// Arc the band's points cover (degrees).
    pub arc_deg: f64,
    /// Band points relative to the centre (m), in the plane normal to the stem axis.
    pub points: Vec<[f32; 2]>,
}

/// The cross-sections of the trees measured at breast height.
pub(crate) fn cross_sections(stems: &mut [dbh::Stem]) -> Vec<CrossSection> {
    stems
        .iter_mut()
        .enumerate()
        .filter(|(_, s)| s.dbh.points > 0)
        .map(|(k, s)| CrossSection {
            tree_id: k as u32 + 1,
            radius_m: s.dbh.diameter_cm / 200.0,
            rmse_m: s.dbh.rmse_cm / 100.0,
            arc_deg: s.dbh.arc_deg,
            points: std::mem::take(&mut s.dbh.band),
        })
        .collect()
}

/// An input scan as read: what an auditor checks the run's input against.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct InputFile {
    /// File name (no directory).
    pub name: String,
    /// Its size.
    pub bytes: u64,
    /// SHA-256 of the file's bytes (hex).
    pub sha256: String,
}

/// Everything a run produced.
pub struct Output {
    /// Breast-height cross-sections, for the report.
    pub sections: Vec<CrossSection>,
    /// The plot outline in world coordinates (m), for the report's map (empty without one).
    pub boundary: Vec<[f64; 2]>,
    /// The input scans (filled by the caller that read them).
    pub inputs: Vec<InputFile>,
    /// One row per tree.
    pub trees: Vec<TreeRow>,
    /// The cylinder models that are not `failed`.
    pub qsm: Vec<TreeQsm>,
    /// Each tree's points (class 5, wood/leaf label) when `segment.export_points` asks.
    pub tree_points: Vec<TreePoints>,
    /// Stem-curve sections of every tree.
    pub curves: Vec<CurveRow>,
    /// The plot-level result.
    pub summary: PlotSummary,
    /// Terrain model.
    pub dtm: Raster,
    /// Surface model.
    pub dsm: Raster,
    /// Canopy height model.
    pub chm: Raster,
    /// The points removed as noise (class 7 low, 18 air), for export.
    pub noise: Cloud,
    /// The ground (class 2) and lower stems (class 5), thinned, for a later campaign's
    /// change (`stable.laz`; empty when `stable.enabled` is off).
    pub stable: Cloud,
    /// The cleaned plot classified, with tree ids and heights above ground, when
    /// `segment.export_points` asks for the points.
    pub classified: Option<Classified>,
    /// The crowns seen from above (`crowns`; empty when the stage did not run).
    pub crowns: Vec<crate::pipeline::crowns::Crown>,
    /// The points labelled by crown, when `crowns.export_points` asks.
    pub crown_points: Option<crate::pipeline::crowns::CrownPoints>,
    /// The grid metrics (`grid`; empty when the stage did not run).
    pub grid: crate::pipeline::grid::Grid,
}

/// One tree's points for export.
#[derive(Serialize, Deserialize)]
pub struct TreePoints {
    /// The tree's id in the run.
    pub tree_id: u32,
    /// Its points, class 5.
    pub cloud: Cloud,
    /// Wood (true) or leaf per point, from the tree model's separation (empty without it).
    pub wood: Vec<bool>,
}

/// The plot's cleaned points as classified for export.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Classified {
    /// The points, `class` set: 2 ground, 5 a tree's points, 3 / 4 / 5 other vegetation below
    /// 0.5 m, below 2 m and above.
    pub cloud: Cloud,
    /// Tree id per point (0 for none).
    pub tree: Vec<u32>,
    /// Height above the DTM per point (m).
    pub hag: Vec<f32>,
    /// Wood per point (a tree's point its model's separation took for wood); empty when no
    /// tree models ran.
    pub wood: Vec<bool>,
}

/// Classifies the cleaned cloud: ground within `ground_m` of the DTM (the ground filter's own
/// threshold), the segmented trees' points high vegetation with their ids, the rest low,
/// medium or high vegetation by height above ground (ASPRS 3, 4, 5 at 0.5 m and 2 m).
pub(crate) fn classified(
    cloud: &Cloud,
    hag: &[f32],
    members: &[Vec<u32>],
    wood_of: &[Vec<bool>],
    ground_m: f32,
) -> Classified {
    use crate::cloud::class;
    let mut tree = vec![0u32; cloud.len()];
    // No labels without the tree models' separation (QSM off): none rather than all "leaf".
    let mut wood = if wood_of.is_empty() {
        Vec::new()
    } else {
        vec![false; cloud.len()]
    };
    for (k, ids) in members.iter().enumerate() {
        let w = wood_of.get(k).map_or(&[][..], |w| &w[..]);
        for (j, &i) in ids.iter().enumerate() {
            tree[i as usize] = k as u32 + 1;
            if let Some(slot) = wood.get_mut(i as usize) {
                *slot = w.get(j).copied().unwrap_or(false);
            }
        }
    }
    let mut c = cloud.clone();
    for ((cl, h), t) in c.class.iter_mut().zip(hag).zip(&tree) {
        *cl = match *h {
            h if h.abs() <= ground_m => class::GROUND,
            _ if *t > 0 => class::HIGH_VEGETATION,
            h if h < 0.5 => class::LOW_VEGETATION,
            h if h < 2.0 => class::MEDIUM_VEGETATION,
            _ => class::HIGH_VEGETATION,
        };
    }
    Classified {
        cloud: c,
        tree,
        hag: hag.to_vec(),
        wood,
    }
}

/// One row per tree (world coordinates, rounded as reported), the stem curves and the cylinder
/// models in world coordinates.
pub(crate) fn tree_rows(
    cloud: &Cloud,
    stems: &[dbh::Stem],
    heights: &[height::TreeHeight],
    models: Vec<TreeModel>,
    plot: &PlotContext,
) -> (Vec<TreeRow>, Vec<CurveRow>, Vec<TreeQsm>) {
    let o = cloud.origin;
    let mut trees = Vec::new();
    let mut curves = Vec::new();
    let mut qsms = Vec::new();
    for (k, ((s, h), model)) in stems.iter().zip(heights).zip(models).enumerate() {
        let id = k as u32 + 1;
        let TreeModel {
            qsm: model,
            qc,
            stem_volume_m3,
            stem_from_model,
        } = model;
        let mut row = tree_row(id, s, h, o, plot);
        let r6 = |v: f64| round(v, 6);
        // Chosen by the QSM stage (`TreeModel::stem_volume_m3`); a model's is rounded as the
        // model's volumes are.
        row.stem_volume_m3 = stem_volume_m3.map(|v| if stem_from_model { r6(v) } else { v });
        with_model(&mut row, model.as_ref(), qc.as_ref());
        trees.push(row);
        curves.extend(curve_rows(id, s));
        if let Some(q) = model {
            qsms.push(world_model(id, q, o));
        }
    }
    (trees, curves, qsms)
}

/// A tree's row from its stem and height, without its model's figures.
fn tree_row(
    id: u32,
    s: &dbh::Stem,
    h: &height::TreeHeight,
    o: [f64; 3],
    plot: &PlotContext,
) -> TreeRow {
    let (x, y) = (o[0] + s.x, o[1] + s.y);
    let fitted = s.dbh.points > 0;
    let inside = plot.geometry.as_ref().is_none_or(|g| g.contains(x, y));
    let mut flags = s.flags.clone();
    flags.extend(&h.flags);
    if !inside {
        flags.push(Flag::OutsidePlot);
    }
    TreeRow {
        tree_id: id,
        x,
        y,
        z_ground: o[2] + s.z_ground,
        dbh_cm: Some(round(s.dbh.diameter_cm, 2)),
        height_m: Some(round(h.m, 2)),
        height_source: None,
        height_measured_m: None,
        height_sd_m: None,
        height_reason: None,
        canopy_m: None,
        fit_rmse_cm: fitted.then(|| round(s.dbh.rmse_cm, 3)),
        arc_deg: fitted.then(|| round(s.dbh.arc_deg, 1)),
        n_points: s.dbh.points,
        lean_deg: Some(round(s.lean_deg, 2)),
        lean_azimuth_deg: Some(round(s.lean_azimuth_deg, 1)),
        flags,
        inside_plot: inside,
        volume_m3: None,
        stem_volume_m3: None,
        branch_volume_m3: None,
        qsm_cylinders: 0,
        qsm_dbh_cm: None,
        qsm_stem_length_m: None,
        qsm_top_m: None,
        qsm_coverage: None,
        qsm_branch_length_m: None,
        qsm_branches_by_order: Vec::new(),
        qsm_status: None,
        qsm_reason: None,
        branch_stem_ratio: None,
        carbon: TreeCarbon::default(),
    }
}

/// The model's figures and its QC on a tree's row, rounded as reported.
fn with_model(row: &mut TreeRow, model: Option<&qsm::Qsm>, qc: Option<&qsm::QsmQc>) {
    let r6 = |v: f64| round(v, 6);
    row.volume_m3 = model.map(|q| r6(q.volume_m3));
    row.branch_volume_m3 = model.map(|q| r6(q.branch_volume_m3));
    row.qsm_cylinders = model.map_or(0, |q| q.cylinders.len());
    row.qsm_dbh_cm = model.and_then(|q| q.dbh_cm).map(|d| round(d, 2));
    row.qsm_stem_length_m = model.map(|q| round(q.stem_length_m, 3));
    row.qsm_top_m = model.map(|q| round(q.top_m, 3));
    row.qsm_coverage = model.and_then(|q| q.coverage).map(|c| round(c, 3));
    row.qsm_branch_length_m = model.map(|q| round(q.branch_length_m, 3));
    row.qsm_branches_by_order = model.map_or(Vec::new(), |q| q.branches_by_order.clone());
    row.qsm_status = qc.map(|q| q.status);
    row.qsm_reason = qc.and_then(|q| q.reason.clone());
    row.branch_stem_ratio = qc.and_then(|q| q.branch_stem_ratio).map(|r| round(r, 3));
}

/// A stem's curve rows: each section with its taper fit.
fn curve_rows(id: u32, s: &dbh::Stem) -> impl Iterator<Item = CurveRow> + '_ {
    s.curve
        .iter()
        .zip(s.taper.iter().cloned())
        .map(move |(c, (taper, flags))| CurveRow {
            tree_id: id,
            height_m: c.height_m,
            diameter_cm: round(c.diameter_cm, 2),
            fit_rmse_cm: round(c.rmse_cm, 3),
            arc_deg: round(c.arc_deg, 1),
            n_points: c.points,
            taper_cm: Some(round(taper, 2)),
            flags,
        })
}

/// A tree's cylinders in world coordinates.
fn world_model(id: u32, q: qsm::Qsm, o: [f64; 3]) -> TreeQsm {
    let cylinders = q
        .cylinders
        .into_iter()
        .map(|mut c| {
            c.start = [o[0] + c.start[0], o[1] + c.start[1], o[2] + c.start[2]];
            c
        })
        .collect();
    TreeQsm {
        tree_id: id,
        cylinders,
    }
}

fn round(v: f64, digits: i32) -> f64 {
    let k = 10f64.powi(digits);
    (v * k).round() / k
}

/// Plot area from the declared geometry, else (when `area_from_hull`) the convex hull of the
/// ground points.
pub(crate) fn plot_area(
    plot: &PlotContext,
    area_from_hull: bool,
    ground_hull_m2: f64,
) -> (Option<f64>, String) {
    if let Some(g) = &plot.geometry {
        return (Some(g.area_ha()), "geometry".into());
    }
    if area_from_hull && ground_hull_m2 > 0.0 {
        (Some(ground_hull_m2 / 1e4), "cloud_hull".into())
    } else {
        (None, "none".into())
    }
}

/// Basal area (m² ha⁻¹) and stems per hectare of the trees inside the plot.
pub fn stand(trees: &[TreeRow], area_ha: Option<f64>) -> (Option<f64>, Option<f64>, usize) {
    let inside: Vec<&TreeRow> = trees.iter().filter(|t| t.inside_plot).collect();
    let ba: f64 = inside
        .iter()
        .filter_map(|t| t.dbh_cm)
        .map(|d| std::f64::consts::PI * (d / 200.0).powi(2))
        .sum();
    (
        area_ha.map(|a| ba / a),
        area_ha.map(|a| inside.len() as f64 / a),
        inside.len(),
    )
}

/// A detected tree as inventory matching sees it.
impl From<&TreeRow> for inventory::Obs {
    fn from(t: &TreeRow) -> inventory::Obs {
        inventory::Obs {
            id: t.tree_id.to_string(),
            x: t.x,
            y: t.y,
            dbh_cm: t.dbh_cm,
            height_m: t.height_m,
        }
    }
}

/// A reported tree as the biomass stage sees it.
impl From<&TreeRow> for biomass::TreeInput {
    fn from(t: &TreeRow) -> biomass::TreeInput {
        biomass::TreeInput {
            dbh_cm: t.dbh_cm,
            height_m: t.height_m,
            height_sd_m: t.height_sd_m,
            dbh_err_cm: t.fit_rmse_cm,
            volume_m3: t.stem_volume_m3,
            // Only a model that passed its QC carries the whole-tree volume.
            whole_volume_m3: t
                .volume_m3
                .filter(|_| t.qsm_status == Some(qsm::QsmStatus::Ok)),
            species: None,
            wood_density: None,
            inside: t.inside_plot,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classified_points_carry_wood_labels_only_where_a_model_gave_them() {
        let cloud = Cloud::from_world(&[[0.0, 0.0, 0.0], [0.0, 0.0, 5.0], [3.0, 0.0, 5.0]], 0);
        let hag = [0.0, 5.0, 5.0];
        let members = vec![vec![1u32]];
        let labelled = classified(&cloud, &hag, &members, &[vec![true]], 0.1);
        assert_eq!(labelled.wood, vec![false, true, false]);
        assert_eq!(labelled.tree, vec![0, 1, 0]);
        // No tree models (QSM off): no labels at all, not "leaf" everywhere.
        assert!(classified(&cloud, &hag, &members, &[], 0.1).wood.is_empty());
    }
}
