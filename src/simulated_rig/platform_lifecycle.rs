//! The simulated platform's lifecycle, as `firmware-proto/WIRE-FORMAT.md`
//! states it: Disabled, Enabled, QuickStopActive and Fault, which
//! setpoints move the stages in (Enabled only), and a quick stop that
//! brings the stages to rest within their acceleration limits and holds.
//! The host's lifecycle is tested against this, so it follows the spec's
//! table and nothing the host happens to do.

use firmware_proto::{DriveState, PlatformCommand};

use crate::stages::PlatformPose;
use crate::stages::StageDynamics;

/// What a lifecycle command did, for the caller's latch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Transition {
    /// The state did not change (or the command is not the state's).
    None,
    /// Now Enabled: the latch restarts from where the stages stand, so no
    /// line through setpoints from before the disable is continued.
    Enabled,
    /// Left Enabled: setpoints no longer move the stages.
    LeftEnabled,
}

#[derive(Clone, Debug)]
pub struct PlatformLifecycle {
    state: DriveState,
    fault_code: u16,
    /// A fault the rig injected was seen: its onset latches Fault once,
    /// so that FaultReset can clear it.
    fault_seen: bool,
    /// Where the stages are held outside Enabled, per axis: position and
    /// (during a quick stop) the velocity the ramp still has.
    held: [(f64, f64); 3],
    /// The quick stop's deceleration per axis (rad/s², m/s², m/s²).
    deceleration: [f64; 3],
    /// The stages' travel, clamping the quick stop's ramp.
    travel: [(f64, f64); 3],
}

impl PlatformLifecycle {
    /// A platform that starts `Enabled` (the compatibility default until
    /// the host sends Enable) or `Disabled`, its quick stop ramping at
    /// the stages' acceleration limits within their travel.
    pub fn new(enabled_at_start: bool, stages: &StageDynamics, pose: PlatformPose) -> Self {
        Self {
            state: if enabled_at_start {
                DriveState::Enabled
            } else {
                DriveState::Disabled
            },
            fault_code: 0,
            fault_seen: false,
            held: [(pose.pitch, 0.0), (pose.surge, 0.0), (pose.heave, 0.0)],
            deceleration: [stages.pitch, stages.surge, stages.heave].map(|s| s.acceleration_limit),
            travel: [stages.pitch, stages.surge, stages.heave]
                .map(|s| (s.position_min, s.position_max)),
        }
    }

    pub fn state(&self) -> DriveState {
        self.state
    }

    pub fn fault_code(&self) -> u16 {
        self.fault_code
    }

    /// Whether setpoints reach the latch: in Enabled only.
    pub fn accepts_setpoints(&self) -> bool {
        self.state == DriveState::Enabled
    }

    /// A lifecycle command, with the stages' position and velocity now.
    /// RequestIdentity changes no state (the caller answers it).
    pub fn command(
        &mut self,
        command: PlatformCommand,
        position: [f64; 3],
        velocity: [f64; 3],
    ) -> Transition {
        use DriveState::*;
        let before = self.state;
        self.state = match (command, before) {
            (PlatformCommand::Enable, Disabled | QuickStopActive) => Enabled,
            (PlatformCommand::Disable, Enabled | QuickStopActive) => Disabled,
            (PlatformCommand::QuickStop, Enabled) => QuickStopActive,
            (PlatformCommand::FaultReset, Fault) => {
                self.fault_code = 0;
                Disabled
            }
            (_, state) => state,
        };
        match (before, self.state) {
            (Enabled, QuickStopActive) => {
                self.held = std::array::from_fn(|axis| (position[axis], velocity[axis]));
            }
            // Disabled: the stages stop where they stand (a braked stage).
            (Enabled, Disabled) | (QuickStopActive, Disabled) => {
                self.hold_at(position);
            }
            _ => {}
        }
        match (before == Enabled, self.state == Enabled) {
            (false, true) => Transition::Enabled,
            (true, false) => Transition::LeftEnabled,
            _ => Transition::None,
        }
    }

    /// The rig's injected drive fault at this sample: its onset latches
    /// Fault, the stages held where they stand.
    pub fn drive_fault(&mut self, code: Option<u16>, position: [f64; 3]) -> Transition {
        match code {
            Some(code) if !self.fault_seen => {
                self.fault_seen = true;
                let was_enabled = self.state == DriveState::Enabled;
                self.state = DriveState::Fault;
                self.fault_code = code;
                self.hold_at(position);
                if was_enabled {
                    Transition::LeftEnabled
                } else {
                    Transition::None
                }
            }
            _ => Transition::None,
        }
    }

    fn hold_at(&mut self, position: [f64; 3]) {
        self.held = std::array::from_fn(|axis| (position[axis], 0.0));
    }

    /// Where the stages are commanded for the next `dt` outside Enabled:
    /// held, or (QuickStopActive) along the quick stop's ramp, which
    /// decelerates each axis at its limit to rest and holds there.
    /// `None` while Enabled: the latch commands the stages.
    pub fn pose(&mut self, dt: f64) -> Option<PlatformPose> {
        if self.state == DriveState::Enabled {
            return None;
        }
        if self.state == DriveState::QuickStopActive {
            for (axis, (position, velocity)) in self.held.iter_mut().enumerate() {
                let slowed = *velocity
                    - velocity.signum() * velocity.abs().min(self.deceleration[axis] * dt);
                let (lo, hi) = self.travel[axis];
                *position = (*position + 0.5 * (*velocity + slowed) * dt).clamp(lo, hi);
                *velocity = if *position <= lo || *position >= hi {
                    0.0
                } else {
                    slowed
                };
            }
        }
        let [pitch, surge, heave] = self.held.map(|(p, _)| p);
        Some(PlatformPose {
            pitch,
            surge,
            heave,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at_rest() -> PlatformLifecycle {
        PlatformLifecycle::new(
            false,
            &StageDynamics::reference(),
            PlatformPose {
                pitch: 0.0,
                surge: 0.0,
                heave: 0.0,
            },
        )
    }

    /// The spec's transitions, each from every state: what is not in the
    /// table leaves the state alone.
    #[test]
    fn the_states_follow_the_wire_specs_table() {
        use DriveState::*;
        use PlatformCommand as C;
        let cases = [
            (Disabled, C::Enable, Enabled),
            (Disabled, C::QuickStop, Disabled),
            (Disabled, C::FaultReset, Disabled),
            (Enabled, C::QuickStop, QuickStopActive),
            (Enabled, C::Disable, Disabled),
            (Enabled, C::Enable, Enabled),
            (QuickStopActive, C::Disable, Disabled),
            (QuickStopActive, C::Enable, Enabled),
            (Fault, C::Enable, Fault),
            (Fault, C::Disable, Fault),
            (Fault, C::FaultReset, Disabled),
            (Enabled, C::RequestIdentity, Enabled),
        ];
        for (from, command, to) in cases {
            let mut life = at_rest();
            match from {
                Disabled => {}
                Enabled => {
                    life.command(C::Enable, [0.0; 3], [0.0; 3]);
                }
                QuickStopActive => {
                    life.command(C::Enable, [0.0; 3], [0.0; 3]);
                    life.command(C::QuickStop, [0.0; 3], [0.0; 3]);
                }
                Fault => {
                    life.drive_fault(Some(0x2310), [0.0; 3]);
                }
            }
            assert_eq!(life.state(), from);
            life.command(command, [0.0; 3], [0.0; 3]);
            assert_eq!(life.state(), to, "{from:?} + {command:?}");
        }
    }

    /// A quick stop from 2 rad/s at the pitch stage's 20 000 rad/s²
    /// rests after 0.1 ms, having travelled v²/2a = 0.1 mrad, and holds.
    #[test]
    fn a_quick_stop_decelerates_at_the_limit_to_rest_and_holds() {
        let mut life = at_rest();
        life.command(PlatformCommand::Enable, [0.0; 3], [0.0; 3]);
        life.command(PlatformCommand::QuickStop, [0.1, 0.0, 0.0], [2.0, 0.0, 0.0]);
        let dt = 1e-5;
        let mut pitch = Vec::new();
        for _ in 0..30 {
            pitch.push(life.pose(dt).unwrap().pitch);
        }
        let travelled = pitch.last().unwrap() - 0.1;
        assert!(
            (travelled - 2.0f64.powi(2) / (2.0 * 20_000.0)).abs() < 1e-9,
            "{travelled}"
        );
        // At rest from the 10th step on (0.1 ms), and never moving back.
        assert!(pitch.windows(2).all(|w| w[1] >= w[0]));
        assert_eq!(pitch[10], pitch[29]);
        assert!(pitch[8] < pitch[9]);
    }

    #[test]
    fn an_injected_fault_latches_once_and_fault_reset_clears_it() {
        let mut life = at_rest();
        life.command(PlatformCommand::Enable, [0.0; 3], [0.0; 3]);
        assert_eq!(
            life.drive_fault(Some(7), [0.2, 0.0, 0.0]),
            Transition::LeftEnabled
        );
        assert_eq!((life.state(), life.fault_code()), (DriveState::Fault, 7));
        assert_eq!(life.pose(1e-4).unwrap().pitch, 0.2);
        life.command(PlatformCommand::FaultReset, [0.2, 0.0, 0.0], [0.0; 3]);
        // The schedule still says the fault is on; only its onset counts.
        assert_eq!(life.drive_fault(Some(7), [0.2, 0.0, 0.0]), Transition::None);
        assert_eq!((life.state(), life.fault_code()), (DriveState::Disabled, 0));
    }
}
