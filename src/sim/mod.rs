//! The simulated rig: a balance that speaks the real wire protocol over
//! real transports, so the controller's real code paths run against it.
//!
//! Today the mock balance streams the forces of a tethered locust held at
//! the model's reference condition (eq 4.10 at alpha_ref, U_ref) through
//! a calibrated 24-bit sensor with seeded noise. The simulated platform,
//! tunnel, payload loads and fault injection are still to come.

mod faults;
mod locust;
mod mock_balance;
mod platform;
mod rig;
mod sensor;

pub use faults::{
    Fault, FaultState, InjectedFault, PlatformAxis, PlatformFaults, ScheduledFault, SensorFaults,
};
pub use locust::{LocustSimConfig, LocustTruth, SimulatedLocust};

pub use mock_balance::{MockBalance, MockBalanceOptions, MockReport, serve_serial};
pub use platform::{PlatformPose, ServoAxis, ServoConfig, SimulatedPlatform, TunnelFan};
pub use rig::{RigConfig, RigTruth, SimulatedRig};
pub use sensor::{
    ADC_FULL_SCALE, SensorConfig, SimulatedSensor, body_to_sensor, payload_sensor_wrench,
};
