//! The stage's motion as the loop can know it without feedback: what the
//! stages do with the commands they were sent. The ideal estimate mirrors
//! the ideal stage exactly (same finite differences, same f32 commands),
//! so with ideal actuators compensation is exact.

use std::collections::VecDeque;

use nalgebra::Vector3;

use super::PlatformCommand;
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

/// The platform's setpoint latch as the host models it: the setpoint
/// computed from sample q drives the stages from sample q + `latency` on
/// (1 in lockstep; a firmware setting on a free-running rig, whose
/// platform shares the balance's sample clock). With it the estimate
/// knows which command each sample was made under, whenever it was sent.
pub struct SetpointLatch {
    latency: u64,
    /// Sent, not yet in force: (sample computed from, command).
    sent: VecDeque<(u64, PlatformCommand)>,
    in_force: PlatformCommand,
}

impl SetpointLatch {
    /// Commands in flight at most: far more than a latency of a few
    /// samples needs, and allocated once.
    const CAPACITY: usize = 1024;

    pub fn new(latency: u32, initial: PlatformCommand) -> Self {
        Self {
            latency: u64::from(latency.max(1)),
            sent: VecDeque::with_capacity(Self::CAPACITY),
            in_force: initial,
        }
    }

    /// A command computed from sample `sequence` went out.
    pub fn sent(&mut self, sequence: u64, command: PlatformCommand) {
        if self.sent.len() == Self::CAPACITY
            && let Some((_, oldest)) = self.sent.pop_front()
        {
            self.in_force = oldest;
        }
        self.sent.push_back((sequence, command));
    }

    /// Whether a command computed from sample `sequence` can still reach
    /// the platform before its tick, the newest sample seen being `newest`.
    pub fn in_time(&self, sequence: u64, newest: u64) -> bool {
        sequence + self.latency > newest
    }

    /// The command the stages were under when sample `sequence` was made.
    pub fn in_force_at(&mut self, sequence: u64) -> &PlatformCommand {
        while let Some(&(from, command)) = self.sent.front() {
            if from + self.latency > sequence {
                break;
            }
            self.in_force = command;
            self.sent.pop_front();
        }
        &self.in_force
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::PlatformPose;

    fn pitch(p: f64) -> PlatformCommand {
        PlatformCommand {
            pose: PlatformPose {
                pitch: p,
                surge: 0.0,
                heave: 0.0,
            },
            tunnel_speed: 3.0,
            horizon_theta: 0.0,
        }
    }

    #[test]
    fn a_setpoint_takes_effect_latency_samples_after_its_sample() {
        let mut latch = SetpointLatch::new(3, pitch(0.0));
        latch.sent(10, pitch(1.0));
        latch.sent(11, pitch(2.0));
        assert_eq!(latch.in_force_at(12).pose.pitch, 0.0);
        assert_eq!(latch.in_force_at(13).pose.pitch, 1.0);
        assert_eq!(latch.in_force_at(14).pose.pitch, 2.0);
        // Sent late (after a stall), a command is in force from its due
        // sample on, whatever came before it.
        latch.sent(20, pitch(3.0));
        assert_eq!(latch.in_force_at(22).pose.pitch, 2.0);
        assert_eq!(latch.in_force_at(40).pose.pitch, 3.0);
    }

    #[test]
    fn in_lockstep_the_command_from_the_last_sample_is_in_force() {
        let mut latch = SetpointLatch::new(1, pitch(0.0));
        for k in 0..5 {
            assert_eq!(latch.in_force_at(k).pose.pitch, k as f64);
            latch.sent(k, pitch(k as f64 + 1.0));
        }
    }
}
