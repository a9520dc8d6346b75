//! The exit status contract (docs/exit-codes.md) and what a session's end
//! leaves behind, with the real binary and real faults: the simulated
//! rig's `[[sim.faults]]`, a disk that fills, a config that is refused, a
//! device that is not there. No recording is ever replaced; a killed run
//! leaves no mock behind; a closed stdout ends `sim` and `replay` quietly.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use tether_rig::cli::exit::ExitStatus;
use tether_rig::log::schema as pb;
use tether_rig::log::{LogContents, read_log, topics};

use crate::common;
use common::{exited, unique_rig};

const SIM_IDEAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml");
const RIG_SERIAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/rig-serial.toml");
const SATURATE: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/data/fault-saturate-channel.toml"
);

/// A directory of this test's own, removed with everything in it when
/// dropped, however the test ends.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let path = common::fresh_dir(&format!("exit-{name}"));
        Self(path)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn tether() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tether"))
}

/// `tether run` of the simulated rig in process, as fast as it computes,
/// on its own rig name, writing into `dir`.
fn run(dir: &Path, args: &[&str]) -> Output {
    run_rig(dir, &[&["--as-fast-as-possible"][..], args].concat())
}

/// `tether run` as given (a real rig keeps its own time), on its own rig
/// name, writing into `dir`.
fn run_rig(dir: &Path, args: &[&str]) -> Output {
    tether()
        .args(["run", "--rig", &unique_rig()])
        .args(args)
        .arg("--out-dir")
        .arg(dir)
        .output()
        .unwrap()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A config file in `dir`: `base` with `extra` appended.
fn config(dir: &Path, base: &str, extra: &str) -> PathBuf {
    let path = dir.join("rig.toml");
    let text = std::fs::read_to_string(base).unwrap();
    std::fs::write(&path, format!("{text}\n{extra}\n")).unwrap();
    path
}

/// rig-config/rig-serial.toml with its balance on a path that does not
/// exist.
fn rig_without_its_device(dir: &Path) -> PathBuf {
    let text = std::fs::read_to_string(RIG_SERIAL).unwrap();
    assert!(text.contains("path = \"/dev/ttyUSB0\""));
    let missing = dir.join("no-such-tty");
    let path = dir.join("rig-serial.toml");
    std::fs::write(
        &path,
        text.replace(
            "path = \"/dev/ttyUSB0\"",
            &format!("path = \"{}\"", missing.display()),
        ),
    )
    .unwrap();
    path
}

fn files_in(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

#[test]
fn a_session_that_ends_as_planned_exits_0() {
    let dir = TempDir::new("planned");
    let out = run(
        &dir.0,
        &["--config", SIM_IDEAL, "--trials", "1", "--name", "ok"],
    );
    exited(&out, ExitStatus::Success);
    let log = read_log(&dir.0.join("ok.mcap")).unwrap();
    assert!(log.is_complete());
    assert!(dir.0.join("ok.png").is_file());
}

/// A saturated channel from the simulated rig's `[[sim.faults]]` stops
/// the session; the log records the sensor fault the status reports.
#[test]
fn a_saturated_channel_exits_with_the_sensor_fault_status() {
    let dir = TempDir::new("saturated");
    let fault = std::fs::read_to_string(SATURATE).unwrap();
    let config = config(&dir.0, SIM_IDEAL, &fault);
    let out = run(
        &dir.0,
        &[
            "--config",
            config.to_str().unwrap(),
            "--duration",
            "2",
            "--name",
            "saturated",
        ],
    );
    let stdout = exited(&out, ExitStatus::SensorFault);
    let log = read_log(&dir.0.join("saturated.mcap")).unwrap();
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    // Stopped on the fault: the log's one fault, a sensor fault.
    let faults: Vec<&pb::Event> = events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::Fault as i32)
        .collect();
    let [fault] = faults[..] else {
        panic!("{faults:?}\n{stdout}")
    };
    assert!(fault.text.contains("SensorFault"), "{fault:?}");
    assert_eq!(
        tether_rig::log::writer::trial_end_from_code(fault.code),
        Some(tether_rig::control::TrialEnd::SensorFault),
        "{fault:?}"
    );
    // Channel 2 saturates at 0.3 s, sample 3000.
    assert_eq!(fault.sample, 3000, "{fault:?}");
}

/// A drive fault on the simulated rig in process stops the session on a
/// platform fault at the sample after it strikes, as over a link (it
/// used to fly on into a sensor fault): the trial in flight ends there,
/// in the log's fault event, and the `platform_fault` record has its code.
#[test]
fn a_drive_fault_in_process_exits_with_the_platform_fault_status() {
    let dir = TempDir::new("drive-fault");
    let fault = "kind = \"drive_fault\"\ncode = 0x2310\nat_sample = 2000";
    let (out, log) = two_seconds_in_process(&dir, fault, &["--first-trial", "at-first-sample"]);
    exited(&out, ExitStatus::PlatformFault);
    let at = |kind| events_of(&log, kind);
    assert_eq!(at(pb::event::Kind::TrialStart), [(0, "trial start".into())]);
    assert_eq!(
        at(pb::event::Kind::InjectedFault),
        [(2000, "DriveFault { code: 8976 } until sample 2000".into())]
    );
    assert_eq!(at(pb::event::Kind::Fault), [(2001, "PlatformFault".into())]);
    assert_eq!(log.meta("platform_fault", "code"), Some("0x2310"));
    assert_eq!(log.meta("platform_fault", "sample"), Some("2001"));
}

/// A heartbeat lost in process for longer than the watchdog's 0.25 s
/// stops the session there, 2500 samples (at 10 kHz) after the last beat.
#[test]
fn a_lost_heartbeat_in_process_exits_with_the_platform_fault_status() {
    let dir = TempDir::new("heartbeat");
    let fault = "kind = \"lost_heartbeat\"\nduration_s = 0.5\nat_sample = 4000";
    let (out, log) = two_seconds_in_process(&dir, fault, &[]);
    exited(&out, ExitStatus::PlatformFault);
    // The last beat came with sample 3999; sample 6500 is the first more
    // than 2500 samples past it, and the fault is applied at the next.
    assert_eq!(
        events_of(&log, pb::event::Kind::Fault),
        [(3999 + 2500 + 2, "PlatformFault".into())]
    );
}

/// Two seconds on rig-config/sim-ideal.toml in process with one
/// `[[sim.faults]]` entry of these fields; its output and its log.
fn two_seconds_in_process(dir: &TempDir, fault: &str, args: &[&str]) -> (Output, LogContents) {
    let config = config(&dir.0, SIM_IDEAL, &format!("[[sim.faults]]\n{fault}\n"));
    let config = config.to_str().unwrap();
    let mut all = vec!["--config", config, "--duration", "2", "--name", "faulted"];
    all.extend(args);
    let out = run(&dir.0, &all);
    let log = read_log(&dir.0.join("faulted.mcap")).unwrap();
    (out, log)
}

/// The log's events of one kind: sample and text.
fn events_of(log: &LogContents, kind: pb::event::Kind) -> Vec<(u64, String)> {
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    events
        .into_iter()
        .filter(|e| e.kind == kind as i32)
        .map(|e| (e.sample, e.text))
        .collect()
}

/// A fault that acts on the link is refused for a run in process (which
/// has none) with the arguments' status, naming the config's key and the
/// kind, and leaves no recording.
#[test]
fn a_link_fault_is_refused_in_process() {
    let dir = TempDir::new("link-fault-in-process");
    for (kind, fields) in [
        ("drop_frames", "count = 3"),
        ("corrupt_bytes", "probability = 0.01\nduration_s = 0.5"),
        ("stall", "duration_s = 1.0"),
        ("duplicate_frames", "count = 3"),
        ("reorder_frames", "count = 3"),
        ("disconnect", "duration_s = 0.5"),
        ("late_setpoints", "samples = 12"),
        (
            "following_error",
            "axis = \"pitch\"\noffset = 0.1\nduration_s = 0.2",
        ),
    ] {
        // Behind a fault that acts in process, so the index is checked.
        let faults = format!(
            "[[sim.faults]]\nkind = \"bias_jump\"\nstep = [0.0, 0.0, 1e-4, 0.0, 0.0, 0.0]\nat_s = 0.5\n\n[[sim.faults]]\nkind = \"{kind}\"\n{fields}\nat_s = 0.3\n"
        );
        let config = config(&dir.0, SIM_IDEAL, &faults);
        for transport in [None, Some("in-process")] {
            let mut args = vec!["--config", config.to_str().unwrap(), "--name", kind];
            if let Some(t) = transport {
                args.extend(["--transport", t]);
            }
            let out = run(&dir.0, &args);
            exited(&out, ExitStatus::BadArguments);
            let err = stderr(&out);
            assert!(
                err.contains(&format!("sim.faults[1] (kind = \"{kind}\")"))
                    && err.contains("--transport mock-serial"),
                "{kind}: {err}"
            );
            assert_eq!(files_in(&dir.0), ["rig.toml"], "{kind}");
        }
    }
}

/// A disk that fills 1 MB in: the log is lost from there, motion stops,
/// and the status says the log was lost.
#[test]
fn a_full_disk_exits_with_the_log_lost_status() {
    let dir = TempDir::new("disk-full");
    let out = run(
        &dir.0,
        &[
            "--config",
            SIM_IDEAL,
            "--duration",
            "5",
            "--name",
            "full",
            "--log-fail-after-bytes",
            "1000000",
        ],
    );
    let stdout = exited(&out, ExitStatus::LogLost);
    assert!(stdout.contains("LOG WRITE FAILED"), "{stdout}");
    assert!(!dir.0.join("full.png").exists(), "a figure of a lost log");
}

#[test]
fn a_refused_config_exits_with_the_config_status_and_writes_nothing() {
    let dir = TempDir::new("bad-config");
    let text = std::fs::read_to_string(SIM_IDEAL).unwrap();
    assert!(text.contains("sample_rate_hz = 10000"));
    let bad = dir.0.join("bad.toml");
    std::fs::write(
        &bad,
        text.replace("sample_rate_hz = 10000", "sample_rate_hz = \"fast\""),
    )
    .unwrap();
    let out_dir = dir.0.join("out");
    let out = run(&out_dir, &["--config", bad.to_str().unwrap()]);
    exited(&out, ExitStatus::BadConfig);
    assert!(stderr(&out).contains("sample_rate_hz"), "{}", stderr(&out));
    let missing = dir.0.join("missing.toml");
    let out = run(&out_dir, &["--config", missing.to_str().unwrap()]);
    exited(&out, ExitStatus::BadConfig);
    assert!(!out_dir.exists() || files_in(&out_dir).is_empty());
}

#[test]
fn refused_arguments_exit_with_the_arguments_status_naming_the_option() {
    let dir = TempDir::new("bad-arguments");
    for (args, option) in [
        (&["--trials", "0"][..], "--trials"),
        (&["--log-split-s", "0.001"][..], "--log-split-s"),
        (&["--name", "a/b"][..], "--name"),
        // The plan's values, named by the option that set them.
        (&["--trial-time=-1"][..], "--trial-time"),
        (&["--coupling-alpha", "2"][..], "--coupling-alpha"),
    ] {
        let out = run(&dir.0, &[&["--config", SIM_IDEAL][..], args].concat());
        exited(&out, ExitStatus::BadArguments);
        assert!(stderr(&out).contains(option), "{args:?}: {}", stderr(&out));
    }
    let out = tether()
        .args(["run", "--as-fast-as-possible", "--rig", "", "--out-dir"])
        .arg(&dir.0)
        .output()
        .unwrap();
    exited(&out, ExitStatus::BadArguments);
    assert!(stderr(&out).contains("--rig"), "{}", stderr(&out));
    assert!(files_in(&dir.0).is_empty(), "{:?}", files_in(&dir.0));
    // The mock balance's own, refused before it opens a port.
    for (value, option) in [
        (&["--rate", "0"][..], "--rate"),
        (&["--duration", "0"], "--duration"),
        (&["--idle-exit-s", "0"], "--idle-exit-s"),
        (&["--fault", "{ kind = \"stall\" }"], "--fault"),
        (
            &["--setpoint-latency-samples", "0"],
            "--setpoint-latency-samples",
        ),
        (&["--cia402-node", "0"], "--cia402-node"),
        (
            &["--cia402-node", "5", "--cia402-fault", "3000"],
            "--cia402-fault",
        ),
        (
            &["--cia402-node", "5", "--cia402-damping=-1"],
            "--cia402-damping",
        ),
    ] {
        let out = tether()
            .args(["mock-balance", "--serial"])
            .args(value)
            .output()
            .unwrap();
        exited(&out, ExitStatus::BadArguments);
        assert!(stderr(&out).contains(option), "{value:?}: {}", stderr(&out));
    }
}

/// A real rig's config whose balance is not plugged in: the device status,
/// and no log (the run failed before its first sample).
#[test]
fn a_device_that_does_not_open_exits_with_the_device_status_and_leaves_no_log() {
    let dir = TempDir::new("no-device");
    let config = rig_without_its_device(&dir.0);
    let out_dir = dir.0.join("out");
    let out = run_rig(
        &out_dir,
        &["--config", config.to_str().unwrap(), "--name", "fresh"],
    );
    exited(&out, ExitStatus::DeviceOpen);
    assert!(stderr(&out).contains("no-such-tty"), "{}", stderr(&out));
    assert!(files_in(&out_dir).is_empty(), "{:?}", files_in(&out_dir));
}

/// A recording that exists survives, byte for byte, a second run of the
/// same name and a run of that name whose device fails to open; a split
/// log's part counts as the recording too.
#[test]
fn an_existing_recording_is_never_replaced() {
    let dir = TempDir::new("keep");
    let out = run(
        &dir.0,
        &["--config", SIM_IDEAL, "--trials", "1", "--name", "keep"],
    );
    exited(&out, ExitStatus::Success);
    let files = ["keep.mcap", "keep.png"];
    let before: Vec<Vec<u8>> = files
        .iter()
        .map(|f| std::fs::read(dir.0.join(f)).unwrap())
        .collect();
    let again = run(
        &dir.0,
        &["--config", SIM_IDEAL, "--trials", "1", "--name", "keep"],
    );
    exited(&again, ExitStatus::BadArguments);
    assert!(
        stderr(&again).contains("keep.mcap exists"),
        "{}",
        stderr(&again)
    );
    let unplugged = rig_without_its_device(&dir.0);
    let failed = run_rig(
        &dir.0,
        &["--config", unplugged.to_str().unwrap(), "--name", "keep"],
    );
    exited(&failed, ExitStatus::BadArguments);
    for (file, bytes) in files.iter().zip(&before) {
        assert_eq!(&std::fs::read(dir.0.join(file)).unwrap(), bytes, "{file}");
    }
    // Only part 3 of a split log left: still that name's recording.
    std::fs::write(dir.0.join("split.003.mcap"), b"part three").unwrap();
    let out = run(&dir.0, &["--config", SIM_IDEAL, "--name", "split"]);
    exited(&out, ExitStatus::BadArguments);
    assert!(stderr(&out).contains("split.003.mcap"), "{}", stderr(&out));
    assert_eq!(
        std::fs::read(dir.0.join("split.003.mcap")).unwrap(),
        b"part three"
    );
}

/// Without `--name`, a run is named by its UTC start time; a second run
/// in the same second takes the next free name, never the first's.
#[test]
fn the_default_name_is_the_start_time_and_is_never_reused() {
    let dir = TempDir::new("default-name");
    let stamp = |t: std::time::SystemTime| {
        let s = t.duration_since(std::time::UNIX_EPOCH).unwrap().as_secs();
        let (y, mo, d, h, mi, se) = tether_rig::clock::utc_date_time(s);
        format!("run-{y:04}-{mo:02}-{d:02}T{h:02}-{mi:02}-{se:02}")
    };
    let started = std::time::SystemTime::now();
    for _ in 0..2 {
        let out = run(&dir.0, &["--config", SIM_IDEAL, "--duration", "0.05"]);
        exited(&out, ExitStatus::Success);
    }
    let ended = std::time::SystemTime::now();
    let logs: Vec<String> = files_in(&dir.0)
        .into_iter()
        .filter(|f| f.ends_with(".mcap"))
        .collect();
    assert_eq!(logs.len(), 2, "{logs:?}");
    let (first, last) = (stamp(started), stamp(ended));
    for log in &logs {
        let name = log.trim_end_matches(".mcap");
        let time = &name[..first.len().min(name.len())];
        assert!(
            first.as_str() <= time && time <= last.as_str(),
            "{name} not between {first} and {last}"
        );
        read_log(&dir.0.join(log)).unwrap();
    }
}

/// Against Python's `datetime.fromtimestamp(t, UTC)`: the epoch, leap
/// days (2000 is a leap year, 2100 is not) and the last second of 9999.
#[test]
fn utc_date_time_matches_the_calendar() {
    for (t, expected) in [
        (0, (1970, 1, 1, 0, 0, 0)),
        (951_782_400, (2000, 2, 29, 0, 0, 0)),
        (951_868_799, (2000, 2, 29, 23, 59, 59)),
        (1_798_083_612, (2026, 12, 24, 3, 40, 12)),
        (4_107_542_399, (2100, 2, 28, 23, 59, 59)),
        (4_107_542_400, (2100, 3, 1, 0, 0, 0)),
        (253_402_300_799, (9999, 12, 31, 23, 59, 59)),
    ] {
        assert_eq!(tether_rig::clock::utc_date_time(t), expected, "{t}");
    }
}

/// Reads `child`'s stdout until a line starts with `prefix`; the lines
/// read so far.
fn read_until(
    child: &mut Child,
    prefix: &str,
) -> (Vec<String>, BufReader<std::process::ChildStdout>) {
    let mut lines = BufReader::new(child.stdout.take().unwrap());
    let mut seen = Vec::new();
    loop {
        let mut line = String::new();
        let n = lines.read_line(&mut line).unwrap();
        assert!(n > 0, "the run ended before {prefix:?}: {seen:?}");
        let found = line.starts_with(prefix);
        seen.push(line);
        if found {
            return (seen, lines);
        }
    }
}

/// SIGTERM, as Ctrl-C: an operator's stop is a session that ended as
/// planned.
#[test]
fn an_operator_stop_exits_0() {
    use nix::sys::signal::{Signal, kill};
    use nix::unistd::Pid;
    let dir = TempDir::new("operator");
    let mut child = tether()
        .args([
            "run",
            "--as-fast-as-possible",
            "--rig",
            &unique_rig(),
            "--config",
            SIM_IDEAL,
        ])
        .args([
            "--trials",
            "100000",
            "--duration",
            "120",
            "--name",
            "stopped",
        ])
        .arg("--out-dir")
        .arg(&dir.0)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Printed just before the loop starts.
    let (_, mut rest) = read_until(&mut child, "live: state on");
    kill(Pid::from_raw(child.id() as i32), Signal::SIGTERM).unwrap();
    let mut stdout = String::new();
    std::io::Read::read_to_string(&mut rest, &mut stdout).unwrap();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(ExitStatus::Success as i32), "{stdout}");
    // The log says the operator stopped it, once.
    let stops = common::operator_stops(&dir.0.join("stopped.mcap"));
    assert_eq!(stops.len(), 1, "{stops:?}\n{stdout}");
}

#[test]
fn a_monitor_or_ctl_of_a_rig_with_no_run_exits_with_the_no_run_status() {
    let rig = unique_rig();
    let out = tether()
        .args(["monitor", "--rig", &rig, "--seconds", "0.3"])
        .output()
        .unwrap();
    exited(&out, ExitStatus::NoRun);
    let out = tether()
        .args(["ctl", "stop", "--rig", &rig])
        .output()
        .unwrap();
    exited(&out, ExitStatus::NoRun);
}

/// The pids of `pid`'s children.
fn children_of(pid: u32) -> Vec<u32> {
    let mut children = Vec::new();
    for task in std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .flatten()
    {
        let text = std::fs::read_to_string(task.path().join("children")).unwrap_or_default();
        children.extend(
            text.split_whitespace()
                .filter_map(|p| p.parse::<u32>().ok()),
        );
    }
    children
}

/// Whether `pid` has exited (gone, or a zombie waiting for its reaper).
fn has_exited(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat
            .rsplit(") ")
            .next()
            .is_some_and(|rest| rest.starts_with('Z') || rest.starts_with('X')),
    }
}

/// `kill -9` on a run over the serial mock: the mock, told by the kernel
/// that its parent died, exits at once (it used to linger about 6 s).
#[test]
fn a_killed_run_leaves_no_mock_behind() {
    let _turn = common::one_mock_at_a_time();
    let dir = TempDir::new("orphan");
    let mut child = tether()
        .args(["run", "--rig", &unique_rig(), "--config", SIM_IDEAL])
        .args(["--transport", "mock-serial", "--trials", "100000"])
        .args(["--duration", "60", "--name", "killed"])
        .args(common::STARVED_MOCK_WATCHDOG)
        .arg("--out-dir")
        .arg(&dir.0)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // The loop runs once the mock has announced its ports.
    let (seen, _rest) = read_until(&mut child, "loop thread:");
    let mocks = children_of(child.id());
    assert_eq!(mocks.len(), 1, "{mocks:?}: {seen:?}");
    child.kill().unwrap();
    child.wait().unwrap();
    let killed = Instant::now();
    while !has_exited(mocks[0]) && killed.elapsed() < Duration::from_secs(3) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let after = killed.elapsed();
    assert!(
        has_exited(mocks[0]),
        "the mock outlived its parent by {after:?}"
    );
    println!("the mock exited {after:?} after its parent was killed");
    assert!(after < Duration::from_secs(1), "{after:?}");
}

/// `tether sim | head -1` and `tether replay LOG | head`: a closed stdout
/// ends them quietly, with status 0, not a panic (101).
#[test]
fn sim_and_replay_exit_quietly_when_stdout_is_closed() {
    let dir = TempDir::new("closed-stdout");
    let out = run(
        &dir.0,
        &[
            "--config",
            SIM_IDEAL,
            "--duration",
            "0.2",
            "--name",
            "short",
        ],
    );
    exited(&out, ExitStatus::Success);
    let log = dir.0.join("short.mcap");
    let out_dir = dir.0.to_str().unwrap();
    for args in [
        vec![
            "sim",
            "--locust",
            "G",
            "--duration",
            "0.2",
            "--out-dir",
            out_dir,
        ],
        vec!["replay", log.to_str().unwrap()],
    ] {
        let mut child = tether()
            .args(&args)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // The read end closed before the first line is written.
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        assert_eq!(out.status.code(), Some(0), "{args:?}: {}", stderr(&out));
        assert!(!stderr(&out).contains("panicked"), "{}", stderr(&out));
    }
}

/// The table `tether --help` and `tether run --help` end with, and the
/// one in docs/exit-codes.md, list every status the binary can exit with,
/// at its number, and no other.
#[test]
fn the_help_and_the_docs_list_every_exit_status_and_no_other() {
    let docs = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/docs/exit-codes.md"))
        .unwrap();
    let documented: Vec<u8> = docs
        .lines()
        .filter_map(|l| l.strip_prefix("| "))
        .filter_map(|l| l.split(" |").next()?.trim().parse().ok())
        .collect();
    let mut statuses: Vec<u8> = ExitStatus::ALL.iter().map(|s| *s as u8).collect();
    statuses.push(tether_rig::cli::exit::PANIC_STATUS);
    assert_eq!(documented, statuses, "docs/exit-codes.md's table");
    for command in [&["--help"][..], &["run", "--help"]] {
        let out = tether().args(command).output().unwrap();
        assert_eq!(out.status.code(), Some(0));
        let help = String::from_utf8_lossy(&out.stdout);
        let table: Vec<&str> = help
            .lines()
            .skip_while(|l| *l != "Exit status:")
            .skip(1)
            .take_while(|l| l.starts_with("  "))
            .collect();
        let numbers: Vec<u8> = table
            .iter()
            .map(|l| l.split_whitespace().next().unwrap().parse().unwrap())
            .collect();
        assert_eq!(numbers, statuses, "tether {command:?}: {help}");
        for (line, status) in table.iter().zip(ExitStatus::ALL) {
            assert!(line.ends_with(status.help()), "{line:?} for {status:?}");
        }
    }
}

/// A payload calibration whose holds do not fit one payload (the bias
/// jumped between them) stops the session before any trial with the
/// calibration status, and the log says why.
#[test]
fn a_failed_payload_calibration_exits_with_its_status() {
    let dir = TempDir::new("calibration");
    let sim = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim.toml"))
        .unwrap();
    // The balance's bias jumps by 50 mN on Fx between the holds (the
    // config refuses holds that could not separate the unknowns at all):
    // the holds no longer fit one payload, and the fit finds a negative
    // mass.
    let disturbed = format!(
        "{sim}\n[[sim.faults]]\nkind = \"bias_jump\"\nstep = [0.05, 0.0, 0.0, 0.0, 0.0, 0.0]\nat_s = 1.5\n"
    );
    let config = dir.0.join("disturbed.toml");
    std::fs::write(&config, disturbed).unwrap();
    let out = run(
        &dir.0,
        &["--config", config.to_str().unwrap(), "--name", "cal"],
    );
    let stdout = exited(&out, ExitStatus::CalibrationFailed);
    let log = read_log(&dir.0.join("cal.mcap")).unwrap();
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    assert!(
        events.iter().any(|e| e.text.contains("non-positive mass")),
        "{events:#?}"
    );
    // No trial began.
    assert!(
        !events
            .iter()
            .any(|e| e.kind == pb::event::Kind::TrialStart as i32),
        "{events:#?}\n{stdout}"
    );
}

/// Hold angles too close together (5 ± 8°, which flew 1.7 mm off in x and
/// saturated the balance once the stage swung) leave the centre of mass
/// uncertain beyond the flight's need: the calibration is refused before
/// any trial, with the calibration status, and the log gives the
/// uncertainty. sim.toml's own −20, 5 and 30° are accepted (every run of
/// it in this suite).
#[test]
fn hold_angles_too_close_together_are_refused_by_the_calibration() {
    let dir = TempDir::new("calibration-spread");
    let sim = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim.toml"))
        .unwrap();
    let close = sim.replace(
        "angles_deg = [-20.0, 5.0, 30.0]",
        "angles_deg = [-3.0, 5.0, 13.0]",
    );
    assert_ne!(close, sim, "sim.toml's angles moved");
    let config = dir.0.join("close.toml");
    std::fs::write(&config, close).unwrap();
    let out = run(
        &dir.0,
        &["--config", config.to_str().unwrap(), "--name", "close"],
    );
    let stdout = exited(&out, ExitStatus::CalibrationFailed);
    let log = read_log(&dir.0.join("close.mcap")).unwrap();
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    let refusal = events
        .iter()
        .find(|e| e.text.contains("cannot place the centre of mass"))
        .unwrap_or_else(|| panic!("{events:#?}\n{stdout}"));
    println!("{}", refusal.text);
    assert!(
        !events
            .iter()
            .any(|e| e.kind == pb::event::Kind::TrialStart as i32),
        "{events:#?}\n{stdout}"
    );
}
