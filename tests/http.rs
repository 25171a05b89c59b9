//! The real server binary on a loopback port with a temp data dir, driven over HTTP.
#[macro_use]
mod common;

use std::time::Duration;

use common::server::*;
use reqwest::StatusCode;
use serde_json::{Value, json};
use tlscarbon::cloud::Cloud;
use tlscarbon::synth::SceneSpec;

on_both_backends! {
    #[tokio::test]
    async fn full_session_plot_upload_job_results() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let health: Value = e
            .http
            .get(s.url("/healthz"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        assert_eq!(health["status"], "ok");
        let plot = create_plot(&e, &s, "pine plot").await;
        let scan = match common::data() {
            Some(d) => std::fs::read(d.join("treels/pine_plot.laz")).unwrap(),
            None => std::fs::read(las_of(&small_spec(1), &e.dir.path().join("s.las"))).unwrap(),
        };
        let (st, first) = upload(&e, &s, &plot, scan.clone()).await;
        assert_eq!(st, StatusCode::CREATED, "{first}");
        let (st, again) = upload(&e, &s, &plot, scan).await;
        assert_eq!(st, StatusCode::OK, "duplicate upload is idempotent");
        assert_eq!(first["id"], again["id"]);
        let scans: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/scans")).await;
        assert_eq!(scans.as_array().unwrap().len(), 1);

        // The plot's own wood density table replaces the server's for its jobs.
        let r = e.http.post(s.url(&format!("/v1/plots/{plot}/wood_density"))).bearer_auth(&e.admin).body("family,genus,species,wd\nPinaceae,Pinus,sylvestris,0.41\nPinaceae,Pinus,sylvestris,0.43\n").send().await.unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
        let r = e
            .http
            .post(s.url(&format!("/v1/plots/{plot}/wood_density")))
            .bearer_auth(&e.admin)
            .body("a,b\n1,2\n")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let id = submit(&e, &s, &plot).await;
        let j = wait_done(&e, &s, &id, Duration::from_secs(120)).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        let stages: Vec<&str> = j["stages"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["name"].as_str().unwrap())
            .collect();
        assert_eq!(
            stages,
            [
                "read",
                "clean",
                "ground",
                "stems",
                "dbh",
                "segment",
                "height",
                "qsm",
                "height_model",
                "biomass"
            ]
        );

        let trees: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/trees")).await;
        let list = trees["trees"].as_array().unwrap();
        assert!(!list.is_empty());
        assert!(list.iter().all(|t| t["dbh_cm"].as_f64().unwrap() > 4.0 && t["carbon_kg"].as_f64().unwrap() >= 0.0));
        assert!(
            list.iter().all(|t| t["wd_level"] == "species"
                && (t["wood_density"].as_f64().unwrap() - 0.42).abs() < 1e-9),
            "plot table used"
        );
        let csv = e
            .http
            .get(s.url(&format!("/v1/plots/{plot}/trees?format=csv")))
            .bearer_auth(&e.reader)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        assert!(csv.starts_with(
            "tree_id,x_m,y_m,z_ground_m,dbh_cm,height_m,height_source,height_measured_m,height_sd_m,height_reason,fit_rmse_cm,arc_deg,n_points,flags"
        ));
        assert_eq!(csv.lines().count(), list.len() + 1);
        // The cylinder model of a tree, stored with the run; its volumes match the tree row.
        let (job, first) = (trees["job_id"].as_str().unwrap(), &list[0]);
        let q: Value = get_json(&e, &s, &format!("/v1/trees/{job}.{}/qsm", first["tree_id"])).await;
        let cyl = q["cylinders"].as_array().unwrap();
        assert_eq!(cyl.len() as u64, first["qsm_cylinders"].as_u64().unwrap());
        let v: f64 = cyl
            .iter()
            .map(|c| {
                std::f64::consts::PI
                    * c["radius_m"].as_f64().unwrap().powi(2)
                    * c["length_m"].as_f64().unwrap()
            })
            .sum();
        assert!(
            !cyl.is_empty() && (v - first["volume_m3"].as_f64().unwrap()).abs() < 1e-4,
            "{v} vs {}",
            first["volume_m3"]
        );
        let r = e
            .http
            .get(s.url(&format!("/v1/trees/{job}.999/qsm")))
            .bearer_auth(&e.reader)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::NOT_FOUND);
        let r = e
            .http
            .get(s.url("/v1/trees/nonsense/qsm"))
            .bearer_auth(&e.reader)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let geo: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/trees?format=geojson")).await;
        assert_eq!(geo["features"].as_array().unwrap().len(), list.len());
        let summary: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/summary")).await;
        let sm = &summary["summary"];
        assert_eq!(sm["provenance"]["version"], env!("CARGO_PKG_VERSION"));
        assert!(
            sm["status"] == "ok" && sm["reason"].is_null() && sm["dtm"]["pass"] == true,
            "{sm}"
        );
        assert!(
            sm["carbon"]["carbon_mg_ha"]["p97_5"].as_f64().unwrap()
                >= sm["carbon"]["carbon_mg_ha"]["p2_5"].as_f64().unwrap()
        );
        assert!((sm["area_ha"].as_f64().unwrap() - std::f64::consts::PI * 25.0 / 1e4).abs() < 1e-9);

        // Inventory and validation: the detected trees themselves, shifted 0.1 m, must all match.
        let mut inv = String::from("tree_id,x,y,dbh_cm,height_m,species\n");
        for t in list {
            inv.push_str(&format!(
                "{},{},{},{},{},Pinus sylvestris\n",
                t["tree_id"],
                t["x"].as_f64().unwrap() + 0.1,
                t["y"],
                t["dbh_cm"].as_f64().unwrap() + 1.0,
                t["height_m"]
            ));
        }
        let r = e
            .http
            .post(s.url(&format!("/v1/plots/{plot}/inventory")))
            .bearer_auth(&e.admin)
            .body(inv)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
        let v: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/validation")).await;
        assert_eq!(v["recall"], 1.0);
        assert!((v["dbh"]["bias"].as_f64().unwrap() + 1.0).abs() < 1e-9);

        // The report: one marker per tree on the stem map, the API's numbers, the flagged trees'
        // cross-sections, the inventory comparison and the input's hash.
        let r = e
            .http
            .get(s.url(&format!("/v1/plots/{plot}/report")))
            .bearer_auth(&e.reader)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK);
        assert!(
            r.headers()["content-type"]
                .to_str()
                .unwrap()
                .starts_with("text/html")
        );
        let html = r.text().await.unwrap();
        let map = &html[html.find("id=\"stem-map\"").unwrap()..];
        let map = &map[..map.find("</svg>").unwrap()];
        assert_eq!(map.matches("data-tree-id=").count(), list.len());
        for t in list {
            assert!(map.contains(&format!("data-tree-id=\"{}\"", t["tree_id"])));
        }
        let mean = sm["carbon"]["carbon_mg_ha"]["mean"].as_f64().unwrap();
        assert!(html.contains(&format!("<td id=\"carbon-mean\">{mean:.2}</td>")));
        let flagged: Vec<&Value> = list
            .iter()
            .filter(|t| !t["flags"].as_array().unwrap().is_empty())
            .collect();
        for t in &flagged {
            let card = &html[html
                .find(&format!(
                    "class=\"card tree-card\" data-tree-id=\"{}\"",
                    t["tree_id"]
                ))
                .unwrap()..];
            let card = &card[..card.find("</div>").unwrap()];
            assert!(
                card.contains("class=\"cross-section\""),
                "tree {}",
                t["tree_id"]
            );
            // A tree whose model failed has no cylinders to draw.
            let modelled = t["qsm_cylinders"].as_u64().unwrap() > 0;
            assert_eq!(
                card.contains("class=\"qsm\""),
                modelled,
                "tree {}: its cylinder model",
                t["tree_id"]
            );
        }
        assert!(html.contains("id=\"validation\"") && html.contains("id=\"dbh-scatter\""));
        // Every tree matched its shifted field twin: one line each, nothing committed or omitted.
        assert_eq!(map.matches("class=\"matched\"").count(), list.len());
        assert!(!map.contains("class=\"committed\"") && !map.contains("class=\"omitted\""));
        assert!(html.contains(scans[0]["sha256"].as_str().unwrap()));
        assert!(
            !html.contains("http://") && !html.contains("https://"),
            "no network"
        );

        // A second run keeps the first queryable.
        let id2 = submit(&e, &s, &plot).await;
        wait_state(&e, &s, &id2, &["succeeded"], Duration::from_secs(120)).await;
        let runs: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/runs")).await;
        assert_eq!(runs.as_array().unwrap().len(), 2);
        let old: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/trees?job={id}")).await;
        assert_eq!(old["job_id"], id.as_str());

        let plots: Value = get_json(&e, &s, "/v1/plots?forest_type=temperate_conifer&limit=10").await;
        assert_eq!(plots["total"], 1);
        let plots: Value = get_json(&e, &s, "/v1/plots?forest_type=tropical_moist").await;
        assert_eq!(plots["total"], 0);
        // Every JSON route's live payload matches the OpenAPI document.
        let key = format!("{job}.{}", list[0]["tree_id"]);
        for (route, url) in [
            ("/v1/plots", "/v1/plots".to_string()),
            ("/v1/plots/{id}", format!("/v1/plots/{plot}")),
            ("/v1/plots/{id}/scans", format!("/v1/plots/{plot}/scans")),
            ("/v1/plots/{id}/trees", format!("/v1/plots/{plot}/trees")),
            (
                "/v1/plots/{id}/summary",
                format!("/v1/plots/{plot}/summary"),
            ),
            ("/v1/plots/{id}/runs", format!("/v1/plots/{plot}/runs")),
            (
                "/v1/plots/{id}/stem_curves",
                format!("/v1/plots/{plot}/stem_curves"),
            ),
            (
                "/v1/plots/{id}/validation",
                format!("/v1/plots/{plot}/validation"),
            ),
            ("/v1/trees/{key}/qsm", format!("/v1/trees/{key}/qsm")),
            ("/v1/jobs", "/v1/jobs".to_string()),
            ("/v1/jobs/{id}", format!("/v1/jobs/{id}")),
            ("/v1/tokens", "/v1/tokens".to_string()),
            ("/v1/audit", "/v1/audit".to_string()),
        ] {
            conforms(&e, &s, route, &url).await;
        }
        let metrics = e
            .http
            .get(s.url("/metrics"))
            .bearer_auth(&e.reader)
            .send()
            .await
            .unwrap()
            .text()
            .await
            .unwrap();
        assert!(
            metrics.contains("tlscarbon_jobs{state=\"succeeded\"} 2"),
            "{metrics}"
        );
        assert!(metrics.contains("tlscarbon_stage_seconds_total{stage=\"dbh\"}"));
    }
}

on_both_backends! {
    #[tokio::test]
    async fn auth_roles_and_bad_requests() {
        let e = env();
        let s = Server::start(e.dir.path(), &["--max-upload-mb", "1"]);
        let body = json!({"name": "x", "crs": "local", "sensor": "TLS"});
        let r = e
            .http
            .post(s.url("/v1/plots"))
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
        assert_eq!(r.json::<Value>().await.unwrap()["error"], "unauthorized");
        let r = e
            .http
            .post(s.url("/v1/plots"))
            .bearer_auth("tc_nonsense")
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
        let r = e
            .http
            .post(s.url("/v1/plots"))
            .bearer_auth(&e.reader)
            .json(&body)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::FORBIDDEN);
        let r = e.http.get(s.url("/v1/plots")).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
        assert_eq!(
            e.http
                .get(s.url("/openapi.json"))
                .send()
                .await
                .unwrap()
                .status(),
            StatusCode::OK
        );

        let r = e.http.post(s.url("/v1/plots")).bearer_auth(&e.admin).json(&json!({"name": "x", "crs": "local", "sensor": "TLS", "geometry": {"center": [0, 0], "radius_m": "seven"}})).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        assert!(
            r.json::<Value>().await.unwrap()["message"]
                .as_str()
                .unwrap()
                .contains("geometry.radius_m")
        );

        let plot = create_plot(&e, &s, "bad uploads").await;
        let las = std::fs::read(las_of(
            &SceneSpec {
                seed: 3,
                size: 10.0,
                trees: 2,
                crown_points: 100,
                shrubs: 0,
                ..Default::default()
            },
            &e.dir.path().join("a.las"),
        ))
        .unwrap();
        assert!(las.len() > 1 << 20, "fixture must exceed the 1 MiB limit");
        let (st, v) = upload(&e, &s, &plot, las.clone()).await;
        assert_eq!(st, StatusCode::PAYLOAD_TOO_LARGE, "{v}");
        let (st, v) = upload(&e, &s, &plot, las[..600_000].to_vec()).await;
        assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY);
        assert!(v["message"].as_str().unwrap().contains("truncated"), "{v}");
        // Text that is no `x y z` cloud (ASCII clouds are accepted: see the formats test).
        let (st, v) = upload(&e, &s, &plot, b"x,y,z\nsee the field sheet\n".to_vec()).await;
        assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY);
        assert!(v["message"].as_str().unwrap().contains("x y z"), "{v}");
        let (st, _) = upload(&e, &s, &plot, Vec::new()).await;
        assert_eq!(st, StatusCode::BAD_REQUEST);
        // Nothing of the refused uploads stays behind.
        assert_eq!(files_in(&e.dir.path().join("uploads")), 0);
        let scans: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/scans")).await;
        assert_eq!(scans.as_array().unwrap().len(), 0);
        let r = e
            .http
            .post(s.url(&format!("/v1/plots/{plot}/jobs")))
            .bearer_auth(&e.admin)
            .send()
            .await
            .unwrap();
        assert_eq!(
            r.status(),
            StatusCode::UNPROCESSABLE_ENTITY,
            "no scans, no job"
        );
        let r = e
            .http
            .post(s.url(&format!("/v1/plots/{plot}/inventory")))
            .bearer_auth(&e.admin)
            .body("a;b\n1;2\n")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let r = e
            .http
            .get(s.url("/v1/plots/nope/trees"))
            .bearer_auth(&e.reader)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::NOT_FOUND);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn killed_server_requeues_and_finishes_the_running_job() {
        let e = env();
        let las = las_of(
            &SceneSpec {
                seed: 5,
                size: 30.0,
                trees: 25,
                ..Default::default()
            },
            &e.dir.path().join("big.las"),
        );
        let (plot, id) = {
            let s = Server::start(e.dir.path(), &[]);
            let plot = create_plot(&e, &s, "kill").await;
            let (st, _) = upload(&e, &s, &plot, std::fs::read(&las).unwrap()).await;
            assert_eq!(st, StatusCode::CREATED);
            let id = submit(&e, &s, &plot).await;
            wait_state(&e, &s, &id, &["running"], Duration::from_secs(30)).await;
            (plot, id)
            // Dropping the server sends SIGKILL mid-job.
        };
        let s = Server::start(e.dir.path(), &[]);
        let j = wait_done(&e, &s, &id, Duration::from_secs(300)).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        assert_eq!(j["attempts"], 2, "ran once, was killed, ran again");
        let trees: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/trees")).await;
        assert!(trees["trees"].as_array().unwrap().len() >= 20);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn twenty_concurrent_clients_lose_and_duplicate_nothing() {
        let e = std::sync::Arc::new(env());
        let s = std::sync::Arc::new(Server::start(e.dir.path(), &[]));
        let las = std::fs::read(las_of(&small_spec(9), &e.dir.path().join("c.las"))).unwrap();
        let mut tasks = Vec::new();
        for k in 0..20 {
            let (e, s, mut bytes) = (e.clone(), s.clone(), las.clone());
            // Distinct bytes per client: change the LAS header's file source id.
            bytes[4] = k as u8;
            tasks.push(tokio::spawn(async move {
                let plot = create_plot(&e, &s, &format!("c{k}")).await;
                let (st, _) = upload(&e, &s, &plot, bytes.clone()).await;
                assert_eq!(st, StatusCode::CREATED);
                let (st, _) = upload(&e, &s, &plot, bytes).await;
                assert_eq!(st, StatusCode::OK);
                let id = submit(&e, &s, &plot).await;
                (plot, id)
            }));
        }
        let mut ids = Vec::new();
        for t in tasks {
            ids.push(t.await.unwrap());
        }
        for (_, id) in &ids {
            let j = wait_done(&e, &s, id, Duration::from_secs(300)).await;
            assert_eq!(j["state"], "succeeded", "{j}");
        }
        let jobs: Value = get_json(&e, &s, "/v1/jobs?limit=1000").await;
        assert_eq!(jobs.as_array().unwrap().len(), 20);
        let plots: Value = get_json(&e, &s, "/v1/plots?limit=1000").await;
        assert_eq!(plots["total"], 20);
        for (plot, _) in &ids {
            let scans: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/scans")).await;
            assert_eq!(scans.as_array().unwrap().len(), 1);
            let runs: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/runs")).await;
            assert_eq!(runs.as_array().unwrap().len(), 1);
        }
    }
}

on_both_backends! {
    #[tokio::test]
    async fn cancel_a_queued_job() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let plot = create_plot(&e, &s, "cancel").await;
        let las = las_of(
            &SceneSpec {
                seed: 6,
                size: 30.0,
                trees: 25,
                ..Default::default()
            },
            &e.dir.path().join("big.las"),
        );
        upload(&e, &s, &plot, std::fs::read(&las).unwrap()).await;
        let first = submit(&e, &s, &plot).await;
        let second = submit(&e, &s, &plot).await;
        let r = e
            .http
            .delete(s.url(&format!("/v1/jobs/{second}")))
            .bearer_auth(&e.admin)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK);
        let r = e
            .http
            .delete(s.url(&format!("/v1/jobs/{first}")))
            .bearer_auth(&e.admin)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK);
        let j = wait_state(&e, &s, &second, &["cancelled"], Duration::from_secs(10)).await;
        assert_eq!(j["state"], "cancelled");
        let j = wait_state(
            &e,
            &s,
            &first,
            &["cancelled", "succeeded"],
            Duration::from_secs(120),
        )
        .await;
        assert_eq!(
            j["state"], "cancelled",
            "a running job stops at its next stage"
        );
        let r = e
            .http
            .delete(s.url(&format!("/v1/jobs/{first}")))
            .bearer_auth(&e.admin)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::CONFLICT);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn a_failing_job_records_why() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let plot = create_plot(&e, &s, "too wide").await;
        // A valid LAS whose two points lie 100 km apart: no raster can cover it.
        let path = e.dir.path().join("wide.las");
        tlscarbon::io::lasio::write(
            &path,
            &Cloud::from_world(&[[0.0, 0.0, 0.0], [100_000.0, 100_000.0, 1.0]], 0),
        )
        .unwrap();
        let (st, _) = upload(&e, &s, &plot, std::fs::read(&path).unwrap()).await;
        assert_eq!(st, StatusCode::CREATED);
        let id = submit(&e, &s, &plot).await;
        let j = wait_done(&e, &s, &id, Duration::from_secs(60)).await;
        assert_eq!(j["state"], "failed");
        assert!(
            j["error"].as_str().unwrap().contains("extent"),
            "the reason is recorded: {j}"
        );
        // The server goes on serving.
        assert_eq!(
            e.http.get(s.url("/healthz")).send().await.unwrap().status(),
            StatusCode::OK
        );
    }
}

on_both_backends! {
    #[tokio::test]
    async fn openapi_file_matches_the_code() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let served: Value = e
            .http
            .get(s.url("/openapi.json"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let file: Value = serde_json::from_str(
            &std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi/openapi.json"))
                .unwrap(),
        )
        .unwrap();
        assert!(
            served == file,
            "openapi/openapi.json is stale: regenerate with `tlscarbon openapi > openapi/openapi.json`"
        );
        for p in [
            "/v1/plots",
            "/v1/plots/{id}/scans",
            "/v1/plots/{id}/jobs",
            "/v1/jobs/{id}",
            "/v1/plots/{id}/trees",
            "/v1/plots/{id}/summary",
            "/v1/plots/{id}/validation",
            "/healthz",
            "/metrics",
        ] {
            assert!(served["paths"].get(p).is_some(), "{p} undocumented");
        }
        // The reference page and its assets come from the binary, allowed to run only its own
        // script (no CDN, no inline code).
        for (path, kind, has) in [
            ("/docs", "text/html", "/docs/app.js"),
            (
                "/docs/app.js",
                "text/javascript",
                "fetch(\"/openapi.json\")",
            ),
            ("/docs/app.css", "text/css", "details"),
        ] {
            let r = e.http.get(s.url(path)).send().await.unwrap();
            assert_eq!(r.status(), StatusCode::OK, "{path}");
            let h = r.headers().clone();
            assert!(
                h[reqwest::header::CONTENT_TYPE]
                    .to_str()
                    .unwrap()
                    .starts_with(kind),
                "{path}"
            );
            let csp = h[reqwest::header::CONTENT_SECURITY_POLICY]
                .to_str()
                .unwrap();
            assert!(
                csp.contains("script-src 'self'") && !csp.contains("unsafe-inline"),
                "{csp}"
            );
            assert!(r.text().await.unwrap().contains(has), "{path}");
        }
        let r = e.http.get(s.url("/docs/secret.txt")).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::NOT_FOUND);
        // The contract is the server: every read route, asked without a token, with ids that
        // name nothing and with a query value that cannot parse, answers a status its
        // document lists, with the document's error body.
        let ops = served["paths"].as_object().unwrap();
        let mut probed = 0;
        for (path, item) in ops {
            let Some(op) = item.get("get") else { continue };
            let listed = |st: StatusCode| op["responses"].get(st.as_str()).is_some();
            let url = s.url(&path.replace("{id}", "nope").replace("{key}", "nope"));
            let queries: Vec<&str> = op["parameters"]
                .as_array()
                .map(|p| p.iter().filter(|p| p["in"] == "query").filter_map(|p| p["name"].as_str()).collect())
                .unwrap_or_default();
            let mut asks = vec![(url.clone(), None), (url.clone(), Some(&e.reader))];
            if let Some(q) = queries.iter().find(|q| ["limit", "offset", "after"].contains(q)) {
                asks.push((format!("{url}?{q}=abc"), Some(&e.reader)));
            }
            if queries.contains(&"state") {
                asks.push((format!("{url}?state=asleep"), Some(&e.reader)));
            }
            for (u, token) in asks {
                let mut r = e.http.get(&u);
                if let Some(t) = token {
                    r = r.bearer_auth(t);
                }
                let r = r.send().await.unwrap();
                let st = r.status();
                assert!(listed(st), "GET {u}: {st} is not in the document's {path} answers");
                if st.is_client_error() {
                    let v: Value = r.json().await.unwrap();
                    assert!(v["error"].is_string() && v["message"].is_string(), "{u}: {v}");
                }
                probed += 1;
            }
        }
        assert!(probed >= 30, "{probed} probes");
    }
}

on_both_backends! {
    /// A plot the scan cannot measure (sparse airborne returns on a steep slope: no stems) is
    /// stored and served as such: the job succeeds, the summary and the run say
    /// `no_measurable_stems` with a reason, and the stock is null — never a 0 that reads as bare.
    #[tokio::test]
    async fn an_unmeasurable_plot_is_served_with_its_status_and_a_null_stock() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let plot = create_plot_with(
            &e,
            &s,
            &json!({"name": "als steep", "crs": "local", "sensor": "ALS"}),
        )
        .await;
        let spec = common::airborne_spec(30.0, 10);
        let path = las_of(&spec, &e.dir.path().join("als.las"));
        let (st, _) = upload(&e, &s, &plot, std::fs::read(&path).unwrap()).await;
        assert_eq!(st, StatusCode::CREATED);
        let id = submit(&e, &s, &plot).await;
        let j = wait_done(&e, &s, &id, Duration::from_secs(120)).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        let get = |p: String| {
            let (http, reader) = (e.http.clone(), e.reader.clone());
            async move {
                let r = http.get(p).bearer_auth(reader).send().await.unwrap();
                assert_eq!(r.status(), StatusCode::OK);
                r.json::<Value>().await.unwrap()
            }
        };
        let v = get(s.url(&format!("/v1/plots/{plot}/summary"))).await;
        let summary = if v["summary"].is_object() {
            &v["summary"]
        } else {
            &v
        };
        assert_eq!(summary["status"], "no_measurable_stems", "{summary}");
        assert!(
            summary["reason"]
                .as_str()
                .is_some_and(|r| r.contains("pts/m²"))
        );
        assert!(summary["carbon"].is_null(), "{}", summary["carbon"]);
        let runs = get(s.url(&format!("/v1/plots/{plot}/runs"))).await;
        let run = &runs.as_array().unwrap()[0];
        assert_eq!(run["status"], "no_measurable_stems", "{run}");
        assert!(run["carbon_mg_ha"].is_null(), "{run}");
    }
}

on_both_backends! {
    /// A lab portal on another origin: its browser's preflight is answered for the configured
    /// origin (no token needed for it), refused for any other, and the real request carries the
    /// CORS headers a browser needs to read the answer and the tus upload headers.
    #[tokio::test]
    async fn cors_preflight_for_the_configured_portal_only() {
        let e = env();
        let portal = "https://portal.example.org";
        let s = Server::start(e.dir.path(), &["--cors-origin", portal]);
        let preflight = |origin: &'static str| {
            e.http
                .request(reqwest::Method::OPTIONS, s.url("/v1/plots"))
                .header("origin", origin)
                .header("access-control-request-method", "POST")
                .header(
                    "access-control-request-headers",
                    "authorization,content-type",
                )
                .send()
        };
        let ok = preflight(portal).await.unwrap();
        assert!(ok.status().is_success(), "{}", ok.status());
        let h = ok.headers();
        assert_eq!(h["access-control-allow-origin"], portal);
        let allowed = h["access-control-allow-headers"]
            .to_str()
            .unwrap()
            .to_lowercase();
        assert!(
            allowed.contains("authorization") && allowed.contains("upload-offset"),
            "{allowed}"
        );
        assert!(
            h["access-control-allow-methods"]
                .to_str()
                .unwrap()
                .contains("POST")
        );

        let other = preflight("https://elsewhere.example.com").await.unwrap();
        assert!(
            other.headers().get("access-control-allow-origin").is_none(),
            "another origin must not be allowed"
        );

        let real = e
            .http
            .get(s.url("/v1/plots"))
            .header("origin", portal)
            .bearer_auth(&e.reader)
            .send()
            .await
            .unwrap();
        assert_eq!(real.status(), StatusCode::OK);
        assert_eq!(real.headers()["access-control-allow-origin"], portal);
        let exposed = real.headers()["access-control-expose-headers"]
            .to_str()
            .unwrap()
            .to_lowercase();
        assert!(
            exposed.contains("location") && exposed.contains("upload-offset"),
            "{exposed}"
        );

        // An OPTIONS that is no preflight (tus discovery by a field laptop) still reaches tus.
        let tus = e
            .http
            .request(reqwest::Method::OPTIONS, s.url("/v1/uploads/any"))
            .send()
            .await
            .unwrap();
        assert_eq!(tus.status(), StatusCode::NO_CONTENT);
        assert_eq!(tus.headers()["tus-version"], "1.0.0");

        // Off by default: no CORS headers at all.
        s.kill();
        let plain = Server::start(e.dir.path(), &[]);
        let r = e
            .http
            .request(reqwest::Method::OPTIONS, plain.url("/v1/plots"))
            .header("origin", portal)
            .header("access-control-request-method", "POST")
            .send()
            .await
            .unwrap();
        assert!(r.headers().get("access-control-allow-origin").is_none());
    }
}

on_both_backends! {
    /// A plot in UTM zone 32N: its GeoJSON is WGS 84 longitude/latitude where the zone puts the
    /// trees (checked against the meridian-arc approximation, not the library that computed it);
    /// a scan whose file declares another CRS, and a plot in degrees, are refused with 422.
    #[tokio::test]
    async fn a_utm_plot_serves_wgs84_geojson_and_refuses_scans_in_another_crs() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let (e0, n0) = (500_000.0, 5_000_000.0);
        let plot = create_plot_with(&e, &s, &json!({"name": "utm", "crs": "EPSG:32632", "sensor": "TLS", "geometry": {"center": [e0 + 5.0, n0 + 5.0], "radius_m": 5.0}})).await;
        let scene = tlscarbon::synth::generate(&small_spec(1));
        let shifted: Vec<[f64; 3]> = scene
            .points
            .iter()
            .map(|p| [p[0] + e0, p[1] + n0, p[2]])
            .collect();
        let las = e.dir.path().join("utm.las");
        tlscarbon::io::lasio::write(&las, &tlscarbon::cloud::Cloud::from_world(&shifted, 0)).unwrap();
        let (st, body) = upload(&e, &s, &plot, std::fs::read(&las).unwrap()).await;
        assert_eq!(st, StatusCode::CREATED, "{body}");
        let id = submit(&e, &s, &plot).await;
        let j = wait_done(&e, &s, &id, Duration::from_secs(120)).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        let geo: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/trees?format=geojson")).await;
        let features = geo["features"].as_array().unwrap();
        assert!(!features.is_empty(), "{geo}");
        // Transverse Mercator near its central meridian (9° E): easting offset over the scaled
        // parallel radius; northing over k0 = 0.9996 past the meridian arc to 45° (4 984 944 m),
        // 111 132 m per degree of latitude there.
        for f in features {
            let (x, y) = (
                f["properties"]["x"].as_f64().unwrap(),
                f["properties"]["y"].as_f64().unwrap(),
            );
            let lat = 45.0 + (y / 0.9996 - 4_984_944.4) / 111_132.0;
            let lon = 9.0 + (x - e0) / (0.9996 * 111_320.0 * lat.to_radians().cos());
            let c = f["geometry"]["coordinates"].as_array().unwrap();
            let (glon, glat) = (c[0].as_f64().unwrap(), c[1].as_f64().unwrap());
            assert!(
                (glon - lon).abs() < 1e-4 && (glat - lat).abs() < 1e-3,
                "tree at {x},{y}: {glon},{glat} vs ≈{lon},{lat}"
            );
        }
        let bbox: Vec<f64> = geo["bbox"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        assert!(
            bbox[0] <= bbox[2]
                && bbox[1] <= bbox[3]
                && (bbox[0] - 9.0).abs() < 0.01
                && (bbox[1] - 45.15).abs() < 0.01,
            "{bbox:?}"
        );
        assert!(geo.get("crs_name").is_none() && geo["native_crs"] == "EPSG:32632");

        // lidR's MixedConifer declares EPSG:26912 (NAD83 / UTM 12N): not a scan of a WGS 84 zone 12 plot.
        if let Some(d) = common::data() {
            let other = create_plot_with(
                &e,
                &s,
                &json!({"name": "z12", "crs": "EPSG:32612", "sensor": "ALS"}),
            )
            .await;
            let (st, body) = upload(
                &e,
                &s,
                &other,
                std::fs::read(d.join("lidr/MixedConifer.laz")).unwrap(),
            )
            .await;
            assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY, "{body}");
            let msg = body["message"].as_str().unwrap();
            assert!(
                msg.contains("EPSG:26912") && msg.contains("EPSG:32612"),
                "{msg}"
            );
        }
        let r = e
            .http
            .post(s.url("/v1/plots"))
            .bearer_auth(&e.admin)
            .json(&json!({"name": "degrees", "crs": "EPSG:4326", "sensor": "TLS"}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let body: Value = r.json().await.unwrap();
        assert!(
            body["message"].as_str().unwrap().contains("geographic"),
            "{body}"
        );
    }
}

on_both_backends! {
    /// What an HTML form sends (`multipart/form-data`) stores the same scan as the raw body: same
    /// SHA-256, size and point count; a form without a file part is a 400 that says what to send.
    #[tokio::test]
    async fn a_multipart_upload_equals_the_raw_one() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let bytes = std::fs::read(las_of(&small_spec(3), &e.dir.path().join("s.las"))).unwrap();
        let raw_plot = create_plot(&e, &s, "raw").await;
        let (st, raw) = upload(&e, &s, &raw_plot, bytes.clone()).await;
        assert_eq!(st, StatusCode::CREATED, "{raw}");
        let form_plot = create_plot(&e, &s, "form").await;
        let form = |field: &str, file: &[u8]| {
            let mut b =
                b"--XyZ\r\nContent-Disposition: form-data; name=\"note\"\r\n\r\nfield crew 2\r\n"
                    .to_vec();
            b.extend(format!("--XyZ\r\nContent-Disposition: form-data; name=\"{field}\"; filename=\"plot 7.las\"\r\nContent-Type: application/octet-stream\r\n\r\n").as_bytes());
            b.extend(file);
            b.extend(b"\r\n--XyZ--\r\n");
            b
        };
        let post = |body: Vec<u8>| {
            e.http
                .post(s.url(&format!("/v1/plots/{form_plot}/scans")))
                .bearer_auth(&e.admin)
                .header("content-type", "multipart/form-data; boundary=XyZ")
                .body(body)
                .send()
        };
        let r = post(form("scan", &bytes)).await.unwrap();
        let status = r.status();
        let via_form: Value = r.json().await.unwrap();
        assert_eq!(status, StatusCode::CREATED, "{via_form}");
        assert_eq!(via_form["sha256"], raw["sha256"]);
        assert_eq!(via_form["point_count"], raw["point_count"]);
        assert_eq!(via_form["bytes"], raw["bytes"]);
        let r = post(
            b"--XyZ\r\nContent-Disposition: form-data; name=\"note\"\r\n\r\nno file\r\n--XyZ--\r\n"
                .to_vec(),
        )
        .await
        .unwrap();
        assert_eq!(r.status(), StatusCode::BAD_REQUEST);
        let body: Value = r.json().await.unwrap();
        assert!(body["message"].as_str().unwrap().contains("scan"), "{body}");
    }
}

on_both_backends! {
    /// The README's example configuration file is one the service accepts (every key known).
    #[tokio::test]
    async fn the_example_config_file_is_accepted() {
        let e = env();
        let example = concat!(env!("CARGO_MANIFEST_DIR"), "/docs/tlscarbon.example.toml");
        let s = Server::start(e.dir.path(), &["--config", example]);
        let health: Value = e
            .http
            .get(s.url("/healthz"))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        assert_eq!(health["status"], "ok");
    }
}

on_both_backends! {
    /// ASCII, PLY and E57 scans go through the API as through the CLI: recognised by their
    /// content (an upload has no name to trust), counted, stored and processed to the same trees
    /// as the LAS they were written from (the E57 as two stations, the second in its own frame
    /// with its pose); a file that is no cloud at all is refused naming the formats.
    #[tokio::test]
    async fn ascii_and_ply_scans_upload_and_process_like_las() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let las = las_of(&small_spec(3), &e.dir.path().join("s.las"));
        let cloud = tlscarbon::io::read_cloud(&las, 0, u64::MAX).unwrap();
        let xyz: String = (0..cloud.len())
            .map(|i| cloud.world(i))
            .map(|p| format!("{:.3} {:.3} {:.3}\n", p[0], p[1], p[2]))
            .collect();
        let ply = format!(
            "ply\nformat ascii 1.0\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nend_header\n{xyz}",
            cloud.len()
        );
        let e57 = e57_of_two_stations(&cloud, &e.dir.path().join("s.e57"));
        let mut results = Vec::new();
        for (format, bytes) in [
            ("las", std::fs::read(&las).unwrap()),
            ("ascii", xyz.into_bytes()),
            ("ply", ply.into_bytes()),
            ("e57", std::fs::read(&e57).unwrap()),
        ] {
            let plot = create_plot(&e, &s, format).await;
            let (st, v) = upload(&e, &s, &plot, bytes).await;
            assert_eq!(st, StatusCode::CREATED, "{format}: {v}");
            assert_eq!(v["point_count"], cloud.len(), "{format}: {v}");
            assert_eq!(v["info_json"]["format"], format, "{v}");
            let job = submit(&e, &s, &plot).await;
            let done = wait_done(&e, &s, &job, Duration::from_secs(120)).await;
            assert_eq!(done["state"], "succeeded", "{format}: {done}");
            let trees: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/trees")).await;
            let dbh: Vec<f64> = trees["trees"]
                .as_array()
                .unwrap()
                .iter()
                .map(|t| t["dbh_cm"].as_f64().unwrap())
                .collect();
            assert!(!dbh.is_empty(), "{format}: no trees");
            results.push((format, dbh));
        }
        // The same trees; DBH within 0.1 cm (a cloud read from text takes another local origin
        // than the LAS header's, so the voxel grid of the subsampling shifts: measured ≤ 0.03 cm).
        for (format, dbh) in &results[1..] {
            let las = &results[0].1;
            assert_eq!(dbh.len(), las.len(), "{format}: {dbh:?} vs LAS {las:?}");
            assert!(
                dbh.iter().zip(las).all(|(a, b)| (a - b).abs() <= 0.1),
                "{format}: {dbh:?} vs LAS {las:?}"
            );
        }
        let plot = create_plot(&e, &s, "junk").await;
        let (st, v) = upload(&e, &s, &plot, b"field notes\nno numbers here\n".to_vec()).await;
        assert_eq!(st, StatusCode::UNPROCESSABLE_ENTITY, "{v}");
        assert!(
            v["message"]
                .as_str()
                .unwrap()
                .contains("LAS/LAZ, E57, PLY or ASCII"),
            "{v}"
        );
    }
}

/// `cloud` as an E57 of two stations: the first half in the project frame, the second in a
/// station frame turned 90° about z and shifted, with the pose that maps it back.
fn e57_of_two_stations(cloud: &Cloud, path: &std::path::Path) -> std::path::PathBuf {
    use e57::{Quaternion, Record, RecordValue, Transform, Translation};
    let mut w = e57::E57Writer::from_file(path, "tlscarbon-test").unwrap();
    let half = cloud.len() / 2;
    let t = [-20.0, 5.0, 1.5];
    let c = std::f64::consts::FRAC_1_SQRT_2;
    for (k, range) in [(0, 0..half), (1, half..cloud.len())] {
        let proto = vec![
            Record::CARTESIAN_X_F64,
            Record::CARTESIAN_Y_F64,
            Record::CARTESIAN_Z_F64,
        ];
        let mut pc = w.add_pointcloud(&format!("station-{k}"), proto).unwrap();
        if k == 1 {
            // world = Rz(90°) · local + t, so local = Rz(−90°) · (world − t).
            pc.set_transform(Some(Transform {
                rotation: Quaternion {
                    w: c,
                    x: 0.0,
                    y: 0.0,
                    z: c,
                },
                translation: Translation {
                    x: t[0],
                    y: t[1],
                    z: t[2],
                },
            }));
        }
        for i in range {
            let p = cloud.world(i);
            let q = if k == 1 {
                let d = [p[0] - t[0], p[1] - t[1], p[2] - t[2]];
                [d[1], -d[0], d[2]]
            } else {
                p
            };
            pc.add_point(q.iter().map(|v| RecordValue::Double(*v)).collect())
                .unwrap();
        }
        pc.finalize().unwrap();
    }
    w.finalize().unwrap();
    path.to_path_buf()
}

on_both_backends! {
    /// A campaign's stations uploaded one by one, each in its own scanner frame, registered in the
    /// job (mode `auto`, no targets: from the stems); the report is served at
    /// `/v1/plots/{id}/registration` as documented, and a plot of one scan has none (404).
    #[tokio::test(flavor = "multi_thread")]
    async fn stations_uploaded_one_by_one_register_in_the_job() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let c = crate::common::small_campaign(8);
        let plot = create_plot_with(
            &e,
            &s,
            &json!({"name": "campaign", "crs": "local", "sensor": "TLS", "params": {"register": {"mode": "auto"}}}),
        )
        .await;
        for (k, pts) in c.scans.iter().enumerate() {
            let path = e.dir.path().join(format!("station_{k}.las"));
            tlscarbon::io::lasio::write(&path, &Cloud::from_world(pts, 0)).unwrap();
            let post = |query: String| {
                e.http
                    .post(s.url(&format!("/v1/plots/{plot}/scans?{query}")))
                    .bearer_auth(&e.admin)
                    .body(std::fs::read(&path).unwrap())
                    .send()
            };
            // Half a prior is refused, naming what is missing; nothing is stored.
            let r = post(format!("station=S{k}&x=1&y=2")).await.unwrap();
            assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
            assert!(r.text().await.unwrap().contains("yaw_deg"));
            let r = post(format!("station=S{k}")).await.unwrap();
            assert_eq!(r.status(), StatusCode::CREATED);
            let v: Value = r.json().await.unwrap();
            assert_eq!(v["info_json"]["station"]["name"], format!("S{k}"));
        }
        let job = submit(&e, &s, &plot).await;
        let done = wait_done(&e, &s, &job, Duration::from_secs(300)).await;
        assert_eq!(done["state"], "succeeded", "{done}");
        let url = format!("/v1/plots/{plot}/registration");
        let r = conforms(&e, &s, "/v1/plots/{id}/registration", &url).await;
        let scans = r["scans"].as_array().unwrap();
        assert_eq!(scans.len(), 3, "{r}");
        let methods: Vec<&str> = scans
            .iter()
            .map(|s| s["method"].as_str().unwrap())
            .collect();
        assert_eq!(
            methods.iter().filter(|m| **m == "reference").count(),
            1,
            "{methods:?}"
        );
        assert_eq!(
            methods.iter().filter(|m| **m == "stems").count(),
            2,
            "{methods:?}"
        );
        assert_eq!(r["pass"], true, "{r}");
        for (k, sc) in scans.iter().enumerate() {
            assert_eq!(sc["station"], format!("S{k}"), "the upload's station name");
        }
        let trees = get_json(&e, &s, &format!("/v1/plots/{plot}/trees")).await;
        assert!(trees["trees"].as_array().unwrap().len() >= 8, "{trees}");
        let single = create_plot(&e, &s, "single").await;
        let las = las_of(&small_spec(3), &e.dir.path().join("single.las"));
        upload(&e, &s, &single, std::fs::read(&las).unwrap()).await;
        let job = submit(&e, &s, &single).await;
        wait_done(&e, &s, &job, Duration::from_secs(120)).await;
        let r = e
            .http
            .get(s.url(&format!("/v1/plots/{single}/registration")))
            .bearer_auth(&e.reader)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::NOT_FOUND);
    }
}

on_both_backends! {
    /// A plot too big for the job memory budget as a whole runs when cut into tiles: the
    /// budget is checked against its largest tile, the job lists its tiles (all done, each with
    /// its points, time and memory), and its trees are the untiled plot's.
    #[tokio::test]
    async fn a_plot_too_big_for_the_budget_runs_in_tiles() {
        let e = env();
        let spec = SceneSpec {
            seed: 17,
            size: 32.0,
            trees: 12,
            crown_points: 6000,
            shrubs: 3,
            ..Default::default()
        };
        let las = std::fs::read(las_of(&spec, &e.dir.path().join("p.las"))).unwrap();
        let points = tlscarbon::io::inspect(&e.dir.path().join("p.las"), u64::MAX)
            .unwrap()
            .1
            .point_count;
        // Between what the whole plot needs (96 MiB + 120 B a point with the QSM) and what
        // its largest tile needs (under half of the points).
        let mb = 96 + points * 120 * 3 / 4 / (1 << 20);
        let s = Server::start(e.dir.path(), &["--job-memory-mb", &mb.to_string()]);
        let plot = |name: &str, params: Value| {
            json!({"name": name, "crs": "local", "sensor": "TLS",
                "geometry": {"center": [16.0, 16.0], "radius_m": 15.0}, "params": params})
        };
        let mut runs = Vec::new();
        for (name, params) in [
            ("whole", json!({})),
            ("tiled", json!({"tiles": {"size_m": 11.0, "buffer_m": 4.0}})),
        ] {
            let p = create_plot_with(&e, &s, &plot(name, params)).await;
            let (st, _) = upload(&e, &s, &p, las.clone()).await;
            assert_eq!(st, StatusCode::CREATED);
            let id = submit(&e, &s, &p).await;
            runs.push((p, wait_done(&e, &s, &id, Duration::from_secs(300)).await));
        }
        let (whole, tiled) = (&runs[0].1, &runs[1].1);
        assert_eq!(whole["state"], "failed", "{whole}");
        assert!(
            whole["error"].as_str().unwrap().contains("memory budget"),
            "{whole}"
        );
        assert_eq!(tiled["state"], "succeeded", "{tiled}");
        let tiles = tiled["tiles"].as_array().unwrap();
        assert!(tiles.len() >= 9, "{tiled}");
        for t in tiles {
            assert_eq!(t["state"], "done", "{t}");
            assert!(t["points"].as_u64().unwrap() < points * 3 / 4, "{t}");
            assert!(t["seconds"].as_f64().unwrap() > 0.0, "{t}");
            assert!(t["peak_mib"].as_f64().unwrap() > 0.0, "{t}");
        }
        let id = tiled["id"].as_str().unwrap();
        conforms(&e, &s, "/v1/jobs/{id}", &format!("/v1/jobs/{id}")).await;
        // The same plot, untiled, on a server with room for it.
        drop(s);
        let s = Server::start(e.dir.path(), &[]);
        let p = create_plot_with(&e, &s, &plot("whole", json!({}))).await;
        let (st, _) = upload(&e, &s, &p, las.clone()).await;
        assert_eq!(st, StatusCode::CREATED);
        let id = submit(&e, &s, &p).await;
        let j = wait_done(&e, &s, &id, Duration::from_secs(300)).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        let trees = |p: String| {
            let (e, s) = (&e, &s);
            async move { get_json(e, s, &format!("/v1/plots/{p}/trees")).await["trees"].clone() }
        };
        let (a, b) = (trees(p).await, trees(runs[1].0.clone()).await);
        let (a, b) = (a.as_array().unwrap(), b.as_array().unwrap());
        assert!(a.len() >= 8, "{a:?}");
        assert_eq!(a.len(), b.len());
        for (u, v) in a.iter().zip(b) {
            let f = |t: &Value, k: &str| t[k].as_f64().unwrap_or(f64::NAN);
            assert!((f(u, "x") - f(v, "x")).hypot(f(u, "y") - f(v, "y")) <= 0.01, "{u} vs {v}");
            assert!((f(u, "dbh_cm") - f(v, "dbh_cm")).abs() <= 0.2, "{u} vs {v}");
        }
    }
}

on_both_backends! {
    /// Repeat campaigns through the API: two campaigns of a regrown plot uploaded with
    /// `?campaign=` (one through tus), their monuments PUT, a job per campaign, then the change
    /// in every format; and the bad inputs, each a 4xx naming the problem.
    #[tokio::test]
    async fn two_campaigns_of_a_plot_give_its_change() {
        use tlscarbon::synth::{RegrowthSpec, regrowth};
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let g = regrowth(&RegrowthSpec { radius_m: 9.0, trees: 10, ..Default::default() });
        let plot = create_plot_with(&e, &s, &json!({"name": "regrowth", "crs": "local",
            "sensor": "TLS", "params": {"biomass": {"route": "chave2014"}}})).await;
        let las = |name: &str, points: &[[f64; 3]]| {
            let p = e.dir.path().join(name);
            tlscarbon::io::lasio::write(&p, &Cloud::from_world(points, 0)).unwrap();
            std::fs::read(p).unwrap()
        };
        let (a, b) = (las("a.las", &g.from), las("b.las", &g.to));
        let post = |url: String, body: Vec<u8>| {
            e.http.post(s.url(&url)).bearer_auth(&e.admin).body(body).send()
        };
        let r = post(format!("/v1/plots/{plot}/scans?campaign=2026-06"), a.clone()).await.unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
        assert_eq!(r.json::<Value>().await.unwrap()["campaign"], "2026-06");
        // The same bytes as a scan of another campaign are refused, naming the first.
        let r = post(format!("/v1/plots/{plot}/scans?campaign=2031-06"), a.clone()).await.unwrap();
        assert_eq!(r.status(), StatusCode::CONFLICT);
        assert!(r.text().await.unwrap().contains("campaign 2026-06"));
        let r = post(format!("/v1/plots/{plot}/scans?campaign=a/b"), b.clone()).await.unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        // The later campaign through a resumable upload, its campaign in the metadata.
        let meta = format!("filename Yi5sYXM=,campaign {}", base64_of("2031-06"));
        let r = e.http.post(s.url(&format!("/v1/plots/{plot}/uploads")))
            .bearer_auth(&e.admin)
            .header("Tus-Resumable", "1.0.0")
            .header("Upload-Length", b.len().to_string())
            .header("Upload-Metadata", meta)
            .send().await.unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
        let at = r.headers()["location"].to_str().unwrap().to_string();
        let r = e.http.patch(s.url(&at)).bearer_auth(&e.admin)
            .header("Tus-Resumable", "1.0.0")
            .header("Upload-Offset", "0")
            .header("Content-Type", "application/offset+octet-stream")
            .body(b).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::NO_CONTENT);

        // No run yet: the change names the campaign that lacks one.
        let r = e.http.get(s.url(&format!("/v1/plots/{plot}/change"))).bearer_auth(&e.reader)
            .send().await.unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        assert!(r.text().await.unwrap().contains("has no succeeded run"));

        for (label, m) in [("2026-06", &g.monuments_from), ("2031-06", &g.monuments_to)] {
            let monuments: Vec<Value> = m.iter().map(|(id, q)| json!({"id": id, "xyz": q})).collect();
            let r = e.http.put(s.url(&format!("/v1/plots/{plot}/campaigns/{label}")))
                .bearer_auth(&e.admin).json(&json!({"monuments": monuments}))
                .send().await.unwrap();
            assert_eq!(r.status(), StatusCode::OK, "{}", r.text().await.unwrap());
        }
        let r = e.http.put(s.url(&format!("/v1/plots/{plot}/campaigns/2031-06")))
            .bearer_auth(&e.admin).json(&json!({"date": "June 2031"})).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let campaigns = conforms(&e, &s, "/v1/plots/{id}/campaigns", &format!("/v1/plots/{plot}/campaigns")).await;
        let c = campaigns.as_array().unwrap();
        assert_eq!(c.len(), 2, "{campaigns}");
        assert_eq!((&c[0]["label"], &c[0]["reference"], &c[0]["scans"]), (&json!("2026-06"), &json!(true), &json!(1)));
        assert_eq!((&c[1]["label"], &c[1]["reference"], &c[1]["scans"]), (&json!("2031-06"), &json!(false), &json!(1)));
        assert_eq!(c[1]["monuments"].as_array().unwrap().len(), g.monuments_to.len());

        for label in ["2026-06", "2031-06"] {
            let r = post(format!("/v1/plots/{plot}/jobs?campaign={label}"), Vec::new()).await.unwrap();
            assert_eq!(r.status(), StatusCode::ACCEPTED);
            let job: Value = r.json().await.unwrap();
            assert_eq!(job["campaign"], label);
            let done = wait_done(&e, &s, job["id"].as_str().unwrap(), Duration::from_secs(120)).await;
            assert_eq!(done["state"], "succeeded", "{done}");
        }
        let r = post(format!("/v1/plots/{plot}/jobs?campaign=2040-01"), Vec::new()).await.unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);

        let c = conforms(&e, &s, "/v1/plots/{id}/change", &format!("/v1/plots/{plot}/change")).await;
        assert_eq!((&c["from"], &c["to"]), (&json!("2026-06"), &json!("2031-06")));
        assert!((c["years"].as_f64().unwrap() - 5.0).abs() < 0.01, "years from the labels: {}", c["years"]);
        let reg = &c["coregistration"];
        // The runs kept their ground, lower stems and rasters in the scan store: ICP refines
        // the monuments' fit, the stump tells the felled tree, and the terrain is compared.
        assert_eq!(reg["method"], "monuments_icp", "{reg}");
        assert_eq!(reg["icp"]["pass"], true, "{reg}");
        assert_eq!(reg["moved"], json!([g.moved]), "{reg}");
        assert_eq!(c["ok"], true, "{reg}");
        let count = |fate: &str| c["trees"].as_array().unwrap().iter().filter(|t| t["fate"] == fate).count();
        let truth = |fate: &str| g.trees.iter().filter(|t| t.fate == fate).count();
        for fate in ["survivor", "ingrowth", "died", "felled"] {
            assert_eq!(count(fate), truth(fate), "{fate}: {}", c["trees"]);
        }
        let terrain = &c["terrain"]["metrics"];
        assert!(terrain["share_significant"].as_f64().unwrap() <= 0.05, "{terrain}");
        let pc = &c["plot_change"];
        assert!(pc["width_ratio"].as_f64().unwrap() < 0.5, "{pc}");

        let get = |q: &str| e.http.get(s.url(&format!("/v1/plots/{plot}/change?{q}"))).bearer_auth(&e.reader).send();
        let csv = get("format=csv").await.unwrap().text().await.unwrap();
        assert_eq!(csv.lines().count(), c["trees"].as_array().unwrap().len() + 1);
        let geo: Value = get("format=geojson").await.unwrap().json().await.unwrap();
        assert_eq!(geo["features"].as_array().unwrap().len(), c["trees"].as_array().unwrap().len());
        let html = get("format=html").await.unwrap().text().await.unwrap();
        for part in ["id=\"delta-c\"", "id=\"fate-map\"", "id=\"monuments\"", "id=\"d-dbh-histogram\"", "id=\"dod-map\"", "moved: left out"] {
            assert!(html.contains(part), "the change report has no {part}");
        }
        for (q, want) in [("from=2031-06&to=2031-06", StatusCode::UNPROCESSABLE_ENTITY), ("to=1999", StatusCode::NOT_FOUND), ("format=pdf", StatusCode::UNPROCESSABLE_ENTITY)] {
            assert_eq!(get(q).await.unwrap().status(), want, "{q}");
        }
        // A plot of one campaign has no change, and says so.
        let single = create_plot(&e, &s, "single").await;
        assert_eq!(upload(&e, &s, &single, las("c.las", &g.from[..g.from.len() / 2])).await.0, StatusCode::CREATED);
        let r = e.http.get(s.url(&format!("/v1/plots/{single}/change"))).bearer_auth(&e.reader).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        assert!(r.text().await.unwrap().contains("one campaign only"));
        let listed = get_json(&e, &s, &format!("/v1/plots/{single}/campaigns")).await;
        assert_eq!(listed[0]["label"], "default");
        s.kill();
    }
}

/// Standard base64 of `s` (tus metadata values).
fn base64_of(s: &str) -> String {
    use base64::Engine;
    base64::engine::general_purpose::STANDARD.encode(s)
}
