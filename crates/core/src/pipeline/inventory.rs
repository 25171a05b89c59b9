//! Matching detected trees to a reference inventory and detection / DBH / height metrics
//! (the protocol of Liang et al. 2018 and Bruggisser et al. 2020: one-to-one, nearest first).
use serde::Serialize;

use serde::Deserialize;

use crate::params::check::Check;

/// Matching detected trees to a field inventory.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct MatchParams {
    /// Largest position distance for a match (m).
    pub max_distance_m: f64,
    /// DBH errors beyond this are counted separately as gross (cm).
    pub gross_error_cm: f64,
}

impl Default for MatchParams {
    fn default() -> Self {
        MatchParams {
            max_distance_m: 0.5,
            gross_error_cm: 8.0,
        }
    }
}

impl MatchParams {
    pub(crate) fn validate(&self, c: &mut Check) {
        c.range("matching.max_distance_m", self.max_distance_m, 0.01, 20.0);
        c.range("matching.gross_error_cm", self.gross_error_cm, 0.0, 100.0);
    }
}

#[derive(Clone, Debug)]
pub struct Obs {
    pub id: String,
    pub x: f64,
    pub y: f64,
    pub dbh_cm: Option<f64>,
    pub height_m: Option<f64>,
}

#[derive(Clone, Debug, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Pair {
    pub detected: String,
    pub reference: String,
    pub distance_m: f64,
    pub dbh_error_cm: Option<f64>,
    pub height_error_m: Option<f64>,
}

#[derive(Clone, Debug, Default, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ErrorStats {
    pub n: usize,
    pub bias: f64,
    pub mae: f64,
    pub rmse: f64,
}

impl ErrorStats {
    fn of(e: &[f64]) -> ErrorStats {
        if e.is_empty() {
            return ErrorStats::default();
        }
        let n = e.len() as f64;
        ErrorStats {
            n: e.len(),
            bias: e.iter().sum::<f64>() / n,
            mae: e.iter().map(|v| v.abs()).sum::<f64>() / n,
            rmse: (e.iter().map(|v| v * v).sum::<f64>() / n).sqrt(),
        }
    }
}

#[derive(Clone, Debug, Default, Serialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Validation {
    pub detected: usize,
    pub reference: usize,
    pub matched: usize,
    pub precision: f64,
    pub recall: f64,
    pub f1: f64,
    /// Detected minus reference DBH (cm), all matches.
    pub dbh: ErrorStats,
    /// Same, over matches with |error| below `gross_error_cm`.
    pub dbh_without_gross: ErrorStats,
    pub height: ErrorStats,
    pub pairs: Vec<Pair>,
}

pub fn compare(detected: &[Obs], reference: &[Obs], p: &MatchParams) -> Validation {
    let mut cand: Vec<(f64, usize, usize)> = Vec::new();
    for (i, d) in detected.iter().enumerate() {
        for (j, r) in reference.iter().enumerate() {
            let dist = (d.x - r.x).hypot(d.y - r.y);
            if dist <= p.max_distance_m {
                cand.push((dist, i, j));
            }
        }
    }
    cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let (mut used_d, mut used_r) = (vec![false; detected.len()], vec![false; reference.len()]);
    let mut pairs = Vec::new();
    for (dist, i, j) in cand {
        if used_d[i] || used_r[j] {
            continue;
        }
        used_d[i] = true;
        used_r[j] = true;
        let (d, r) = (&detected[i], &reference[j]);
        pairs.push(Pair {
            detected: d.id.clone(),
            reference: r.id.clone(),
            distance_m: dist,
            dbh_error_cm: d.dbh_cm.zip(r.dbh_cm).map(|(a, b)| a - b),
            height_error_m: d.height_m.zip(r.height_m).map(|(a, b)| a - b),
        });
    }
    let m = pairs.len();
    let precision = if detected.is_empty() {
        0.0
    } else {
        m as f64 / detected.len() as f64
    };
    let recall = if reference.is_empty() {
        0.0
    } else {
        m as f64 / reference.len() as f64
    };
    let f1 = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    let de: Vec<f64> = pairs.iter().filter_map(|p| p.dbh_error_cm).collect();
    let de_ok: Vec<f64> = de
        .iter()
        .copied()
        .filter(|e| e.abs() < p.gross_error_cm)
        .collect();
    let he: Vec<f64> = pairs.iter().filter_map(|p| p.height_error_m).collect();
    Validation {
        detected: detected.len(),
        reference: reference.len(),
        matched: m,
        precision,
        recall,
        f1,
        dbh: ErrorStats::of(&de),
        dbh_without_gross: ErrorStats::of(&de_ok),
        height: ErrorStats::of(&he),
        pairs,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn o(id: &str, x: f64, y: f64, d: f64) -> Obs {
        Obs {
            id: id.into(),
            x,
            y,
            dbh_cm: Some(d),
            height_m: None,
        }
    }

    #[test]
    fn one_to_one_nearest_first() {
        let refs = vec![
            o("a", 0.0, 0.0, 20.0),
            o("b", 0.6, 0.0, 30.0),
            o("c", 10.0, 0.0, 40.0),
        ];
        // d1 is 0.1 from a and 0.5 from b; d2 is 0.2 from a and 0.4 from b: d1→a first, then d2→b.
        let det = vec![
            o("1", 0.1, 0.0, 21.0),
            o("2", 0.2, 0.0, 28.0),
            o("3", 50.0, 0.0, 10.0),
        ];
        let v = compare(&det, &refs, &MatchParams::default());
        assert_eq!(v.matched, 2);
        assert_eq!(v.pairs[0].reference, "a");
        assert_eq!(v.pairs[1].reference, "b");
        assert!((v.precision - 2.0 / 3.0).abs() < 1e-12 && (v.recall - 2.0 / 3.0).abs() < 1e-12);
        assert!((v.dbh.bias - (-0.5)).abs() < 1e-12);
        assert!((v.dbh.rmse - (2.5f64).sqrt()).abs() < 1e-12);
        assert!((v.dbh.mae - 1.5).abs() < 1e-12);
    }
}
