//! Cueing: how the rig's stages give the insect the relative flow the
//! equations ask for (DESIGN.md, "Cueing").
//!
//! The flow angle goes to the pitch stage and the speed is split: its slow
//! part to the tunnel fan, its fast part to the surge stage, whose stroke is
//! a few centimetres. Real actuators lag, and a closed loop through a lag
//! is a different (here: unstable) system, so each axis is driven through
//! the inverse of its known dynamics, with the desired motion extrapolated
//! over the axis's transport delay. With ideal actuators the cueing is the
//! identity and the loop is exactly free flight.
//!
//! The surge's washout needs no compromise of the flow: the fan is asked
//! for a little more speed when the surge is forward of centre, and the
//! surge's velocity is always the desired speed minus the fan's modelled
//! speed, so the sum stays what the equations asked for.
//!
//! Sans-I/O and allocation-free: one call per sample on the loop thread.

use crate::stages::{FanModel, PlatformPose, ServoConfig, Stages};

/// Where the desired flow angle's acceleration is cut off, Hz.
const ACCELERATION_CUTOFF_HZ: f64 = 200.0;

/// The controller's model of one stage: a second-order servo with a
/// transport delay, within a stroke.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageModel {
    pub bandwidth_hz: f64,
    pub damping: f64,
    pub delay_s: f64,
    pub position_min: f64,
    pub position_max: f64,
    /// The drive's acceleration limit; the cueing brakes at half of it.
    pub acceleration_limit: f64,
    /// The largest jump in the stage's acceleration one position-loop
    /// update may ask for, rad/s² (or m/s²): a target step Δc jerks a
    /// servo by ωn²·Δc once its delay has passed, and the balance must
    /// measure the payload's inertial answer on top of the flight's own
    /// loads.
    pub acceleration_step_limit: f64,
    /// The period of the stage's position loop, s, over whose updates it
    /// ramps to each setpoint: a setpoint's step is spread over the
    /// sample interval's updates.
    pub update_period_s: f64,
}

impl StageModel {
    /// What the cueing knows of `servo` stepped at `sample_rate_hz`, as
    /// an identification would find it: each update acts on its target
    /// with the position of the update before, so the effective delay is
    /// one update shorter than the delay line.
    pub fn of_servo(servo: &ServoConfig, sample_rate_hz: u32) -> Self {
        let dt = 1.0 / f64::from(sample_rate_hz.max(1));
        let (_, update_s) = servo.updates(dt);
        let delay_updates = (servo.delay_s / update_s).round();
        Self {
            bandwidth_hz: servo.bandwidth_hz,
            damping: servo.damping,
            delay_s: ((delay_updates - 1.0) * update_s).max(0.0),
            position_min: servo.position_min,
            position_max: servo.position_max,
            acceleration_limit: servo.acceleration_limit,
            acceleration_step_limit: f64::INFINITY,
            update_period_s: update_s,
        }
    }

    /// The command that makes the servo's output follow a motion with
    /// this position, velocity and acceleration once its delay has passed:
    /// `y + 2ζ/ωn·ẏ + ÿ/ωn²`, all extrapolated over the delay.
    #[inline]
    fn inverse(&self, position: f64, velocity: f64, acceleration: f64) -> f64 {
        let wn = 2.0 * std::f64::consts::PI * self.bandwidth_hz;
        let h = self.delay_s;
        let y = position + velocity * h + 0.5 * acceleration * h * h;
        let ydot = velocity + acceleration * h;
        (y + 2.0 * self.damping / wn * ydot + acceleration / (wn * wn))
            .clamp(self.position_min, self.position_max)
    }

    /// The largest command step over a sample interval `dt`, from
    /// `acceleration_step_limit`: the stage takes it in
    /// `dt / update_period_s` updates (one at least).
    fn command_step_limit(&self, dt: f64) -> f64 {
        let wn = 2.0 * std::f64::consts::PI * self.bandwidth_hz;
        let updates = (dt / self.update_period_s).round().max(1.0);
        updates * self.acceleration_step_limit / (wn * wn)
    }
}

/// How the rig is cued. `None` for an axis means it follows its command
/// exactly and at once.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CueingConfig {
    pub sample_rate_hz: u32,
    pub pitch: Option<StageModel>,
    /// The fan; a lagging fan needs the surge stage.
    pub fan: Option<FanModel>,
    pub surge: Option<StageModel>,
    /// Where the speed splits between fan and surge, Hz: the surge takes
    /// what is faster, within its stroke.
    pub split_hz: f64,
}

impl CueingConfig {
    /// Every axis ideal: pitch is alpha, the tunnel is U, surge stays home.
    pub fn ideal(sample_rate_hz: u32) -> Self {
        Self {
            sample_rate_hz,
            pitch: None,
            fan: None,
            surge: None,
            split_hz: 5.0,
        }
    }

    /// The cueing through `stages` at `sample_rate_hz`: the inverse of
    /// the pitch and surge servos and the fan's lag, or every axis ideal.
    pub fn for_stages(stages: &Stages, sample_rate_hz: u32) -> Self {
        let ideal = Self::ideal(sample_rate_hz);
        match stages {
            Stages::Ideal => ideal,
            Stages::Modelled(d) => Self {
                pitch: Some(StageModel::of_servo(&d.pitch, sample_rate_hz)),
                fan: Some(d.fan),
                surge: Some(StageModel::of_servo(&d.surge, sample_rate_hz)),
                ..ideal
            },
        }
    }
}

/// The flow the equations ask for at the next sample, with its rates.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DesiredFlow {
    pub alpha: f64,
    pub alpha_rate: f64,
    pub speed: f64,
    /// Pitch attitude for a visual horizon, rad.
    pub theta: f64,
}

/// The stages' motion as the cueing planned it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlannedMotion {
    /// rad, rad/s and rad/s²
    pub pitch: f64,
    pub pitch_rate: f64,
    pub pitch_acceleration: f64,
    /// m and m/s
    pub surge: f64,
    pub surge_velocity: f64,
    /// The fan's modelled speed, m/s.
    pub fan_speed: f64,
}

/// What the platform should do after a sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlatformCommand {
    pub pose: PlatformPose,
    pub tunnel_speed: f64,
    pub horizon_theta: f64,
}

#[derive(Clone, Debug)]
pub struct Cueing {
    config: CueingConfig,
    dt: f64,
    /// The fan's modelled speed at the next sample, m/s.
    fan_speed: f64,
    /// The slow part of the desired speed: what the fan is asked to track.
    slow_speed: Option<f64>,
    /// The surge's planned motion: position (m) and velocity (m/s).
    surge_position: f64,
    surge_velocity: f64,
    /// Last sample's desired alpha rate, for its acceleration.
    previous_alpha_rate: Option<f64>,
    /// The desired alpha's acceleration, low-passed, rad/s².
    alpha_acceleration: f64,
    /// Where the pitch stage should be, rad (its command leads this), and
    /// its rate over the last sample, rad/s: what the stage did, if it
    /// tracked.
    planned_pitch: f64,
    planned_pitch_rate: f64,
    /// The last pitch command, rad: the next steps from it.
    pitch_command: f64,
}

impl Cueing {
    /// Starts at rest with the stages at `pose` and the fan settled at
    /// `tunnel_speed`.
    pub fn new(config: CueingConfig, pose: PlatformPose, tunnel_speed: f64) -> Self {
        Self {
            dt: 1.0 / f64::from(config.sample_rate_hz.max(1)),
            config,
            fan_speed: tunnel_speed,
            slow_speed: None,
            surge_position: pose.surge,
            surge_velocity: 0.0,
            previous_alpha_rate: None,
            alpha_acceleration: 0.0,
            planned_pitch: pose.pitch,
            planned_pitch_rate: 0.0,
            pitch_command: pose.pitch,
        }
    }

    pub fn config(&self) -> &CueingConfig {
        &self.config
    }

    /// The fan's modelled speed, m/s.
    pub fn fan_speed(&self) -> f64 {
        self.fan_speed
    }

    /// The motion the stages were last asked for: where a return starts
    /// from.
    pub fn planned_motion(&self) -> PlannedMotion {
        PlannedMotion {
            pitch: self.planned_pitch,
            pitch_rate: self.planned_pitch_rate,
            pitch_acceleration: self.alpha_acceleration,
            surge: self.surge_position,
            surge_velocity: self.surge_velocity,
            fan_speed: self.fan_speed,
        }
    }

    /// Commands that move the stages along a planned motion: `pose`, with
    /// (velocity, acceleration) of pitch and of surge.
    pub fn drive_stages(
        &self,
        pose: &PlatformPose,
        pitch: (f64, f64),
        surge: (f64, f64),
    ) -> PlatformPose {
        let (velocity, acceleration) = pitch;
        let pitch = self.config.pitch.map_or(pose.pitch, |stage| {
            self.within_step(&stage, stage.inverse(pose.pitch, velocity, acceleration))
        });
        let (velocity, acceleration) = surge;
        let surge = self.config.surge.map_or(pose.surge, |stage| {
            stage.inverse(pose.surge, velocity, acceleration)
        });
        PlatformPose {
            pitch,
            surge,
            heave: pose.heave,
        }
    }

    /// A pitch command no further from the last than one setpoint may
    /// jerk the stage. A trial's lead can run ahead of that limit for
    /// samples on end (the lower the sample rate, the larger each step it
    /// asks for), so what follows the trial (a return, a hold) is held to
    /// it as well, or its first command would jump by what the limit had
    /// refused: 44 mrad at 5 kHz, saturating the balance.
    fn within_step(&self, stage: &StageModel, wanted: f64) -> f64 {
        // (max and min, not clamp: bounds that are not numbers must not
        // panic the loop.)
        let step = stage.command_step_limit(self.dt);
        wanted
            .max(self.pitch_command - step)
            .min(self.pitch_command + step)
    }

    /// Whether the fan's modelled speed is within `tolerance` (m/s) of
    /// `speed`: a trial must not start on a fan still running down.
    pub fn fan_settled_at(&self, speed: f64, tolerance: f64) -> bool {
        (self.fan_speed - speed).abs() <= tolerance
    }

    /// A command some other part of the loop sent (a return, a hold):
    /// the fan model follows it, and the next [`cue`](Self::cue) starts
    /// from rest where it left the stages.
    pub fn follow(&mut self, command: &PlatformCommand) {
        self.step_fan(command.tunnel_speed);
        self.slow_speed = None;
        self.previous_alpha_rate = None;
        self.alpha_acceleration = 0.0;
        self.surge_position = command.pose.surge;
        self.surge_velocity = 0.0;
        self.planned_pitch = command.pose.pitch;
        self.planned_pitch_rate = 0.0;
        self.pitch_command = command.pose.pitch;
    }

    fn step_fan(&mut self, command: f64) {
        self.fan_speed = match self.config.fan {
            Some(fan) => {
                let command = command.clamp(0.0, fan.max_speed);
                let blend = 1.0 - (-self.dt / fan.time_constant_s).exp();
                self.fan_speed + (command - self.fan_speed) * blend
            }
            None => command,
        };
    }

    /// The command for the next sample interval.
    #[inline]
    pub fn cue(&mut self, desired: &DesiredFlow, home: &PlatformPose) -> PlatformCommand {
        let dt = self.dt;
        let pitch = match self.config.pitch {
            None => desired.alpha,
            Some(stage) => {
                // The rate carries the measured force straight through, so
                // its difference would close a fast loop: stage
                // acceleration → the payload's imperfectly compensated
                // inertial load → force → rate → command. The acceleration
                // is low-passed well above the wing beat's harmonics and
                // well below that loop.
                let raw = self
                    .previous_alpha_rate
                    .map_or(0.0, |previous| (desired.alpha_rate - previous) / dt);
                let blend = 1.0 - (-dt * 2.0 * std::f64::consts::PI * ACCELERATION_CUTOFF_HZ).exp();
                self.alpha_acceleration += (raw - self.alpha_acceleration) * blend;
                // One bad sample (a setpoint the platform dropped as late
                // leaves its compensation off by the latch's line) gives the
                // rate a spike, and its lead a command step the stage
                // answers with a jerk the balance cannot measure. What the
                // limit refuses is cueing error, logged as such.
                self.within_step(
                    &stage,
                    stage.inverse(desired.alpha, desired.alpha_rate, self.alpha_acceleration),
                )
            }
        };
        self.pitch_command = pitch;
        self.previous_alpha_rate = Some(desired.alpha_rate);
        self.planned_pitch_rate = (desired.alpha - self.planned_pitch) / dt;
        self.planned_pitch = desired.alpha;
        let (tunnel_speed, surge) = match (self.config.fan, self.config.surge) {
            (Some(fan), Some(surge)) => self.split_speed(desired.speed, &fan, &surge),
            // A lagging fan without a surge stage, or an ideal fan: the
            // tunnel takes the whole speed.
            _ => {
                self.step_fan(desired.speed);
                (desired.speed, home.surge)
            }
        };
        PlatformCommand {
            pose: PlatformPose {
                pitch,
                surge,
                heave: home.heave,
            },
            tunnel_speed,
            horizon_theta: desired.theta,
        }
    }

    /// Fan and surge commands for a desired speed.
    fn split_speed(&mut self, speed: f64, fan: &FanModel, surge: &StageModel) -> (f64, f64) {
        let dt = self.dt;
        // The slow part, a first-order low pass; the fan is driven through
        // its inverse (lead by its time constant) so that it tracks it.
        // From rest, the slow part starts where the fan is, so the fan's
        // command runs on smoothly and the surge takes up the difference.
        let previous_slow = self.slow_speed.unwrap_or(self.fan_speed);
        let blend = 1.0 - (-dt * 2.0 * std::f64::consts::PI * self.config.split_hz).exp();
        let slow = previous_slow + (speed - previous_slow) * blend;
        self.slow_speed = Some(slow);
        let slow_rate = (slow - previous_slow) / dt;
        // Washout: a surge forward of centre asks the fan for more, so the
        // surge's velocity turns back. Critically damped with the fan's
        // lag: x'' + x'/τ + (k/τ)·x = forcing, k = 1/(4τ).
        let tau = fan.time_constant_s;
        let washout = self.surge_position / (4.0 * tau);
        let tunnel = (slow + tau * slow_rate + washout).clamp(0.0, fan.max_speed);
        self.step_fan(tunnel);
        // Whatever the fan will not deliver at the next sample, the surge
        // adds.
        // Planned within 90% of the stroke, never faster than it can brake
        // to a stop before the end: the servo must not reach the end stop,
        // whose impact the balance would feel. What that refuses is
        // cueing error, and is logged as such.
        let centre = 0.5 * (surge.position_min + surge.position_max);
        let half = 0.45 * (surge.position_max - surge.position_min);
        let braking = 0.5 * surge.acceleration_limit;
        let x = self.surge_position;
        let room = |distance: f64| (2.0 * braking * distance.max(0.0)).sqrt();
        let velocity =
            (speed - self.fan_speed).clamp(-room(x - (centre - half)), room(centre + half - x));
        let acceleration = (velocity - self.surge_velocity) / dt;
        self.surge_velocity = velocity;
        self.surge_position = (x + velocity * dt).clamp(centre - half, centre + half);
        let command = surge.inverse(self.surge_position, velocity, acceleration);
        (tunnel, command)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stages::{ServoAxis, TunnelFan};

    /// RMS error of the simulated pitch stage following a 20 Hz, 5°
    /// wing-beat-like alpha, commanded directly or through the cueing.
    fn pitch_tracking_rms(compensated: bool) -> f64 {
        let rate = 10_000;
        let dt = 1.0 / f64::from(rate);
        let servo = ServoConfig::pitch_stage();
        let mut config = CueingConfig::ideal(rate);
        config.pitch = compensated.then(|| StageModel::of_servo(&servo, rate));
        let home = PlatformPose {
            pitch: 0.2,
            ..PlatformPose::default()
        };
        let mut cueing = Cueing::new(config, home, 3.0);
        let mut axis = ServoAxis::new(servo, dt, 0.2);
        let omega = 2.0 * std::f64::consts::PI * 20.0;
        let amplitude = 5f64.to_radians();
        let mut sum = 0.0;
        let mut n = 0;
        for k in 0..4000 {
            // The motion wanted at sample k+1, as the loop knows it then.
            let t = f64::from(k + 1) * dt;
            let desired = DesiredFlow {
                alpha: 0.2 + amplitude * (omega * t).sin(),
                alpha_rate: amplitude * omega * (omega * t).cos(),
                speed: 3.0,
                theta: 0.0,
            };
            let command = cueing.cue(&desired, &home);
            axis.step(dt, command.pose.pitch);
            if k >= 1000 {
                sum += (axis.position() - desired.alpha).powi(2);
                n += 1;
            }
        }
        (sum / f64::from(n)).sqrt()
    }

    /// A one-sample spike in the desired rate (a force spike through the
    /// flow angle's rate) moves the command by the step limit at most,
    /// and where no step reaches the limit the command is the unlimited
    /// one bit for bit.
    #[test]
    fn a_rate_spike_moves_the_pitch_command_by_the_step_limit_at_most() {
        let rate = 10_000;
        let mut stage = StageModel::of_servo(&ServoConfig::pitch_stage(), rate);
        let home = PlatformPose {
            pitch: 0.2,
            ..PlatformPose::default()
        };
        let commands = |stage: StageModel, spike: f64| {
            let mut config = CueingConfig::ideal(rate);
            config.pitch = Some(stage);
            let mut cueing = Cueing::new(config, home, 3.0);
            (0..200)
                .map(|k| {
                    let t = f64::from(k) / f64::from(rate);
                    let desired = DesiredFlow {
                        alpha: 0.2 + 0.01 * t,
                        alpha_rate: 0.01 + if k == 100 { spike } else { 0.0 },
                        speed: 3.0,
                        theta: 0.0,
                    };
                    cueing.cue(&desired, &home).pose.pitch
                })
                .collect::<Vec<_>>()
        };
        let unlimited = commands(stage, 4.4);
        stage.acceleration_step_limit = 2000.0;
        let wn = 2.0 * std::f64::consts::PI * stage.bandwidth_hz;
        let limit = 2000.0 / (wn * wn);
        let limited = commands(stage, 4.4);
        let free_step = (unlimited[100] - unlimited[99]).abs();
        assert!(
            free_step > 5.0 * limit,
            "the spike stepped only {free_step} rad"
        );
        for k in 1..limited.len() {
            assert!((limited[k] - limited[k - 1]).abs() <= limit * (1.0 + 1e-12));
        }
        assert!(((limited[100] - limited[99]).abs() - limit).abs() < 1e-12);
        assert_eq!(limited[..100], unlimited[..100]);
        assert_eq!(
            commands(stage, 0.0),
            commands(
                StageModel {
                    acceleration_step_limit: f64::INFINITY,
                    ..stage
                },
                0.0
            )
        );
    }

    /// At 1 kHz a stage with a 10 kHz position loop takes a setpoint in
    /// ten updates, so one setpoint may step ten times as far for the
    /// same jerk; a stage whose loop is no faster than the samples may not.
    #[test]
    fn the_step_limit_spreads_over_the_position_loops_updates() {
        let mut stage = StageModel::of_servo(&ServoConfig::pitch_stage(), 1_000);
        stage.acceleration_step_limit = 2000.0;
        let wn = 2.0 * std::f64::consts::PI * stage.bandwidth_hz;
        let per_update = 2000.0 / (wn * wn);
        assert!((stage.update_period_s - 1e-4).abs() < 1e-15);
        assert!((stage.command_step_limit(1e-3) - 10.0 * per_update).abs() < 1e-15);
        assert!((stage.command_step_limit(1e-4) - per_update).abs() < 1e-15);
        let held = StageModel {
            update_period_s: 1e-3,
            ..stage
        };
        assert!((held.command_step_limit(1e-3) - per_update).abs() < 1e-15);
        // The delay the cueing extrapolates over: the 0.5 ms line less one
        // update, at either rate.
        assert!((stage.delay_s - 4e-4).abs() < 1e-15, "{}", stage.delay_s);
        let ten_khz = StageModel::of_servo(&ServoConfig::pitch_stage(), 10_000);
        assert!(
            (ten_khz.delay_s - 4e-4).abs() < 1e-15,
            "{}",
            ten_khz.delay_s
        );
    }

    #[test]
    fn inverting_the_pitch_stage_cuts_its_tracking_error_tenfold() {
        let direct = pitch_tracking_rms(false);
        let compensated = pitch_tracking_rms(true);
        println!(
            "pitch stage on a 20 Hz, 5 deg motion: RMS error {:.4} deg direct, {:.4} deg through its inverse",
            direct.to_degrees(),
            compensated.to_degrees()
        );
        // A 100 Hz, ζ 0.7 stage with 0.5 ms delay lags a 20 Hz motion by
        // ~20°: an error of 2·sin(10°) ≈ 0.35 of the amplitude at the
        // peak, ~0.24 RMS.
        assert!(
            direct > 0.2 * 5f64.to_radians(),
            "direct {:.4} deg",
            direct.to_degrees()
        );
        assert!(
            compensated < direct / 10.0,
            "direct {:.4} deg, compensated {:.4} deg",
            direct.to_degrees(),
            compensated.to_degrees()
        );
    }

    #[test]
    fn fan_and_surge_together_deliver_the_speed_and_the_surge_washes_out() {
        let rate = 10_000;
        let dt = 1.0 / f64::from(rate);
        let surge_servo = ServoConfig::linear_stage();
        let config = CueingConfig {
            fan: Some(FanModel {
                time_constant_s: 0.7,
                max_speed: 8.0,
            }),
            surge: Some(StageModel::of_servo(&surge_servo, rate)),
            ..CueingConfig::ideal(rate)
        };
        let home = PlatformPose::default();
        let mut cueing = Cueing::new(config, home, 3.0);
        let mut fan = TunnelFan::new(0.7, 8.0, 3.0);
        let mut surge = ServoAxis::new(surge_servo, dt, 0.0);
        // A ramp of 0.5 m/s over 0.3 s with a 20 Hz, 0.05 m/s ripple: a
        // trial's speed, which the fan alone would lag by 0.7 s.
        let wanted = |t: f64| {
            3.0 + 0.5 * (t / 0.3).min(1.0) + 0.05 * (2.0 * std::f64::consts::PI * 20.0 * t).sin()
        };
        let (mut worst, mut worst_surge) = (0.0f64, 0.0f64);
        for k in 0..60_000 {
            let t = f64::from(k + 1) * dt;
            let desired = DesiredFlow {
                alpha: 0.0,
                alpha_rate: 0.0,
                speed: wanted(t),
                theta: 0.0,
            };
            let command = cueing.cue(&desired, &home);
            fan.step(dt, command.tunnel_speed);
            surge.step(dt, command.pose.surge);
            let delivered = fan.speed() + surge.velocity();
            if k > 100 {
                worst = worst.max((delivered - desired.speed).abs());
            }
            worst_surge = worst_surge.max(surge.position().abs());
        }
        println!(
            "fan and surge: worst speed error {worst:.2e} m/s, surge reached {:.1} mm, {:.3} mm after 6 s",
            worst_surge * 1e3,
            surge.position().abs() * 1e3
        );
        // The fan alone would be 0.5·e^{-0.3/0.7} ≈ 0.33 m/s short at the
        // ramp's end.
        assert!(worst < 0.01, "worst speed error {worst} m/s");
        assert!(worst_surge < 0.02, "surge reached {worst_surge} m");
        // After 6 s the surge is back near centre.
        assert!(surge.position().abs() < 1e-3, "{}", surge.position());
    }

    #[test]
    fn ideal_axes_pass_the_flow_through() {
        let mut cueing = Cueing::new(CueingConfig::ideal(10_000), PlatformPose::default(), 3.0);
        let desired = DesiredFlow {
            alpha: 0.21,
            alpha_rate: 3.0,
            speed: 3.3,
            theta: 0.05,
        };
        let command = cueing.cue(&desired, &PlatformPose::default());
        assert_eq!(command.pose.pitch, 0.21);
        assert_eq!(command.tunnel_speed, 3.3);
        assert_eq!(command.pose.surge, 0.0);
        assert_eq!(command.horizon_theta, 0.05);
    }
}
