//! What an area is asked: its name and CRS, its boundary, its calibration plots, the params
//! of its tiles' run and of its model (`tlscarbon area --request`, later `POST /v1/areas`).
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::AreaParams;
use crate::error::{Error, Result};
use crate::plot::{Geometry, Sensor};

/// A calibration plot of an area request: a `process` run's output directory, or a field
/// plot with its outline and carbon.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct PlotRef {
    /// A service plot's id (`POST /v1/areas`): its latest successful run calibrates, with
    /// its outline, carbon and trees. The command reads `run` instead.
    #[serde(default)]
    pub plot: Option<String>,
    /// A `process` run's output directory (relative to the request's folder): its plot.json
    /// gives the name, CRS, outline and carbon with its Monte Carlo standard deviation.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(value_type = Option<String>))]
    pub run: Option<PathBuf>,
    /// The plot's name (a field plot's; a run's comes from its plot.json).
    #[serde(default)]
    pub name: Option<String>,
    /// Its outline in the area's CRS (a field plot's, or a run whose plot.json has none).
    #[serde(default)]
    pub geometry: Option<Geometry>,
    /// Its carbon (Mg C ha⁻¹; a field plot's).
    #[serde(default)]
    pub carbon_mg_ha: Option<f64>,
    /// The carbon's standard error (Mg C ha⁻¹; a field plot's).
    #[serde(default)]
    pub sd_mg_ha: Option<f64>,
    /// A field plot's trees (CSV with `x_m`, `y_m`, `height_m`, `agb_kg`, as trees.csv; a
    /// run's are its trees.csv): the crowns are linked to them.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(value_type = Option<String>))]
    pub trees: Option<PathBuf>,
}

/// What `tlscarbon area` is asked: the area, its CRS, its calibration plots and params.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct AreaRequest {
    /// The area's name.
    pub name: String,
    /// Its CRS (`EPSG:n`): the tiles, the boundary and every plot are in it.
    pub crs: String,
    /// The tiles' sensor (`ALS` or `ULS`; default `ALS`).
    #[serde(default = "als")]
    pub sensor: Sensor,
    /// The boundary polygon in the CRS (default: every cell the tiles cover).
    #[serde(default)]
    pub boundary: Option<Vec<[f64; 2]>>,
    /// The calibration plots.
    pub plots: Vec<PlotRef>,
    /// Parameters of the tiles' run (`grid`, `ground`, `crowns`, `tiles`, …), as a plot's.
    #[serde(default)]
    pub params: Option<serde_json::Value>,
    /// The model and its Monte Carlo.
    #[serde(default)]
    pub area: AreaParams,
}

fn als() -> Sensor {
    Sensor::Als
}

impl AreaRequest {
    /// Parses and checks a request of `tlscarbon area` (files on this machine).
    pub fn from_json(bytes: &[u8]) -> Result<AreaRequest> {
        let r = Self::parse(bytes)?;
        if let Some(p) = r.plots.iter().find(|p| p.plot.is_some()) {
            return Err(Error::invalid(format!(
                "area request: plot `{}` names a service plot; the command reads a run's \
                 directory (`run`) or a field plot",
                p.plot.as_deref().unwrap_or_default()
            )));
        }
        if r.plots.is_empty() {
            return Err(no_plots());
        }
        Ok(r)
    }

    /// Parses and checks a request of `POST /v1/areas`: plots are the service's (`plot`) or
    /// field plots without files; none listed, they are chosen by location for each run.
    pub fn from_service_json(bytes: &[u8]) -> Result<AreaRequest> {
        let r = Self::parse(bytes)?;
        for (k, p) in r.plots.iter().enumerate() {
            if p.run.is_some() || p.trees.is_some() {
                return Err(Error::invalid(format!(
                    "area request: plots[{k}]: `run` and `trees` are files of the command; the \
                     service takes a plot id (`plot`) or a field plot's figures"
                )));
            }
        }
        Ok(r)
    }

    fn parse(bytes: &[u8]) -> Result<AreaRequest> {
        let r: AreaRequest = serde_json::from_slice(bytes)
            .map_err(|e| Error::invalid(format!("area request: {e}")))?;
        r.check()?;
        Ok(r)
    }

    fn check(&self) -> Result<()> {
        crate::crs::Crs::parse(&self.crs)
            .map_err(|e| Error::invalid(format!("area request: crs: {e}")))?;
        if !self.sensor.aerial() {
            return Err(Error::invalid(format!(
                "area request: sensor {} is not airborne or UAV lidar",
                self.sensor.name()
            )));
        }
        if let Some(b) = &self.boundary {
            let ok = b.len() >= 3 && b.iter().flatten().all(|v| v.is_finite());
            if !ok {
                return Err(Error::invalid(
                    "area request: boundary must be a polygon of 3 or more finite vertices",
                ));
            }
        }
        self.area.check()
    }
}

/// The error of an area with no calibration plot.
pub fn no_plots() -> Error {
    Error::invalid(
        "area request: no calibration plots: an area's model is calibrated on TLS or field \
         plots inside its coverage",
    )
}
