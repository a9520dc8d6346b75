//! Counts to a wrench in the insect's body axes: the 6×6 calibration
//! matrix, the bias captured by a tare, and the rigid transform from the
//! sensor frame to the body axes at the insect's centre of mass.
//!
//! Frames: the sensor frame is the balance's own (x forward, y to
//! starboard, z down when the stage is level); the body axes are the
//! seed's force-balance axes at the centre of mass, fixed to the sensor
//! by the mount.

use nalgebra::{Matrix3, Matrix6, Vector3, Vector6};

/// Force (N) and moment (N m) about a stated point, in a stated frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Wrench {
    pub force: Vector3<f64>,
    pub moment: Vector3<f64>,
}

impl Wrench {
    pub fn zero() -> Self {
        Self {
            force: Vector3::zeros(),
            moment: Vector3::zeros(),
        }
    }
    pub fn from_vector(v: &Vector6<f64>) -> Self {
        Self {
            force: Vector3::new(v[0], v[1], v[2]),
            moment: Vector3::new(v[3], v[4], v[5]),
        }
    }
    pub fn to_vector(self) -> Vector6<f64> {
        Vector6::new(
            self.force.x,
            self.force.y,
            self.force.z,
            self.moment.x,
            self.moment.y,
            self.moment.z,
        )
    }
    pub fn is_finite(&self) -> bool {
        self.force
            .iter()
            .chain(self.moment.iter())
            .all(|v| v.is_finite())
    }
}

impl std::ops::Add for Wrench {
    type Output = Wrench;
    fn add(self, o: Wrench) -> Wrench {
        Wrench {
            force: self.force + o.force,
            moment: self.moment + o.moment,
        }
    }
}

impl std::ops::Sub for Wrench {
    type Output = Wrench;
    fn sub(self, o: Wrench) -> Wrench {
        Wrench {
            force: self.force - o.force,
            moment: self.moment - o.moment,
        }
    }
}

/// The balance's calibration: `wrench = C · (counts / counts_per_unit) − bias`.
#[derive(Clone, Debug, PartialEq)]
pub struct Calibration {
    pub counts_per_unit: Vector6<f64>,
    pub matrix: Matrix6<f64>,
    /// Subtracted after the matrix; set by [`Calibration::tare`].
    pub bias: Vector6<f64>,
}

impl Calibration {
    pub fn new(counts_per_unit: [f64; 6], matrix: Matrix6<f64>) -> Self {
        Self {
            counts_per_unit: Vector6::from(counts_per_unit),
            matrix,
            bias: Vector6::zeros(),
        }
    }

    /// The sensor-frame wrench, about the sensor origin, before the bias.
    pub fn raw_wrench(&self, counts: &[i32; 6]) -> Vector6<f64> {
        let scaled = Vector6::from_fn(|i, _| f64::from(counts[i]) / self.counts_per_unit[i]);
        self.matrix * scaled
    }

    /// The sensor-frame wrench about the sensor origin.
    pub fn wrench(&self, counts: &[i32; 6]) -> Wrench {
        Wrench::from_vector(&(self.raw_wrench(counts) - self.bias))
    }

    /// Sets the bias to the mean raw wrench of `samples` (the balance
    /// unloaded, or loaded by what should read as zero). Returns `false`
    /// and leaves the bias unchanged when there are no samples.
    pub fn tare<'a>(&mut self, samples: impl IntoIterator<Item = &'a [i32; 6]>) -> bool {
        let mut sum = Vector6::zeros();
        let mut n = 0usize;
        for counts in samples {
            sum += self.raw_wrench(counts);
            n += 1;
        }
        if n == 0 {
            return false;
        }
        self.bias = sum / n as f64;
        true
    }

    /// The counts a wrench would produce, rounded: the inverse path, for
    /// simulated sensors and tests. `None` if the matrix is singular.
    pub fn counts_for(&self, wrench: &Wrench) -> Option<[i32; 6]> {
        let scaled = self.matrix.try_inverse()? * (wrench.to_vector() + self.bias);
        Some(std::array::from_fn(|i| {
            (scaled[i] * self.counts_per_unit[i]).round() as i32
        }))
    }
}

/// Where the body axes sit in the sensor frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorMount {
    /// Rotation taking sensor-frame components to body-axis components.
    pub sensor_to_body: Matrix3<f64>,
    /// The insect's centre of mass in the sensor frame, m.
    pub centre_of_mass: Vector3<f64>,
}

impl SensorMount {
    /// Body axes pitched by `angle` (rad, nose up) from the sensor axes
    /// about the common y axis, with the centre of mass at `centre_of_mass`.
    pub fn pitched(angle: f64, centre_of_mass: Vector3<f64>) -> Self {
        Self {
            sensor_to_body: pitch_rotation(angle).transpose(),
            centre_of_mass,
        }
    }

    /// The wrench about the centre of mass in body axes:
    /// `F_b = R F_s`, `M_b = R (M_s − r × F_s)`.
    pub fn to_body(&self, sensor: &Wrench) -> Wrench {
        let moment_at_com = sensor.moment - self.centre_of_mass.cross(&sensor.force);
        Wrench {
            force: self.sensor_to_body * sensor.force,
            moment: self.sensor_to_body * moment_at_com,
        }
    }
}

/// Rotation about y by `angle` (nose up) taking the rotated frame's
/// components to the unrotated frame's, for axes with z down.
pub fn pitch_rotation(angle: f64) -> Matrix3<f64> {
    let (s, c) = angle.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn coupled_matrix() -> Matrix6<f64> {
        // A realistic, well-conditioned cross-coupled calibration.
        Matrix6::from_fn(|i, j| {
            if i == j {
                1.0 + 0.01 * i as f64
            } else {
                0.003 * (i as f64 - j as f64)
            }
        })
    }

    #[test]
    fn a_known_wrench_survives_counts_calibration_and_transform() {
        let mut calibration =
            Calibration::new([2.0e6, 2.0e6, 2.0e6, 4.0e8, 4.0e8, 4.0e8], coupled_matrix());
        calibration.bias = Vector6::new(1e-3, -2e-3, 5e-4, 1e-6, -3e-6, 2e-6);
        // The insect's wrench at its centre of mass, in body axes.
        let body = Wrench {
            force: Vector3::new(5e-3, 1e-4, -14e-3),
            moment: Vector3::new(2e-7, -150e-6, 1e-7),
        };
        let mount = SensorMount::pitched(7f64.to_radians(), Vector3::new(0.012, 0.0, -0.004));
        // Build the sensor-frame wrench independently: rotate to the sensor
        // frame, then move the moment from the centre of mass to the origin.
        let r_body_to_sensor = pitch_rotation(7f64.to_radians());
        let force_s = r_body_to_sensor * body.force;
        let sensor = Wrench {
            force: force_s,
            moment: r_body_to_sensor * body.moment + mount.centre_of_mass.cross(&force_s),
        };
        let counts = calibration.counts_for(&sensor).unwrap();
        let recovered = mount.to_body(&calibration.wrench(&counts));
        // One count of quantisation: 5e-7 N and 2.5e-9 N m per channel.
        assert!(
            (recovered.force - body.force).norm() < 2e-6,
            "{:?}",
            recovered.force - body.force
        );
        assert!(
            (recovered.moment - body.moment).norm() < 2e-8,
            "{:?}",
            recovered.moment - body.moment
        );
    }

    #[test]
    fn tare_removes_the_mean_load() {
        let mut calibration = Calibration::new([1e6; 6], Matrix6::identity());
        let loaded = [
            [1000, -2000, 3000, 0, 10, -10],
            [1002, -1998, 3002, 2, 12, -8],
        ];
        assert!(calibration.tare(loaded.iter()));
        let w = calibration.wrench(&[1001, -1999, 3001, 1, 11, -9]);
        assert!(w.force.norm() < 1e-9 && w.moment.norm() < 1e-6);
        assert!(!calibration.tare(std::iter::empty()));
    }
}
