//! A run on the rig: the loop over a link to real or mock devices, and
//! the routes that feed it. The CLI maps arguments onto this and prints
//! what it reports; the loop's decisions live in [`link::LinkCore`], a
//! core with no I/O that a test drives with a fake clock and fake devices.

pub mod check;
pub mod csp;
pub mod drive;
pub mod lifecycle;
pub mod link;
pub mod replay;
pub mod trim_move;

pub use drive::{
    DeviceOpenFailed, DriveOutcome, FaultNeedsALink, MockLink, Operator, Pace, Route, RunNote,
    check_in_process, drive_devices, drive_in_process, drive_mock,
};
pub use link::{BatchStep, LinkCore, LinkKind, LinkReport, LinkStop};
