//! A local allometry fitted on the project's TLS trees (`tlscarbon allometry` over `process`
//! runs): two generated 16-tree plots with exact wood volumes (`synth::wood_plot`), processed
//! as a user would, the trees whose models passed fitted, and the fit held against the exact
//! biomass it never saw.
use std::path::{Path, PathBuf};
use std::process::Command;

#[macro_use]
mod common;

use serde_json::Value;
use tlscarbon::cloud::Cloud;
use tlscarbon::synth::{WoodPlot, WoodPlotSpec, wood_plot};

const BIN: &str = env!("CARGO_BIN_EXE_tlscarbon");

/// `process` of `plot` into `dir/name`, with `params`.
fn process(dir: &Path, name: &str, plot: &WoodPlot, params: &Value) -> PathBuf {
    let las = dir.join(format!("{name}.las"));
    tlscarbon::io::lasio::write(&las, &Cloud::from_world(&plot.points, 0)).unwrap();
    let meta = dir.join(format!("{name}.json"));
    let json = serde_json::json!({"name": name, "crs": "local", "sensor": "TLS", "params": params});
    std::fs::write(&meta, json.to_string()).unwrap();
    let out = dir.join(name);
    let r = Command::new(BIN)
        .args(["--quiet", "process", "--plot"])
        .arg(&meta)
        .arg("--out")
        .arg(&out)
        .arg(&las)
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    out
}

/// trees.csv as rows of (column → text).
fn rows(dir: &Path) -> Vec<std::collections::HashMap<String, String>> {
    let csv = std::fs::read_to_string(dir.join("trees.csv")).unwrap();
    let mut lines = csv.lines();
    let head: Vec<String> = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    lines
        .map(|l| {
            head.iter()
                .cloned()
                .zip(l.split(',').map(str::to_string))
                .collect()
        })
        .collect()
}

#[test]
fn a_local_allometry_from_the_plots_tree_models_predicts_their_exact_biomass() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let plots: Vec<WoodPlot> = [1, 2]
        .map(|seed| {
            wood_plot(&WoodPlotSpec {
                seed,
                ..Default::default()
            })
        })
        .into();
    let outs: Vec<PathBuf> = (plots.iter().enumerate())
        .map(|(k, p)| process(d, &format!("p{k}"), p, &serde_json::json!({})))
        .collect();
    let model = d.join("allometry.json");
    let r = Command::new(BIN)
        .arg("allometry")
        .args(&outs)
        .arg("--out")
        .arg(&model)
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    eprintln!("{}", String::from_utf8_lossy(&r.stdout));
    let a: Value = serde_json::from_slice(&std::fs::read(&model).unwrap()).unwrap();
    let f = &a["fit"];
    let e = &f["equation"];
    let num = |v: &Value| v.as_f64().unwrap();
    let (ea, eb, rse, n) = (num(&e["a"]), num(&e["b"]), num(&f["rse"]), num(&f["n"]));
    let form = e["form"].as_str().unwrap().to_string();
    assert!(a["version"].as_str().unwrap().starts_with("local-"));
    assert_eq!(a["params"]["biomass"]["equations"][0], *e);
    assert!(n >= 20.0, "{n} trees fitted");
    // Every fitted tree against its exact biomass: the wood volume the generator built × the
    // run's wood density.
    let (mut inside, mut total, mut se_local, mut se_chave) = (0, 0, 0.0, 0.0);
    for (plot, out) in plots.iter().zip(&outs) {
        for row in rows(out) {
            if row["qsm_status"] != "ok" || row["biomass_route"] != "qsm_volume" {
                continue;
            }
            let v = |k: &str| row[k].parse::<f64>().unwrap();
            let (x, y) = (v("x_m"), v("y_m"));
            let t = (plot.trees.iter())
                .find(|t| (t.x - x).hypot(t.y - y) < 0.5)
                .expect("a fitted tree is a generated one");
            let (dbh, h, rho) = (v("dbh_cm"), v("height_m"), v("wood_density_g_cm3"));
            let truth = (t.stem_volume_m3 + t.branch_volume_m3) * rho * 1000.0;
            let xv = match form.as_str() {
                "log" => dbh.ln(),
                "log_d2h" => (dbh * dbh * h).ln(),
                _ => (rho * dbh * dbh * h).ln(),
            };
            let fit = ea + eb * xv;
            let half = num(&f["t975"])
                * rse
                * (1.0 + 1.0 / n + (xv - num(&f["x_mean"])).powi(2) / num(&f["x_sxx"])).sqrt();
            inside += usize::from((truth.ln() - fit).abs() <= half);
            total += 1;
            se_local += ((fit + rse * rse / 2.0).exp() - truth).powi(2);
            se_chave += (tlscarbon::pipeline::biomass::chave2014(rho, dbh, h) - truth).powi(2);
        }
    }
    let (local, chave) = (
        (se_local / total as f64).sqrt(),
        (se_chave / total as f64).sqrt(),
    );
    let coverage = inside as f64 / total as f64;
    eprintln!(
        "{total} trees: exact AGB inside the 95 % interval for {:.0} %; RMSE against it {local:.1} kg local, {chave:.1} kg Chave 2014; LOO RMSE reported {:.1} kg",
        100.0 * coverage,
        num(&f["loo_rmse_kg"])
    );
    assert!(coverage >= 0.8, "coverage {coverage}");
    assert!(local < chave, "local {local} kg, Chave 2014 {chave} kg");
    // The first plot again, every tree by the local equation (`route = user`): its summed
    // biomass against the exact one.
    let mut params = a["params"].clone();
    params["biomass"]["route"] = "user".into();
    let again = process(d, "p0_local", &plots[0], &params);
    let (mut by_local, mut exact, mut used) = (0.0, 0.0, 0);
    for row in rows(&again) {
        let v = |k: &str| row[k].parse::<f64>().unwrap_or(f64::NAN);
        let (x, y) = (v("x_m"), v("y_m"));
        let Some(t) = plots[0]
            .trees
            .iter()
            .find(|t| (t.x - x).hypot(t.y - y) < 0.5)
        else {
            continue;
        };
        if row["biomass_route"] == "user:*" {
            by_local += v("agb_kg");
            exact += (t.stem_volume_m3 + t.branch_volume_m3) * v("wood_density_g_cm3") * 1000.0;
            used += 1;
        }
    }
    eprintln!(
        "plot p0 by the local equation: {used} trees, AGB {by_local:.0} kg vs exact {exact:.0} kg"
    );
    assert!(used >= 12, "{used} trees took the local equation");
    assert!(
        (by_local / exact - 1.0).abs() <= 0.10,
        "{by_local} vs {exact}"
    );
    // Too few trees: the error names the problem.
    let few = d.join("few");
    std::fs::create_dir_all(&few).unwrap();
    let csv = std::fs::read_to_string(outs[0].join("trees.csv")).unwrap();
    let head: Vec<&str> = csv.lines().take(4).collect();
    std::fs::write(few.join("trees.csv"), head.join("\n")).unwrap();
    std::fs::copy(outs[0].join("plot.json"), few.join("plot.json")).unwrap();
    let r = Command::new(BIN)
        .arg("allometry")
        .arg(&few)
        .arg("--out")
        .arg(d.join("x.json"))
        .output()
        .unwrap();
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("at least 5 trees"), "{err}");
}

on_both_backends! {
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_service_fits_the_commands_allometry() {
        use common::server::*;
        use reqwest::StatusCode;
        let plot = wood_plot(&WoodPlotSpec {
            seed: 3,
            ..Default::default()
        });
        // The command on the plot's `process` run.
        let scratch = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
        let out = process(scratch.path(), "p3", &plot, &serde_json::json!({}));
        let mine = tlscarbon::app::allometry::fit(&[out], None).unwrap_or_else(|e| panic!("{e}"));
        // The service on the same plot's run.
        let e = env();
        let server = Server::start(e.dir.path(), &[]);
        let id = create_plot_with(&e, &server, &serde_json::json!({"name": "p3", "crs": "local", "sensor": "TLS"})).await;
        let las = scratch.path().join("p3.las");
        let (st, b) = upload(&e, &server, &id, std::fs::read(las).unwrap_or_default()).await;
        assert_eq!(st, StatusCode::CREATED, "{b}");
        let job = submit(&e, &server, &id).await;
        let done = wait_done(&e, &server, &job, std::time::Duration::from_secs(600)).await;
        assert_eq!(done["state"], "succeeded", "{done}");
        let fit = |body: serde_json::Value| {
            let (http, url, tok) = (e.http.clone(), server.url("/v1/allometries"), e.reader.clone());
            async move {
                let r = http.post(url).bearer_auth(tok).json(&body).send().await.unwrap_or_else(|e| panic!("{e}"));
                (r.status(), r.json::<Value>().await.unwrap_or_default())
            }
        };
        let (st, a) = fit(serde_json::json!({"plots": [id]})).await;
        assert_eq!(st, StatusCode::OK, "{a}");
        let (eq, theirs) = (&a["fit"]["equation"], &mine.fit.equation);
        eprintln!("service {eq}, command {theirs:?}, n {} / {}", a["fit"]["n"], mine.fit.n);
        assert_eq!(a["fit"]["n"], mine.fit.n);
        assert_eq!(eq["form"], serde_json::to_value(theirs.form).unwrap_or_default());
        // trees.csv rounds what the store keeps whole: the coefficients agree to that.
        let num = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
        assert!((num(&eq["a"]) - theirs.a).abs() < 0.01, "{} vs {}", eq["a"], theirs.a);
        assert!((num(&eq["b"]) - theirs.b).abs() < 0.005, "{} vs {}", eq["b"], theirs.b);
        assert_eq!(a["params"]["biomass"]["equations"][0], *eq);
        assert_eq!(a["runs"][0]["dir"], format!("plots/{id}/runs/{job}"));
        // Bad requests name the problem.
        for (body, says) in [
            (serde_json::json!({"plots": []}), "at least one"),
            (serde_json::json!({"plots": ["nope"]}), "no such plot"),
            (serde_json::json!({"plots": [id], "form": "cubic"}), "form"),
        ] {
            let (st, m) = fit(body).await;
            assert!(st.is_client_error(), "{st} {m}");
            let text = m.to_string();
            assert!(text.contains(says), "{text}");
        }
    }
}
