//! The simulated motion platform and wind tunnel.
//!
//! Each stage is a second-order servo with bandwidth, damping, transport
//! delay and position, rate and acceleration limits, reporting its
//! following error; the tunnel is a fan, a first-order lag. The "ideal"
//! profile follows every command exactly and at once, so a closed loop
//! through it is mathematically free flight.
//!
//! Axes: world x forward (upstream), z down. Pitch is nose-up about y;
//! surge moves the sensor along world x, heave along world z.

use std::collections::VecDeque;

use nalgebra::Vector3;
use serde::Deserialize;

use crate::compensation::PlatformKinematics;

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
}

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
        }
    }
    /// What the controller's cueing knows of this stage stepped at
    /// `sample_rate_hz`, as an identification would find it: the servo's
    /// update acts on its target with the position of the sample before,
    /// so its effective delay is one sample shorter than its delay line.
    pub fn model(&self, sample_rate_hz: u32) -> crate::cueing::StageModel {
        let dt = 1.0 / f64::from(sample_rate_hz.max(1));
        let delay_samples = (self.delay_s / dt).round();
        crate::cueing::StageModel {
            bandwidth_hz: self.bandwidth_hz,
            damping: self.damping,
            delay_s: ((delay_samples - 1.0) * dt).max(0.0),
            position_min: self.position_min,
            position_max: self.position_max,
            acceleration_limit: self.acceleration_limit,
            acceleration_step_limit: f64::INFINITY,
        }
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
        }
    }
}

/// One servo axis, stepped at the sample interval.
#[derive(Clone, Debug)]
pub struct ServoAxis {
    config: ServoConfig,
    ideal: bool,
    position: f64,
    velocity: f64,
    acceleration: f64,
    delay_line: VecDeque<f64>,
    delay_samples: usize,
    command: f64,
    /// Added to the position (a following-error fault), m or rad.
    pub disturbance: f64,
}

impl ServoAxis {
    pub fn new(config: ServoConfig, dt: f64, initial: f64) -> Self {
        let delay_samples = (config.delay_s / dt).round().max(0.0) as usize;
        Self {
            config,
            ideal: false,
            position: initial,
            velocity: 0.0,
            acceleration: 0.0,
            delay_line: VecDeque::from(vec![initial; delay_samples]),
            delay_samples,
            command: initial,
            disturbance: 0.0,
        }
    }

    /// Infinite bandwidth, no delay, no limits.
    pub fn ideal(initial: f64) -> Self {
        let unlimited = ServoConfig {
            bandwidth_hz: f64::INFINITY,
            damping: 1.0,
            delay_s: 0.0,
            position_min: f64::NEG_INFINITY,
            position_max: f64::INFINITY,
            rate_limit: f64::INFINITY,
            acceleration_limit: f64::INFINITY,
        };
        Self {
            ideal: true,
            ..Self::new(unlimited, 1.0, initial)
        }
    }

    pub fn position(&self) -> f64 {
        self.position + self.disturbance
    }
    pub fn velocity(&self) -> f64 {
        self.velocity
    }
    pub fn acceleration(&self) -> f64 {
        self.acceleration
    }
    pub fn following_error(&self) -> f64 {
        self.command - self.position()
    }

    pub fn step(&mut self, dt: f64, command: f64) {
        self.command = command;
        if self.ideal {
            let velocity = (command - self.position) / dt;
            self.acceleration = (velocity - self.velocity) / dt;
            self.velocity = velocity;
            self.position = command;
            return;
        }
        let target = if self.delay_samples == 0 {
            command
        } else {
            self.delay_line.push_back(command);
            self.delay_line.pop_front().unwrap_or(command)
        };
        let c = &self.config;
        let wn = 2.0 * std::f64::consts::PI * c.bandwidth_hz;
        let wanted = wn * wn * (target - self.position) - 2.0 * c.damping * wn * self.velocity;
        let acceleration = wanted.clamp(-c.acceleration_limit, c.acceleration_limit);
        let velocity = (self.velocity + acceleration * dt).clamp(-c.rate_limit, c.rate_limit);
        let mut position = self.position + velocity * dt;
        let mut velocity = velocity;
        if position <= c.position_min || position >= c.position_max {
            position = position.clamp(c.position_min, c.position_max);
            velocity = 0.0;
        }
        self.acceleration = (velocity - self.velocity) / dt;
        self.velocity = velocity;
        self.position = position;
    }
}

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

/// Stage positions: pitch (rad), surge and heave (m).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlatformPose {
    pub pitch: f64,
    pub surge: f64,
    pub heave: f64,
}

impl PlatformPose {
    /// The pose a setpoint carries over the wire (pitch, surge, heave in
    /// f32).
    pub fn from_setpoint(position: [f32; 3]) -> Self {
        Self {
            pitch: f64::from(position[0]),
            surge: f64::from(position[1]),
            heave: f64::from(position[2]),
        }
    }
}

pub struct SimulatedPlatform {
    pub pitch: ServoAxis,
    pub surge: ServoAxis,
    pub heave: ServoAxis,
    pub tunnel: TunnelFan,
}

impl SimulatedPlatform {
    pub fn realistic(dt: f64, initial: PlatformPose, tunnel_speed: f64) -> Self {
        Self::realistic_with_pitch(ServoConfig::pitch_stage(), dt, initial, tunnel_speed)
    }

    /// The realistic platform with another pitch stage: a servo drive's
    /// position loop, as its tuning sheet gives it.
    pub fn realistic_with_pitch(
        pitch: ServoConfig,
        dt: f64,
        initial: PlatformPose,
        tunnel_speed: f64,
    ) -> Self {
        Self {
            pitch: ServoAxis::new(pitch, dt, initial.pitch),
            surge: ServoAxis::new(ServoConfig::linear_stage(), dt, initial.surge),
            heave: ServoAxis::new(ServoConfig::linear_stage(), dt, initial.heave),
            tunnel: TunnelFan::new(
                Self::REALISTIC_FAN.time_constant_s,
                Self::REALISTIC_FAN.max_speed,
                tunnel_speed,
            ),
        }
    }

    /// The realistic fan: 0.7 s lag, 8 m/s at most.
    pub const REALISTIC_FAN: crate::cueing::FanModel = crate::cueing::FanModel {
        time_constant_s: 0.7,
        max_speed: 8.0,
    };

    /// The cueing for this platform: the controller's model of the
    /// realistic stages, or every axis ideal.
    pub fn cueing(ideal: bool, sample_rate_hz: u32) -> crate::cueing::CueingConfig {
        let ideal_config = crate::cueing::CueingConfig::ideal(sample_rate_hz);
        if ideal {
            return ideal_config;
        }
        crate::cueing::CueingConfig {
            pitch: Some(ServoConfig::pitch_stage().model(sample_rate_hz)),
            fan: Some(Self::REALISTIC_FAN),
            surge: Some(ServoConfig::linear_stage().model(sample_rate_hz)),
            ..ideal_config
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
    fn a_step_settles_like_a_second_order_servo_after_its_delay() {
        let dt = 1e-4;
        let config = ServoConfig {
            acceleration_limit: 1e9,
            rate_limit: 1e9,
            ..ServoConfig::pitch_stage()
        };
        let mut axis = ServoAxis::new(config, dt, 0.0);
        let mut trace = Vec::new();
        for _ in 0..5000 {
            axis.step(dt, 0.1);
            trace.push(axis.position());
        }
        // Nothing moves during the 0.5 ms transport delay.
        assert!(trace[..4].iter().all(|p| *p == 0.0));
        // ζ = 0.7: overshoot e^{−πζ/√(1−ζ²)} ≈ 4.6%.
        let peak = trace.iter().copied().fold(0.0, f64::max);
        assert!(
            (peak / 0.1 - 1.046).abs() < 0.01,
            "overshoot {}",
            peak / 0.1
        );
        assert!((trace.last().unwrap() - 0.1).abs() < 1e-6);
    }

    #[test]
    fn limits_bound_rate_acceleration_and_stroke() {
        let dt = 1e-4;
        let mut axis = ServoAxis::new(ServoConfig::linear_stage(), dt, 0.0);
        let mut max_v = 0.0f64;
        for _ in 0..5000 {
            axis.step(dt, 1.0); // far beyond the 20 mm stroke
            max_v = max_v.max(axis.velocity().abs());
        }
        assert!(max_v <= 1.0 + 1e-12);
        assert!(axis.position() <= 0.02 + 1e-12);
        assert!(axis.following_error() > 0.9);
        // The stop at the end of travel is abrupt; before it, the limit holds.
        let mut free = ServoAxis::new(ServoConfig::linear_stage(), dt, 0.0);
        let mut max_free_a = 0.0f64;
        for _ in 0..100 {
            free.step(dt, 0.015);
            max_free_a = max_free_a.max(free.acceleration().abs());
        }
        assert!(max_free_a <= 50.0 + 1e-9, "{max_free_a}");
    }

    #[test]
    fn the_tunnel_is_a_first_order_lag_and_ideal_is_exact() {
        let mut fan = TunnelFan::new(0.7, 8.0, 3.5);
        for _ in 0..7000 {
            fan.step(1e-4, 4.5);
        }
        // After one time constant: 63.2% of the step.
        assert!((fan.speed() - (3.5 + 0.632_120_6)).abs() < 1e-3);
        let mut platform = SimulatedPlatform::ideal(PlatformPose::default(), 3.0);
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
        let mut platform = SimulatedPlatform::ideal(PlatformPose::default(), 3.0);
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
