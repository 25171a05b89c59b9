//! The quality flags of a tree: why a number deserves a second look. Stages raise them; the
//! report carries them.
use serde::{Deserialize, Serialize};

/// A quality flag of a tree: why a number deserves a second look.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Flag {
    /// The breast-height circle covers less than `dbh.min_arc_deg` of arc.
    LowArc,
    /// Its RMSE is above `dbh.max_rmse_frac` of the radius.
    HighRmse,
    /// Fewer than `dbh.min_points` inliers.
    FewPoints,
    /// The stem leans more than `dbh.leaning_flag_deg`.
    Leaning,
    /// The stem stands outside the plot geometry (kept, not counted).
    OutsidePlot,
    /// The tree's top touches another tree's points: where one crown ends is uncertain.
    TopOccluded,
    /// Too few points of its own at the top: the height is the canopy model's.
    HeightFromChm,
    /// Its own crown hid the space just above its measured top from every scanner station
    /// (`height.sight`): the top may be higher, the height is a lower bound.
    TopUnseen,
    /// Other trees' crowns hid the space just above its measured top from every scanner
    /// station: the top may be higher, or be the one measured (a suppressed tree).
    TopHidden,
    /// The scan did not see its top (or measured it implausibly): the height is the plot's
    /// height–diameter model's (`height_source = hd_model`, `height_reason`).
    HeightModelled,
    /// Its species is unknown at every level of the wood density table (or it has none): the
    /// biomass took `biomass.default_wood_density`.
    WdDefault,
}

impl Flag {
    /// The name used in CSV and the database.
    pub fn as_str(&self) -> &'static str {
        match self {
            Flag::LowArc => "low_arc",
            Flag::HighRmse => "high_rmse",
            Flag::FewPoints => "few_points",
            Flag::Leaning => "leaning",
            Flag::OutsidePlot => "outside_plot",
            Flag::TopOccluded => "top_occluded",
            Flag::HeightFromChm => "height_from_chm",
            Flag::TopUnseen => "top_unseen",
            Flag::TopHidden => "top_hidden",
            Flag::HeightModelled => "height_modelled",
            Flag::WdDefault => "wd_default",
        }
    }

    /// `|`-joined names, as CSV and the database hold them.
    pub fn join(flags: &[Flag]) -> String {
        flags.iter().map(Flag::as_str).collect::<Vec<_>>().join("|")
    }
}
