//! The faults a rig can be made to suffer, and when: the words a rig
//! config's `[[sim.faults]]` and `--fault` schedule them in, the simulated
//! rig injects them by, and the log records each injection under (its
//! ground truth, which tests check the controller against). A module of
//! its own, below both the log and the simulator, so that recording a
//! fault does not import the simulation.
//!
//! Stream faults act on the encoded frames (drop, corrupt, duplicate,
//! reorder, stall), sensor faults on the readings (saturation, the ADC
//! fault flag, a bias jump), transport faults on the link (disconnect),
//! platform faults on the stages (drive fault, lost heartbeat, a
//! following error).

use serde::Deserialize;

use crate::stages::PlatformAxis;

#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Fault {
    DropFrames {
        count: u32,
    },
    CorruptBytes {
        probability: f64,
        duration_s: f64,
    },
    Stall {
        duration_s: f64,
    },
    DuplicateFrames {
        count: u32,
    },
    /// Swaps `count` consecutive pairs of frames.
    ReorderFrames {
        count: u32,
    },
    SaturateChannel {
        channel: u8,
        duration_s: f64,
    },
    AdcFault {
        duration_s: f64,
    },
    /// Adds to the bias, N and N m (Fx, Fy, Fz, Mx, My, Mz).
    BiasJump {
        #[serde(deserialize_with = "crate::files::exact_array")]
        step: [f64; 6],
    },
    Disconnect {
        duration_s: f64,
    },
    DriveFault {
        code: u16,
    },
    LostHeartbeat {
        duration_s: f64,
    },
    /// The link holds setpoints back from the platform's latch for
    /// `samples` ticks; those it then delivers after their tick are
    /// dropped, and the latch extrapolates those ticks.
    LateSetpoints {
        samples: u32,
    },
    /// Adds `offset` (rad or m) to an axis's position for a while.
    FollowingError {
        axis: PlatformAxis,
        offset: f64,
        duration_s: f64,
    },
}

impl Fault {
    /// The kind's name in a rig config and on `--fault`.
    pub fn kind_name(&self) -> &'static str {
        match self {
            Self::DropFrames { .. } => "drop_frames",
            Self::CorruptBytes { .. } => "corrupt_bytes",
            Self::Stall { .. } => "stall",
            Self::DuplicateFrames { .. } => "duplicate_frames",
            Self::ReorderFrames { .. } => "reorder_frames",
            Self::SaturateChannel { .. } => "saturate_channel",
            Self::AdcFault { .. } => "adc_fault",
            Self::BiasJump { .. } => "bias_jump",
            Self::Disconnect { .. } => "disconnect",
            Self::DriveFault { .. } => "drive_fault",
            Self::LostHeartbeat { .. } => "lost_heartbeat",
            Self::LateSetpoints { .. } => "late_setpoints",
            Self::FollowingError { .. } => "following_error",
        }
    }

    /// Whether it acts on the link between the rig and the host (the
    /// balance's byte stream, the transport, the setpoints' way to the
    /// latch), or is seen only through it (a following error, in the
    /// platform's feedback against the host's model of the stages). A run
    /// in process has no link, so there such a fault would change
    /// nothing.
    pub fn needs_a_link(&self) -> bool {
        match self {
            Self::DropFrames { .. }
            | Self::CorruptBytes { .. }
            | Self::Stall { .. }
            | Self::DuplicateFrames { .. }
            | Self::ReorderFrames { .. }
            | Self::Disconnect { .. }
            | Self::LateSetpoints { .. }
            | Self::FollowingError { .. } => true,
            Self::SaturateChannel { .. }
            | Self::AdcFault { .. }
            | Self::BiasJump { .. }
            | Self::DriveFault { .. }
            | Self::LostHeartbeat { .. } => false,
        }
    }
}

/// A fault and when it strikes: `at_sample` or `at_s` (exactly one).
/// Unknown keys are refused by the fault kinds themselves (serde cannot
/// deny them on a struct with a flattened part).
#[derive(Clone, Debug, PartialEq, Deserialize)]
pub struct ScheduledFault {
    pub at_sample: Option<u64>,
    pub at_s: Option<f64>,
    #[serde(flatten)]
    pub fault: Fault,
}

impl ScheduledFault {
    /// Parses one fault written as a TOML inline table, e.g.
    /// `{ kind = "stall", duration_s = 0.2, at_s = 1.0 }`.
    pub fn parse(text: &str) -> Result<Self, FaultError> {
        #[derive(Deserialize)]
        struct Wrapper {
            fault: ScheduledFault,
        }
        let wrapper: Wrapper =
            toml::from_str(&format!("fault = {text}")).map_err(|e| FaultError::Syntax {
                text: text.to_string(),
                problem: e.message().to_string(),
            })?;
        wrapper.fault.validated().map_err(|e| FaultError::In {
            text: text.to_string(),
            problem: Box::new(e),
        })
    }

    pub fn validated(self) -> Result<Self, FaultError> {
        match (self.at_sample, self.at_s) {
            (Some(_), None) => {}
            (None, Some(t)) if t.is_finite() && t >= 0.0 => {}
            _ => return Err(FaultError::When),
        }
        let durations = match &self.fault {
            Fault::CorruptBytes {
                probability,
                duration_s,
            } => {
                if !(0.0..=1.0).contains(probability) {
                    return Err(FaultError::Probability(*probability));
                }
                vec![*duration_s]
            }
            Fault::Stall { duration_s }
            | Fault::SaturateChannel { duration_s, .. }
            | Fault::AdcFault { duration_s }
            | Fault::Disconnect { duration_s }
            | Fault::LostHeartbeat { duration_s }
            | Fault::FollowingError { duration_s, .. } => vec![*duration_s],
            _ => vec![],
        };
        if let Some(d) = durations.iter().find(|d| !(d.is_finite() && **d > 0.0)) {
            return Err(FaultError::Duration(*d));
        }
        if let Fault::LateSetpoints { samples: 0 } = self.fault {
            return Err(FaultError::NoSamples);
        }
        if let Fault::SaturateChannel { channel, .. } = self.fault
            && channel > 5
        {
            return Err(FaultError::Channel(channel.into()));
        }
        Ok(self)
    }

    /// The sample it strikes at, at `rate_hz`.
    pub fn start_sample(&self, rate_hz: f64) -> u64 {
        self.at_sample
            .unwrap_or_else(|| (self.at_s.unwrap_or(0.0) * rate_hz).round() as u64)
    }
}

/// A fault that cannot be injected as written.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum FaultError {
    #[error("fault {text:?}: {problem}")]
    Syntax { text: String, problem: String },
    #[error("fault {text:?}: {problem}")]
    In {
        text: String,
        problem: Box<FaultError>,
    },
    #[error("give exactly one of at_sample or at_s (s, not negative)")]
    When,
    #[error("probability must be in [0, 1], got {0}")]
    Probability(f64),
    #[error("duration_s must be positive, got {0}")]
    Duration(f64),
    #[error("samples must be at least 1")]
    NoSamples,
    #[error("channel must be 0..=5, got {0}")]
    Channel(u64),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faults_parse_from_toml_and_bad_ones_say_why() {
        let f =
            ScheduledFault::parse(r#"{ kind = "stall", duration_s = 0.2, at_s = 1.0 }"#).unwrap();
        assert_eq!(f.fault, Fault::Stall { duration_s: 0.2 });
        let f = ScheduledFault::parse(r#"{ kind = "drop_frames", count = 5, at_sample = 100 }"#)
            .unwrap();
        assert_eq!(
            (f.fault, f.at_sample),
            (Fault::DropFrames { count: 5 }, Some(100))
        );
        let invalid = |problem| FaultError::In {
            text: String::new(),
            problem: Box::new(problem),
        };
        for (bad, expected) in [
            (
                r#"{ kind = "stall", duration_s = 0.2 }"#,
                invalid(FaultError::When),
            ),
            (
                r#"{ kind = "stall", duration_s = -1.0, at_s = 1.0 }"#,
                invalid(FaultError::Duration(-1.0)),
            ),
            (
                r#"{ kind = "saturate_channel", channel = 9, duration_s = 1.0, at_s = 0.0 }"#,
                invalid(FaultError::Channel(9)),
            ),
            (
                r#"{ kind = "corrupt_bytes", probability = 2.0, duration_s = 1.0, at_s = 0.0 }"#,
                invalid(FaultError::Probability(2.0)),
            ),
            (
                r#"{ kind = "late_setpoints", samples = 0, at_s = 0.0 }"#,
                invalid(FaultError::NoSamples),
            ),
        ] {
            match (ScheduledFault::parse(bad), expected) {
                (Err(FaultError::In { text, problem }), FaultError::In { problem: p, .. }) => {
                    assert_eq!((text.as_str(), problem), (bad, p))
                }
                (other, _) => panic!("{bad}: {other:?}"),
            }
        }
        // What TOML refuses names the word it refused.
        for (bad, word) in [
            (r#"{ kind = "melt", at_s = 1.0 }"#, "melt"),
            (
                r#"{ kind = "stall", duration_s = 0.2, at_s = 1.0, colour = 3 }"#,
                "colour",
            ),
        ] {
            match ScheduledFault::parse(bad) {
                Err(FaultError::Syntax { text, problem }) => {
                    assert!(text == bad && problem.contains(word), "{problem}")
                }
                other => panic!("{bad}: {other:?}"),
            }
        }
    }
}
