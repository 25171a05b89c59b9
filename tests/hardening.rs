//! Hostile input and hostile clients, against the real server binary: every case gets a 4xx
//! naming the problem (or a failed job with its reason), the server keeps answering, and
//! nothing of a refused request stays on disk or in the database.
#[macro_use]
mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::hostile;
use common::server::*;
use reqwest::StatusCode;
use serde_json::{Value, json};

#[test]
fn hostile_corpus_matches_its_generator() {
    let dir = hostile::dir();
    let write = std::env::var_os("TLSCARBON_WRITE_HOSTILE").is_some();
    if write {
        std::fs::create_dir_all(&dir).unwrap();
    }
    for (name, _, bytes) in hostile::build() {
        let path = dir.join(name);
        if write {
            std::fs::write(&path, &bytes).unwrap();
        }
        let committed = std::fs::read(&path).unwrap_or_else(|_| panic!("{name} missing: regenerate with TLSCARBON_WRITE_HOSTILE=1 cargo test --test hardening"));
        assert!(committed == bytes, "{name} differs from its generator");
    }
}

#[test]
fn every_hostile_scan_is_refused_with_its_reason() {
    for (name, says, bytes) in hostile::build() {
        let e = tlscarbon::io::lasio::inspect_reader(std::io::Cursor::new(bytes.clone()))
            .expect_err(name)
            .to_string();
        eprintln!("{name}: {e}");
        assert!(e.contains(says), "{name}: {e:?} lacks {says:?}");
        let e = tlscarbon::io::lasio::read_from(std::io::Cursor::new(bytes), 0, u64::MAX, true)
            .expect_err(name)
            .to_string();
        assert!(e.contains(says), "{name} (read): {e:?} lacks {says:?}");
    }
    // A PLY declaring 4·10⁹ vertices in 100 bytes.
    let ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
    let e =
        tlscarbon::io::ply::read_from(std::io::Cursor::new(&ply), ply.len() as u64, 0, u64::MAX)
            .unwrap_err()
            .to_string();
    assert!(e.contains("hold at most"), "{e}");
}

/// Inputs the fuzzers found (`tests/hostile/fuzz_*`): refused or read, never a crash.
#[test]
fn fuzzer_findings_stay_fixed() {
    for e in std::fs::read_dir(hostile::dir())
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("fuzz_"))
    {
        let bytes = std::fs::read(e.path()).unwrap();
        let r = tlscarbon::io::lasio::inspect_reader(std::io::Cursor::new(bytes.clone()));
        eprintln!("{}: {:?}", e.path().display(), r.as_ref().err());
        let _ = tlscarbon::io::lasio::read_from(std::io::Cursor::new(bytes), 0, 1_000_000, true);
    }
}

async fn health(e: &Env, s: &Server) {
    let r = e
        .http
        .get(s.url("/healthz"))
        .send()
        .await
        .expect("server down");
    assert_eq!(r.status(), StatusCode::OK);
}

on_both_backends! {
    #[tokio::test]
    async fn hostile_uploads_are_refused_at_the_door_and_leave_nothing() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let plot = create_plot(&e, &s, "hostile").await;
        let cases = hostile::build();
        // The two files that used to abort the server, three times each; then every case once.
        let crashers = ["las14_count_overflow.las", "laz_declares_4e9_points.laz"];
        let order: Vec<&hostile::Case> = crashers
            .iter()
            .flat_map(|n| std::iter::repeat_n(cases.iter().find(|c| c.0 == *n).unwrap(), 3))
            .chain(cases.iter())
            .collect();
        for (name, says, bytes) in order {
            let (st, v) = upload(&e, &s, &plot, bytes.clone()).await;
            assert!(st.is_client_error(), "{name}: {st} {v}");
            assert!(
                v["message"].as_str().unwrap_or("").contains(says),
                "{name}: {v}"
            );
            health(&e, &s).await;
        }
        // The same through a resumable upload: refused when the last byte lands, and gone.
        let (_, _, bytes) = cases
            .iter()
            .find(|c| c.0 == "laz_declares_4e9_points.laz")
            .unwrap();
        let r = e
            .http
            .post(s.url(&format!("/v1/plots/{plot}/uploads")))
            .bearer_auth(&e.admin)
            .header("Tus-Resumable", "1.0.0")
            .header("Upload-Length", bytes.len())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
        let loc = r.headers()["location"].to_str().unwrap().to_string();
        let r = e
            .http
            .patch(s.url(&loc))
            .bearer_auth(&e.admin)
            .header("Tus-Resumable", "1.0.0")
            .header("Upload-Offset", 0)
            .header("Content-Type", "application/offset+octet-stream")
            .body(bytes.clone())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let r = e
            .http
            .head(s.url(&loc))
            .bearer_auth(&e.admin)
            .header("Tus-Resumable", "1.0.0")
            .send()
            .await
            .unwrap();
        assert_eq!(
            r.status(),
            StatusCode::NOT_FOUND,
            "a refused upload is removed"
        );
        assert_eq!(
            std::fs::read_dir(e.dir.path().join("uploads"))
                .unwrap()
                .count(),
            0,
            "nothing left in uploads/"
        );
        let scans: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/scans")).await;
        assert_eq!(scans.as_array().unwrap().len(), 0, "no scan row");
        assert!(
            std::fs::read_dir(e.dir.path().join("scans"))
                .unwrap()
                .flatten()
                .all(|d| std::fs::read_dir(d.path()).map_or(true, |mut f| f.next().is_none()))
        );
    }
}

on_both_backends! {
    #[tokio::test]
    async fn a_worker_that_aborts_fails_only_its_job() {
        let e = env();
        // Every worker aborts as it starts reading, as a failed allocation would.
        let s = Server::start_with(
            e.dir.path(),
            &[],
            &[("TLSCARBON_FAILPOINTS", "worker.read:abort")],
        );
        let plot = create_plot(&e, &s, "abort").await;
        let las = std::fs::read(las_of(&small_spec(2), &e.dir.path().join("s.las"))).unwrap();
        assert_eq!(upload(&e, &s, &plot, las).await.0, StatusCode::CREATED);
        for _ in 0..3 {
            let id = submit(&e, &s, &plot).await;
            let j = wait_done(&e, &s, &id, Duration::from_secs(60)).await;
            assert_eq!(j["state"], "failed", "{j}");
            let why = j["error"].as_str().unwrap();
            assert!(why.contains("aborted") && why.contains("`read`"), "{why}");
            assert_eq!(j["attempts"], 1, "a crashed job is not retried");
            health(&e, &s).await;
        }
    }
}

on_both_backends! {
    #[tokio::test]
    async fn the_memory_budget_refuses_a_plot_before_reading_it() {
        let e = env();
        // The plot holds 286 k points: about 130 MiB with the QSM, 110 MiB without.
        let s = Server::start(e.dir.path(), &["--job-memory-mb", "120"]);
        let plot = create_plot(&e, &s, "budget").await;
        let las = std::fs::read(las_of(&small_spec(3), &e.dir.path().join("s.las"))).unwrap();
        assert_eq!(upload(&e, &s, &plot, las).await.0, StatusCode::CREATED);
        let id = submit(&e, &s, &plot).await;
        let j = wait_done(&e, &s, &id, Duration::from_secs(60)).await;
        let why = j["error"].as_str().unwrap_or("");
        assert!(
            j["state"] == "failed"
                && why.contains("job memory budget of 120 MiB")
                && why.contains("qsm.enabled"),
            "{j}"
        );
        // Without the QSM the same plot fits.
        let r = e
            .http
            .post(s.url(&format!("/v1/plots/{plot}/jobs")))
            .bearer_auth(&e.admin)
            .json(&json!({"params": {"qsm": {"enabled": false}}}))
            .send()
            .await
            .unwrap();
        let id: String = r.json::<Value>().await.unwrap()["id"]
            .as_str()
            .unwrap()
            .into();
        let j = wait_done(&e, &s, &id, Duration::from_secs(120)).await;
        assert_eq!(j["state"], "succeeded", "{j}");
    }
}

on_both_backends! {
    #[tokio::test]
    async fn absurd_numbers_get_422_naming_the_field() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let post = |path: &str, body: Value| {
            e.http
                .post(s.url(path))
                .bearer_auth(&e.admin)
                .json(&body)
                .send()
        };
        let base = json!({"name": "x", "crs": "local", "sensor": "TLS"});
        let with = |k: &str, v: Value| {
            let mut b = base.clone();
            b[k] = v;
            b
        };
        for (body, field) in [
            (
                with("geometry", json!({"center": [0, 0], "radius_m": 1e308})),
                "geometry.radius_m",
            ),
            (with("carbon_fraction", json!(4.0)), "carbon_fraction"),
            (
                with(
                    "params",
                    json!({"biomass": {"default_wood_density": 1e308}}),
                ),
                "biomass.default_wood_density",
            ),
            (
                with("params", json!({"biomass": {"root_shoot": -5}})),
                "biomass.root_shoot",
            ),
            (
                with("params", json!({"dbh": {"height_m": -1}})),
                "dbh.height_m",
            ),
        ] {
            let r = post("/v1/plots", body.clone()).await.unwrap();
            assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY, "{body}");
            let v: Value = r.json().await.unwrap();
            assert!(
                v["message"].as_str().unwrap().contains(field),
                "{field}: {v}"
            );
        }
        let plot = create_plot(&e, &s, "ok").await;
        let las = std::fs::read(las_of(&small_spec(4), &e.dir.path().join("s.las"))).unwrap();
        upload(&e, &s, &plot, las).await;
        let r = post(
            &format!("/v1/plots/{plot}/jobs"),
            json!({"params": {"biomass": {"root_shoot": -5}}}),
        )
        .await
        .unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        assert!(
            r.json::<Value>().await.unwrap()["message"]
                .as_str()
                .unwrap()
                .contains("biomass.root_shoot")
        );
        for (csv, says) in [
            ("tree_id,x,y,dbh_cm\n1,0,0,-5\n", "row 1: dbh_cm = -5"),
            ("tree_id,x,y,dbh_cm\n1,0,0,abc\n", "not a number"),
        ] {
            let r = e
                .http
                .post(s.url(&format!("/v1/plots/{plot}/inventory")))
                .bearer_auth(&e.admin)
                .body(csv)
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
            let v: Value = r.json().await.unwrap();
            assert!(v["message"].as_str().unwrap().contains(says), "{v}");
        }
        let r = e
            .http
            .post(s.url(&format!("/v1/plots/{plot}/wood_density")))
            .bearer_auth(&e.admin)
            .body("family,genus,species,wd\nPinaceae,Pinus,sylvestris,1e308\n")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        let r = e
            .http
            .get(s.url("/v1/jobs?state=exploded"))
            .bearer_auth(&e.reader)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn every_status_answers_in_json_with_security_headers() {
        let e = env();
        let s = Server::start(e.dir.path(), &["--max-upload-mb", "1"]);
        let json_error = |r: &reqwest::Response| {
            r.headers()
                .get("content-type")
                .is_some_and(|v| v.to_str().unwrap().starts_with("application/json"))
        };
        for (method, path, want) in [
            (reqwest::Method::GET, "/nope", StatusCode::NOT_FOUND),
            (reqwest::Method::GET, "/v1/nope", StatusCode::NOT_FOUND),
            (
                reqwest::Method::PUT,
                "/v1/plots",
                StatusCode::METHOD_NOT_ALLOWED,
            ),
            (
                reqwest::Method::GET,
                "/v1/plots?limit=abc",
                StatusCode::BAD_REQUEST,
            ),
        ] {
            let r = e
                .http
                .request(method.clone(), s.url(path))
                .bearer_auth(&e.reader)
                .send()
                .await
                .unwrap();
            assert_eq!(r.status(), want, "{method} {path}");
            assert!(json_error(&r), "{method} {path}: not JSON");
            for h in [
                "x-content-type-options",
                "x-frame-options",
                "content-security-policy",
                "referrer-policy",
            ] {
                assert!(r.headers().contains_key(h), "{path}: no {h}");
            }
            let v: Value = r.json().await.unwrap();
            assert!(v["error"].is_string() && v["message"].is_string(), "{v}");
        }
        let r = e.http.get(s.url("/v1/plots")).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::UNAUTHORIZED);
        assert_eq!(
            r.headers()["www-authenticate"],
            "Bearer realm=\"tlscarbon\""
        );
        // The scheme is case-insensitive.
        let r = e
            .http
            .get(s.url("/v1/plots"))
            .header("Authorization", format!("bearer {}", e.reader))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK);
        let plot = create_plot(&e, &s, "big").await;
        let r = e
            .http
            .post(s.url(&format!("/v1/plots/{plot}/scans")))
            .bearer_auth(&e.admin)
            .body(vec![0u8; 2 << 20])
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::PAYLOAD_TOO_LARGE);
        assert!(json_error(&r));
        // A body announced far above the route's limit is refused at once, unread: a scan
        // above `--max-upload-mb`, a table above 64 MiB, JSON above 2 MiB (held for the whole
        // body timeout, then 400, before).
        let addr = s.base.trim_start_matches("http://").to_string();
        for path in [
            format!("/v1/plots/{plot}/scans"),
            format!("/v1/plots/{plot}/inventory"),
            "/v1/plots".to_string(),
        ] {
            let head = format!(
                "POST {path} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {}\r\nContent-Type: application/json\r\nContent-Length: 2000000000\r\n\r\n{{",
                e.admin
            );
            let t = Instant::now();
            let got = raw(&addr, head.as_bytes(), Duration::from_secs(20));
            assert!(
                got.starts_with("HTTP/1.1 413") && got.contains("\"too_large\""),
                "{path}: {got}"
            );
            assert!(t.elapsed() < Duration::from_secs(10), "{path}: held {:?}", t.elapsed());
        }
    }
}

/// Opens a connection and sends `bytes`; returns what the server answered before closing.
fn raw(addr: &str, bytes: &[u8], wait: Duration) -> String {
    let mut c = TcpStream::connect(addr).unwrap();
    c.write_all(bytes).unwrap();
    c.set_read_timeout(Some(wait)).unwrap();
    let mut out = Vec::new();
    let _ = c.read_to_end(&mut out);
    String::from_utf8_lossy(&out).into_owned()
}

on_both_backends! {
    #[tokio::test]
    async fn slow_clients_and_connection_floods_are_cut_off() {
        let e = env();
        let s = Server::start(
            e.dir.path(),
            &[
                "--header-timeout-s",
                "1",
                "--max-connections",
                "8",
                "--body-timeout-s",
                "1",
            ],
        );
        let addr = s.base.trim_start_matches("http://").to_string();
        // Half-sent headers: the connection is closed after the header timeout.
        let t = Instant::now();
        let got = raw(
            &addr,
            b"GET /healthz HTTP/1.1\r\nHost: x\r\n",
            Duration::from_secs(10),
        );
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "half-open connection held {:?}",
            t.elapsed()
        );
        assert!(!got.contains("200 OK"), "{got}");
        // A body that stalls is cut off by the body timeout.
        let plot = create_plot(&e, &s, "slow").await;
        let head = format!(
            "POST /v1/plots/{plot}/scans HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {}\r\nContent-Length: 100000\r\n\r\nLASF",
            e.admin
        );
        let t = Instant::now();
        let got = raw(&addr, head.as_bytes(), Duration::from_secs(10));
        assert!(
            t.elapsed() < Duration::from_secs(6),
            "stalled body held {:?}",
            t.elapsed()
        );
        assert!(got.starts_with("HTTP/1.1 4"), "{got}");
        // Past the connection cap a client is told to come back, at once. The idle connections
        // hold their slots only until the 1 s header timeout: an answer that came later (a loaded
        // machine) says nothing, and the round is tried again.
        let mut busy = None;
        for _ in 0..3 {
            let opened = Instant::now();
            let idle: Vec<TcpStream> = (0..8).map(|_| TcpStream::connect(&addr).unwrap()).collect();
            std::thread::sleep(Duration::from_millis(300));
            let got = raw(
                &addr,
                b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n",
                Duration::from_secs(5),
            );
            drop(idle);
            if opened.elapsed() < Duration::from_millis(900) {
                busy = Some(got);
                break;
            }
            std::thread::sleep(Duration::from_millis(1500));
        }
        let got = busy.expect("three rounds each took longer than the header timeout");
        assert!(
            got.starts_with("HTTP/1.1 503") && got.contains("\"busy\""),
            "{got}"
        );
        std::thread::sleep(Duration::from_millis(1500));
        // A fresh client: the pooled connections idled past the 1 s header timeout and were closed.
        let fresh = reqwest::Client::new();
        assert_eq!(
            fresh.get(s.url("/healthz")).send().await.unwrap().status(),
            StatusCode::OK
        );
    }
}

on_both_backends! {
    #[tokio::test]
    async fn each_token_is_rate_limited() {
        let e = env();
        let s = Server::start(e.dir.path(), &["--rate-limit", "2", "--rate-burst", "5"]);
        let mut codes = Vec::new();
        for _ in 0..12 {
            let r = e
                .http
                .get(s.url("/v1/plots"))
                .bearer_auth(&e.reader)
                .send()
                .await
                .unwrap();
            if r.status() == StatusCode::TOO_MANY_REQUESTS {
                assert!(r.headers().contains_key("retry-after"));
            }
            codes.push(r.status().as_u16());
        }
        let limited = codes.iter().filter(|c| **c == 429).count();
        assert!(
            limited >= 5 && codes[..5].iter().all(|c| *c == 200),
            "{codes:?}"
        );
        // Another token has its own bucket.
        let r = e
            .http
            .get(s.url("/v1/plots"))
            .bearer_auth(&e.admin)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::OK);
    }
}

on_both_backends! {
    #[tokio::test]
    async fn tokens_expire_are_revoked_and_every_write_is_audited() {
        let e = env();
        let out = std::process::Command::new(BIN)
            .args([
                "token",
                "create",
                "--role",
                "read",
                "--expires",
                "2020-01-01",
                "--data-dir",
            ])
            .arg(e.dir.path())
            .args(db_args(e.dir.path()))
            .output()
            .unwrap();
        let expired = String::from_utf8(out.stdout)
            .unwrap()
            .split_whitespace()
            .last()
            .unwrap()
            .to_string();
        let s = Server::start(e.dir.path(), &[]);
        let r = e
            .http
            .get(s.url("/v1/plots"))
            .bearer_auth(&expired)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNAUTHORIZED, "an expired token");
        // Admin routes need admin.
        let r = e
            .http
            .get(s.url("/v1/tokens"))
            .bearer_auth(&e.reader)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::FORBIDDEN);
        let r = e
            .http
            .post(s.url("/v1/tokens"))
            .bearer_auth(&e.admin)
            .json(&json!({"role": "submit", "label": "field laptop 3", "expires": "30d"}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
        let made: Value = r.json().await.unwrap();
        let laptop = made["token"].as_str().unwrap().to_string();
        let r = e
            .http
            .post(s.url("/v1/plots"))
            .bearer_auth(&laptop)
            .json(&json!({"name": "by laptop", "crs": "local", "sensor": "HMLS"}))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
        let plot: String = r.json::<Value>().await.unwrap()["id"]
            .as_str()
            .unwrap()
            .into();
        let list: Value = e
            .http
            .get(s.url("/v1/tokens"))
            .bearer_auth(&e.admin)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let row = list
            .as_array()
            .unwrap()
            .iter()
            .find(|t| t["id"] == made["id"])
            .unwrap()
            .clone();
        assert!(
            row["last_used_at"].is_string()
                && row["expires_at"].is_string()
                && row.get("hash").is_none(),
            "{row}"
        );
        let r = e
            .http
            .delete(s.url(&format!("/v1/tokens/{}", made["id"].as_str().unwrap())))
            .bearer_auth(&e.admin)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::NO_CONTENT);
        let r = e
            .http
            .get(s.url("/v1/plots"))
            .bearer_auth(&laptop)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNAUTHORIZED, "a revoked token");
        let audit: Value = e
            .http
            .get(s.url("/v1/audit"))
            .bearer_auth(&e.admin)
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let entries = audit.as_array().unwrap();
        let by = |action: &str| entries.iter().find(|a| a["action"] == action).cloned();
        assert_eq!(
            by("plot.create").unwrap()["token_id"],
            made["id"],
            "who created the plot"
        );
        assert_eq!(by("plot.create").unwrap()["target"], plot.as_str());
        assert!(by("token.create").is_some() && by("token.revoke").is_some());
        let listed = std::process::Command::new(BIN)
            .args(["token", "list", "--data-dir"])
            .arg(e.dir.path())
            .args(db_args(e.dir.path()))
            .output()
            .unwrap();
        let text = String::from_utf8(listed.stdout).unwrap();
        assert!(
            text.contains("field laptop 3") && text.contains(made["id"].as_str().unwrap()),
            "{text}"
        );
    }
}
