//! Dormand–Prince 5(4) (Dormand & Prince 1980), the pair behind MATLAB's
//! `ode45` that the seed used, with Hairer's PI step control and the
//! 4th-order continuous extension for dense output and event location.

use super::adaptive::{AdaptiveOptions, IntegrationStats, OdeError, Recorder, bounded_step, start};
use super::{OdeSystem, combine, error_norm};

const C2: f64 = 1.0 / 5.0;
const C3: f64 = 3.0 / 10.0;
const C4: f64 = 4.0 / 5.0;
const C5: f64 = 8.0 / 9.0;
const A21: f64 = 1.0 / 5.0;
const A31: f64 = 3.0 / 40.0;
const A32: f64 = 9.0 / 40.0;
const A41: f64 = 44.0 / 45.0;
const A42: f64 = -56.0 / 15.0;
const A43: f64 = 32.0 / 9.0;
const A51: f64 = 19372.0 / 6561.0;
const A52: f64 = -25360.0 / 2187.0;
const A53: f64 = 64448.0 / 6561.0;
const A54: f64 = -212.0 / 729.0;
const A61: f64 = 9017.0 / 3168.0;
const A62: f64 = -355.0 / 33.0;
const A63: f64 = 46732.0 / 5247.0;
const A64: f64 = 49.0 / 176.0;
const A65: f64 = -5103.0 / 18656.0;
// 5th-order weights; also row 7 of the tableau (first same as last).
const B1: f64 = 35.0 / 384.0;
const B3: f64 = 500.0 / 1113.0;
const B4: f64 = 125.0 / 192.0;
const B5: f64 = -2187.0 / 6784.0;
const B6: f64 = 11.0 / 84.0;
// 5th minus embedded 4th-order weights.
const E1: f64 = 71.0 / 57600.0;
const E3: f64 = -71.0 / 16695.0;
const E4: f64 = 71.0 / 1920.0;
const E5: f64 = -17253.0 / 339200.0;
const E6: f64 = 22.0 / 525.0;
const E7: f64 = -1.0 / 40.0;
// Continuous extension (Hairer, Nørsett & Wanner, dopri5 `contd5`).
const D1: f64 = -12715105075.0 / 11282082432.0;
const D3: f64 = 87487479700.0 / 32700410799.0;
const D4: f64 = -10690763975.0 / 1880347072.0;
const D5: f64 = 701980252875.0 / 199316789632.0;
const D6: f64 = -1453857185.0 / 822651844.0;
const D7: f64 = 69997945.0 / 29380423.0;

struct Stages<const N: usize> {
    y_new: [f64; N],
    k_new: [f64; N],
    error: [f64; N],
    dense: [[f64; N]; 5],
}

fn attempt<const N: usize, S: OdeSystem<N>>(
    system: &S,
    t: f64,
    y: &[f64; N],
    k1: &[f64; N],
    h: f64,
) -> Stages<N> {
    let mut k2 = [0.0; N];
    let mut k3 = [0.0; N];
    let mut k4 = [0.0; N];
    let mut k5 = [0.0; N];
    let mut k6 = [0.0; N];
    let mut k7 = [0.0; N];
    system.derivative(t + C2 * h, &combine(y, h, [A21], [k1]), &mut k2);
    system.derivative(t + C3 * h, &combine(y, h, [A31, A32], [k1, &k2]), &mut k3);
    system.derivative(
        t + C4 * h,
        &combine(y, h, [A41, A42, A43], [k1, &k2, &k3]),
        &mut k4,
    );
    system.derivative(
        t + C5 * h,
        &combine(y, h, [A51, A52, A53, A54], [k1, &k2, &k3, &k4]),
        &mut k5,
    );
    system.derivative(
        t + h,
        &combine(y, h, [A61, A62, A63, A64, A65], [k1, &k2, &k3, &k4, &k5]),
        &mut k6,
    );
    let y_new = combine(y, h, [B1, B3, B4, B5, B6], [k1, &k3, &k4, &k5, &k6]);
    system.derivative(t + h, &y_new, &mut k7);
    let mut error = [0.0; N];
    let mut dense = [[0.0; N]; 5];
    for i in 0..N {
        error[i] =
            h * (E1 * k1[i] + E3 * k3[i] + E4 * k4[i] + E5 * k5[i] + E6 * k6[i] + E7 * k7[i]);
        let dy = y_new[i] - y[i];
        let bspl = h * k1[i] - dy;
        dense[0][i] = y[i];
        dense[1][i] = dy;
        dense[2][i] = bspl;
        dense[3][i] = dy - h * k7[i] - bspl;
        dense[4][i] =
            h * (D1 * k1[i] + D3 * k3[i] + D4 * k4[i] + D5 * k5[i] + D6 * k6[i] + D7 * k7[i]);
    }
    Stages {
        y_new,
        k_new: k7,
        error,
        dense,
    }
}

fn interpolate<const N: usize>(dense: &[[f64; N]; 5], theta: f64) -> [f64; N] {
    let theta1 = 1.0 - theta;
    let mut y = [0.0; N];
    for i in 0..N {
        y[i] = dense[0][i]
            + theta
                * (dense[1][i]
                    + theta1 * (dense[2][i] + theta * (dense[3][i] + theta1 * dense[4][i])));
    }
    y
}

/// One step of size `h` with the 5th-order solution, for order tests and
/// fixed-step use.
pub fn dopri5_fixed_step<const N: usize, S: OdeSystem<N>>(
    system: &S,
    t: f64,
    y: &[f64; N],
    h: f64,
) -> [f64; N] {
    let mut k1 = [0.0; N];
    system.derivative(t, y, &mut k1);
    attempt(system, t, y, &k1, h).y_new
}

const SAFETY: f64 = 0.9;
const BETA: f64 = 0.04;
const MIN_SHRINK: f64 = 0.2;
const MAX_GROWTH: f64 = 10.0;

pub(super) fn drive<const N: usize, S: OdeSystem<N>>(
    system: &S,
    t0: f64,
    y0: [f64; N],
    t_end: f64,
    options: &AdaptiveOptions,
    recorder: &mut Recorder<'_, N>,
) -> Result<IntegrationStats, OdeError> {
    let mut stats = IntegrationStats::default();
    if recorder.starts_outside() {
        return Ok(stats);
    }
    let tol = &options.tolerances;
    let mut t = t0;
    let mut y = y0;
    let (mut k1, mut h) = start(system, t, &y, 5.0, options, &mut stats);
    let mut err_old: f64 = 1e-4;
    let mut last_rejected = false;
    while t < t_end {
        h = bounded_step(t, h, t_end, options, &stats)?;
        let stages = attempt(system, t, &y, &k1, h);
        stats.evaluations += 6;
        let err = error_norm(&stages.error, &y, &stages.y_new, tol);
        if !err.is_finite() || stages.y_new.iter().any(|v| !v.is_finite()) {
            // Treat a blown-up trial step as a hard rejection.
            stats.rejected_steps += 1;
            last_rejected = true;
            h *= MIN_SHRINK;
            continue;
        }
        if err <= 1.0 {
            stats.accepted_steps += 1;
            let t_new = if h == t_end - t { t_end } else { t + h };
            let dense = stages.dense;
            let t_old = t;
            // The continuous extension costs no evaluations: the step is
            // searched on it directly.
            let stop = recorder.on_step(
                t_old,
                t_new,
                &stages.y_new,
                &mut |tq| interpolate(&dense, (tq - t_old) / h),
                None,
            );
            t = t_new;
            y = stages.y_new;
            k1 = stages.k_new;
            if stop {
                break;
            }
            let mut factor = SAFETY * err.max(1e-10).powf(-0.2 + 0.75 * BETA) * err_old.powf(BETA);
            factor = factor.clamp(MIN_SHRINK, if last_rejected { 1.0 } else { MAX_GROWTH });
            h = (h * factor).min(options.max_step);
            err_old = err.max(1e-4);
            last_rejected = false;
        } else {
            stats.rejected_steps += 1;
            last_rejected = true;
            h *= (SAFETY * err.powf(-0.2)).max(MIN_SHRINK);
        }
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ode::test_systems::ExpSin;

    fn global_error(steps: usize) -> f64 {
        let h = 2.0 / steps as f64;
        let mut y = [1.0];
        for i in 0..steps {
            y = dopri5_fixed_step(&ExpSin, i as f64 * h, &y, h);
        }
        (y[0] - 2f64.sin().exp()).abs()
    }

    #[test]
    fn dopri5_converges_at_fifth_order() {
        for n in [10, 20, 40] {
            let order = (global_error(n) / global_error(2 * n)).log2();
            assert!(
                (order - 5.0).abs() < 0.3,
                "observed order {order} at n = {n}"
            );
        }
    }

    #[test]
    fn dense_output_is_fourth_order_inside_the_step() {
        // Error at the step midpoint must shrink by ~2^5 per halving (the
        // local error of a 4th-order interpolant).
        let local = |h: f64| {
            let mut k1 = [0.0];
            ExpSin.derivative(0.3, &[0.3f64.sin().exp()], &mut k1);
            let s = attempt(&ExpSin, 0.3, &[0.3f64.sin().exp()], &k1, h);
            (interpolate(&s.dense, 0.5)[0] - (0.3 + 0.5 * h).sin().exp()).abs()
        };
        for h in [0.2, 0.1] {
            let order = (local(h) / local(h / 2.0)).log2();
            assert!(
                (order - 5.0).abs() < 0.5,
                "local interpolation order {order}"
            );
        }
    }
}
