//! The adaptive driver shared by both offline methods: options, output
//! sampling, event location and the result type.

use super::OdeSystem;

/// Which adaptive method `integrate` uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// Dormand–Prince 5(4) with its 4th-order continuous extension.
    Dopri5,
    /// Gragg–Bulirsch–Stoer extrapolation with order and step control.
    Extrapolation,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tolerances {
    pub rtol: f64,
    pub atol: f64,
}

#[derive(Clone, Copy, Debug)]
pub struct AdaptiveOptions {
    pub method: Method,
    pub tolerances: Tolerances,
    /// Upper bound on the step; `f64::INFINITY` for none.
    pub max_step: f64,
    /// First step to try; `None` picks one from the local scale of `f`.
    pub initial_step: Option<f64>,
    pub max_steps: usize,
}

impl AdaptiveOptions {
    pub fn new(method: Method, rtol: f64, atol: f64) -> Self {
        Self {
            method,
            tolerances: Tolerances { rtol, atol },
            max_step: f64::INFINITY,
            initial_step: None,
            max_steps: 10_000_000,
        }
    }
}

/// Which states the trajectory keeps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Output {
    /// Every accepted step.
    Steps,
    /// A uniform grid `t0 + i·dt`, interpolated, plus the final point.
    Every(f64),
    /// Only the start and the final point.
    EndOnly,
}

/// A stop condition: integration ends where it first crosses from
/// positive to zero or negative, even where it returns to positive
/// within the same step, located to round-off by root finding on the
/// method's interpolant.
pub type EventFn<'a, const N: usize> = &'a dyn Fn(f64, &[f64; N]) -> f64;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StopReason {
    ReachedEnd,
    Event,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct IntegrationStats {
    pub accepted_steps: usize,
    pub rejected_steps: usize,
    pub evaluations: usize,
}

#[derive(Clone, Debug)]
pub struct Trajectory<const N: usize> {
    pub times: Vec<f64>,
    pub states: Vec<[f64; N]>,
    pub stop: StopReason,
    pub stats: IntegrationStats,
}

impl<const N: usize> Trajectory<N> {
    pub fn final_time(&self) -> f64 {
        *self
            .times
            .last()
            .expect("a trajectory always holds its start")
    }
    pub fn final_state(&self) -> [f64; N] {
        *self
            .states
            .last()
            .expect("a trajectory always holds its start")
    }
}

#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum OdeError {
    #[error("step size {h:e} s underflowed at t = {t} s (the solution is probably singular there)")]
    StepTooSmall { t: f64, h: f64 },
    #[error("gave up after {steps} steps at t = {t} s")]
    TooManySteps { t: f64, steps: usize },
    #[error("the state became non-finite at t = {t} s")]
    NonFinite { t: f64 },
    #[error(
        "invalid interval: t0 = {t0}, t_end = {t_end} (t_end must be after t0 and both finite)"
    )]
    InvalidInterval { t0: f64, t_end: f64 },
    #[error(
        "invalid tolerances rtol = {rtol:e}, atol = {atol:e}: both must be positive and finite"
    )]
    InvalidTolerances { rtol: f64, atol: f64 },
}

/// Integrates `system` from `(t0, y0)` to `t_end`, or to the first event.
pub fn integrate<const N: usize, S: OdeSystem<N>>(
    system: &S,
    t0: f64,
    y0: [f64; N],
    t_end: f64,
    options: &AdaptiveOptions,
    output: Output,
    event: Option<EventFn<'_, N>>,
) -> Result<Trajectory<N>, OdeError> {
    if !(t0.is_finite() && t_end.is_finite() && t_end > t0) {
        return Err(OdeError::InvalidInterval { t0, t_end });
    }
    let Tolerances { rtol, atol } = options.tolerances;
    if !(rtol > 0.0 && atol > 0.0 && rtol.is_finite() && atol.is_finite()) {
        return Err(OdeError::InvalidTolerances { rtol, atol });
    }
    if y0.iter().any(|v| !v.is_finite()) {
        return Err(OdeError::NonFinite { t: t0 });
    }
    let mut recorder = Recorder::new(t0, y0, output, event);
    let stats = match options.method {
        Method::Dopri5 => super::dopri5::drive(system, t0, y0, t_end, options, &mut recorder)?,
        Method::Extrapolation => {
            super::extrapolation::drive(system, t0, y0, t_end, options, &mut recorder)?
        }
    };
    Ok(recorder.finish(stats))
}

/// What a driver reports after each accepted step, so that output
/// sampling and event location are written once for both methods.
pub(super) struct Recorder<'a, const N: usize> {
    output: Output,
    event: Option<EventFn<'a, N>>,
    t0: f64,
    next_grid_index: u64,
    event_value: f64,
    times: Vec<f64>,
    states: Vec<[f64; N]>,
    last: (f64, [f64; N]),
    stopped_by_event: bool,
}

impl<'a, const N: usize> Recorder<'a, N> {
    fn new(t0: f64, y0: [f64; N], output: Output, event: Option<EventFn<'a, N>>) -> Self {
        let event_value = event.map_or(1.0, |g| g(t0, &y0));
        Self {
            output,
            event,
            t0,
            next_grid_index: 1,
            event_value,
            times: vec![t0],
            states: vec![y0],
            last: (t0, y0),
            stopped_by_event: false,
        }
    }

    /// Whether the start already violates the event condition.
    pub(super) fn starts_outside(&self) -> bool {
        self.event.is_some() && self.event_value <= 0.0
    }

    /// Whether there is an event to look for (a driver builds a scan
    /// interpolant only then).
    pub(super) fn has_event(&self) -> bool {
        self.event.is_some()
    }

    /// Records the step `t_old → t_new`. `interpolate(t)` gives the state
    /// at any `t` in the step; `scan`, if given, a cheaper approximation
    /// of it that the step is searched for an event on, each bracket it
    /// finds then checked on `interpolate`. Returns `true` when an event
    /// stops the run.
    pub(super) fn on_step(
        &mut self,
        t_old: f64,
        t_new: f64,
        y_new: &[f64; N],
        interpolate: &mut dyn FnMut(f64) -> [f64; N],
        scan: Option<&mut dyn FnMut(f64) -> [f64; N]>,
    ) -> bool {
        let mut t_stop = t_new;
        let mut y_stop = *y_new;
        if let Some(g) = self.event {
            let g_new = g(t_new, y_new);
            if self.event_value > 0.0 {
                let mut on_interpolant = |t: f64| g(t, &interpolate(t));
                let bracket = match scan {
                    None => first_crossing(
                        &mut on_interpolant,
                        (t_old, self.event_value),
                        (t_new, g_new),
                    ),
                    Some(scan) => checked_crossing(
                        &mut |t| g(t, &scan(t)),
                        &mut on_interpolant,
                        (t_old, self.event_value),
                        (t_new, g_new),
                    ),
                };
                if let Some(((a, ga), (b, gb))) = bracket {
                    t_stop = locate_root(&mut on_interpolant, a, b, ga, gb);
                    y_stop = if t_stop == t_new {
                        *y_new
                    } else {
                        interpolate(t_stop)
                    };
                    self.stopped_by_event = true;
                }
            }
            self.event_value = g_new;
        }
        match self.output {
            Output::Steps => {
                self.times.push(t_stop);
                self.states.push(y_stop);
            }
            Output::Every(dt) => loop {
                let t_grid = self.t0 + self.next_grid_index as f64 * dt;
                if t_grid > t_stop {
                    break;
                }
                let y = if t_grid == t_new {
                    *y_new
                } else {
                    interpolate(t_grid)
                };
                self.times.push(t_grid);
                self.states.push(y);
                self.next_grid_index += 1;
            },
            Output::EndOnly => {}
        }
        self.last = (t_stop, y_stop);
        self.stopped_by_event
    }

    fn finish(mut self, stats: IntegrationStats) -> Trajectory<N> {
        let (t, y) = self.last;
        if self.times.last() != Some(&t) {
            self.times.push(t);
            self.states.push(y);
        }
        let stop = if self.stopped_by_event || self.starts_outside() {
            StopReason::Event
        } else {
            StopReason::ReachedEnd
        };
        Trajectory {
            times: self.times,
            states: self.states,
            stop,
            stats,
        }
    }
}

/// Sub-intervals of each step at which the event function is sampled on
/// the step's interpolant. A step's ends alone miss an exit and return
/// inside one step: at tight tolerances an extrapolation step spans
/// 5 ms, a tenth of a wing beat, and the envelope's margin dips and
/// recovers within one.
const EVENT_SCAN_INTERVALS: usize = 8;

/// The first bracket `g(a) > 0 >= g(b)` inside the step from `start` to
/// `end` (each a time and the event function's value there), or `None`
/// if the event function stays positive. The step is sampled at
/// [`EVENT_SCAN_INTERVALS`]; where three samples show a dip, the vertex
/// of the parabola through them is checked too, when the parabola says
/// the dip reaches zero between the samples.
fn first_crossing(
    g: &mut dyn FnMut(f64) -> f64,
    start: (f64, f64),
    end: (f64, f64),
) -> Option<((f64, f64), (f64, f64))> {
    const N: usize = EVENT_SCAN_INTERVALS;
    let (t_old, t_new) = (start.0, end.0);
    let mut times = [0.0; N + 1];
    let mut values = [0.0; N + 1];
    (times[0], values[0]) = start;
    (times[N], values[N]) = end;
    for i in 1..N {
        times[i] = t_old + (t_new - t_old) * i as f64 / N as f64;
        values[i] = g(times[i]);
    }
    for j in 1..=N {
        // A dip whose bottom lies in (times[j-1], times[j]): from the
        // parabolas centred on either end of the sub-interval.
        for centre in [j - 1, j] {
            if centre == 0 || centre == N {
                continue;
            }
            let Some(t_vertex) = dip_below_zero(&times, &values, centre)
                .filter(|t| *t > times[j - 1] && *t < times[j])
            else {
                continue;
            };
            let g_vertex = g(t_vertex);
            if g_vertex <= 0.0 {
                return Some(((times[j - 1], values[j - 1]), (t_vertex, g_vertex)));
            }
        }
        if values[j] <= 0.0 {
            return Some(((times[j - 1], values[j - 1]), (times[j], values[j])));
        }
    }
    None
}

/// [`first_crossing`] on an approximation `scan` of the event function,
/// each bracket it finds checked on the event function `exact`: one that
/// does not hold there is stepped past, up to a few times.
fn checked_crossing(
    scan: &mut dyn FnMut(f64) -> f64,
    exact: &mut dyn FnMut(f64) -> f64,
    start: (f64, f64),
    end: (f64, f64),
) -> Option<((f64, f64), (f64, f64))> {
    // `from` is always a point where the exact event function is positive.
    let mut from = start;
    for _ in 0..4 {
        let ((a, _), (b, _)) = first_crossing(scan, from, end)?;
        let g_b = if b == end.0 { end.1 } else { exact(b) };
        if g_b > 0.0 {
            if b == end.0 {
                return None;
            }
            from = (b, g_b);
            continue;
        }
        let g_a = if a == from.0 { from.1 } else { exact(a) };
        return Some(if g_a > 0.0 {
            ((a, g_a), (b, g_b))
        } else {
            (from, (b, g_b))
        });
    }
    None
}

/// The vertex of the parabola through samples `centre - 1`, `centre`,
/// `centre + 1`, when the middle one is the lowest and the parabola goes
/// to zero or below there.
fn dip_below_zero(times: &[f64], values: &[f64], centre: usize) -> Option<f64> {
    let (t0, t1, t2) = (times[centre - 1], times[centre], times[centre + 1]);
    let (g0, g1, g2) = (values[centre - 1], values[centre], values[centre + 1]);
    if !(g1 < g0 && g1 <= g2) {
        return None;
    }
    // Divided differences: g(t) = g0 + d01 (t - t0) + d012 (t - t0)(t - t1).
    let d01 = (g1 - g0) / (t1 - t0);
    let d12 = (g2 - g1) / (t2 - t1);
    let d012 = (d12 - d01) / (t2 - t0);
    if d012 <= 0.0 {
        return None;
    }
    let t_vertex = 0.5 * (t0 + t1) - d01 / (2.0 * d012);
    let g_vertex = g0 + d01 * (t_vertex - t0) + d012 * (t_vertex - t0) * (t_vertex - t1);
    (g_vertex <= 0.0).then_some(t_vertex)
}

/// Illinois (modified regula falsi) on a bracket `g(a) > 0 >= g(b)`.
/// Converges superlinearly and never leaves the bracket; returns the
/// first point at or past the crossing to within round-off.
fn locate_root(
    g: &mut dyn FnMut(f64) -> f64,
    mut a: f64,
    mut b: f64,
    mut ga: f64,
    mut gb: f64,
) -> f64 {
    let mut side = 0i8;
    for _ in 0..200 {
        if (b - a) <= 4.0 * f64::EPSILON * b.abs().max(a.abs()).max(1e-300) {
            break;
        }
        let mut c = b - gb * (b - a) / (gb - ga);
        if !(c > a && c < b) {
            c = 0.5 * (a + b);
        }
        let gc = g(c);
        if gc > 0.0 {
            a = c;
            ga = gc;
            if side == 1 {
                gb *= 0.5;
            }
            side = 1;
        } else {
            b = c;
            gb = gc;
            if side == -1 {
                ga *= 0.5;
            }
            side = -1;
        }
    }
    b
}

/// The derivative at the start and the first step to try, counting the
/// evaluations both cost.
pub(super) fn start<const N: usize, S: OdeSystem<N>>(
    system: &S,
    t0: f64,
    y0: &[f64; N],
    order: f64,
    options: &AdaptiveOptions,
    stats: &mut IntegrationStats,
) -> ([f64; N], f64) {
    let mut f0 = [0.0; N];
    system.derivative(t0, y0, &mut f0);
    stats.evaluations += 1;
    let h = match options.initial_step {
        Some(h) => h,
        None => {
            stats.evaluations += 1;
            initial_step(system, t0, y0, &f0, order, options)
        }
    };
    (f0, h.min(options.max_step))
}

/// Checks the step budget and step underflow, and stretches or trims the
/// step to land exactly on `t_end`.
pub(super) fn bounded_step(
    t: f64,
    h: f64,
    t_end: f64,
    options: &AdaptiveOptions,
    stats: &IntegrationStats,
) -> Result<f64, OdeError> {
    if stats.accepted_steps + stats.rejected_steps >= options.max_steps {
        return Err(OdeError::TooManySteps {
            t,
            steps: options.max_steps,
        });
    }
    let h = if t + 1.01 * h >= t_end { t_end - t } else { h };
    if h <= 16.0 * f64::EPSILON * t.abs().max(1e-3) {
        return Err(OdeError::StepTooSmall { t, h });
    }
    Ok(h)
}

/// Hairer's starting step (Solving ODEs I, II.4): a step whose explicit
/// Euler error estimate is about 1% of the tolerance.
fn initial_step<const N: usize, S: OdeSystem<N>>(
    system: &S,
    t0: f64,
    y0: &[f64; N],
    f0: &[f64; N],
    order: f64,
    options: &AdaptiveOptions,
) -> f64 {
    let Tolerances { rtol, atol } = options.tolerances;
    let norm = |v: &[f64; N]| {
        let mut s = 0.0;
        for i in 0..N {
            let r = v[i] / (atol + rtol * y0[i].abs());
            s += r * r;
        }
        (s / N as f64).sqrt()
    };
    let d0 = norm(y0);
    let d1 = norm(f0);
    let mut h0 = if d0 < 1e-10 || d1 < 1e-10 {
        1e-6
    } else {
        0.01 * d0 / d1
    };
    h0 = h0.min(options.max_step);
    let mut y1 = *y0;
    for i in 0..N {
        y1[i] += h0 * f0[i];
    }
    let mut f1 = [0.0; N];
    system.derivative(t0 + h0, &y1, &mut f1);
    let mut diff = [0.0; N];
    for i in 0..N {
        diff[i] = f1[i] - f0[i];
    }
    let d2 = norm(&diff) / h0;
    let d = d1.max(d2);
    let h1 = if d <= 1e-15 {
        (h0 * 1e-3).max(1e-6)
    } else {
        (0.01 / d).powf(1.0 / order)
    };
    (100.0 * h0).min(h1).min(options.max_step)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ode::test_systems::{ExpSin, HarmonicOscillator};

    const METHODS: [Method; 2] = [Method::Dopri5, Method::Extrapolation];

    #[test]
    fn both_methods_meet_tolerance_on_analytic_solutions() {
        for method in METHODS {
            for rtol in [1e-6, 1e-9, 1e-12] {
                let opts = AdaptiveOptions::new(method, rtol, rtol * 1e-2);
                let traj =
                    integrate(&ExpSin, 0.0, [1.0], 10.0, &opts, Output::EndOnly, None).unwrap();
                let err = (traj.final_state()[0] - 10f64.sin().exp()).abs();
                // Global error over 10 s may exceed the local tolerance by a
                // modest factor, never by orders of magnitude.
                assert!(err < 50.0 * rtol, "{method:?} rtol {rtol:e}: error {err:e}");
            }
        }
    }

    #[test]
    fn grid_output_is_interpolated_accurately() {
        for method in METHODS {
            let opts = AdaptiveOptions::new(method, 1e-10, 1e-12);
            let traj = integrate(
                &HarmonicOscillator,
                0.0,
                [1.0, 0.0],
                6.0,
                &opts,
                Output::Every(0.01),
                None,
            )
            .unwrap();
            assert_eq!(traj.times.len(), 601);
            for (t, y) in traj.times.iter().zip(&traj.states) {
                assert!(
                    (y[0] - t.cos()).abs() < 1e-8,
                    "{method:?} at t={t}: {}",
                    y[0]
                );
                assert!(
                    (y[1] + t.sin()).abs() < 1e-8,
                    "{method:?} at t={t}: {}",
                    y[1]
                );
            }
        }
    }

    /// `cos t` from 0 for up to 10 s, every step kept, until `event`.
    fn oscillator_until(method: Method, rtol: f64, event: EventFn<'_, 2>) -> Trajectory<2> {
        let opts = AdaptiveOptions::new(method, rtol, rtol * 1e-2);
        integrate(
            &HarmonicOscillator,
            0.0,
            [1.0, 0.0],
            10.0,
            &opts,
            Output::Steps,
            Some(event),
        )
        .unwrap()
    }

    #[test]
    fn event_is_located_to_round_off() {
        // cos t first reaches 0.5 at t = pi/3.
        let event = |_t: f64, y: &[f64; 2]| y[0] - 0.5;
        for method in METHODS {
            let traj = oscillator_until(method, 1e-11, &event);
            assert_eq!(traj.stop, StopReason::Event);
            let t_hit = traj.final_time();
            assert!(
                (t_hit - std::f64::consts::FRAC_PI_3).abs() < 1e-9,
                "{method:?}: {t_hit}"
            );
            assert!(traj.times.windows(2).all(|w| w[1] > w[0]));
        }
    }

    #[test]
    fn an_exit_and_return_inside_one_step_is_found() {
        // cos t dips below -0.999 for 0.09 s about t = pi, far shorter
        // than the steps either method takes on this system at rtol 1e-10;
        // the state is outside first at pi - acos(0.999).
        let depth: f64 = 0.999;
        let event = move |_t: f64, y: &[f64; 2]| y[0] + depth;
        let exit = std::f64::consts::PI - depth.acos();
        for method in METHODS {
            let traj = oscillator_until(method, 1e-10, &event);
            assert_eq!(traj.stop, StopReason::Event, "{method:?}");
            let step = traj.times[traj.times.len() - 1] - traj.times[traj.times.len() - 2];
            assert!(
                (traj.final_time() - exit).abs() < 1e-9,
                "{method:?}: {} vs {exit} (last step {step} s)",
                traj.final_time()
            );
        }
    }

    #[test]
    fn a_dip_between_samples_is_bracketed_from_the_parabola() {
        // (t - 0.53)^2 - 1e-4 is positive at every sample of [0, 1] and
        // first zero at 0.52; the parabola through the samples about its
        // bottom is the function itself.
        let mut calls = 0;
        let mut g = |t: f64| {
            calls += 1;
            (t - 0.53).powi(2) - 1e-4
        };
        let (start, end) = ((0.0, g(0.0)), (1.0, g(1.0)));
        let ((a, ga), (b, gb)) = first_crossing(&mut g, start, end).expect("a crossing");
        assert!(ga > 0.0 && gb <= 0.0 && a < b);
        let t = locate_root(&mut g, a, b, ga, gb);
        assert!((t - 0.52).abs() < 1e-12, "{t}");
        // A function that stays positive has no crossing.
        let mut positive = |t: f64| (t - 0.53).powi(2) + 1e-4;
        let (start, end) = ((0.0, positive(0.0)), (1.0, positive(1.0)));
        assert_eq!(first_crossing(&mut positive, start, end), None);
    }

    #[test]
    fn bad_arguments_are_errors_not_panics() {
        let opts = AdaptiveOptions::new(Method::Dopri5, 1e-6, 1e-9);
        assert!(matches!(
            integrate(&ExpSin, 1.0, [1.0], 0.0, &opts, Output::EndOnly, None),
            Err(OdeError::InvalidInterval { .. })
        ));
        assert!(matches!(
            integrate(&ExpSin, 0.0, [f64::NAN], 1.0, &opts, Output::EndOnly, None),
            Err(OdeError::NonFinite { .. })
        ));
        let bad = AdaptiveOptions::new(Method::Dopri5, -1.0, 1e-9);
        assert!(matches!(
            integrate(&ExpSin, 0.0, [1.0], 1.0, &bad, Output::EndOnly, None),
            Err(OdeError::InvalidTolerances { .. })
        ));
    }

    /// `y' = y^2` from `y(0) = 1` blows up at t = 1.
    struct BlowUp;
    impl OdeSystem<1> for BlowUp {
        fn derivative(&self, _t: f64, y: &[f64; 1], d: &mut [f64; 1]) {
            d[0] = y[0] * y[0];
        }
    }

    #[test]
    fn a_singularity_ends_in_an_error() {
        for method in METHODS {
            let opts = AdaptiveOptions::new(method, 1e-8, 1e-10);
            let r = integrate(&BlowUp, 0.0, [1.0], 2.0, &opts, Output::EndOnly, None);
            assert!(
                r.is_err(),
                "{method:?} integrated through a singularity: {r:?}"
            );
        }
    }
}
