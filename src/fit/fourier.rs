//! Eq (4.2): `P = a_0 + Σ a_n cos nΦ + b_n sin nΦ`, fitted by ordinary
//! least squares on a given phase vector, with the coefficients' standard
//! errors from `σ² (XᵀX)⁻¹`, p-values and confidence intervals, and the
//! conversion to the (c_n, φ_n) form of eq (4.3).

use nalgebra::{DMatrix, DVector};

use super::ols::{OlsFit, solve_normal_equations};

#[derive(Clone, Debug, PartialEq)]
pub struct FourierFit {
    pub harmonics: usize,
    /// `[a_0, a_1, b_1, a_2, b_2, …]`.
    pub coefficients: Vec<f64>,
    pub standard_errors: Vec<f64>,
    pub residual_std: f64,
    pub degrees_of_freedom: usize,
}

/// A Fourier series in the seed's eq (4.3) form, `c_0 + Σ c_n sin(nΦ + φ_n)`:
/// `c[0]` is the signed mean, `phi[0]` is unused.
#[derive(Clone, Debug, PartialEq)]
pub struct Polar {
    pub c: Vec<f64>,
    pub phi: Vec<f64>,
}

/// `a cos nΦ + b sin nΦ = c sin(nΦ + φ)` with `c ≥ 0`.
pub fn to_polar(a: f64, b: f64) -> (f64, f64) {
    (a.hypot(b), a.atan2(b))
}

/// The inverse of [`to_polar`]: `(a, b)`.
pub fn from_polar(c: f64, phi: f64) -> (f64, f64) {
    let (s, co) = phi.sin_cos();
    (c * s, c * co)
}

/// Wraps an angle into (-π, π].
pub fn wrap_angle(x: f64) -> f64 {
    let two_pi = 2.0 * std::f64::consts::PI;
    let y = x.rem_euclid(two_pi);
    if y > std::f64::consts::PI {
        y - two_pi
    } else {
        y
    }
}

impl Polar {
    pub fn harmonics(&self) -> usize {
        self.c.len().saturating_sub(1)
    }

    /// The same waveform delayed in phase by `shift` (rad): the value at
    /// `Φ` becomes the value at `Φ + shift`, so `φ_n → φ_n − n·shift`.
    /// This is the §4.3 alignment as a time shift: every harmonic moves
    /// by the same time, and the waveform keeps its shape.
    pub fn shifted(&self, shift: f64) -> Polar {
        let phi = self
            .phi
            .iter()
            .enumerate()
            .map(|(n, p)| {
                if n == 0 {
                    *p
                } else {
                    wrap_angle(p - n as f64 * shift)
                }
            })
            .collect();
        Polar {
            c: self.c.clone(),
            phi,
        }
    }

    /// The series at phase `phase` (rad).
    pub fn value(&self, phase: f64) -> f64 {
        let mut v = self.c[0];
        for n in 1..self.c.len() {
            v += self.c[n] * (n as f64 * phase + self.phi[n]).sin();
        }
        v
    }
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

    fn ols(&self) -> OlsFit {
        OlsFit {
            coefficients: self.coefficients.clone(),
            standard_errors: self.standard_errors.clone(),
            residual_std: self.residual_std,
            degrees_of_freedom: self.degrees_of_freedom,
        }
    }

    /// Two-sided p-value of coefficient `i` (`[a_0, a_1, b_1, …]` order).
    pub fn p_value(&self, i: usize) -> f64 {
        self.ols().p_value(i)
    }

    /// The 95% confidence interval of coefficient `i`.
    pub fn confidence_interval_95(&self, i: usize) -> (f64, f64) {
        self.ols().confidence_interval_95(i)
    }

    /// The seed's rule (§4.2): harmonic `n` is significant when either
    /// `a_n` or `b_n` has `p < level`.
    pub fn harmonic_significant(&self, n: usize, level: f64) -> bool {
        self.p_value(2 * n - 1) < level || self.p_value(2 * n) < level
    }

    /// How many of the harmonics 1..=h are significant at `level`.
    pub fn significant_harmonics(&self, level: f64) -> usize {
        (1..=self.harmonics)
            .filter(|&n| self.harmonic_significant(n, level))
            .count()
    }

    /// The series in eq (4.3) form.
    pub fn polar(&self) -> Polar {
        let mut c = vec![self.coefficients[0]];
        let mut phi = vec![0.0];
        for n in 1..=self.harmonics {
            let (cn, pn) = to_polar(self.cos(n).0, self.sin(n).0);
            c.push(cn);
            phi.push(pn);
        }
        Polar { c, phi }
    }
}

/// `cos kΦ`, `sin kΦ` for `k = 0..=upto` into `cos`, `sin`: one `sin_cos`
/// and a rotation a harmonic.
#[inline]
pub fn harmonics_at(phase: f64, cos: &mut [f64], sin: &mut [f64], upto: usize) {
    let (s1, c1) = phase.sin_cos();
    cos[0] = 1.0;
    sin[0] = 0.0;
    let (mut s, mut c) = (s1, c1);
    for k in 1..=upto {
        cos[k] = c;
        sin[k] = s;
        let next = c * c1 - s * s1;
        s = s * c1 + c * s1;
        c = next;
    }
}

/// Fits `values` against `phases` (rad) with `harmonics` harmonics.
/// `None` when there are too few points or the design is singular.
pub fn fit_fourier(phases: &[f64], values: &[f64], harmonics: usize) -> Option<FourierFit> {
    fit_fourier_multi(phases, &[values], &[harmonics]).map(|mut f| f.remove(0).remove(0))
}

/// Fits several responses sampled on one phase vector, for several
/// harmonic counts at once (the seed's h = 10 then h = 8): the result is
/// indexed `[harmonic count][response]`.
///
/// One pass forms `XᵀX` from the sums of `cos kΦ` and `sin kΦ` for
/// `k ≤ 2h` (products of harmonics are harmonics), 42 sums a sample
/// instead of 231 products, and the residual sum of squares from `yᵀy`
/// (a second pass only for a nearly exact fit, where that cancels).
pub fn fit_fourier_multi(
    phases: &[f64],
    responses: &[&[f64]],
    harmonic_counts: &[usize],
) -> Option<Vec<Vec<FourierFit>>> {
    let h = harmonic_counts.iter().copied().max()?;
    let n = responses
        .iter()
        .map(|r| r.len())
        .fold(phases.len(), usize::min);
    let p = 1 + 2 * h;
    if n <= p {
        return None;
    }
    let k_max = 2 * h;
    let mut sum_cos = vec![0.0; k_max + 1];
    let mut sum_sin = vec![0.0; k_max + 1];
    let mut xty = vec![vec![0.0; p]; responses.len()];
    let mut yty = vec![0.0; responses.len()];
    let mut cos = vec![0.0; k_max + 1];
    let mut sin = vec![0.0; k_max + 1];
    for i in 0..n {
        harmonics_at(phases[i], &mut cos, &mut sin, k_max);
        for k in 0..=k_max {
            sum_cos[k] += cos[k];
            sum_sin[k] += sin[k];
        }
        for (r, y) in responses.iter().enumerate() {
            let y = y[i];
            yty[r] += y * y;
            let out = &mut xty[r];
            out[0] += y;
            for m in 1..=h {
                out[2 * m - 1] += y * cos[m];
                out[2 * m] += y * sin[m];
            }
        }
    }
    // Column j is cos(mΦ) (j = 2m - 1, and j = 0 as m = 0) or sin(mΦ).
    let column = |j: usize| -> (bool, usize) {
        if j == 0 {
            (false, 0)
        } else {
            (j.is_multiple_of(2), j.div_ceil(2))
        }
    };
    let mut xtx = DMatrix::<f64>::zeros(p, p);
    for i in 0..p {
        for j in 0..p {
            let ((si, a), (sj, b)) = (column(i), column(j));
            let (d, s) = (a.abs_diff(b), a + b);
            xtx[(i, j)] = match (si, sj) {
                (false, false) => 0.5 * (sum_cos[d] + sum_cos[s]),
                (true, true) => 0.5 * (sum_cos[d] - sum_cos[s]),
                // sin aΦ cos bΦ = ½ [sin (a+b)Φ + sin (a−b)Φ]
                (true, false) => {
                    let sign = if a >= b { 1.0 } else { -1.0 };
                    0.5 * (sum_sin[s] + sign * sum_sin[d])
                }
                (false, true) => {
                    let sign = if b >= a { 1.0 } else { -1.0 };
                    0.5 * (sum_sin[s] + sign * sum_sin[d])
                }
            };
        }
    }
    // Each requested count's design is the leading block of the largest.
    let mut betas = Vec::new();
    for &hc in harmonic_counts {
        let pc = 1 + 2 * hc;
        let block = xtx.view((0, 0), (pc, pc)).into_owned();
        let inverse = block.cholesky()?.inverse();
        let b: Vec<DVector<f64>> = xty
            .iter()
            .map(|v| &inverse * DVector::from_column_slice(&v[..pc]))
            .collect();
        betas.push(b);
    }
    // RSS = yᵀy − βᵀXᵀy at the solution. It cancels badly only when the
    // fit is nearly exact; then the residuals are summed in a second pass.
    let mut rss = vec![vec![0.0; responses.len()]; harmonic_counts.len()];
    let mut exact_pass = false;
    for (c, &hc) in harmonic_counts.iter().enumerate() {
        let pc = 1 + 2 * hc;
        for r in 0..responses.len() {
            let explained: f64 = (0..pc).map(|j| betas[c][r][j] * xty[r][j]).sum();
            rss[c][r] = yty[r] - explained;
            if rss[c][r].is_nan() || rss[c][r] <= 1e-6 * yty[r] {
                exact_pass = true;
            }
        }
    }
    if exact_pass {
        rss = vec![vec![0.0; responses.len()]; harmonic_counts.len()];
        for i in 0..n {
            harmonics_at(phases[i], &mut cos, &mut sin, h);
            for (c, &hc) in harmonic_counts.iter().enumerate() {
                for (r, y) in responses.iter().enumerate() {
                    let beta = &betas[c][r];
                    let mut fitted = beta[0];
                    for m in 1..=hc {
                        fitted += beta[2 * m - 1] * cos[m] + beta[2 * m] * sin[m];
                    }
                    rss[c][r] += (y[i] - fitted).powi(2);
                }
            }
        }
    }
    let mut out = Vec::new();
    for (c, &hc) in harmonic_counts.iter().enumerate() {
        let pc = 1 + 2 * hc;
        let block = xtx.view((0, 0), (pc, pc)).into_owned();
        let xty_c: Vec<DVector<f64>> = xty
            .iter()
            .map(|v| DVector::from_column_slice(&v[..pc]))
            .collect();
        let fits = solve_normal_equations(&block, &xty_c, n, |r, _| rss[c][r])?;
        out.push(
            fits.into_iter()
                .map(|f| FourierFit {
                    harmonics: hc,
                    coefficients: f.coefficients,
                    standard_errors: f.standard_errors,
                    residual_std: f.residual_std,
                    degrees_of_freedom: f.degrees_of_freedom,
                })
                .collect(),
        );
    }
    Some(out)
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

    #[test]
    fn the_trigonometric_gram_matrix_matches_a_direct_least_squares_fit() {
        // Irregular phases (a wandering beat) and two responses, h = 10 and 8.
        let phases: Vec<f64> = (0..4000)
            .map(|i| {
                let t = i as f64 * 1e-3;
                2.0 * std::f64::consts::PI * 20.0 * t + 0.3 * (1.7 * t).sin()
            })
            .collect();
        let a: Vec<f64> = phases
            .iter()
            .map(|p| 1.0 + (2.0 * p).sin() + 0.1 * (p * 7.3).cos())
            .collect();
        let b: Vec<f64> = phases
            .iter()
            .map(|p| -0.5 + 0.3 * (p + 1.0).cos() + (p * 0.37).sin())
            .collect();
        let nested = fit_fourier_multi(&phases, &[&a, &b], &[10, 8]).unwrap();
        for (c, h) in [(0usize, 10usize), (1, 8)] {
            let p = 1 + 2 * h;
            let direct = crate::fit::ols::ols(phases.len(), p, &[&a, &b], |i, row| {
                row[0] = 1.0;
                for n in 1..=h {
                    row[2 * n - 1] = (n as f64 * phases[i]).cos();
                    row[2 * n] = (n as f64 * phases[i]).sin();
                }
            })
            .unwrap();
            for r in 0..2 {
                let (x, y) = (&nested[c][r], &direct[r]);
                assert_eq!(x.degrees_of_freedom, y.degrees_of_freedom);
                for j in 0..p {
                    assert!(
                        (x.coefficients[j] - y.coefficients[j]).abs() < 1e-10,
                        "h {h} r {r} j {j}"
                    );
                    assert!((x.standard_errors[j] / y.standard_errors[j] - 1.0).abs() < 1e-8);
                }
            }
        }
    }

    #[test]
    fn the_time_shift_alignment_only_delays_the_waveform() {
        let series = Polar {
            c: vec![0.3, 1.0, 0.4, 0.25, 0.1],
            phi: vec![0.0, 0.9, -2.0, 1.1, 3.0],
        };
        let shift = series.phi[1];
        let aligned = series.shifted(shift);
        assert!(aligned.phi[1].abs() < 1e-15, "first harmonic at zero phase");
        // Same shape, delayed: aligned(θ) = original(θ − shift) for every θ.
        for k in 0..360 {
            let theta = k as f64 * std::f64::consts::PI / 180.0;
            assert!((aligned.value(theta) - series.value(theta - shift)).abs() < 1e-12);
        }
        // The other reading of the seed (φ_n − φ_1 for every n) changes the
        // shape: no delay reproduces it.
        let naive = Polar {
            c: series.c.clone(),
            phi: series.phi.iter().map(|p| p - shift).collect(),
        };
        let best = (0..3600)
            .map(|d| {
                let delay = d as f64 * std::f64::consts::PI / 1800.0;
                (0..360)
                    .map(|k| {
                        let theta = k as f64 * std::f64::consts::PI / 180.0;
                        (naive.value(theta) - series.value(theta - delay)).abs()
                    })
                    .fold(0.0, f64::max)
            })
            .fold(f64::INFINITY, f64::min);
        assert!(
            best > 0.05,
            "the naive shift was a delay after all ({best})"
        );
    }

    #[test]
    fn polar_form_round_trips_and_p_values_flag_the_true_harmonics() {
        let (c, phi) = to_polar(0.3, -0.4);
        let (a, b) = from_polar(c, phi);
        assert!((a - 0.3).abs() < 1e-15 && (b + 0.4).abs() < 1e-15);
        let mut noise = crate::fit::test_noise(7);
        let phases: Vec<f64> = (0..20_000).map(|i| i as f64 * 0.0063).collect();
        let values: Vec<f64> = phases
            .iter()
            .map(|p| 1.0 + (p + 0.5).sin() + 0.2 * (3.0 * p - 1.0).sin() + 0.5 * noise())
            .collect();
        let fit = fit_fourier(&phases, &values, 6).unwrap();
        let polar = fit.polar();
        assert!((polar.c[1] - 1.0).abs() < 0.02 && (polar.phi[1] - 0.5).abs() < 0.02);
        assert!((polar.c[3] - 0.2).abs() < 0.02 && (polar.phi[3] + 1.0).abs() < 0.1);
        assert!(fit.harmonic_significant(1, 0.05) && fit.harmonic_significant(3, 0.05));
        // Harmonics 2, 4, 5, 6 are absent: each is significant by chance with
        // probability about 0.1, so at most two of four may show.
        assert!(fit.significant_harmonics(0.05) <= 4);
        let (lo, hi) = fit.confidence_interval_95(1);
        assert!(lo < fit.cos(1).0 && fit.cos(1).0 < hi);
    }
}
