//! `tether check` on rig-config/rig-serial.toml pointed at a free-running
//! `tether mock-balance --serial` over real ptys. A healthy rig passes,
//! and the report's figures are the mock's truth: the rate its clock
//! runs at, and each channel's mean and noise as the simulated sensor
//! makes them (the same rig stepped in this process gives the wrench it
//! feels; its config gives the bias and the noise in counts). Faults
//! injected in the mock, and a config that does not match it, fail with
//! the device and the field named, and the exit status of their kind.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use serde_json::Value;
use tether_rig::rig::RigSpec;
use tether_rig::run::check::MIN_REST_MARGIN;
use tether_rig::simulated_rig::SimulatedRig;

use crate::common;
use common::{KilledOnDrop as Mock, announced, fresh_dir, one_mock_at_a_time};

const RIG_SERIAL: &str = include_str!("../rig-config/rig-serial.toml");
const SIM: &str = include_str!("../rig-config/sim.toml");

fn test_dir(name: &str) -> PathBuf {
    fresh_dir(&format!("check-{name}"))
}

/// sim.toml with nothing at rest but the sensor's white noise: no
/// turbulence, no slow drift of the insect's forces or of the bias, so
/// the noise the check measures is the converter's alone.
fn quiet_sim(dir: &Path) -> PathBuf {
    let edits = [
        (
            "turbulence_rms = { x_N = 2e-4, z_N = 2e-4, m_N_m = 5e-6 }",
            "turbulence_rms = { x_N = 0.0, z_N = 0.0, m_N_m = 0.0 }",
        ),
        (
            "drift_rms = { x_N = 5e-4, z_N = 5e-4, m_N_m = 1e-5 }",
            "drift_rms = { x_N = 0.0, z_N = 0.0, m_N_m = 0.0 }",
        ),
        (
            "bias_drift_force_N_per_sqrt_s = 1e-6",
            "bias_drift_force_N_per_sqrt_s = 0.0",
        ),
        (
            "bias_drift_moment_N_m_per_sqrt_s = 1e-8",
            "bias_drift_moment_N_m_per_sqrt_s = 0.0",
        ),
    ];
    let mut text = SIM.to_string();
    for (from, to) in edits {
        assert!(text.contains(from), "sim.toml changed: {from}");
        text = text.replace(from, to);
    }
    let path = dir.join("device.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The mock, free-running with the firmware's latch, and its two ptys.
fn start_mock(sim: &Path, faults: &[&str]) -> (Mock, String, String) {
    let mut command = Command::new(env!("CARGO_BIN_EXE_tether"));
    command
        .args([
            "mock-balance",
            "--serial",
            "--setpoint-latency-samples",
            "20",
        ])
        .args(["--duration", "60", "--config"])
        .arg(sim);
    for fault in faults {
        command.args(["--fault", fault]);
    }
    let mut child = command.stdout(Stdio::piped()).spawn().unwrap();
    let (balance, platform) = announced(&mut child, "serial: ", "platform: ");
    (Mock(child), balance, platform)
}

/// rig-serial.toml with its ports on the mock's ptys, and `edit` applied.
fn rig_config(dir: &Path, balance: &str, platform: &str, edit: (&str, &str)) -> PathBuf {
    assert!(
        RIG_SERIAL.contains(edit.0),
        "rig-serial.toml changed: {}",
        edit.0
    );
    let text = RIG_SERIAL
        .replace("\"/dev/ttyUSB0\"", &format!("{balance:?}"))
        .replace("\"/dev/ttyUSB1\"", &format!("{platform:?}"))
        .replace(edit.0, edit.1);
    let path = dir.join("rig.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn tether_check(config: &Path, extra: &[&str]) -> (Output, Value) {
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("check")
        .arg("--config")
        .arg(config)
        .arg("--json")
        .args(extra)
        .output()
        .unwrap();
    let report = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "no JSON report ({e}):\n{}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    });
    (out, report)
}

/// A check against the mock with `faults` and the rig config edited by
/// `edit`: its exit status and report.
fn check_with(name: &str, faults: &[&str], edit: (&str, &str)) -> (Option<i32>, Value) {
    let _turn = one_mock_at_a_time();
    let dir = test_dir(name);
    let sim = quiet_sim(&dir);
    let (mock, balance, platform) = start_mock(&sim, faults);
    let config = rig_config(&dir, &balance, &platform, edit);
    let (out, report) = tether_check(&config, &[]);
    drop(mock);
    (out.status.code(), report)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap_or_else(|| panic!("not a number: {v}"))
}

/// The first failure's device and field.
fn first_failure(report: &Value) -> (String, String) {
    let first = &report["failures"][0];
    (
        first["device"].as_str().unwrap_or_default().to_string(),
        first["field"].as_str().unwrap_or_default().to_string(),
    )
}

#[test]
fn a_healthy_rig_passes_with_the_mock_s_rate_noise_and_bias() {
    let _turn = one_mock_at_a_time();
    let dir = test_dir("healthy");
    let sim = quiet_sim(&dir);
    let (mock, balance, platform) = start_mock(&sim, &[]);
    let config = rig_config(&dir, &balance, &platform, ("", ""));
    let (out, report) = tether_check(&config, &[]);
    drop(mock);
    assert_eq!(out.status.code(), Some(0), "{report:#}");
    assert_eq!(report["failures"], Value::Array(vec![]), "{report:#}");

    // The mock's truth: its config, and the rig it simulates stepped here
    // through the same samples (its insect's wings still beat for the
    // first tenth of a second of its rest; its pose and tunnel hold).
    let spec = RigSpec::load(&sim).unwrap();
    let truth = spec.simulated(&sim).unwrap().clone();
    let sensor = truth.sensor.clone();
    let samples = report["balance"]["samples"].as_u64().unwrap();
    let mut rig = SimulatedRig::new(&spec.model, truth.clone());
    let felt: Vec<_> = (0..samples)
        .map(|_| {
            rig.step(truth.initial_pose, truth.tunnel_speed)
                .1
                .sensor_wrench
                .to_vector()
        })
        .collect();
    let samples = samples as f64;
    let b = &report["balance"];
    // The mock paces whole nanoseconds: 1e9 / (rate (1 + ppm)) truncated.
    let period_ns =
        (1e9 / (f64::from(truth.sample_rate_hz) * (1.0 + truth.clock_ppm * 1e-6))) as u64;
    let true_rate = 1e9 / period_ns as f64;
    // The earliest arrivals at each end, ~0.5 s apart, on a link whose
    // least delay varies by well under 0.5 ms: 1e-3 of the rate.
    let measured = f(&b["measured_rate_hz"]);
    assert!(
        (measured / true_rate - 1.0).abs() < 1e-3,
        "{measured} Hz against {true_rate}"
    );
    assert_eq!(b["identity_rate_hz"], truth.sample_rate_hz);
    assert!(samples >= f64::from(truth.sample_rate_hz), "{samples}");
    assert_eq!(b["missing"], 0);
    for (c, channel) in b["channels"].as_array().unwrap().iter().enumerate() {
        // Noise in SI: the matrix mixes each raw channel's white noise
        // (and its rounding to whole counts, 1/12 count²).
        let variance: f64 = (0..6)
            .map(|k| {
                (sensor.matrix[(c, k)] / sensor.counts_per_unit[k]).powi(2)
                    * (sensor.noise_counts.powi(2) + 1.0 / 12.0)
            })
            .sum();
        let noise = variance.sqrt();
        let felt_mean = felt.iter().map(|w| w[c]).sum::<f64>() / samples;
        let felt_variance =
            felt.iter().map(|w| (w[c] - felt_mean).powi(2)).sum::<f64>() / (samples - 1.0);
        let sigma = (felt_variance + variance).sqrt();
        let std = f(&channel["std"]);
        // A sample std's relative error is 1/sqrt(2n): 0.7 % at 10^4;
        // five of those.
        let std_tolerance = 5.0 / (2.0 * samples).sqrt();
        assert!(
            (std / sigma - 1.0).abs() < std_tolerance,
            "channel {c}: std {std} against {sigma}"
        );
        // The mean is the wrench felt plus the bias, to 5 noise sigmas
        // over sqrt(n).
        let expected = felt_mean + sensor.bias[c];
        let mean = f(&channel["mean"]);
        assert!(
            (mean - expected).abs() < 5.0 * noise / samples.sqrt(),
            "channel {c}: mean {mean} against {expected}"
        );
        assert!(f(&channel["margin"]) > MIN_REST_MARGIN, "{channel}");
    }

    let p = &report["platform"];
    assert_eq!(p["found_state"], "Disabled");
    assert!(
        (f(&p["pose"][0]) - truth.initial_pose.pitch).abs() < 1e-6,
        "{p}"
    );
    // The mock beats every rate/100 samples; a count over ~1 s is whole.
    let heartbeat = f(&p["heartbeat_hz"]);
    assert!((heartbeat - 100.0).abs() < 2.0, "{heartbeat} Hz");
    assert!(f(&p["longest_heartbeat_gap_s"]) < 0.05, "{p}");
    let moved = &p["moved"];
    let from = truth.initial_pose.pitch;
    assert!(f(&moved["compared"]) > 50.0, "{moved}");
    // The model is the mock's own plant: what is left is a setpoint sent
    // in time by the host's reckoning that came late, continued along
    // the line by both.
    assert!(f(&moved["worst_rad"]) < 1e-3, "{moved}");
    assert!(
        (f(&moved["peak_pitch_rad"]) - (from + 0.05)).abs() < 1e-3,
        "{moved}"
    );
    assert!((f(&moved["end_pitch_rad"]) - from).abs() < 1e-3, "{moved}");
    assert!(
        report["platform_left"]
            .as_str()
            .unwrap()
            .contains("Disabled after"),
        "{report:#}"
    );
}

#[test]
fn a_config_with_another_rate_is_refused_naming_the_key_and_nothing_moves() {
    let (status, report) = check_with(
        "rate",
        &[],
        ("sample_rate_hz = 10000", "sample_rate_hz = 5000"),
    );
    assert_eq!(status, Some(3), "{report:#}");
    assert_eq!(
        first_failure(&report),
        ("balance".to_string(), "balance.sample_rate_hz".to_string())
    );
    // The stream was still measured, at the rate the balance says.
    assert!((f(&report["balance"]["measured_rate_hz"]) / 10_000.0 - 1.0).abs() < 1e-3);
    assert_eq!(report["platform"]["moved"], Value::Null);
    assert!(
        report["platform_left"]
            .as_str()
            .unwrap()
            .contains("found disabled"),
        "{report:#}"
    );
}

#[test]
fn a_heartbeat_that_stops_fails_the_platform() {
    let (status, report) = check_with(
        "heartbeat",
        &[r#"{ kind = "lost_heartbeat", duration_s = 1.0, at_s = 0.5 }"#],
        ("", ""),
    );
    assert_eq!(status, Some(12), "{report:#}");
    assert_eq!(
        first_failure(&report),
        ("platform".to_string(), "PlatformHeartbeat".to_string())
    );
    assert_eq!(report["platform"]["moved"], Value::Null);
}

#[test]
fn a_stage_that_does_not_follow_fails_the_move_and_is_left_disabled() {
    let (status, report) = check_with(
        "following",
        &[
            r#"{ kind = "following_error", axis = "pitch", offset = 0.05, duration_s = 2.0, at_s = 1.3 }"#,
        ],
        ("", ""),
    );
    assert_eq!(status, Some(12), "{report:#}");
    assert_eq!(
        first_failure(&report),
        (
            "platform".to_string(),
            "PlatformFeedback.position[0]".to_string()
        )
    );
    let moved = &report["platform"]["moved"];
    assert!(f(&moved["worst_rad"]) > 0.02, "{moved}");
    let left = report["platform_left"].as_str().unwrap();
    assert!(
        left.contains("quick stop") && left.contains("Disabled after"),
        "{left}"
    );
}

#[test]
fn a_move_out_of_range_is_refused_before_any_port_opens() {
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["check", "--config", "no-such-rig.toml", "--move-rad", "1.0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
}

/// A channel that reads at its converter's limit while the insect rests
/// fails the balance's sensor: exit 10, the sample's status named.
#[test]
fn a_saturated_channel_at_rest_fails_the_sensor() {
    let (status, report) = check_with(
        "saturated",
        &[r#"{ kind = "saturate_channel", channel = 2, duration_s = 30.0, at_s = 0.5 }"#],
        ("", ""),
    );
    assert_eq!(status, Some(10), "{report:#}");
    assert_eq!(
        first_failure(&report),
        ("balance".to_string(), "BalanceSample.status".to_string())
    );
    let message = report["failures"][0]["message"]
        .as_str()
        .unwrap_or_default();
    assert!(message.contains("Fz"), "{report:#}");
}

/// A balance that falls silent while the check listens fails its stream:
/// exit 11.
#[test]
fn a_stream_that_stalls_fails_the_stream() {
    let (status, report) = check_with(
        "stalled",
        &[r#"{ kind = "stall", duration_s = 30.0, at_s = 0.5 }"#],
        ("", ""),
    );
    assert_eq!(status, Some(11), "{report:#}");
    assert_eq!(first_failure(&report).0, "balance", "{report:#}");
}
