//! Class 3 at lower sample rates. A binary of its own: its in-process runs
//! take a core whole, and beside the signal tests of `cli_run.rs` they
//! starved those runs of the samples they count on.

mod common;

use std::process::Command;

use common::{succeeded, unique_rig};
use tether_rig::control::TrialEnd;

/// Four trials on the realistic rig of sim.toml at `rate_hz`, in process
/// on the sample clock (deterministic): the summary, once the run has
/// passed without a fault, every trial ended by the envelope or its time.
fn four_trials_at(rate_hz: u32) -> String {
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
    assert!(!stdout.contains("FAULT"), "{stdout}");
    let trials = common::trial_ends(&dir.join("run.mcap"))
        .into_iter()
        .filter(|end| matches!(end, TrialEnd::LeftEnvelope | TrialEnd::TimeLimit))
        .count();
    assert_eq!(trials, 4, "{stdout}");
    assert!(stdout.contains("saturated samples in trials 0"), "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
    stdout
}

/// The summary's RMS flow-angle cueing error, degrees.
fn alpha_cueing_error_deg(stdout: &str) -> f64 {
    let line = stdout
        .lines()
        .find(|l| l.starts_with("cueing error: alpha RMS "))
        .unwrap_or_else(|| panic!("no cueing error in\n{stdout}"));
    line["cueing error: alpha RMS ".len()..]
        .split_whitespace()
        .next()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{line}"))
}

/// At 5 kHz the cueing's lead asks for twice the command step per sample
/// it asks for at 10 kHz. The return after each exit is held to the same
/// step limit as the trial, so its first command does not jump by what
/// the limit refused (it did, by 44 mrad, and the balance saturated
/// within five samples: a sensor fault in the first return, every run).
#[test]
fn at_5_khz_the_returns_keep_the_step_limit_and_every_trial_flies() {
    let error = alpha_cueing_error_deg(&four_trials_at(5_000));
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
    let error = alpha_cueing_error_deg(&four_trials_at(1_000));
    assert!(error < 0.3, "{error} deg");
}
