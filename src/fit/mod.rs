//! Force-model identification (seed §4): `tether fit` turns class-1
//! recordings (an angle series with paired references, and a speed
//! series) into a locust model file.
//!
//! - [`phase`]: the phase vector of a recording (§4.2);
//! - [`fourier`]: OLS Fourier fits with p-values and intervals (§4.2), the
//!   (c_n, φ_n) form and the time-shift alignment (§4.3);
//! - [`series`]: the pipeline from recordings to the model (§4.4–4.8);
//! - [`logs`]: recordings cut from run logs (the I/O edge);
//! - [`report`], [`model_file`]: the tables, figures and model file.

pub mod fourier;
pub mod logs;
pub mod model_file;
pub mod ols;
pub mod phase;
pub mod report;
pub mod series;

pub use fourier::{FourierFit, Polar, fit_fourier, fit_fourier_multi};
pub use phase::{PhaseVector, phase_vector};
pub use series::{FitOptions, Kind, Recording, SeriesFit, fit_series};

/// A seeded xorshift stream of uniforms in [-0.5, 0.5), for unit tests
/// that need noise without a generator crate's stream guarantees.
#[cfg(test)]
pub(crate) fn test_noise(seed: u64) -> impl FnMut() -> f64 {
    let mut state = seed;
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
    }
}
