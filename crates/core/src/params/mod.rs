//! Every tunable of the pipeline, with its default, in one typed tree.
//!
//! Each algorithm owns its parameters: the structs live beside their stages (`pipeline::clean`,
//! `pipeline::ground`, …), with their defaults and their own `validate`; this module only
//! assembles them, layers partial JSON over the defaults (unknown keys rejected with their
//! path), applies the plot-kind presets, and records the provenance: the full resolved tree,
//! its SHA-256 and the software version, so that a verification team can reproduce any number.
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

pub mod check;
pub mod provenance;

pub use crate::pipeline::biomass::{BiomassParams, BiomassRoute, EquationForm, UserEquation};
pub use crate::pipeline::clean::CleanParams;
pub use crate::pipeline::dbh::DbhParams;
pub use crate::pipeline::fusion::FusionParams;
pub use crate::pipeline::ground::{
    AutoFilterParams, CsfParams, DtmQcParams, GroundFilter, GroundParams, GroundSource,
    HierarchicalParams, PtdParams,
};
pub use crate::pipeline::height::HeightParams;
pub use crate::pipeline::inventory::MatchParams;
pub use crate::pipeline::leafwood::LeafWoodParams;
pub use crate::pipeline::noise::NoiseParams;
pub use crate::pipeline::qsm::QsmParams;
pub use crate::pipeline::register::params::RegisterParams;
pub use crate::pipeline::segment::SegmentParams;
pub use crate::pipeline::stable::StableParams;
pub use crate::pipeline::stems::StemParams;
pub use crate::pipeline::survey::SurveyParams;
pub use crate::pipeline::tiles::TileParams;
pub use check::Check;
pub use provenance::{Provenance, VERSION};

/// The whole parameter tree; one member per algorithm.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    pub clean: CleanParams,
    pub noise: NoiseParams,
    pub ground: GroundParams,
    pub stems: StemParams,
    pub dbh: DbhParams,
    pub height: HeightParams,
    /// The plot's height–diameter model, for the heights the scan did not see.
    pub height_model: crate::pipeline::height_model::HdParams,
    pub segment: SegmentParams,
    pub leafwood: LeafWoodParams,
    pub qsm: QsmParams,
    pub biomass: BiomassParams,
    pub matching: MatchParams,
    pub register: RegisterParams,
    /// Cutting big plots into buffered tiles.
    pub tiles: TileParams,
    /// Where the plot's data-derived figures are measured, once for the whole plot.
    pub survey: SurveyParams,
    /// What a run keeps of its ground and lower stems for a later campaign's change.
    pub stable: StableParams,
    /// Tops from a UAV or airborne lidar cloud of the plot (scans in `plot.aerial_scans`).
    pub fusion: FusionParams,
    /// Tree tops and crowns of a canopy seen from above (UAV and airborne plots).
    pub crowns: crate::pipeline::crowns::CrownsParams,
    /// Area-based lidar metrics on a grid and over given footprints (UAV and airborne plots).
    pub grid: crate::pipeline::grid::GridParams,
}

/// What a plot of one segmented tree changes: it is one tree by definition (no fork split,
/// the whole cloud is that tree and its height), it may have no terrain (the stem base is the
/// ground, so nothing lies below the ground either: no low-noise filter), and it has no area
/// of its own.
pub(crate) fn single_tree_preset() -> serde_json::Value {
    serde_json::json!({
        "noise": {"low": false},
        "stems": {"split_forks": false},
        "ground": {"stem_base_fallback": true},
        "height": {"from_whole_cloud": true},
        "segment": {"whole_cloud": true},
        "biomass": {"area_from_hull": false},
    })
}

impl Params {
    /// Defaults with a partial JSON object merged over them.
    #[cfg(test)]
    pub(crate) fn with_overrides(overrides: Option<&serde_json::Value>) -> Result<Params> {
        Params::layered(&[overrides])
    }

    /// Defaults with several partial objects merged over them in order (later wins).
    pub(crate) fn layered(layers: &[Option<&serde_json::Value>]) -> Result<Params> {
        let mut base = serde_json::to_value(Params::default())?;
        for o in layers.iter().flatten() {
            if !o.is_object() && !o.is_null() {
                return Err(Error::invalid("params must be a JSON object"));
            }
            merge(&mut base, o);
        }
        let p: Params =
            serde_json::from_value(base).map_err(|e| Error::invalid(format!("params: {e}")))?;
        p.check()?;
        Ok(p)
    }

    /// Rejects values no stage can work with: every number must be finite and inside the
    /// physical range its stage can use; the error names each field that is not.
    pub fn check(&self) -> Result<()> {
        let mut c = Check::default();
        self.clean.validate(&mut c);
        self.noise.validate(&mut c);
        self.ground.validate(&mut c);
        self.stems.validate(&mut c);
        self.dbh.validate(&mut c);
        self.height.validate(&mut c);
        self.height_model.validate(&mut c);
        self.segment.validate(&mut c);
        self.leafwood.validate(&mut c);
        self.qsm.validate(&mut c);
        self.biomass.validate(&mut c);
        self.matching.validate(&mut c);
        self.register.validate(&mut c);
        self.tiles.validate(&mut c);
        self.survey.validate(&mut c);
        self.stable.validate(&mut c);
        self.fusion.validate(&mut c);
        self.crowns.validate(&mut c);
        self.grid.validate(&mut c);
        c.finish("params")
    }
}

/// Deep merge of `over` into `base`; an object naming another `method` than the base replaces
/// it whole (an algorithm's parameters do not mix with another's).
fn merge(base: &mut serde_json::Value, over: &serde_json::Value) {
    let switches = |b: &serde_json::Value, o: &serde_json::Value| {
        o.get("method").is_some_and(|m| b.get("method") != Some(m))
    };
    match (base, over) {
        (b, o) if b.is_object() && o.is_object() && switches(b, o) => *b = o.clone(),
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
            (
                r#"{"biomass":{"root_shoot":-5}}"#,
                "params.biomass.root_shoot",
            ),
            (r#"{"dbh":{"height_m":-1}}"#, "params.dbh.height_m"),
            (
                r#"{"biomass":{"default_wood_density":1e308}}"#,
                "params.biomass.default_wood_density",
            ),
            (r#"{"qsm":{"patch_m":0}}"#, "params.qsm.patch_m"),
            (
                r#"{"ground":{"filter":{"method":"csf","rigidness":0}}}"#,
                "params.ground.filter.rigidness",
            ),
            (
                r#"{"biomass":{"carbon_fraction_by_taxon":{"Pinus":7}}}"#,
                "params.biomass.carbon_fraction_by_taxon.Pinus",
            ),
        ] {
            let e = Params::with_overrides(Some(&serde_json::from_str(json).unwrap()))
                .unwrap_err()
                .to_string();
            assert!(e.contains(field), "{json}: {e}");
        }
        // Two bad fields: both named.
        let e = Params::with_overrides(Some(
            &serde_json::json!({"clean": {"voxel_m": -1}, "stems": {"max_lean_deg": 100}}),
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("clean.voxel_m") && e.contains("stems.max_lean_deg"),
            "{e}"
        );
        Params::default().check().unwrap();
    }

    #[test]
    fn an_algorithm_switch_replaces_its_parameters() {
        let p = Params::with_overrides(Some(&serde_json::json!({"ground": {"filter": {"method": "hierarchical", "coarse_cell_m": 8.0}}}))).unwrap();
        assert_eq!(
            p.ground.filter,
            GroundFilter::Hierarchical(HierarchicalParams { coarse_cell_m: 8.0 })
        );
        let p = Params::with_overrides(Some(
            &serde_json::json!({"ground": {"filter": {"method": "csf", "rigidness": 3}}}),
        ))
        .unwrap();
        assert!(matches!(
            p.ground.filter,
            GroundFilter::Csf(CsfParams { rigidness: 3, .. })
        ));
        // Without a method the default (auto) keeps its own fields.
        let p = Params::with_overrides(Some(
            &serde_json::json!({"ground": {"filter": {"csf": {"rigidness": 3}}}}),
        ))
        .unwrap();
        assert!(matches!(p.ground.filter, GroundFilter::Auto(ref a) if a.csf.rigidness == 3));
        let e = Params::with_overrides(Some(
            &serde_json::json!({"ground": {"filter": {"method": "hierarchical", "rigidness": 3}}}),
        ))
        .unwrap_err()
        .to_string();
        assert!(e.contains("rigidness"), "{e}");
    }

    #[test]
    fn provenance_hash_tracks_params() {
        let a = Provenance::new(&Params::default());
        let mut p = Params::default();
        p.clean.voxel_m = 0.02;
        assert_ne!(a.params_sha256, Provenance::new(&p).params_sha256);
        assert_eq!(
            a.params_sha256,
            Provenance::new(&Params::default()).params_sha256
        );
    }
}
