//! One stage's servo as both sides run it: the simulated rig moves its
//! stages by it and the host's stage estimate predicts them by it, so the
//! two agree by construction. Here, below both, so that the controller
//! does not import the simulation for it.
//!
//! A second-order servo with bandwidth, damping, transport delay and
//! position, rate and acceleration limits, reporting its following error.
//! It runs its own position loop faster than the balance samples, as
//! drives do, and spreads each setpoint linearly over its updates: at a
//! low sample rate a setpoint is a ramp, not a jerk.

use std::collections::VecDeque;

use super::ServoConfig;

/// One servo axis, stepped at the sample interval and updated within it
/// at its position loop's rate.
#[derive(Clone, Debug)]
pub struct ServoAxis {
    config: ServoConfig,
    ideal: bool,
    position: f64,
    velocity: f64,
    acceleration: f64,
    /// Targets on their way through the transport delay, one an update.
    delay_line: VecDeque<f64>,
    updates_per_step: u32,
    /// The last setpoint: the next one's ramp starts there.
    command: f64,
    /// Added to the position (a following-error fault), m or rad.
    pub disturbance: f64,
}

impl ServoAxis {
    pub fn new(config: ServoConfig, dt: f64, initial: f64) -> Self {
        let (updates_per_step, update_s) = config.updates(dt);
        let delay_updates = (config.delay_s / update_s).round().max(0.0) as usize;
        Self {
            config,
            ideal: false,
            position: initial,
            velocity: 0.0,
            acceleration: 0.0,
            delay_line: VecDeque::from(vec![initial; delay_updates]),
            updates_per_step,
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
            update_rate_hz: 1.0,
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

    /// One sample interval `dt` under a new setpoint, ramped to from the
    /// last over the interval's updates.
    pub fn step(&mut self, dt: f64, command: f64) {
        let previous = std::mem::replace(&mut self.command, command);
        if self.ideal {
            let velocity = (command - self.position) / dt;
            self.acceleration = (velocity - self.velocity) / dt;
            self.velocity = velocity;
            self.position = command;
            return;
        }
        let n = self.updates_per_step;
        let update_s = dt / f64::from(n);
        for j in 1..=n {
            // At the last update exactly the setpoint.
            let ramp = if j == n {
                command
            } else {
                previous + (command - previous) * f64::from(j) / f64::from(n)
            };
            // Out of the delay line first, so that it never grows.
            let target = match self.delay_line.pop_front() {
                Some(delayed) => {
                    self.delay_line.push_back(ramp);
                    delayed
                }
                None => ramp,
            };
            self.update(update_s, target);
        }
    }

    /// One update of the position loop, `dt` long.
    fn update(&mut self, dt: f64, target: f64) {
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

    /// A second method: a servo stepped at 1 kHz is the same servo
    /// stepped at its 10 kHz position loop's rate, fed the linear ramp
    /// between the 1 kHz setpoints, bit for bit, delay included.
    #[test]
    fn a_setpoint_at_1_khz_is_the_10_khz_servo_fed_its_ramp() {
        let config = ServoConfig::pitch_stage();
        let (slow_dt, fast_dt) = (1e-3, 1e-4);
        let mut slow = ServoAxis::new(config, slow_dt, 0.1);
        let mut fast = ServoAxis::new(config, fast_dt, 0.1);
        let mut previous = 0.1;
        for k in 1..400 {
            let t = f64::from(k) * slow_dt;
            let setpoint = 0.1 + 0.2 * (2.0 * std::f64::consts::PI * 15.0 * t).sin();
            slow.step(slow_dt, setpoint);
            for j in 1..=10 {
                let ramp = if j == 10 {
                    setpoint
                } else {
                    previous + (setpoint - previous) * f64::from(j) / 10.0
                };
                fast.step(fast_dt, ramp);
            }
            previous = setpoint;
            assert_eq!(
                (slow.position(), slow.velocity(), slow.acceleration()),
                (fast.position(), fast.velocity(), fast.acceleration()),
                "at sample {k}"
            );
        }
        // And it moved: the 15 Hz motion through a 100 Hz servo.
        assert!(slow.velocity().abs() > 1.0, "{}", slow.velocity());
    }

    /// A step in the setpoint at 1 kHz is a ramp to the servo, so its
    /// acceleration changes by a tenth of a held step's jerk each update.
    #[test]
    fn a_setpoint_step_at_1_khz_jerks_the_servo_a_tenth_as_hard() {
        let config = ServoConfig {
            delay_s: 0.0,
            ..ServoConfig::pitch_stage()
        };
        let held = ServoConfig {
            update_rate_hz: 1_000.0,
            ..config
        };
        let wn = 2.0 * std::f64::consts::PI * config.bandwidth_hz;
        let step = 1e-3;
        let mut ramped = ServoAxis::new(config, 1e-3, 0.0);
        let mut stepped = ServoAxis::new(held, 1e-3, 0.0);
        ramped.step(1e-3, step);
        stepped.step(1e-3, step);
        // The held servo answers with the whole ωn²·Δc at once. The ramp's
        // updates, seen through the 10 kHz servo it equals (above), each
        // change the acceleration by a tenth of that at most.
        assert!((stepped.acceleration() - wn * wn * step).abs() < 1e-9);
        let mut jumps = ServoAxis::new(config, 1e-4, 0.0);
        let mut largest_jump = 0.0f64;
        let mut last = 0.0;
        for j in 1..=10 {
            jumps.step(1e-4, step * f64::from(j) / 10.0);
            largest_jump = largest_jump.max((jumps.acceleration() - last).abs());
            last = jumps.acceleration();
        }
        assert!(
            largest_jump <= 0.1 * wn * wn * step * (1.0 + 1e-9),
            "{largest_jump}"
        );
        assert_eq!(ramped.acceleration(), jumps.acceleration());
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
}
