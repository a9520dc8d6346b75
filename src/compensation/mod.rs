//! Payload compensation: what the balance feels that is not the insect's
//! own force.
//!
//! The balance carries the insect and its adapter (the payload). As the
//! stage pitches and translates, the payload's weight turns in the sensor
//! frame and its inertia loads the sensor. Both are predicted from the
//! platform's kinematics and a payload model identified beforehand with
//! the insect not flying, then subtracted. What remains is the
//! aerodynamic wrench, which the sensor mount moves to the body axes.
//!
//! The payload is taken as bilaterally symmetric (products of inertia
//! with y vanish), so a pitch-only motion loads it through `m`, its
//! centre of mass and `I_yy` alone.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};

use crate::balance::{Wrench, pitch_rotation};

/// The stage's motion at one sample, in SI.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlatformKinematics {
    /// Stage pitch, rad, nose up.
    pub pitch: f64,
    pub pitch_rate: f64,
    pub pitch_acceleration: f64,
    /// Acceleration of the sensor origin in the world frame (x forward,
    /// z down), m/s², from the surge and heave stages.
    pub linear_acceleration: Vector3<f64>,
}

impl PlatformKinematics {
    /// The motion `fraction` of the way from `self` to `to`: what a filled
    /// sample's interpolated counts were measured under.
    pub fn lerp(&self, to: &Self, fraction: f64) -> Self {
        let between = |a: f64, b: f64| a + (b - a) * fraction;
        Self {
            pitch: between(self.pitch, to.pitch),
            pitch_rate: between(self.pitch_rate, to.pitch_rate),
            pitch_acceleration: between(self.pitch_acceleration, to.pitch_acceleration),
            linear_acceleration: self.linear_acceleration
                + (to.linear_acceleration - self.linear_acceleration) * fraction,
        }
    }
}

/// The balance's rated range on every force channel (N) and every moment
/// channel (N m).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BalanceFullScale {
    pub force: f64,
    pub moment: f64,
}

/// Insect plus adapter, as the balance carries them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PayloadModel {
    pub mass: f64,
    /// Centre of mass in the sensor frame, m.
    pub centre_of_mass: Vector3<f64>,
    /// Pitching inertia about the centre of mass, kg m².
    pub pitch_inertia: f64,
    pub gravity: f64,
}

impl PayloadModel {
    /// The wrench the payload exerts on the sensor, about the sensor
    /// origin in the sensor frame: `F = m R^T (g − a_cm)`,
    /// `M = c × F − I_yy θ̈ ŷ`.
    pub fn sensor_load(&self, k: &PlatformKinematics) -> Wrench {
        let sensor_to_world = pitch_rotation(k.pitch);
        let omega = Vector3::new(0.0, k.pitch_rate, 0.0);
        let alpha = Vector3::new(0.0, k.pitch_acceleration, 0.0);
        let c = self.centre_of_mass;
        let relative = alpha.cross(&c) + omega.cross(&omega.cross(&c));
        let a_cm_world = k.linear_acceleration + sensor_to_world * relative;
        let gravity_world = Vector3::new(0.0, 0.0, self.gravity);
        let force = self.mass * (sensor_to_world.transpose() * (gravity_world - a_cm_world));
        let moment = c.cross(&force) - self.pitch_inertia * alpha;
        Wrench { force, moment }
    }

    /// The pitch acceleration (rad/s²) at which the payload's inertial
    /// load alone would fill the balance's range on some channel: the
    /// headroom the stages' motion spends.
    pub fn pitch_acceleration_at_full_scale(&self, full_scale: &BalanceFullScale) -> f64 {
        self.acceleration_at_full_scale(full_scale, |a| PlatformKinematics {
            pitch_acceleration: a,
            ..PlatformKinematics::default()
        })
    }

    /// The same for the surge and heave stages (m/s²): the lower of the
    /// two, the payload's load being the mass times either.
    pub fn linear_acceleration_at_full_scale(&self, full_scale: &BalanceFullScale) -> f64 {
        let along = |axis: Vector3<f64>| {
            self.acceleration_at_full_scale(full_scale, |a| PlatformKinematics {
                linear_acceleration: axis * a,
                ..PlatformKinematics::default()
            })
        };
        along(Vector3::x()).min(along(Vector3::z()))
    }

    /// The acceleration at which `motion` (kinematics at that acceleration)
    /// fills the range on its fullest channel; the load is linear in it.
    fn acceleration_at_full_scale(
        &self,
        full_scale: &BalanceFullScale,
        motion: impl Fn(f64) -> PlatformKinematics,
    ) -> f64 {
        let per_unit = self.sensor_load(&motion(1.0)) - self.sensor_load(&motion(0.0));
        let force = per_unit.force.amax() / full_scale.force;
        let moment = per_unit.moment.amax() / full_scale.moment;
        1.0 / force.max(moment)
    }

    /// The measured sensor wrench less the payload's load: the insect's
    /// aerodynamic wrench about the sensor origin, in the sensor frame.
    pub fn compensate(&self, measured: &Wrench, k: &PlatformKinematics) -> Wrench {
        *measured - self.sensor_load(k)
    }
}

/// One static hold: stage pitch and the mean raw sensor wrench (before
/// any bias), the insect not flying.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StaticHold {
    pub pitch: f64,
    pub wrench: Wrench,
    /// The standard error of the hold's mean pitching moment, N m (from
    /// the spread of its batch means): what the centre of mass's
    /// uncertainty is scaled by.
    pub moment_error: f64,
}

/// What the static fit finds: the payload and the sensor bias together.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PayloadFit {
    pub mass: f64,
    pub centre_of_mass: Vector3<f64>,
    /// The sensor's zero: subtract it from raw wrenches.
    pub bias: Wrench,
    /// RMS of the fit residuals: force (N) and moment (N m).
    pub rms_force_residual: f64,
    pub rms_moment_residual: f64,
    /// One standard deviation of the centre of mass along x and z, m: the
    /// holds' moment error through the design of their angles. Three holds
    /// fix x, z and the moment's bias exactly, so the residuals cannot
    /// show it; angles close together leave it large.
    pub centre_of_mass_uncertainty: [f64; 2],
}

#[derive(Clone, Copy, Debug, thiserror::Error, PartialEq)]
pub enum PayloadFitError {
    #[error(
        "payload identification needs static holds at 3 or more distinct pitch angles, got {0}"
    )]
    TooFewAngles(usize),
    #[error("payload identification is ill-conditioned (pitch angles too close together)")]
    IllConditioned,
    #[error(
        "payload identification gave a non-positive mass ({0} kg): check the holds and the sign of gravity"
    )]
    NonPositiveMass(f64),
    #[error(
        "payload identification cannot place the centre of mass: it is known to ±{:.2} mm along x and ±{:.2} mm along z (1 sigma, from the holds' moment error of {:.3} µN m), and the flight needs ±{:.2} mm; hold angles farther apart ([payload_calibration] angles_deg)",
        uncertainty_m[0] * 1e3,
        uncertainty_m[1] * 1e3,
        moment_error_n_m * 1e6,
        CENTRE_OF_MASS_UNCERTAINTY_LIMIT_M * 1e3
    )]
    Uncertain {
        uncertainty_m: [f64; 2],
        moment_error_n_m: f64,
    },
}

/// The most the centre of mass may be uncertain along x or z (1 sigma),
/// m. Measured on `rig-config/sim.toml` with its hold angles narrowed
/// (docs/2026-12-25-calibration-spread.md): 5 ± 8° was found 1.7 mm off
/// in x, which compensated the stage's swing wrongly enough to saturate
/// the balance, and is given ±2.1 mm; sim.toml's own −20, 5 and 30° are
/// given ±0.34 mm (0.17 mm off). 5 ± 12° flew (0.46 mm off) and is
/// refused all the same, at ±1.15 mm: the rule errs on the side of a
/// calibration done again with its angles farther apart.
pub const CENTRE_OF_MASS_UNCERTAINTY_LIMIT_M: f64 = 1.0e-3;

/// Pitches closer than this, rad, are one angle to the payload's fit.
pub const DISTINCT_PITCH_RAD: f64 = 1e-3;

/// How many of `pitches` (rad) differ from every one before them by
/// [`DISTINCT_PITCH_RAD`] or more. Allocates nothing: quadratic in a
/// calibration's few holds.
pub fn distinct_pitches(pitches: impl Iterator<Item = f64> + Clone) -> usize {
    pitches
        .clone()
        .enumerate()
        .filter(|&(i, pitch)| {
            pitches
                .clone()
                .take(i)
                .all(|before| (before - pitch).abs() >= DISTINCT_PITCH_RAD)
        })
        .count()
}

/// Least-squares mass, centre of mass and bias from static holds.
///
/// With `p = m c` the model is linear: `F_i = m g_s(θ_i) + b_F` and
/// `M_i = p × g_s(θ_i) + b_M`, ten unknowns, six equations a hold.
/// Gravity stays in the sensor's x–z plane, which still separates every
/// unknown once three distinct angles are held. Solved from the 10×10
/// normal equations, so it allocates nothing and can run on the loop
/// thread at the end of the payload-calibration phase.
pub fn identify_payload(holds: &[StaticHold], gravity: f64) -> Result<PayloadFit, PayloadFitError> {
    let distinct = distinct_pitches(holds.iter().map(|h| h.pitch));
    if distinct < 3 {
        return Err(PayloadFitError::TooFewAngles(distinct));
    }
    let rows = |hold: &StaticHold| {
        let g = pitch_rotation(hold.pitch).transpose() * Vector3::new(0.0, 0.0, gravity);
        // p × g = -[g]× p
        let cross_g: Matrix3<f64> = -g.cross_matrix();
        let mut a = SMatrix::<f64, 6, 10>::zeros();
        let mut b = SVector::<f64, 6>::zeros();
        for r in 0..3 {
            a[(r, 0)] = g[r];
            a[(r, 4 + r)] = 1.0;
            b[r] = hold.wrench.force[r];
            for c in 0..3 {
                a[(3 + r, 1 + c)] = cross_g[(r, c)];
            }
            a[(3 + r, 7 + r)] = 1.0;
            b[3 + r] = hold.wrench.moment[r];
        }
        (a, b)
    };
    let mut normal = SMatrix::<f64, 10, 10>::zeros();
    let mut rhs = SVector::<f64, 10>::zeros();
    for hold in holds {
        let (a, b) = rows(hold);
        normal += a.transpose() * a;
        rhs += a.transpose() * b;
    }
    let svd = normal.svd(true, true);
    let smallest = svd.singular_values.min();
    let largest = svd.singular_values.max();
    // The normal equations square the condition number.
    if smallest <= largest * 1e-20 {
        return Err(PayloadFitError::IllConditioned);
    }
    let x = svd
        .solve(&rhs, 0.0)
        .map_err(|_| PayloadFitError::IllConditioned)?;
    let mass = x[0];
    if mass.is_nan() || mass <= 0.0 {
        return Err(PayloadFitError::NonPositiveMass(mass));
    }
    // Force and moment rows share no unknown, so the moment part of the
    // normal matrix's inverse is the moment rows' alone: per unit moment
    // error, the variances of p = m c along x and z.
    let inverse = svd
        .pseudo_inverse(0.0)
        .map_err(|_| PayloadFitError::IllConditioned)?;
    let moment_error_n_m = holds.iter().map(|h| h.moment_error).fold(0.0, f64::max);
    let uncertainty_m = [inverse[(1, 1)], inverse[(3, 3)]]
        .map(|variance| moment_error_n_m * variance.max(0.0).sqrt() / mass);
    if uncertainty_m
        .iter()
        .any(|u| u.is_nan() || *u > CENTRE_OF_MASS_UNCERTAINTY_LIMIT_M)
    {
        return Err(PayloadFitError::Uncertain {
            uncertainty_m,
            moment_error_n_m,
        });
    }
    let (mut force_sq, mut moment_sq) = (0.0, 0.0);
    for hold in holds {
        let (a, b) = rows(hold);
        let residual = a * x - b;
        for r in 0..3 {
            force_sq += residual[r].powi(2);
            moment_sq += residual[3 + r].powi(2);
        }
    }
    let n = holds.len() as f64;
    Ok(PayloadFit {
        mass,
        centre_of_mass: Vector3::new(x[1], x[2], x[3]) / mass,
        bias: Wrench {
            force: Vector3::new(x[4], x[5], x[6]),
            moment: Vector3::new(x[7], x[8], x[9]),
        },
        rms_force_residual: (force_sq / n).sqrt(),
        rms_moment_residual: (moment_sq / n).sqrt(),
        centre_of_mass_uncertainty: uncertainty_m,
    })
}

/// Least-squares `I_yy` from a pitching motion (insect not flying), given
/// the static fit: the pitching-moment residual is `−I_yy θ̈`.
pub fn identify_pitch_inertia(
    fit: &PayloadFit,
    gravity: f64,
    samples: &[(PlatformKinematics, Wrench)],
) -> Option<f64> {
    let static_model = PayloadModel {
        mass: fit.mass,
        centre_of_mass: fit.centre_of_mass,
        pitch_inertia: 0.0,
        gravity,
    };
    let (mut num, mut den) = (0.0, 0.0);
    for (k, raw) in samples {
        let residual = (*raw - fit.bias).moment.y - static_model.sensor_load(k).moment.y;
        num += -residual * k.pitch_acceleration;
        den += k.pitch_acceleration * k.pitch_acceleration;
    }
    (den > 0.0).then(|| num / den)
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: f64 = 9.8066;

    /// Analytically: a pitch acceleration a about the sensor origin loads
    /// it with m·a·|c_z| and m·a·|c_x| of force and (I + m|c|²)·a of
    /// moment.
    #[test]
    fn the_payload_fills_the_range_at_its_inertial_limit() {
        let payload = PayloadModel {
            mass: 2.032e-3,
            centre_of_mass: Vector3::new(0.015, 0.0, 0.005),
            pitch_inertia: 5.48e-7,
            gravity: G,
        };
        let moment_per_unit = 5.48e-7 + 2.032e-3 * (0.015f64.powi(2) + 0.005f64.powi(2));
        let force_per_unit = 2.032e-3 * 0.015;
        let moment_bound = BalanceFullScale {
            force: 0.419,
            moment: 0.00839,
        };
        let a = payload.pitch_acceleration_at_full_scale(&moment_bound);
        assert!((a - 0.00839 / moment_per_unit).abs() < 1e-9 * a, "{a}");
        // With a roomy moment channel, the force channel binds.
        let force_bound = BalanceFullScale {
            force: 0.419,
            moment: 1.0,
        };
        let a = payload.pitch_acceleration_at_full_scale(&force_bound);
        assert!((a - 0.419 / force_per_unit).abs() < 1e-9 * a, "{a}");
        // A linear acceleration loads the force channels with m·a and the
        // moment with m·a·|c_z| (surge) or m·a·|c_x| (heave); here the
        // force binds: 1/0.419 N against 0.015 m/0.00839 N m.
        let a = payload.linear_acceleration_at_full_scale(&moment_bound);
        assert!((a - 0.419 / 2.032e-3).abs() < 1e-9 * a, "{a}");
        let tight_moment = BalanceFullScale {
            force: 0.419,
            moment: 1e-4,
        };
        let a = payload.linear_acceleration_at_full_scale(&tight_moment);
        assert!((a - 1e-4 / (2.032e-3 * 0.015)).abs() < 1e-9 * a, "{a}");
    }

    /// The centre of mass's uncertainty is the holds' moment error
    /// through the design of their angles: against NumPy's
    /// `sqrt(inv(AᵀA)[k, k]) / m` for the pitching-moment rows
    /// `[-g cos θ, -g sin θ, 1]` (x, z, bias). At 0.2 µN m, angles 5 ± 8°
    /// leave x to ±1.26 mm, beyond the limit; −20, 5 and 30° to ±0.13 mm.
    #[test]
    fn close_angles_leave_the_centre_of_mass_uncertain_and_are_refused() {
        let payload = PayloadModel {
            mass: 2.032e-3,
            centre_of_mass: Vector3::new(0.015, 0.0, 0.005),
            pitch_inertia: 5.48e-7,
            gravity: G,
        };
        let holds = |degrees: [f64; 3]| {
            degrees.map(|deg| {
                let pitch = f64::to_radians(deg);
                let at_rest = PlatformKinematics {
                    pitch,
                    ..Default::default()
                };
                StaticHold {
                    pitch,
                    wrench: payload.sensor_load(&at_rest),
                    moment_error: 2e-7,
                }
            })
        };
        let close = identify_payload(&holds([-3.0, 5.0, 13.0]), G);
        let Err(PayloadFitError::Uncertain {
            uncertainty_m,
            moment_error_n_m,
        }) = close
        else {
            panic!("{close:?}");
        };
        assert_eq!(moment_error_n_m, 2e-7);
        let numpy = [2.0 * 0.0006291458947058099, 2.0 * 6.0620647727996604e-05];
        for (ours, theirs) in uncertainty_m.iter().zip(numpy) {
            assert!(
                (ours - theirs).abs() < 1e-9 * theirs,
                "{ours} against {theirs}"
            );
        }
        let spread = identify_payload(&holds([-20.0, 5.0, 30.0]), G).unwrap();
        let numpy = [2.0 * 6.535388687235238e-05, 2.0 * 1.0131769377146006e-05];
        for (ours, theirs) in spread.centre_of_mass_uncertainty.iter().zip(numpy) {
            assert!(
                (ours - theirs).abs() < 1e-9 * theirs,
                "{ours} against {theirs}"
            );
        }
        assert!((spread.centre_of_mass - payload.centre_of_mass).norm() < 1e-12);
    }

    #[test]
    fn too_few_angles_are_refused() {
        let hold = StaticHold {
            pitch: 0.1,
            wrench: Wrench::zero(),
            moment_error: 0.0,
        };
        assert_eq!(
            identify_payload(&[hold, hold, hold], G),
            Err(PayloadFitError::TooFewAngles(1))
        );
    }
}
