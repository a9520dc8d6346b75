//! Class 3 at lower sample rates. A binary of its own: its in-process runs
//! take a core whole, and beside the signal tests of `cli_run.rs` they
//! starved those runs of the samples they count on.

use crate::common;

use std::process::Command;

use common::{succeeded, unique_rig};
use tether_rig::control::TrialEnd;

/// Four trials on the realistic rig of sim.toml at `rate_hz`, in process
/// on the sample clock (deterministic): once the run has passed without a
/// fault, every trial ended by the envelope or its time and no sample of
/// them saturated, its RMS flow-angle cueing error, degrees, from its log.
fn four_trials_at(rate_hz: u32) -> f64 {
    let dir = common::fresh_dir(&format!("run-{rate_hz}hz"));
    let config = dir.join("sim.toml");
    let text = include_str!("../rig-config/sim.toml").replace(
        "sample_rate_hz = 10000",
        &format!("sample_rate_hz = {rate_hz}"),
    );
    assert!(text.contains(&format!("sample_rate_hz = {rate_hz}\n")));
    std::fs::write(&config, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--as-fast-as-possible",
            "--name",
            "run",
            "--trials",
            "4",
            "--config",
        ])
        .arg(&config)
        .args(["--rig", unique_rig().as_str(), "--out-dir"])
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = succeeded(&out);
    println!("{stdout}");
    let log = dir.join("run.mcap");
    let faults = common::faults_in_log(&log);
    assert!(faults.is_empty(), "{faults:?}\n{stdout}");
    let trials = common::trial_ends(&log)
        .into_iter()
        .filter(|end| matches!(end, TrialEnd::LeftEnvelope | TrialEnd::TimeLimit))
        .count();
    assert_eq!(trials, 4, "{stdout}");
    assert_eq!(common::saturated_samples_in_trials(&log), 0, "{stdout}");
    let error = alpha_cueing_error_deg(&log);
    let _ = std::fs::remove_dir_all(&dir);
    error
}

/// The RMS flow-angle cueing error, degrees, as the summary gives it:
/// over the log's cueing-error records.
fn alpha_cueing_error_deg(log: &std::path::Path) -> f64 {
    use tether_rig::log::schema as pb;
    let cueing: Vec<pb::CueingError> = tether_rig::log::read_log(log)
        .unwrap()
        .decode_all(tether_rig::log::topics::CUEING)
        .unwrap();
    assert!(!cueing.is_empty(), "{}: no cueing error", log.display());
    let squares: f64 = cueing.iter().map(|c| c.alpha_rad * c.alpha_rad).sum();
    let rms = (squares / cueing.len() as f64).sqrt().to_degrees();
    println!("cueing error: alpha RMS {rms:.3} deg, from the log");
    rms
}

/// At 5 kHz the cueing's lead asks for twice the command step per sample
/// it asks for at 10 kHz. The return after each exit is held to the same
/// step limit as the trial, so its first command does not jump by what
/// the limit refused (it did, by 44 mrad, and the balance saturated
/// within five samples: a sensor fault in the first return, every run).
#[test]
fn at_5_khz_the_returns_keep_the_step_limit_and_every_trial_flies() {
    let error = four_trials_at(5_000);
    // 0.06° measured; 0.75° while each setpoint was held as a step.
    assert!(error < 0.3, "{error} deg");
}

/// At 1 kHz each setpoint asks for ten times the 10 kHz step. The stage's
/// position loop ramps to it over its ten updates, so the step limit
/// (what one update may jerk the stage by) allows ten times as much per
/// setpoint, and the cueing follows the flight: a 0.09° RMS flow-angle
/// error, where a limit held to one step per setpoint refused most of
/// the motion (5.7° RMS, trials of 46 ms).
#[test]
fn at_1_khz_the_stage_ramps_each_setpoint_and_the_cueing_follows() {
    let error = four_trials_at(1_000);
    assert!(error < 0.3, "{error} deg");
}
