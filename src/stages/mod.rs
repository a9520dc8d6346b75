//! The rig's shared vocabulary for its stages, as both sides know them:
//! the pose and the axes, the servo model a controller cues through and
//! the simulated rig moves by, and the platform that model makes. Here,
//! below both, so that the controller does not import the simulation for
//! it.

mod platform;
mod pose;
mod servo;

pub use platform::{PlatformModel, TunnelFan};
pub use pose::{PlatformAxis, PlatformPose};
pub use servo::ServoAxis;

use serde::Deserialize;

#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ServoConfig {
    pub bandwidth_hz: f64,
    pub damping: f64,
    pub delay_s: f64,
    pub position_min: f64,
    pub position_max: f64,
    pub rate_limit: f64,
    pub acceleration_limit: f64,
    /// The position loop's rate, Hz: never slower than the setpoints.
    pub update_rate_hz: f64,
}

/// The reference stages' position loops: 10 kHz, a common servo drive's.
pub const SERVO_UPDATE_RATE_HZ: f64 = 10_000.0;

impl ServoConfig {
    /// A fast pitch stage (a galvanometer-class rotary drive): 100 Hz,
    /// ζ 0.7, 0.5 ms delay, ±40°, 60 rad/s, 20 000 rad/s². Virtual free
    /// flight needs this much: the NLTP pitch oscillation at the wing-beat
    /// frequency reaches ~20 rad/s and ~2500 rad/s².
    pub fn pitch_stage() -> Self {
        Self {
            bandwidth_hz: 100.0,
            damping: 0.7,
            delay_s: 0.0005,
            position_min: -40f64.to_radians(),
            position_max: 40f64.to_radians(),
            rate_limit: 60.0,
            acceleration_limit: 20_000.0,
            update_rate_hz: SERVO_UPDATE_RATE_HZ,
        }
    }
    /// This stage's position-loop updates within a sample interval `dt`,
    /// and their period.
    pub fn updates(&self, dt: f64) -> (u32, f64) {
        position_loop_updates(self.update_rate_hz, dt)
    }

    /// A small fast linear stage: 40 Hz, ±20 mm, 1 m/s, 50 m/s².
    pub fn linear_stage() -> Self {
        Self {
            bandwidth_hz: 40.0,
            damping: 0.7,
            delay_s: 0.001,
            position_min: -0.02,
            position_max: 0.02,
            rate_limit: 1.0,
            acceleration_limit: 50.0,
            update_rate_hz: SERVO_UPDATE_RATE_HZ,
        }
    }
}

/// A position loop running at `update_rate_hz` within sample intervals of
/// `dt`: its updates an interval (a whole number, one at least) and their
/// period. A servo drive ramps to each setpoint over these updates.
pub fn position_loop_updates(update_rate_hz: f64, dt: f64) -> (u32, f64) {
    let wanted = (update_rate_hz * dt).round();
    // A rate that is not a number gives one update.
    let per_sample = if wanted >= 1.0 {
        wanted.min(1000.0) as u32
    } else {
        1
    };
    (per_sample, dt / f64::from(per_sample))
}

/// The controller's model of the tunnel fan: a first-order lag.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FanModel {
    pub time_constant_s: f64,
    pub max_speed: f64,
}

/// The reference rig's tunnel fan: 0.7 s lag, 8 m/s at most.
pub const REFERENCE_FAN: FanModel = FanModel {
    time_constant_s: 0.7,
    max_speed: 8.0,
};

/// Every stage's servo and the tunnel's fan: a platform's dynamics, as
/// its rig config gives them or the reference rig has them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageDynamics {
    pub pitch: ServoConfig,
    pub surge: ServoConfig,
    pub heave: ServoConfig,
    pub fan: FanModel,
}

impl StageDynamics {
    /// The reference rig's stages, the preset `"realistic"`.
    pub fn reference() -> Self {
        Self {
            pitch: ServoConfig::pitch_stage(),
            surge: ServoConfig::linear_stage(),
            heave: ServoConfig::linear_stage(),
            fan: REFERENCE_FAN,
        }
    }
}

/// What the loop assumes of the stages it commands.
// Built once a run and copied into the few places that model the stages:
// the size of the modelled variant costs nothing on the loop.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Stages {
    /// They follow every command exactly and at once.
    Ideal,
    /// They lag and saturate as these servo and fan models do.
    Modelled(StageDynamics),
}

impl Stages {
    /// The reference rig's stages.
    pub fn realistic() -> Self {
        Self::Modelled(StageDynamics::reference())
    }

    /// As the config would spell it, for the banner and the log: a
    /// preset's name, or "configured" for a table of the stages' own.
    pub fn label(&self) -> &'static str {
        match self {
            Self::Ideal => "ideal",
            Self::Modelled(d) if *d == StageDynamics::reference() => "realistic",
            Self::Modelled(_) => "configured",
        }
    }

    pub fn dynamics(&self) -> Option<&StageDynamics> {
        match self {
            Self::Ideal => None,
            Self::Modelled(d) => Some(d),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::position_loop_updates;

    #[test]
    fn a_position_loop_runs_whole_updates_within_each_sample() {
        assert_eq!(position_loop_updates(10_000.0, 1e-3), (10, 1e-4));
        // A rate that is not a number, or slower than the samples: one.
        assert_eq!(position_loop_updates(f64::NAN, 1e-3), (1, 1e-3));
        assert_eq!(position_loop_updates(200.0, 1e-3), (1, 1e-3));
        // At most a thousand an interval.
        assert_eq!(position_loop_updates(1e9, 1e-3).0, 1000);
    }
}
