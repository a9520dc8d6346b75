//! The platform's three stages and the tunnel's fan, stepped together:
//! what the stages do with the setpoints they are sent and the relative
//! flow that gives the insect. The simulated rig moves by it and the
//! host's stage estimate (`control::StageEstimate`) predicts by it, so it
//! lives here, below both.
//!
//! Each stage is a [`ServoAxis`]; the tunnel is a fan, a first-order lag.
//! The "ideal" profile follows every command exactly and at once, so a
//! closed loop through it is mathematically free flight.
//!
//! Axes: world x forward (upstream), z down. Pitch is nose-up about y;
//! surge moves the sensor along world x, heave along world z.

use nalgebra::Vector3;

use super::{PlatformPose, ServoAxis, StageDynamics, Stages};
use crate::compensation::PlatformKinematics;

/// A wind-tunnel fan: a first-order lag on the speed.
#[derive(Clone, Copy, Debug)]
pub struct TunnelFan {
    pub time_constant: f64,
    pub max_speed: f64,
    speed: f64,
    ideal: bool,
}

impl TunnelFan {
    pub fn new(time_constant: f64, max_speed: f64, speed: f64) -> Self {
        Self {
            time_constant,
            max_speed,
            speed,
            ideal: false,
        }
    }
    pub fn ideal(speed: f64) -> Self {
        Self {
            time_constant: 0.0,
            max_speed: f64::INFINITY,
            speed,
            ideal: true,
        }
    }
    pub fn speed(&self) -> f64 {
        self.speed
    }
    pub fn step(&mut self, dt: f64, command: f64) {
        let command = command.clamp(0.0, self.max_speed);
        if self.ideal {
            self.speed = command;
        } else {
            self.speed += (command - self.speed) * (1.0 - (-dt / self.time_constant).exp());
        }
    }
}

/// The stages and the fan in motion: stepped one sample at a time under
/// the commanded pose and tunnel speed.
pub struct PlatformModel {
    pub pitch: ServoAxis,
    pub surge: ServoAxis,
    pub heave: ServoAxis,
    pub tunnel: TunnelFan,
}

impl PlatformModel {
    /// The platform with these stages, ideal or modelled.
    pub fn new(stages: &Stages, dt: f64, initial: PlatformPose, tunnel_speed: f64) -> Self {
        match stages {
            Stages::Ideal => Self::ideal(initial, tunnel_speed),
            Stages::Modelled(dynamics) => Self::modelled(dynamics, dt, initial, tunnel_speed),
        }
    }

    /// The reference rig's stages.
    pub fn realistic(dt: f64, initial: PlatformPose, tunnel_speed: f64) -> Self {
        Self::modelled(&StageDynamics::reference(), dt, initial, tunnel_speed)
    }

    /// Each stage's servo and the fan as `dynamics` gives them.
    pub fn modelled(
        dynamics: &StageDynamics,
        dt: f64,
        initial: PlatformPose,
        tunnel_speed: f64,
    ) -> Self {
        Self {
            pitch: ServoAxis::new(dynamics.pitch, dt, initial.pitch),
            surge: ServoAxis::new(dynamics.surge, dt, initial.surge),
            heave: ServoAxis::new(dynamics.heave, dt, initial.heave),
            tunnel: TunnelFan::new(
                dynamics.fan.time_constant_s,
                dynamics.fan.max_speed,
                tunnel_speed,
            ),
        }
    }

    pub fn ideal(initial: PlatformPose, tunnel_speed: f64) -> Self {
        Self {
            pitch: ServoAxis::ideal(initial.pitch),
            surge: ServoAxis::ideal(initial.surge),
            heave: ServoAxis::ideal(initial.heave),
            tunnel: TunnelFan::ideal(tunnel_speed),
        }
    }

    pub fn step(&mut self, dt: f64, command: PlatformPose, tunnel_speed: f64) {
        self.pitch.step(dt, command.pitch);
        self.surge.step(dt, command.surge);
        self.heave.step(dt, command.heave);
        self.tunnel.step(dt, tunnel_speed);
    }

    pub fn kinematics(&self) -> PlatformKinematics {
        PlatformKinematics {
            pitch: self.pitch.position(),
            pitch_rate: self.pitch.velocity(),
            pitch_acceleration: self.pitch.acceleration(),
            linear_acceleration: Vector3::new(
                self.surge.acceleration(),
                0.0,
                self.heave.acceleration(),
            ),
        }
    }

    /// The relative flow the insect actually gets: angle `alpha` (rad),
    /// speed `U` (m/s) and pitch rate `q` (rad/s), from the tunnel speed,
    /// the stage velocities and the pitch.
    pub fn relative_flow(&self) -> (f64, f64, f64) {
        // The body's velocity relative to the air, in world axes: the
        // tunnel's flow comes at it from ahead, the stages add their own.
        let vx = self.tunnel.speed() + self.surge.velocity();
        let vz = self.heave.velocity();
        let (s, c) = self.pitch.position().sin_cos();
        // Into body axes: R(θ)ᵀ v.
        let u = c * vx - s * vz;
        let w = s * vx + c * vz;
        (w.atan2(u), u.hypot(w), self.pitch.velocity())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_tunnel_is_a_first_order_lag_and_ideal_is_exact() {
        let mut fan = TunnelFan::new(0.7, 8.0, 3.5);
        for _ in 0..7000 {
            fan.step(1e-4, 4.5);
        }
        // After one time constant: 63.2% of the step.
        assert!((fan.speed() - (3.5 + 0.632_120_6)).abs() < 1e-3);
        let mut platform = PlatformModel::ideal(PlatformPose::default(), 3.0);
        platform.step(
            1e-4,
            PlatformPose {
                pitch: 0.2,
                surge: 0.0,
                heave: 0.0,
            },
            3.2,
        );
        let (alpha, speed, _) = platform.relative_flow();
        assert!((alpha - 0.2).abs() < 1e-15 && (speed - 3.2).abs() < 1e-15);
    }

    #[test]
    fn heave_velocity_changes_the_flow_angle() {
        let mut platform = PlatformModel::ideal(PlatformPose::default(), 3.0);
        // Heave moving down at 0.3 m/s: the body sees air from below.
        platform.step(
            1e-3,
            PlatformPose {
                pitch: 0.0,
                surge: 0.0,
                heave: 3e-4,
            },
            3.0,
        );
        let (alpha, speed, _) = platform.relative_flow();
        assert!((alpha - (0.3f64).atan2(3.0)).abs() < 1e-12);
        assert!((speed - 3.0f64.hypot(0.3)).abs() < 1e-12);
    }
}
