//! ASCII clouds (`x y z [...]` separated by blanks, commas or semicolons). Lines that do not
//! start with three numbers (headers, PTS point counts) are skipped.
use std::io::{BufRead, Read};
use std::path::Path;

use crate::cloud::Cloud;
use crate::error::{Error, Result};

pub fn read(path: &Path, scan: u16, max_points: u64) -> Result<Cloud> {
    let f = std::io::BufReader::with_capacity(1 << 20, std::fs::File::open(path)?);
    read_from(f, scan, max_points).map_err(|e| match e {
        Error::Format(m) => Error::Format(format!("{}: {m}", path.display())),
        other => other,
    })
}

/// [`read`] on any buffered source. Lines are read one at a time (a line without a newline
/// is cut at 1 MiB), so memory follows the points found, never a declared count.
pub fn read_from(f: impl BufRead, scan: u16, max_points: u64) -> Result<Cloud> {
    let mut pts: Vec<[f64; 3]> = Vec::new();
    each_point(f, max_points, |p| pts.push(p))?;
    Ok(Cloud::from_world(&pts, scan))
}

/// Point count and bounds of an ASCII cloud, streamed (nothing is kept): what an upload
/// records before any job reads it.
pub fn summary(path: &Path, max_points: u64) -> Result<(u64, [f64; 3], [f64; 3])> {
    let f = std::io::BufReader::with_capacity(1 << 20, std::fs::File::open(path)?);
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    let n = each_point(f, max_points, |p| {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    })?;
    Ok((n, lo, hi))
}

/// Calls `each` on every `x y z` line; more than `max_points` of them, or none, is an error.
fn each_point(mut f: impl BufRead, max_points: u64, mut each: impl FnMut([f64; 3])) -> Result<u64> {
    let mut line = Vec::new();
    let mut n = 0u64;
    loop {
        line.clear();
        let read = (&mut f).take(1 << 20).read_until(b'\n', &mut line)?;
        if read == 0 {
            break;
        }
        if let Some(p) = parse_xyz(&String::from_utf8_lossy(&line)) {
            n += 1;
            if n > max_points {
                return Err(Error::Format(format!(
                    "holds more than the {max_points} points the job's memory budget allows"
                )));
            }
            each(p);
        }
    }
    if n == 0 {
        return Err(Error::Format("no `x y z` lines".into()));
    }
    Ok(n)
}

fn parse_xyz(line: &str) -> Option<[f64; 3]> {
    let mut it = line
        .split(|c: char| c.is_whitespace() || c == ',' || c == ';')
        .filter(|s| !s.is_empty());
    let mut p = [0.0f64; 3];
    for v in &mut p {
        *v = it.next()?.parse().ok()?;
    }
    p.iter().all(|v| v.is_finite()).then_some(p)
}

#[cfg(test)]
mod tests {
    #[test]
    fn parses_separators_and_skips_headers() {
        assert_eq!(super::parse_xyz("1 2 3"), Some([1.0, 2.0, 3.0]));
        assert_eq!(super::parse_xyz("1.5,2,3,255"), Some([1.5, 2.0, 3.0]));
        assert_eq!(super::parse_xyz("x y z"), None);
        assert_eq!(super::parse_xyz("73851"), None);
    }
}
