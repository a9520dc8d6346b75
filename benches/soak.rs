//! Endurance: a closed-loop session at 10 kHz for an hour on the simulated
//! rig, the mock over a pty, everything logged; then the log is replayed.
//! `cargo bench --bench soak` (`TETHER_SOAK_SECONDS` to change the length;
//! `.ci/run` runs two minutes; `TETHER_SOAK_BIN` and `TETHER_SOAK_DIR`
//! name the binary and the log's folder, and `TETHER_SOAK_KEEP` keeps
//! the log; `TETHER_SOAK_SPLIT_S` sets `--log-split-s`, the run's
//! default otherwise). Prints lost samples, the controller's
//! resident memory after warm-up and at the end, the log's size, the
//! latency and stall figures, and the replay's verdict.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn main() {
    let seconds: f64 = std::env::var("TETHER_SOAK_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3600.0);
    // An hour is long: `TETHER_SOAK_BIN` runs a copy of the binary, so a
    // rebuild meanwhile cannot change what is measured.
    let tether =
        std::env::var("TETHER_SOAK_BIN").unwrap_or_else(|_| env!("CARGO_BIN_EXE_tether").into());
    let dir = std::env::var("TETHER_SOAK_DIR").map_or_else(
        |_| std::path::PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("soak"),
        std::path::PathBuf::from,
    );
    let _ = std::fs::remove_dir_all(&dir);
    let split: Vec<String> = std::env::var("TETHER_SOAK_SPLIT_S")
        .map(|s| vec!["--log-split-s".to_string(), s])
        .unwrap_or_default();
    let mut child = Command::new(&tether)
        .args([
            "run",
            "--name",
            "run",
            "--transport",
            "mock-serial",
            "--config",
            concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml"),
            "--trials",
            "100000000",
            "--duration",
            &seconds.to_string(),
            "--rig",
            &format!("soak-{}", std::process::id()),
            // The soak's subject is endurance, not the watchdog (which has
            // tests of its own): the mock is not real-time, and a shared
            // machine can starve it past the default 500 ms.
            "--stream-watchdog-ms",
            "5000",
            "--out-dir",
        ])
        .arg(&dir)
        .args(&split)
        .stdout(Stdio::piped())
        .spawn()
        .expect("start tether run");
    let pid = child.id();
    // The summary arrives at the end; read it on a thread so the pipe
    // never fills while memory is sampled.
    let stdout = child.stdout.take().expect("piped");
    // The run says when its loop ends: memory after that is teardown's
    // (buffers freed, the log closed and read back), not the loop's.
    let loop_ended = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let seen = loop_ended.clone();
    let reader = std::thread::spawn(move || {
        let mut lines = Vec::new();
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if line == "loop ended" {
                seen.store(true, std::sync::atomic::Ordering::Relaxed);
            }
            lines.push(line);
        }
        lines
    });
    let started = Instant::now();
    let warm_up = Duration::from_secs_f64((seconds * 0.05).clamp(5.0, 60.0));
    let (mut after_warm_up, mut last, mut peak) = (None, None, 0u64);
    while child.try_wait().expect("wait").is_none() {
        std::thread::sleep(Duration::from_millis(500));
        if loop_ended.load(std::sync::atomic::Ordering::Relaxed) {
            continue;
        }
        if let Some(resident) = tether_rig::rt::resident_memory_of(pid) {
            peak = peak.max(resident.now);
            if started.elapsed() >= warm_up && after_warm_up.is_none() {
                after_warm_up = Some(resident);
            }
            last = Some(resident);
        }
    }
    let status = child.wait().expect("wait");
    let lines = reader.join().expect("reader");
    assert!(status.success(), "{}", lines.join("\n"));
    // A soak ends on its time, not on a fault.
    assert!(
        lines.iter().any(|l| l.contains("(its budget spent)")),
        "{}",
        lines.join("\n")
    );
    for line in lines.iter().filter(|l| {
        l.starts_with("loop thread")
            || l.starts_with("loop compute")
            || l.starts_with("sample arrival")
            || l.starts_with("log:")
            || l.starts_with("wrote")
    }) {
        println!("{line}");
    }
    let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
    let (warm, end) = (after_warm_up.unwrap_or_default(), last.unwrap_or_default());
    let (warm, warm_hwm, end, end_hwm) = (warm.now, warm.peak, end.now, end.peak);
    // Read from outside every 500 ms; the run's log has its own figure
    // each second (`inspect: resident:` below), taken before the run
    // winds down.
    println!(
        "resident memory: {:.2} MiB after {:.0} s warm-up, {:.2} MiB at the last reading before the loop ended (growth {:+.3} MiB), peak reading {:.2} MiB; high-water mark {:.2} then {:.2} MiB ({:+.3} MiB)",
        mib(warm),
        warm_up.as_secs_f64(),
        mib(end),
        mib(end) - mib(warm),
        mib(peak),
        mib(warm_hwm),
        mib(end_hwm),
        mib(end_hwm) - mib(warm_hwm)
    );
    let log_path = dir.join("run.mcap");
    // The first part and its continuations (run.002.mcap, …).
    let parts: Vec<u64> = std::fs::read_dir(&dir)
        .expect("the log's folder")
        .filter_map(|e| e.ok())
        .filter(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.starts_with("run.") && name.ends_with(".mcap")
        })
        .map(|e| e.metadata().map_or(0, |m| m.len()))
        .collect();
    let size: u64 = parts.iter().sum();
    println!(
        "log: {:.1} MB for {seconds} s ({:.1} MB per minute), in {} part(s)",
        size as f64 / 1e6,
        size as f64 / 1e6 / (seconds / 60.0),
        parts.len()
    );
    let inspect = Command::new(&tether)
        .arg("inspect")
        .arg(&log_path)
        .output()
        .expect("inspect");
    for line in String::from_utf8_lossy(&inspect.stdout)
        .lines()
        .filter(|l| {
            ["gaps:", "duration", "heap:", "resident:"]
                .iter()
                .any(|key| l.starts_with(key))
        })
    {
        println!("inspect: {line}");
    }
    let replay_started = Instant::now();
    let replay = Command::new(&tether)
        .arg("replay")
        .arg(&log_path)
        .output()
        .expect("replay");
    let verdict = String::from_utf8_lossy(&replay.stdout);
    println!(
        "replay ({:.1} s): {}",
        replay_started.elapsed().as_secs_f64(),
        verdict.lines().last().unwrap_or("(nothing)")
    );
    assert!(replay.status.success(), "{verdict}");
    // `TETHER_SOAK_KEEP` keeps the log, for `tether export` or `plot`.
    if std::env::var_os("TETHER_SOAK_KEEP").is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
}
