//! The payload-calibration phase on the simulated rig: holds at three
//! pitch angles with the insect at rest give the balance's bias and the
//! payload's mass and centre of mass, checked against the rig's own truth;
//! a hold the insect flaps through is started again; then the session
//! arms and flies.

use crate::common;

use nalgebra::Vector6;
use tether_rig::control::{
    FirstTrial, LoopConfig, LoopCore, PayloadCalibration, PayloadCalibrationPlan, Phase, Session,
    SessionConfig,
};
use tether_rig::cueing::CueingConfig;
use tether_rig::model::{forward_flight, load_builtin};
use tether_rig::simulated_rig::{RigConfig, SimulatedRig};
use tether_rig::stages::{PlatformPose, Stages};

const RATE: u32 = 10_000;

#[test]
fn holds_at_three_angles_find_the_bias_and_the_payload_and_a_flapped_hold_is_repeated() {
    let model = load_builtin("G").unwrap();
    let trim = forward_flight(&model).unwrap();
    let mut rig_config = RigConfig::reference(&model);
    rig_config.ideal_actuators = false;
    rig_config.initial_pose = PlatformPose {
        pitch: trim.alpha,
        surge: 0.0,
        heave: 0.0,
    };
    rig_config.tunnel_speed = trim.speed;
    rig_config.sensor.noise_counts = 20.0;
    rig_config.sensor.bias = [2e-3, -1e-3, 3e-3, 2e-5, -3e-5, 1e-5];
    // At rest, except for a flapping bout across the second hold.
    rig_config.locust.bouts = vec![(0.0, 2.8), (3.0, 10.0)];
    let mut rig = SimulatedRig::new(&model, rig_config.clone());
    let mut loop_config = LoopConfig {
        cueing: CueingConfig::for_stages(&Stages::realistic(), RATE),
        ..LoopConfig::trimmed_free_flight(
            &model,
            &trim,
            RATE,
            rig.sensor().calibration().clone(),
            rig_config.payload,
            rig_config.mount,
        )
    };
    // What the controller starts from: no bias, a payload 10% off.
    loop_config.calibration.bias = Vector6::zeros();
    loop_config.payload.mass *= 1.1;
    loop_config.payload.centre_of_mass *= 0.9;
    let plan = PayloadCalibrationPlan {
        angles_deg: vec![-20.0, 5.0, 30.0],
        settle_s: 0.2,
        hold_s: 1.0,
        pitch_rate_deg_per_s: 60.0,
        pitch_acceleration_deg_per_s2: 500.0,
    };
    let mut session = Session::new(
        LoopCore::new(loop_config),
        SessionConfig {
            trials: 1,
            trial_time_limit: 0.2,
            rest_time: 0.2,
            return_pitch_rate: 1.0,
            return_pitch_acceleration: 2500.0,
            return_speed_rate: 2.0,
            first_trial: FirstTrial::OnSteadyFlight,
        },
    )
    .with_payload_calibration(PayloadCalibration::new(
        &plan,
        trim.alpha,
        RATE,
        model.gravity,
    ));
    let mut command = session.command();
    let mut phases = Vec::new();
    let mut flapped_in_second_hold = 0;
    for k in 0..15 * u64::from(RATE) {
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        assert!(!sample.status.any_saturated(), "saturated at {k}");
        let step = session.step(&sample.counts, sample.status, &truth.kinematics);
        if phases.last() != Some(&step.phase) && !matches!(step.phase, Phase::Running { .. }) {
            phases.push(step.phase);
        }
        if step.phase == (Phase::Calibrating { hold: 1 }) && step.flight_status.flying {
            flapped_in_second_hold += 1;
        }
        command = step.command;
        if matches!(step.phase, Phase::Done | Phase::Fault { .. }) {
            break;
        }
    }
    let fit = session
        .payload_calibration()
        .expect("the calibration finished")
        .unwrap();
    let truth = rig_config.payload;
    let true_bias = rig_config.sensor.bias;
    // The tare is taken in the flow, so the body's drag at rest (along
    // body x, which is sensor x on this mount, acting at the insect's
    // centre of mass) reads as bias, and so does its moment.
    let drag = -0.5 * 1.2 * trim.speed * trim.speed * rig_config.locust.body_drag_area;
    let drag_moment = rig_config.mount.centre_of_mass.z * drag;
    println!(
        "payload: mass {:.5} g (true {:.5}), centre of mass ({:.4}, {:.4}, {:.4}) mm (true ({:.4}, {:.4}, {:.4}))",
        fit.mass * 1e3,
        truth.mass * 1e3,
        fit.centre_of_mass.x * 1e3,
        fit.centre_of_mass.y * 1e3,
        fit.centre_of_mass.z * 1e3,
        truth.centre_of_mass.x * 1e3,
        truth.centre_of_mass.y * 1e3,
        truth.centre_of_mass.z * 1e3,
    );
    println!(
        "bias: force error ({:.2e}, {:.2e}, {:.2e}) N after the drag {drag:.3e} N, moment error after its moment ({:.2e}, {:.2e}, {:.2e}) N m; residual RMS {:.2e} N, {:.2e} N m",
        fit.bias.force.x - true_bias[0] - drag,
        fit.bias.force.y - true_bias[1],
        fit.bias.force.z - true_bias[2],
        fit.bias.moment.x - true_bias[3],
        fit.bias.moment.y - true_bias[4] - drag_moment,
        fit.bias.moment.z - true_bias[5],
        fit.rms_force_residual,
        fit.rms_moment_residual,
    );
    assert!((fit.mass / truth.mass - 1.0).abs() < 1e-3);
    assert!((fit.centre_of_mass - truth.centre_of_mass).norm() < 1e-4);
    let force_error = Vector6::new(
        fit.bias.force.x - true_bias[0] - drag,
        fit.bias.force.y - true_bias[1],
        fit.bias.force.z - true_bias[2],
        0.0,
        0.0,
        0.0,
    );
    assert!(force_error.norm() < 1e-4, "{force_error}");
    assert!((fit.bias.moment.y - true_bias[4] - drag_moment).abs() < 1e-8);
    // Holds 0, 1, 2, the return, armed, and the trial. The insect flapped
    // through the second hold, whose samples until then were thrown away
    // (the wing beat's mean Z alone is its weight, ~14 mN: kept, it would
    // wreck the fit above).
    let holds: Vec<u32> = phases
        .iter()
        .filter_map(|p| match p {
            Phase::Calibrating { hold } => Some(*hold),
            _ => None,
        })
        .collect();
    assert_eq!(holds, [0, 1, 2, 3]);
    assert!(phases.contains(&Phase::Armed), "{phases:?}");
    assert_eq!(session.trials.len(), 1, "{phases:?}");
    assert!(session.trials[0].first_sample > 10 * u64::from(RATE));
    assert!(flapped_in_second_hold > 500, "{flapped_in_second_hold}");
}

/// The open-loop classes calibrate first too: `tether run` with
/// rig-config/sim.toml (its `[payload_calibration]`, the insect resting
/// for its first 8 s) on a class 1 protocol and a class 2 playback. The
/// fit, from the log's event, is the simulated rig's truth in sim.toml;
/// nothing is recorded before it; and the log replays bit for bit, the
/// calibration included.
#[test]
fn protocols_and_playbacks_start_with_the_payload_calibration() {
    use std::process::Command;
    use tether_rig::log::schema as pb;
    use tether_rig::log::{read_log, topics};

    let dir = common::fresh_dir("tare");
    let playback = dir.join("flow.csv");
    let mut csv = String::from("t_s,alpha_rad,U_m_per_s\n");
    for i in 0..=100 {
        let t = f64::from(i) * 0.01;
        csv += &format!("{t},{},{}\n", 0.15 + 0.05 * t, 3.0 + 0.5 * t);
    }
    std::fs::write(&playback, csv).unwrap();
    let protocol = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/rig-config/protocols/angle-series.toml"
    );
    for (name, args) in [
        (
            "protocol",
            vec!["--protocol", protocol, "--time-scale", "0.01"],
        ),
        ("playback", vec!["--playback", playback.to_str().unwrap()]),
    ] {
        let out = Command::new(env!("CARGO_BIN_EXE_tether"))
            .args([
                "run",
                "--as-fast-as-possible",
                "--rig",
                &common::unique_rig(),
                "--name",
                name,
            ])
            .args(&args)
            .arg("--out-dir")
            .arg(&dir)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{name}: {stdout}");
        let log_path = dir.join(format!("{name}.mcap"));
        let log = read_log(&log_path).unwrap();
        let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
        let fit = events
            .iter()
            .find(|e| e.text.starts_with("payload calibrated"))
            .unwrap_or_else(|| panic!("{name}: no payload calibration in the log: {events:?}"));
        let first_segment = events
            .iter()
            .find(|e| e.kind == pb::event::Kind::Segment as i32)
            .unwrap_or_else(|| panic!("{name}: no segment"));
        assert!(
            fit.sample < first_segment.sample,
            "{name}: recorded before the calibration"
        );
        // "mass 2.0335 g, centre of mass (14.83, -0.00, 4.97) mm (x ± 0.031,
        // z ± 0.005 mm), bias force (fx, fy, fz) N, moment (mx, my, mz) N m; ..."
        let numbers: Vec<f64> = fit
            .text
            .split(|c: char| !(c.is_ascii_digit() || c == '.' || c == '-' || c == 'e'))
            .filter_map(|w| w.parse().ok())
            .collect();
        let (mass_g, com_mm, uncertainty_mm, bias_force) =
            (numbers[0], &numbers[1..4], &numbers[4..6], &numbers[6..9]);
        // The holds' spread places the centre of mass well within the
        // flight's need.
        for u in uncertainty_mm {
            assert!(
                *u > 0.0 && *u < 1e3 * tether_rig::compensation::CENTRE_OF_MASS_UNCERTAINTY_LIMIT_M,
                "{name}: {}",
                fit.text
            );
        }
        // sim.toml: 2.032 g at (15, 0, 5) mm; bias (2, -1, 3) mN. The tare
        // is taken in the flow, so the resting body's drag reads as bias.
        assert!((mass_g - 2.032).abs() < 0.02, "{name}: {}", fit.text);
        for (got, want) in com_mm.iter().zip([15.0, 0.0, 5.0]) {
            assert!((got - want).abs() < 0.5, "{name}: {}", fit.text);
        }
        for (got, want) in bias_force.iter().zip([2e-3, -1e-3, 3e-3]) {
            assert!((got - want).abs() < 1e-3, "{name}: {}", fit.text);
        }
        common::replay_report(&log_path);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
