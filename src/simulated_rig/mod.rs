//! The simulated rig: a balance that speaks the real wire protocol over
//! real transports, so the controller's real code paths run against it.
//!
//! The parts: a simulated locust (eq 4.10 driven by the relative flow it
//! actually receives), the sensor (payload loads by Newton–Euler, inverse
//! calibration, 24-bit counts), the platform and tunnel (the stages' own
//! model, [`crate::stages::PlatformModel`]), and fault injection, assembled into [`SimulatedRig`] and served
//! over ptys by [`serve_serial`].

pub mod cia402_drive;
mod config;
mod fault_injection;
mod locust;
mod mock_balance;
mod platform_lifecycle;
mod rig;
mod sensor;

pub(crate) use config::simulated_rig;
pub use config::{RawSim, RigConfigError};
pub use fault_injection::{FaultState, InjectedFault, PlatformFaults, SensorFaults};
pub use locust::{LocustSimConfig, LocustTruth, SimulatedLocust};

pub use mock_balance::{
    MockBalanceOptions, MockOutcome, MockReport, NetftOptions, NetftOutput, NetftReport,
    SharedDrive, TRUTH_RECORD_LEN, parse_truth, serve_can, serve_netft, serve_serial,
};
pub use platform_lifecycle::{PlatformLifecycle, Transition};
pub use rig::{RigConfig, RigTruth, SimulatedRig};
pub use sensor::{
    ADC_FULL_SCALE, SensorConfig, SimulatedSensor, body_to_sensor, payload_sensor_wrench,
};
