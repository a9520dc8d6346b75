//! A real rig's config, flown: `tether run --config rig-config/rig-serial.toml`
//! with its two ports pointed at a free-running `tether mock-balance
//! --serial`, as a user's rig would be at /dev/ttyUSB0 and /dev/ttyUSB1.
//! The controller opens the ports from the config alone (no --transport,
//! no child process of its own), so this is the path a real balance and
//! platform take. The mock's own record of every sample it made is the
//! truth the log is checked against.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};
use tether_rig::simulated_rig::parse_truth;

use crate::common;
use common::{STARVED_MOCK_WATCHDOG, one_mock_at_a_time, unique_rig};
use tether_rig::cli::exit::ExitStatus;

const RIG_SERIAL: &str = include_str!("../rig-config/rig-serial.toml");
const ANGLE_SERIES: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/rig-config/protocols/angle-series.toml"
);

struct Mock(Child);

impl Drop for Mock {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn test_dir(name: &str) -> PathBuf {
    common::fresh_dir(&format!("devices-{name}"))
}

/// Starts the simulated rig of rig-config/sim.toml as a free-running
/// device (no lockstep: it samples on its own clock), the insect flying
/// from the start; returns it with its balance and platform ptys.
fn start_device(dir: &Path, seconds: f64) -> (Mock, String, String) {
    start_device_with_stages(dir, seconds, None)
}

/// As [`start_device`], its stages `actuators` (a `[sim.actuators]`
/// table) instead of the reference rig's.
fn start_device_with_stages(
    dir: &Path,
    seconds: f64,
    actuators: Option<&str>,
) -> (Mock, String, String) {
    let sim = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim.toml"))
        .unwrap();
    let flying = sim.replace(
        "rest_bouts_s = [[0.0, 8.0], [20.0, 22.0]]",
        "rest_bouts_s = []",
    );
    assert_ne!(flying, sim, "sim.toml's rest bouts changed");
    let flying = match actuators {
        Some(table) => common::with_stages_table(&flying, "actuators = \"realistic\"", table),
        None => flying,
    };
    let config = dir.join("device.toml");
    std::fs::write(&config, flying).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["mock-balance", "--serial", "--trim-equilibrium"])
        // The firmware's latch, as rig-serial.toml states it.
        .args(["--setpoint-latency-samples", "20"])
        .args(["--duration", &seconds.to_string()])
        .arg("--config")
        .arg(&config)
        .arg("--truth")
        .arg(dir.join("truth.bin"))
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut announced = |prefix: &str| {
        let line = lines.next().expect("mock announced nothing").unwrap();
        line.strip_prefix(prefix)
            .unwrap_or_else(|| panic!("unexpected announcement {line:?}"))
            .to_string()
    };
    let balance = announced("serial: ");
    let platform = announced("platform: ");
    // The rest of its output is not read; it must not block on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    (Mock(child), balance, platform)
}

/// rig-serial.toml as shipped, with only its two ports changed.
fn rig_config(dir: &Path, balance: &str, platform: &str) -> PathBuf {
    rig_config_with_stages(dir, balance, platform, None)
}

/// As [`rig_config`], its `[platform] stages` the table `stages` instead
/// of "realistic".
fn rig_config_with_stages(
    dir: &Path,
    balance: &str,
    platform: &str,
    stages: Option<&str>,
) -> PathBuf {
    let text = RIG_SERIAL
        .replace("\"/dev/ttyUSB0\"", &format!("{balance:?}"))
        .replace("\"/dev/ttyUSB1\"", &format!("{platform:?}"));
    assert!(text.contains(balance) && text.contains(platform));
    let text = match stages {
        Some(table) => common::with_stages_table(&text, "stages = \"realistic\"", table),
        None => text,
    };
    let path = dir.join("rig.toml");
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn the_real_rig_config_runs_the_angle_series_on_a_free_running_device() {
    let _turn = one_mock_at_a_time();
    let dir = test_dir("fly");
    let (device, balance, platform) = start_device(&dir, 60.0);
    let config = rig_config(&dir, &balance, &platform);
    let out = tether_run(
        &dir,
        &config,
        &[
            "--protocol",
            ANGLE_SERIES,
            "--time-scale",
            "0.01",
            STARVED_MOCK_WATCHDOG[0],
            STARVED_MOCK_WATCHDOG[1],
        ],
    );
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    drop(device);

    let log_path = dir.join("run.mcap");
    let log = read_log(&log_path).unwrap();
    // On the rig's devices, as the config names them, free-running: the
    // route the log records (a mock's or the in-process rig's reads
    // otherwise).
    let transport = log.meta("tether", "transport").unwrap_or_default();
    assert!(
        transport.starts_with(&format!("balance on {balance} at "))
            && transport.contains(&format!(", platform on {platform} at "))
            && transport.ends_with(", free-running"),
        "{transport:?}\n{stdout}"
    );
    // No fault, and not a sample lost, rejected or filled.
    let faults = common::faults_in_log(&log_path);
    assert!(faults.is_empty(), "{faults:?}\n{stdout}");
    assert_eq!(common::lost_or_rejected(&log_path), 0, "{stdout}");
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    assert!(raw.iter().all(|r| !r.filled), "{stdout}");
    let truth: std::collections::HashMap<u32, [i32; 6]> =
        parse_truth(&std::fs::read(dir.join("truth.bin")).unwrap())
            .into_iter()
            .map(|s| (s.sequence, s.counts))
            .collect();
    assert!(raw.len() > 10_000, "only {} samples logged", raw.len());
    let first = raw[0].sequence;
    let mut matched = 0;
    for (k, r) in raw.iter().enumerate() {
        assert_eq!(r.sample, k as u64, "the log skips a sample");
        assert_eq!(r.sequence, first + k as u64, "sequence gap at sample {k}");
        assert!(!r.filled, "sample {k} was filled: the link lost samples");
        if let Some(counts) = truth.get(&(r.sequence as u32)) {
            assert_eq!(&r.counts(), counts, "sample {k} is not the device's");
            matched += 1;
        }
    }
    // The truth file is flushed as the device goes; all but its last
    // buffer is on disk.
    assert!(
        matched + 2_000 >= raw.len(),
        "{matched} of {} samples found in the device's record",
        raw.len()
    );
    // The protocol's segments, in its order, each its full recording time
    // (15 s scaled by 0.01) on the sample clock.
    let protocol = tether_rig::control::Protocol::load(Path::new(ANGLE_SERIES)).unwrap();
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    let marks: Vec<(i64, bool, u64)> = events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::Segment as i32)
        .map(|e| (e.code, e.text.contains("start"), e.sample))
        .collect();
    assert_eq!(marks.len(), 2 * protocol.segments.len(), "{marks:?}");
    let feedback: Vec<pb::PlatformFeedback> = log.decode_all(topics::FEEDBACK).unwrap();
    for (index, pair) in marks.chunks(2).enumerate() {
        let ((code, starts, first), (end_code, ends, last)) = (pair[0], pair[1]);
        assert!(
            code == index as i64 && end_code == code && starts && !ends,
            "{pair:?}"
        );
        assert_eq!(last - first, 1500, "segment {index}");
        // The flow the stages gave, by their model, settled at the
        // segment's angle: the platform took the commands.
        let alpha = protocol.segments[index].alpha;
        let settled = &feedback[(last - 1) as usize];
        assert!(
            (settled.achieved_alpha_rad - alpha).abs() < 2e-3,
            "segment {index}: {} rad against {alpha}",
            settled.achieved_alpha_rad
        );
    }

    // The log replays bit for bit without the devices: it carries the
    // config, and building the experiment opens nothing.
    common::replay_report(&log_path);
}

/// Class 3 on the free-running device: the closed loop is held until the
/// link keeps up, its trials fly, and the log replays bit for bit. The
/// loop logs the events it raises after a batch (the gate's release, a
/// link gap) before that batch's samples; replay must apply each at its
/// own sample, not drop it (it did: "replay flew no trial").
#[test]
fn a_closed_loop_on_a_free_running_device_flies_and_its_log_replays() {
    let _turn = one_mock_at_a_time();
    let dir = test_dir("closed");
    let (device, balance, platform) = start_device(&dir, 60.0);
    let config = rig_config(&dir, &balance, &platform);
    let out = tether_run(
        &dir,
        &config,
        &[&["--trials", "3"][..], &STARVED_MOCK_WATCHDOG].concat(),
    );
    drop(device);
    let stdout = common::ended_as_planned_or_on_a_link_event(&out, &dir.join("run.mcap"));
    // The link's own hold and its release are logged as the link's, not
    // as an operator's; replay re-applies them (a trial flew in the
    // replay too, so the release was applied).
    let holds = common::link_holds(&dir.join("run.mcap"));
    let released = match holds[..] {
        [_, (sample, _, _)] => sample,
        _ => panic!("the closed loop was not held and released once: {holds:?}\n{stdout}"),
    };
    let events: Vec<pb::Event> = read_log(&dir.join("run.mcap"))
        .unwrap()
        .decode_all(topics::EVENTS)
        .unwrap();
    // A trial flew: it began, and ended by the flight, a link gap, or the
    // link event the helper above accepted.
    let flown = events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::TrialStart as i32)
        .count();
    assert!(flown >= 1, "{stdout}");
    let of_kind = |kind: pb::event::Kind| -> Vec<(u64, i64, bool)> {
        events
            .iter()
            .filter(|e| e.kind == kind as i32)
            .map(|e| (e.sample, e.code, e.external))
            .collect()
    };
    let (hold, resume) = (
        i64::from(tether_rig::control::OperatorCommand::Hold.code()),
        i64::from(tether_rig::control::OperatorCommand::Resume.code()),
    );
    assert_eq!(
        of_kind(pb::event::Kind::LinkHold),
        [(0, hold, true), (released, resume, true)]
    );
    assert_eq!(of_kind(pb::event::Kind::Operator), []);
    // Each run of withheld setpoints is warned of once, at its first: as
    // many warnings as runs, so some whenever any was withheld, and never
    // more than were withheld.
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let withheld: u64 = log
        .meta("setpoint_link", "withheld")
        .and_then(|n| n.parse().ok())
        .expect("the link's counts");
    let warned = events
        .iter()
        .filter(|e| e.text == tether_rig::run::link::WITHHELD)
        .count() as u64;
    assert_eq!(
        warned > 0,
        withheld > 0,
        "{warned} warnings, {withheld} withheld"
    );
    assert!(warned <= withheld, "{warned} warnings, {withheld} withheld");
    let report = common::replay_report(&dir.join("run.mcap"));
    let replayed = common::replayed(&dir.join("run.mcap"));
    assert!(replayed.external_events > 0, "{replayed:?}\n{report}");
    println!("{flown} trials flown; {report}");
}

/// The samples of trials (those with a state) on which the balance said a
/// channel saturated, and each trial's start: from the log.
fn saturation_in_trials(log: &Path) -> (Vec<u64>, Vec<u64>) {
    let log = read_log(log).unwrap();
    let in_trial: std::collections::HashSet<u64> = log
        .decode_all::<pb::State>(topics::STATE)
        .unwrap()
        .iter()
        .map(|s| s.sample)
        .collect();
    let saturated = log
        .decode_all::<pb::RawSample>(topics::RAW)
        .unwrap()
        .iter()
        // Bits 0-5: a saturated channel.
        .filter(|r| r.status & 0x3f != 0 && in_trial.contains(&r.sample))
        .map(|r| r.sample)
        .collect();
    let starts = log
        .decode_all::<pb::Event>(topics::EVENTS)
        .unwrap()
        .iter()
        .filter(|e| e.kind == pb::event::Kind::TrialStart as i32)
        .map(|e| e.sample)
        .collect();
    (saturated, starts)
}

/// Issue 27 item 5: a platform that is not the reference rig, its pitch
/// stage 60 Hz, ζ 0.5 and 1 ms of delay (the free-running mock given
/// that stage by `[sim.actuators]`). With the same table in
/// `[platform.stages]` the host cues through that stage and its trials
/// fly, no sample of them saturated; left on "realistic" (the reference
/// rig's 100 Hz, ζ 0.7, 0.5 ms), the first trial saturates the balance
/// within milliseconds, as the issue reports.
#[test]
fn a_third_party_pitch_stage_flies_on_its_own_dynamics_and_saturates_on_the_reference_rigs() {
    let _turn = one_mock_at_a_time();
    let dir = test_dir("third-party");
    let device_stages = common::third_party_stages_table("sim.actuators");
    let (device, balance, platform) = start_device_with_stages(&dir, 60.0, Some(&device_stages));
    let host_stages = common::third_party_stages_table("platform.stages");
    let config = rig_config_with_stages(&dir, &balance, &platform, Some(&host_stages));
    let out = tether_run(
        &dir,
        &config,
        &[&["--trials", "2"][..], &STARVED_MOCK_WATCHDOG].concat(),
    );
    drop(device);
    let log = dir.join("run.mcap");
    let stdout = common::ended_as_planned_or_on_a_link_event(&out, &log);
    let (saturated, starts) = saturation_in_trials(&log);
    assert!(!starts.is_empty(), "no trial flew\n{stdout}");
    assert!(
        saturated.is_empty(),
        "saturated at samples {saturated:?}\n{stdout}"
    );
    common::replay_report(&log);

    // The same stage, the host left on the reference rig's model.
    let dir = test_dir("third-party-unsaid");
    let (device, balance, platform) = start_device_with_stages(&dir, 60.0, Some(&device_stages));
    let config = rig_config(&dir, &balance, &platform);
    let out = tether_run(
        &dir,
        &config,
        &[&["--trials", "2"][..], &STARVED_MOCK_WATCHDOG].concat(),
    );
    drop(device);
    let stdout = common::exited(&out, ExitStatus::SensorFault);
    let (saturated, starts) = saturation_in_trials(&dir.join("run.mcap"));
    let first = *saturated.first().unwrap_or_else(|| panic!("{stdout}"));
    let start = starts
        .iter()
        .copied()
        .filter(|s| *s <= first)
        .max()
        .unwrap();
    // Measured: 85 to 88 samples after the first trial's start in five
    // runs, the stage model 13.5 mrad from the feedback (inside the 20 mrad
    // bound, so the balance, not the model check, stops it). The bound,
    // over three times that, leaves room for the wing-beat phase the trial
    // starts at and a stalled loop, and is far short of the 0.2 s and more
    // a matched trial flies (docs/2026-12-24-stage-dynamics.md).
    println!("saturated {} samples into its trial", first - start);
    assert!(
        first - start <= 300,
        "saturated {} samples into its trial\n{stdout}",
        first - start
    );
}

/// `tether run` on `config` with `extra` arguments, its log in `dir`.
fn tether_run(dir: &Path, config: &Path, extra: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["run", "--rig", unique_rig().as_str()])
        .args(if extra.contains(&"--name") {
            &[][..]
        } else {
            &["--name", "run"][..]
        })
        .args(extra)
        .arg("--config")
        .arg(config)
        .arg("--out-dir")
        .arg(dir)
        .output()
        .unwrap()
}

/// `tether run` on `config` with `extra` arguments must fail before any
/// motion, with an error (not a panic) that says all of `says`.
fn refused(dir: &Path, config: &Path, extra: &[&str], says: &[&str]) {
    let out = tether_run(dir, config, extra);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        says.iter().all(|s| stderr.contains(s)) && !stderr.contains("panicked"),
        "{stderr}"
    );
}

#[test]
fn a_missing_port_is_a_clear_error_before_motion() {
    let dir = test_dir("missing");
    let config = rig_config(
        &dir,
        "/dev/tether-no-such-balance",
        "/dev/tether-no-such-platform",
    );
    refused(&dir, &config, &[], &["/dev/tether-no-such-balance"]);
}

#[test]
fn a_transport_for_the_simulated_rig_is_refused_on_a_real_one() {
    let dir = test_dir("transport");
    let config = rig_config(&dir, "/dev/ttyUSB0", "/dev/ttyUSB1");
    refused(
        &dir,
        &config,
        &["--transport", "mock-serial"],
        &["describes real devices", "rig.toml"],
    );
}
