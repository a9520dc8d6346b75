//! Class 1 experiments (seed §3, §6.2): body angle and tunnel speed
//! stepped through a protocol prescribed in advance, each segment held
//! and recorded, and marked so that `fit` can find it.
//!
//! Locusts stop flying without warning (§3), and a segment recorded on a
//! resting insect is lost to the fit. So a segment starts only once the
//! insect has flown steadily at its flow, and one during which flight
//! stopped is marked interrupted and recorded again, up to a number of
//! repeats; past that, or after waiting too long for flight, it is lost,
//! and the log and the summary say so.

use std::path::Path;

use serde::Deserialize;

use super::{PlatformCommand, Ramp, step_toward};
use crate::files::FileError;
use crate::stages::PlatformPose;

#[derive(Clone, Debug, PartialEq)]
pub struct Segment {
    pub label: String,
    /// Body angle to the flow, rad.
    pub alpha: f64,
    pub speed: f64,
    /// Recording time once the stage is there, s.
    pub duration: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Protocol {
    pub name: String,
    pub segments: Vec<Segment>,
    pub transition_pitch_rate: f64,
    /// Pitch acceleration allowed between segments, rad/s².
    pub transition_pitch_acceleration: f64,
    pub transition_speed_rate: f64,
    pub flight: FlightRule,
}

/// How a protocol waits for flight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlightRule {
    /// Flight seen this long, at the segment's flow, before it records, s.
    pub steady_flight: f64,
    /// Times a segment interrupted by a stop is recorded again.
    pub max_repeats: u32,
    /// Longest wait for steady flight before a segment is given up, s.
    pub max_wait: f64,
}

impl Default for FlightRule {
    /// 0.5 s of flight (the closed loop's own rule for a trial's start);
    /// 3 repeats; a minute's wait, longer than the seed's rest bouts of
    /// tens of seconds (§3).
    fn default() -> Self {
        Self {
            steady_flight: 0.5,
            max_repeats: 3,
            max_wait: 60.0,
        }
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawProtocol {
    name: String,
    transition_pitch_rate_deg_per_s: f64,
    /// Optional: 500 deg/s² unless given.
    #[serde(default = "default_pitch_acceleration")]
    transition_pitch_acceleration_deg_per_s2: f64,
    transition_speed_rate_m_per_s2: f64,
    /// Optional: [`FlightRule::default`]'s values unless given.
    steady_flight_s: Option<f64>,
    max_repeats: Option<u32>,
    max_wait_for_flight_s: Option<f64>,
    segments: Vec<RawSegment>,
}

fn default_pitch_acceleration() -> f64 {
    500.0
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSegment {
    label: String,
    alpha_deg: f64,
    speed_m_per_s: f64,
    duration_s: f64,
}

impl Protocol {
    pub fn load(path: &Path) -> Result<Self, FileError> {
        Self::parse(&crate::files::read_text(path)?, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self, FileError> {
        let raw: RawProtocol = crate::files::parse_toml(text, path)?;
        let bad = |key: String, problem: String| FileError::invalid(path, key, problem);
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(bad(key.into(), format!("must be positive, found {v}")))
            }
        };
        if raw.segments.is_empty() {
            return Err(bad(
                "segments".into(),
                "a protocol needs at least one segment".into(),
            ));
        }
        let mut segments = Vec::with_capacity(raw.segments.len());
        for (i, s) in raw.segments.into_iter().enumerate() {
            if !(s.alpha_deg.is_finite() && s.alpha_deg.abs() <= 40.0) {
                return Err(bad(
                    format!("segments[{i}].alpha_deg"),
                    format!("must be within ±40°, found {}", s.alpha_deg),
                ));
            }
            if !(s.speed_m_per_s.is_finite() && (0.0..=8.0).contains(&s.speed_m_per_s)) {
                return Err(bad(
                    format!("segments[{i}].speed_m_per_s"),
                    format!("must be 0–8 m/s, found {}", s.speed_m_per_s),
                ));
            }
            segments.push(Segment {
                label: s.label,
                alpha: s.alpha_deg.to_radians(),
                speed: s.speed_m_per_s,
                duration: positive(&format!("segments[{i}].duration_s"), s.duration_s)?,
            });
        }
        let defaults = FlightRule::default();
        let flight = FlightRule {
            steady_flight: match raw.steady_flight_s {
                Some(v) if v.is_finite() && v >= 0.0 => v,
                Some(v) => {
                    return Err(bad(
                        "steady_flight_s".into(),
                        format!("must be zero or positive, found {v}"),
                    ));
                }
                None => defaults.steady_flight,
            },
            max_repeats: raw.max_repeats.unwrap_or(defaults.max_repeats),
            max_wait: match raw.max_wait_for_flight_s {
                Some(v) => positive("max_wait_for_flight_s", v)?,
                None => defaults.max_wait,
            },
        };
        Ok(Self {
            name: raw.name,
            segments,
            flight,
            transition_pitch_rate: positive(
                "transition_pitch_rate_deg_per_s",
                raw.transition_pitch_rate_deg_per_s,
            )?
            .to_radians(),
            transition_pitch_acceleration: positive(
                "transition_pitch_acceleration_deg_per_s2",
                raw.transition_pitch_acceleration_deg_per_s2,
            )?
            .to_radians(),
            transition_speed_rate: positive(
                "transition_speed_rate_m_per_s2",
                raw.transition_speed_rate_m_per_s2,
            )?,
        })
    }

    /// The same protocol with every recording time multiplied by `factor`
    /// (rehearsals and tests; the log states the factor).
    pub fn time_scaled(mut self, factor: f64) -> Self {
        for s in &mut self.segments {
            s.duration *= factor;
        }
        self
    }
}

/// One recorded segment as it happened, in samples.
#[derive(Clone, Debug, PartialEq)]
pub struct SegmentRecord {
    pub index: usize,
    pub label: String,
    pub alpha: f64,
    pub speed: f64,
    pub first_sample: u64,
    pub samples: u64,
    /// Earlier attempts at this segment that flight stopped.
    pub repeats: u32,
}

/// Why a segment was given up.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SegmentLoss {
    /// Flight stopped in every attempt, the first and each repeat.
    Interrupted,
    /// The insect did not fly steadily within the rule's wait.
    NoFlight,
}

/// What became of a segment at a sample, for the log.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum SegmentChange {
    /// Recording starts at this sample.
    Started(usize),
    /// The segment is recorded: `samples` from `first_sample`, the last
    /// one this.
    Ended {
        index: usize,
        first_sample: u64,
        samples: u64,
    },
    /// Flight stopped at this sample: the attempt's samples so far are
    /// void, and the segment is recorded again once the insect flies.
    Interrupted {
        index: usize,
        first_sample: u64,
        repeat: u32,
    },
    /// Given up: the protocol moves on.
    Lost { index: usize, why: SegmentLoss },
}

/// Where the runner is in the current segment.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Stage {
    /// The stage moves to the segment's flow.
    Moving,
    /// At the flow, waiting for steady flight since this sample.
    Waiting { since: u64 },
    /// Recording since this sample.
    Recording { since: u64 },
}

/// Steps the platform through a protocol, one balance sample at a time.
pub struct ProtocolRunner {
    protocol: Protocol,
    dt: f64,
    index: usize,
    stage: Stage,
    /// Interrupted attempts at the current segment.
    repeats: u32,
    /// Segments wait for flight; otherwise the insect is taken to fly
    /// (logs written before segments waited).
    wait_for_flight: bool,
    /// The first sample of the current unbroken flight.
    flying_since: Option<u64>,
    command: PlatformCommand,
    pitch_ramp: Ramp,
    sample: u64,
    pub records: Vec<SegmentRecord>,
    /// Every interruption: segment index, its attempt's first sample, and
    /// the sample flight stopped.
    pub interruptions: Vec<(usize, u64, u64)>,
    pub lost: Vec<(usize, SegmentLoss)>,
}

impl ProtocolRunner {
    pub fn new(protocol: Protocol, sample_rate_hz: u32, start: PlatformCommand) -> Self {
        Self {
            protocol,
            dt: 1.0 / f64::from(sample_rate_hz.max(1)),
            index: 0,
            stage: Stage::Moving,
            repeats: 0,
            wait_for_flight: true,
            flying_since: None,
            command: start,
            pitch_ramp: Ramp::default(),
            sample: 0,
            records: Vec::new(),
            interruptions: Vec::new(),
            lost: Vec::new(),
        }
    }

    /// A runner that records each segment on arrival, flying or not.
    pub fn without_waiting_for_flight(mut self) -> Self {
        self.wait_for_flight = false;
        self
    }

    pub fn protocol(&self) -> &Protocol {
        &self.protocol
    }

    pub fn command(&self) -> PlatformCommand {
        self.command
    }

    pub fn done(&self) -> bool {
        self.index >= self.protocol.segments.len()
    }

    /// A sample passes before the protocol starts (a payload calibration
    /// first): the sample clock advances, nothing moves.
    pub fn wait(&mut self) {
        self.sample += 1;
    }

    /// Advances one sample, given whether the insect flies at it; returns
    /// the segment being recorded at this sample, if any, the command for
    /// the next, and what became of a segment here.
    pub fn step(
        &mut self,
        flying: bool,
    ) -> (Option<usize>, PlatformCommand, Option<SegmentChange>) {
        let k = self.sample;
        self.sample += 1;
        let flying = flying || !self.wait_for_flight;
        if !flying {
            self.flying_since = None;
        } else if self.flying_since.is_none() {
            self.flying_since = Some(k);
        }
        let Some(segment) = self.protocol.segments.get(self.index) else {
            return (None, self.command, None);
        };
        let current = self.index;
        let rule = self.protocol.flight;
        let samples = |s: f64| (s / self.dt).round() as u64;
        match self.stage {
            // Nothing recorded yet: wait again, no repeat spent.
            Stage::Recording { since } if !flying && k == since => {
                self.stage = Stage::Waiting { since: k };
                (None, self.command, None)
            }
            Stage::Recording { since } if !flying => {
                self.interruptions.push((current, since, k));
                let repeat = self.repeats;
                self.repeats += 1;
                if self.repeats > rule.max_repeats {
                    self.lose(SegmentLoss::Interrupted);
                    return (
                        None,
                        self.command,
                        Some(SegmentChange::Lost {
                            index: current,
                            why: SegmentLoss::Interrupted,
                        }),
                    );
                }
                self.stage = Stage::Waiting { since: k };
                (
                    None,
                    self.command,
                    Some(SegmentChange::Interrupted {
                        index: current,
                        first_sample: since,
                        repeat,
                    }),
                )
            }
            Stage::Recording { since } => {
                let mut change = (k == since).then_some(SegmentChange::Started(current));
                if k + 1 - since >= samples(segment.duration) {
                    let record = SegmentRecord {
                        index: current,
                        label: segment.label.clone(),
                        alpha: segment.alpha,
                        speed: segment.speed,
                        first_sample: since,
                        samples: k + 1 - since,
                        repeats: self.repeats,
                    };
                    change = Some(SegmentChange::Ended {
                        index: current,
                        first_sample: since,
                        samples: record.samples,
                    });
                    self.records.push(record);
                    self.next_segment();
                }
                (Some(current), self.command, change)
            }
            Stage::Waiting { since } => {
                if self.steady_at(k) {
                    // The stage holds this command for the next sample:
                    // the recording starts there.
                    self.stage = Stage::Recording { since: k + 1 };
                } else if k - since >= samples(rule.max_wait) {
                    self.lose(SegmentLoss::NoFlight);
                    return (
                        None,
                        self.command,
                        Some(SegmentChange::Lost {
                            index: current,
                            why: SegmentLoss::NoFlight,
                        }),
                    );
                }
                (None, self.command, None)
            }
            Stage::Moving => {
                let dt = self.dt;
                let c = &mut self.command;
                c.pose = PlatformPose {
                    pitch: self.pitch_ramp.step(
                        c.pose.pitch,
                        segment.alpha,
                        self.protocol.transition_pitch_rate,
                        self.protocol.transition_pitch_acceleration,
                        dt,
                    ),
                    ..c.pose
                };
                c.tunnel_speed = step_toward(
                    c.tunnel_speed,
                    segment.speed,
                    self.protocol.transition_speed_rate,
                    dt,
                );
                if c.pose.pitch == segment.alpha && c.tunnel_speed == segment.speed {
                    // The stage gets this command for the next sample: the
                    // recording starts there if the insect flies steadily
                    // (flight on the way counts), else once it does.
                    self.stage = if self.steady_at(k) {
                        Stage::Recording { since: k + 1 }
                    } else {
                        Stage::Waiting { since: k + 1 }
                    };
                }
                (None, self.command, None)
            }
        }
    }

    /// The insect has flown without a break for the rule's steady time
    /// by the end of sample `k`.
    fn steady_at(&self, k: u64) -> bool {
        if !self.wait_for_flight {
            return true;
        }
        let needed = (self.protocol.flight.steady_flight / self.dt).round() as u64;
        self.flying_since
            .is_some_and(|f| k + 1 - f >= needed.max(1))
    }

    fn next_segment(&mut self) {
        self.index += 1;
        self.repeats = 0;
        self.stage = Stage::Moving;
    }

    fn lose(&mut self, why: SegmentLoss) {
        self.lost.push((self.index, why));
        self.next_segment();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Between segments the pitch never exceeds its rate or acceleration
    /// limit, never overshoots, and lands exactly on the segment's angle.
    #[test]
    fn transitions_respect_the_rate_and_acceleration_limits() {
        let (rate, acceleration, dt) = (20f64.to_radians(), 500f64.to_radians(), 1e-4);
        for (from, to) in [(0.0, 14f64.to_radians()), (0.3, 0.1), (0.2, 0.2 + 1e-6)] {
            let mut ramp = Ramp::default();
            let (mut x, mut v_prev, mut steps) = (from, 0.0f64, 0);
            while x != to {
                let next = ramp.step(x, to, rate, acceleration, dt);
                let v = (next - x) / dt;
                assert!(v.abs() <= rate * (1.0 + 1e-9), "rate {v} at step {steps}");
                assert!(
                    (v - v_prev).abs() <= acceleration * dt * (1.0 + 1e-6) || next == to,
                    "acceleration {} at step {steps}",
                    (v - v_prev) / dt
                );
                assert!((next - from) * (to - from) >= 0.0 && (to - next) * (to - from) >= 0.0);
                (x, v_prev) = (next, v);
                steps += 1;
                assert!(steps < 1_000_000, "never arrived");
            }
            // The trapezoid's duration, to within a few samples.
            let d = (to - from).abs();
            let expected = if d > rate * rate / acceleration {
                d / rate + rate / acceleration
            } else {
                2.0 * (d / acceleration).sqrt()
            };
            assert!(
                (steps as f64 * dt - expected).abs() < 0.01 * expected + 5.0 * dt,
                "{steps} steps against {expected} s"
            );
        }
    }

    /// Drives a runner with a flight verdict per sample; the changes seen,
    /// by sample.
    fn drive(
        runner: &mut ProtocolRunner,
        flying: impl Fn(u64) -> bool,
        samples: u64,
    ) -> Vec<(u64, SegmentChange)> {
        (0..samples)
            .filter_map(|k| runner.step(flying(k)).2.map(|c| (k, c)))
            .collect()
    }

    /// At 1 kHz, two 100-sample segments at the start's flow (no moves),
    /// 20 samples of steady flight needed: segment 0 waits for flight from
    /// 50, starts at 70 and is cut by a stop at 120; it starts again at
    /// 150 + 20 and ends 100 samples on, and segment 1 follows at once.
    #[test]
    fn a_segment_waits_for_steady_flight_and_is_repeated_after_a_stop() {
        let text = "name = \"x\"\ntransition_pitch_rate_deg_per_s = 20.0\ntransition_speed_rate_m_per_s2 = 0.5\nsteady_flight_s = 0.02\nmax_repeats = 1\n[[segments]]\nlabel = \"a\"\nalpha_deg = 0.0\nspeed_m_per_s = 3.5\nduration_s = 0.1\n[[segments]]\nlabel = \"b\"\nalpha_deg = 0.0\nspeed_m_per_s = 3.5\nduration_s = 0.1\n";
        let protocol = Protocol::parse(text, Path::new("p.toml")).unwrap();
        assert_eq!(protocol.flight.max_wait, FlightRule::default().max_wait);
        let start = PlatformCommand {
            pose: PlatformPose::default(),
            tunnel_speed: 3.5,
            horizon_theta: 0.0,
        };
        let mut runner = ProtocolRunner::new(protocol.clone(), 1000, start);
        let changes = drive(&mut runner, |k| (50..120).contains(&k) || k >= 150, 1000);
        assert_eq!(
            changes,
            vec![
                (70, SegmentChange::Started(0)),
                (
                    120,
                    SegmentChange::Interrupted {
                        index: 0,
                        first_sample: 70,
                        repeat: 0
                    }
                ),
                (170, SegmentChange::Started(0)),
                (
                    269,
                    SegmentChange::Ended {
                        index: 0,
                        first_sample: 170,
                        samples: 100
                    }
                ),
                // Steady flight holds on: the next segment records at once.
                (271, SegmentChange::Started(1)),
                (
                    370,
                    SegmentChange::Ended {
                        index: 1,
                        first_sample: 271,
                        samples: 100
                    }
                ),
            ]
        );
        assert_eq!(runner.records[0].repeats, 1);
        assert_eq!(runner.interruptions, vec![(0, 70, 120)]);
        assert!(runner.done() && runner.lost.is_empty());
        // A second stop in segment 0 exceeds its one repeat: it is lost,
        // and segment 1 is recorded.
        let mut runner = ProtocolRunner::new(protocol.clone(), 1000, start);
        let changes = drive(
            &mut runner,
            |k| k >= 50 && !(120..150).contains(&k) && !(200..230).contains(&k),
            1000,
        );
        assert!(
            changes.contains(&(
                200,
                SegmentChange::Lost {
                    index: 0,
                    why: SegmentLoss::Interrupted
                }
            )),
            "{changes:?}"
        );
        assert_eq!(runner.records.len(), 1);
        assert_eq!(runner.records[0].index, 1);
        // Told not to wait, the runner records on arrival, flying or not.
        let mut runner = ProtocolRunner::new(protocol, 1000, start).without_waiting_for_flight();
        let changes = drive(&mut runner, |_| false, 300);
        assert_eq!(changes[0], (1, SegmentChange::Started(0)));
        assert_eq!(runner.records.len(), 2);
    }

    #[test]
    fn the_seed_protocols_load_and_a_bad_one_names_its_key() {
        let angle = Protocol::load(Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/rig-config/protocols/angle-series.toml"
        )))
        .unwrap();
        assert_eq!(angle.segments.len(), 30);
        let mut angles: Vec<i64> = angle
            .segments
            .iter()
            .filter(|s| s.label != "reference")
            .map(|s| s.alpha.to_degrees().round() as i64)
            .collect();
        angles.sort_unstable();
        assert_eq!(angles, (0..=14).collect::<Vec<_>>());
        let speed = Protocol::load(Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/rig-config/protocols/speed-series.toml"
        )))
        .unwrap();
        assert_eq!(speed.segments.len(), 7);
        let text = "name = \"x\"\ntransition_pitch_rate_deg_per_s = 20.0\ntransition_speed_rate_m_per_s2 = 0.5\n[[segments]]\nlabel = \"a\"\nalpha_deg = 70.0\nspeed_m_per_s = 3.5\nduration_s = 1.0\n";
        let e = Protocol::parse(text, Path::new("p.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("p.toml") && e.contains("segments[0].alpha_deg"),
            "{e}"
        );
    }
}
