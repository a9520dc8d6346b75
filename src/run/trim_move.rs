//! The slow move from wherever the stages stand to trim, before payload
//! calibration and before any trial. Nothing is assumed about the start:
//! the platform's own feedback says where it is. The profile is a
//! minimum-jerk (quintic) blend on each axis, over one duration long
//! enough that every axis keeps within its speed, its acceleration and
//! the balance-range rule: the payload's inertial load stays a small
//! share of the balance's range, so the insect feels no jerk and the
//! balance never saturates on the way.

use crate::rig::HostRig;
use crate::stages::PlatformPose;

/// Peak speed of the move on pitch, rad/s, and on surge and heave, m/s:
/// slow enough to watch.
pub const MOVE_SPEED: [f64; 3] = [0.2, 0.01, 0.01];

/// The share of the balance's range the move's payload load may take.
pub const MOVE_BALANCE_SHARE: f64 = 0.05;

/// Shortest move, s: a stage standing at trim already still gets a
/// settled start.
pub const MIN_MOVE_S: f64 = 0.05;

/// A quintic's peak speed and acceleration over unit distance and unit
/// time: 15/8 and 10/sqrt(3).
const QUINTIC_PEAK_SPEED: f64 = 1.875;
const QUINTIC_PEAK_ACCELERATION: f64 = 5.773_502_691_896_258;

/// A move from `from` to `to` in `duration_s`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrimMove {
    pub from: [f64; 3],
    pub to: [f64; 3],
    pub duration_s: f64,
}

impl TrimMove {
    /// The move from `from` to `to` whose peaks keep within `speed`
    /// (per axis) and `acceleration` (per axis, e.g. a share of the
    /// balance's range as payload acceleration).
    pub fn plan(
        from: PlatformPose,
        to: PlatformPose,
        speed: [f64; 3],
        acceleration: [f64; 3],
    ) -> Self {
        let from = [from.pitch, from.surge, from.heave];
        let to = [to.pitch, to.surge, to.heave];
        let mut duration_s = MIN_MOVE_S;
        for axis in 0..3 {
            let distance = (to[axis] - from[axis]).abs();
            if distance == 0.0 {
                continue;
            }
            if speed[axis] > 0.0 {
                duration_s = duration_s.max(QUINTIC_PEAK_SPEED * distance / speed[axis]);
            }
            if acceleration[axis] > 0.0 {
                duration_s = duration_s
                    .max((QUINTIC_PEAK_ACCELERATION * distance / acceleration[axis]).sqrt());
            }
        }
        Self {
            from,
            to,
            duration_s,
        }
    }

    /// The move from `from` to `to` within [`MOVE_SPEED`] and, as the
    /// payload's inertial load, [`MOVE_BALANCE_SHARE`] of the balance's
    /// range on each axis.
    pub fn within_limits(from: PlatformPose, to: PlatformPose, host: &HostRig) -> Self {
        let acceleration = host
            .acceleration_at_full_scale()
            .map(|a| MOVE_BALANCE_SHARE * a);
        Self::plan(from, to, MOVE_SPEED, acceleration)
    }

    /// The pose `t_s` after the move began (held at its end after).
    pub fn at(&self, t_s: f64) -> PlatformPose {
        let s = (t_s / self.duration_s).clamp(0.0, 1.0);
        let blend = s * s * s * (10.0 + s * (-15.0 + 6.0 * s));
        let p = |axis: usize| self.from[axis] + (self.to[axis] - self.from[axis]) * blend;
        PlatformPose {
            pitch: p(0),
            surge: p(1),
            heave: p(2),
        }
    }

    pub fn finished(&self, t_s: f64) -> bool {
        t_s >= self.duration_s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose(pitch: f64, surge: f64, heave: f64) -> PlatformPose {
        PlatformPose {
            pitch,
            surge,
            heave,
        }
    }

    /// The quintic's peaks, by finite differences of the profile itself,
    /// against the limits the plan was given: the binding limit is met to
    /// within the differencing error and the other is kept.
    #[test]
    fn the_move_keeps_every_axis_within_its_speed_and_acceleration() {
        let from = pose(0.0, 0.002, -0.001);
        let to = pose(0.2119, 0.0, 0.0);
        let speed = [0.2, 0.01, 0.01];
        let acceleration = [0.5, 0.05, 0.05];
        let plan = TrimMove::plan(from, to, speed, acceleration);
        // Pitch binds on speed: 1.875 * 0.2119 / 0.2.
        assert!((plan.duration_s - 1.875 * 0.2119 / 0.2).abs() < 1e-12);
        let dt = 1e-4;
        let steps = (plan.duration_s / dt).ceil() as usize + 2;
        let track = |axis: usize| -> Vec<f64> {
            (0..steps)
                .map(|i| {
                    let p = plan.at(i as f64 * dt);
                    [p.pitch, p.surge, p.heave][axis]
                })
                .collect()
        };
        for axis in 0..3 {
            let x = track(axis);
            let v_peak = x
                .windows(2)
                .map(|w| ((w[1] - w[0]) / dt).abs())
                .fold(0.0, f64::max);
            let a_peak = x
                .windows(3)
                .map(|w| ((w[2] - 2.0 * w[1] + w[0]) / (dt * dt)).abs())
                .fold(0.0, f64::max);
            assert!(
                v_peak <= speed[axis] * (1.0 + 1e-6),
                "axis {axis}: {v_peak}"
            );
            assert!(
                a_peak <= acceleration[axis] * (1.0 + 1e-3),
                "axis {axis}: {a_peak}"
            );
        }
        let pitch = track(0);
        let v_pitch = pitch
            .windows(2)
            .map(|w| ((w[1] - w[0]) / dt).abs())
            .fold(0.0, f64::max);
        assert!((v_pitch - 0.2).abs() < 1e-4, "{v_pitch}");
        // Exact ends, at rest.
        assert_eq!(plan.at(0.0), from);
        assert_eq!(plan.at(plan.duration_s), to);
        assert_eq!(plan.at(plan.duration_s + 1.0), to);
    }

    /// A long way with a tight acceleration bound: the acceleration binds,
    /// T = sqrt(5.7735 d / a).
    #[test]
    fn an_acceleration_bound_sets_the_duration_when_it_binds() {
        let plan = TrimMove::plan(
            pose(0.0, 0.0, 0.0),
            pose(0.5, 0.0, 0.0),
            [10.0; 3],
            [0.1; 3],
        );
        let expected = (QUINTIC_PEAK_ACCELERATION * 0.5 / 0.1_f64).sqrt();
        assert!((plan.duration_s - expected).abs() < 1e-12);
        assert!(!plan.finished(expected * 0.99) && plan.finished(expected));
    }
}
