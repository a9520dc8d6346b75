//! The real-time stepper: classical RK4 on the sample clock.

use super::{OdeSystem, combine};

/// Advances `y` from `t` to `t + h` in place with classical RK4.
///
/// Everything lives on the stack, so the loop thread can call this every
/// sample without touching the allocator.
#[inline]
pub fn rk4_step<const N: usize, S: OdeSystem<N>>(system: &S, t: f64, y: &mut [f64; N], h: f64) {
    let mut k1 = [0.0; N];
    let mut k2 = [0.0; N];
    let mut k3 = [0.0; N];
    let mut k4 = [0.0; N];
    system.derivative(t, y, &mut k1);
    system.derivative(t + 0.5 * h, &combine(y, h, [0.5], [&k1]), &mut k2);
    system.derivative(t + 0.5 * h, &combine(y, h, [0.5], [&k2]), &mut k3);
    system.derivative(t + h, &combine(y, h, [1.0], [&k3]), &mut k4);
    *y = combine(
        y,
        h,
        [1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0],
        [&k1, &k2, &k3, &k4],
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ode::test_systems::ExpSin;

    fn global_error(steps: usize) -> f64 {
        let t_end = 2.0;
        let h = t_end / steps as f64;
        let mut y = [1.0];
        for i in 0..steps {
            rk4_step(&ExpSin, i as f64 * h, &mut y, h);
        }
        (y[0] - t_end.sin().exp()).abs()
    }

    #[test]
    fn rk4_converges_at_fourth_order() {
        // Halving h must divide the global error by 2^4 = 16.
        let ratios: Vec<f64> = [20, 40, 80]
            .iter()
            .map(|&n| global_error(n) / global_error(2 * n))
            .collect();
        for r in &ratios {
            assert!((r.log2() - 4.0).abs() < 0.15, "observed order {}", r.log2());
        }
    }
}
