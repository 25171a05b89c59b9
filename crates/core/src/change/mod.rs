//! Change between campaigns: a plot scanned again, its later campaign co-registered into the
//! frame of the earlier one (`epoch`, refined by ICP on ground and lower stems: `icp`), the
//! trees matched one to one (`matching`), and the
//! growth and carbon change per tree and per plot with a paired Monte Carlo (`growth`), and
//! the surface change between the two clouds with a level of detection (`m3c2`; on the
//! campaigns' ground: `surface`).
//!
//! A use case above the per-plot chain: it reads two finished runs (`Epoch`, with the
//! ground and lower stems a run keeps), never a stage's cloud. Pure: the caller (`app::change`)
//! reads the run directories.
use serde::{Deserialize, Serialize};

use crate::cloud::Cloud;
use crate::error::{Error, Result};
use crate::geometry::raster::Raster;
use crate::pipeline::output::{CurveRow, PlotStatus, PlotSummary, TreeRow};

pub mod epoch;
pub mod growth;
pub mod icp;
pub mod m3c2;
pub mod matching;
mod params;
pub mod surface;

pub use epoch::Coregistration;
pub use growth::{PlotChange, TreeChange};
pub use icp::{IcpParams, SurfaceIcp};
pub use matching::Fate;
pub use params::ChangeParams;
pub use surface::SurfaceChange;

/// A monument (marking pipe, buried stake, a target on one) as measured in one campaign, in
/// that campaign's frame (m).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Monument {
    /// Its name, the same in every campaign.
    pub id: String,
    /// Position in the campaign's frame (m).
    pub xyz: [f64; 3],
}

/// One tree of a finished run: its row and its stem-curve sections.
#[derive(Clone, Debug, Default)]
pub struct EpochTree {
    /// The tree as the run reported it.
    pub row: TreeRow,
    /// Its stem-curve sections, lowest first.
    pub sections: Vec<CurveRow>,
}

/// What the change reads of one campaign: a finished run and what the crew measured.
#[derive(Clone, Debug)]
pub struct Epoch {
    /// The campaign's label (its run directory, or its name in the plot).
    pub label: String,
    /// The run's plot summary.
    pub summary: PlotSummary,
    /// Its trees.
    pub trees: Vec<EpochTree>,
    /// Monuments measured in this campaign (empty: marker-free co-registration).
    pub monuments: Vec<Monument>,
    /// Its canopy height model, cells local to `summary.origin` (for stumps); `None` when
    /// the run wrote none.
    pub chm: Option<Raster>,
    /// Its ground (class 2) and lower stems (stable.laz, or an older run's classified.laz)
    /// for ICP and the terrain's M3C2; `None` when the run kept none.
    pub cloud: Option<Cloud>,
}

/// The change between two campaigns of a plot.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Change {
    /// The plot's name.
    pub plot: String,
    /// The plot's CRS; the positions are in the earlier campaign's frame.
    pub crs: String,
    /// The earlier (reference) campaign's label.
    pub from: String,
    /// The later campaign's label.
    pub to: String,
    /// Years between them; `null` when unknown (no rates then).
    pub years: Option<f64>,
    /// How the later campaign was put into the frame of the earlier one.
    pub coregistration: Coregistration,
    /// Every tree of either campaign with its fate and change.
    pub trees: Vec<TreeChange>,
    /// The plot's change in carbon and its components, with the paired interval.
    pub plot_change: PlotChange,
    /// The terrain's change (M3C2 on both campaigns' ground); `null` when a run kept no
    /// stable cloud or `terrain` is off.
    pub terrain: Option<SurfaceChange>,
    /// Whether the change can be used; `reason` says why not.
    pub ok: bool,
    /// Why the change cannot be used (the co-registration failed its QC).
    pub reason: Option<String>,
    /// The parameters used.
    pub params: ChangeParams,
}

/// The change from `from` to `to`: co-registration, matching, per-tree and plot change.
/// Campaigns of different plots, in different CRSs, or without a measured stock are errors
/// naming the problem.
pub fn run(from: &Epoch, to: &Epoch, years: Option<f64>, p: &ChangeParams) -> Result<Change> {
    p.validate()?;
    compatible(from, to)?;
    let years = years
        .or((p.years > 0.0).then_some(p.years))
        .or_else(|| dated_interval(from, to));
    if let Some(y) = years.filter(|y| !(y.is_finite() && *y > 0.0)) {
        return Err(Error::invalid(format!(
            "the interval between the campaigns must be positive years, not {y}"
        )));
    }
    let (coregistration, to_from) = epoch::coregister(from, to, p)?;
    let pairs = matching::assign(from, to, &to_from, years, p);
    let (trees, plot_change) = growth::change(from, to, &pairs, &to_from, years, p)?;
    let terrain = if p.terrain {
        let error = coregistration.error_at_radius_m;
        surface::terrain(from, to, &to_from, error, &p.m3c2)?
    } else {
        None
    };
    let reason = (!coregistration.pass).then(|| {
        format!(
            "co-registration failed its QC: {}",
            coregistration.reasons.join("; ")
        )
    });
    Ok(Change {
        plot: from.summary.plot.clone(),
        crs: from.summary.crs.clone(),
        from: from.label.clone(),
        to: to.label.clone(),
        years,
        ok: coregistration.pass,
        reason,
        coregistration,
        trees,
        plot_change,
        terrain,
        params: p.clone(),
    })
}

/// Years between the campaigns' dates, when both runs carry one.
fn dated_interval(from: &Epoch, to: &Epoch) -> Option<f64> {
    let year = |e: &Epoch| e.summary.campaign.as_ref().and_then(|c| c.year());
    Some(year(to)? - year(from)?)
}

/// Two campaigns can be compared: the same plot, the same CRS, two campaigns, both measured.
fn compatible(a: &Epoch, b: &Epoch) -> Result<()> {
    let (sa, sb) = (&a.summary, &b.summary);
    if let (Some(ca), Some(cb)) = (&sa.campaign, &sb.campaign)
        && ca.label == cb.label
    {
        return Err(Error::invalid(format!(
            "one campaign only: both runs are of campaign {}",
            ca.label
        )));
    }
    if sa.plot != sb.plot {
        return Err(Error::invalid(format!(
            "campaigns of different plots: {} is plot '{}', {} is plot '{}'",
            a.label, sa.plot, b.label, sb.plot
        )));
    }
    if sa.crs != sb.crs {
        return Err(Error::invalid(format!(
            "incompatible CRS: {} is in {}, {} in {}",
            a.label, sa.crs, b.label, sb.crs
        )));
    }
    for (e, s) in [(a, sa), (b, sb)] {
        if s.status != PlotStatus::Ok || s.carbon.is_none() {
            return Err(Error::invalid(format!(
                "campaign {} has no measured stock (status {}{})",
                e.label,
                s.status.as_str(),
                s.reason
                    .as_ref()
                    .map(|r| format!(": {r}"))
                    .unwrap_or_default()
            )));
        }
    }
    if sa.area_ha.is_none_or(|a| !(a > 0.0)) {
        return Err(Error::invalid(format!(
            "campaign {} has no plot area: per-hectare change needs one",
            a.label
        )));
    }
    Ok(())
}
