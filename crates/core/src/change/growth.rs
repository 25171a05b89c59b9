//! Per-tree change (ΔDBH from paired stem sections, ΔH, Δ stem volume, ΔAGB, ΔC, each with
//! its minimum detectable change) and the plot's change in carbon, split into growth of
//! survivors, ingrowth, mortality and harvest, with a paired Monte Carlo: the errors common to
//! both campaigns (a tree's allometry residual and wood density, the carbon fraction) drawn
//! once per tree and draw, the measurement errors of each campaign independently.
use nalgebra::Vector3;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::matching::{Fate, Pairing};
use super::{ChangeParams, Epoch, EpochTree};
use crate::error::{Error, Result};
use crate::pipeline::biomass::{
    BiomassParams, CO2_PER_C, Interval, Model, Resolved, Sources, TreeErrors, TreeInput, WdLevel,
    carbon_fraction_draws, choose, tree_rng,
};
use crate::pipeline::qsm::QsmStatus;
use crate::pipeline::register::rigid::Similarity;

/// The two-sided 95 % normal quantile: the MDC is this many SDs of the change.
const Z95: f64 = 1.959_964;
/// kg in a Mg: a unit conversion.
const KG_PER_MG: f64 = 1000.0;

/// One tree's fate and change between the campaigns.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct TreeChange {
    /// Its id in the earlier campaign's run.
    pub from_id: Option<u32>,
    /// Its id in the later campaign's run.
    pub to_id: Option<u32>,
    /// `survivor`, `died`, `felled`, `ingrowth` or `ambiguous`.
    pub fate: Fate,
    /// Why that fate.
    pub reason: String,
    /// Distance of the matched stems after co-registration (m).
    pub distance_m: Option<f64>,
    /// Stem position in the earlier campaign's frame (m).
    pub x: f64,
    /// See `x`.
    pub y: f64,
    /// Counted in the plot's change (inside the plot).
    pub inside_plot: bool,
    /// DBH in the earlier campaign (cm).
    pub dbh_from_cm: Option<f64>,
    /// DBH in the later campaign (cm).
    pub dbh_to_cm: Option<f64>,
    /// DBH change from the stem sections paired at the same heights above the terrain (cm).
    pub d_dbh_cm: Option<f64>,
    /// Its minimum detectable change at 95 %, from both campaigns' section fits (cm).
    pub d_dbh_mdc_cm: Option<f64>,
    /// Stem sections paired (0: the change is the difference of the two breast-height fits).
    pub sections_paired: usize,
    /// Height in the earlier campaign (m).
    pub height_from_m: Option<f64>,
    /// Height in the later campaign (m).
    pub height_to_m: Option<f64>,
    /// Height change (m).
    pub d_height_m: Option<f64>,
    /// Its minimum detectable change at 95 % (m), from the height SD of both campaigns.
    pub d_height_mdc_m: Option<f64>,
    /// Stem volume change (m³).
    pub d_stem_volume_m3: Option<f64>,
    /// Above-ground biomass change (kg).
    pub d_agb_kg: Option<f64>,
    /// Carbon change, above and below ground (kg C).
    pub d_carbon_kg: Option<f64>,
    /// Its paired Monte Carlo 2.5 % quantile (kg C).
    pub d_carbon_p2_5_kg: Option<f64>,
    /// Its paired Monte Carlo 97.5 % quantile (kg C).
    pub d_carbon_p97_5_kg: Option<f64>,
    /// `dbh_below_mdc`, `dbh_shrank`, `dbh_too_fast`, `dbh_unpaired`, `height_below_mdc`,
    /// `height_dropped`, `no_biomass`.
    pub flags: Vec<String>,
}

/// One component of the plot's change.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Component {
    /// `growth` (of survivors), `ingrowth`, `mortality` or `harvest`.
    pub name: String,
    /// Trees in it (inside the plot, with a biomass).
    pub trees: usize,
    /// Its carbon change (Mg C ha⁻¹; mortality and harvest negative).
    pub carbon_mg_ha: Interval,
}

/// What the difference of the two campaigns' stock intervals would say, as if independent.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct NaiveDifference {
    /// The earlier campaign's stock (Mg C ha⁻¹).
    pub from_mg_ha: Interval,
    /// The later campaign's stock (Mg C ha⁻¹).
    pub to_mg_ha: Interval,
    /// Difference of their means (Mg C ha⁻¹).
    pub difference_mg_ha: f64,
    /// Its SD, the two stocks' SDs in quadrature (Mg C ha⁻¹).
    pub sd_mg_ha: f64,
    /// 2.5 % bound (Mg C ha⁻¹).
    pub p2_5: f64,
    /// 97.5 % bound (Mg C ha⁻¹).
    pub p97_5: f64,
}

/// The plot's carbon change between the campaigns.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct PlotChange {
    /// Area of the per-hectare values, the earlier campaign's (ha).
    pub area_ha: f64,
    /// Carbon change, paired Monte Carlo (Mg C ha⁻¹).
    pub carbon_mg_ha: Interval,
    /// The same per year (Mg C ha⁻¹ yr⁻¹); `null` when the interval is unknown.
    pub carbon_mg_ha_yr: Option<Interval>,
    /// CO₂ equivalent of the change (Mg CO₂e ha⁻¹).
    pub co2e_mg_ha: Interval,
    /// Growth of survivors, ingrowth, mortality, harvest.
    pub components: Vec<Component>,
    /// The naive difference of the two stock intervals, for comparison.
    pub naive: NaiveDifference,
    /// Width of the paired 95 % interval over the naive one's.
    pub width_ratio: f64,
    /// Trees inside left out: no biomass model for them, or a fate that cannot be told.
    pub trees_left_out: usize,
    /// Monte Carlo draws.
    pub draws: usize,
    /// Monte Carlo seed.
    pub seed: u64,
}

/// A tree's above-ground biomass in each campaign per draw (kg), for the plot's sums.
struct Draws {
    from: Option<Vec<f64>>,
    to: Option<Vec<f64>>,
    carbon_fraction: f64,
}

/// The per-tree rows and the plot's change of `pairs`.
pub fn change(
    from: &Epoch,
    to: &Epoch,
    pairs: &[Pairing],
    to_from: &Similarity,
    years: Option<f64>,
    p: &ChangeParams,
) -> Result<(Vec<TreeChange>, PlotChange)> {
    let bp = BiomassParams {
        draws: p.draws,
        seed: p.seed,
        ..from.summary.provenance.params.biomass.clone()
    };
    let carbon = |e: &Epoch| {
        e.summary
            .carbon
            .clone()
            .ok_or_else(|| Error::invalid(format!("campaign {} has no stock", e.label)))
    };
    let (ca, cb) = (carbon(from)?, carbon(to)?);
    let rs = ca.root_shoot;
    let mut rows = Vec::with_capacity(pairs.len());
    let mut draws = Vec::with_capacity(pairs.len());
    for (k, pair) in pairs.iter().enumerate() {
        let a = pair.from.map(|i| &from.trees[i]);
        let b = pair.to.map(|j| &to.trees[j]);
        let mut row = measured(pair, a, b, years, p, &bp);
        if a.is_none() {
            // A new tree's position, in the earlier frame like every other.
            if let Some(b) = b {
                let q = to_from.apply(&Vector3::new(b.row.x, b.row.y, b.row.z_ground));
                (row.x, row.y) = (q.x, q.y);
            }
        }
        let dd = row.d_dbh_cm.zip(row.d_dbh_mdc_cm.map(|m| m / Z95));
        // A standing dead tree's stem is dead wood, not live biomass: it loses all its carbon.
        let live = b.filter(|_| pair.fate != Fate::Died);
        let d = tree_draws(k, a, live, dd, &bp);
        if let Some(d) = &d {
            let cf = d.carbon_fraction * (1.0 + rs);
            let point = point_agb(a, live, row.d_dbh_cm, &bp);
            row.d_agb_kg = Some(point);
            row.d_carbon_kg = Some(point * cf);
            let per: Vec<f64> = (0..bp.draws)
                .map(|n| (at(&d.to, n) - at(&d.from, n)) * cf)
                .collect();
            let i = Interval::of(per);
            row.d_carbon_p2_5_kg = Some(i.p2_5);
            row.d_carbon_p97_5_kg = Some(i.p97_5);
        } else {
            row.flags.push("no_biomass".into());
        }
        rows.push(row);
        draws.push(d);
    }
    let area_ha = from.summary.area_ha.unwrap_or(f64::NAN);
    let mut plot = plot_change(&rows, &draws, &bp, rs, area_ha, years);
    plot.naive = naive(&ca.carbon_mg_ha, &cb.carbon_mg_ha);
    plot.width_ratio =
        (plot.carbon_mg_ha.p97_5 - plot.carbon_mg_ha.p2_5) / (plot.naive.p97_5 - plot.naive.p2_5);
    Ok((rows, plot))
}

/// Draw `n` of a tree's biomass in one campaign; 0 when absent from it.
fn at(d: &Option<Vec<f64>>, n: usize) -> f64 {
    d.as_ref().map_or(0.0, |v| v[n])
}

/// The tree's row without its biomass: positions, DBH from paired sections, height, volume,
/// and their flags.
fn measured(
    pair: &Pairing,
    a: Option<&EpochTree>,
    b: Option<&EpochTree>,
    years: Option<f64>,
    p: &ChangeParams,
    bp: &BiomassParams,
) -> TreeChange {
    let (ra, rb) = (a.map(|t| &t.row), b.map(|t| &t.row));
    let mut row = TreeChange {
        from_id: ra.map(|r| r.tree_id),
        to_id: rb.map(|r| r.tree_id),
        fate: pair.fate,
        reason: pair.reason.clone(),
        distance_m: pair.distance_m,
        x: ra.or(rb).map_or(f64::NAN, |r| r.x),
        y: ra.or(rb).map_or(f64::NAN, |r| r.y),
        inside_plot: ra.or(rb).is_some_and(|r| r.inside_plot),
        dbh_from_cm: ra.and_then(|r| r.dbh_cm),
        dbh_to_cm: rb.and_then(|r| r.dbh_cm),
        height_from_m: ra.and_then(|r| r.height_m),
        height_to_m: rb.and_then(|r| r.height_m),
        ..Default::default()
    };
    let (Some(a), Some(b)) = (a, b) else {
        return row;
    };
    match paired_sections(a, b, p) {
        Some((dd, sd, n)) => {
            row.d_dbh_cm = Some(dd);
            row.d_dbh_mdc_cm = Some(Z95 * sd);
            row.sections_paired = n;
        }
        None => {
            row.flags.push("dbh_unpaired".into());
            if let (Some(da), Some(db)) = (a.row.dbh_cm, b.row.dbh_cm) {
                let sd = section_sd(a.row.fit_rmse_cm, a.row.n_points, p).hypot(section_sd(
                    b.row.fit_rmse_cm,
                    b.row.n_points,
                    p,
                ));
                row.d_dbh_cm = Some(db - da);
                row.d_dbh_mdc_cm = Some(Z95 * sd);
            }
        }
    }
    if let (Some(dd), Some(mdc)) = (row.d_dbh_cm, row.d_dbh_mdc_cm) {
        if dd.abs() < mdc {
            row.flags.push("dbh_below_mdc".into());
        }
        if dd < -mdc {
            row.flags.push("dbh_shrank".into());
        }
        if years.is_some_and(|y| dd > p.max_growth_cm_yr * y + mdc) {
            row.flags.push("dbh_too_fast".into());
        }
    }
    if let (Some(ha), Some(hb)) = (row.height_from_m, row.height_to_m) {
        let dh = hb - ha;
        let mdc = Z95 * bp.height_sd_frac * ha.hypot(hb);
        row.d_height_m = Some(dh);
        row.d_height_mdc_m = Some(mdc);
        if dh.abs() < mdc {
            row.flags.push("height_below_mdc".into());
        }
        if dh < -p.max_height_drop_m {
            row.flags.push("height_dropped".into());
        }
    }
    row.d_stem_volume_m3 = a
        .row
        .stem_volume_m3
        .zip(b.row.stem_volume_m3)
        .map(|(va, vb)| vb - va);
    row
}

/// One section diameter's SD (cm): the circle's diameter error from its residual and point
/// count, at least `section_sd_cm`.
fn section_sd(rmse_cm: Option<f64>, n: usize, p: &ChangeParams) -> f64 {
    let fit = rmse_cm.map_or(0.0, |r| 2.0 * r / (n.max(1) as f64).sqrt());
    fit.max(p.section_sd_cm)
}

/// Mean diameter change of the clean sections at the same heights above the terrain within
/// `section_min_m..section_max_m` (cm), its SD and the sections paired.
fn paired_sections(a: &EpochTree, b: &EpochTree, p: &ChangeParams) -> Option<(f64, f64, usize)> {
    let usable = |s: &&crate::pipeline::output::CurveRow| {
        s.flags.is_empty() && (p.section_min_m..=p.section_max_m).contains(&s.height_m)
    };
    let mut diffs = Vec::new();
    let mut var = 0.0;
    for sa in a.sections.iter().filter(usable) {
        let Some(sb) = b
            .sections
            .iter()
            .filter(usable)
            .find(|sb| (sb.height_m - sa.height_m).abs() <= p.section_pair_m)
        else {
            continue;
        };
        diffs.push(sb.diameter_cm - sa.diameter_cm);
        var += section_sd(Some(sa.fit_rmse_cm), sa.n_points, p).powi(2)
            + section_sd(Some(sb.fit_rmse_cm), sb.n_points, p).powi(2);
    }
    let n = diffs.len();
    (n > 0).then(|| {
        (
            diffs.iter().sum::<f64>() / n as f64,
            var.sqrt() / n as f64,
            n,
        )
    })
}

/// What the biomass models read of a tree; the later campaign's DBH is the earlier one plus
/// the paired change when there is one.
fn input(t: &EpochTree, dbh_cm: Option<f64>) -> TreeInput {
    let r = &t.row;
    let ok = r.qsm_status == Some(QsmStatus::Ok);
    TreeInput {
        dbh_cm: dbh_cm.or(r.dbh_cm),
        height_m: r.height_m,
        height_sd_m: r.height_sd_m,
        dbh_err_cm: r.fit_rmse_cm,
        volume_m3: r.stem_volume_m3,
        whole_volume_m3: r.volume_m3.filter(|_| ok),
        species: r.carbon.species.clone(),
        wood_density: Some(r.carbon.wood_density),
        inside: r.inside_plot,
    }
}

/// The wood density the run resolved for the tree, with its SD.
fn resolved(t: &EpochTree) -> Resolved {
    Resolved {
        rho: t.row.carbon.wood_density,
        rho_sd: t.row.carbon.wd_sd,
        level: WdLevel::User,
        species: t.row.carbon.species.clone(),
    }
}

/// A tree in one campaign as its biomass model sees it.
struct Modelled {
    model: Model,
    /// The DBH (cm) and height (m) the model is evaluated at.
    dbh_cm: f64,
    height_m: f64,
    /// Its measurement and common error distributions.
    errors: TreeErrors,
}

/// The tree's model (the biomass stage's choice for its route), `None` when it has none.
fn modelled(t: &EpochTree, dbh: Option<f64>, bp: &BiomassParams) -> Option<Modelled> {
    let i = input(t, dbh);
    let r = resolved(t);
    let model = choose(bp, &i, r.species.as_deref())?;
    let (dbh_cm, height_m) = model.inputs(&i)?;
    let errors = TreeErrors::of(&i, &r, &model, bp, Sources::ALL);
    Some(Modelled {
        model,
        dbh_cm,
        height_m,
        errors,
    })
}

/// The later DBH a paired change gives.
fn later_dbh(a: Option<&EpochTree>, d_dbh: Option<f64>) -> Option<f64> {
    a.and_then(|a| a.row.dbh_cm)
        .zip(d_dbh)
        .map(|(d, dd)| d + dd)
}

/// The point change of a tree's AGB (kg): later minus earlier, 0 for a side it is absent from.
fn point_agb(
    a: Option<&EpochTree>,
    b: Option<&EpochTree>,
    d_dbh: Option<f64>,
    bp: &BiomassParams,
) -> f64 {
    let eval = |t: &EpochTree, dbh| {
        modelled(t, dbh, bp).map_or(0.0, |m| {
            m.model
                .eval(bp, t.row.carbon.wood_density, m.dbh_cm, m.height_m)
        })
    };
    b.map_or(0.0, |b| eval(b, later_dbh(a, d_dbh))) - a.map_or(0.0, |a| eval(a, None))
}

/// A tree's AGB draws in each campaign it stands in: wood density and allometry residual drawn
/// once per draw for both, each campaign's DBH and height measured independently (the later
/// DBH as the earlier draw plus the paired change and its own error).
fn tree_draws(
    k: usize,
    a: Option<&EpochTree>,
    b: Option<&EpochTree>,
    d_dbh: Option<(f64, f64)>,
    bp: &BiomassParams,
) -> Option<Draws> {
    let ma = match a {
        Some(a) => Some(modelled(a, None, bp)?),
        None => None,
    };
    let mb = match b {
        Some(b) => Some(modelled(b, later_dbh(a, d_dbh.map(|d| d.0)), bp)?),
        None => None,
    };
    let host = a.or(b)?;
    let rho0 = host.row.carbon.wood_density;
    let mut rng = tree_rng(bp.seed, k);
    // The paired DBH change's own error (cm, from both campaigns' section fits) replaces the
    // later campaign's DBH draw: the DBH's measurement error is the stem's in both.
    let paired = d_dbh.and_then(|(_, sd)| Normal::new(0.0, sd.max(1e-12)).ok());
    let (mut from, mut to) = (Vec::new(), Vec::new());
    let common = ma.as_ref().or(mb.as_ref()).map(|m| &m.errors);
    for _ in 0..bp.draws {
        let (da, ha) = ma.as_ref().map_or((0.0, 0.0), |m| {
            m.errors.measured(&mut rng, m.dbh_cm, m.height_m)
        });
        let (rho, e) = common.map_or((rho0, 0.0), |c| c.common(&mut rng, rho0));
        if let Some(m) = &ma {
            from.push(m.model.eval(bp, rho, da, ha) * e.exp());
        }
        if let Some(m) = &mb {
            let (db_own, hb) = m.errors.measured(&mut rng, m.dbh_cm, m.height_m);
            let d = match (&ma, &paired) {
                (Some(a), Some(n)) => da + (m.dbh_cm - a.dbh_cm) + n.sample(&mut rng),
                _ => db_own,
            };
            to.push(m.model.eval(bp, rho, d.max(0.1), hb) * e.exp());
        }
    }
    Some(Draws {
        from: ma.map(|_| from),
        to: mb.map(|_| to),
        carbon_fraction: host.row.carbon.carbon_fraction,
    })
}

/// The component a fate's change belongs to; `None` for a fate that cannot be told.
fn component(f: Fate, matched: bool) -> Option<&'static str> {
    match f {
        Fate::Survivor => Some("growth"),
        Fate::Ambiguous if matched => Some("growth"),
        Fate::Ambiguous => None,
        Fate::Died => Some("mortality"),
        Fate::Felled => Some("harvest"),
        Fate::Ingrowth => Some("ingrowth"),
    }
}

/// The plot's change per draw, whole and by component, over the trees inside (Mg C ha⁻¹):
/// the carbon fraction's deviation is one per draw for every tree and both campaigns (a tree
/// that died has no later draws: it loses all its carbon).
fn plot_change(
    rows: &[TreeChange],
    draws: &[Option<Draws>],
    bp: &BiomassParams,
    rs: f64,
    area_ha: f64,
    years: Option<f64>,
) -> PlotChange {
    let cf = carbon_fraction_draws(bp);
    let per_ha = 1.0 / (KG_PER_MG * area_ha);
    let names = ["growth", "ingrowth", "mortality", "harvest"];
    let mut sums = vec![vec![0.0; bp.draws]; names.len()];
    let mut counts = [0usize; 4];
    let mut left_out = 0;
    for (row, d) in rows.iter().zip(draws) {
        if !row.inside_plot {
            continue;
        }
        let fate = row.fate;
        let matched = row.from_id.is_some() && row.to_id.is_some();
        let (Some(d), Some(name)) = (d, component(fate, matched)) else {
            left_out += 1;
            continue;
        };
        let c = names.iter().position(|n| *n == name).unwrap_or(0);
        counts[c] += 1;
        for (n, s) in sums[c].iter_mut().enumerate() {
            let f = d.carbon_fraction + cf[n] - bp.carbon_fraction;
            *s += (at(&d.to, n) - at(&d.from, n)) * (1.0 + rs) * f * per_ha;
        }
    }
    let total: Vec<f64> = (0..bp.draws)
        .map(|n| sums.iter().map(|s| s[n]).sum())
        .collect();
    let carbon = Interval::of(total);
    PlotChange {
        area_ha,
        carbon_mg_ha_yr: years.map(|y| carbon.scaled(1.0 / y)),
        co2e_mg_ha: carbon.scaled(CO2_PER_C),
        carbon_mg_ha: carbon,
        components: names
            .iter()
            .zip(sums)
            .zip(counts)
            .map(|((n, s), trees)| Component {
                name: n.to_string(),
                trees,
                carbon_mg_ha: Interval::of(s),
            })
            .collect(),
        naive: naive(&Interval::default(), &Interval::default()),
        width_ratio: f64::NAN,
        trees_left_out: left_out,
        draws: bp.draws,
        seed: bp.seed,
    }
}

/// The difference of two stock intervals taken as independent: means subtracted, SDs in
/// quadrature, a normal 95 % interval.
fn naive(from: &Interval, to: &Interval) -> NaiveDifference {
    let diff = to.mean - from.mean;
    let sd = from.sd.hypot(to.sd);
    NaiveDifference {
        from_mg_ha: from.clone(),
        to_mg_ha: to.clone(),
        difference_mg_ha: diff,
        sd_mg_ha: sd,
        p2_5: diff - Z95 * sd,
        p97_5: diff + Z95 * sd,
    }
}
