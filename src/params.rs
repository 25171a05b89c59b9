//! Every tunable of the pipeline, with its default, in one typed tree.
//!
//! A run records the full resolved tree plus the software version (`Provenance`) so that a
//! verification team can reproduce any number. Overrides arrive as partial JSON and are merged
//! over the defaults; unknown keys are rejected with their path.
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use utoipa::ToSchema;

use crate::error::{Error, Result};

pub const VERSION: &str = env!("CARGO_PKG_VERSION");

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    pub clean: CleanParams,
    pub ground: GroundParams,
    pub stems: StemParams,
    pub dbh: DbhParams,
    pub height: HeightParams,
    pub biomass: BiomassParams,
    pub matching: MatchParams,
    pub register: RegisterParams,
    pub qsm: QsmParams,
}

/// Cleaning and subsampling.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct CleanParams {
    /// Voxel-centroid subsampling edge (m); 0 disables. 1 cm keeps stem surfaces intact.
    pub voxel_m: f64,
    /// Minimum point spacing after voxelling (m); 0 disables.
    pub min_distance_m: f64,
    /// Statistical outlier removal: neighbours per point.
    pub sor_k: usize,
    /// Statistical outlier removal: drop points whose mean neighbour distance exceeds mean + n·σ.
    pub sor_sigma: f64,
    /// Points with no neighbour within this radius are removed (m); 0 disables.
    pub canopy_isolated_radius_m: f64,
    /// Strict isolated-point radius (m), raised to 3 × point spacing; 0 disables. Points
    /// failing it (or SOR) are kept for the canopy but not used for stems.
    pub isolated_radius_m: f64,
    /// Points (besides itself) a point needs within `isolated_radius_m` to be kept.
    pub isolated_min_neighbours: usize,
}

impl Default for CleanParams {
    fn default() -> Self {
        CleanParams {
            voxel_m: 0.01,
            min_distance_m: 0.0,
            sor_k: 8,
            sor_sigma: 3.0,
            canopy_isolated_radius_m: 0.5,
            isolated_radius_m: 0.1,
            isolated_min_neighbours: 2,
        }
    }
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum GroundMethod {
    /// Cloth simulation filter (Zhang et al. 2016).
    Csf,
    /// Hierarchical lowest-point grid with TIN densification.
    Hierarchical,
}

/// Ground filter and terrain rasters.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct GroundParams {
    pub method: GroundMethod,
    /// CSF cloth grid spacing (m).
    pub cloth_resolution_m: f64,
    /// CSF rigidness 1 (steep terrain) … 3 (flat terrain): constraint passes per step.
    pub rigidness: u32,
    /// CSF integration time step.
    pub time_step: f64,
    /// CSF maximum iterations.
    pub iterations: u32,
    /// Points within this height of the cloth (or TIN) are ground (m).
    pub class_threshold_m: f64,
    /// Snap movable cloth particles next to fixed ones on steep slopes.
    pub slope_smooth: bool,
    /// Coarsest cell of the hierarchical filter (m).
    pub coarse_cell_m: f64,
    /// DTM raster cell (m).
    pub dtm_cell_m: f64,
    /// DSM / CHM raster cell (m).
    pub dsm_cell_m: f64,
}

impl Default for GroundParams {
    fn default() -> Self {
        GroundParams {
            method: GroundMethod::Csf,
            cloth_resolution_m: 0.5,
            rigidness: 2,
            time_step: 0.65,
            iterations: 500,
            class_threshold_m: 0.25,
            slope_smooth: true,
            coarse_cell_m: 4.0,
            dtm_cell_m: 0.25,
            dsm_cell_m: 0.25,
        }
    }
}

/// Stem detection in a horizontal slice above ground.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct StemParams {
    /// Slice bottom above ground (m).
    pub slice_min_m: f64,
    /// Slice top above ground (m).
    pub slice_max_m: f64,
    /// Neighbourhood radius for normals / eigenvalue features (m).
    pub feature_radius_m: f64,
    /// Keep points whose normal is at least this horizontal (1 − |n_z|).
    pub min_verticality: f64,
    /// Clustering link distance (m).
    pub cluster_eps_m: f64,
    /// Vertical link reach as a multiple of the plan link distance (≥ 1): stem pieces split by
    /// occlusion along the height still join.
    pub cluster_z_reach: f64,
    /// Smallest stem cluster (points).
    pub min_cluster_points: usize,
    /// A stem must cover this fraction of the slice height.
    pub min_extent_frac: f64,
    /// Largest axis tilt from vertical (degrees).
    pub max_lean_deg: f64,
    /// Plausible diameter range (m).
    pub min_diameter_m: f64,
    pub max_diameter_m: f64,
    /// Split a cluster whose top falls into separate stems (a fork below the slice top) into
    /// one candidate per stem. Off for `single_tree` plots, which are one tree by definition.
    pub split_forks: bool,
}

impl Default for StemParams {
    fn default() -> Self {
        StemParams {
            slice_min_m: 1.0,
            slice_max_m: 3.0,
            feature_radius_m: 0.05,
            min_verticality: 0.6,
            cluster_eps_m: 0.05,
            cluster_z_reach: 2.0,
            min_cluster_points: 40,
            min_extent_frac: 0.4,
            max_lean_deg: 35.0,
            min_diameter_m: 0.04,
            max_diameter_m: 1.6,
            split_forks: true,
        }
    }
}

/// Diameter fitting at breast height and along the stem.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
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
        }
    }
}

/// Tree height from the canopy above each stem's extended axis.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct HeightParams {
    /// Fallback radius around the extended axis when no canopy peak is found (m).
    pub search_radius_m: f64,
    /// Largest distance from the extended axis to the tree's top (m).
    pub max_radius_m: f64,
    /// A canopy peak is no lower than any cell within this distance (m).
    pub peak_window_m: f64,
}

impl Default for HeightParams {
    fn default() -> Self {
        HeightParams { search_radius_m: 0.75, max_radius_m: 2.5, peak_window_m: 0.75 }
    }
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum BiomassRoute {
    /// Chave et al. 2014 pantropical, AGB = 0.0673 (ρ D² H)^0.976.
    Chave2014,
    /// Stem volume × wood density × biomass expansion factor.
    Volume,
    /// Volume when a volume exists, otherwise Chave 2014.
    Auto,
    /// Chave et al. 2005 with height, dry forest: 0.112 (ρ D² H)^0.916.
    #[serde(rename = "chave2005_dry")]
    Chave2005Dry,
    /// Chave et al. 2005 with height, moist forest: 0.0509 ρ D² H.
    #[serde(rename = "chave2005_moist")]
    Chave2005Moist,
    /// Chave et al. 2005 with height, wet forest: 0.0776 (ρ D² H)^0.940.
    #[serde(rename = "chave2005_wet")]
    Chave2005Wet,
    /// The user's equations (`equations`), matched by species, then genus, then `*`.
    User,
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum EquationForm {
    /// AGB = a · D^b
    Power,
    /// AGB = exp(a + b · ln D)
    Log,
}

/// A published species or group equation, AGB in kg from DBH in cm.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct UserEquation {
    /// Binomial, genus, or `*` for any tree.
    pub taxon: String,
    pub form: EquationForm,
    pub a: f64,
    pub b: f64,
    /// Residual standard error in log space (Monte Carlo); 0 for none.
    #[serde(default)]
    pub rse: f64,
    /// DBH range (cm) the equation was fitted on; trees outside get no estimate from it.
    #[serde(default)]
    pub dbh_min_cm: Option<f64>,
    #[serde(default)]
    pub dbh_max_cm: Option<f64>,
}

impl UserEquation {
    pub fn eval(&self, d_cm: f64) -> f64 {
        match self.form {
            EquationForm::Power => self.a * d_cm.powf(self.b),
            EquationForm::Log => (self.a + self.b * d_cm.ln()).exp(),
        }
    }
}

/// Biomass, carbon and uncertainty.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct BiomassParams {
    pub route: BiomassRoute,
    /// Carbon fraction of dry biomass (IPCC 2006 default 0.47).
    pub carbon_fraction: f64,
    /// Carbon fraction SD for Monte Carlo (IPCC range 0.44–0.50 ≈ ±2σ).
    pub carbon_fraction_sd: f64,
    /// Wood density when no species/genus/family match (g cm⁻³).
    pub default_wood_density: f64,
    /// SD of the default wood density (g cm⁻³).
    pub default_wood_density_sd: f64,
    /// Biomass expansion factor from stem to whole-tree above-ground biomass (volume route).
    pub bef: f64,
    /// Monte Carlo draws.
    pub draws: usize,
    /// Monte Carlo seed.
    pub seed: u64,
    /// DBH measurement SD floor (cm), added to the fit RMSE.
    pub dbh_sd_cm: f64,
    /// Height measurement SD as a fraction of height.
    pub height_sd_frac: f64,
    /// Root-to-shoot ratio for below-ground biomass; 0 disables.
    pub root_shoot: f64,
    /// Take the ratio from IPCC 2006 Table 4.4 by the plot's forest type and AGB class
    /// (falls back to `root_shoot` for a forest type without an entry).
    pub root_shoot_ipcc: bool,
    /// User allometric equations (route `user`, or `auto` when one matches).
    pub equations: Vec<UserEquation>,
    /// Carbon fraction by species or genus (e.g. `{"Pinus": 0.51}`), over `carbon_fraction`.
    pub carbon_fraction_by_taxon: std::collections::BTreeMap<String, f64>,
}

impl Default for BiomassParams {
    fn default() -> Self {
        BiomassParams {
            route: BiomassRoute::Auto,
            carbon_fraction: 0.47,
            carbon_fraction_sd: 0.015,
            default_wood_density: 0.5,
            default_wood_density_sd: 0.1,
            bef: 1.3,
            draws: 1000,
            seed: 42,
            dbh_sd_cm: 0.5,
            height_sd_frac: 0.1,
            root_shoot: 0.0,
            root_shoot_ipcc: false,
            equations: Vec::new(),
            carbon_fraction_by_taxon: Default::default(),
        }
    }
}

/// Scan registration and georeferencing (used when the plot's `registration.mode` asks).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct RegisterParams {
    /// Nominal radius of the sphere targets (m); 0.0725 m for the common 145 mm spheres.
    pub target_radius_m: f64,
    /// Largest |free-fit − nominal| radius, and centre shift between fits, of a target (m).
    pub target_radius_tol_m: f64,
    /// Half-width of the inlier shell around a sphere's surface (m).
    pub target_inlier_m: f64,
    /// Fewest inlier points for a sphere to count as a target.
    pub target_min_points: usize,
    /// Two target constellations agree when their pairwise distances differ by less (m).
    pub match_tolerance_m: f64,
    /// QC pass/fail threshold on the target RMSE and the georeferencing check RMSE (m).
    pub max_rmse_m: f64,
    /// Finest ICP voxel (m); coarser levels double it.
    pub icp_voxel_m: f64,
    /// Correspondence distance of the coarsest ICP level (m); each finer level divides it by 3.
    pub icp_max_distance_m: f64,
    /// ICP levels, coarse to fine.
    pub icp_levels: usize,
    /// Iteration cap per level.
    pub icp_max_iterations: usize,
    /// Fraction of correspondences kept (smallest residuals) each iteration.
    pub icp_trim: f64,
    /// A level stops when the RMSE changes by less than this between iterations (m).
    pub icp_tolerance_m: f64,
    /// Surface variation λ₀/Σλ below which a patch is stable (ground, stem bark); foliage is above.
    pub icp_max_variation: f64,
    /// A control point whose leave-one-out residual exceeds this is a gross error (m).
    pub gcp_gross_m: f64,
    /// Fit scale too (7-parameter Helmert); false gives the 6-parameter rigid transform.
    pub gcp_scale: bool,
}

impl Default for RegisterParams {
    fn default() -> Self {
        RegisterParams {
            target_radius_m: 0.0725,
            target_radius_tol_m: 0.01,
            target_inlier_m: 0.005,
            target_min_points: 30,
            match_tolerance_m: 0.02,
            max_rmse_m: 0.01,
            icp_voxel_m: 0.02,
            icp_max_distance_m: 1.0,
            icp_levels: 4,
            icp_max_iterations: 30,
            icp_trim: 0.9,
            icp_tolerance_m: 1e-4,
            icp_max_variation: 0.02,
            gcp_gross_m: 0.05,
            gcp_scale: true,
        }
    }
}

impl RegisterParams {
    /// `(voxel, correspondence distance)` per ICP level, coarse to fine.
    pub fn icp_levels(&self) -> Vec<(f64, f64)> {
        (0..self.icp_levels)
            .map(|k| {
                let up = (self.icp_levels - 1 - k) as i32;
                (self.icp_voxel_m * 2f64.powi(up), self.icp_max_distance_m / 3f64.powi(k as i32))
            })
            .collect()
    }
}

/// Tree segmentation, leaf/wood separation and the cylinder model (QSM).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct QsmParams {
    /// Build segmentation, wood masks and QSMs at all (they cost more than the stem map).
    pub enabled: bool,
    /// Keep each tree's segmented points for export (`trees/tree_<id>.laz` from `process`).
    pub export_points: bool,
    /// Voxel edge of the plot graph that assigns points to trees (m).
    pub segment_voxel_m: f64,
    /// Longest jump the plot graph makes across empty space (m).
    pub segment_gap_m: f64,
    /// Points below this height above ground belong to no tree (m).
    pub segment_min_height_m: f64,
    /// Neighbourhood radii of the leaf/wood features, smallest first (m).
    pub wood_radii_m: Vec<f64>,
    /// A point is wood when its scattering λ₃/λ₁ stays below this at some scale.
    pub wood_max_scattering: f64,
    /// Cover patch (voxel) edge of the QSM graph (m).
    pub patch_m: f64,
    /// Longest gap the QSM graph bridges within a tree (m).
    pub max_gap_m: f64,
    /// Width of the geodesic shells whose pieces become cylinders (m): the cylinder length.
    pub shell_m: f64,
    /// Points a shell piece needs for a circle fit; fewer take the taper line.
    pub min_fit_points: usize,
    /// Inlier half-width of the cylinder circle fits (m).
    pub fit_inlier_m: f64,
    /// Arc a circle fit must cover to be trusted (degrees).
    pub min_arc_deg: f64,
    /// Smallest cylinder radius (m): twigs are thinner than the scan can resolve.
    pub min_radius_m: f64,
    /// A fitted radius further than this fraction from its branch's taper line is replaced
    /// (a third of it on the stem).
    pub taper_tolerance: f64,
}

impl Default for QsmParams {
    fn default() -> Self {
        QsmParams {
            enabled: true,
            export_points: false,
            segment_voxel_m: 0.1,
            segment_gap_m: 0.3,
            segment_min_height_m: 0.2,
            wood_radii_m: vec![0.05, 0.1],
            wood_max_scattering: 0.12,
            patch_m: 0.02,
            max_gap_m: 0.15,
            shell_m: 0.08,
            min_fit_points: 12,
            fit_inlier_m: 0.01,
            min_arc_deg: 120.0,
            min_radius_m: 0.003,
            taper_tolerance: 0.35,
        }
    }
}

/// Matching detected trees to a field inventory.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct MatchParams {
    /// Largest position distance for a match (m).
    pub max_distance_m: f64,
    /// DBH errors beyond this are counted separately as gross (cm).
    pub gross_error_cm: f64,
}

impl Default for MatchParams {
    fn default() -> Self {
        MatchParams { max_distance_m: 0.5, gross_error_cm: 8.0 }
    }
}

impl Params {
    /// Defaults with a partial JSON object merged over them.
    pub fn with_overrides(overrides: Option<&serde_json::Value>) -> Result<Params> {
        Params::layered(&[overrides])
    }

    /// Defaults with several partial objects merged over them in order (later wins).
    pub fn layered(layers: &[Option<&serde_json::Value>]) -> Result<Params> {
        let mut base = serde_json::to_value(Params::default())?;
        for o in layers.iter().flatten() {
            if !o.is_object() && !o.is_null() {
                return Err(Error::invalid("params must be a JSON object"));
            }
            merge(&mut base, o);
        }
        let p: Params = serde_json::from_value(base).map_err(|e| Error::invalid(format!("params: {e}")))?;
        p.check()?;
        Ok(p)
    }

    /// Rejects values no stage can work with: every number must be finite and inside the
    /// physical range its stage can use; the error names each field that is not.
    pub fn check(&self) -> Result<()> {
        let mut c = Check::default();
        self.clean.validate(&mut c);
        self.ground.validate(&mut c);
        self.stems.validate(&mut c);
        self.dbh.validate(&mut c);
        self.height.validate(&mut c);
        self.biomass.validate(&mut c);
        self.matching.validate(&mut c);
        self.register.validate(&mut c);
        self.qsm.validate(&mut c);
        c.finish("params")
    }
}

/// Range checks that collect the path of every field that fails.
#[derive(Default)]
pub struct Check {
    errors: Vec<String>,
}

impl Check {
    /// `v` must be finite and within `lo..=hi`.
    pub fn range(&mut self, field: &str, v: f64, lo: f64, hi: f64) {
        if !(v.is_finite() && v >= lo && v <= hi) {
            self.errors.push(format!("{field} = {v} must be within {lo}..{hi}"));
        }
    }

    /// A count within `lo..=hi`.
    pub fn count(&mut self, field: &str, v: usize, lo: usize, hi: usize) {
        if !(lo..=hi).contains(&v) {
            self.errors.push(format!("{field} = {v} must be within {lo}..{hi}"));
        }
    }

    /// A condition between fields.
    pub fn holds(&mut self, ok: bool, what: &str) {
        if !ok {
            self.errors.push(what.to_string());
        }
    }

    /// `Err` naming every failed field under `root`, or `Ok`.
    pub fn finish(self, root: &str) -> Result<()> {
        if self.errors.is_empty() {
            return Ok(());
        }
        let list: Vec<String> = self.errors.iter().map(|e| format!("{root}.{e}")).collect();
        Err(Error::invalid(list.join("; ")))
    }
}

impl CleanParams {
    fn validate(&self, c: &mut Check) {
        c.range("clean.voxel_m", self.voxel_m, 0.0, 0.5);
        c.range("clean.min_distance_m", self.min_distance_m, 0.0, 1.0);
        c.count("clean.sor_k", self.sor_k, 0, 100);
        c.range("clean.sor_sigma", self.sor_sigma, 0.0, 20.0);
        c.range("clean.canopy_isolated_radius_m", self.canopy_isolated_radius_m, 0.0, 10.0);
        c.range("clean.isolated_radius_m", self.isolated_radius_m, 0.0, 1.0);
        c.count("clean.isolated_min_neighbours", self.isolated_min_neighbours, 0, 100);
    }
}

impl GroundParams {
    fn validate(&self, c: &mut Check) {
        c.range("ground.cloth_resolution_m", self.cloth_resolution_m, 0.05, 10.0);
        c.count("ground.rigidness", self.rigidness as usize, 1, 3);
        c.range("ground.time_step", self.time_step, 0.01, 2.0);
        c.count("ground.iterations", self.iterations as usize, 1, 10_000);
        c.range("ground.class_threshold_m", self.class_threshold_m, 0.01, 5.0);
        c.range("ground.coarse_cell_m", self.coarse_cell_m, 0.2, 100.0);
        c.range("ground.dtm_cell_m", self.dtm_cell_m, 0.01, 10.0);
        c.range("ground.dsm_cell_m", self.dsm_cell_m, 0.01, 10.0);
    }
}

impl StemParams {
    fn validate(&self, c: &mut Check) {
        c.range("stems.slice_min_m", self.slice_min_m, 0.0, 10.0);
        c.range("stems.slice_max_m", self.slice_max_m, 0.2, 20.0);
        c.holds(self.slice_max_m > self.slice_min_m, "stems.slice_max_m must lie above stems.slice_min_m");
        c.range("stems.feature_radius_m", self.feature_radius_m, 0.005, 1.0);
        c.range("stems.min_verticality", self.min_verticality, 0.0, 1.0);
        c.range("stems.cluster_eps_m", self.cluster_eps_m, 0.005, 1.0);
        c.range("stems.cluster_z_reach", self.cluster_z_reach, 1.0, 10.0);
        c.count("stems.min_cluster_points", self.min_cluster_points, 3, 1_000_000);
        c.range("stems.min_extent_frac", self.min_extent_frac, 0.0, 1.0);
        c.range("stems.max_lean_deg", self.max_lean_deg, 0.0, 80.0);
        c.range("stems.min_diameter_m", self.min_diameter_m, 0.005, 5.0);
        c.range("stems.max_diameter_m", self.max_diameter_m, 0.01, 10.0);
        c.holds(self.max_diameter_m > self.min_diameter_m, "stems.max_diameter_m must exceed stems.min_diameter_m");
    }
}

impl DbhParams {
    fn validate(&self, c: &mut Check) {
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
    }
}

impl HeightParams {
    fn validate(&self, c: &mut Check) {
        c.range("height.search_radius_m", self.search_radius_m, 0.0, 20.0);
        c.range("height.max_radius_m", self.max_radius_m, 0.0, 50.0);
        c.range("height.peak_window_m", self.peak_window_m, 0.05, 10.0);
    }
}

impl BiomassParams {
    fn validate(&self, c: &mut Check) {
        c.range("biomass.carbon_fraction", self.carbon_fraction, 0.3, 0.65);
        c.range("biomass.carbon_fraction_sd", self.carbon_fraction_sd, 0.0, 0.1);
        c.range("biomass.default_wood_density", self.default_wood_density, 0.05, 1.6);
        c.range("biomass.default_wood_density_sd", self.default_wood_density_sd, 0.0, 0.5);
        c.range("biomass.bef", self.bef, 1.0, 5.0);
        c.count("biomass.draws", self.draws, 1, 1_000_000);
        c.range("biomass.dbh_sd_cm", self.dbh_sd_cm, 0.0, 10.0);
        c.range("biomass.height_sd_frac", self.height_sd_frac, 0.0, 1.0);
        c.range("biomass.root_shoot", self.root_shoot, 0.0, 2.0);
        for (k, e) in self.equations.iter().enumerate() {
            let f = |n: &str| format!("biomass.equations[{k}].{n}");
            c.holds(!e.taxon.trim().is_empty(), &format!("{} must name a binomial, a genus or *", f("taxon")));
            c.range(&f("a"), e.a, -1e6, 1e6);
            c.range(&f("b"), e.b, -100.0, 100.0);
            c.range(&f("rse"), e.rse, 0.0, 2.0);
            for (n, v) in [("dbh_min_cm", e.dbh_min_cm), ("dbh_max_cm", e.dbh_max_cm)] {
                if let Some(v) = v {
                    c.range(&f(n), v, 0.0, 1500.0);
                }
            }
            if let (Some(lo), Some(hi)) = (e.dbh_min_cm, e.dbh_max_cm) {
                c.holds(lo < hi, &format!("{} must be below {}", f("dbh_min_cm"), f("dbh_max_cm")));
            }
        }
        for (taxon, cf) in &self.carbon_fraction_by_taxon {
            c.range(&format!("biomass.carbon_fraction_by_taxon.{taxon}"), *cf, 0.3, 0.65);
        }
    }
}

impl RegisterParams {
    fn validate(&self, c: &mut Check) {
        c.range("register.target_radius_m", self.target_radius_m, 0.005, 1.0);
        c.range("register.target_radius_tol_m", self.target_radius_tol_m, 0.0, 0.5);
        c.range("register.target_inlier_m", self.target_inlier_m, 0.0005, 0.1);
        c.count("register.target_min_points", self.target_min_points, 3, 1_000_000);
        c.range("register.match_tolerance_m", self.match_tolerance_m, 0.001, 1.0);
        c.range("register.max_rmse_m", self.max_rmse_m, 0.0001, 10.0);
        c.range("register.icp_voxel_m", self.icp_voxel_m, 0.001, 2.0);
        c.range("register.icp_max_distance_m", self.icp_max_distance_m, 0.001, 100.0);
        c.count("register.icp_levels", self.icp_levels, 1, 10);
        c.count("register.icp_max_iterations", self.icp_max_iterations, 1, 1000);
        c.range("register.icp_trim", self.icp_trim, 0.05, 1.0);
        c.range("register.icp_tolerance_m", self.icp_tolerance_m, 1e-7, 1.0);
        c.range("register.icp_max_variation", self.icp_max_variation, 0.0, 1.0 / 3.0);
        c.range("register.gcp_gross_m", self.gcp_gross_m, 0.0001, 100.0);
    }
}

impl QsmParams {
    fn validate(&self, c: &mut Check) {
        c.range("qsm.segment_voxel_m", self.segment_voxel_m, 0.01, 2.0);
        c.range("qsm.segment_gap_m", self.segment_gap_m, 0.0, 5.0);
        c.range("qsm.segment_min_height_m", self.segment_min_height_m, 0.0, 10.0);
        c.count("qsm.wood_radii_m (count)", self.wood_radii_m.len(), 1, 8);
        for (k, r) in self.wood_radii_m.iter().enumerate() {
            c.range(&format!("qsm.wood_radii_m[{k}]"), *r, 0.005, 2.0);
        }
        c.range("qsm.wood_max_scattering", self.wood_max_scattering, 0.0, 1.0);
        c.range("qsm.patch_m", self.patch_m, 0.002, 0.5);
        c.range("qsm.max_gap_m", self.max_gap_m, 0.0, 2.0);
        c.range("qsm.shell_m", self.shell_m, 0.01, 2.0);
        c.count("qsm.min_fit_points", self.min_fit_points, 3, 100_000);
        c.range("qsm.fit_inlier_m", self.fit_inlier_m, 0.0005, 0.2);
        c.range("qsm.min_arc_deg", self.min_arc_deg, 0.0, 360.0);
        c.range("qsm.min_radius_m", self.min_radius_m, 0.0, 0.5);
        c.range("qsm.taper_tolerance", self.taper_tolerance, 0.0, 5.0);
    }
}

impl MatchParams {
    fn validate(&self, c: &mut Check) {
        c.range("matching.max_distance_m", self.max_distance_m, 0.01, 20.0);
        c.range("matching.gross_error_cm", self.gross_error_cm, 0.0, 100.0);
    }
}

fn merge(base: &mut serde_json::Value, over: &serde_json::Value) {
    match (base, over) {
        (serde_json::Value::Object(b), serde_json::Value::Object(o)) => {
            for (k, v) in o {
                match b.get_mut(k) {
                    Some(slot) if slot.is_object() && v.is_object() => merge(slot, v),
                    _ => {
                        b.insert(k.clone(), v.clone());
                    }
                }
            }
        }
        (_, serde_json::Value::Null) => {}
        (b, o) => *b = o.clone(),
    }
}

/// What produced a result: enough to reproduce it.
#[derive(Clone, Debug, Serialize, Deserialize, ToSchema)]
pub struct Provenance {
    pub software: String,
    pub version: String,
    /// SHA-256 of the canonical JSON of `params`.
    pub params_sha256: String,
    pub params: Params,
}

impl Provenance {
    pub fn new(params: &Params) -> Provenance {
        // Params holds plain numbers, strings and maps with string keys: serialising cannot fail.
        let json = serde_json::to_vec(params).unwrap_or_else(|e| format!("unserialisable params: {e}").into_bytes());
        Provenance {
            software: "tlscarbon".into(),
            version: VERSION.into(),
            params_sha256: hex::encode(Sha256::digest(&json)),
            params: params.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_merge_and_unknown_keys_fail() {
        let o = serde_json::json!({"dbh": {"height_m": 1.37}});
        let p = Params::with_overrides(Some(&o)).unwrap();
        assert_eq!(p.dbh.height_m, 1.37);
        assert_eq!(p.dbh.band_half_m, DbhParams::default().band_half_m);
        let bad = serde_json::json!({"dbh": {"hieght_m": 1.37}});
        let e = Params::with_overrides(Some(&bad)).unwrap_err().to_string();
        assert!(e.contains("hieght_m"), "{e}");
    }

    #[test]
    fn out_of_range_and_absurd_values_are_named() {
        for (json, field) in [
            (r#"{"biomass":{"root_shoot":-5}}"#, "params.biomass.root_shoot"),
            (r#"{"dbh":{"height_m":-1}}"#, "params.dbh.height_m"),
            (r#"{"biomass":{"default_wood_density":1e308}}"#, "params.biomass.default_wood_density"),
            (r#"{"qsm":{"patch_m":0}}"#, "params.qsm.patch_m"),
            (r#"{"ground":{"rigidness":0}}"#, "params.ground.rigidness"),
            (r#"{"biomass":{"carbon_fraction_by_taxon":{"Pinus":7}}}"#, "params.biomass.carbon_fraction_by_taxon.Pinus"),
        ] {
            let e = Params::with_overrides(Some(&serde_json::from_str(json).unwrap())).unwrap_err().to_string();
            assert!(e.contains(field), "{json}: {e}");
        }
        // Two bad fields: both named.
        let e = Params::with_overrides(Some(&serde_json::json!({"clean": {"voxel_m": -1}, "stems": {"max_lean_deg": 100}}))).unwrap_err().to_string();
        assert!(e.contains("clean.voxel_m") && e.contains("stems.max_lean_deg"), "{e}");
        Params::default().check().unwrap();
    }

    #[test]
    fn provenance_hash_tracks_params() {
        let a = Provenance::new(&Params::default());
        let mut p = Params::default();
        p.clean.voxel_m = 0.02;
        assert_ne!(a.params_sha256, Provenance::new(&p).params_sha256);
        assert_eq!(a.params_sha256, Provenance::new(&Params::default()).params_sha256);
    }
}
