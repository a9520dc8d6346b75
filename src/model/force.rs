//! The linear periodic force model of eq (4.10):
//! `X(alpha, U, t) = X_ref(t) + X_alpha(t)(alpha - alpha_ref) + X_U(t)(U - U_ref)`
//! for X, Z and M, each term a Fourier series in the wing-beat phase.
//!
//! All nine series share one phase, so an evaluation takes one `sin_cos`
//! and builds `cos nΦ, sin nΦ` by rotation: 72 trigonometric calls become
//! one, which matters at 10 kHz and inside the offline integrators.

use super::file::{ExtraDerivatives, LocustModel};

/// Most harmonics a model may carry (the seed fits up to h = 10, §4.2).
pub const MAX_HARMONICS: usize = 10;

/// The nine series of Table 2, in its column order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Series {
    XRef = 0,
    ZRef = 1,
    MRef = 2,
    XAlpha = 3,
    ZAlpha = 4,
    MAlpha = 5,
    XU = 6,
    ZU = 7,
    MU = 8,
}

/// Force along body x and z (N) and pitching moment (N m), in the seed's
/// force-balance axes with z ventral.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LongitudinalForces {
    pub x: f64,
    pub z: f64,
    pub m: f64,
}

/// Eq (4.10) ready to evaluate: each series in `a_n cos nΦ + b_n sin nΦ`
/// form, SI, laid out so the nine series are summed side by side.
#[derive(Clone, Debug, PartialEq)]
pub struct ForceModel {
    omega: f64,
    harmonics: usize,
    mean: [f64; 9],
    cos_coefficients: [[f64; 9]; MAX_HARMONICS],
    sin_coefficients: [[f64; 9]; MAX_HARMONICS],
    alpha_ref: f64,
    speed_ref: f64,
    extra: ExtraDerivatives,
}

impl ForceModel {
    /// The full periodic model of a locust (the NLTP forces).
    pub fn periodic(model: &LocustModel) -> Self {
        let table = &model.table;
        let mut mean = [0.0; 9];
        let mut cos_coefficients = [[0.0; 9]; MAX_HARMONICS];
        let mut sin_coefficients = [[0.0; 9]; MAX_HARMONICS];
        for s in 0..9 {
            mean[s] = table.c[s][0];
            for n in 1..=table.harmonics {
                // c sin(nΦ + φ) = (c sin φ) cos nΦ + (c cos φ) sin nΦ
                let (sin_phi, cos_phi) = table.phi[s][n].sin_cos();
                cos_coefficients[n - 1][s] = table.c[s][n] * sin_phi;
                sin_coefficients[n - 1][s] = table.c[s][n] * cos_phi;
            }
        }
        Self {
            omega: model.omega(),
            harmonics: table.harmonics,
            mean,
            cos_coefficients,
            sin_coefficients,
            alpha_ref: model.alpha_ref,
            speed_ref: model.speed_ref,
            extra: model.extra,
        }
    }

    /// The zeroth harmonics only: the time-averaged forces of the NLTI
    /// model (§5.1).
    pub fn time_averaged(model: &LocustModel) -> Self {
        Self {
            harmonics: 0,
            ..Self::periodic(model)
        }
    }

    pub fn harmonics(&self) -> usize {
        self.harmonics
    }

    pub fn omega(&self) -> f64 {
        self.omega
    }

    pub fn alpha_ref(&self) -> f64 {
        self.alpha_ref
    }

    pub fn speed_ref(&self) -> f64 {
        self.speed_ref
    }

    pub fn extra_derivatives(&self) -> ExtraDerivatives {
        self.extra
    }

    /// Replaces the pitch-rate derivatives, e.g. for a continuation in M_q.
    pub fn with_extra_derivatives(mut self, extra: ExtraDerivatives) -> Self {
        self.extra = extra;
        self
    }

    /// Values of the nine series at time `t`, in [`Series`] order.
    #[inline]
    pub fn series_at(&self, t: f64) -> [f64; 9] {
        self.series_at_phase(self.omega * t)
    }

    /// Values of the nine series at wing-beat phase `phase` (rad): for a
    /// wing beat whose frequency wanders, as a live insect's does (§4.2).
    #[inline]
    pub fn series_at_phase(&self, phase: f64) -> [f64; 9] {
        let mut values = self.mean;
        if self.harmonics == 0 {
            return values;
        }
        let (sin1, cos1) = phase.sin_cos();
        let (mut sin_n, mut cos_n) = (sin1, cos1);
        for n in 0..self.harmonics {
            let a = &self.cos_coefficients[n];
            let b = &self.sin_coefficients[n];
            for s in 0..9 {
                values[s] += a[s] * cos_n + b[s] * sin_n;
            }
            // Rotate by Φ: (cos, sin)(n+1)Φ from nΦ.
            let next_cos = cos_n * cos1 - sin_n * sin1;
            sin_n = sin_n * cos1 + cos_n * sin1;
            cos_n = next_cos;
        }
        values
    }

    /// Eq (4.10) at time `t` for relative-flow angle `alpha` (rad), speed
    /// `speed` (m/s) and pitch rate `q` (rad/s, only through the optional
    /// extra derivatives).
    #[inline]
    pub fn forces(&self, t: f64, alpha: f64, speed: f64, q: f64) -> LongitudinalForces {
        self.forces_at_phase(self.omega * t, alpha, speed, q)
    }

    /// Eq (4.10) at wing-beat phase `phase` rather than time.
    #[inline]
    pub fn forces_at_phase(
        &self,
        phase: f64,
        alpha: f64,
        speed: f64,
        q: f64,
    ) -> LongitudinalForces {
        let v = self.series_at_phase(phase);
        let d_alpha = alpha - self.alpha_ref;
        let d_speed = speed - self.speed_ref;
        LongitudinalForces {
            x: v[0] + v[3] * d_alpha + v[6] * d_speed + self.extra.x_q * q,
            z: v[1] + v[4] * d_alpha + v[7] * d_speed + self.extra.z_q * q,
            m: v[2] + v[5] * d_alpha + v[8] * d_speed + self.extra.m_q * q,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::load_builtin;

    /// Table 2's (c_n, phi_n) form summed term by term, eq (4.3).
    fn direct_sum(model: &LocustModel, series: usize, t: f64) -> f64 {
        let phase = model.omega() * t;
        let table = &model.table;
        let mut total = table.c[series][0];
        for n in 1..=table.harmonics {
            total += table.c[series][n] * (n as f64 * phase + table.phi[series][n]).sin();
        }
        total
    }

    #[test]
    fn recurrence_matches_direct_trigonometric_sum() {
        for name in ["R", "G", "B"] {
            let model = load_builtin(name).unwrap();
            let forces = ForceModel::periodic(&model);
            for i in 0..2000 {
                let t = -1.0 + i as f64 * 1.37e-3;
                let v = forces.series_at(t);
                for s in 0..9 {
                    let direct = direct_sum(&model, s, t);
                    assert!(
                        (v[s] - direct).abs() < 1e-12 * direct.abs().max(1e-3),
                        "{name} s{s} t{t}"
                    );
                }
            }
        }
    }

    #[test]
    fn time_average_of_periodic_model_is_the_nlti_model() {
        let model = load_builtin("G").unwrap();
        let periodic = ForceModel::periodic(&model);
        let averaged = ForceModel::time_averaged(&model);
        let samples = 1000;
        let period = model.wingbeat_period();
        let mut mean = [0.0; 9];
        for i in 0..samples {
            let v = periodic.series_at(0.3 + period * i as f64 / samples as f64);
            for s in 0..9 {
                mean[s] += v[s] / samples as f64;
            }
        }
        let nlti = averaged.series_at(12.345);
        for s in 0..9 {
            assert!(
                (mean[s] - nlti[s]).abs() < 1e-12,
                "series {s}: {} vs {}",
                mean[s],
                nlti[s]
            );
        }
    }

    #[test]
    fn eq_4_10_combines_the_series_linearly() {
        let model = load_builtin("R").unwrap();
        let forces = ForceModel::periodic(&model);
        let t = 0.0123;
        let v = forces.series_at(t);
        let alpha = 10f64.to_radians();
        let f = forces.forces(t, alpha, 4.0, 0.0);
        let expected_m = v[2] + v[5] * (alpha - 7f64.to_radians()) + v[8] * 0.5;
        assert!((f.m - expected_m).abs() < 1e-18);
    }
}
