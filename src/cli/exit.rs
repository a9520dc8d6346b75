//! The exit status contract: a script running a day of sessions tells a
//! flight from a fault by the status alone. Commands return what happened
//! ([`Outcome`], or an error whose type says what was refused);
//! [`ExitStatus::of`] is the one place that turns that into a status, and
//! `src/main.rs` the one that exits with it.

use std::path::PathBuf;

use crate::control::{SessionEnd, TrialEnd};
use crate::files::FileError;
use crate::model::ModelFileError;
use crate::run::check::FailureKind;

/// What a command that ran to its end did.
#[derive(Debug)]
pub enum Outcome {
    /// It did what it was asked.
    Done,
    /// A session (`tether run`, `tether replay --to-platform`), however
    /// it ended.
    Run(RunReport),
    /// `tether monitor`: how many states it received.
    Monitored { received: u64 },
    /// `tether check`: the kind of the first check that failed, if any.
    Checked {
        first_failure: Option<crate::run::check::FailureKind>,
    },
}

/// How a session ended, and where its log is.
#[derive(Debug)]
pub struct RunReport {
    /// The log's first file.
    pub log: PathBuf,
    /// From the experiment's state once the drive was over.
    pub end: SessionEnd,
    /// An operator stopped the session (Ctrl-C, SIGTERM, `tether ctl stop`).
    pub operator_stop: bool,
    /// The log writer failed (a full disk): what it said.
    pub log_failure: Option<String>,
}

/// Defines [`ExitStatus`] with each status's line in `--help`'s table, so
/// that the table is the enum and cannot drift from it.
macro_rules! exit_statuses {
    ($($(#[$doc:meta])* $name:ident = $code:literal => $help:literal,)*) => {
        /// `tether`'s exit statuses. Documented in `--help`
        /// ([`exit_status_help`]) and docs/exit-codes.md; a value once
        /// given is never reused.
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        #[repr(u8)]
        pub enum ExitStatus {
            $($(#[$doc])* $name = $code,)*
        }

        impl ExitStatus {
            /// Every status, in the order of the table.
            pub const ALL: &[ExitStatus] = &[$(ExitStatus::$name,)*];

            /// Its line in `--help`'s table.
            pub fn help(self) -> &'static str {
                match self {
                    $(ExitStatus::$name => $help,)*
                }
            }
        }
    };
}

exit_statuses! {
    /// The command did what it was asked; a session ended as planned (its
    /// trials, protocol, playback or duration done, or an operator's stop).
    Success = 0 => "done; a session ended as planned (an operator's stop included)",
    /// Any other error (a failed link mid-run, an unreadable log, ...).
    Error = 1 => "any other error",
    /// Arguments refused (clap's own usage errors exit 2 too).
    BadArguments = 2 => "arguments refused (a recording of that --name exists, too)",
    /// A config, model, protocol or playback file refused (or unreadable).
    BadConfig = 3 => "a config, model, protocol or playback file refused",
    /// A device (serial port, CAN interface, mock process) failed to open.
    DeviceOpen = 4 => "a device (port, CAN interface, mock process) failed to open",
    /// `tether monitor` received no state, `tether ctl` found no run: no
    /// `tether run` on that rig name.
    NoRun = 5 => "no run on that rig (monitor received no state; ctl found no run)",
    /// A session stopped on a sensor fault: a saturated channel, the ADC
    /// fault flag or a non-finite measurement.
    SensorFault = 10 => "session stopped on a SENSOR FAULT (saturation, ADC fault flag)",
    /// A session stopped on its balance stream: a stall, a gap past the
    /// gap policy, too many bad frames (a CRC storm), or a balance off
    /// its rate.
    StreamFault = 11 => "session stopped on its STREAM (stall, gap, CRC storm, balance off its rate)",
    /// A session stopped on the platform: a drive fault or a lost heartbeat.
    PlatformFault = 12 => "session stopped on a PLATFORM FAULT (drive fault, heartbeat lost)",
    /// The log could not keep up or could not be written (a full disk):
    /// data was lost.
    LogLost = 13 => "LOG LOST: the log fell behind or could not be written (disk full)",
    /// The payload-calibration phase could not fit the payload.
    CalibrationFailed = 14 => "the payload calibration failed",
}

/// The status a panic exits with (Rust's own), which no result maps to.
pub const PANIC_STATUS: u8 = 101;

/// The table `--help` ends with: every [`ExitStatus`], then a panic's.
pub fn exit_status_help() -> String {
    let mut table = String::from("Exit status:\n");
    for status in ExitStatus::ALL {
        table.push_str(&format!("  {:<3} {}\n", *status as u8, status.help()));
    }
    table.push_str(&format!(
        "  {PANIC_STATUS:<3} a panic (a bug: please report it)\nSee docs/exit-codes.md."
    ));
    table
}

/// Arguments refused, naming the option.
#[derive(Debug, thiserror::Error)]
#[error("{option}: {problem}")]
pub struct BadArgument {
    pub option: String,
    pub problem: String,
}

impl BadArgument {
    pub fn new(option: impl Into<String>, problem: impl Into<String>) -> Self {
        Self {
            option: option.into(),
            problem: problem.into(),
        }
    }
}

/// A run whose recording would replace one that exists: refused, since
/// no recording is ever overwritten.
#[derive(Debug, thiserror::Error)]
#[error(
    "{} exists: a recording is never replaced; give this run another --name or --out-dir",
    path.display()
)]
pub struct RecordingExists {
    pub path: PathBuf,
}

pub use crate::run::DeviceOpenFailed;

/// No `tether run` on the rig a monitor or a `ctl` named.
#[derive(Debug, thiserror::Error)]
#[error("no tether run publishes on rig '{rig}' (is it running, and under that --rig?)")]
pub struct NoRunOnRig {
    pub rig: String,
}

impl ExitStatus {
    /// The status of a command's result.
    pub fn of(result: &anyhow::Result<Outcome>) -> Self {
        match result {
            Ok(Outcome::Done) => Self::Success,
            Ok(Outcome::Monitored { received }) => {
                if *received == 0 {
                    Self::NoRun
                } else {
                    Self::Success
                }
            }
            Ok(Outcome::Run(report)) => Self::of_run(report),
            Ok(Outcome::Checked { first_failure }) => match first_failure {
                None => Self::Success,
                Some(FailureKind::Identity) => Self::BadConfig,
                Some(FailureKind::Stream) => Self::StreamFault,
                Some(FailureKind::Sensor) => Self::SensorFault,
                Some(FailureKind::Platform) => Self::PlatformFault,
            },
            Err(error) => Self::of_error(error),
        }
    }

    /// A session's fault first (it stopped motion), then a log that failed
    /// after the session ended.
    pub fn of_run(report: &RunReport) -> Self {
        match report.end {
            SessionEnd::Fault(cause) => Self::of_fault(cause),
            SessionEnd::CalibrationFailed => Self::CalibrationFailed,
            SessionEnd::AsPlanned if report.log_failure.is_some() => Self::LogLost,
            SessionEnd::AsPlanned => Self::Success,
        }
    }

    fn of_fault(cause: TrialEnd) -> Self {
        match cause {
            TrialEnd::SensorFault | TrialEnd::NonFiniteMeasurement => Self::SensorFault,
            TrialEnd::StreamStall | TrialEnd::StreamGap | TrialEnd::StreamDegraded => {
                Self::StreamFault
            }
            // Setpoints lost on the platform's link.
            TrialEnd::PlatformFault | TrialEnd::LinkGap => Self::PlatformFault,
            TrialEnd::LogLost => Self::LogLost,
            TrialEnd::Operator => Self::Success,
            // Trial ends that never stop a session on a fault.
            TrialEnd::LeftEnvelope | TrialEnd::TimeLimit | TrialEnd::StoppedFlying => Self::Error,
        }
    }

    /// What an error's type says was refused, searched along its chain
    /// (a context or a wrapping error keeps the cause's type).
    fn of_error(error: &anyhow::Error) -> Self {
        if error.downcast_ref::<DeviceOpenFailed>().is_some() {
            return Self::DeviceOpen;
        }
        if error.downcast_ref::<NoRunOnRig>().is_some() {
            return Self::NoRun;
        }
        if error.downcast_ref::<BadArgument>().is_some()
            || error.downcast_ref::<RecordingExists>().is_some()
        {
            return Self::BadArguments;
        }
        let refused_file = error.downcast_ref::<FileError>().is_some()
            || error.downcast_ref::<ModelFileError>().is_some()
            || error
                .chain()
                .any(|e| e.is::<FileError>() || e.is::<ModelFileError>());
        if refused_file {
            return Self::BadConfig;
        }
        Self::Error
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use anyhow::Context;

    #[test]
    fn an_error_keeps_its_status_under_contexts() {
        let file = FileError::invalid(std::path::Path::new("rig.toml"), "sim.rate", "too high");
        let error = anyhow::Error::new(file).context("while starting");
        assert_eq!(ExitStatus::of(&Err(error)), ExitStatus::BadConfig);
        let device: anyhow::Result<()> = Err(anyhow::anyhow!("no such file"));
        let error = device
            .context(DeviceOpenFailed {
                device: "balance /dev/ttyX".into(),
            })
            .context("the run")
            .unwrap_err();
        assert_eq!(ExitStatus::of(&Err(error)), ExitStatus::DeviceOpen);
        let plain = anyhow::anyhow!("something else");
        assert_eq!(ExitStatus::of(&Err(plain)), ExitStatus::Error);
    }

    #[test]
    fn a_session_s_status_is_its_fault_then_its_log() {
        let report = |end, log_failure: Option<&str>| RunReport {
            log: PathBuf::from("x.mcap"),
            end,
            operator_stop: false,
            log_failure: log_failure.map(str::to_string),
        };
        let status = |end, failure| ExitStatus::of(&Ok(Outcome::Run(report(end, failure))));
        assert_eq!(status(SessionEnd::AsPlanned, None), ExitStatus::Success);
        assert_eq!(
            status(SessionEnd::AsPlanned, Some("disk full")),
            ExitStatus::LogLost
        );
        assert_eq!(
            status(SessionEnd::Fault(TrialEnd::StreamStall), Some("disk full")),
            ExitStatus::StreamFault
        );
        assert_eq!(
            status(SessionEnd::Fault(TrialEnd::PlatformFault), None),
            ExitStatus::PlatformFault
        );
        assert_eq!(
            status(SessionEnd::CalibrationFailed, None),
            ExitStatus::CalibrationFailed
        );
    }
}
