//! One run plan: defaults, the plot kind's preset, the plot's parameters, the job's and the
//! command line's, resolved in one place into the parameters every stage reads plus the small
//! plot context the report needs. Stages never see the plot metadata itself.
use crate::error::Result;
use crate::params::{self, Params};
use crate::pipeline::register::RegistrationMode;
use crate::plot::control::Registration;
use crate::plot::{ForestType, Geometry, PlotKind, PlotMeta, Sensor};

/// Parses plot metadata and checks it whole: its fields ([`PlotMeta::from_json`]) and its
/// `params` as the run plan will layer them. What a portal or `process --plot` hands in.
pub fn plot_from_json(bytes: &[u8]) -> Result<PlotMeta> {
    let meta = PlotMeta::from_json(bytes)?;
    RunPlan::resolve(&meta, None, None)?;
    Ok(meta)
}

/// What the report and the carbon stage need to know of the plot.
#[derive(Clone, Debug)]
pub struct PlotContext {
    pub name: String,
    /// `local` or `EPSG:n`: the CRS of the world coordinates.
    pub crs: String,
    /// Outline: trees outside are flagged and not counted; its area is the plot area.
    pub geometry: Option<Geometry>,
    pub forest_type: Option<ForestType>,
    /// Species of trees without one.
    pub default_species: Option<String>,
    /// The campaign the scans are, dated.
    pub campaign: Option<crate::plot::CampaignTag>,
    /// The scans that are UAV or airborne lidar of the plot (`plot.aerial_scans`).
    pub aerial_scans: Vec<u16>,
    /// Where the scanner stood (world x, y; `plot.scanner_positions`).
    pub scanner_positions: Vec<[f64; 2]>,
    /// The plot's sensor.
    pub sensor: Sensor,
}

/// Resolved parameters, the plot context and the field control data of one run.
#[derive(Clone, Debug)]
pub struct RunPlan {
    pub params: Params,
    pub plot: PlotContext,
    /// Targets and control points measured in the field.
    pub control: Registration,
}

impl RunPlan {
    /// The plan of a plot moved into another frame (its outline and scanner positions with
    /// it).
    pub fn moved(&self, m: &crate::pipeline::fusion::PlanMotion) -> RunPlan {
        let at = |q: [f64; 2]| {
            let w = m.apply([q[0], q[1], 0.0]);
            [w[0], w[1]]
        };
        let mut plan = self.clone();
        plan.plot.geometry = self.plot.geometry.as_ref().map(|g| match g {
            Geometry::Circle { center, radius_m } => Geometry::Circle {
                center: at(*center),
                radius_m: *radius_m,
            },
            Geometry::Polygon { polygon } => Geometry::Polygon {
                polygon: polygon.iter().map(|q| at(*q)).collect(),
            },
        });
        plan.plot.scanner_positions = self.plot.scanner_positions.iter().map(|q| at(*q)).collect();
        plan
    }

    /// Layers, later winning: defaults; the plot kind's preset; the plot's `params`; the job's
    /// overrides; the caller's (command line) overrides; then the plot's top-level shortcuts
    /// (`carbon_fraction`, `biomass_route`). The result is range-checked.
    pub fn resolve(
        meta: &PlotMeta,
        job: Option<&serde_json::Value>,
        caller: Option<&serde_json::Value>,
    ) -> Result<RunPlan> {
        let preset = (meta.kind == PlotKind::SingleTree).then(params::single_tree_preset);
        let sensor = sensor_preset(meta.sensor);
        let mut p = Params::layered(&[
            sensor.as_ref(),
            preset.as_ref(),
            meta.params.as_ref(),
            job,
            caller,
        ])?;
        if let Some(cf) = meta.carbon_fraction {
            p.biomass.carbon_fraction = cf;
        }
        if let Some(r) = meta.biomass_route {
            p.biomass.route = r;
        }
        p.check()?;
        let plot = PlotContext {
            name: meta.name.clone(),
            crs: meta.crs.clone(),
            geometry: meta.geometry.clone(),
            forest_type: meta.forest_type,
            default_species: meta.default_species.clone(),
            campaign: crate::plot::CampaignTag::of(meta),
            aerial_scans: meta.aerial_scans.clone(),
            scanner_positions: meta.scanner_positions.clone(),
            sensor: meta.sensor,
        };
        Ok(RunPlan {
            params: p,
            plot,
            control: meta.registration.clone(),
        })
    }

    /// Whether `scans` scans are to be registered (or georeferenced) before processing: one
    /// scan has nothing to be registered to.
    pub fn registers(&self, scans: usize) -> bool {
        (self.params.register.mode != RegistrationMode::Registered && scans > 1)
            || !self.control.gcps.is_empty()
    }
}

/// What a sensor's plots change. TLS stations come back each in its own scanner frame, so a
/// plot of several TLS scans is registered (`auto`: targets, stems, or the pose as uploaded if
/// ICP confirms it) unless the plot says otherwise; handheld, UAV and airborne files of one plot
/// are parts of one already registered trajectory or flight.
fn sensor_preset(sensor: Sensor) -> Option<serde_json::Value> {
    (sensor == Sensor::Tls).then(|| serde_json::json!({"register": {"mode": "auto"}}))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_plot_is_refused_for_its_params_naming_the_field() {
        let e = plot_from_json(
            br#"{"name":"a","crs":"local","sensor":"TLS","params":{"biomass":{"root_shoot":-5}}}"#,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("biomass.root_shoot"), "{e}");
        assert!(plot_from_json(br#"{"name":"a","crs":"local","sensor":"TLS"}"#).is_ok());
    }
}
