//! Resumable uploads (tus 1.0.0) over a connection that keeps breaking, and `tlscarbon push`
//! killed mid-run: the scan that lands is the scan that was sent, once.
#[macro_use]
mod common;

use std::io::Write;
use std::net::TcpStream;
use std::path::Path;
use std::time::Duration;

use common::server::*;
use rand::{RngExt, SeedableRng};
use reqwest::StatusCode;
use serde_json::Value;
use sha2::{Digest, Sha256};

/// A valid LAS 1.2 (format 0) of `n` pseudo-random points in a 100 × 100 × 30 m box.
fn big_las(path: &Path, n: u64, seed: u64) -> String {
    let mut h = vec![0u8; 227];
    h[0..4].copy_from_slice(b"LASF");
    h[24] = 1;
    h[25] = 2;
    h[94..96].copy_from_slice(&227u16.to_le_bytes());
    h[96..100].copy_from_slice(&227u32.to_le_bytes());
    h[105..107].copy_from_slice(&20u16.to_le_bytes());
    h[107..111].copy_from_slice(&(n as u32).to_le_bytes());
    for (k, v) in [
        0.001f64, 0.001, 0.001, 0.0, 0.0, 0.0, 100.0, 0.0, 100.0, 0.0, 30.0, 0.0,
    ]
    .iter()
    .enumerate()
    {
        h[131 + 8 * k..139 + 8 * k].copy_from_slice(&v.to_le_bytes());
    }
    let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    f.write_all(&h).unwrap();
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    let mut rec = [0u8; 20];
    for _ in 0..n {
        rec[0..4].copy_from_slice(&rng.random_range(0..100_000i32).to_le_bytes());
        rec[4..8].copy_from_slice(&rng.random_range(0..100_000i32).to_le_bytes());
        rec[8..12].copy_from_slice(&rng.random_range(0..30_000i32).to_le_bytes());
        rec[14] = 0b0000_1001;
        f.write_all(&rec).unwrap();
    }
    f.flush().unwrap();
    drop(f);
    hex::encode(Sha256::digest(std::fs::read(path).unwrap()))
}

/// A PATCH that declares the whole rest of the file but sends only `cut - offset` bytes and
/// then drops the connection, as a failing field link does.
fn cut_patch(addr: &str, loc: &str, token: &str, data: &[u8], offset: usize, cut: usize) {
    let mut c = TcpStream::connect(addr).unwrap();
    let head = format!(
        "PATCH {loc} HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {token}\r\nTus-Resumable: 1.0.0\r\nUpload-Offset: {offset}\r\nContent-Type: application/offset+octet-stream\r\nContent-Length: {}\r\n\r\n",
        data.len() - offset
    );
    c.write_all(head.as_bytes()).unwrap();
    c.write_all(&data[offset..cut]).unwrap();
    c.flush().unwrap();
    let _ = c.shutdown(std::net::Shutdown::Both);
}

async fn head_offset(e: &Env, s: &Server, loc: &str) -> usize {
    let r = e
        .http
        .head(s.url(loc))
        .bearer_auth(&e.admin)
        .header("Tus-Resumable", "1.0.0")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::OK);
    r.headers()["upload-offset"]
        .to_str()
        .unwrap()
        .parse()
        .unwrap()
}

on_both_backends! {
    #[tokio::test]
    async fn a_200_mb_scan_survives_twenty_cuts_and_lands_once() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let plot = create_plot(&e, &s, "tus").await;
        let path = e.dir.path().join("big.las");
        let sha = big_las(&path, 10_000_000, 1);
        let data = std::fs::read(&path).unwrap();
        assert!(data.len() >= 200_000_000);
        let r = e
            .http
            .request(
                reqwest::Method::OPTIONS,
                s.url(&format!("/v1/plots/{plot}/uploads")),
            )
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::NO_CONTENT);
        assert!(
            r.headers()["tus-extension"]
                .to_str()
                .unwrap()
                .contains("checksum")
        );
        let r = e
            .http
            .post(s.url(&format!("/v1/plots/{plot}/uploads")))
            .bearer_auth(&e.admin)
            .header("Tus-Resumable", "1.0.0")
            .header("Upload-Length", data.len())
            .header("Upload-Metadata", "filename YmlnLmxhcw==")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
        assert!(r.headers().contains_key("upload-expires"));
        let loc = r.headers()["location"].to_str().unwrap().to_string();
        let addr = s.base.trim_start_matches("http://").to_string();
        let mut rng = rand::rngs::SmallRng::seed_from_u64(7);
        let mut cuts: Vec<usize> = (0..20)
            .map(|_| rng.random_range(1..data.len() - 1))
            .collect();
        cuts.sort_unstable();
        let mut offset = 0;
        for cut in cuts {
            if cut <= offset {
                continue;
            }
            // The server may still be writing what arrived (or still finishing the previous cut, in
            // which case this PATCH was refused as busy and is sent again).
            let now = loop {
                cut_patch(&addr, &loc, &e.admin, &data, offset, cut);
                let mut seen = offset;
                for _ in 0..100 {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    seen = head_offset(&e, &s, &loc).await;
                    if seen != offset {
                        break;
                    }
                }
                if seen != offset {
                    break seen;
                }
            };
            assert!(
                now > offset && now <= cut,
                "offset {offset} → {now} after a cut at {cut}"
            );
            offset = now;
        }
        // A wrong offset and a wrong checksum are refused and change nothing.
        let patch_at = |loc: &str, at: usize, body: Vec<u8>| {
            e.http
                .patch(s.url(loc))
                .bearer_auth(&e.admin)
                .header("Tus-Resumable", "1.0.0")
                .header("Content-Type", "application/offset+octet-stream")
                .header("Upload-Offset", at)
                .body(body)
        };
        let patch = |at: usize, body: Vec<u8>| patch_at(&loc, at, body);
        assert_eq!(
            patch(offset + 1, vec![0; 10])
                .send()
                .await
                .unwrap()
                .status(),
            StatusCode::CONFLICT
        );
        let r = patch(offset, data[offset..offset + 10].to_vec())
            .header(
                "Upload-Checksum",
                "sha256 AAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAA=",
            )
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 460);
        assert_eq!(head_offset(&e, &s, &loc).await, offset);
        // Stock tus clients checksum with SHA-1: ten bytes so (a wrong one refused too).
        let ten = data[offset..offset + 10].to_vec();
        let sha1 = |b: &[u8]| {
            base64::Engine::encode(
                &base64::engine::general_purpose::STANDARD,
                <sha1::Sha1 as sha2::Digest>::digest(b),
            )
        };
        let r = patch(offset, ten.clone())
            .header("Upload-Checksum", format!("sha1 {}", sha1(b"other")))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status().as_u16(), 460);
        let r = patch(offset, ten.clone())
            .header("Upload-Checksum", format!("sha1 {}", sha1(&ten)))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::NO_CONTENT);
        offset += 10;
        assert_eq!(head_offset(&e, &s, &loc).await, offset);
        // The rest, checksummed.
        let rest = data[offset..].to_vec();
        let sum = base64::Engine::encode(
            &base64::engine::general_purpose::STANDARD,
            Sha256::digest(&rest),
        );
        let r = patch(offset, rest)
            .header("Upload-Checksum", format!("sha256 {sum}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::NO_CONTENT);
        let scan_id = r.headers()["upload-scan-id"].to_str().unwrap().to_string();
        // The final response lost: a client that asks again learns it is done, and a repeated
        // last PATCH creates nothing new.
        let r = e
            .http
            .head(s.url(&loc))
            .bearer_auth(&e.admin)
            .header("Tus-Resumable", "1.0.0")
            .send()
            .await
            .unwrap();
        assert_eq!(r.headers()["upload-scan-id"].to_str().unwrap(), scan_id);
        let scans: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/scans")).await;
        let list = scans.as_array().unwrap();
        assert_eq!(list.len(), 1, "created exactly once");
        assert_eq!(list[0]["sha256"], sha.as_str(), "identical bytes");
        assert_eq!(list[0]["point_count"], 10_000_000);
        // Termination removes the record; the scan stays.
        let r = e
            .http
            .delete(s.url(&loc))
            .bearer_auth(&e.admin)
            .header("Tus-Resumable", "1.0.0")
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::NO_CONTENT);
        let left = || {
            std::fs::read_dir(e.dir.path().join("uploads"))
                .unwrap()
                .count()
        };
        assert_eq!(left(), 0);
        // The same bytes again, whole: the plot's scan is the answer, and nothing of the
        // second upload stays on disk (its part file stayed until a restart).
        let r = e
            .http
            .post(s.url(&format!("/v1/plots/{plot}/uploads")))
            .bearer_auth(&e.admin)
            .header("Tus-Resumable", "1.0.0")
            .header("Upload-Length", data.len())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::CREATED);
        let again = r.headers()["location"].to_str().unwrap().to_string();
        let r = patch_at(&again, 0, data.clone()).send().await.unwrap();
        assert_eq!(r.status(), StatusCode::NO_CONTENT);
        assert_eq!(r.headers()["upload-scan-id"].to_str().unwrap(), scan_id);
        assert_eq!(left(), 0, "the duplicate's part file is gone");
    }
}

fn push(
    dir: &Path,
    server: &Server,
    plot: &str,
    token: &str,
    extra: &[&str],
) -> std::process::Child {
    std::process::Command::new(BIN)
        .args(["push"])
        .arg(dir)
        .args([
            "--plot",
            plot,
            "--server",
            &server.base,
            "--token",
            token,
            "--chunk-mb",
            "1",
        ])
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap()
}

fn finish(c: std::process::Child) -> (bool, String) {
    let out = c.wait_with_output().unwrap();
    (
        out.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

on_both_backends! {
    #[tokio::test]
    async fn push_resumes_after_a_kill_and_never_sends_a_file_twice() {
        let e = env();
        let s = Server::start(e.dir.path(), &[]);
        let plot = create_plot(&e, &s, "push").await;
        let field = tempfile::tempdir().unwrap();
        let big = big_las(&field.path().join("station1.las"), 3_000_000, 2);
        let small = big_las(&field.path().join("station2.las"), 50_000, 3);
        // 60 MB at 20 MiB/s: killed after a second, a third of the way in.
        let mut run = push(
            field.path(),
            &s,
            &plot,
            &e.admin,
            &["--max-rate-kib", "20480"],
        );
        std::thread::sleep(Duration::from_millis(1200));
        run.kill().unwrap();
        let _ = run.wait();
        let state = std::fs::read_to_string(field.path().join(".tlscarbon-push.json")).unwrap();
        assert!(state.contains("/v1/uploads/"), "{state}");
        let (ok, text) = finish(push(field.path(), &s, &plot, &e.admin, &[]));
        assert!(ok, "{text}");
        let resumed: u64 = text
            .split("resumed at byte ")
            .nth(1)
            .and_then(|t| t.split(')').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or(0);
        assert!(resumed > 0, "the second run resumed: {text}");
        let scans: Value = get_json(&e, &s, &format!("/v1/plots/{plot}/scans")).await;
        let mut shas: Vec<String> = scans
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["sha256"].as_str().unwrap().to_string())
            .collect();
        shas.sort();
        let mut want = vec![big, small];
        want.sort();
        assert_eq!(shas, want, "both scans, byte for byte");
        // A third run sends nothing and reports the same scans.
        let (ok, again) = finish(push(field.path(), &s, &plot, &e.admin, &[]));
        assert!(ok && !again.contains("resumed"), "{again}");
        // A file the server refuses fails the run with a non-zero exit and the reason.
        std::fs::write(field.path().join("broken.las"), b"LASF but nothing else").unwrap();
        let (ok, text) = finish(push(field.path(), &s, &plot, &e.admin, &[]));
        assert!(!ok && text.contains("broken.las: FAILED"), "{text}");
    }
}
