//! CiA 402's drive profile as both sides of the bus speak it: the power
//! state machine (statusword 0x6041 decoded, controlword 0x6040 encoded,
//! the transition table) and the modes of operation 0x6060/0x6061. The
//! master walks a drive through it; the simulated drive obeys it.

use std::fmt;

/// The states of the CiA 402 power drive system state machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum State {
    NotReadyToSwitchOn,
    SwitchOnDisabled,
    ReadyToSwitchOn,
    SwitchedOn,
    OperationEnabled,
    QuickStopActive,
    FaultReactionActive,
    Fault,
}

impl fmt::Display for State {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            State::NotReadyToSwitchOn => "not ready to switch on",
            State::SwitchOnDisabled => "switch on disabled",
            State::ReadyToSwitchOn => "ready to switch on",
            State::SwitchedOn => "switched on",
            State::OperationEnabled => "operation enabled",
            State::QuickStopActive => "quick stop active",
            State::FaultReactionActive => "fault reaction active",
            State::Fault => "fault",
        };
        f.write_str(s)
    }
}

/// Statusword bits beyond the state.
pub mod sw {
    pub const VOLTAGE_ENABLED: u16 = 1 << 4;
    pub const QUICK_STOP: u16 = 1 << 5;
    pub const WARNING: u16 = 1 << 7;
    pub const REMOTE: u16 = 1 << 9;
    pub const TARGET_REACHED: u16 = 1 << 10;
    pub const INTERNAL_LIMIT: u16 = 1 << 11;
    /// In CSP: the drive follows the target (bit 12).
    pub const DRIVE_FOLLOWS: u16 = 1 << 12;
    /// In CSP: the following error exceeds the window (bit 13).
    pub const FOLLOWING_ERROR: u16 = 1 << 13;
}

/// The state a statusword shows: bits 0-3, 5 and 6 under the masks of
/// CiA 402 (0x4F, or 0x6F where quick stop tells states apart).
pub fn decode_statusword(statusword: u16) -> Option<State> {
    match (statusword & 0x4f, statusword & 0x6f) {
        (0x00, _) => Some(State::NotReadyToSwitchOn),
        (0x40, _) => Some(State::SwitchOnDisabled),
        (0x0f, _) => Some(State::FaultReactionActive),
        (0x08, _) => Some(State::Fault),
        (_, 0x21) => Some(State::ReadyToSwitchOn),
        (_, 0x23) => Some(State::SwitchedOn),
        (_, 0x27) => Some(State::OperationEnabled),
        (_, 0x07) => Some(State::QuickStopActive),
        _ => None,
    }
}

/// The state bits a drive in `state` reports (the simulated drive's side);
/// voltage-enabled and remote are added by the caller.
pub fn statusword_state_bits(state: State) -> u16 {
    match state {
        State::NotReadyToSwitchOn => 0x0000,
        State::SwitchOnDisabled => 0x0040,
        State::ReadyToSwitchOn => 0x0021,
        State::SwitchedOn => 0x0023,
        State::OperationEnabled => 0x0027,
        State::QuickStopActive => 0x0007,
        State::FaultReactionActive => 0x000f,
        State::Fault => 0x0008,
    }
}

/// Device-control commands, coded in controlword bits 7 and 3..0.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Command {
    Shutdown,
    SwitchOn,
    DisableVoltage,
    QuickStop,
    DisableOperation,
    EnableOperation,
    FaultReset,
}

impl Command {
    pub fn controlword(self) -> u16 {
        match self {
            Command::Shutdown => 0x0006,
            Command::SwitchOn => 0x0007,
            Command::DisableVoltage => 0x0000,
            Command::QuickStop => 0x0002,
            Command::DisableOperation => 0x0007,
            Command::EnableOperation => 0x000f,
            Command::FaultReset => 0x0080,
        }
    }
}

/// The command a controlword codes, as a drive reads it. `previous` is the
/// last controlword: fault reset is the rising edge of bit 7. Switch on
/// and disable operation share a code; the state tells them apart.
pub fn decode_controlword(controlword: u16, previous: u16) -> Option<Command> {
    if controlword & 0x80 != 0 {
        return (previous & 0x80 == 0).then_some(Command::FaultReset);
    }
    let c = controlword & 0x0f;
    if c & 0x02 == 0 {
        Some(Command::DisableVoltage)
    } else if c & 0x04 == 0 {
        Some(Command::QuickStop)
    } else if c & 0x07 == 0x06 {
        Some(Command::Shutdown)
    } else if c == 0x07 {
        Some(Command::SwitchOn)
    } else {
        Some(Command::EnableOperation)
    }
}

/// The drive's side: where `command` takes `state` (CiA 402 transitions
/// 2-12 and 15), `None` when it does not apply there. Transitions 0, 1,
/// 13 and 14 are the drive's own and not commanded.
pub fn transition(state: State, command: Command) -> Option<State> {
    use Command as C;
    use State as S;
    match (state, command) {
        (S::SwitchOnDisabled, C::Shutdown) => Some(S::ReadyToSwitchOn),
        (S::ReadyToSwitchOn, C::SwitchOn) => Some(S::SwitchedOn),
        // 0x0F from ready to switch on: through switched on at once.
        (S::ReadyToSwitchOn, C::EnableOperation) => Some(S::SwitchedOn),
        (S::SwitchedOn, C::EnableOperation) => Some(S::OperationEnabled),
        (S::OperationEnabled, C::DisableOperation | C::SwitchOn) => Some(S::SwitchedOn),
        (S::SwitchedOn | S::OperationEnabled, C::Shutdown) => Some(S::ReadyToSwitchOn),
        (
            S::ReadyToSwitchOn | S::SwitchedOn | S::OperationEnabled | S::QuickStopActive,
            C::DisableVoltage,
        ) => Some(S::SwitchOnDisabled),
        (S::ReadyToSwitchOn | S::SwitchedOn, C::QuickStop) => Some(S::SwitchOnDisabled),
        (S::OperationEnabled, C::QuickStop) => Some(S::QuickStopActive),
        (S::QuickStopActive, C::EnableOperation) => Some(S::OperationEnabled),
        (S::Fault, C::FaultReset) => Some(S::SwitchOnDisabled),
        _ => None,
    }
}

/// The mode of operation in 0x6060/0x6061.
pub const MODE_CSP: i8 = 8;

pub fn mode_name(mode: i8) -> &'static str {
    match mode {
        0 => "no mode",
        1 => "profile position",
        3 => "profile velocity",
        4 => "profile torque",
        6 => "homing",
        7 => "interpolated position",
        8 => "cyclic synchronous position",
        9 => "cyclic synchronous velocity",
        10 => "cyclic synchronous torque",
        m if m < 0 => "manufacturer specific",
        _ => "reserved",
    }
}

/// Interpolation time period 0x60C2: value (sub 1) × 10^index (sub 2) s.
/// The exact pair for a period of whole microseconds or milliseconds.
pub fn interpolation_period(seconds: f64) -> Option<(u8, i8)> {
    for index in [-3i8, -4, -5, -6] {
        let value = seconds / 10f64.powi(i32::from(index));
        let rounded = value.round();
        if (1.0..=255.0).contains(&rounded) && (value - rounded).abs() < 1e-9 * value.max(1.0) {
            return Some((rounded as u8, index));
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    // Toshiba TOSVERT VF-S15 CANopen manual, §6.1.2 (after CiA DSP 402-2
    // V3.0 Table 27 and its state diagram): the statusword patterns
    // x0xx 0000 not ready, x1xx 0000 switch on disabled, x01x 0001 ready,
    // x01x 0011 switched on, x01x 0111 operation enabled, x00x 0111 quick
    // stop active, x0xx 1111 fault reaction active, x0xx 1000 fault.
    #[test]
    fn statusword_vectors() {
        for (sw, state) in [
            (0x0000, State::NotReadyToSwitchOn),
            (0x0250, State::SwitchOnDisabled), // with remote and voltage bits
            (0x0040, State::SwitchOnDisabled),
            (0x0221, State::ReadyToSwitchOn),
            (0x0031, State::ReadyToSwitchOn),
            (0x0233, State::SwitchedOn),
            (0x1237, State::OperationEnabled), // 0x1237: CSP drive follows
            (0x0237, State::OperationEnabled),
            (0x0217, State::QuickStopActive),
            (0x021f, State::FaultReactionActive),
            (0x0218, State::Fault),
            (0x0208, State::Fault),
        ] {
            assert_eq!(decode_statusword(sw), Some(state), "{sw:#06x}");
        }
        // Patterns outside the table decode to no state.
        for sw in [0x0001, 0x0003, 0x0041, 0x0027 & !0x1] {
            assert_eq!(decode_statusword(sw), None, "{sw:#06x}");
        }
        for state in [
            State::NotReadyToSwitchOn,
            State::SwitchOnDisabled,
            State::ReadyToSwitchOn,
            State::SwitchedOn,
            State::OperationEnabled,
            State::QuickStopActive,
            State::FaultReactionActive,
            State::Fault,
        ] {
            let bits = statusword_state_bits(state) | sw::VOLTAGE_ENABLED | sw::REMOTE;
            assert_eq!(decode_statusword(bits), Some(state));
        }
    }

    // ABB FEPL-02 manual, "Communication profiles" (p. 79): the command
    // coding of controlword bits 7, 3..0: shutdown 0 x 1 1 0, switch on
    // 0 0 1 1 1, disable voltage 0 x x 0 x, quick stop 0 x 0 1 x, disable
    // operation 0 0 1 1 1, enable operation 0 1 1 1 1, fault reset rising
    // edge of bit 7.
    #[test]
    fn controlword_vectors() {
        assert_eq!(Command::Shutdown.controlword(), 0x06);
        assert_eq!(Command::SwitchOn.controlword(), 0x07);
        assert_eq!(Command::EnableOperation.controlword(), 0x0f);
        assert_eq!(Command::DisableVoltage.controlword(), 0x00);
        assert_eq!(Command::QuickStop.controlword(), 0x02);
        assert_eq!(Command::FaultReset.controlword(), 0x80);
        for (cw, command) in [
            (0x06, Command::Shutdown),
            (0x0e, Command::Shutdown),
            (0x07, Command::SwitchOn),
            (0x0f, Command::EnableOperation),
            (0x1f, Command::EnableOperation),
            (0x00, Command::DisableVoltage),
            (0x0d, Command::DisableVoltage),
            (0x02, Command::QuickStop),
            (0x0b, Command::QuickStop),
        ] {
            assert_eq!(decode_controlword(cw, 0), Some(command), "{cw:#04x}");
        }
        assert_eq!(decode_controlword(0x80, 0x00), Some(Command::FaultReset));
        assert_eq!(decode_controlword(0x80, 0x80), None);
    }

    #[test]
    fn interpolation_period_pairs() {
        assert_eq!(interpolation_period(1e-3), Some((1, -3)));
        assert_eq!(interpolation_period(2e-3), Some((2, -3)));
        assert_eq!(interpolation_period(250e-6), Some((25, -5)));
        assert_eq!(interpolation_period(500e-6), Some((5, -4)));
        assert_eq!(interpolation_period(1e-6), Some((1, -6)));
        assert_eq!(interpolation_period(0.5), None);
        assert_eq!(mode_name(MODE_CSP), "cyclic synchronous position");
    }
}
