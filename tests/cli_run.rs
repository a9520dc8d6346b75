//! `tether run` as an operator uses it: Ctrl-C (SIGINT) or a service
//! manager's SIGTERM ends a run cleanly.

mod common;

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
    let dir = common::fresh_dir(&format!("run-{signal}"));
    let child = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--as-fast-as-possible",
            "--name",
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
    // The signal comes a second into the flight, not a fixed time after
    // the start: one CI run spent more than 1.5 s starting (both runs
    // logged under 100 samples before their signal).
    let mut child = child;
    let reader = std::io::BufReader::new(child.stdout.take().unwrap());
    let (lines_tx, lines_rx) = std::sync::mpsc::channel();
    let forwarder = std::thread::spawn(move || {
        for line in std::io::BufRead::lines(reader).map_while(Result::ok) {
            let _ = lines_tx.send(line);
        }
    });
    let mut lines = Vec::new();
    while let Ok(line) = lines_rx.recv_timeout(Duration::from_secs(60)) {
        let flying = line.starts_with("live: state on");
        lines.push(line);
        if flying {
            break;
        }
    }
    std::thread::sleep(Duration::from_millis(1000));
    kill(Pid::from_raw(child.id() as i32), signal).unwrap();
    let status = child.wait().unwrap();
    forwarder.join().unwrap();
    lines.extend(lines_rx.try_iter());
    let stdout = lines.join("\n");
    assert!(status.success(), "{stdout}");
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

/// A run that ends before its first trial says why only when it knows:
/// still armed is waiting for flight, still calibrating is not.
#[test]
fn a_run_with_no_trial_says_what_it_was_waiting_for() {
    let run = |config: &str, seconds: &str| {
        let rig = common::unique_rig();
        let dir = common::fresh_dir(&format!("no-trial-{rig}"));
        let out = Command::new(env!("CARGO_BIN_EXE_tether"))
            .args([
                "run",
                "--as-fast-as-possible",
                "--name",
                "run",
                "--config",
                config,
                "--duration",
                seconds,
                "--rig",
                &rig,
            ])
            .arg("--out-dir")
            .arg(&dir)
            .output()
            .unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        let stdout = common::succeeded(&out);
        assert!(!stdout.contains("trial 1 began"), "{stdout}");
        stdout
    };
    // Flight is first seen after the detector's hold-off and must then be
    // steady for 0.5 s: 0.3 s is too short.
    let armed = run(
        concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml"),
        "0.3",
    );
    assert!(
        armed.contains("ran out (its budget spent) while waiting for steady flight")
            && armed.contains("no trial began: the session was still waiting for steady flight"),
        "{armed}"
    );
    // sim.toml weighs the payload first, on a locust resting for 8 s.
    let calibrating = run(
        concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim.toml"),
        "3",
    );
    assert!(
        calibrating.contains("ran out (its budget spent) while calibrating the payload (hold ")
            && calibrating.contains("no trial began")
            && !calibrating.contains("waiting for steady flight")
            && !calibrating.contains("ended by"),
        "{calibrating}"
    );
}

/// The simulated rig in process flies in real time unless told to fly as
/// fast as it computes, and either way the log holds the same samples,
/// states and commands, record for record: the pace changes when a
/// sample is made, never what it is.
#[test]
fn a_run_in_real_time_logs_what_the_same_run_as_fast_as_possible_logs() {
    use tether_rig::log::schema as pb;
    use tether_rig::log::{read_log, topics};
    let dir = common::TempDir::new("pace");
    let fly = |name: &str, extra: &[&str]| {
        let started = std::time::Instant::now();
        let out = Command::new(env!("CARGO_BIN_EXE_tether"))
            .args(["run", "--name", name, "--rig", &common::unique_rig()])
            .args([
                "--config",
                concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml"),
            ])
            .args(["--trials", "1", "--trial-time", "0.3", "--rest", "0.1"])
            .args(extra)
            .arg("--out-dir")
            .arg(dir.path())
            .output()
            .unwrap();
        let took = started.elapsed();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let log = read_log(&dir.path().join(format!("{name}.mcap"))).unwrap();
        let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
        let states: Vec<pb::State> = log.decode_all(topics::STATE).unwrap();
        let commands: Vec<pb::PlatformCommand> = log.decode_all(topics::COMMAND).unwrap();
        let scheduling = log.meta("scheduling", "loop").map(str::to_string);
        (took, raw, states, commands, scheduling)
    };
    let (paced_took, raw, states, commands, paced) = fly("paced", &[]);
    let (_, fast_raw, fast_states, fast_commands, fast) = fly("fast", &["--as-fast-as-possible"]);
    assert!(raw.len() > 10_000, "{} samples", raw.len());
    assert_eq!(raw, fast_raw);
    assert_eq!(states, fast_states);
    assert_eq!(commands, fast_commands);
    assert_eq!(paced.as_deref(), Some("in process, in real time"));
    assert_eq!(fast.as_deref(), Some("in process, as fast as it computes"));
    // In real time, no sample is made before its time: the run lasts at
    // least its samples' span (a lower bound, which a loaded machine only
    // lengthens).
    let flown = Duration::from_secs_f64(raw.len() as f64 / 10_000.0);
    assert!(
        paced_took >= flown,
        "{paced_took:?} for {flown:?} of samples"
    );
}

/// Only the simulated rig in process can fly faster than its balance: a
/// mock process or a real rig is refused the flag, naming it.
#[test]
fn as_fast_as_possible_is_refused_where_the_rig_keeps_its_own_time() {
    let dir = common::TempDir::new("pace-refused");
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["run", "--as-fast-as-possible", "--transport", "mock-serial"])
        .args(["--rig", &common::unique_rig(), "--name", "refused"])
        .args([
            "--config",
            concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml"),
        ])
        .arg("--out-dir")
        .arg(dir.path())
        .output()
        .unwrap();
    common::exited(&out, tether_rig::cli::exit::ExitStatus::BadArguments);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--as-fast-as-possible"));
    assert!(!dir.path().join("refused.mcap").exists());
}
