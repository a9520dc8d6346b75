//! Ordinary least squares with the statistics a GLM reports (the seed
//! used MATLAB's `glmfit`, §4.2): coefficients, standard errors from
//! `σ² (XᵀX)⁻¹`, t statistics, two-sided p-values and 95% confidence
//! intervals on the residual degrees of freedom.
//!
//! The normal equations are solved by Cholesky: every design here
//! (Fourier regressors on a phase that covers whole cycles, and their
//! products with a condition offset) is well conditioned, and forming
//! `XᵀX` lets one pass over millions of samples serve several responses.

use nalgebra::{DMatrix, DVector};
use statrs::distribution::{Continuous, ContinuousCDF, StudentsT};

/// One response's fit.
#[derive(Clone, Debug, PartialEq)]
pub struct OlsFit {
    pub coefficients: Vec<f64>,
    pub standard_errors: Vec<f64>,
    /// Residual standard deviation, `sqrt(RSS / dof)`.
    pub residual_std: f64,
    pub degrees_of_freedom: usize,
}

/// The two-sided 97.5% point of Student's t with `dof` degrees of freedom.
pub fn t_critical_95(dof: usize) -> f64 {
    t_quantile(0.975, dof)
}

/// The `p` quantile of Student's t with `dof` degrees of freedom.
pub fn t_quantile(p: f64, dof: usize) -> f64 {
    match StudentsT::new(0.0, 1.0, dof.max(1) as f64) {
        Ok(t) => {
            // statrs's generic inversion stops near 1e-7 relative; Newton
            // on its (accurate) cdf takes the quantile to rounding.
            let mut x = t.inverse_cdf(p);
            for _ in 0..3 {
                let density = t.pdf(x);
                if density > 0.0 {
                    x -= (t.cdf(x) - p) / density;
                }
            }
            x
        }
        Err(_) => f64::NAN,
    }
}

/// Two-sided p-value of a t statistic on `dof` degrees of freedom.
pub fn two_sided_p(t: f64, dof: usize) -> f64 {
    if !t.is_finite() {
        return if t.is_nan() { f64::NAN } else { 0.0 };
    }
    match StudentsT::new(0.0, 1.0, dof.max(1) as f64) {
        // The survival function keeps precision far in the tail.
        Ok(dist) => (2.0 * dist.sf(t.abs())).min(1.0),
        Err(_) => f64::NAN,
    }
}

impl OlsFit {
    pub fn len(&self) -> usize {
        self.coefficients.len()
    }

    pub fn is_empty(&self) -> bool {
        self.coefficients.is_empty()
    }

    pub fn t_statistic(&self, i: usize) -> f64 {
        self.coefficients[i] / self.standard_errors[i]
    }

    pub fn p_value(&self, i: usize) -> f64 {
        two_sided_p(self.t_statistic(i), self.degrees_of_freedom)
    }

    /// The 95% confidence interval of coefficient `i`.
    pub fn confidence_interval_95(&self, i: usize) -> (f64, f64) {
        let half = t_critical_95(self.degrees_of_freedom) * self.standard_errors[i];
        (self.coefficients[i] - half, self.coefficients[i] + half)
    }
}

/// Solves the normal equations `XᵀX β = Xᵀy` for each response and forms
/// the statistics from the residual sums of squares `rss`.
/// `None` when `XᵀX` is not positive definite or `n ≤ p`.
pub fn solve_normal_equations(
    xtx: &DMatrix<f64>,
    xty: &[DVector<f64>],
    n: usize,
    mut rss: impl FnMut(usize, &DVector<f64>) -> f64,
) -> Option<Vec<OlsFit>> {
    let p = xtx.nrows();
    if n <= p {
        return None;
    }
    let inverse = xtx.clone().cholesky()?.inverse();
    let dof = n - p;
    Some(
        xty.iter()
            .enumerate()
            .map(|(r, xty)| {
                let beta = &inverse * xty;
                let sigma2 = rss(r, &beta).max(0.0) / dof as f64;
                OlsFit {
                    coefficients: beta.iter().copied().collect(),
                    standard_errors: (0..p).map(|a| (sigma2 * inverse[(a, a)]).sqrt()).collect(),
                    residual_std: sigma2.sqrt(),
                    degrees_of_freedom: dof,
                }
            })
            .collect(),
    )
}

/// OLS of several responses on one design given row by row: `row(i, out)`
/// writes the `p` regressors of observation `i`. Two passes (normal
/// equations, then residuals), no `n × p` matrix.
pub fn ols(
    n: usize,
    p: usize,
    responses: &[&[f64]],
    mut row: impl FnMut(usize, &mut [f64]),
) -> Option<Vec<OlsFit>> {
    if responses.iter().any(|r| r.len() < n) {
        return None;
    }
    let mut xtx = DMatrix::<f64>::zeros(p, p);
    let mut xty = vec![DVector::<f64>::zeros(p); responses.len()];
    let mut x = vec![0.0; p];
    for i in 0..n {
        row(i, &mut x);
        for a in 0..p {
            for b in a..p {
                xtx[(a, b)] += x[a] * x[b];
            }
            for (r, y) in responses.iter().enumerate() {
                xty[r][a] += x[a] * y[i];
            }
        }
    }
    for a in 0..p {
        for b in 0..a {
            xtx[(a, b)] = xtx[(b, a)];
        }
    }
    let betas: Vec<DVector<f64>> = {
        let inverse = xtx.clone().cholesky()?.inverse();
        xty.iter().map(|v| &inverse * v).collect()
    };
    let mut rss = vec![0.0; responses.len()];
    for i in 0..n {
        row(i, &mut x);
        for (r, y) in responses.iter().enumerate() {
            let fitted: f64 = x.iter().zip(betas[r].iter()).map(|(a, b)| a * b).sum();
            rss[r] += (y[i] - fitted).powi(2);
        }
    }
    solve_normal_equations(&xtx, &xty, n, |r, _| rss[r])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_straight_line_matches_the_textbook_formulas() {
        // y = 1 + 2x + e with a fixed e: slope SE = s / sqrt(Sxx).
        let x = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0];
        let e = [0.1, -0.2, 0.05, 0.15, -0.1, 0.0];
        let y: Vec<f64> = x.iter().zip(e).map(|(x, e)| 1.0 + 2.0 * x + e).collect();
        let fit = &ols(6, 2, &[&y], |i, row| {
            row[0] = 1.0;
            row[1] = x[i];
        })
        .unwrap()[0];
        let mean_x = 2.5;
        let sxx: f64 = x.iter().map(|v| (v - mean_x).powi(2)).sum();
        let sxy: f64 = x.iter().zip(&y).map(|(a, b)| (a - mean_x) * b).sum();
        let slope = sxy / sxx;
        let intercept = y.iter().sum::<f64>() / 6.0 - slope * mean_x;
        let rss: f64 = x
            .iter()
            .zip(&y)
            .map(|(a, b)| (b - intercept - slope * a).powi(2))
            .sum();
        let s = (rss / 4.0).sqrt();
        assert!((fit.coefficients[1] - slope).abs() < 1e-12);
        assert!((fit.standard_errors[1] - s / sxx.sqrt()).abs() < 1e-12);
        assert_eq!(fit.degrees_of_freedom, 4);
        // t(4) 97.5% point is 2.776445.
        let (lo, hi) = fit.confidence_interval_95(1);
        assert!(((hi - lo) / 2.0 / fit.standard_errors[1] - 2.776_445_105_2).abs() < 1e-9);
        assert!((t_critical_95(29_125) - 1.960_045_439_2).abs() < 1e-9);
    }

    #[test]
    fn p_values_match_known_t_tail_areas() {
        // Two-sided P(|T| > 2.228139) = 0.05 for 10 dof; 1.96 for a huge dof.
        assert!((two_sided_p(2.228139, 10) - 0.05).abs() < 1e-6);
        assert!((two_sided_p(-1.959964, 1_000_000) - 0.05).abs() < 1e-5);
        assert!(two_sided_p(50.0, 100) < 1e-60);
        assert_eq!(two_sided_p(0.0, 5), 1.0);
    }
}
