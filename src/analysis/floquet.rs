//! T-periodic solutions by Newton shooting on the stroboscopic map, and
//! their Floquet multipliers.
//!
//! The stroboscopic map `P(x0) = x(t0 + T; t0, x0)` samples the flow once
//! per forcing period. A T-periodic solution is a fixed point of `P`, and
//! `DP(x0)` is the monodromy matrix `Φ(t0 + T)`, which solves the
//! variational equations `Φ' = J(t, x(t)) Φ`, `Φ(t0) = I`. Integrating
//! those alongside the state gives Newton's Jacobian `Φ − I` to the
//! integrator's accuracy, so the iteration converges quadratically; finite
//! differences of whole trajectories would give neither the accuracy nor
//! the rate.

use nalgebra::{Complex, DMatrix, DVector};

use crate::ode::{AdaptiveOptions, Method, OdeError, OdeSystem, Output, integrate};

/// A system `x' = f(t, x)` with `f(t + T, x) = f(t, x)` and its Jacobian.
pub trait PeriodicSystem<const N: usize>: OdeSystem<N> {
    /// The forcing period T, s.
    fn period(&self) -> f64;
    /// `∂f/∂x` at `(t, x)`, row `i` holding `∂f_i/∂x_j`.
    fn jacobian(&self, t: f64, x: &[f64; N]) -> [[f64; N]; N];
}

/// The state and its variational equations as one system of dimension
/// `M = N (N + 1)`: `y = (x, Φ)` with `Φ` stored row by row after `x`.
pub struct Variational<'a, S, const N: usize> {
    pub system: &'a S,
}

impl<S: PeriodicSystem<N>, const N: usize, const M: usize> OdeSystem<M> for Variational<'_, S, N> {
    fn derivative(&self, t: f64, y: &[f64; M], dydt: &mut [f64; M]) {
        const {
            assert!(
                M == N * (N + 1),
                "a variational system has N (N + 1) states"
            )
        };
        let mut x = [0.0; N];
        x.copy_from_slice(&y[..N]);
        let mut fx = [0.0; N];
        self.system.derivative(t, &x, &mut fx);
        dydt[..N].copy_from_slice(&fx);
        let jac = self.system.jacobian(t, &x);
        for i in 0..N {
            for j in 0..N {
                let mut acc = 0.0;
                for k in 0..N {
                    acc += jac[i][k] * y[N + k * N + j];
                }
                dydt[N + i * N + j] = acc;
            }
        }
    }
}

/// Tight defaults: the multipliers are asked to 1e-9, and the unstable
/// models amplify errors by the multipliers each period. One period takes
/// tens of steps; a flow that needs thousands is heading for a
/// singularity (a Newton trial far from any orbit), so it is cut short.
pub fn default_integrator() -> AdaptiveOptions {
    AdaptiveOptions {
        max_steps: MAX_STEPS_PER_PERIOD,
        ..AdaptiveOptions::new(Method::Extrapolation, 1e-12, 1e-13)
    }
}

/// Step budget of one period's flow.
pub const MAX_STEPS_PER_PERIOD: usize = 20_000;

/// `x(t0 + T)` and the monodromy matrix `Φ(t0 + T)` from `(t0, x0)`.
pub fn flow_with_monodromy<const N: usize, const M: usize, S: PeriodicSystem<N>>(
    system: &S,
    t0: f64,
    x0: &[f64; N],
    integrator: &AdaptiveOptions,
) -> Result<([f64; N], [[f64; N]; N]), OdeError> {
    let mut y0 = [0.0; M];
    y0[..N].copy_from_slice(x0);
    for i in 0..N {
        y0[N + i * N + i] = 1.0;
    }
    let end = integrate(
        &Variational { system },
        t0,
        y0,
        t0 + system.period(),
        integrator,
        Output::EndOnly,
        None,
    )?
    .final_state();
    let mut x = [0.0; N];
    x.copy_from_slice(&end[..N]);
    let mut phi = [[0.0; N]; N];
    for i in 0..N {
        phi[i].copy_from_slice(&end[N + i * N..N + (i + 1) * N]);
    }
    Ok((x, phi))
}

/// `x(t0 + T)` alone, for finite-difference checks and sampling.
pub fn flow<const N: usize, S: OdeSystem<N>>(
    system: &S,
    t0: f64,
    x0: &[f64; N],
    period: f64,
    integrator: &AdaptiveOptions,
) -> Result<[f64; N], OdeError> {
    Ok(integrate(
        system,
        t0,
        *x0,
        t0 + period,
        integrator,
        Output::EndOnly,
        None,
    )?
    .final_state())
}

#[derive(Clone, Copy, Debug)]
pub struct ShootingOptions {
    pub integrator: AdaptiveOptions,
    /// Converged when `|P(x) − x|∞` is below this (state units).
    pub tolerance: f64,
    pub max_iterations: usize,
    /// Step halvings allowed when a full Newton step does not reduce the
    /// residual (far from the orbit).
    pub max_halvings: usize,
}

impl Default for ShootingOptions {
    fn default() -> Self {
        Self {
            integrator: default_integrator(),
            tolerance: 1e-10,
            max_iterations: 40,
            max_halvings: 12,
        }
    }
}

#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum ShootingError {
    #[error("Newton iteration {iteration}: the flow from {state:?} failed: {cause}")]
    Integration {
        iteration: usize,
        state: Vec<f64>,
        cause: OdeError,
    },
    #[error(
        "Newton iteration {iteration}: Φ − I is singular (a multiplier at 1), so the orbit is not isolated"
    )]
    Singular { iteration: usize },
    #[error(
        "no periodic orbit: {iterations} Newton iterations left the residual at {residual:.3e} (tolerance {tolerance:.1e})"
    )]
    NoConvergence {
        iterations: usize,
        residual: f64,
        tolerance: f64,
    },
    #[error(
        "no periodic orbit: after iteration {iteration} no step along Newton's direction reduces the residual {residual:.3e}"
    )]
    NoDescent { iteration: usize, residual: f64 },
}

/// A T-periodic solution through `x0` at `t0`.
#[derive(Clone, Debug, PartialEq)]
pub struct PeriodicOrbit<const N: usize> {
    pub t0: f64,
    pub period: f64,
    pub x0: [f64; N],
    /// `Φ(t0 + T)` along the orbit.
    pub monodromy: [[f64; N]; N],
    /// `|P(x_k) − x_k|∞` for each Newton iterate, the last the converged one.
    pub residuals: Vec<f64>,
    /// The Newton step lengths taken (1 for a full step).
    pub step_lengths: Vec<f64>,
}

impl<const N: usize> PeriodicOrbit<N> {
    pub fn multipliers(&self) -> Vec<Complex<f64>> {
        eigenvalues(&self.monodromy)
    }
}

fn max_norm(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

/// Newton's method on `P(x) − x = 0` from `guess` at phase `t0`.
pub fn find_periodic_orbit<const N: usize, const M: usize, S: PeriodicSystem<N>>(
    system: &S,
    t0: f64,
    guess: [f64; N],
    options: &ShootingOptions,
) -> Result<PeriodicOrbit<N>, ShootingError> {
    let evaluate = |x: &[f64; N], iteration: usize| {
        flow_with_monodromy::<N, M, S>(system, t0, x, &options.integrator)
            .map(|(end, phi)| {
                let mut r = [0.0; N];
                for i in 0..N {
                    r[i] = end[i] - x[i];
                }
                (r, phi)
            })
            .map_err(|cause| ShootingError::Integration {
                iteration,
                state: x.to_vec(),
                cause,
            })
    };
    let mut x = guess;
    let (mut r, mut phi) = evaluate(&x, 0)?;
    let mut norm = max_norm(&r);
    let mut residuals = vec![norm];
    let mut step_lengths = Vec::new();
    for iteration in 1..=options.max_iterations {
        if norm <= options.tolerance {
            break;
        }
        let jacobian = DMatrix::from_fn(N, N, |i, j| phi[i][j] - f64::from(i == j));
        let rhs = DVector::from_fn(N, |i, _| -r[i]);
        let delta = jacobian
            .lu()
            .solve(&rhs)
            .filter(|d| d.iter().all(|v| v.is_finite()))
            .ok_or(ShootingError::Singular { iteration })?;
        let mut length = 1.0;
        let mut accepted = None;
        for _ in 0..=options.max_halvings {
            let mut trial = x;
            for i in 0..N {
                trial[i] += length * delta[i];
            }
            // A flow that fails (a singularity far from the orbit) is a
            // step too long, not the end of the search.
            if let Ok((r_trial, phi_trial)) = evaluate(&trial, iteration) {
                let n = max_norm(&r_trial);
                if n.is_finite() && n < norm {
                    accepted = Some((trial, r_trial, phi_trial, n));
                    break;
                }
            }
            length *= 0.5;
        }
        let Some((trial, r_trial, phi_trial, n)) = accepted else {
            // At the integrator's noise floor no step can reduce the
            // residual further; accept what is there if it is close.
            if norm <= 1e3 * options.tolerance {
                break;
            }
            return Err(ShootingError::NoDescent {
                iteration,
                residual: norm,
            });
        };
        x = trial;
        r = r_trial;
        phi = phi_trial;
        norm = n;
        residuals.push(norm);
        step_lengths.push(length);
    }
    // Converged, or stalled at the integrator's noise floor just above
    // the tolerance.
    if norm <= 1e3 * options.tolerance {
        return Ok(PeriodicOrbit {
            t0,
            period: system.period(),
            x0: x,
            monodromy: phi,
            residuals,
            step_lengths,
        });
    }
    Err(ShootingError::NoConvergence {
        iterations: options.max_iterations,
        residual: norm,
        tolerance: options.tolerance,
    })
}

/// Eigenvalues of a real square matrix, sorted by decreasing modulus.
pub fn eigenvalues<const N: usize>(a: &[[f64; N]; N]) -> Vec<Complex<f64>> {
    let m = DMatrix::from_fn(N, N, |i, j| a[i][j]);
    let mut values: Vec<Complex<f64>> = m.complex_eigenvalues().iter().copied().collect();
    values.sort_by(|a, b| b.norm().total_cmp(&a.norm()).then(b.im.total_cmp(&a.im)));
    values
}

/// A unit eigenvector of `a` for eigenvalue `lambda`: the right singular
/// vector of `a − λI` with the smallest singular value, scaled so that its
/// largest component is real and positive.
pub fn eigenvector<const N: usize>(a: &[[f64; N]; N], lambda: Complex<f64>) -> Vec<Complex<f64>> {
    let m = DMatrix::from_fn(N, N, |i, j| {
        Complex::new(a[i][j], 0.0)
            - if i == j {
                lambda
            } else {
                Complex::new(0.0, 0.0)
            }
    });
    let svd = m.svd(false, true);
    let Some(v_t) = svd.v_t else {
        return vec![Complex::new(f64::NAN, f64::NAN); N];
    };
    let smallest = (0..svd.singular_values.len())
        .min_by(|&i, &j| svd.singular_values[i].total_cmp(&svd.singular_values[j]))
        .unwrap_or(0);
    let mut v: Vec<Complex<f64>> = (0..N).map(|j| v_t[(smallest, j)].conj()).collect();
    let Some(pivot) = v
        .iter()
        .copied()
        .max_by(|a, b| a.norm().total_cmp(&b.norm()))
    else {
        return v;
    };
    if pivot.norm() > 0.0 {
        let phase = pivot / pivot.norm();
        let scale: f64 = v.iter().map(|c| c.norm_sqr()).sum::<f64>().sqrt();
        for c in &mut v {
            *c /= phase * scale;
        }
    }
    v
}

/// Stability of a T-periodic solution from its multipliers.
#[derive(Clone, Debug, PartialEq)]
pub struct FloquetSpectrum {
    pub multipliers: Vec<Complex<f64>>,
    /// `ln(μ) / T`, principal branch: the real part is the mean growth
    /// rate, the imaginary part is defined modulo `2π / T`.
    pub exponents: Vec<Complex<f64>>,
    /// How many multipliers lie outside the unit circle: the dimension of
    /// the orbit's unstable manifold (in the extended phase space, plus
    /// the time direction).
    pub unstable_dimension: usize,
    /// All multipliers strictly inside the unit circle.
    pub asymptotically_stable: bool,
}

impl FloquetSpectrum {
    pub fn from_multipliers(multipliers: Vec<Complex<f64>>, period: f64) -> Self {
        let exponents = multipliers.iter().map(|mu| mu.ln() / period).collect();
        let unstable_dimension = multipliers.iter().filter(|mu| mu.norm() > 1.0).count();
        let asymptotically_stable = multipliers.iter().all(|mu| mu.norm() < 1.0);
        Self {
            multipliers,
            exponents,
            unstable_dimension,
            asymptotically_stable,
        }
    }

    pub fn largest_modulus(&self) -> f64 {
        self.multipliers.iter().fold(0.0, |m, mu| m.max(mu.norm()))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// `x'' + 2ζω0 x' + ω0² x = F cos Ωt`: the orbit and its multipliers
    /// `exp(λ T)` are known in closed form.
    pub struct ForcedLinearOscillator {
        pub zeta: f64,
        pub omega0: f64,
        pub force: f64,
        pub omega: f64,
    }

    impl OdeSystem<2> for ForcedLinearOscillator {
        fn derivative(&self, t: f64, y: &[f64; 2], d: &mut [f64; 2]) {
            d[0] = y[1];
            d[1] = -2.0 * self.zeta * self.omega0 * y[1] - self.omega0.powi(2) * y[0]
                + self.force * (self.omega * t).cos();
        }
    }

    impl PeriodicSystem<2> for ForcedLinearOscillator {
        fn period(&self) -> f64 {
            2.0 * std::f64::consts::PI / self.omega
        }
        fn jacobian(&self, _t: f64, _y: &[f64; 2]) -> [[f64; 2]; 2] {
            [
                [0.0, 1.0],
                [-self.omega0.powi(2), -2.0 * self.zeta * self.omega0],
            ]
        }
    }

    impl ForcedLinearOscillator {
        /// The steady response `A cos(Ωt) + B sin(Ωt)` at `t`, as (x, x').
        fn orbit(&self, t: f64) -> [f64; 2] {
            let k = self.omega0.powi(2) - self.omega.powi(2);
            let c = 2.0 * self.zeta * self.omega0 * self.omega;
            let d = k * k + c * c;
            let (a, b) = (self.force * k / d, self.force * c / d);
            let (s, co) = (self.omega * t).sin_cos();
            [a * co + b * s, self.omega * (-a * s + b * co)]
        }
    }

    /// A damped Duffing oscillator `x'' + δx' + x + βx³ = F(t)`, with the
    /// forcing built so that `x = a cos t` solves it exactly: a nonlinear
    /// problem whose orbit is known.
    pub struct ForcedDuffing {
        pub delta: f64,
        pub beta: f64,
        pub amplitude: f64,
    }

    impl OdeSystem<2> for ForcedDuffing {
        fn derivative(&self, t: f64, y: &[f64; 2], d: &mut [f64; 2]) {
            let (s, c) = t.sin_cos();
            let a = self.amplitude;
            let forcing = -a * c - self.delta * a * s + a * c + self.beta * (a * c).powi(3);
            d[0] = y[1];
            d[1] = forcing - self.delta * y[1] - y[0] - self.beta * y[0].powi(3);
        }
    }

    impl PeriodicSystem<2> for ForcedDuffing {
        fn period(&self) -> f64 {
            2.0 * std::f64::consts::PI
        }
        fn jacobian(&self, _t: f64, y: &[f64; 2]) -> [[f64; 2]; 2] {
            [
                [0.0, 1.0],
                [-1.0 - 3.0 * self.beta * y[0] * y[0], -self.delta],
            ]
        }
    }

    #[test]
    fn shooting_finds_the_forced_linear_oscillator_orbit_and_its_analytic_multipliers() {
        let system = ForcedLinearOscillator {
            zeta: 0.1,
            omega0: 2.0,
            force: 1.5,
            omega: 3.0,
        };
        let t0 = 0.4;
        let orbit =
            find_periodic_orbit::<2, 6, _>(&system, t0, [0.0, 0.0], &ShootingOptions::default())
                .unwrap();
        let exact = system.orbit(t0);
        println!(
            "forced linear oscillator: state error {:.1e}",
            (0..2).fold(0.0f64, |m, i| m.max((orbit.x0[i] - exact[i]).abs()))
        );
        for i in 0..2 {
            assert!(
                (orbit.x0[i] - exact[i]).abs() < 1e-9,
                "state {i}: {} vs {}",
                orbit.x0[i],
                exact[i]
            );
        }
        // λ = −ζω0 ± iω0√(1 − ζ²), μ = exp(λT).
        let period = system.period();
        let sigma = -system.zeta * system.omega0;
        let omega_d = system.omega0 * (1.0 - system.zeta.powi(2)).sqrt();
        let expected = [
            (Complex::new(sigma, omega_d) * period).exp(),
            (Complex::new(sigma, -omega_d) * period).exp(),
        ];
        let found = orbit.multipliers();
        for mu in expected {
            let nearest = found
                .iter()
                .map(|f| (f - mu).norm())
                .fold(f64::INFINITY, f64::min);
            println!("multiplier {mu}: error {nearest:.1e}");
            assert!(nearest < 1e-9, "multiplier {mu} not found in {found:?}");
        }
        let spectrum = FloquetSpectrum::from_multipliers(found, period);
        assert!(spectrum.asymptotically_stable);
        for e in &spectrum.exponents {
            assert!((e.re - sigma).abs() < 1e-9, "exponent {e}");
        }
        // A linear problem: one Newton step lands on the orbit.
        assert!(orbit.residuals.len() <= 3, "{:?}", orbit.residuals);
    }

    #[test]
    fn shooting_converges_quadratically_on_a_forced_nonlinear_oscillator() {
        let system = ForcedDuffing {
            delta: 0.4,
            beta: 1.0,
            amplitude: 1.2,
        };
        let options = ShootingOptions {
            tolerance: 1e-12,
            ..ShootingOptions::default()
        };
        let orbit = find_periodic_orbit::<2, 6, _>(&system, 0.0, [0.6, 0.5], &options).unwrap();
        let r = &orbit.residuals;
        println!("Duffing Newton residuals: {r:?}");
        assert!((orbit.x0[0] - 1.2).abs() < 1e-9 && orbit.x0[1].abs() < 1e-9);
        assert!(orbit.step_lengths.iter().all(|&s| s == 1.0));
        // Residuals above the integrator's floor: each at most a modest
        // constant times the square of the one before, and the rate
        // r_{k+1}/r_k itself falls (linear convergence would hold it
        // constant and the squared ratio would grow without bound).
        let above_floor: Vec<f64> = r.iter().copied().filter(|&v| v > 1e-11).collect();
        assert!(above_floor.len() >= 4, "too few iterations to judge: {r:?}");
        for w in above_floor.windows(2) {
            assert!(w[1] <= 2.0 * w[0] * w[0], "not quadratic: {r:?}");
        }
        for w in above_floor.windows(3) {
            assert!(w[2] / w[1] < 0.5 * (w[1] / w[0]), "rate not falling: {r:?}");
        }
        // The orbit is stable, and forward integration from nearby is
        // drawn onto it: independent of Newton and of the multipliers.
        let spectrum = FloquetSpectrum::from_multipliers(orbit.multipliers(), system.period());
        assert!(spectrum.asymptotically_stable, "{spectrum:?}");
        let mut x = [1.3, -0.1];
        for _ in 0..40 {
            x = flow(&system, 0.0, &x, system.period(), &options.integrator).unwrap();
        }
        assert!((x[0] - 1.2).abs() < 1e-6 && x[1].abs() < 1e-6, "{x:?}");
    }

    #[test]
    fn eigenvectors_solve_the_eigenproblem() {
        let a = [
            [1.0, 2.0, 0.0, -1.0],
            [-3.0, 0.5, 1.0, 0.0],
            [0.0, 1.0, -2.0, 4.0],
            [1.0, 0.0, 0.0, 0.3],
        ];
        for lambda in eigenvalues(&a) {
            let v = eigenvector(&a, lambda);
            for i in 0..4 {
                let av: Complex<f64> = (0..4).map(|j| v[j] * a[i][j]).sum();
                assert!((av - v[i] * lambda).norm() < 1e-10, "{lambda}: row {i}");
            }
        }
    }
}
