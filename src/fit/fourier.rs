//! Eq (4.2): `P = a_0 + Σ a_n cos nΦ + b_n sin nΦ`, fitted by ordinary
//! least squares on a given phase vector, with the coefficients' standard
//! errors from `σ² (XᵀX)⁻¹`.

use nalgebra::{DMatrix, DVector};

#[derive(Clone, Debug, PartialEq)]
pub struct FourierFit {
    pub harmonics: usize,
    /// `[a_0, a_1, b_1, a_2, b_2, …]`.
    pub coefficients: Vec<f64>,
    pub standard_errors: Vec<f64>,
    pub residual_std: f64,
    pub degrees_of_freedom: usize,
}

impl FourierFit {
    pub fn mean(&self) -> (f64, f64) {
        (self.coefficients[0], self.standard_errors[0])
    }
    /// `(a_n, se)`: the cosine coefficient of harmonic `n ≥ 1`.
    pub fn cos(&self, n: usize) -> (f64, f64) {
        (
            self.coefficients[2 * n - 1],
            self.standard_errors[2 * n - 1],
        )
    }
    /// `(b_n, se)`: the sine coefficient of harmonic `n ≥ 1`.
    pub fn sin(&self, n: usize) -> (f64, f64) {
        (self.coefficients[2 * n], self.standard_errors[2 * n])
    }
}

/// Fits `values` against `phases` (rad) with `harmonics` harmonics.
/// `None` when there are too few points or the design is singular.
pub fn fit_fourier(phases: &[f64], values: &[f64], harmonics: usize) -> Option<FourierFit> {
    let p = 1 + 2 * harmonics;
    let n = phases.len().min(values.len());
    if n <= p {
        return None;
    }
    // Accumulate the normal equations row by row: no n × p matrix.
    let mut xtx = DMatrix::<f64>::zeros(p, p);
    let mut xty = DVector::<f64>::zeros(p);
    let mut row = vec![0.0; p];
    let regressors = |phase: f64, row: &mut [f64]| {
        row[0] = 1.0;
        let (s1, c1) = phase.sin_cos();
        let (mut s, mut c) = (s1, c1);
        for k in 1..=harmonics {
            row[2 * k - 1] = c;
            row[2 * k] = s;
            let next = c * c1 - s * s1;
            s = s * c1 + c * s1;
            c = next;
        }
    };
    for i in 0..n {
        regressors(phases[i], &mut row);
        for a in 0..p {
            xty[a] += row[a] * values[i];
            for b in a..p {
                xtx[(a, b)] += row[a] * row[b];
            }
        }
    }
    for a in 0..p {
        for b in 0..a {
            xtx[(a, b)] = xtx[(b, a)];
        }
    }
    let inverse = xtx.clone().cholesky()?.inverse();
    let beta = &inverse * &xty;
    let mut rss = 0.0;
    for i in 0..n {
        regressors(phases[i], &mut row);
        let fitted: f64 = (0..p).map(|a| row[a] * beta[a]).sum();
        rss += (values[i] - fitted).powi(2);
    }
    let dof = n - p;
    let sigma2 = rss / dof as f64;
    Some(FourierFit {
        harmonics,
        coefficients: beta.iter().copied().collect(),
        standard_errors: (0..p).map(|a| (sigma2 * inverse[(a, a)]).sqrt()).collect(),
        residual_std: sigma2.sqrt(),
        degrees_of_freedom: dof,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recovers_a_known_series_exactly_without_noise() {
        let phases: Vec<f64> = (0..5000).map(|i| i as f64 * 0.013).collect();
        let values: Vec<f64> = phases
            .iter()
            .map(|p| 2.0 + 0.5 * p.cos() - 0.25 * (3.0 * p).sin())
            .collect();
        let fit = fit_fourier(&phases, &values, 4).unwrap();
        assert!((fit.mean().0 - 2.0).abs() < 1e-12);
        assert!((fit.cos(1).0 - 0.5).abs() < 1e-12);
        assert!((fit.sin(3).0 + 0.25).abs() < 1e-12);
        assert!(fit.cos(2).0.abs() < 1e-12 && fit.residual_std < 1e-12);
    }

    #[test]
    fn standard_errors_match_the_analytic_value_for_white_noise() {
        // With N uniformly spread phases, Var(a_n) = 2σ²/N.
        let n = 100_000;
        let mut state = 12345u64;
        let mut gauss = || {
            // Box–Muller on a xorshift.
            let mut uniform = || {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                (state >> 11) as f64 / (1u64 << 53) as f64
            };
            let (u1, u2) = (uniform().max(1e-300), uniform());
            (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
        };
        let phases: Vec<f64> = (0..n)
            .map(|i| 2.0 * std::f64::consts::PI * i as f64 / 97.0)
            .collect();
        let values: Vec<f64> = phases.iter().map(|p| p.sin() + 0.1 * gauss()).collect();
        let fit = fit_fourier(&phases, &values, 3).unwrap();
        let expected = (2.0 * 0.01 / n as f64).sqrt();
        assert!(
            (fit.cos(2).1 / expected - 1.0).abs() < 0.02,
            "{} vs {expected}",
            fit.cos(2).1
        );
        assert!((fit.residual_std - 0.1).abs() < 0.002);
    }
}
