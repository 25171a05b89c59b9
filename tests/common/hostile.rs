//! The hostile corpus of `tests/hostile/`: each file is a small valid scan with one header
//! field broken the way an attacker or a broken writer breaks it. The files are committed (the
//! fuzzers start from them); `build()` regenerates them and a test checks the two agree.
use std::path::Path;

use tlscarbon::cloud::Cloud;

/// (file name, what the refusal must say, bytes).
pub type Case = (&'static str, &'static str, Vec<u8>);

fn points(n: usize) -> Cloud {
    let pts: Vec<[f64; 3]> = (0..n)
        .map(|i| {
            let t = i as f64 * 0.37;
            [
                10.0 + t.sin() * 5.0,
                20.0 + t.cos() * 5.0,
                (i % 97) as f64 * 0.05,
            ]
        })
        .collect();
    Cloud::from_world(&pts, 0)
}

/// A valid file written by the project's own writer (LAS 1.2, format 0).
fn written(ext: &str, n: usize) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(format!("base.{ext}"));
    tlscarbon::io::lasio::write(&p, &points(n)).unwrap();
    std::fs::read(p).unwrap()
}

/// A valid LAS 1.4 file, point format 6 (375-byte header with the 64-bit count).
fn las14(n: usize) -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("base14.las");
    let mut b = las::Builder::from((1, 4));
    b.point_format = las::point::Format::new(6).unwrap();
    b.transforms = las::Vector {
        x: las::Transform {
            scale: 0.001,
            offset: 0.0,
        },
        y: las::Transform {
            scale: 0.001,
            offset: 0.0,
        },
        z: las::Transform {
            scale: 0.001,
            offset: 0.0,
        },
    };
    let mut w = las::Writer::from_path(&p, b.into_header().unwrap()).unwrap();
    let c = points(n);
    for i in 0..c.len() {
        let q = c.world(i);
        w.write_point(las::Point {
            x: q[0],
            y: q[1],
            z: q[2],
            gps_time: Some(0.0),
            ..Default::default()
        })
        .unwrap();
    }
    w.close().unwrap();
    std::fs::read(p).unwrap()
}

fn put(b: &mut [u8], at: usize, v: &[u8]) {
    b[at..at + v.len()].copy_from_slice(v);
}

fn patched(mut base: Vec<u8>, edits: &[(usize, Vec<u8>)]) -> Vec<u8> {
    for (at, v) in edits {
        put(&mut base, *at, v);
    }
    base
}

/// Byte offset of the LAZ chunk table's chunk count.
fn chunk_count_at(laz: &[u8]) -> usize {
    let data = u32::from_le_bytes(laz[96..100].try_into().unwrap()) as usize;
    let table = i64::from_le_bytes(laz[data..data + 8].try_into().unwrap()) as usize;
    table + 4
}

/// Byte offset of the laszip VLR's chunk size.
fn chunk_size_at(laz: &[u8]) -> usize {
    let user = laz
        .windows(14)
        .position(|w| w == b"laszip encoded")
        .unwrap();
    user - 2 + 54 + 12
}

/// Every hostile case.
pub fn build() -> Vec<Case> {
    let las = written("las", 100);
    let laz = written("laz", 20_000);
    let l14 = las14(100);
    let u32le = |v: u32| v.to_le_bytes().to_vec();
    let u64le = |v: u64| v.to_le_bytes().to_vec();
    let f64le = |v: f64| v.to_le_bytes().to_vec();
    let mut evlr = l14.clone();
    // One EVLR right after the points, claiming 2^60 bytes.
    let at = evlr.len() as u64;
    evlr.extend_from_slice(&[0u8; 60]);
    put(&mut evlr, at as usize + 20, &u64le(1 << 60));
    let evlr = patched(evlr, &[(235, u64le(at)), (243, u32le(1))]);
    let chunks = chunk_count_at(&laz);
    vec![
        (
            "las14_count_overflow.las",
            "overflow",
            patched(l14.clone(), &[(107, u32le(0)), (247, u64le(1 << 62))]),
        ),
        (
            "las14_count_2pow63.las",
            "beyond any file",
            patched(l14.clone(), &[(107, u32le(0)), (247, u64le(1 << 63))]),
        ),
        (
            "las14_legacy_1000_extended_5000.las",
            "disagrees",
            patched(l14.clone(), &[(107, u32le(1000)), (247, u64le(5000))]),
        ),
        (
            "laz_declares_4e9_points.laz",
            "no real scan compresses",
            patched(laz.clone(), &[(107, u32le(4_000_000_000))]),
        ),
        (
            "laz_count_u32_max.laz",
            "no real scan compresses",
            patched(laz.clone(), &[(107, u32le(u32::MAX))]),
        ),
        (
            "laz_chunk_table_4e9_chunks.laz",
            "chunk table lists",
            patched(laz.clone(), &[(chunks, u32le(4_000_000_000))]),
        ),
        (
            "laz_count_beyond_chunks.laz",
            "LAZ chunk",
            patched(laz.clone(), &[(107, u32le(60_000))]),
        ),
        // Found by fuzzing (las_header): the decoder reserved the chunk size in bytes up front.
        (
            "laz_chunk_size_4e9.laz",
            "chunk size",
            patched(laz.clone(), &[(chunk_size_at(&laz), u32le(4_278_240_080))]),
        ),
        (
            "nan_offset.las",
            "offsets",
            patched(las.clone(), &[(155, f64le(f64::NAN))]),
        ),
        (
            "inf_offset.las",
            "offsets",
            patched(las.clone(), &[(163, f64le(f64::INFINITY))]),
        ),
        (
            "scale_1e300.las",
            "scale factors",
            patched(las.clone(), &[(131, f64le(1e300))]),
        ),
        (
            "header_size_50.las",
            "header size",
            patched(las.clone(), &[(94, 50u16.to_le_bytes().to_vec())]),
        ),
        (
            "vlr_count_4e9.las",
            "VLR",
            patched(las.clone(), &[(100, u32le(4_000_000_000))]),
        ),
        ("evlr_2pow60_bytes.las", "EVLR", evlr),
        (
            "record_length_short.las",
            "record length",
            patched(las.clone(), &[(105, 10u16.to_le_bytes().to_vec())]),
        ),
        (
            "point_format_99.las",
            "point format",
            patched(las.clone(), &[(104, vec![99])]),
        ),
        (
            "truncated.las",
            "truncated",
            las[..las.len() - 500].to_vec(),
        ),
        (
            "bounds_min_above_max.las",
            "bounds",
            patched(las.clone(), &[(187, f64le(1e6))]),
        ),
        (
            "zero_points.las",
            "zero points",
            patched(las, &[(107, u32le(0))]),
        ),
    ]
}

/// The committed copy of the corpus.
pub fn dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/hostile")
}
