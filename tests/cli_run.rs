//! `tether run` as an operator uses it: Ctrl-C (SIGINT) or a service
//! manager's SIGTERM ends a run cleanly.

use crate::common;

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
    // The log is complete (the writer finished it) and says who stopped:
    // the operator, once.
    let log = tether_rig::log::read_log(&dir.join("run.mcap")).unwrap();
    assert!(log.is_complete(), "{stdout}");
    let stops = common::operator_stops(&dir.join("run.mcap"));
    assert_eq!(stops.len(), 1, "{stops:?}\n{stdout}");
    // The cueing error the summary gives is the log's.
    let cueing: Vec<tether_rig::log::schema::CueingError> =
        log.decode_all(tether_rig::log::topics::CUEING).unwrap();
    assert!(!cueing.is_empty(), "no cueing error logged\n{stdout}");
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
    // Replay re-applies the operator's stop at the sample it struck, and
    // nothing else from outside the samples.
    let report = common::replay_report(&dir.join("run.mcap"));
    let replayed = common::replayed(&dir.join("run.mcap"));
    assert_eq!(replayed.external_events, 1, "{replayed:?}\n{report}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run that ends before its first trial says why only when it knows:
/// still armed is waiting for flight, still calibrating is not.
#[test]
fn a_run_with_no_trial_says_what_it_was_waiting_for() {
    use tether_rig::log::schema as pb;
    use tether_rig::log::schema::event::Kind;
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
        let stdout = common::succeeded(&out);
        // No trial began or ended, and nothing else ended the session (a
        // fault, a hold, an operator's stop): its samples ran out.
        let log = tether_rig::log::read_log(&dir.join("run.mcap")).unwrap();
        let events: Vec<pb::Event> = log.decode_all(tether_rig::log::topics::EVENTS).unwrap();
        let other: Vec<&pb::Event> = events
            .iter()
            .filter(|e| {
                [
                    Kind::TrialStart,
                    Kind::TrialEnd,
                    Kind::Fault,
                    Kind::LinkHold,
                    Kind::Operator,
                ]
                .iter()
                .any(|k| e.kind == *k as i32)
            })
            .collect();
        assert!(other.is_empty(), "{other:?}\n{stdout}");
        // The phase the session was in when its samples ran out: the
        // last change of phase the log marks, or, with none, the phase the
        // session starts in, as the experiment rebuilt from the log's
        // inputs (what replay builds) starts.
        let inputs = tether_rig::run::replay::inputs_from_log(&log).unwrap();
        let (experiment, _) = tether_rig::control::build_experiment(&inputs).unwrap();
        let starting = experiment.starting_phase().expect("a closed loop's phase");
        let last = events
            .iter()
            .rfind(|e| e.kind == Kind::Phase as i32)
            .map_or_else(|| format!("{starting:?}"), |e| e.text.clone());
        let _ = std::fs::remove_dir_all(&dir);
        (last, stdout)
    };
    // Flight is first seen after the detector's hold-off and must then be
    // steady for 0.5 s: 0.3 s is too short. Still armed (waiting for
    // steady flight) when the samples ran out.
    let (armed, stdout) = run(
        concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml"),
        "0.3",
    );
    assert_eq!(armed, "Armed", "{stdout}");
    // sim.toml weighs the payload first, on a locust resting for 8 s:
    // still calibrating.
    let (calibrating, stdout) = run(
        concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim.toml"),
        "3",
    );
    assert!(
        calibrating.starts_with("Calibrating { hold: "),
        "{calibrating:?}\n{stdout}"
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
