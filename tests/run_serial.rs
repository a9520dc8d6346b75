//! `tether run` over the real serial path: the mock balance as a separate
//! process, the real balance and platform drivers, lockstep. With ideal
//! stages, no noise and no wing-beat wander, trial 1 (released at t0 = 0)
//! must be the NLTP solution of `tether sim`.

use std::process::Command;

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};
use tether_rig::model::{Dynamics, Envelope, load_builtin};
use tether_rig::ode::{AdaptiveOptions, Method, Output};
use tether_rig::offline::{Scenario, simulate};

use crate::common;
use common::{STARVED_MOCK_WATCHDOG, lost_or_rejected, one_mock_at_a_time, unique_rig};
use tether_rig::cli::exit::ExitStatus;
use tether_rig::control::TrialEnd;

/// A run's fault events, from its log, in order: the sample each came at
/// and the cause its code names.
fn faults(log: &std::path::Path) -> Vec<(u64, Option<TrialEnd>)> {
    common::events(log)
        .iter()
        .filter(|e| e.kind == pb::event::Kind::Fault as i32)
        .map(|e| {
            (
                e.sample,
                tether_rig::log::writer::trial_end_from_code(e.code),
            )
        })
        .collect()
}

fn sim_ideal() -> String {
    std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/rig-config/sim-ideal.toml"
    ))
    .unwrap()
}

/// `tether run` over the mock process with the rig config at `config`,
/// writing into `dir`, with the experiment's own arguments (and the
/// starved mock's watchdog, unless they set one).
fn run_over_the_mock(
    dir: &std::path::Path,
    config: &std::path::Path,
    experiment: &[&str],
) -> std::process::Output {
    let watchdog = if experiment.contains(&STARVED_MOCK_WATCHDOG[0]) {
        &[][..]
    } else {
        &STARVED_MOCK_WATCHDOG[..]
    };
    Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--name",
            "run",
            "--rig",
            unique_rig().as_str(),
            "--transport",
            "mock-serial",
        ])
        .args(watchdog)
        .args(experiment)
        .arg("--config")
        .arg(config)
        .arg("--out-dir")
        .arg(dir)
        .output()
        .unwrap()
}

/// One trial of `tether run` over the mock process with this rig config.
fn one_trial_over_the_mock(dir: &std::path::Path, config_text: &str) -> std::process::Output {
    let config = dir.join("rig.toml");
    std::fs::write(&config, config_text).unwrap();
    run_over_the_mock(dir, &config, &["--trials", "1"])
}

/// The seed's angle series, recording times scaled to 0.15 s.
const ANGLE_SERIES: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/rig-config/protocols/angle-series.toml"
);

/// Class 1, the angle series, over the mock process with this rig config.
fn angle_series_over_the_mock(
    dir: &std::path::Path,
    config: &std::path::Path,
) -> std::process::Output {
    let experiment = ["--stream-watchdog-ms", "10000", "--time-scale", "0.01"];
    run_over_the_mock(
        dir,
        config,
        &[&experiment[..], &["--protocol", ANGLE_SERIES]].concat(),
    )
}

#[test]
fn closed_loop_over_the_serial_path_flies_the_nltp_solution() {
    let _turn = one_mock_at_a_time();
    let dir = common::fresh_dir("run-serial");
    let ideal = sim_ideal();
    let mut quiet = ideal.clone();
    for (from, to) in [
        ("clock_ppm = 20.0", "clock_ppm = 0.0"),
        ("frequency_wander = 0.015", "frequency_wander = 0.0"),
        (
            "turbulence_rms = { x_N = 2e-4, z_N = 2e-4, m_N_m = 5e-6 }",
            "turbulence_rms = { x_N = 0.0, z_N = 0.0, m_N_m = 0.0 }",
        ),
        (
            "drift_rms = { x_N = 5e-4, z_N = 5e-4, m_N_m = 1e-5 }",
            "drift_rms = { x_N = 0.0, z_N = 0.0, m_N_m = 0.0 }",
        ),
        ("noise_counts = 20.0", "noise_counts = 0.0"),
        (
            "bias_drift_force_N_per_sqrt_s = 1e-6",
            "bias_drift_force_N_per_sqrt_s = 0.0",
        ),
        (
            "bias_drift_moment_N_m_per_sqrt_s = 1e-8",
            "bias_drift_moment_N_m_per_sqrt_s = 0.0",
        ),
    ] {
        assert!(
            quiet.contains(from),
            "sim-ideal.toml no longer has {from:?}"
        );
        quiet = quiet.replace(from, to);
    }
    // The trial starts at sample 0, as `tether sim` does, at t0 = 0.
    let config = dir.join("rig.toml");
    std::fs::write(&config, &quiet).unwrap();
    let out = run_over_the_mock(
        &dir,
        &config,
        &["--trials", "1", "--first-trial", "at-first-sample"],
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(lost_or_rejected(&dir.join("run.mcap")), 0, "{stdout}");
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let states: Vec<pb::State> = log.decode_all(topics::STATE).unwrap();
    // Trial 1 starts at sample 0, so model time is time since release.
    let flight: Vec<(f64, [f64; 4])> = states
        .iter()
        .filter(|s| s.trial == 0)
        .map(|s| {
            (
                s.time_s,
                [s.u_m_per_s, s.w_m_per_s, s.q_rad_per_s, s.theta_rad],
            )
        })
        .collect();
    let reference = simulate(&Scenario {
        label: "reference".into(),
        model: load_builtin("G").unwrap(),
        dynamics: Dynamics::Nltp,
        perturbation: [0.0; 4],
        t0: 0.0,
        duration: 3.0,
        envelope: Some(Envelope::free_flight()),
        integrator: AdaptiveOptions::new(Method::Dopri5, 1e-11, 1e-13),
        output: Output::Every(1e-4),
    })
    .unwrap();
    let ref_exit = reference.exit_after.unwrap();
    let rig_exit = flight.last().unwrap().0;
    let mut range = [(f64::INFINITY, f64::NEG_INFINITY); 4];
    for y in &reference.trajectory.states {
        for i in 0..4 {
            range[i] = (range[i].0.min(y[i]), range[i].1.max(y[i]));
        }
    }
    let mut worst = [0.0f64; 4];
    for ((t, a), (tr, b)) in flight.iter().zip(
        reference
            .trajectory
            .times
            .iter()
            .zip(&reference.trajectory.states)
            .skip(1),
    ) {
        if (t - tr).abs() > 1e-9 {
            break; // the reference's final point is its exact exit
        }
        for i in 0..4 {
            worst[i] = worst[i].max((a[i] - b[i]).abs() / (range[i].1 - range[i].0));
        }
    }
    println!(
        "serial path, 10 kHz lockstep: exit {rig_exit:.4} s vs NLTP {ref_exit:.4} s; worst discrepancy u {:.3}%, w {:.3}%, q {:.3}%, theta {:.3}% of range",
        100.0 * worst[0],
        100.0 * worst[1],
        100.0 * worst[2],
        100.0 * worst[3]
    );
    assert!(worst.iter().all(|w| *w < 0.02), "{worst:?}");
    assert!(
        (rig_exit - ref_exit).abs() < 1e-3,
        "exits {rig_exit} vs {ref_exit}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The stream watchdog: the mock stalls its stream (a scheduled fault) and
/// the loop, hearing nothing for longer than the watchdog, stops motion.
#[test]
fn a_stalled_stream_stops_motion() {
    let _turn = one_mock_at_a_time();
    let dir = common::fresh_dir("run-stall");
    let ideal = sim_ideal();
    let stalling =
        format!("{ideal}\n[[sim.faults]]\nkind = \"stall\"\nduration_s = 2.0\nat_s = 0.2\n");
    let config = dir.join("rig.toml");
    std::fs::write(&config, stalling).unwrap();
    let out = run_over_the_mock(
        &dir,
        &config,
        &["--trials", "1", "--stream-watchdog-ms", "500"],
    );
    let stdout = common::exited(&out, ExitStatus::StreamFault);
    // Motion stopped on the stall, and on nothing else: one fault, after
    // the 2000 samples the log holds.
    let log = dir.join("run.mcap");
    assert_eq!(
        faults(&log),
        [(2000, Some(TrialEnd::StreamStall))],
        "{stdout}"
    );
    let raw: Vec<pb::RawSample> = read_log(&log).unwrap().decode_all(topics::RAW).unwrap();
    assert!(raw.iter().map(|r| r.sample).eq(0..2000), "{stdout}");
    // The last sample before the stall is 1999: the watchdog's 500 ms,
    // and not much more, pass before motion stops.
    let (sample, wall_ms) = common::reaction(&log, 1999);
    assert_eq!(sample, 2000);
    assert!((500.0..1500.0).contains(&wall_ms), "{wall_ms} ms");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Class 1: the seed's angle series (recording times scaled to 0.15 s) on
/// the mock over the serial path produces exactly the protocol's segments,
/// in order, each of its length and at its angle, recoverable from the log.
#[test]
fn an_angle_series_protocol_is_recorded_segment_by_segment() {
    let _turn = one_mock_at_a_time();
    let dir = common::fresh_dir("run-protocol");
    let out = angle_series_over_the_mock(
        &dir,
        std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/rig-config/sim-ideal.toml"
        )),
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    let protocol = tether_rig::control::Protocol::load(std::path::Path::new(ANGLE_SERIES)).unwrap();
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    let feedback: Vec<pb::PlatformFeedback> = log.decode_all(topics::FEEDBACK).unwrap();
    let flight: Vec<pb::Flight> = log.decode_all(topics::FLIGHT).unwrap();
    // Every sample is logged, so sample k is message k.
    assert!(
        feedback
            .iter()
            .enumerate()
            .all(|(k, f)| f.sample == k as u64)
    );
    let marks: Vec<(i64, bool, u64)> = events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::Segment as i32)
        .map(|e| (e.code, e.text.contains("start"), e.sample))
        .collect();
    assert_eq!(marks.len(), 2 * protocol.segments.len(), "{marks:?}");
    for (expected_index, (pair, segment)) in marks.chunks(2).zip(&protocol.segments).enumerate() {
        let (start, end) = (pair[0], pair[1]);
        assert_eq!(start.0, expected_index as i64, "segments out of order");
        assert!(start.1 && !end.1 && end.0 == start.0, "{pair:?}");
        let members = start.2 as usize..end.2 as usize;
        assert_eq!(
            members.len(),
            1500,
            "segment {expected_index} ({}) has {} samples",
            segment.label,
            members.len()
        );
        // All at the segment's angle and speed.
        assert!(feedback[members.clone()].iter().all(|f| {
            (f.achieved_alpha_rad - segment.alpha).abs() < 1e-6
                && (f.achieved_speed_m_per_s - segment.speed).abs() < 1e-6
        }));
        // The locust flies throughout and its wing beat is seen.
        assert!(
            flight[members].iter().all(|f| f.flying),
            "segment {expected_index}: not flying"
        );
    }
    assert_eq!(lost_or_rejected(&dir.join("run.mcap")), 0, "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The platform watchdog: a lost heartbeat and a drive fault each stop
/// motion.
#[test]
fn a_lost_heartbeat_or_a_drive_fault_stops_motion() {
    let _turn = one_mock_at_a_time();
    let ideal = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/rig-config/sim-ideal.toml"
    ))
    .unwrap();
    // The drive's fault code, when the fault is the drive's.
    for (n, (fault, drive_code)) in [
        (
            "kind = \"lost_heartbeat\"\nduration_s = 0.4\nat_s = 0.2",
            None,
        ),
        (
            "kind = \"drive_fault\"\ncode = 8976\nat_s = 0.2",
            Some("0x2310"),
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let dir = common::fresh_dir(&format!("run-platform-{n}"));
        let out = one_trial_over_the_mock(&dir, &format!("{ideal}\n[[sim.faults]]\n{fault}\n"));
        let stdout = common::exited(&out, ExitStatus::PlatformFault);
        let log = dir.join("run.mcap");
        // One fault stopped motion, the platform's.
        let stops = faults(&log);
        let [(after, Some(TrialEnd::PlatformFault))] = stops[..] else {
            panic!("{stops:?}\n{stdout}")
        };
        let contents = read_log(&log).unwrap();
        match drive_code {
            // The drive's fault code, decoded beside its event.
            Some(code) => {
                assert_eq!(
                    contents.meta("platform_fault", "code"),
                    Some(code),
                    "{stdout}"
                );
                assert_eq!(
                    contents.meta("platform_fault", "sample"),
                    Some(after.to_string().as_str())
                );
            }
            // No drive fault: the heartbeat's loss. The log does not tell
            // it from the platform's other stops (a drive not enabled, a
            // stage off its model), which it records alike; the line
            // that stopped motion does.
            None => {
                assert_eq!(contents.meta("platform_fault", "code"), None);
                assert!(stdout.contains("PLATFORM HEARTBEAT LOST"), "{stdout}");
            }
        }
        // Stopped within the watchdog (0.25 s, 2500 samples) of the fault
        // at sample 2000.
        assert!(
            (2000..2000 + 2500 + 100).contains(&after),
            "stopped after {after} samples"
        );
        // In lockstep the samples come at the sample rate, so the wall
        // time follows the samples: a heartbeat's 250 ms watchdog, or the
        // next heartbeat (100 Hz) carrying the drive's fault.
        let (_, wall_ms) = common::reaction(&dir.join("run.mcap"), 2000);
        assert!(wall_ms < 1000.0, "{wall_ms} ms");
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// The fault matrix's sample-driven rows over the real serial path, timed
/// in wall time as well: a saturated channel and an ADC fault flag stop
/// motion at the first sample that carries them, and leaving the envelope
/// ends the trial at the sample that left it. The wall time is the loop's
/// own reaction, from the host's receipt of that sample.
#[test]
fn sample_driven_faults_are_met_within_their_samples_in_wall_time_too() {
    use tether_rig::log::schema::event::Kind;
    let _turn = one_mock_at_a_time();
    let ideal = sim_ideal();
    let dir = |name: &str| common::fresh_dir(&format!("run-{name}"));
    for (name, fault) in [
        (
            "saturated",
            "kind = \"saturate_channel\"\nchannel = 4\nduration_s = 0.1\nat_s = 0.2",
        ),
        ("adc", "kind = \"adc_fault\"\nduration_s = 0.1\nat_s = 0.2"),
    ] {
        let dir = dir(name);
        let out = one_trial_over_the_mock(&dir, &format!("{ideal}\n[[sim.faults]]\n{fault}\n"));
        let stdout = common::exited(&out, ExitStatus::SensorFault);
        assert_eq!(
            faults(&dir.join("run.mcap")),
            [(2000, Some(TrialEnd::SensorFault))],
            "{name}: {stdout}"
        );
        let (sample, wall_ms) = common::reaction(&dir.join("run.mcap"), 2000);
        assert_eq!(sample, 2000, "{name}");
        assert!(wall_ms < 100.0, "{name}: {wall_ms} ms");
        let _ = std::fs::remove_dir_all(&dir);
    }

    // The envelope: the first logged state outside it is the onset.
    let envelope = dir("envelope");
    let out = one_trial_over_the_mock(&envelope, &ideal);
    let stdout = common::exited(&out, ExitStatus::Success);
    assert_eq!(
        common::trial_ends(&envelope.join("run.mcap")),
        [TrialEnd::LeftEnvelope],
        "{stdout}"
    );
    let log = read_log(&envelope.join("run.mcap")).unwrap();
    let states: Vec<pb::State> = log.decode_all(topics::STATE).unwrap();
    let outside = states
        .iter()
        .find(|s| !s.inside_envelope)
        .expect("no state outside the envelope")
        .sample;
    let (sample, wall_ms) = common::reaction_of(
        &envelope.join("run.mcap"),
        outside,
        Kind::TrialEnd,
        "LeftEnvelope",
    );
    assert_eq!(sample, outside);
    assert!(wall_ms < 100.0, "{wall_ms} ms");
    let _ = std::fs::remove_dir_all(&envelope);
}

/// Class 1 ends on a saturated channel too, and says at which sample and
/// on which channel: a protocol has no trial table to show it in (one CI
/// run printed a bare "STOPPED ON A FAULT").
#[test]
fn a_protocol_stopped_by_a_saturated_channel_names_the_sample_and_channel() {
    let _turn = one_mock_at_a_time();
    let dir = common::fresh_dir("run-protocol-fault");
    let config = dir.join("rig.toml");
    std::fs::write(
        &config,
        format!(
            "{}\n[[sim.faults]]\nkind = \"saturate_channel\"\nchannel = 4\nduration_s = 0.1\nat_s = 0.2\n",
            sim_ideal()
        ),
    )
    .unwrap();
    let out = angle_series_over_the_mock(&dir, &config);
    let stdout = common::exited(&out, ExitStatus::SensorFault);
    let log = dir.join("run.mcap");
    assert_eq!(
        faults(&log),
        [(2000, Some(TrialEnd::SensorFault))],
        "{stdout}"
    );
    // The sample it stopped at is the first saturated, on My (channel 4)
    // alone: no other channel, no ADC fault.
    let raw: Vec<pb::RawSample> = read_log(&log).unwrap().decode_all(topics::RAW).unwrap();
    let stopped_at = raw.iter().find(|r| r.sample == 2000).expect("sample 2000");
    assert_eq!(stopped_at.status, 1 << 4, "{stdout}");
    assert!(raw.iter().all(|r| r.sample >= 2000 || r.status == 0));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Class 2: a flow recorded by `tether sim` played back on the mock over
/// the serial path: at every sample the insect was given exactly the
/// recorded flow, interpolated to the sample time.
#[test]
fn a_recorded_flow_is_played_back_sample_by_sample() {
    let _turn = one_mock_at_a_time();
    let dir = common::fresh_dir("run-playback");
    let tether = env!("CARGO_BIN_EXE_tether");
    let sim = Command::new(tether)
        .args([
            "sim",
            "--locust",
            "G",
            "--duration",
            "0.3",
            "--envelope",
            "none",
            "--name",
            "recorded",
            "--out-dir",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(sim.status.success());
    let recorded = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|x| x == "csv"))
        .unwrap();
    let out = Command::new(tether)
        .args([
            "run",
            "--name",
            "run",
            "--rig",
            unique_rig().as_str(),
            "--transport",
            "mock-serial",
            "--stream-watchdog-ms",
            "10000",
            "--playback",
        ])
        .arg(&recorded)
        .args([
            "--config",
            concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml"),
            "--out-dir",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = common::exited(&out, ExitStatus::Success);
    assert_eq!(lost_or_rejected(&dir.join("run.mcap")), 0, "{stdout}");
    let trajectory = tether_rig::control::FlowTrajectory::load_csv(&recorded).unwrap();
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    let start = events
        .iter()
        .find(|e| e.kind == pb::event::Kind::Segment as i32)
        .expect("the playback's start is marked")
        .sample;
    let feedback: Vec<pb::PlatformFeedback> = log.decode_all(topics::FEEDBACK).unwrap();
    let played: Vec<&pb::PlatformFeedback> =
        feedback.iter().filter(|f| f.sample >= start).collect();
    // 0.3 s at 10 kHz, every sample checked against the recording.
    assert!(played.len() >= 3000, "{} samples", played.len());
    for f in played {
        let t = (f.sample - start) as f64 / 1e4;
        let (alpha, speed) = trajectory.at(t).unwrap();
        assert!(
            (f.achieved_alpha_rad - alpha).abs() < 1e-6
                && (f.achieved_speed_m_per_s - speed).abs() < 1e-6,
            "t = {t}: {f:?}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// `rig-config/sim-serial.toml` runs the mock as a child over ptys by its
/// `[run]` section; a controller whose stdout is closed early (piped into
/// `head`) flies on and finishes its log instead of dying on a print.
#[test]
fn sim_serial_runs_over_the_pty_and_a_closed_stdout_does_not_stop_it() {
    let _turn = one_mock_at_a_time();
    use std::io::BufRead;
    let dir = common::fresh_dir("run-sim-serial");
    let mut child = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--name",
            "run",
            "--config",
            concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-serial.toml"),
            "--trials",
            "1",
            "--rig",
            &format!("sim-serial-{}", std::process::id()),
            "--out-dir",
        ])
        .arg(&dir)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    // The reader is dropped here: every later print hits a closed pipe.
    // (What the run is over, the log's metadata says below.)
    assert!(!first.is_empty(), "the run printed nothing before its end");
    assert!(child.wait().unwrap().success());
    let log = read_log(&dir.join("run.mcap")).unwrap();
    assert!(log.is_complete());
    assert_eq!(
        log.meta("tether", "transport"),
        Some("mock process over ptys, lockstep")
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Realistic stages over the serial path: the loop estimates the stages'
/// motion from the commands it sent, through its model of them, and flies
/// the same first trial as the in-process rig, whose compensation uses the
/// simulated stages' true motion.
#[test]
fn realistic_stages_over_the_serial_path_fly_the_in_process_trial() {
    let _turn = one_mock_at_a_time();
    let dir = common::fresh_dir("run-realistic");
    let sim = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim.toml"))
        .unwrap();
    // The controller's model runs on the nominal sample clock.
    assert!(sim.contains("clock_ppm = 20.0"));
    let config = sim.replace("clock_ppm = 20.0", "clock_ppm = 0.0");
    let over_serial = one_trial_over_the_mock(&dir, &config);
    let stdout = common::succeeded(&over_serial);
    assert_eq!(
        common::saturated_samples_in_trials(&dir.join("run.mcap")),
        0,
        "{stdout}"
    );
    // The host's model of the realistic stages is the plant, and in
    // lockstep every setpoint takes effect as modelled: the platform's own
    // feedback (1 kHz) agrees with it to the wire's f32 throughout.
    let (frames, _, beyond) = common::stage_model_in_log(&dir.join("run.mcap"));
    assert!(frames > 100.0 && beyond == 0.0, "{stdout}");
    let serial_log = read_log(&dir.join("run.mcap")).unwrap();
    let in_process_dir = dir.join("in-process");
    let in_process = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--name",
            "run",
            "--rig",
            unique_rig().as_str(),
            "--transport",
            "in-process",
            "--trials",
            "1",
            "--config",
        ])
        .arg(dir.join("rig.toml"))
        .arg("--out-dir")
        .arg(&in_process_dir)
        .output()
        .unwrap();
    assert!(in_process.status.success());
    let in_process_log = read_log(&in_process_dir.join("run.mcap")).unwrap();
    let alpha = |log: &tether_rig::log::LogContents| -> Vec<f64> {
        let states: Vec<pb::State> = log.decode_all(topics::STATE).unwrap();
        states
            .iter()
            .filter(|s| s.trial == 0)
            .map(|s| s.alpha_rad)
            .collect()
    };
    let (serial, reference) = (alpha(&serial_log), alpha(&in_process_log));
    let range = reference.iter().copied().fold(f64::NEG_INFINITY, f64::max)
        - reference.iter().copied().fold(f64::INFINITY, f64::min);
    let worst = serial
        .iter()
        .zip(&reference)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    println!(
        "realistic stages: serial trial 1 of {} samples against in-process {}; alpha within {worst:.2e} rad ({:.2e} of its range)",
        serial.len(),
        reference.len(),
        worst / range
    );
    assert!(serial.len().abs_diff(reference.len()) <= 10);
    assert!(worst < 0.005 * range, "{worst} rad of {range}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A device unplugged mid-trial: the stream stops, motion stops (a stream
/// stall, or the gap when it comes back), the log is complete with every sample up to the unplug, no
/// panic; and a new run afterwards starts and flies cleanly.
#[test]
fn an_unplugged_device_stops_motion_and_the_next_run_starts_cleanly() {
    let _turn = one_mock_at_a_time();
    let dir = common::fresh_dir("run-unplug");
    let ideal = sim_ideal();
    let unplugging =
        format!("{ideal}\n[[sim.faults]]\nkind = \"disconnect\"\nduration_s = 1.0\nat_s = 0.3\n");
    let out = one_trial_over_the_mock(&dir, &unplugging);
    let stdout = common::exited(&out, ExitStatus::StreamFault);
    // Silence past the watchdog, or (when the lockstep mock, behind its
    // pace, makes the unplugged second in less than that) the gap in the
    // sequence when it comes back: either stops motion, at the first
    // sample not received. The gap's size is not in the log (the sample
    // after it is never logged): the line that stopped motion says it.
    match faults(&dir.join("run.mcap"))[..] {
        [(3000, Some(TrialEnd::StreamStall))] => {}
        [(3000, Some(TrialEnd::StreamGap))] => assert!(
            stdout.contains("STREAM GAP: 10000 samples lost"),
            "{stdout}"
        ),
        ref other => panic!("{other:?}\n{stdout}"),
    }
    assert!(!String::from_utf8_lossy(&out.stderr).contains("panicked"));
    let log = read_log(&dir.join("run.mcap")).unwrap();
    assert!(log.is_complete());
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    assert_eq!(raw.len(), 3000, "every sample before the unplug at 0.3 s");
    assert!(raw.windows(2).all(|w| w[1].sequence == w[0].sequence + 1));
    // The next run, on the same rig, is not blocked by anything the first
    // left behind (but its recording, which is never replaced: moved).
    for file in ["run.mcap", "run.rig.toml"] {
        std::fs::rename(dir.join(file), dir.join(format!("unplugged-{file}"))).unwrap();
    }
    let again = one_trial_over_the_mock(&dir, &ideal);
    let stdout = common::exited(&again, ExitStatus::Success);
    assert_eq!(
        common::trial_ends(&dir.join("run.mcap")),
        [TrialEnd::LeftEnvelope],
        "{stdout}"
    );
    assert_eq!(faults(&dir.join("run.mcap")), [], "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}
