//! Bias-jump detection: a step in a balance channel's offset (a knock, a
//! cable, a thermal shift) reads as a step in the insect's force, and the
//! integrator cannot tell the two apart. The insect's force under a steady
//! flow is steady on average over whole wing beats, so the monitor
//! compares the mean force over windows of whole beats, taken while the
//! flow the insect gets (the stages' and the fan's, not the commands) and
//! the flight state stay the same. Each such window is compared with the
//! steady one two back (at the same flow: a trial's windows in between are
//! skipped), so a step anywhere in the window between, or during a trial,
//! is seen whole; a change far outside the scatter it has learned
//! that persists into the next window is flagged. A warning, never a
//! stop: the experimenter decides.

use super::FlightStatus;
use crate::model::LongitudinalForces;

/// Samples of a window: at least this long, then closed at the next wing
/// beat's start (or at twice it, without beats).
const WINDOW_S: f64 = 0.25;
/// A step counts at this many times the mean change over two windows
/// (about six standard deviations for a normal scatter).
const THRESHOLD: f64 = 8.0;
/// Smallest step that counts, N (and N m for the moment, times 0.02 m):
/// about 3% of a locust's lift. Below it, an insect's own slow changes of
/// force (seed §4.4's drifting c_0 terms) are as likely: across the 3 s
/// between the rests of a fully coupled closed loop on `sim.toml`, the
/// mock locust's drift gave one false alarm of 0.34 mN in 300 s at a
/// floor of 0.3 mN, none at 0.5 mN.
const FLOOR_N: f64 = 5e-4;
/// Windows further apart than this are not compared, s: the insect's own
/// force level drifts over longer times. A fully coupled closed loop on
/// realistic stages rests for 0.5 s every 3.4 s (a trial of 0.3 s, the
/// return, the rest), so its steady windows are up to about 3.5 s apart;
/// at 2 s they were never compared and a step went unseen.
const MAX_SPAN_S: f64 = 4.0;
/// Pairs of steady windows learned from before steps are judged.
const LEARNING_PAIRS: u32 = 6;
/// The flow may move this much inside a steady window: rad, m/s.
const STEADY_ALPHA: f64 = 2e-3;
const STEADY_SPEED: f64 = 5e-3;
/// Lever arm turning a moment into a force on the same scale, m.
const MOMENT_ARM: f64 = 0.02;

/// A suspected bias jump: the channel (0 X, 1 Z, 2 M) and the step, N or
/// N m, between the window means.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BiasJump {
    pub channel: u8,
    pub step: f64,
}

#[derive(Clone, Copy, Debug)]
struct Window {
    sum: [f64; 3],
    samples: u64,
    /// Ranges of the flow angle (rad) and speed (m/s) the insect got.
    alpha: (f64, f64),
    speed: (f64, f64),
    flying: bool,
    /// The flight state changed inside it.
    mixed: bool,
    /// The monitor's sample count when it closed.
    closed_at: u64,
}

impl Window {
    fn new((alpha, speed): (f64, f64), flying: bool) -> Self {
        Self {
            sum: [0.0; 3],
            samples: 0,
            alpha: (alpha, alpha),
            speed: (speed, speed),
            flying,
            mixed: false,
            closed_at: 0,
        }
    }

    fn add(&mut self, forces: &LongitudinalForces, (alpha, speed): (f64, f64), flying: bool) {
        self.sum[0] += forces.x;
        self.sum[1] += forces.z;
        self.sum[2] += forces.m;
        self.samples += 1;
        self.alpha = (self.alpha.0.min(alpha), self.alpha.1.max(alpha));
        self.speed = (self.speed.0.min(speed), self.speed.1.max(speed));
        self.mixed |= self.flying != flying;
    }

    fn mean(&self) -> [f64; 3] {
        let n = self.samples.max(1) as f64;
        [self.sum[0] / n, self.sum[1] / n, self.sum[2] / n]
    }

    fn steady(&self) -> bool {
        !self.mixed
            && self.alpha.1 - self.alpha.0 <= STEADY_ALPHA
            && self.speed.1 - self.speed.0 <= STEADY_SPEED
    }

    /// Same flow and flight state as `other` (both steady): their means
    /// are comparable.
    fn matches(&self, other: &Self) -> bool {
        self.flying == other.flying
            && (self.alpha.0 - other.alpha.0).abs() <= STEADY_ALPHA
            && (self.speed.0 - other.speed.0).abs() <= STEADY_SPEED
    }
}

#[derive(Clone, Debug)]
pub struct BiasMonitor {
    min_samples: u64,
    max_span: u64,
    samples: u64,
    current: Option<Window>,
    /// The last two steady windows, newest first: a trial between them
    /// (its windows unsteady) does not part them, so a step during a
    /// trial shows between the rests before and after it.
    previous: [Option<Window>; 2],
    /// A step seen between the last two windows, awaiting confirmation by
    /// the next: the level before it, and the channel's step.
    suspect: Option<([f64; 3], BiasJump)>,
    /// Mean |change| of each channel's window mean between steady pairs.
    scale: [f64; 3],
    pairs: u32,
}

impl BiasMonitor {
    pub fn new(sample_rate_hz: u32) -> Self {
        Self {
            min_samples: (WINDOW_S * f64::from(sample_rate_hz.max(1))) as u64,
            max_span: (MAX_SPAN_S * f64::from(sample_rate_hz.max(1))) as u64,
            samples: 0,
            current: None,
            previous: [None; 2],
            suspect: None,
            scale: [0.0; 3],
            pairs: 0,
        }
    }

    /// Forgets the windows under way (a new phase, a new calibration):
    /// what came before is not comparable. The learned scale stays.
    pub fn restart(&mut self) {
        self.current = None;
        self.previous = [None; 2];
        self.suspect = None;
    }

    /// Feeds one sample's measured force, with the flow the insect got
    /// (angle, rad; speed, m/s) and its flight state; a jump when one is
    /// confirmed.
    pub fn update(
        &mut self,
        forces: &LongitudinalForces,
        flow: (f64, f64),
        flight: &FlightStatus,
    ) -> Option<BiasJump> {
        if !(forces.x.is_finite() && forces.z.is_finite() && forces.m.is_finite()) {
            return None;
        }
        self.samples += 1;
        let whole_beats = flight.flying && flight.beat_start;
        let jump = match self.current {
            Some(window)
                if window.samples >= self.min_samples
                    && (whole_beats
                        || !flight.flying
                        || window.samples >= 2 * self.min_samples) =>
            {
                let closed = Window {
                    closed_at: self.samples,
                    ..window
                };
                // This sample starts the next window.
                self.current = None;
                self.close(closed)
            }
            _ => None,
        };
        self.current
            .get_or_insert_with(|| Window::new(flow, flight.flying))
            .add(forces, flow, flight.flying);
        jump
    }

    fn close(&mut self, closed: Window) -> Option<BiasJump> {
        if !closed.steady() {
            return None;
        }
        let [last, older] = self.previous;
        self.previous = [Some(closed), last];
        let comparable = older.filter(|o| {
            closed.matches(o)
                && last.is_some_and(|l| l.matches(o))
                && closed.closed_at - o.closed_at <= self.max_span
        });
        let Some(base) = comparable else {
            self.suspect = None;
            return None;
        };
        let (before, now) = (base.mean(), closed.mean());
        let weight = [1.0, 1.0, 1.0 / MOMENT_ARM];
        // A suspect from the last window is confirmed if the level stayed
        // where it went.
        if let Some((level, jump)) = self.suspect.take() {
            let c = usize::from(jump.channel);
            let still = now[c] - level[c];
            if still.signum() == jump.step.signum() && still.abs() * weight[c] > self.threshold(c) {
                // The windows the step fell across are no base for the
                // next comparison: start again from this one.
                self.previous = [Some(closed), None];
                return Some(BiasJump {
                    channel: jump.channel,
                    step: still,
                });
            }
        }
        let mut largest: Option<(f64, BiasJump)> = None;
        for c in 0..3 {
            let step = now[c] - before[c];
            let excess = step.abs() * weight[c] / self.threshold(c);
            if self.pairs >= LEARNING_PAIRS
                && excess > 1.0
                && largest.is_none_or(|(e, _)| excess > e)
            {
                largest = Some((
                    excess,
                    BiasJump {
                        channel: c as u8,
                        step,
                    },
                ));
            }
        }
        match largest {
            Some((_, jump)) => self.suspect = Some((before, jump)),
            None => {
                // Only ordinary pairs teach the scale.
                for c in 0..3 {
                    let change = (now[c] - before[c]).abs() * weight[c];
                    self.scale[c] += (change - self.scale[c]) / f64::from(self.pairs.min(15) + 1);
                }
                self.pairs += 1;
            }
        }
        None
    }

    fn threshold(&self, channel: usize) -> f64 {
        (THRESHOLD * self.scale[channel]).max(FLOOR_N)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A wing-beat-like Z (20 Hz, 10 mN) on a 15 mN mean, with small
    /// deterministic scatter, and a step added to `channel` from `at` s.
    fn feed(
        monitor: &mut BiasMonitor,
        seconds: f64,
        step: Option<(usize, f64, f64)>,
    ) -> Vec<(f64, BiasJump)> {
        let rate = 10_000.0;
        let mut found = Vec::new();
        let mut last_phase = 0.0;
        for k in 0..(seconds * rate) as u64 {
            let t = k as f64 / rate;
            let phase = (20.0 * t).fract();
            let beat_start = phase < last_phase;
            last_phase = phase;
            let wobble = 1e-5 * (7.3 * t).sin();
            let mut f = [
                2e-3 * (std::f64::consts::TAU * 20.0 * t).cos() + 4e-3 + wobble,
                -15e-3 + 10e-3 * (std::f64::consts::TAU * 20.0 * t).sin() + wobble,
                1e-4 * (std::f64::consts::TAU * 20.0 * t).sin() + wobble * 0.02,
            ];
            if let Some((c, at, size)) = step
                && t >= at
            {
                f[c] += size;
            }
            let flight = FlightStatus {
                flying: true,
                frequency_hz: 20.0,
                amplitude: 5e-3,
                beat_start,
            };
            let forces = LongitudinalForces {
                x: f[0],
                z: f[1],
                m: f[2],
            };
            if let Some(jump) = monitor.update(&forces, (0.2, 3.0), &flight) {
                found.push((t, jump));
            }
        }
        found
    }

    #[test]
    fn a_step_in_steady_flight_is_found_once_and_steady_flight_alone_never() {
        let mut monitor = BiasMonitor::new(10_000);
        assert!(feed(&mut monitor, 20.0, None).is_empty());
        let mut monitor = BiasMonitor::new(10_000);
        // Twice the smallest step that counts.
        let size = 2.0 * FLOOR_N;
        let found = feed(&mut monitor, 20.0, Some((1, 10.0, size)));
        assert_eq!(found.len(), 1, "{found:?}");
        let (t, jump) = found[0];
        assert_eq!(jump.channel, 1);
        assert!((jump.step - size).abs() < 0.1 * size, "{jump:?}");
        // Confirmed at the end of the window after the one it fell in.
        assert!((10.0..10.0 + 3.0 * WINDOW_S).contains(&t), "found at {t} s");
    }

    #[test]
    fn a_changing_flow_is_never_judged() {
        let mut monitor = BiasMonitor::new(10_000);
        let flight = FlightStatus {
            flying: true,
            frequency_hz: 20.0,
            amplitude: 5e-3,
            beat_start: false,
        };
        // A trial: the force follows the flow angle, which ramps.
        for k in 0..100_000u64 {
            let pitch = 0.2 + (k as f64 / 10_000.0).sin() * 0.2;
            let forces = LongitudinalForces {
                x: pitch * 0.01,
                z: -pitch * 0.05,
                m: 0.0,
            };
            assert_eq!(monitor.update(&forces, (pitch, 3.0), &flight), None);
        }
    }
}
