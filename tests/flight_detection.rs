//! The flight detector against the simulated locust: a rest bout and the
//! return to flight are found within a few beats, and the first verdict
//! is earned after the hold-off unless flight is assumed. Here, not in
//! `control/flight.rs`, because the locust they fly is the simulator's.

use tether_rig::control::{FlightDetector, FlightDetectorConfig};
use tether_rig::model::load_builtin;
use tether_rig::simulated_rig::{LocustSimConfig, SimulatedLocust};

#[test]
fn a_rest_bout_is_detected_and_the_return_to_flight_too() {
    let model = load_builtin("G").unwrap();
    let config = LocustSimConfig {
        bouts: vec![(1.0, 2.0)],
        frequency_wander: 0.02,
        ..Default::default()
    };
    let mut locust = SimulatedLocust::new(&model, config, 5);
    let mut detector = FlightDetector::new(FlightDetectorConfig::default(), 10_000);
    let (mut stopped_at, mut resumed_at, mut frequency_while_flying) = (None, None, Vec::new());
    for k in 0..30_000u64 {
        let truth = locust.step(1e-4, model.alpha_ref, model.speed_ref, 0.0);
        let status = detector.update(truth.forces.z);
        let t = k as f64 * 1e-4;
        if t > 0.5 && t < 1.0 {
            assert!(status.flying, "lost the flight at {t} s");
            frequency_while_flying.push(status.frequency_hz);
        }
        // The first verdict is earned (below), so the stop counts only
        // after flight was seen.
        if !status.flying && stopped_at.is_none() && t > 0.5 {
            stopped_at = Some(t);
        }
        if status.flying && stopped_at.is_some() && resumed_at.is_none() {
            resumed_at = Some(t);
        }
    }
    let stopped = stopped_at.expect("the rest was not detected");
    let resumed = resumed_at.expect("the return to flight was not detected");
    println!("rest 1.0–2.0 s detected at {stopped:.3} s, flight again at {resumed:.3} s");
    assert!(stopped > 1.0 && stopped < 1.4, "{stopped}");
    assert!(resumed > 2.0 && resumed < 2.4, "{resumed}");
    let mean = frequency_while_flying.iter().sum::<f64>() / frequency_while_flying.len() as f64;
    assert!((mean - 20.0).abs() < 1.0, "wing-beat frequency {mean} Hz");
}

/// The verdict is earned: "not flying" until the beats have been seen
/// for the hold-off, while a detector told to assume flight says
/// "flying" from the first sample and keeps saying it on a flying
/// locust.
#[test]
fn flight_from_the_first_sample_is_seen_after_the_hold_off_unless_assumed() {
    let model = load_builtin("G").unwrap();
    let mut locust = SimulatedLocust::new(&model, LocustSimConfig::default(), 5);
    let config = FlightDetectorConfig::default();
    let mut earned = FlightDetector::new(config, 10_000);
    let mut assumed = FlightDetector::assuming_flight(config, 10_000);
    let mut first_flying = None;
    for k in 0..5000u64 {
        let z = locust
            .step(1e-4, model.alpha_ref, model.speed_ref, 0.0)
            .forces
            .z;
        let (e, a) = (earned.update(z), assumed.update(z));
        assert!(a.flying, "the assumed verdict dropped at sample {k}");
        if e.flying {
            first_flying.get_or_insert(k);
        } else {
            assert!(first_flying.is_none(), "flight lost again at sample {k}");
        }
    }
    let t = first_flying.expect("flight never seen") as f64 * 1e-4;
    // At least the hold-off; at most two 50 ms beats to time one more.
    assert!(t >= config.hold_off && t < config.hold_off + 0.1, "{t} s");
}
