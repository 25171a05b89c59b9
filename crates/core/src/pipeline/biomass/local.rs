//! A local allometry: above-ground biomass regressed on DBH (and height, and wood density) over
//! the project's own TLS trees whose tree models passed their QC — the first scaling step of
//! the carbon guide's Protocol 1. Ordinary least squares in log space, ln AGB = a + b·x with x
//! = ln D, ln D²H or ln ρD²H; the residual SD s carried to the Monte Carlo as a user equation's
//! `rse` (whose lognormal draws give the mean its e^(s²/2), Baskerville's correction, as they
//! do for Chave et al. 2014); leave-one-out errors from the hat matrix; 95 % prediction
//! intervals from Student's t.
use serde::{Deserialize, Serialize};

use super::params::{EquationForm, UserEquation};
use crate::error::{Error, Result};

/// One TLS tree the fit learns from.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    /// DBH (cm).
    pub dbh_cm: f64,
    /// Height (m).
    pub height_m: f64,
    /// Wood density (g cm⁻³).
    pub wood_density: f64,
    /// Its above-ground biomass from its tree model (kg).
    pub agb_kg: f64,
}

impl Sample {
    /// The regressor of `form`: ln D, ln D²H or ln ρD²H.
    fn x(&self, form: EquationForm) -> f64 {
        let (d, h, r) = (self.dbh_cm, self.height_m, self.wood_density);
        match form {
            EquationForm::Power | EquationForm::Log => d.ln(),
            EquationForm::LogD2h => (d * d * h).ln(),
            EquationForm::LogRhoD2h => (r * d * d * h).ln(),
        }
    }

    /// Whether every figure the fit reads is a positive number.
    fn usable(&self) -> bool {
        [self.dbh_cm, self.height_m, self.wood_density, self.agb_kg]
            .iter()
            .all(|v| v.is_finite() && *v > 0.0)
    }
}

/// A fitted local allometry and how well it predicts.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct LocalFit {
    /// The equation, ready for `params.biomass.equations` (taxon `*`, the fitted DBH range).
    pub equation: UserEquation,
    /// Trees fitted.
    pub n: usize,
    /// Standard error of `a`.
    pub se_a: f64,
    /// Standard error of `b`.
    pub se_b: f64,
    /// Coefficient of determination in log space.
    pub r2: f64,
    /// Residual SD in log space (the equation's `rse`).
    pub rse: f64,
    /// Baskerville's (1972) correction e^(rse²/2): mean over median of a prediction.
    pub correction: f64,
    /// Leave-one-out RMSE of the mean prediction (kg).
    pub loo_rmse_kg: f64,
    /// The leave-one-out RMSE over the mean AGB (%).
    pub loo_rmse_pct: f64,
    /// Leave-one-out mean error (predicted − observed, kg).
    pub loo_bias_kg: f64,
    /// Share of the trees inside their own leave-one-out 95 % prediction interval.
    pub loo_coverage: f64,
    /// Student's t at 97.5 % for n − 2 degrees of freedom.
    pub t975: f64,
    /// Mean of the regressor over the fitted trees (prediction intervals at a new tree).
    pub x_mean: f64,
    /// Σ (x − x̄)² of the fitted trees.
    pub x_sxx: f64,
}

impl LocalFit {
    /// The 95 % prediction interval (kg) of a new tree's AGB whose regressor is `x`.
    pub fn interval(&self, x: f64) -> (f64, f64) {
        let e = &self.equation;
        let fit = e.a + e.b * x;
        let half = self.t975
            * self.rse
            * (1.0 + 1.0 / self.n as f64 + (x - self.x_mean).powi(2) / self.x_sxx).sqrt();
        ((fit - half).exp(), (fit + half).exp())
    }
}

/// Student's t quantile at 97.5 % for `dof` degrees of freedom: the root of its CDF by
/// bisection.
fn t975(dof: f64) -> f64 {
    let (mut lo, mut hi) = (0.0f64, 100.0f64);
    for _ in 0..100 {
        let mid = (lo + hi) / 2.0;
        if t_cdf(mid, dof) < 0.975 {
            lo = mid
        } else {
            hi = mid
        }
    }
    (lo + hi) / 2.0
}

/// Student's t CDF at `t` > 0: 1 − I_x(ν/2, 1/2) / 2 with x = ν / (ν + t²).
fn t_cdf(t: f64, dof: f64) -> f64 {
    1.0 - 0.5 * beta_inc(dof / 2.0, 0.5, dof / (dof + t * t))
}

/// The regularised incomplete beta function I_x(a, b) (continued fraction, Lentz's method).
fn beta_inc(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front =
        (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    if x > (a + 1.0) / (a + b + 2.0) {
        return 1.0 - beta_inc(b, a, 1.0 - x);
    }
    let tiny = 1e-300;
    let (mut c, mut d) = (1.0, 1.0 - (a + b) * x / (a + 1.0));
    d = if d.abs() < tiny { 1.0 / tiny } else { 1.0 / d };
    let mut f = d;
    for m in 1..300 {
        let m = m as f64;
        for num in [
            m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m)),
            -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0)),
        ] {
            d = 1.0 + num * d;
            d = if d.abs() < tiny { 1.0 / tiny } else { 1.0 / d };
            c = 1.0 + num / c;
            if c.abs() < tiny {
                c = tiny;
            }
            f *= c * d;
        }
        if (c * d - 1.0).abs() < 1e-14 {
            break;
        }
    }
    front * f / a
}

/// ln Γ(x) for x > 0 (Lanczos, g = 7, 9 terms).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let t = x + 7.5;
    let sum: f64 = C[0] + (1..9).map(|k| C[k] / (x + k as f64)).sum::<f64>();
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + sum.ln()
}

/// The least-squares line ln AGB = a + b·x over `xs`, `ys`: (a, b, residual SD).
fn line(xs: &[f64], ys: &[f64]) -> (f64, f64, f64, f64, f64) {
    let n = xs.len() as f64;
    let (mx, my) = (xs.iter().sum::<f64>() / n, ys.iter().sum::<f64>() / n);
    let sxx: f64 = xs.iter().map(|x| (x - mx).powi(2)).sum();
    let sxy: f64 = xs.iter().zip(ys).map(|(x, y)| (x - mx) * (y - my)).sum();
    let b = sxy / sxx;
    let a = my - b * mx;
    let sse: f64 = xs
        .iter()
        .zip(ys)
        .map(|(x, y)| (y - a - b * x).powi(2))
        .sum();
    (a, b, (sse / (n - 2.0)).sqrt(), mx, sxx)
}

/// Fewest trees a fit takes: two parameters, and degrees of freedom left for its error.
pub const MIN_TREES: usize = 5;

/// Fits `form` (`log`, `log_d2h` or `log_rho_d2h`) on the usable `samples`. Too few trees, or
/// trees of one DBH, are an error naming the problem.
pub fn fit(samples: &[Sample], form: EquationForm) -> Result<LocalFit> {
    if form == EquationForm::Power {
        return Err(Error::invalid(
            "a local allometry is fitted in log space: form log, log_d2h or log_rho_d2h",
        ));
    }
    let s: Vec<&Sample> = samples.iter().filter(|s| s.usable()).collect();
    if s.len() < MIN_TREES {
        return Err(Error::invalid(format!(
            "a local allometry needs at least {MIN_TREES} trees with a passed tree model, DBH, height and wood density (2 parameters and 3 degrees of freedom for its error); {} given",
            s.len()
        )));
    }
    let xs: Vec<f64> = s.iter().map(|t| t.x(form)).collect();
    let ys: Vec<f64> = s.iter().map(|t| t.agb_kg.ln()).collect();
    let (a, b, rse, mx, sxx) = line(&xs, &ys);
    if !(sxx > 1e-9) || !rse.is_finite() {
        return Err(Error::invalid(
            "a local allometry needs trees of more than one size",
        ));
    }
    let n = s.len() as f64;
    let my = ys.iter().sum::<f64>() / n;
    let sst: f64 = ys.iter().map(|y| (y - my).powi(2)).sum();
    let t = t975(n - 2.0);
    // Leave-one-out: each tree predicted by the line fitted without it (its residual over
    // 1 − its leverage), as a mean in kg (median × e^(s₋ᵢ²/2)).
    let (mut se, mut bias, mut inside) = (0.0, 0.0, 0usize);
    for (i, sample) in s.iter().enumerate() {
        let (xo, yo): (Vec<f64>, Vec<f64>) = (xs.iter().zip(&ys))
            .enumerate()
            .filter(|(k, _)| *k != i)
            .map(|(_, (x, y))| (*x, *y))
            .unzip();
        let (ai, bi, si, mxi, sxxi) = line(&xo, &yo);
        let fit = ai + bi * xs[i];
        let mean = (fit + si * si / 2.0).exp();
        se += (mean - sample.agb_kg).powi(2);
        bias += mean - sample.agb_kg;
        let half =
            t975(n - 3.0) * si * (1.0 + 1.0 / (n - 1.0) + (xs[i] - mxi).powi(2) / sxxi).sqrt();
        inside += usize::from((ys[i] - fit).abs() <= half);
    }
    let mean_agb = s.iter().map(|t| t.agb_kg).sum::<f64>() / n;
    let rmse = (se / n).sqrt();
    let (lo, hi) = s.iter().fold((f64::MAX, f64::MIN), |(lo, hi), t| {
        (lo.min(t.dbh_cm), hi.max(t.dbh_cm))
    });
    Ok(LocalFit {
        equation: UserEquation {
            taxon: "*".into(),
            form,
            a,
            b,
            rse,
            dbh_min_cm: Some(lo),
            dbh_max_cm: Some(hi),
        },
        n: s.len(),
        se_a: rse * (1.0 / n + mx * mx / sxx).sqrt(),
        se_b: rse / sxx.sqrt(),
        r2: 1.0 - (rse * rse * (n - 2.0)) / sst.max(1e-12),
        rse,
        correction: (rse * rse / 2.0).exp(),
        loo_rmse_kg: rmse,
        loo_rmse_pct: 100.0 * rmse / mean_agb,
        loo_bias_kg: bias / n,
        loo_coverage: inside as f64 / n,
        t975: t,
        x_mean: mx,
        x_sxx: sxx,
    })
}

/// The best of the three forms by leave-one-out RMSE: a form with more inputs only when it
/// beats every simpler one by more than 1 % (with one wood density for every tree, ρD²H and
/// D²H are the same fit but for the intercept, and rounding must not choose between them).
pub fn best(samples: &[Sample]) -> Result<LocalFit> {
    let fits: Vec<LocalFit> = [
        EquationForm::Log,
        EquationForm::LogD2h,
        EquationForm::LogRhoD2h,
    ]
    .into_iter()
    .map(|f| fit(samples, f))
    .collect::<Result<_>>()?;
    let mut chosen: Option<LocalFit> = None;
    for f in fits {
        match &chosen {
            Some(c) if f.loo_rmse_kg >= 0.99 * c.loo_rmse_kg => {}
            _ => chosen = Some(f),
        }
    }
    chosen.ok_or_else(|| Error::invalid("no allometry form"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand::rngs::SmallRng;
    use rand_distr::{Distribution, Normal};

    #[test]
    fn a_known_allometry_is_recovered_with_honest_intervals() {
        // AGB = 0.06 (ρD²H)^0.98 × e^ε, ε ~ N(0, 0.2): 60 trees of 10–60 cm.
        let mut rng = SmallRng::seed_from_u64(3);
        let e: Normal<f64> = Normal::new(0.0, 0.2).unwrap();
        let trees: Vec<Sample> = (0..60)
            .map(|k| {
                let d = 10.0 + 50.0 * k as f64 / 59.0;
                let h = 1.3 + 30.0 * (1.0 - (-0.04 * d).exp());
                let r = 0.4 + 0.3 * ((k * 7) % 10) as f64 / 10.0;
                Sample {
                    dbh_cm: d,
                    height_m: h,
                    wood_density: r,
                    agb_kg: 0.06 * (r * d * d * h).powf(0.98) * e.sample(&mut rng).exp(),
                }
            })
            .collect();
        let f = fit(&trees, EquationForm::LogRhoD2h).unwrap();
        assert!((f.equation.b - 0.98).abs() < 3.0 * f.se_b, "{f:?}");
        assert!((f.rse - 0.2).abs() < 0.05, "{f:?}");
        assert!((0.85..=1.0).contains(&f.loo_coverage), "{f:?}");
        // The form without wood density fits worse; the best picks the true one.
        assert!(fit(&trees, EquationForm::Log).unwrap().loo_rmse_kg > f.loo_rmse_kg);
        assert_eq!(best(&trees).unwrap().equation.form, EquationForm::LogRhoD2h);
        let (lo, hi) = f.interval((0.5f64 * 30.0 * 30.0 * 25.0).ln());
        let truth = 0.06 * (0.5f64 * 30.0 * 30.0 * 25.0).powf(0.98);
        assert!(lo < truth && truth < hi, "{lo} {truth} {hi}");
        assert!(
            fit(&trees[..4], EquationForm::Log)
                .unwrap_err()
                .to_string()
                .contains("at least 5 trees")
        );
        for (dof, t) in [(1.0, 12.706), (3.0, 3.182), (10.0, 2.228), (100.0, 1.984)] {
            assert!((t975(dof) - t).abs() < 1e-3, "t({dof}) = {}", t975(dof));
        }
    }
}
