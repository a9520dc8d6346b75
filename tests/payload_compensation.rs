//! Payload identification and compensation checked against a second
//! computation of the loads, the simulated rig's world-frame Newton–Euler:
//! the two load models agree on arbitrary motion, a known payload is
//! identified from static holds, and compensation removes its weight and
//! inertia while pitching. Here, not in `compensation/`, because that
//! second computation is the simulator's.

use nalgebra::{Matrix6, Vector3, Vector6};
use tether_rig::balance::{Calibration, Wrench};
use tether_rig::compensation::{
    PayloadFit, PayloadModel, PlatformKinematics, StaticHold, identify_payload,
    identify_pitch_inertia,
};
use tether_rig::simulated_rig::payload_sensor_wrench;

const G: f64 = 9.8066;

/// The truth, computed a second way: the simulated rig's world-frame
/// Newton–Euler.
fn newton_euler_sensor_wrench(
    m: f64,
    c: Vector3<f64>,
    i_yy: f64,
    k: &PlatformKinematics,
) -> Wrench {
    payload_sensor_wrench(m, c, i_yy, G, k)
}

fn payload() -> (f64, Vector3<f64>, f64) {
    // 1.432 g locust plus a 0.6 g adapter, CoM 18 mm ahead and 6 mm
    // below the sensor origin, slightly off-centre in y.
    (2.032e-3, Vector3::new(0.018, 0.0004, 0.006), 6.0e-7)
}

fn sensor() -> Calibration {
    let matrix = Matrix6::from_fn(|i, j| {
        if i == j {
            1.0
        } else {
            0.002 * (i as f64 - j as f64)
        }
    });
    let mut c = Calibration::new([5e6, 5e6, 5e6, 2e9, 2e9, 2e9], matrix);
    c.bias = Vector6::zeros();
    c
}

/// The sensor's reading through counts: bias added, quantised.
fn read(calibration: &Calibration, true_bias: &Wrench, load: &Wrench) -> Wrench {
    let counts = calibration
        .counts_for(&Wrench {
            force: load.force + true_bias.force,
            moment: load.moment + true_bias.moment,
        })
        .unwrap();
    calibration.wrench(&counts)
}

#[test]
fn the_two_load_models_agree_on_arbitrary_motion() {
    let (m, c, i) = payload();
    let model = PayloadModel {
        mass: m,
        centre_of_mass: c,
        pitch_inertia: i,
        gravity: G,
    };
    let k = PlatformKinematics {
        pitch: 0.3,
        pitch_rate: -4.0,
        pitch_acceleration: 150.0,
        linear_acceleration: Vector3::new(1.5, 0.0, -2.0),
    };
    let a = model.sensor_load(&k);
    let b = newton_euler_sensor_wrench(m, c, i, &k);
    assert!((a.force - b.force).norm() < 1e-12 * m * G);
    assert!((a.moment - b.moment).norm() < 1e-12 * m * G * c.norm());
}

fn identified() -> (PayloadFit, Calibration, Wrench) {
    let (m, c, _) = payload();
    let calibration = sensor();
    let true_bias = Wrench {
        force: Vector3::new(3e-3, -1e-3, 2e-3),
        moment: Vector3::new(1e-5, 4e-5, -2e-5),
    };
    let holds: Vec<StaticHold> = [-20.0f64, -10.0, 0.0, 10.0, 20.0, 30.0]
        .iter()
        .map(|deg| {
            let k = PlatformKinematics {
                pitch: deg.to_radians(),
                ..Default::default()
            };
            StaticHold {
                pitch: k.pitch,
                wrench: read(
                    &calibration,
                    &true_bias,
                    &newton_euler_sensor_wrench(m, c, 0.0, &k),
                ),
                moment_error: 0.0,
            }
        })
        .collect();
    (identify_payload(&holds, G).unwrap(), calibration, true_bias)
}

#[test]
fn a_known_payload_is_identified_to_a_tenth_of_a_percent() {
    let (m, c, _) = payload();
    let (fit, _, true_bias) = identified();
    println!(
        "payload: mass {:.6e} kg (true {m:.6e}), CoM {:?} (true {c:?}); rms residual {:.1e} N, {:.1e} N m",
        fit.mass, fit.centre_of_mass, fit.rms_force_residual, fit.rms_moment_residual
    );
    assert!((fit.mass - m).abs() < 1e-3 * m);
    assert!((fit.centre_of_mass - c).norm() < 1e-3 * c.norm());
    assert!((fit.bias.force - true_bias.force).norm() < 1e-3 * m * G);
}

#[test]
fn compensation_leaves_under_one_percent_of_weight_at_5_hz_pitching() {
    let (m, c, i) = payload();
    let (fit, calibration, true_bias) = identified();
    let omega = 2.0 * std::f64::consts::PI * 5.0;
    let amplitude = 10f64.to_radians();
    let motion: Vec<(PlatformKinematics, Wrench)> = (0..2000)
        .map(|n| {
            let t = n as f64 * 1e-4;
            let k = PlatformKinematics {
                pitch: amplitude * (omega * t).sin(),
                pitch_rate: amplitude * omega * (omega * t).cos(),
                pitch_acceleration: -amplitude * omega * omega * (omega * t).sin(),
                linear_acceleration: Vector3::zeros(),
            };
            (
                k,
                read(
                    &calibration,
                    &true_bias,
                    &newton_euler_sensor_wrench(m, c, i, &k),
                ),
            )
        })
        .collect();
    let inertia = identify_pitch_inertia(&fit, G, &motion).unwrap();
    assert!((inertia - i).abs() < 0.01 * i, "I_yy {inertia} vs {i}");
    let model = PayloadModel {
        mass: fit.mass,
        centre_of_mass: fit.centre_of_mass,
        pitch_inertia: inertia,
        gravity: G,
    };
    let weight = m * G;
    let (mut worst_force, mut worst_moment) = (0.0f64, 0.0f64);
    for (k, raw) in &motion {
        let residual = model.compensate(&(*raw - fit.bias), k);
        worst_force = worst_force.max(residual.force.norm());
        worst_moment = worst_moment.max(residual.moment.norm());
    }
    println!(
        "5 Hz +-10 deg pitching: residual force {:.3}% of weight, moment {:.3}% of m g |c|",
        100.0 * worst_force / weight,
        100.0 * worst_moment / (weight * c.norm())
    );
    assert!(worst_force < 0.01 * weight);
    assert!(worst_moment < 0.01 * weight * c.norm());
    // Uncompensated, the same motion reads about the whole weight.
    let uncompensated = motion
        .iter()
        .map(|(_, w)| (*w - fit.bias).force.norm())
        .fold(0.0, f64::max);
    assert!(uncompensated > 0.9 * weight);
}
