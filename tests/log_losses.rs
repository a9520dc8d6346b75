//! Losses are never silent: a `kill -9` costs at most the last flush
//! interval and `tether inspect` says where the file ends; a writer that
//! cannot keep up is counted, logged and (by default) stops the
//! experiment. Both over the real-time serial path, where the loop cannot
//! wait for the log.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};

use crate::common;
use common::unique_rig;
use tether_rig::cli::exit::ExitStatus;

const SIM_IDEAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml");

fn run_over_the_mock(dir: &std::path::Path, extra: &[&str]) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_tether"));
    command
        .args([
            "run",
            "--rig",
            unique_rig().as_str(),
            "--transport",
            "mock-serial",
            "--stream-watchdog-ms",
            "10000",
            "--config",
            SIM_IDEAL,
            "--trials",
            "100000",
            "--out-dir",
        ])
        .arg(dir)
        .args(if extra.contains(&"--name") {
            &[][..]
        } else {
            &["--name", "run"][..]
        })
        .args(extra);
    command
}

/// Waits until the log a running `child` writes at `path` holds at least
/// `samples` samples on disk (the writer flushes a chunk at least every
/// 0.5 s), reading it as a reader after a crash would. Panics if the run
/// ends first, or after `limit`.
fn wait_for_samples_on_disk(
    child: &mut std::process::Child,
    path: &std::path::Path,
    samples: usize,
    limit: Duration,
) {
    let deadline = Instant::now() + limit;
    loop {
        let on_disk = read_log(path)
            .ok()
            .and_then(|log| log.decode_all::<pb::RawSample>(topics::RAW).ok())
            .map_or(0, |raw| raw.len());
        if on_disk >= samples {
            return;
        }
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended with {on_disk} samples on disk"
        );
        assert!(
            Instant::now() < deadline,
            "{on_disk} samples on disk after {limit:?}"
        );
        // A poll's interval, not a wait for the run: the condition is
        // the file's.
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn kill_9_loses_at_most_a_second_and_inspect_says_where_the_file_ends() {
    let dir = common::fresh_dir("kill9");
    let mut child = common::KilledOnDrop(
        run_over_the_mock(&dir, &["--duration", "120"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    // Killed once the run is well under way: 30,000 samples on disk.
    wait_for_samples_on_disk(
        &mut child.0,
        &dir.join("run.mcap"),
        30_000,
        Duration::from_secs(100),
    );
    child.0.kill().unwrap(); // SIGKILL: no handler, no flush
    let killed_ns = tether_rig::clock::monotonic_ns();
    child.0.wait().unwrap();

    let log = read_log(&dir.join("run.mcap")).unwrap();
    let truncation = log
        .truncation
        .clone()
        .expect("a killed run leaves no footer");
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    let last = raw.last().expect("samples were flushed before the kill");
    // Both clocks are CLOCK_MONOTONIC: what the log lacks is the time from
    // its last sample's arrival to the kill.
    let lost_s = (killed_ns - last.host_receive_ns) as f64 / 1e9;
    println!(
        "kill -9 with 30,000 samples on disk: {} samples read, the last {lost_s:.3} s before the kill lost ({} trailing bytes)",
        raw.len(),
        truncation.trailing_bytes
    );
    // Killed once 30,000 samples were on disk: the loss window is
    // measured on a run well under way.
    assert!(raw.len() >= 30_000, "{} samples", raw.len());
    assert!(lost_s <= 1.0, "{lost_s} s lost");
    assert!(raw.iter().enumerate().all(|(k, r)| r.sample == k as u64));

    let inspect = Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("inspect")
        .arg(dir.join("run.mcap"))
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&inspect.stdout);
    assert!(inspect.status.success(), "{report}");
    assert!(
        report.contains(&format!(
            "TRUNCATED: {}: complete records end at byte {}",
            dir.join("run.mcap").display(),
            truncation.complete_bytes
        )) && report.contains(&format!("last sample read: {}", last.sample)),
        "{report}"
    );
    // What survived still replays bit for bit.
    common::replay_report(&dir.join("run.mcap"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Refused records, from the log: the count the writer logged, and the
/// samples missing from the sample sequence.
fn losses(log: &std::path::Path) -> (i64, u64, Vec<pb::Event>) {
    let log = read_log(log).unwrap();
    assert!(log.is_complete());
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    let refused = events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::LogOverflow as i32)
        .map(|e| e.code)
        .max()
        .unwrap_or(0);
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    let missing = raw.last().map_or(0, |r| r.sample + 1) - raw.len() as u64;
    (refused, missing, events)
}

#[test]
fn a_writer_that_cannot_keep_up_is_counted_logged_and_stops_the_experiment() {
    let dir = common::fresh_dir("overflow");
    // 300 us a record: about 3300 records/s against 10 kHz of samples.
    let slow = ["--log-throttle-us", "300", "--log-queue", "2048"];

    let out = run_over_the_mock(
        &dir,
        &[&["--duration", "3", "--name", "stop"][..], &slow].concat(),
    )
    .output()
    .unwrap();
    // Stopped for its log: the status says the log lost data, and the log
    // (complete: no write failed) says it was the queue, refused records.
    let stdout = common::exited(&out, ExitStatus::LogLost);
    let (refused, missing, events) = losses(&dir.join("stop.mcap"));
    assert!(refused > 0, "no overflow event: {events:?}\n{stdout}");
    // The queue filled within a second, and the run stopped there: every
    // sample the loop stepped is in the log or among those refused.
    let raw: Vec<pb::RawSample> = read_log(&dir.join("stop.mcap"))
        .unwrap()
        .decode_all(topics::RAW)
        .unwrap();
    let stopped_at = raw.last().map_or(0, |r| r.sample + 1) + refused as u64;
    assert!(
        stopped_at < 10_000,
        "stopped after at most {stopped_at} samples\n{stdout}"
    );
    println!(
        "policy stop: {refused} records refused, stopped after {stopped_at} samples, {missing} samples missing"
    );

    // Policy "continue": the run goes on; every refusal is counted, and
    // the samples missing from the log are among them.
    let out = run_over_the_mock(
        &dir,
        &[
            &[
                "--duration",
                "3",
                "--name",
                "go-on",
                "--log-overflow",
                "continue",
            ][..],
            &slow,
        ]
        .concat(),
    )
    .output()
    .unwrap();
    // Not stopped for its log: a stop would exit LogLost.
    let stdout = common::exited(&out, ExitStatus::Success);
    let (refused, missing, events) = losses(&dir.join("go-on.mcap"));
    assert!(
        !events
            .iter()
            .any(|e| e.kind == pb::event::Kind::Fault as i32),
        "{stdout}"
    );
    println!("policy continue: {refused} records refused, {missing} samples missing from the log");
    assert!(
        missing > 0 && missing <= refused as u64,
        "{missing} vs {refused}"
    );
    assert!(
        events
            .iter()
            .filter(|e| e.kind == pb::event::Kind::LogOverflow as i32)
            .count()
            > 1,
        "the count is logged as it grows"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_failed_write_stops_the_experiment_and_a_full_disk_refuses_to_start() {
    let dir = common::fresh_dir("write-fail");
    // The disk fills 3 MB in (about a second of samples).
    let out = run_over_the_mock(
        &dir,
        &["--duration", "5", "--log-fail-after-bytes", "3000000"],
    )
    .output()
    .unwrap();
    let stdout = common::exited(&out, ExitStatus::LogLost);
    assert!(
        stdout.contains("LOG WRITE FAILED") && stdout.contains("No space left on device"),
        "{stdout}"
    );
    assert!(stdout.contains("STOPPED for its log"), "{stdout}");
    // What reached the disk is readable, and ends well before the 5 s.
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    assert!(
        !raw.is_empty() && raw.len() < 40_000,
        "{} samples",
        raw.len()
    );
    // The summary counts what the file holds, not the chunk whose write
    // failed (issue 29): its figure is the file's own count.
    let summary_samples: u64 = stdout
        .lines()
        .find_map(|l| l.strip_prefix("log: ")?.split(' ').next()?.parse().ok())
        .expect("the summary's log line");
    assert_eq!(summary_samples, raw.len() as u64, "{stdout}");
    // Samples it says were lost with the failed chunk are more than none
    // (a chunk that reached the disk whole before its indexes failed is
    // in the file, and counted there).
    if let Some(lost) = stdout
        .split(" more were lost with the chunk whose write failed")
        .next()
        .filter(|head| head.len() < stdout.len())
        .and_then(|head| head.rsplit('(').next()?.parse::<u64>().ok())
    {
        assert!(lost > 0, "{stdout}");
    }

    // A name already taken, here by a link to a full disk: refused before
    // any motion, naming the file; no run writes through an existing path.
    std::os::unix::fs::symlink("/dev/full", dir.join("full.mcap")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--as-fast-as-possible",
            "--rig",
            unique_rig().as_str(),
            "--config",
            SIM_IDEAL,
            "--name",
            "full",
            "--out-dir",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("full.mcap") && stderr.contains("never replaced"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}
