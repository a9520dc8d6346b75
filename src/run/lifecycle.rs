//! The platform's lifecycle around the loop: identify the devices, find
//! where the stage stands, enable it, and at the end stop it (quick stop
//! first after a fault) and disable it. Every transition is observed in
//! the platform's own heartbeat; nothing is assumed. The slow move to
//! trim runs inside the loop, on the sample clock (`LinkCore`).

use std::time::Duration;

use firmware_proto::{
    BalanceIdentity, DriveState, PROTOCOL_VERSION, PlatformCommand, PlatformIdentity,
};

use crate::balance::{BalanceError, BalanceSource};
use crate::control::RunSetup;
use crate::platform::{Platform, PlatformError};
use crate::rig::HostRig;
use crate::stages::PlatformPose;

/// How long the devices get to answer RequestIdentity, and the platform
/// to report its first heartbeat and pose.
pub const IDENTIFY_TIMEOUT: Duration = Duration::from_secs(2);

/// How long the platform gets to report a state it was commanded to.
pub const STATE_TIMEOUT: Duration = Duration::from_secs(1);

/// How often a request no device has answered is repeated: a device
/// that was not listening yet.
const ASK_AGAIN: Duration = Duration::from_millis(200);

/// A device that does not match the rig config, named by field.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum IdentityMismatch {
    #[error("the {device} speaks wire protocol version {found}; this host speaks {expected}")]
    Protocol {
        device: &'static str,
        found: u8,
        expected: u8,
    },
    #[error(
        "the balance streams at {found} Hz (BalanceIdentity.sample_rate_hz); the rig config's balance.sample_rate_hz is {expected}"
    )]
    BalanceRate { found: u32, expected: u32 },
    #[error(
        "balance channel {channel}: {found} counts per unit (BalanceIdentity.counts_per_unit[{channel}]); the rig config's balance.calibration.{key} is {expected}"
    )]
    CountsPerUnit {
        channel: usize,
        key: &'static str,
        found: f32,
        expected: f64,
    },
    #[error(
        "the balance's stored calibration (BalanceIdentity.calibration) differs from the rig config's balance.calibration.matrix at row {row}, column {column}: {found} against {expected}"
    )]
    Matrix {
        row: usize,
        column: usize,
        found: f32,
        expected: f64,
    },
    #[error(
        "the platform's setpoint latch is {found} ticks (PlatformIdentity.latch_ticks); the rig config's platform.setpoint_latency_samples is {expected}"
    )]
    Latch { found: u32, expected: u32 },
    #[error(
        "the platform's latch runs on a {found} Hz sample clock (PlatformIdentity.sample_rate_hz); the rig config's balance.sample_rate_hz is {expected}"
    )]
    PlatformRate { found: u32, expected: u32 },
}

/// Why the lifecycle could not go on; the run stops with the stage left
/// as it was found (or stopped and disabled, at the end).
#[derive(Debug, thiserror::Error)]
pub enum LifecycleError {
    #[error("the balance sent no BalanceIdentity within {} s of RequestIdentity", waited.as_secs_f64())]
    NoBalanceIdentity { waited: Duration },
    #[error("the platform sent no PlatformIdentity within {} s of RequestIdentity", waited.as_secs_f64())]
    NoPlatformIdentity { waited: Duration },
    #[error("the platform sent no PlatformHeartbeat within {} s", waited.as_secs_f64())]
    NoHeartbeat { waited: Duration },
    #[error(
        "the platform sent no PlatformFeedback within {} s: the host must know where the stage stands before it moves it",
        waited.as_secs_f64()
    )]
    NoPose { waited: Duration },
    #[error(
        "the platform reports Fault (code {code:#06x}) before the run: clear its cause, then its fault (FaultReset), and start again"
    )]
    FaultAtStart { code: u16 },
    #[error(
        "the platform did not report {awaited:?} within {} s of {command:?} (its last heartbeat said {last:?})",
        waited.as_secs_f64()
    )]
    StateTimeout {
        awaited: DriveState,
        command: PlatformCommand,
        waited: Duration,
        last: Option<DriveState>,
    },
    #[error(transparent)]
    Mismatch(#[from] IdentityMismatch),
    #[error(transparent)]
    Platform(#[from] PlatformError),
    #[error(transparent)]
    Balance(#[from] BalanceError),
}

/// The balance's identity against the rig config's sample rate and
/// calibration.
pub fn check_balance(
    identity: &BalanceIdentity,
    sample_rate_hz: u32,
    host: &HostRig,
) -> Result<(), IdentityMismatch> {
    if identity.protocol_version != PROTOCOL_VERSION {
        return Err(IdentityMismatch::Protocol {
            device: "balance",
            found: identity.protocol_version,
            expected: PROTOCOL_VERSION,
        });
    }
    if identity.sample_rate_hz != sample_rate_hz {
        return Err(IdentityMismatch::BalanceRate {
            found: identity.sample_rate_hz,
            expected: sample_rate_hz,
        });
    }
    let calibration = &host.calibration;
    for channel in 0..6 {
        let found = identity.counts_per_unit[channel];
        let expected = calibration.counts_per_unit[channel];
        if !same_f32(found, expected) {
            return Err(IdentityMismatch::CountsPerUnit {
                channel,
                key: if channel < 3 {
                    "counts_per_N"
                } else {
                    "counts_per_N_m"
                },
                found,
                expected,
            });
        }
    }
    if let Some(matrix) = &identity.calibration {
        for (row, values) in matrix.iter().enumerate() {
            for (column, &found) in values.iter().enumerate() {
                let expected = calibration.matrix[(row, column)];
                if !same_f32(found, expected) {
                    return Err(IdentityMismatch::Matrix {
                        row,
                        column,
                        found,
                        expected,
                    });
                }
            }
        }
    }
    Ok(())
}

/// The platform's identity against the rig config's sample rate and
/// latch.
pub fn check_platform(
    identity: &PlatformIdentity,
    sample_rate_hz: u32,
    host: &HostRig,
) -> Result<(), IdentityMismatch> {
    if identity.protocol_version != PROTOCOL_VERSION {
        return Err(IdentityMismatch::Protocol {
            device: "platform",
            found: identity.protocol_version,
            expected: PROTOCOL_VERSION,
        });
    }
    if identity.latch_ticks != host.setpoint_latency_samples {
        return Err(IdentityMismatch::Latch {
            found: identity.latch_ticks,
            expected: host.setpoint_latency_samples,
        });
    }
    if identity.sample_rate_hz != sample_rate_hz {
        return Err(IdentityMismatch::PlatformRate {
            found: identity.sample_rate_hz,
            expected: sample_rate_hz,
        });
    }
    Ok(())
}

/// Whether a value the device holds in f32 is the config's f64, to the
/// f32's own precision.
fn same_f32(found: f32, expected: f64) -> bool {
    let found = f64::from(found);
    (found - expected).abs() <= 1e-6 * expected.abs().max(1e-30) || found == expected
}

/// What bring-up found.
#[derive(Clone, Debug, PartialEq)]
pub struct BroughtUp {
    /// `None` for a balance that speaks no identity (RDT).
    pub balance: Option<BalanceIdentity>,
    pub platform: PlatformIdentity,
    /// Where the stage stood, by its own feedback.
    pub start_pose: PlatformPose,
    /// The state the platform was found in.
    pub found: DriveState,
}

/// What the devices said of themselves before anything moved or
/// streamed, not yet held against the config.
#[derive(Clone, Debug, PartialEq)]
pub struct Identified {
    /// `None` for a balance that speaks no identity (RDT).
    pub balance: Option<BalanceIdentity>,
    pub platform: PlatformIdentity,
    /// Where the stage stood, by its own feedback.
    pub start_pose: PlatformPose,
    /// The state its heartbeat reported, and the fault code with it.
    pub found: DriveState,
    pub fault_code: u16,
}

/// Identifies both devices, each asked again until it answers, and reads
/// the stage's heartbeat and pose. The balance is not streaming yet; the
/// platform reports its heartbeat and pose whatever it is doing. `now`
/// reads the host's clock.
pub fn identify(
    balance: &mut dyn BalanceSource,
    platform: &mut dyn Platform,
    now: &dyn Fn() -> u64,
) -> Result<Identified, LifecycleError> {
    let ask_balance =
        firmware_proto::Message::BalanceCommand(firmware_proto::BalanceCommand::RequestIdentity);
    let started = now();
    let mut asked = None::<u64>;
    loop {
        let elapsed = Duration::from_nanos(now().saturating_sub(started));
        let status = *platform.poll()?;
        let balance_identity = balance.identity();
        let balance_known = balance_identity.is_some() || !balance.answers_identity();
        if let (true, Some(p), Some(heartbeat), Some(feedback)) = (
            balance_known,
            status.identity,
            status.heartbeat,
            status.feedback,
        ) {
            return Ok(Identified {
                balance: balance_identity,
                platform: p,
                start_pose: PlatformPose::from_setpoint(feedback.position),
                found: heartbeat.state,
                fault_code: heartbeat.fault_code,
            });
        }
        if elapsed > IDENTIFY_TIMEOUT {
            let waited = IDENTIFY_TIMEOUT;
            return Err(if !balance_known {
                LifecycleError::NoBalanceIdentity { waited }
            } else if status.identity.is_none() {
                LifecycleError::NoPlatformIdentity { waited }
            } else if status.heartbeat.is_none() {
                LifecycleError::NoHeartbeat { waited }
            } else {
                LifecycleError::NoPose { waited }
            });
        }
        if asked.is_none_or(|at| Duration::from_nanos(now().saturating_sub(at)) > ASK_AGAIN) {
            if !balance_known {
                balance.send(&ask_balance)?;
            }
            if status.identity.is_none() {
                platform.control(PlatformCommand::RequestIdentity)?;
            }
            asked = Some(now());
        }
        // The balance's port is read for its identity; nothing streams yet.
        balance.poll(Duration::from_millis(2), &mut |_, _| {})?;
    }
}

/// Identifies both devices and checks them against the config, finds the
/// stage's pose and enables it, each step observed.
pub fn bring_up(
    balance: &mut dyn BalanceSource,
    platform: &mut dyn Platform,
    setup: &RunSetup,
    now: &dyn Fn() -> u64,
) -> Result<BroughtUp, LifecycleError> {
    let seen = identify(balance, platform, now)?;
    if let Some(b) = &seen.balance {
        check_balance(b, setup.sample_rate_hz, &setup.host)?;
    }
    check_platform(&seen.platform, setup.sample_rate_hz, &setup.host)?;
    if seen.found == DriveState::Fault {
        return Err(LifecycleError::FaultAtStart {
            code: seen.fault_code,
        });
    }
    if seen.found != DriveState::Enabled {
        command_and_observe(platform, PlatformCommand::Enable, DriveState::Enabled, now)?;
    }
    Ok(BroughtUp {
        balance: seen.balance,
        platform: seen.platform,
        start_pose: seen.start_pose,
        found: seen.found,
    })
}

/// Sends `command` and waits until the platform's heartbeat reports
/// `awaited`.
pub fn command_and_observe(
    platform: &mut dyn Platform,
    command: PlatformCommand,
    awaited: DriveState,
    now: &dyn Fn() -> u64,
) -> Result<Duration, LifecycleError> {
    platform.control(command)?;
    let sent = now();
    // A heartbeat counted before the command may still say the old state.
    let before = platform.poll()?.heartbeat.map(|h| h.counter);
    loop {
        let status = *platform.poll()?;
        let waited = Duration::from_nanos(now().saturating_sub(sent));
        if let Some(heartbeat) = status.heartbeat
            && Some(heartbeat.counter) != before
            && heartbeat.state == awaited
        {
            return Ok(waited);
        }
        if waited > STATE_TIMEOUT {
            return Err(LifecycleError::StateTimeout {
                awaited,
                command,
                waited: STATE_TIMEOUT,
                last: status.heartbeat.map(|h| h.state),
            });
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Leaves the platform safe: after a fault a quick stop first, then
/// disabled, each observed. What was done, for the run's output.
pub fn wind_down(
    platform: &mut dyn Platform,
    after_fault: bool,
    now: &dyn Fn() -> u64,
) -> Result<String, LifecycleError> {
    let state = platform.poll()?.heartbeat.map(|h| h.state);
    let mut done = Vec::new();
    if after_fault && state == Some(DriveState::Enabled) {
        let took = command_and_observe(
            platform,
            PlatformCommand::QuickStop,
            DriveState::QuickStopActive,
            now,
        )?;
        done.push(format!(
            "quick stop (QuickStopActive after {:.1} ms)",
            took.as_secs_f64() * 1e3
        ));
    } else if after_fault && state == Some(DriveState::Fault) {
        // A faulted platform stays in Fault; the quick stop is sent all
        // the same, in case its fault left the stages powered.
        platform.control(PlatformCommand::QuickStop)?;
        done.push("quick stop sent to the faulted platform".into());
    }
    match platform.poll()?.heartbeat.map(|h| h.state) {
        Some(DriveState::Disabled) => done.push("found disabled".into()),
        Some(DriveState::Fault) => done.push("left in Fault, as the platform reports it".into()),
        _ => {
            let took = command_and_observe(
                platform,
                PlatformCommand::Disable,
                DriveState::Disabled,
                now,
            )?;
            done.push(format!(
                "disabled (Disabled after {:.1} ms)",
                took.as_secs_f64() * 1e3
            ));
        }
    }
    Ok(done.join(", then "))
}
