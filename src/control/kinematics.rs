//! The stage's motion as the loop can know it without feedback: what the
//! stages do with the commands they were sent. The ideal estimate mirrors
//! the ideal stage exactly (same finite differences, same f32 commands),
//! so with ideal actuators compensation is exact.

use nalgebra::Vector3;

use crate::compensation::PlatformKinematics;
use crate::sim::{PlatformPose, SimulatedPlatform};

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

/// The stage's motion for compensation and the flow the insect got, as
/// the loop can know them from the commands it sent: the ideal stage's,
/// or a model of the realistic stages run on those commands (the same
/// servo and fan models the simulated rig has). Exact in lockstep with a
/// model that is the plant; a real rig's would be corrected by the
/// platform's feedback, which is not done yet.
pub enum StageEstimate {
    Ideal(IdealStageEstimate),
    Modelled {
        platform: Box<SimulatedPlatform>,
        dt: f64,
    },
}

impl StageEstimate {
    pub fn new(ideal: bool, dt: f64, pose: PlatformPose, tunnel_speed: f64) -> Self {
        if ideal {
            Self::Ideal(IdealStageEstimate::new(dt, pose.pitch))
        } else {
            Self::Modelled {
                platform: Box::new(SimulatedPlatform::realistic(dt, pose, tunnel_speed)),
                dt,
            }
        }
    }

    /// The stages' state at the next sample under the command in force for
    /// it (as sent, in f32), and the flow they give: angle (rad), speed
    /// (m/s).
    pub fn apply(&mut self, position: [f32; 3], tunnel: f32) -> (PlatformKinematics, (f64, f64)) {
        match self {
            Self::Ideal(ideal) => (
                ideal.apply(f64::from(position[0])),
                (f64::from(position[0]), f64::from(tunnel)),
            ),
            Self::Modelled { platform, dt } => {
                let pose = PlatformPose {
                    pitch: f64::from(position[0]),
                    surge: f64::from(position[1]),
                    heave: f64::from(position[2]),
                };
                platform.step(*dt, pose, f64::from(tunnel));
                let (alpha, speed, _) = platform.relative_flow();
                (platform.kinematics(), (alpha, speed))
            }
        }
    }
}
