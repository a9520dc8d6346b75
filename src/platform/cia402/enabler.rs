//! Enabling a CiA 402 drive: the master never assumes a transition
//! happened. [`Enabler`] sends one command, then waits until the
//! statusword shows the state it leads to, and records each state it saw.

use crate::canopen::cia402::{Command, State, decode_statusword};

/// Where the master wants the drive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Goal {
    OperationEnabled,
    /// Switch on disabled, by transitions 5, 6 and 7 (disable operation
    /// first, which a drive takes with its ramp, 0x605C), or fault, which
    /// has the power stage off already: a disable does not reset a fault,
    /// which is the operator's to read.
    Disabled,
}

/// What the master sends next to move toward its goal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Step {
    Send(u16),
    Reached,
}

/// Steps the drive to a goal one observed transition at a time: it sends
/// the command for the state the statusword shows, and records each
/// distinct state seen, so a test sees the path the drive really took.
#[derive(Clone, Debug)]
pub struct Enabler {
    goal: Goal,
    pub seen: Vec<State>,
    /// Fault reset needs bit 7 low before the edge.
    reset_primed: bool,
}

impl Enabler {
    pub fn new(goal: Goal) -> Self {
        Self {
            goal,
            seen: Vec::new(),
            reset_primed: false,
        }
    }

    /// The controlword for the statusword just received; `Err` for a
    /// statusword that codes no state.
    pub fn step(&mut self, statusword: u16) -> Result<Step, u16> {
        let state = decode_statusword(statusword).ok_or(statusword)?;
        if self.seen.last() != Some(&state) {
            self.seen.push(state);
        }
        let command = match (self.goal, state) {
            (Goal::OperationEnabled, State::OperationEnabled)
            | (Goal::Disabled, State::SwitchOnDisabled | State::Fault) => {
                return Ok(Step::Reached);
            }
            (_, State::Fault) => {
                if self.reset_primed {
                    self.reset_primed = false;
                    Command::FaultReset
                } else {
                    self.reset_primed = true;
                    Command::DisableVoltage
                }
            }
            // The drive's own transitions: hold still and wait.
            (_, State::NotReadyToSwitchOn | State::FaultReactionActive) => Command::DisableVoltage,
            (Goal::OperationEnabled, State::SwitchOnDisabled) => Command::Shutdown,
            (Goal::OperationEnabled, State::ReadyToSwitchOn) => Command::SwitchOn,
            (Goal::OperationEnabled, State::SwitchedOn) => Command::EnableOperation,
            (Goal::OperationEnabled, State::QuickStopActive) => Command::DisableVoltage,
            (Goal::Disabled, State::OperationEnabled) => Command::DisableOperation,
            (Goal::Disabled, State::SwitchedOn) => Command::Shutdown,
            (Goal::Disabled, State::ReadyToSwitchOn | State::QuickStopActive) => {
                Command::DisableVoltage
            }
        };
        Ok(Step::Send(command.controlword()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::cia402::{decode_controlword, statusword_state_bits, sw, transition};

    /// A drive that follows the transition table, one transition a cycle.
    fn run(goal: Goal, start: State) -> Vec<State> {
        let mut enabler = Enabler::new(goal);
        let mut state = start;
        let mut previous = 0u16;
        for _ in 0..20 {
            match enabler
                .step(statusword_state_bits(state) | sw::VOLTAGE_ENABLED)
                .unwrap()
            {
                Step::Reached => return enabler.seen,
                Step::Send(cw) => {
                    if let Some(c) = decode_controlword(cw, previous)
                        && let Some(next) = transition(state, c)
                    {
                        state = next;
                    }
                    previous = cw;
                }
            }
        }
        panic!("goal not reached: {:?}", enabler.seen)
    }

    #[test]
    fn the_enabler_walks_every_state_it_observes() {
        use State as S;
        assert_eq!(
            run(Goal::OperationEnabled, S::SwitchOnDisabled),
            [
                S::SwitchOnDisabled,
                S::ReadyToSwitchOn,
                S::SwitchedOn,
                S::OperationEnabled
            ]
        );
        assert_eq!(
            run(Goal::OperationEnabled, S::Fault),
            [
                S::Fault,
                S::SwitchOnDisabled,
                S::ReadyToSwitchOn,
                S::SwitchedOn,
                S::OperationEnabled
            ]
        );
        assert_eq!(
            run(Goal::OperationEnabled, S::QuickStopActive),
            [
                S::QuickStopActive,
                S::SwitchOnDisabled,
                S::ReadyToSwitchOn,
                S::SwitchedOn,
                S::OperationEnabled
            ]
        );
        assert_eq!(
            run(Goal::Disabled, S::OperationEnabled),
            [
                S::OperationEnabled,
                S::SwitchedOn,
                S::ReadyToSwitchOn,
                S::SwitchOnDisabled
            ]
        );
        assert_eq!(
            run(Goal::Disabled, S::QuickStopActive),
            [S::QuickStopActive, S::SwitchOnDisabled]
        );
        // A disable leaves a fault alone.
        assert_eq!(run(Goal::Disabled, S::Fault), [S::Fault]);
    }
}
