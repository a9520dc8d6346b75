//! Integrators for the equations of motion.
//!
//! Offline work (`sim`, `analyze`, `fit` checks) uses the adaptive methods:
//! Dormand–Prince 5(4) with dense output, and Gragg–Bulirsch–Stoer
//! extrapolation for tight tolerances, where its order (up to 2·columns)
//! beats any fixed-order pair. The real-time loop uses [`rk4_step`], which
//! allocates nothing and takes a caller-owned state.
//!
//! The systems are small (4 states, 20 with variational equations), so
//! states are plain `[f64; N]` arrays on the stack: no heap traffic per step.

mod adaptive;
mod dopri5;
mod extrapolation;
mod rk4;

pub use adaptive::{
    AdaptiveOptions, EventFn, IntegrationStats, Method, OdeError, Output, StopReason, Tolerances,
    Trajectory, integrate,
};
pub use dopri5::dopri5_fixed_step;
pub use extrapolation::extrapolation_fixed_step;
pub use rk4::rk4_step;

/// A first-order system `dy/dt = f(t, y)` of dimension `N`.
///
/// The derivative is written into a caller-owned buffer so that a step
/// needs no allocation.
pub trait OdeSystem<const N: usize> {
    fn derivative(&self, t: f64, y: &[f64; N], dydt: &mut [f64; N]);
}

impl<const N: usize, S: OdeSystem<N> + ?Sized> OdeSystem<N> for &S {
    fn derivative(&self, t: f64, y: &[f64; N], dydt: &mut [f64; N]) {
        (**self).derivative(t, y, dydt)
    }
}

/// `y + h * sum(coeffs[i] * k[i])`, the building block of every RK stage.
#[inline(always)]
pub(crate) fn combine<const N: usize, const S: usize>(
    y: &[f64; N],
    h: f64,
    coeffs: [f64; S],
    ks: [&[f64; N]; S],
) -> [f64; N] {
    let mut out = *y;
    for i in 0..N {
        let mut acc = 0.0;
        for s in 0..S {
            acc += coeffs[s] * ks[s][i];
        }
        out[i] += h * acc;
    }
    out
}

/// Hairer's weighted RMS norm: each component scaled by `atol + rtol·|y|`.
pub(crate) fn error_norm<const N: usize>(
    err: &[f64; N],
    y_old: &[f64; N],
    y_new: &[f64; N],
    tol: &Tolerances,
) -> f64 {
    let mut sum = 0.0;
    for i in 0..N {
        let scale = tol.atol + tol.rtol * y_old[i].abs().max(y_new[i].abs());
        let r = err[i] / scale;
        sum += r * r;
    }
    (sum / N as f64).sqrt()
}

#[cfg(test)]
pub(crate) mod test_systems {
    use super::OdeSystem;

    /// `y'' = -y` as a first-order system: y(t) = (cos t, -sin t) from (1, 0).
    pub struct HarmonicOscillator;
    impl OdeSystem<2> for HarmonicOscillator {
        fn derivative(&self, _t: f64, y: &[f64; 2], dydt: &mut [f64; 2]) {
            dydt[0] = y[1];
            dydt[1] = -y[0];
        }
    }

    /// `y' = y cos t` with `y(0) = 1` has the solution `exp(sin t)`: a
    /// non-autonomous test with a known answer.
    pub struct ExpSin;
    impl OdeSystem<1> for ExpSin {
        fn derivative(&self, t: f64, y: &[f64; 1], dydt: &mut [f64; 1]) {
            dydt[0] = y[0] * t.cos();
        }
    }
}
