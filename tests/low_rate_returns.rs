//! Class 3 at a lower sample rate: the returns keep the cueing's command
//! step limit. A binary of its own: its in-process run takes a core whole,
//! and beside the signal tests of `cli_run.rs` it starved their runs of
//! the samples they count on.

use std::process::Command;

/// The realistic rig at 5 kHz, as sim.toml describes it otherwise: the
/// cueing's lead asks for twice the command step per sample it asks for at
/// 10 kHz, and the step limit holds a trial's commands back for samples on
/// end. The return after each exit is held to the same limit, so its first
/// command does not jump by what the limit refused (it did, by 44 mrad,
/// and the balance saturated within five samples: a sensor fault in the
/// first return, every run). Deterministic: the rig runs in process on
/// the sample clock.
#[test]
fn at_5_khz_the_returns_keep_the_step_limit_and_every_trial_flies() {
    let dir = std::env::temp_dir().join(format!("tether-run-5khz-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join("sim-5khz.toml");
    let text = include_str!("../rig-config/sim.toml")
        .replace("sample_rate_hz = 10000", "sample_rate_hz = 5000");
    assert!(text.contains("sample_rate_hz = 5000"));
    std::fs::write(&config, text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["run", "--trials", "4", "--config"])
        .arg(&config)
        .args([
            "--rig",
            &format!("5khz-{}", std::process::id()),
            "--out-dir",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    println!("{stdout}");
    assert!(out.status.success(), "{stdout}");
    assert!(!stdout.contains("FAULT"), "{stdout}");
    let trials = stdout
        .lines()
        .filter(|l| l.contains("envelope exit") || l.contains("time limit"))
        .count();
    assert_eq!(trials, 4, "{stdout}");
}
