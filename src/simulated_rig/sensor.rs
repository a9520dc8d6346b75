//! The simulated balance sensor: what a six-axis balance on a moving stage
//! reads, in counts.
//!
//! The loads are the insect's aerodynamic wrench plus the payload's
//! weight and inertia under the stage's motion. The payload part is
//! computed here by Newton–Euler in the world frame, a different route
//! from the rotating-frame model the controller compensates with
//! (`crate::compensation`), so compensation is tested against physics and
//! not against itself. Counts come from the inverse calibration, with
//! bias, bias drift, noise, 24-bit quantisation and saturation flags.

use nalgebra::{Matrix6, Vector3, Vector6};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use rand_xoshiro::Xoshiro256PlusPlus;

use firmware_proto::SampleStatus;

use crate::balance::{Calibration, SensorMount, Wrench, pitch_rotation};
use crate::compensation::{BalanceFullScale, PlatformKinematics};
use crate::model::LongitudinalForces;

/// Full scale of a 24-bit converter.
pub const ADC_FULL_SCALE: i64 = (1 << 23) - 1;

/// The wrench a rigid payload exerts on the sensor, about the sensor
/// origin in the sensor frame, by Newton–Euler in the world frame.
///
/// `c_sensor` is the payload's centre of mass in the sensor frame and
/// `i_yy` its pitching inertia about it; the stage pitches about the
/// sensor's y axis and its origin accelerates by `k.linear_acceleration`.
pub fn payload_sensor_wrench(
    m: f64,
    c_sensor: Vector3<f64>,
    i_yy: f64,
    gravity: f64,
    k: &PlatformKinematics,
) -> Wrench {
    let (s, co) = k.pitch.sin_cos();
    // r(θ) = R(θ) c and its derivatives along θ, in world axes.
    let r = Vector3::new(
        co * c_sensor.x + s * c_sensor.z,
        c_sensor.y,
        -s * c_sensor.x + co * c_sensor.z,
    );
    let dr_dtheta = Vector3::new(
        -s * c_sensor.x + co * c_sensor.z,
        0.0,
        -co * c_sensor.x - s * c_sensor.z,
    );
    let d2r_dtheta2 = -Vector3::new(r.x, 0.0, r.z);
    let a_cm = k.linear_acceleration
        + dr_dtheta * k.pitch_acceleration
        + d2r_dtheta2 * k.pitch_rate.powi(2);
    // The sensor pushes the payload: m a = F_sp + m g.
    let f_sp_world = m * a_cm - m * Vector3::new(0.0, 0.0, gravity);
    // About the sensor origin: the moment of F_sp applied at the CoM, with
    // the inertial couple I θ̈ on y (the angular-momentum balance).
    let mut m_sp_world = r.cross(&f_sp_world);
    m_sp_world.y += i_yy * k.pitch_acceleration;
    let to_sensor = pitch_rotation(k.pitch).transpose();
    Wrench {
        force: -(to_sensor * f_sp_world),
        moment: -(to_sensor * m_sp_world),
    }
}

/// The insect's body-axis wrench at its CoM moved to the sensor origin:
/// the inverse of [`SensorMount::to_body`].
pub fn body_to_sensor(mount: &SensorMount, forces: &LongitudinalForces) -> Wrench {
    let to_sensor = mount.sensor_to_body.transpose();
    let force = to_sensor * Vector3::new(forces.x, 0.0, forces.z);
    let moment = to_sensor * Vector3::new(0.0, forces.m, 0.0) + mount.centre_of_mass.cross(&force);
    Wrench { force, moment }
}

#[derive(Clone, Debug, PartialEq)]
pub struct SensorConfig {
    pub counts_per_unit: [f64; 6],
    /// The balance's true calibration matrix (what the host should use).
    pub matrix: Matrix6<f64>,
    /// Zero offset in N and N m, as the host sees it after the matrix.
    pub bias: [f64; 6],
    /// Random-walk drift of the bias, per √s (N, N m).
    pub bias_drift: [f64; 6],
    /// White noise, counts RMS.
    pub noise_counts: f64,
}

impl SensorConfig {
    /// The converter's range in SI: what a real balance's certificate
    /// states as its rated range, the smallest over each kind of channel.
    pub fn full_scale(&self) -> BalanceFullScale {
        let range = |channels: &[f64]| {
            channels
                .iter()
                .map(|c| ADC_FULL_SCALE as f64 / c)
                .fold(f64::INFINITY, f64::min)
        };
        BalanceFullScale {
            force: range(&self.counts_per_unit[..3]),
            moment: range(&self.counts_per_unit[3..]),
        }
    }
}

impl Default for SensorConfig {
    /// ±0.42 N and ±8.4 mN m full scale, slight cross-coupling, a bias,
    /// and no noise or drift. The range is set by the payload's inertial
    /// loads, not the insect's: cueing the NLTP pitch oscillation of Fig. 12
    /// takes pitch accelerations of ~2500 rad/s², whose couple on a 2 g
    /// payload (I_yy ≈ 5.5e-7 kg m²) is ~1.4 mN m, ten times the insect's
    /// own pitching moment.
    fn default() -> Self {
        Self {
            counts_per_unit: [2e7, 2e7, 2e7, 1e9, 1e9, 1e9],
            matrix: Matrix6::from_fn(|i, j| {
                if i == j {
                    1.0
                } else {
                    0.002 * (i as f64 - j as f64)
                }
            }),
            bias: [2e-3, -1e-3, 3e-3, 2e-5, -3e-5, 1e-5],
            bias_drift: [0.0; 6],
            noise_counts: 0.0,
        }
    }
}

pub struct SimulatedSensor {
    config: SensorConfig,
    calibration: Calibration,
    /// The calibration matrix inverted once: wrench to scaled counts.
    inverse: Matrix6<f64>,
    rng: Xoshiro256PlusPlus,
}

impl SimulatedSensor {
    pub fn new(config: SensorConfig, seed: u64) -> Self {
        let mut calibration = Calibration::new(config.counts_per_unit, config.matrix);
        calibration.bias = Vector6::from(config.bias);
        // A singular matrix is a config error caught when the rig config
        // is validated; the identity keeps a bad one from panicking here.
        let inverse = config
            .matrix
            .try_inverse()
            .unwrap_or_else(Matrix6::identity);
        Self {
            config,
            calibration,
            inverse,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x5e45_0a11),
        }
    }

    /// The calibration a host should apply (its bias is the true bias at
    /// this moment; a host finds it by taring).
    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// Adds a step to the bias (a fault).
    pub fn jump_bias(&mut self, step: [f64; 6]) {
        for (b, s) in self.calibration.bias.iter_mut().zip(step) {
            *b += s;
        }
    }

    /// Counts for `wrench` (sensor frame, about the origin), advancing the
    /// drift by `dt`. Out-of-range channels clip and raise their flag.
    pub fn read(&mut self, wrench: &Wrench, dt: f64) -> ([i32; 6], SampleStatus) {
        for i in 0..6 {
            if self.config.bias_drift[i] != 0.0 {
                let kick: f64 = StandardNormal.sample(&mut self.rng);
                self.calibration.bias[i] += self.config.bias_drift[i] * dt.sqrt() * kick;
            }
        }
        let scaled = self.inverse * (wrench.to_vector() + self.calibration.bias);
        let mut status = SampleStatus::default();
        let mut counts = [0i32; 6];
        for i in 0..6 {
            let noise = if self.config.noise_counts > 0.0 {
                let unit: f64 = StandardNormal.sample(&mut self.rng);
                self.config.noise_counts * unit
            } else {
                0.0
            };
            let raw = scaled[i] * self.config.counts_per_unit[i] + noise;
            let rounded = if raw.is_finite() {
                raw.round() as i64
            } else {
                ADC_FULL_SCALE + 1
            };
            if rounded.abs() > ADC_FULL_SCALE {
                status = status.with_saturated(i);
            }
            counts[i] = rounded.clamp(-ADC_FULL_SCALE - 1, ADC_FULL_SCALE) as i32;
        }
        (counts, status)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::compensation::PayloadModel;

    /// The analytic rigid body on a 5 Hz pitch sine, in closed form: the
    /// CoM's world position and its second time derivative written out,
    /// independent of both load models.
    fn analytic_sensor_wrench(
        m: f64,
        c: Vector3<f64>,
        i_yy: f64,
        g: f64,
        t: f64,
    ) -> (Wrench, PlatformKinematics) {
        let (amp, w) = (10f64.to_radians(), 2.0 * std::f64::consts::PI * 5.0);
        let th = amp * (w * t).sin();
        let thd = amp * w * (w * t).cos();
        let thdd = -amp * w * w * (w * t).sin();
        let (s, co) = th.sin_cos();
        // x(t) = c_x cos θ + c_z sin θ, z(t) = −c_x sin θ + c_z cos θ
        let ax = c.x * (-co * thd * thd - s * thdd) + c.z * (-s * thd * thd + co * thdd);
        let az = c.x * (s * thd * thd - co * thdd) + c.z * (-co * thd * thd - s * thdd);
        // Force on the sensor = m (g − a), world frame, then into the sensor frame.
        let fx = -m * ax;
        let fz = m * (g - az);
        let force = Vector3::new(co * fx - s * fz, 0.0, s * fx + co * fz);
        // Moment: c × F in the sensor frame, minus the inertial couple.
        let moment = c.cross(&force) - Vector3::new(0.0, i_yy * thdd, 0.0);
        let k = PlatformKinematics {
            pitch: th,
            pitch_rate: thd,
            pitch_acceleration: thdd,
            linear_acceleration: Vector3::zeros(),
        };
        (Wrench { force, moment }, k)
    }

    #[test]
    fn sensor_loads_match_the_analytic_rigid_body_and_the_compensation_model() {
        let (m, c, i, g) = (2.032e-3, Vector3::new(0.018, 0.0, 0.006), 6.0e-7, 9.8066);
        let model = PayloadModel {
            mass: m,
            centre_of_mass: c,
            pitch_inertia: i,
            gravity: g,
        };
        let mut sensor = SimulatedSensor::new(SensorConfig::default(), 1);
        let mut worst = 0.0f64;
        let mut worst_counts = 0i64;
        for n in 0..2000 {
            let t = n as f64 * 1e-4;
            let (analytic, k) = analytic_sensor_wrench(m, c, i, g, t);
            let sim = payload_sensor_wrench(m, c, i, g, &k);
            let compensation = model.sensor_load(&k);
            let scale = m * g;
            for (a, b) in [(&sim, &analytic), (&compensation, &analytic)] {
                worst = worst.max((a.force - b.force).norm() / scale);
                worst = worst.max((a.moment - b.moment).norm() / (scale * c.norm()));
            }
            // After conversion: within one count of the ideal conversion.
            let (counts, _) = sensor.read(&sim, 1e-4);
            let ideal = sensor.calibration().counts_for(&analytic).unwrap();
            for ch in 0..6 {
                worst_counts =
                    worst_counts.max((i64::from(counts[ch]) - i64::from(ideal[ch])).abs());
            }
        }
        assert!(worst < 1e-9, "relative disagreement {worst:e}");
        assert!(worst_counts <= 1, "{worst_counts} counts");
    }

    #[test]
    fn compensation_on_simulated_readings_recovers_the_insect() {
        let (m, c, i, g) = (2.032e-3, Vector3::new(0.018, 0.0004, 0.006), 6.0e-7, 9.8066);
        let model = PayloadModel {
            mass: m,
            centre_of_mass: c,
            pitch_inertia: i,
            gravity: g,
        };
        let mount = SensorMount::pitched(0.0, Vector3::new(0.012, 0.0, 0.004));
        let mut sensor = SimulatedSensor::new(SensorConfig::default(), 2);
        for n in 0..500 {
            let t = n as f64 * 4e-4;
            let (_, k) = analytic_sensor_wrench(m, c, i, g, t);
            let insect = LongitudinalForces {
                x: 5e-3 * (130.0 * t).sin(),
                z: -14e-3 + 8e-3 * (125.7 * t).cos(),
                m: 1e-4 * (125.7 * t).sin(),
            };
            let wrench = payload_sensor_wrench(m, c, i, g, &k) + body_to_sensor(&mount, &insect);
            let (counts, status) = sensor.read(&wrench, 4e-4);
            assert!(!status.any_saturated());
            let measured = sensor.calibration().wrench(&counts);
            let body = mount.to_body(&model.compensate(&measured, &k));
            // One count: 1e-8 N, 2e-10 N m, times the coupling.
            assert!(
                (body.force.x - insect.x).abs() < 1e-7 && (body.force.z - insect.z).abs() < 1e-7
            );
            assert!(
                (body.moment.y - insect.m).abs() < 1e-8,
                "{} vs {}",
                body.moment.y,
                insect.m
            );
        }
    }

    #[test]
    fn overload_saturates_and_flags_the_channel() {
        let mut sensor = SimulatedSensor::new(SensorConfig::default(), 3);
        let (counts, status) = sensor.read(
            &Wrench {
                force: Vector3::new(0.0, 0.0, 0.5),
                moment: Vector3::zeros(),
            },
            1e-4,
        );
        assert!(status.saturated(2) && !status.saturated(0));
        assert_eq!(i64::from(counts[2]), ADC_FULL_SCALE);
    }
}
