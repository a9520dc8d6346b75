//! The physics: the seed's linear periodic force model (eq 4.10), the
//! longitudinal equations of motion (NLTP, NLTI and LTI, eqs 2.1–2.5 and
//! 5.1–5.4), quasi-static equilibria (eqs 4.11–4.13) and flight envelopes.
//!
//! Everything here is SI and pure: no I/O beyond reading a model file, no
//! clocks. The real-time loop, `sim`, `fit` and `analyze` share it.

mod envelope;
mod eom;
mod equilibrium;
mod file;
mod force;

pub use envelope::Envelope;
pub use eom::{
    BodyState, Dynamics, FlightModel, HeldForces, LinearModel, RigidBody, flow_angle_and_speed,
};
pub use equilibrium::{Equilibrium, EquilibriumError, equilibria, forward_flight};
pub use file::{
    ExtraDerivatives, LocustModel, ModelFileError, Parameter, Provenance, SERIES_NAMES,
    SeriesTable, builtin_model_path, builtin_model_text, load_builtin,
};
pub use force::{ForceModel, LongitudinalForces, MAX_HARMONICS, Series};
