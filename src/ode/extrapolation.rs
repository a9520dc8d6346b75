//! Gragg–Bulirsch–Stoer extrapolation with Deuflhard's step sequence and
//! work-per-step order control (Hairer, Nørsett & Wanner, Solving ODEs I,
//! §II.9, the ODEX scheme).
//!
//! Chosen over transcribing DOP853's tables: the method is defined by a
//! few lines of algebra rather than ~100 constants, and at the tight
//! tolerances it exists for (1e-10 and below) it reaches orders 12–16,
//! which no fixed pair does. Its interpolant is an extra extrapolation
//! step from the start of the accepted step, so event times and grid
//! output carry the full accuracy of the method.

use super::adaptive::{AdaptiveOptions, IntegrationStats, OdeError, Recorder, bounded_step, start};
use super::{OdeSystem, error_norm};

/// Largest number of tableau columns; column j (1-based) has order 2j.
const MAX_COLUMNS: usize = 10;
/// Deuflhard's sequence of midpoint substep counts.
const SEQUENCE: [usize; MAX_COLUMNS] = [2, 4, 6, 8, 10, 12, 14, 16, 18, 20];

/// Right-hand side evaluations to build columns `0..=j` (0-based).
const fn work(j: usize) -> f64 {
    let mut total = 1;
    let mut i = 0;
    while i <= j {
        total += SEQUENCE[i] - 1;
        i += 1;
    }
    total as f64
}

/// Gragg's modified midpoint rule over `h` with `n` (even) substeps.
fn midpoint<const N: usize, S: OdeSystem<N>>(
    system: &S,
    t: f64,
    y: &[f64; N],
    f0: &[f64; N],
    h: f64,
    n: usize,
) -> [f64; N] {
    let sub = h / n as f64;
    let mut previous = *y;
    let mut current = *y;
    for i in 0..N {
        current[i] += sub * f0[i];
    }
    let mut f = [0.0; N];
    for m in 1..n {
        system.derivative(t + m as f64 * sub, &current, &mut f);
        for i in 0..N {
            let next = previous[i] + 2.0 * sub * f[i];
            previous[i] = current[i];
            current[i] = next;
        }
    }
    current
}

/// The Aitken–Neville tableau for one macro step.
struct Tableau<const N: usize> {
    rows: [[[f64; N]; MAX_COLUMNS]; MAX_COLUMNS],
}

impl<const N: usize> Tableau<N> {
    fn new() -> Self {
        Self {
            rows: [[[0.0; N]; MAX_COLUMNS]; MAX_COLUMNS],
        }
    }

    /// Fills row `j` (0-based) and extrapolates it to the diagonal.
    fn fill_row<S: OdeSystem<N>>(
        &mut self,
        system: &S,
        t: f64,
        y: &[f64; N],
        f0: &[f64; N],
        h: f64,
        j: usize,
    ) {
        self.rows[j][0] = midpoint(system, t, y, f0, h, SEQUENCE[j]);
        for k in 1..=j {
            let ratio = SEQUENCE[j] as f64 / SEQUENCE[j - k] as f64;
            let denom = ratio * ratio - 1.0;
            for i in 0..N {
                let newer = self.rows[j][k - 1][i];
                let older = self.rows[j - 1][k - 1][i];
                self.rows[j][k][i] = newer + (newer - older) / denom;
            }
        }
    }

    fn diagonal(&self, j: usize) -> [f64; N] {
        self.rows[j][j]
    }

    /// Scaled difference between the two best values of row `j`.
    fn error(&self, j: usize, y: &[f64; N], tol: &super::Tolerances) -> f64 {
        let mut diff = [0.0; N];
        for i in 0..N {
            diff[i] = self.rows[j][j][i] - self.rows[j][j - 1][i];
        }
        error_norm(&diff, y, &self.rows[j][j], tol)
    }
}

/// One extrapolation step with a fixed number of columns (order
/// `2·columns`), for order tests and as the interpolant.
pub fn extrapolation_fixed_step<const N: usize, S: OdeSystem<N>>(
    system: &S,
    t: f64,
    y: &[f64; N],
    h: f64,
    columns: usize,
) -> [f64; N] {
    let columns = columns.clamp(1, MAX_COLUMNS);
    let mut f0 = [0.0; N];
    system.derivative(t, y, &mut f0);
    let mut tableau = Tableau::new();
    for j in 0..columns {
        tableau.fill_row(system, t, y, &f0, h, j);
    }
    tableau.diagonal(columns - 1)
}

/// The quintic through a step's start, middle and end, matching the
/// state and its derivative at each (Hermite interpolation on the nodes
/// 0, 0, 1/2, 1/2, 1, 1 of the step's fraction, in Newton form).
struct QuinticHermite<const N: usize> {
    t_old: f64,
    h: f64,
    coefficients: [[f64; N]; 6],
}

impl<const N: usize> QuinticHermite<N> {
    const NODES: [f64; 6] = [0.0, 0.0, 0.5, 0.5, 1.0, 1.0];

    /// From `(t_old, t_new)` and the state and derivative at the start,
    /// the middle and the end.
    fn new((t_old, t_new): (f64, f64), points: [([f64; N], [f64; N]); 3]) -> Self {
        let h = t_new - t_old;
        let z = Self::NODES;
        let mut coefficients = [[0.0; N]; 6];
        for i in 0..N {
            // Divided differences; a repeated node takes the derivative,
            // scaled to the step's fraction.
            let mut table = [0.0; 6];
            for (k, value) in table.iter_mut().enumerate() {
                *value = points[k / 2].0[i];
            }
            let mut previous = table;
            coefficients[0][i] = table[0];
            for order in 1..6 {
                for k in (order..6).rev() {
                    table[k] = if order == 1 && z[k] == z[k - 1] {
                        h * points[k / 2].1[i]
                    } else {
                        (previous[k] - previous[k - 1]) / (z[k] - z[k - order])
                    };
                }
                previous = table;
                coefficients[order][i] = table[order];
            }
        }
        Self {
            t_old,
            h,
            coefficients,
        }
    }

    fn at(&self, t: f64) -> [f64; N] {
        let theta = (t - self.t_old) / self.h;
        let mut y = self.coefficients[5];
        for order in (0..5).rev() {
            for i in 0..N {
                y[i] = y[i] * (theta - Self::NODES[order]) + self.coefficients[order][i];
            }
        }
        y
    }
}

/// Step factor from column `j`'s error, bounded as in ODEX.
fn step_factor(err: f64, j: usize) -> f64 {
    let exponent = 1.0 / (2 * j + 1) as f64;
    (0.94 * (0.65 / err.max(1e-300)).powf(exponent)).clamp(0.02, 4.0)
}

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
    // Target column (0-based) from the tolerance, as ODEX starts.
    let digits = -(tol.rtol.max(1e-16)).log10();
    let mut k = ((0.6 * digits + 0.5).floor() as usize).clamp(2, MAX_COLUMNS - 2);
    let mut t = t0;
    let mut y = y0;
    let (mut f0, mut h) = start(system, t, &y, (2 * k + 1) as f64, options, &mut stats);
    let mut tableau = Tableau::new();
    let mut last_rejected = false;
    while t < t_end {
        h = bounded_step(t, h, t_end, options, &stats)?;
        let mut errors = [f64::INFINITY; MAX_COLUMNS];
        let mut accepted_column = None;
        for j in 0..=k {
            tableau.fill_row(system, t, &y, &f0, h, j);
            stats.evaluations += SEQUENCE[j] - 1;
            if j >= 1 {
                errors[j] = tableau.error(j, &y, tol);
            }
        }
        let finite = tableau.diagonal(k).iter().all(|v| v.is_finite()) && errors[k].is_finite();
        if finite && errors[k] <= 1.0 {
            accepted_column = Some(k);
        } else if finite && k + 1 < MAX_COLUMNS && errors[k] < 4.0f64.powi(2) {
            // Close to converging: one more column is cheaper than a retry.
            tableau.fill_row(system, t, &y, &f0, h, k + 1);
            stats.evaluations += SEQUENCE[k + 1] - 1;
            errors[k + 1] = tableau.error(k + 1, &y, tol);
            if errors[k + 1] <= 1.0 {
                accepted_column = Some(k + 1);
            }
        }
        let Some(used) = accepted_column else {
            stats.rejected_steps += 1;
            last_rejected = true;
            h *= if errors[k].is_finite() {
                step_factor(errors[k], k).min(0.9)
            } else {
                0.1
            };
            continue;
        };
        stats.accepted_steps += 1;
        let y_new = tableau.diagonal(used);
        let t_new = if h == t_end - t { t_end } else { t + h };
        let (t_old, y_old, f_old) = (t, y, f0);
        let mut interpolate = |tq: f64| {
            let s = tq - t_old;
            if s <= 0.0 {
                return y_old;
            }
            let mut sub = Tableau::new();
            for j in 0..=used {
                sub.fill_row(system, t_old, &y_old, &f_old, s, j);
            }
            sub.diagonal(used)
        };
        let mut f_new = [0.0; N];
        system.derivative(t_new, &y_new, &mut f_new);
        stats.evaluations += 1;
        // The interpolant costs as much as the step; the step is searched
        // for an event on a quintic through its ends and middle instead.
        let scan = recorder.has_event().then(|| {
            let t_mid = t_old + 0.5 * (t_new - t_old);
            let y_mid = interpolate(t_mid);
            let mut f_mid = [0.0; N];
            system.derivative(t_mid, &y_mid, &mut f_mid);
            stats.evaluations += work(used) as usize + 1;
            QuinticHermite::new(
                (t_old, t_new),
                [(y_old, f_old), (y_mid, f_mid), (y_new, f_new)],
            )
        });
        let mut scan_at = scan.as_ref().map(|q| |tq: f64| q.at(tq));
        let stop = recorder.on_step(
            t_old,
            t_new,
            &y_new,
            &mut interpolate,
            scan_at
                .as_mut()
                .map(|at| at as &mut dyn FnMut(f64) -> [f64; N]),
        );
        t = t_new;
        y = y_new;
        f0 = f_new;
        if stop {
            break;
        }
        // Work per unit step for the neighbouring orders decides the next.
        let h_k = h * step_factor(errors[k], k);
        let h_lower = h * step_factor(errors[k - 1], k - 1);
        let work_k = work(k) / h_k;
        let work_lower = work(k - 1) / h_lower;
        let (mut k_next, mut h_next) = (k, h_k);
        if k > 2 && work_lower < 0.9 * work_k {
            k_next = k - 1;
            h_next = h_lower;
        } else if !last_rejected && k + 2 < MAX_COLUMNS && work_k < 0.9 * work_lower {
            k_next = k + 1;
            h_next = h_k * work(k + 1) / work(k);
        }
        if last_rejected {
            h_next = h_next.min(h);
        }
        k = k_next;
        h = h_next.min(options.max_step);
        last_rejected = false;
    }
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ode::test_systems::ExpSin;

    fn global_error(steps: usize, columns: usize) -> f64 {
        let h = 2.0 / steps as f64;
        let mut y = [1.0];
        for i in 0..steps {
            y = extrapolation_fixed_step(&ExpSin, i as f64 * h, &y, h, columns);
        }
        (y[0] - 2f64.sin().exp()).abs()
    }

    #[test]
    fn extrapolation_has_order_twice_its_columns() {
        for columns in [1, 2, 3, 4] {
            let expected = 2.0 * columns as f64;
            let base = match columns {
                1 | 2 => 16,
                _ => 4,
            };
            let order = (global_error(base, columns) / global_error(2 * base, columns)).log2();
            assert!(
                (order - expected).abs() < 0.5,
                "{columns} columns: observed order {order}, expected {expected}"
            );
        }
    }

    #[test]
    fn the_quintic_scan_reproduces_a_quintic_and_approximates_exp_sin() {
        // Exact on a polynomial of degree 5 (its derivative 5 t^4 + 1).
        let y = |t: f64| [t.powi(5) + t];
        let f = |t: f64| [5.0 * t.powi(4) + 1.0];
        let (a, b) = (0.3, 0.8);
        let m = 0.5 * (a + b);
        let q = QuinticHermite::new((a, b), [(y(a), f(a)), (y(m), f(m)), (y(b), f(b))]);
        for k in 0..=10 {
            let t = a + (b - a) * k as f64 / 10.0;
            assert!((q.at(t)[0] - y(t)[0]).abs() < 1e-14, "at {t}");
        }
        // Sixth order on exp(sin t): halving the step divides the error
        // inside it by about 2^6.
        let error = |h: f64| {
            let y = |t: f64| [t.sin().exp()];
            let f = |t: f64| [t.cos() * t.sin().exp()];
            let (a, b) = (0.3, 0.3 + h);
            let m = 0.5 * (a + b);
            let q = QuinticHermite::new((a, b), [(y(a), f(a)), (y(m), f(m)), (y(b), f(b))]);
            (q.at(a + 0.3 * h)[0] - y(a + 0.3 * h)[0]).abs()
        };
        let order = (error(0.4) / error(0.2)).log2();
        assert!((order - 6.0).abs() < 0.5, "observed order {order}");
    }

    #[test]
    fn work_counts_evaluations() {
        assert_eq!(work(0), 2.0);
        assert_eq!(work(2), 1.0 + 1.0 + 3.0 + 5.0);
    }
}
