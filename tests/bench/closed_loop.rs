//! The closed loop at 10 kHz for ten minutes against the mock over a pty:
//! `cargo bench --bench closed_loop` (`TETHER_BENCH_SECONDS` to change the
//! length). Prints samples lost, per-sample compute time, sample-arrival
//! to command latency and stalls, from the run's own log.
//!
//! Timer wake-ups on shared virtual machines are noisy (stalls over 100 ms
//! have been seen), so the goal is no lost samples and an honest latency
//! distribution, not a deadline.

use std::process::Command;

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};

fn main() {
    let seconds: f64 = std::env::var("TETHER_BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(600.0);
    let dir = std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("bench-closed-loop");
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--transport",
            "mock-serial",
            "--config",
            concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml"),
            "--trials",
            "1000000",
            "--duration",
            &seconds.to_string(),
            "--rig",
            "bench",
            "--out-dir",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    for line in stdout.lines().filter(|l| {
        l.starts_with("loop thread")
            || l.starts_with("loop compute")
            || l.starts_with("sample arrival")
            || l.starts_with("log:")
    }) {
        println!("{line}");
    }
    // The same from the log, independently of the summary's arithmetic.
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    let expected = (seconds * 1e4).round() as u64;
    let missing_sequence: u64 = raw
        .windows(2)
        .map(|w| w[1].sequence - w[0].sequence - 1)
        .sum();
    let stats: Vec<pb::LoopStats> = log.decode_all(topics::STATS).unwrap();
    let late: u64 = stats.iter().map(|s| s.late).sum();
    let stalls: u64 = stats.iter().map(|s| s.stalls).sum();
    println!(
        "{seconds} s at 10 kHz: {} samples of {expected} logged, {missing_sequence} missing from the wire sequence, {late} late (> 1 ms), {stalls} stalls (> 2 ms between arrivals)",
        raw.len()
    );
}
