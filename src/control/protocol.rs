//! Class 1 experiments (seed §3, §6.2): body angle and tunnel speed
//! stepped through a protocol prescribed in advance, each segment held
//! and recorded, and marked so that `fit` can find it.

use std::path::Path;

use serde::Deserialize;

use super::{PlatformCommand, Ramp, step_toward};
use crate::files::FileError;
use crate::sim::PlatformPose;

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
        Ok(Self {
            name: raw.name,
            segments,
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
}

/// Steps the platform through a protocol, one balance sample at a time.
pub struct ProtocolRunner {
    protocol: Protocol,
    dt: f64,
    index: usize,
    /// `Some(first sample)` while recording the current segment.
    recording_since: Option<u64>,
    command: PlatformCommand,
    pitch_ramp: Ramp,
    sample: u64,
    pub records: Vec<SegmentRecord>,
}

impl ProtocolRunner {
    pub fn new(protocol: Protocol, sample_rate_hz: u32, start: PlatformCommand) -> Self {
        Self {
            protocol,
            dt: 1.0 / f64::from(sample_rate_hz.max(1)),
            index: 0,
            recording_since: None,
            command: start,
            pitch_ramp: Ramp::default(),
            sample: 0,
            records: Vec::new(),
        }
    }

    pub fn command(&self) -> PlatformCommand {
        self.command
    }

    pub fn done(&self) -> bool {
        self.index >= self.protocol.segments.len()
    }

    /// Advances one sample; returns the segment being recorded at this
    /// sample, if any, and the command for the next.
    /// A sample passes before the protocol starts (a payload calibration
    /// first): the sample clock advances, nothing moves.
    pub fn wait(&mut self) {
        self.sample += 1;
    }

    pub fn step(&mut self) -> (Option<usize>, PlatformCommand) {
        let k = self.sample;
        self.sample += 1;
        let Some(segment) = self.protocol.segments.get(self.index) else {
            return (None, self.command);
        };
        let current = self.index;
        let recording = match self.recording_since {
            Some(since) => {
                let length = (segment.duration / self.dt).round() as u64;
                if k + 1 - since >= length {
                    self.records.push(SegmentRecord {
                        index: self.index,
                        label: segment.label.clone(),
                        alpha: segment.alpha,
                        speed: segment.speed,
                        first_sample: since,
                        samples: k + 1 - since,
                    });
                    self.index += 1;
                    self.recording_since = None;
                }
                Some(current)
            }
            None => {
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
                    // recording starts there.
                    self.recording_since = Some(k + 1);
                }
                None
            }
        };
        (recording, self.command)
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
