//! Force-model identification (seed §4). Today: the ordinary
//! least-squares Fourier fit of eq (4.2) with standard errors, which the
//! simulated rig's tests use to recover Table 2 and `tether fit` will
//! build on.

mod fourier;

pub use fourier::{FourierFit, fit_fourier};
