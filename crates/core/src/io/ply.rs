//! PLY clouds (ASCII or binary little/big endian): the `x`, `y`, `z` properties of the
//! `vertex` element, whatever their numeric type; other elements and properties are skipped.
use std::io::{BufRead, BufReader};
use std::path::Path;

use crate::cloud::Cloud;
use crate::error::{Error, Result};

#[derive(Clone, Copy, PartialEq)]
enum Enc {
    Ascii,
    Le,
    Be,
}

fn size_of(t: &str) -> Option<usize> {
    Some(match t {
        "char" | "uchar" | "int8" | "uint8" => 1,
        "short" | "ushort" | "int16" | "uint16" => 2,
        "int" | "uint" | "float" | "int32" | "uint32" | "float32" => 4,
        "double" | "float64" => 8,
        _ => return None,
    })
}

fn decode(t: &str, b: &[u8], enc: Enc) -> f64 {
    macro_rules! get {
        ($ty:ty, $n:expr) => {{
            let a: [u8; $n] = b[..$n].try_into().unwrap_or([0; $n]);
            (if enc == Enc::Le {
                <$ty>::from_le_bytes(a)
            } else {
                <$ty>::from_be_bytes(a)
            }) as f64
        }};
    }
    match t {
        "char" | "int8" => b[0] as i8 as f64,
        "uchar" | "uint8" => b[0] as f64,
        "short" | "int16" => get!(i16, 2),
        "ushort" | "uint16" => get!(u16, 2),
        "int" | "int32" => get!(i32, 4),
        "uint" | "uint32" => get!(u32, 4),
        "float" | "float32" => get!(f32, 4),
        _ => get!(f64, 8),
    }
}

pub fn read(path: &Path, scan: u16, max_points: u64) -> Result<Cloud> {
    let file = std::fs::File::open(path)?;
    let size = file.metadata()?.len();
    read_from(
        BufReader::with_capacity(1 << 20, file),
        size,
        scan,
        max_points,
    )
    .map_err(|e| match e {
        Error::Format(m) => Error::Format(format!("{}: {m}", path.display())),
        other => other,
    })
}

/// [`read`] on any buffered source of `size` bytes (the declared vertex count is checked
/// against it before anything is reserved).
pub fn read_from(mut r: impl BufRead, size: u64, scan: u16, max_points: u64) -> Result<Cloud> {
    let h = header(&mut r)?;
    let col = |n: &str| {
        h.props
            .iter()
            .position(|p| p.1 == n)
            .ok_or_else(|| bad(&format!("no {n} property")))
    };
    let xyz = (col("x")?, col("y")?, col("z")?);
    let sizes: Vec<usize> = h
        .props
        .iter()
        .map(|p| size_of(&p.0).ok_or_else(|| bad(&format!("unknown type {}", p.0))))
        .collect::<Result<_>>()?;
    check_count(&h, &sizes, size, max_points)?;
    let mut pts = if h.enc == Enc::Ascii {
        ascii_vertices(&mut r, &h, xyz)?
    } else {
        binary_vertices(&mut r, &h, &sizes, xyz)?
    };
    pts.retain(|p| p.iter().all(|v| v.is_finite()));
    if pts.is_empty() {
        return Err(bad("no vertices"));
    }
    Ok(Cloud::from_world(&pts, scan))
}

/// A format error with message `m`.
fn bad(m: &str) -> Error {
    Error::Format(m.to_string())
}

/// What the header declares of the vertices.
struct Header {
    enc: Enc,
    /// Vertices declared.
    count: usize,
    /// The vertex properties in order, as (type, name).
    props: Vec<(String, String)>,
}

/// Reads the header through `end_header`: the vertex element must come first, without list
/// properties.
fn header(r: &mut impl BufRead) -> Result<Header> {
    let mut line = String::new();
    r.read_line(&mut line)?;
    if line.trim() != "ply" {
        return Err(bad("not a PLY file"));
    }
    let (mut enc, mut count, mut in_vertex, mut before_vertex) = (None, 0usize, false, 0usize);
    let mut props: Vec<(String, String)> = Vec::new();
    loop {
        line.clear();
        if r.read_line(&mut line)? == 0 {
            return Err(bad("header without end_header"));
        }
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.as_slice() {
            ["format", f, ..] => {
                enc = Some(match *f {
                    "ascii" => Enc::Ascii,
                    "binary_little_endian" => Enc::Le,
                    "binary_big_endian" => Enc::Be,
                    _ => return Err(bad("unknown format")),
                })
            }
            ["element", name, n] => {
                in_vertex = *name == "vertex";
                if in_vertex {
                    count = n.parse().map_err(|_| bad("bad vertex count"))?;
                } else if props.is_empty() && count == 0 {
                    before_vertex += 1;
                }
            }
            ["property", "list", ..] if in_vertex => {
                return Err(bad("list properties on vertices are not supported"));
            }
            ["property", t, name] if in_vertex => props.push((t.to_string(), name.to_string())),
            ["end_header"] => break,
            _ => {}
        }
    }
    if before_vertex > 0 {
        return Err(bad("the vertex element must come first"));
    }
    let enc = enc.ok_or_else(|| bad("no format line"))?;
    Ok(Header { enc, count, props })
}

/// Refuses a vertex count the file's `size` bytes cannot hold, or more than `max_points`.
fn check_count(h: &Header, sizes: &[usize], size: u64, max_points: u64) -> Result<()> {
    let count = h.count;
    // The smallest a vertex can take: its binary record, or one digit and a separator per
    // property in ASCII. A count the file cannot hold is refused before anything is reserved.
    let least = if h.enc == Enc::Ascii {
        2 * h.props.len()
    } else {
        sizes.iter().sum()
    } as u64;
    if (count as u64).saturating_mul(least) > size {
        return Err(bad(&format!(
            "declares {count} vertices; the file's {size} bytes hold at most {}",
            size / least.max(1)
        )));
    }
    if count as u64 > max_points {
        return Err(bad(&format!(
            "holds {count} points, more than the {max_points} the job's memory budget allows"
        )));
    }
    Ok(())
}

/// The ASCII vertices' (x, y, z), the properties at `(ix, iy, iz)` of each line.
fn ascii_vertices(
    r: &mut impl BufRead,
    h: &Header,
    (ix, iy, iz): (usize, usize, usize),
) -> Result<Vec<[f64; 3]>> {
    let mut pts = Vec::with_capacity(h.count);
    let mut line = String::new();
    for _ in 0..h.count {
        line.clear();
        r.read_line(&mut line)?;
        let v: Vec<f64> = line
            .split_whitespace()
            .map_while(|t| t.parse().ok())
            .collect();
        if v.len() < h.props.len() {
            return Err(bad("truncated vertex data"));
        }
        pts.push([v[ix], v[iy], v[iz]]);
    }
    Ok(pts)
}

/// The binary vertices' (x, y, z), decoding the properties at `(ix, iy, iz)` of each record.
fn binary_vertices(
    r: &mut impl BufRead,
    h: &Header,
    sizes: &[usize],
    (ix, iy, iz): (usize, usize, usize),
) -> Result<Vec<[f64; 3]>> {
    let mut pts = Vec::with_capacity(h.count);
    let offs: Vec<usize> = sizes
        .iter()
        .scan(0, |o, s| {
            let v = *o;
            *o += s;
            Some(v)
        })
        .collect();
    let mut rec = vec![0u8; sizes.iter().sum()];
    for _ in 0..h.count {
        r.read_exact(&mut rec)
            .map_err(|_| bad("truncated vertex data"))?;
        let g = |k: usize| decode(&h.props[k].0, &rec[offs[k]..], h.enc);
        pts.push([g(ix), g(iy), g(iz)]);
    }
    Ok(pts)
}

/// Cylinder models as an ASCII PLY mesh for viewers: each cylinder an open 8-sided prism
/// (double-precision vertices, so map coordinates keep their millimetres).
pub(crate) fn write_cylinders(path: &Path, trees: &[crate::pipeline::TreeQsm]) -> Result<()> {
    use nalgebra::Vector3;
    const SIDES: usize = 8;
    let n: usize = trees.iter().map(|t| t.cylinders.len()).sum();
    let mut out = String::with_capacity(n * SIDES * 80);
    out.push_str(&format!(
        "ply\nformat ascii 1.0\ncomment tlscarbon QSM cylinders\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nproperty int tree\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        n * 2 * SIDES,
        n * SIDES
    ));
    let mut faces = String::with_capacity(n * SIDES * 24);
    let mut base = 0usize;
    for t in trees {
        for c in &t.cylinders {
            let a = Vector3::from(c.axis);
            let (u, v) = crate::geometry::basis(&a);
            let s = Vector3::from(c.start);
            for end in [0.0, c.length_m] {
                for k in 0..SIDES {
                    let t_ = k as f64 * std::f64::consts::TAU / SIDES as f64;
                    let p = s + a * end + c.radius_m * (u * t_.cos() + v * t_.sin());
                    out.push_str(&format!("{:.4} {:.4} {:.4} {}\n", p.x, p.y, p.z, t.tree_id));
                }
            }
            for k in 0..SIDES {
                let (i, j) = (base + k, base + (k + 1) % SIDES);
                faces.push_str(&format!("4 {} {} {} {}\n", i, j, j + SIDES, i + SIDES));
            }
            base += 2 * SIDES;
        }
    }
    out.push_str(&faces);
    std::fs::write(path, out)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ascii_and_binary_ply_read_the_same_points() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.ply");
        std::fs::write(&a, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n1.5 2 3 255\n4 5 6.25 0\n").unwrap();
        let b = dir.path().join("b.ply");
        let mut bytes = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty float z\nend_header\n".to_vec();
        for (x, y, z) in [(1.5f64, 2.0f64, 3.0f32), (4.0, 5.0, 6.25)] {
            bytes.extend(x.to_le_bytes());
            bytes.extend(y.to_le_bytes());
            bytes.extend(z.to_le_bytes());
        }
        std::fs::write(&b, &bytes).unwrap();
        let (ca, cb) = (
            read(&a, 0, u64::MAX).unwrap(),
            read(&b, 0, u64::MAX).unwrap(),
        );
        assert_eq!(ca.len(), 2);
        assert_eq!(ca.world(1), [4.0, 5.0, 6.25]);
        assert_eq!(
            (0..2).map(|i| ca.world(i)).collect::<Vec<_>>(),
            (0..2).map(|i| cb.world(i)).collect::<Vec<_>>()
        );
        std::fs::write(&b, &bytes[..bytes.len() - 3]).unwrap();
        assert!(
            read(&b, 0, u64::MAX)
                .unwrap_err()
                .to_string()
                .contains("truncated")
        );
        let huge = b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
        std::fs::write(&b, &huge).unwrap();
        assert!(
            read(&b, 0, u64::MAX)
                .unwrap_err()
                .to_string()
                .contains("hold at most")
        );
    }
}
