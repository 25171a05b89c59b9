//! Timestamps in the store's text format (UTC, ISO 8601 with milliseconds, as SQLite's
//! `strftime('%Y-%m-%dT%H:%M:%fZ')` writes them), computed in Rust.
use crate::error::{Error, Result};

/// An expiry timestamp from a lifetime (`30d`, `12h`, `90m`) or a date (`2027-01-31`,
/// `2027-01-31T12:00:00Z`).
pub fn expiry_from(spec: &str) -> Result<String> {
    let s = spec.trim();
    let unit = |c: char| match c {
        'd' => Some(86_400),
        'h' => Some(3_600),
        'm' => Some(60),
        _ => None,
    };
    if let Some(secs) = s.chars().last().and_then(unit) {
        let n: u64 = s[..s.len() - 1].parse().map_err(|_| {
            Error::invalid(format!("expiry {s:?}: use e.g. 30d, 12h, 90m or a date"))
        })?;
        if n == 0 || n > 3650 * 86_400 / secs {
            return Err(Error::invalid(format!(
                "expiry {s:?} must lie between now and ten years ahead"
            )));
        }
        return Ok(timestamp(
            std::time::SystemTime::now() + std::time::Duration::from_secs(n * secs),
        ));
    }
    let date = s.get(..10).filter(|d| {
        d.len() == 10
            && d.as_bytes()[4] == b'-'
            && d.as_bytes()[7] == b'-'
            && d.chars().filter(|c| c.is_ascii_digit()).count() == 8
    });
    match date {
        Some(d) if s.len() == 10 => Ok(format!("{d}T00:00:00.000Z")),
        Some(_) if s.ends_with('Z') && s.len() >= 20 => Ok(s.to_string()),
        _ => Err(Error::invalid(format!(
            "expiry {s:?}: use e.g. 30d, 12h, 90m, 2027-01-31 or 2027-01-31T12:00:00Z"
        ))),
    }
}

/// SQLite's clock format, for timestamps computed in Rust.
pub(crate) fn timestamp(t: std::time::SystemTime) -> String {
    let secs = t
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.000Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::{Duration, UNIX_EPOCH};

    #[test]
    fn timestamps_are_sqlite_clock_text() {
        assert_eq!(timestamp(UNIX_EPOCH), "1970-01-01T00:00:00.000Z");
        let t = UNIX_EPOCH + Duration::from_secs(951_782_400 + 3_723); // 2000-02-29 01:02:03
        assert_eq!(timestamp(t), "2000-02-29T01:02:03.000Z");
    }

    #[test]
    fn expiries_take_lifetimes_and_dates() {
        assert_eq!(
            expiry_from("2027-01-31").unwrap(),
            "2027-01-31T00:00:00.000Z"
        );
        assert_eq!(
            expiry_from(" 2027-01-31T12:00:00Z ").unwrap(),
            "2027-01-31T12:00:00Z"
        );
        let now = timestamp(std::time::SystemTime::now());
        for spec in ["30d", "12h", "90m"] {
            assert!(expiry_from(spec).unwrap() > now, "{spec}");
        }
        for bad in ["0d", "3651d", "soon", "12x", "2027/01/31", "d"] {
            assert!(expiry_from(bad).is_err(), "{bad}");
        }
    }
}
