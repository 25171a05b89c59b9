//! Biomass and carbon against published numbers and real tables.
mod common;

use common::data;
use tlscarbon::params::{BiomassParams, BiomassRoute};
use tlscarbon::pipeline::biomass::{TreeInput, WdLevel, WoodDensity, chave2014, run};
use tlscarbon::plot::PlotMeta;

fn num(s: &str) -> Option<f64> {
    s.trim()
        .parse()
        .ok()
        .filter(|v: &f64| v.is_finite() && *v > 0.0)
}

#[test]
fn chave2014_reproduces_its_published_error_on_the_harvest_database() {
    let Some(d) = data() else { return };
    let mut r =
        csv::Reader::from_path(d.join("biomass/Allometry-database-2012m_data.csv")).unwrap();
    let h = r.headers().unwrap().clone();
    let col = |n: &str| h.iter().position(|c| c == n).unwrap();
    let (cd, ch, cw, ca) = (
        col("Trunk.diameter..cm."),
        col("Total.height..m."),
        col("Wood.specific.gravity"),
        col("Dry.total.AGB..kg."),
    );
    let res: Vec<f64> = r
        .records()
        .filter_map(|rec| {
            let rec = rec.ok()?;
            let (dd, hh, w, a) = (
                num(&rec[cd])?,
                num(&rec[ch])?,
                num(&rec[cw])?,
                num(&rec[ca])?,
            );
            Some((a / chave2014(w, dd, hh)).ln())
        })
        .collect();
    let n = res.len() as f64;
    let mean = res.iter().sum::<f64>() / n;
    let sd = (res.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
    eprintln!(
        "Chave 2014 on {} weighed trees: ln(observed/predicted) mean {mean:.4} SD {sd:.4}",
        res.len()
    );
    // Chave et al. 2014 fit eq. 4 on these 4 004 trees (4 016 rows with D, H, ρ, AGB here)
    // and report a residual standard error of 0.357.
    assert_eq!(res.len(), 4016);
    assert!((sd - 0.357).abs() < 0.01, "SD {sd}");
    assert!(mean.abs() < 0.1, "mean {mean}");
}

#[test]
fn gwdd_lookup_falls_back_species_genus_family() {
    let Some(d) = data() else { return };
    let path = d.join("biomass/wdData.csv");
    let table = tlscarbon::io::tables::wood_density(&path).unwrap();
    // Independent mean of the Pinus sylvestris records.
    let mut r = csv::Reader::from_path(&path).unwrap();
    let wd: Vec<f64> = r
        .records()
        .filter_map(|x| x.ok())
        .filter(|x| &x[1] == "Pinus" && &x[2] == "sylvestris")
        .filter_map(|x| x[3].parse().ok())
        .collect();
    assert!(!wd.is_empty());
    let mean = wd.iter().sum::<f64>() / wd.len() as f64;
    let (v, _, level) = table.lookup("Pinus sylvestris", None).unwrap();
    assert_eq!(level, WdLevel::Species);
    assert!((v - mean).abs() < 1e-12, "{v} vs {mean}");
    let (g, _, level) = table.lookup("Pinus notarealname", None).unwrap();
    assert_eq!(level, WdLevel::Genus);
    assert!((0.3..0.7).contains(&g), "Pinus genus mean {g}");
    let (_, _, level) = table
        .lookup("Notagenus notaspecies", Some("Pinaceae"))
        .unwrap();
    assert_eq!(level, WdLevel::Family);
    assert!(table.lookup("Notagenus notaspecies", None).is_none());
    // Tropical example from the table's first rows.
    assert_eq!(
        table.lookup("Abarema jupunba", None).unwrap().2,
        WdLevel::Species
    );
}

#[test]
fn plot_totals_by_hand() {
    // Three trees, no uncertainty: Mg C ha⁻¹ = Σ AGB · CF / 1000 / area.
    let trees = [(30.0, 25.0, 0.6), (20.0, 18.0, 0.5), (45.0, 30.0, 0.7)];
    let inputs: Vec<TreeInput> = trees
        .iter()
        .map(|&(d, h, w)| TreeInput {
            dbh_cm: Some(d),
            height_m: Some(h),
            height_sd_m: None,
            dbh_err_cm: None,
            volume_m3: None,
            whole_volume_m3: None,
            species: None,
            wood_density: Some(w),
            inside: true,
        })
        .chain(std::iter::once(TreeInput {
            dbh_cm: Some(50.0),
            height_m: Some(30.0),
            height_sd_m: None,
            dbh_err_cm: None,
            volume_m3: None,
            whole_volume_m3: None,
            species: None,
            wood_density: Some(0.6),
            inside: false,
        }))
        .collect();
    let p = BiomassParams {
        route: BiomassRoute::Chave2014,
        draws: 200,
        ..Default::default()
    };
    let (per, plot) = run(&inputs, 0.04, None, None, &WoodDensity::empty("test"), &p);
    // By hand: 0.0673·(ρD²H)^0.976 = 723.14, 135.79 (ρD²H 3 600), 2 965.0 (ρD²H 42 525) kg.
    let agb = [
        723.14,
        0.0673 * 3600f64.powf(0.976),
        0.0673 * 42_525f64.powf(0.976),
    ];
    for (t, a) in per.iter().zip(agb) {
        assert!((t.agb_kg - a).abs() < 0.05, "{} vs {a}", t.agb_kg);
        assert!((t.carbon_kg - 0.47 * a).abs() < 0.05);
    }
    let c_ha = agb.iter().sum::<f64>() * 0.47 / 1000.0 / 0.04;
    assert_eq!(
        plot.trees_counted, 3,
        "the tree outside the plot is not counted"
    );
    // The MC median sits near the point estimate; the interval brackets it.
    assert!(
        (plot.carbon_mg_ha.median / c_ha - 1.0).abs() < 0.1,
        "{} vs {c_ha}",
        plot.carbon_mg_ha.median
    );
    assert!(plot.carbon_mg_ha.p2_5 < c_ha && c_ha < plot.carbon_mg_ha.p97_5);
    assert!((plot.co2e_mg_ha.mean / plot.carbon_mg_ha.mean - 44.0 / 12.0).abs() < 1e-9);
}

#[test]
fn carbon_command_on_the_prf025_field_inventory() {
    let Some(d) = data() else { return };
    let bytes = std::fs::read(d.join("treematching_prf025/PRF025_Field.csv")).unwrap();
    let meta = PlotMeta::from_json(br#"{"name":"PRF025","crs":"EPSG:2959","sensor":"HMLS","geometry":{"center":[312029.5177,5096039.418],"radius_m":11.28},"default_species":"Picea mariana"}"#).unwrap();
    let plan = tlscarbon::app::RunPlan::resolve(&meta, None, None).unwrap();
    let table = tlscarbon::io::tables::wood_density(&d.join("biomass/wdData.csv")).unwrap();
    let (csv, plot) = tlscarbon::app::carbon(&bytes, &plan, &table).unwrap();
    let text = String::from_utf8(csv).unwrap();
    assert_eq!(text.lines().count(), 63);
    assert!(
        text.lines()
            .next()
            .unwrap()
            .ends_with("carbon_kg,carbon_p2_5_kg,carbon_p97_5_kg,biomass_route,inside_plot")
    );
    // All 62 trees lie within 11.28 m of the centre (Dist ≤ 11.2 m in the table).
    assert_eq!(plot.trees_counted, 62);
    let c = &plot.carbon_mg_ha;
    eprintln!(
        "PRF025: {} trees, AGB {:.1} Mg/ha, carbon {:.1} [{:.1}, {:.1}] Mg C/ha",
        plot.trees_counted, plot.agb_mg_ha.mean, c.mean, c.p2_5, c.p97_5
    );
    assert!(c.p2_5 < c.median && c.median < c.p97_5);
    assert!((10.0..300.0).contains(&c.mean), "implausible {c:?}");
}

#[test]
fn field_inventory_matches_a_shifted_copy_of_itself() {
    let Some(d) = data() else { return };
    let bytes = std::fs::read(d.join("treematching_prf025/PRF025_Field.csv")).unwrap();
    let field = tlscarbon::io::tables::inventory(&bytes).unwrap();
    assert_eq!(field.len(), 62);
    let shift = |dx: f64| -> Vec<_> {
        field
            .iter()
            .map(|o| tlscarbon::pipeline::inventory::Obs {
                x: o.x + dx,
                dbh_cm: o.dbh_cm.map(|v| v + 1.0),
                ..o.clone()
            })
            .collect()
    };
    let p = Default::default();
    let v = tlscarbon::pipeline::inventory::compare(&shift(0.3), &field, &p);
    // Stems closer than 0.3 m may swap partners; nearly all must match, with bias +1 cm.
    assert!(v.recall > 0.95, "{}", v.recall);
    let v = tlscarbon::pipeline::inventory::compare(&shift(0.0), &field, &p);
    assert_eq!(v.matched, 62);
    assert!((v.dbh.bias - 1.0).abs() < 1e-9 && (v.dbh.rmse - 1.0).abs() < 1e-9);
}
