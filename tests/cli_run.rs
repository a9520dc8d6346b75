//! `tether run` as an operator uses it: Ctrl-C (SIGINT) or a service
//! manager's SIGTERM ends a run cleanly.

use std::process::{Command, Stdio};
use std::time::Duration;

use nix::sys::signal::{Signal, kill};
use nix::unistd::Pid;

#[test]
fn sigint_ends_the_run_with_its_summary_and_log() {
    a_signal_ends_the_run_with_its_summary_and_log(Signal::SIGINT);
}

#[test]
fn sigterm_ends_the_run_with_its_summary_and_log() {
    a_signal_ends_the_run_with_its_summary_and_log(Signal::SIGTERM);
}

fn a_signal_ends_the_run_with_its_summary_and_log(signal: Signal) {
    let dir = std::env::temp_dir().join(format!("tether-run-{signal}-{}", std::process::id()));
    let child = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--config",
            concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml"),
            "--rig",
            &format!("{signal}-{}", std::process::id()),
        ])
        .args(["--trials", "100000", "--trial-time", "0.5", "--out-dir"])
        .arg(&dir)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    kill(Pid::from_raw(child.id() as i32), signal).unwrap();
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("stopped by the operator"), "{stdout}");
    assert!(
        stdout.contains("cueing error") && stdout.contains("wrote"),
        "{stdout}"
    );
    // The log is complete (the writer finished it) and says who stopped.
    let log = tether_rig::log::read_log(&dir.join("run.mcap")).unwrap();
    assert!(log.is_complete());
    let events: Vec<tether_rig::log::schema::Event> =
        log.decode_all(tether_rig::log::topics::EVENTS).unwrap();
    assert!(
        events
            .iter()
            .any(|e| e.external && e.kind == tether_rig::log::schema::event::Kind::Operator as i32),
        "{events:?}"
    );
    let raw: Vec<tether_rig::log::schema::RawSample> =
        log.decode_all(tether_rig::log::topics::RAW).unwrap();
    assert!(raw.len() > 100, "the log was not flushed");
    // Replay re-applies the operator's stop at the sample it struck.
    let replay = Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("replay")
        .arg(dir.join("run.mcap"))
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&replay.stdout);
    assert!(replay.status.success(), "{report}");
    assert!(
        report.contains("1 external events re-applied; 0 mismatches"),
        "{report}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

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
