//! The stage's motion as the loop can know it without feedback: what an
//! ideal stage does with the commands it was sent. It mirrors the ideal
//! stage exactly (same finite differences, same f32 commands), so with
//! ideal actuators compensation is exact; realistic stages need the
//! platform's feedback instead.

use nalgebra::Vector3;

use crate::compensation::PlatformKinematics;

#[derive(Clone, Copy, Debug)]
pub struct IdealStageEstimate {
    dt: f64,
    position: f64,
    velocity: f64,
    acceleration: f64,
}

impl IdealStageEstimate {
    pub fn new(dt: f64, initial_pitch: f64) -> Self {
        Self {
            dt,
            position: initial_pitch,
            velocity: 0.0,
            acceleration: 0.0,
        }
    }

    /// The stage's state at the next sample, the pitch command in force
    /// for it being `pitch`.
    pub fn apply(&mut self, pitch: f64) -> PlatformKinematics {
        let velocity = (pitch - self.position) / self.dt;
        self.acceleration = (velocity - self.velocity) / self.dt;
        self.velocity = velocity;
        self.position = pitch;
        PlatformKinematics {
            pitch: self.position,
            pitch_rate: self.velocity,
            pitch_acceleration: self.acceleration,
            linear_acceleration: Vector3::zeros(),
        }
    }
}
