//! The CiA 402 master on real SocketCAN against `tether mock-cia402` as a
//! process of its own. This kernel has no SocketCAN, so these tests are
//! ignored in the plain suite; `.ci/run` runs them in the VM of
//! `tests/vcan/run.sh` (the binary comes in with `TETHER_VCAN_FILES`).

mod cia402_support;
mod common;
mod counting_alloc;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};

use tether_rig::canopen::bus::SocketCanBus;
use tether_rig::canopen::cia301::NodeId;
use tether_rig::canopen::cia402::State;
use tether_rig::clock::{monotonic_ns, sleep_until_ns};
use tether_rig::control::PlatformCommand;
use tether_rig::platform::Platform;
use tether_rig::platform::cia402::{Cia402Config, Cia402Platform, StopReason};
use tether_rig::simulated_rig::cia402_drive::vendor;
use tether_rig::stages::PlatformPose;

use cia402_support::{DISABLE_WALK, closed_loop_pitch, replay_servo};

const INTERFACE: &str = "vcan0";
const COUNTS_PER_RAD: f64 = 100_000.0;

fn node() -> NodeId {
    NodeId::new(5).unwrap()
}

/// A drive process that dies with its test: a test that fails must not
/// leave a second server on node 5 answering the next test's SDO requests
/// (one CI run failed two more tests that way).
struct DriveChild(Option<Child>);

impl Drop for DriveChild {
    fn drop(&mut self) {
        if let Some(mut child) = self.0.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

fn drive(extra: &[&str]) -> DriveChild {
    let child = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "mock-cia402",
            "--can",
            INTERFACE,
            "--node",
            "5",
            "--idle-exit",
            "1",
        ])
        .args(extra)
        .stdout(Stdio::piped())
        .spawn()
        .expect("start tether mock-cia402 in the VM");
    // It announces itself once its socket is open.
    let mut drive = DriveChild(Some(child));
    let mut line = String::new();
    let stdout = drive.0.as_mut().and_then(|c| c.stdout.as_mut()).unwrap();
    BufReader::new(stdout).read_line(&mut line).unwrap();
    assert!(line.starts_with("cia402 drive: node 5"), "{line:?}");
    drive
}

/// The drive's closing report: `syncs N missed N stale N late N ...`.
fn report(mut drive: DriveChild) -> Vec<(String, String)> {
    let out = drive.0.take().unwrap().wait_with_output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    println!("drive: {}", text.trim());
    let words: Vec<&str> = text.split_whitespace().collect();
    words
        .chunks(2)
        .filter(|c| c.len() == 2)
        .map(|c| (c[0].to_string(), c[1].to_string()))
        .collect()
}

fn field(report: &[(String, String)], name: &str) -> u64 {
    report
        .iter()
        .find(|(k, _)| k == name)
        .and_then(|(_, v)| v.parse().ok())
        .unwrap_or_else(|| panic!("no {name} in {report:?}"))
}

fn command(pitch: f64) -> PlatformCommand {
    PlatformCommand {
        pose: PlatformPose {
            pitch,
            surge: 0.0,
            heave: 0.0,
        },
        tunnel_speed: 0.0,
        horizon_theta: 0.0,
    }
}

/// A heartbeat consumer time of 1 s: the VM under TCG on a shared host
/// stalls for some hundred ms at times, and this test is not about that.
fn start(mut config: Cia402Config) -> Cia402Platform<SocketCanBus> {
    config.heartbeat_consumer_ms = 1000;
    let bus = SocketCanBus::open(INTERFACE).expect("open vcan0");
    let platform = Cia402Platform::start(bus, INTERFACE, config).expect("start-up");
    for note in &platform.notes {
        println!("{note}");
    }
    platform
}

/// Acceptance 1: boot-up, SDO configuration, enable, 10 s of CSP at
/// 1 kHz on a closed-loop run's pitch, disable; no SYNC missed.
#[test]
#[ignore = "needs vcan0 and the tether binary in the VM: run through tests/vcan/run.sh"]
fn csp_on_vcan_follows_a_closed_loop_pitch_for_10_s_with_no_missed_sync() {
    let pitch = closed_loop_pitch(1000, 10.0);
    let initial = (pitch[0] * COUNTS_PER_RAD).round() as i32;
    let child = drive(&["--initial-counts", &initial.to_string()]);
    let config = Cia402Config::pitch(node(), COUNTS_PER_RAD);
    let mut platform = start(config.clone());
    assert!(
        platform.notes.iter().any(
            |n| n.contains("[SwitchOnDisabled, ReadyToSwitchOn, SwitchedOn, OperationEnabled]")
        )
    );
    platform.record();
    let first_sync = platform.syncs_sent() as usize;
    let period = 1_000_000u64;
    let t0 = monotonic_ns();
    let mut overruns = 0u32;
    for (k, p) in pitch.iter().enumerate() {
        let due = t0 + period * k as u64;
        if monotonic_ns() > due + period / 2 {
            overruns += 1;
        }
        sleep_until_ns(due);
        let status = *platform.poll().unwrap();
        assert_ne!(
            status.heartbeat.unwrap().state,
            firmware_proto::DriveState::Fault,
            "cycle {k}: {:?}",
            platform.stopped()
        );
        let _ = platform.command(k as u32, &command(*p)).unwrap();
    }
    let elapsed = (monotonic_ns() - t0) as f64 * 1e-9;
    sleep_until_ns(monotonic_ns() + 20 * period);
    platform.poll().unwrap();
    assert!(platform.stopped().is_none(), "{:?}", platform.stopped());
    let syncs = platform.read_object(vendor::SYNCS, 0).unwrap();
    let missed = platform.read_object(vendor::MISSED_SYNCS, 0).unwrap();
    let stale = platform.read_object(vendor::STALE_SETPOINTS, 0).unwrap();
    let late = platform.read_object(vendor::LATE_SYNCS, 0).unwrap();
    assert_eq!(u64::from(syncs), platform.syncs_sent());
    assert_eq!((missed, stale), (0, 0));
    // Every SYNC answered, in order: TPDO i is SYNC i's.
    assert_eq!(platform.view().tpdos, platform.syncs_sent());
    let seen = platform.disable().unwrap();
    assert_eq!(seen, DISABLE_WALK);

    let counts_sent: Vec<i32> = pitch
        .iter()
        .map(|t| (t.clamp(config.limits[0], config.limits[1]) * COUNTS_PER_RAD).round() as i32)
        .collect();
    let history = platform.view().history.clone().unwrap();
    let from = first_sync - platform.view().history_from as usize;
    let got = &history[from..from + pitch.len()];
    let expected = replay_servo(&counts_sent, f64::from(initial), 100.0, 0.7, config.cycle_s);
    let mut worst_model = 0.0f64;
    let (mut worst, mut sum2) = (0.0f64, 0.0f64);
    for k in 0..pitch.len() {
        worst_model = worst_model.max((f64::from(got[k]) - expected[k]).abs());
        if k >= 2 {
            let e = f64::from(got[k] - counts_sent[k - 2]) / COUNTS_PER_RAD;
            worst = worst.max(e.abs());
            sum2 += e * e;
        }
    }
    let rms = (sum2 / (pitch.len() - 2) as f64).sqrt();
    println!(
        "CSP on vcan0: {} cycles in {elapsed:.2} s ({overruns} cycles started > 0.5 ms late), \
         drive counted {syncs} SYNCs, {missed} missed, {stale} without a fresh setpoint, {late} late > 1.5 ms; \
         position within {worst_model:.2} counts of the servo model; tracking error vs the setpoint \
         two cycles before: max {worst:.4} rad, rms {rms:.4} rad",
        pitch.len()
    );
    assert!(worst_model <= 0.5 + 1e-6, "{worst_model}");
    let r = report(child);
    assert_eq!(field(&r, "syncs"), platform.syncs_sent());
    assert_eq!(
        (field(&r, "missed"), field(&r, "stale"), field(&r, "faults")),
        (0, 0, 0)
    );
}

/// Acceptance 2: an injected fault stops the run within one cycle, the
/// EMCY decoded; fault reset and re-enable.
#[test]
#[ignore = "needs vcan0 and the tether binary in the VM: run through tests/vcan/run.sh"]
fn an_injected_fault_on_vcan_stops_within_a_cycle_and_recovers() {
    let child = drive(&["--fault", "700:0x4310"]);
    let mut platform = start(Cia402Config::pitch(node(), COUNTS_PER_RAD));
    let period = 1_000_000u64;
    let t0 = monotonic_ns();
    let mut stopped = false;
    for k in 0..3000u64 {
        sleep_until_ns(t0 + period * k);
        if platform.poll().unwrap().heartbeat.unwrap().state == firmware_proto::DriveState::Fault {
            stopped = true;
            break;
        }
        let _ = platform
            .command(k as u32, &command(0.05 * (k as f64 * 1e-3 * 6.0).sin()))
            .unwrap();
    }
    assert!(stopped, "no stop");
    let (stop_sync, reason) = platform.stopped().unwrap().clone();
    let StopReason::Emcy(emcy) = reason else {
        panic!("{reason:?}")
    };
    let fault_sync = u64::from(u32::from_le_bytes(
        emcy.manufacturer[..4].try_into().unwrap(),
    ));
    // The latency is the master's (it must look before its next SYNC)
    // plus the drive's: SYNCs past the fault's that the drive had not yet
    // answered when its EMCY came. On one emulated CPU the drive's process
    // is at times not run for a few cycles while the master's SYNCs go out
    // (one CI run latched 4 cycles after the fault, all of them the
    // drive's), so only the master's share is held to a cycle.
    let answered = stop_sync - platform.unanswered_at_stop();
    let drives_share = stop_sync - answered.max(fault_sync);
    println!(
        "fault at drive SYNC {fault_sync}; stop latched at master SYNC {stop_sync}: {} cycle(s), \
         {drives_share} of them SYNCs the drive had not answered; {emcy}",
        stop_sync - fault_sync
    );
    assert_eq!(emcy.error_code, 0x4310);
    assert!(emcy.to_string().contains("excess temperature (drive)"));
    assert!(stop_sync >= fault_sync);
    assert!(
        stop_sync - fault_sync <= 1 + drives_share,
        "the master latched {} cycles after the fault, {drives_share} of them the drive's",
        stop_sync - fault_sync
    );
    let seen = platform.enable().unwrap();
    println!("recovered through {seen:?}");
    // The master may find the drive still reacting to its fault: a state
    // the drive leaves for Fault on its own, which the master observes.
    let recovery = match seen.first() {
        Some(State::FaultReactionActive) => &seen[1..],
        _ => &seen[..],
    };
    assert_eq!(
        recovery,
        [
            State::Fault,
            State::SwitchOnDisabled,
            State::ReadyToSwitchOn,
            State::SwitchedOn,
            State::OperationEnabled
        ]
    );
    let t0 = monotonic_ns();
    for k in 0..500u64 {
        sleep_until_ns(t0 + period * k);
        platform.poll().unwrap();
        let _ = platform.command(k as u32, &command(0.02)).unwrap();
    }
    platform.poll().unwrap();
    assert!(platform.stopped().is_none(), "{:?}", platform.stopped());
    platform.disable().unwrap();
    let r = report(child);
    assert_eq!(field(&r, "faults"), 1);
}

/// Acceptance 3: an SDO abort and a refused PDO mapping stop start-up
/// with a clear error, before any SYNC.
#[test]
#[ignore = "needs vcan0 and the tether binary in the VM: run through tests/vcan/run.sh"]
fn an_sdo_abort_and_a_refused_mapping_on_vcan_stop_start_up_before_motion() {
    for (args, expected) in [
        (
            ["--abort-write", "0x6065:0:0x06090031"],
            "setting the following-error window 0x6065: SDO 0x6065:00: the drive answered with \
             abort 0x06090031 (value of parameter written too high)",
        ),
        (
            ["--refuse-map", "0x60F4"],
            "mapping TPDO2 entry 1 (0x1a01:01 = 0x60f4:00, 32 bits): SDO 0x1a01:01: the drive \
             answered with abort 0x06040041 (object cannot be mapped to the PDO)",
        ),
    ] {
        let child = drive(&args);
        let bus = SocketCanBus::open(INTERFACE).unwrap();
        let err = match Cia402Platform::start(
            bus,
            INTERFACE,
            Cia402Config::pitch(node(), COUNTS_PER_RAD),
        ) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("start-up succeeded against {args:?}"),
        };
        println!("{err}");
        assert_eq!(err, format!("start-up stopped before motion: {expected}"));
        let r = report(child);
        assert_eq!(field(&r, "syncs"), 0, "no SYNC: no motion");
    }
}

/// Where the drive runs: a process of its own, or in the mock balance's,
/// moving the stage the balance sits on.
enum DriveProcess<'a> {
    Own(&'a [&'a str]),
    SharedStage,
}

/// rig-config/rig-can.toml with both buses on vcan0 at `rate_hz` (the
/// processes share the VM's emulated CPUs), a free-running `tether
/// mock-balance --can` serving it, and the drive of `drive_process`.
struct RigCan {
    dir: std::path::PathBuf,
    config_path: std::path::PathBuf,
    balance: std::process::Child,
    drive: Option<DriveChild>,
}

impl RigCan {
    fn start(name: &str, drive_process: DriveProcess, rate_hz: u32) -> Self {
        let dir = common::fresh_dir(&format!("rig-can-{name}"));
        let rate = format!("sample_rate_hz = {rate_hz}");
        let rate = rate.as_str();
        let config = include_str!("../rig-config/rig-can.toml")
            .replace("sample_rate_hz = 10000", rate)
            .replace("\"can0\"", "\"vcan0\"")
            .replace("\"can1\"", "\"vcan0\"")
            .replace("node = 1", "node = 5")
            // The VM under TCG stalls for some hundred ms at times.
            .replace(
                "heartbeat_consumer_ms = 250",
                "heartbeat_consumer_ms = 1000",
            );
        assert!(config.contains(rate) && config.contains("node = 5"));
        let config_path = dir.join("rig.toml");
        std::fs::write(&config_path, config).unwrap();
        let device = include_str!("../rig-config/sim.toml")
            .replace("sample_rate_hz = 10000", rate)
            .replace(
                "rest_bouts_s = [[0.0, 8.0], [20.0, 22.0]]",
                "rest_bouts_s = []",
            );
        let device_path = dir.join("device.toml");
        std::fs::write(&device_path, device).unwrap();
        let trim =
            tether_rig::model::forward_flight(&tether_rig::model::load_builtin("G").unwrap())
                .unwrap()
                .alpha;
        let initial = ((trim * COUNTS_PER_RAD).round() as i32).to_string();
        let (drive, shared) = match drive_process {
            DriveProcess::Own(extra) => {
                let mut drive_args = vec!["--initial-counts", initial.as_str()];
                drive_args.extend_from_slice(extra);
                (Some(drive(&drive_args)), &[][..])
            }
            DriveProcess::SharedStage => (None, &["--cia402-node", "5"][..]),
        };
        let balance = Command::new(env!("CARGO_BIN_EXE_tether"))
            .args(["mock-balance", "--can", INTERFACE, "--trim-equilibrium"])
            .args(shared)
            .args(["--duration", "120"])
            .arg("--config")
            .arg(&device_path)
            .stdout(Stdio::null())
            .spawn()
            .expect("start tether mock-balance in the VM");
        Self {
            dir,
            config_path,
            balance,
            drive,
        }
    }

    /// Stops the balance; the drive process's closing report, if it has
    /// one of its own.
    fn finish(mut self) -> Option<Vec<(String, String)>> {
        let _ = self.balance.kill();
        let _ = self.balance.wait();
        self.drive.take().map(report)
    }
}

/// `tether run --config rig-config/rig-can.toml` on the angle series, on
/// [`RigCan`]. Returns the run's output, its log and the closing report of
/// a drive process of its own.
fn run_rig_can(
    name: &str,
    drive_process: DriveProcess,
    rate_hz: u32,
) -> (
    std::process::Output,
    std::path::PathBuf,
    Option<Vec<(String, String)>>,
) {
    let rig = RigCan::start(name, drive_process, rate_hz);
    let protocol_path = rig.dir.join("angle-series.toml");
    std::fs::write(
        &protocol_path,
        include_str!("../rig-config/protocols/angle-series.toml"),
    )
    .unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--name",
            "run",
            "--rig",
            name,
            "--time-scale",
            "0.01",
        ])
        .args(["--stream-watchdog-ms", "3000"])
        .arg("--protocol")
        .arg(&protocol_path)
        .arg("--config")
        .arg(&rig.config_path)
        .arg("--out-dir")
        .arg(&rig.dir)
        .output()
        .unwrap();
    println!("{}", String::from_utf8_lossy(&out.stdout));
    let log = rig.dir.join("run.mcap");
    (out, log, rig.finish())
}

/// `tether check` brings up a CiA 402 drive (issue 27, item 6): the
/// balance at rest, then the drive, enabled at start-up, moved 0.05 rad
/// out in pitch and back on its SYNCs, its reported following error held
/// to the bound and its position reaching the move's end and coming back;
/// left disabled. The same rig with a drive whose position loop barely
/// moves (`--servo-hz 0.05`) fails the platform, exit 12, naming the
/// drive's object (its following error, position or statusword).
#[test]
#[ignore = "needs vcan0 and the tether binary in the VM: run through tests/vcan/run.sh"]
fn tether_check_brings_up_a_cia402_drive_and_fails_one_that_does_not_follow() {
    for (name, extra, healthy) in [
        ("check-cia402", &[][..], true),
        ("check-cia402-slow", &["--servo-hz", "0.05"][..], false),
    ] {
        let rig = RigCan::start(name, DriveProcess::Own(extra), 1000);
        let out = Command::new(env!("CARGO_BIN_EXE_tether"))
            .args(["check", "--json", "--move-rad", "0.05", "--config"])
            .arg(&rig.config_path)
            .output()
            .unwrap();
        let drive = rig.finish().expect("the drive's report");
        let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
            panic!(
                "{name}: no JSON report ({e}):\n{}\n{}",
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            )
        });
        println!("{name}: {report:#}");
        let moved = &report["platform"]["moved"];
        let number = |v: &serde_json::Value| v.as_f64().unwrap_or_else(|| panic!("{name}: {v}"));
        assert_eq!(
            report["platform_left"]
                .as_str()
                .map(|t| t.starts_with("the drive is disabled")),
            Some(true),
            "{name}: {report:#}"
        );
        if healthy {
            assert_eq!(out.status.code(), Some(0), "{name}: {report:#}");
            assert!(number(&moved["compared"]) > 100.0, "{name}: {moved}");
            let from = number(&report["platform"]["pose"][0]);
            assert!((number(&moved["peak_pitch_rad"]) - (from + 0.05)).abs() < 0.02);
            assert!((number(&moved["end_pitch_rad"]) - from).abs() < 0.02);
            assert!(number(&moved["worst_rad"]) < 0.02, "{name}: {moved}");
            assert_eq!(field(&drive, "faults"), 0, "{drive:?}");
        } else {
            assert_eq!(
                out.status.code(),
                Some(tether_rig::cli::exit::ExitStatus::PlatformFault as i32),
                "{name}: {report:#}"
            );
            let failure = &report["failures"][0];
            assert_eq!(failure["device"], "platform", "{name}: {report:#}");
            let field = failure["field"].as_str().unwrap_or_default();
            assert!(
                ["0x60F4", "0x6064", "0x6041"]
                    .iter()
                    .any(|object| field.contains(object)),
                "{name}: {report:#}"
            );
        }
    }
}

/// The CiA 402 drive selected by a rig config, end to end: class 1, the
/// angle series rehearsed. The drive is brought up from the config,
/// follows every segment's angle, misses no SYNC, and the run's log has
/// every sample and segment.
#[test]
#[ignore = "needs vcan0 and the tether binary in the VM: run through tests/vcan/run.sh"]
fn a_rig_config_with_a_cia402_drive_runs_the_angle_series_on_vcan() {
    use tether_rig::log::schema as pb;
    use tether_rig::log::{read_log, topics};
    let (out, log_path, report) = run_rig_can("cia402-series", DriveProcess::Own(&[]), 1000);
    let report = report.unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("vcan0 (CiA 402 pitch drive, node 5)") && !stdout.contains("FAULT"),
        "{stdout}"
    );
    assert!(stdout.contains("platform: enabled through"), "{stdout}");
    // The drive heard every SYNC the master sent and applied its targets.
    assert_eq!(field(&report, "missed"), 0, "{report:?}");
    assert!(field(&report, "syncs") > 5_000, "{report:?}");

    let log = read_log(&log_path).unwrap();
    let raw: Vec<pb::RawSample> = log.decode_all(topics::RAW).unwrap();
    let first = raw[0].sequence;
    for (k, r) in raw.iter().enumerate() {
        assert_eq!(
            (r.sample, r.sequence, r.filled),
            (k as u64, first + k as u64, false),
            "sample {k}"
        );
    }
    let protocol = tether_rig::control::Protocol::parse(
        include_str!("../rig-config/protocols/angle-series.toml"),
        std::path::Path::new("angle-series.toml"),
    )
    .unwrap();
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    let segments = events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::Segment as i32)
        .count();
    assert_eq!(segments, 2 * protocol.segments.len());
    // The commands the drive was given ended each segment at its angle.
    let commands: Vec<pb::PlatformCommand> = log.decode_all(topics::COMMAND).unwrap();
    let last = commands.last().unwrap();
    assert!((last.pitch_rad - protocol.segments.last().unwrap().alpha).abs() < 0.02);
    let start = log
        .metadata
        .get("platform_start")
        .expect("the drive's start-up notes are in the log");
    assert!(start.values().any(|n| n.contains("bus load")), "{start:?}");
    // The run disabled the drive at its end, each transition observed,
    // and the log says so.
    let finish = log
        .meta("platform_finish", "note")
        .expect("how the run left the drive is in the log");
    assert_eq!(
        finish,
        "the drive is disabled through [OperationEnabled, SwitchedOn, ReadyToSwitchOn, \
         SwitchOnDisabled], and pre-operational"
    );
}

/// Acceptance 2 through `tether run`: the drive faults (EMCY 0x4310, excess
/// temperature) at its SYNC 3000; the run stops on it within a cycle, and
/// the EMCY, decoded, is in the run's output and its log.
#[test]
#[ignore = "needs vcan0 and the tether binary in the VM: run through tests/vcan/run.sh"]
fn a_drive_fault_during_a_run_stops_it_with_the_emcy_decoded_in_the_log() {
    let (out, log_path, report) = run_rig_can(
        "cia402-fault",
        DriveProcess::Own(&["--fault", "3000:0x4310"]),
        1000,
    );
    let report = report.unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert_eq!(
        out.status.code(),
        Some(tether_rig::cli::exit::ExitStatus::PlatformFault as i32),
        "{stdout}"
    );
    assert!(
        stdout.contains("PLATFORM FAULT (code 0x4310: EMCY 0x4310")
            && stdout.contains("STOPPED ON A FAULT"),
        "{stdout}"
    );
    assert_eq!(field(&report, "faults"), 1, "{report:?}");
    let log = tether_rig::log::read_log(&log_path).unwrap();
    let fault = log
        .metadata
        .get("platform_fault")
        .expect("the decoded fault is in the log");
    let text = &fault["text"];
    assert!(
        text.contains("EMCY 0x4310") && text.contains("temperature"),
        "{text}"
    );
    // "... (at SYNC n, the drive had answered m)": the master latched the
    // stop within a cycle of the drive's SYNC 3000 (counted alike from NMT
    // start), besides SYNCs the drive had not yet answered; on one emulated
    // CPU the drive's process is at times not run for a few cycles (one CI
    // run latched at 3005, the drive 5 behind).
    let numbers: Vec<u64> = text
        .rsplit("(at SYNC ")
        .next()
        .map(|t| {
            t.split(|c: char| !c.is_ascii_digit())
                .filter_map(|n| n.parse().ok())
                .collect()
        })
        .unwrap_or_default();
    let [at_sync, answered] = numbers[..] else {
        panic!("{text}")
    };
    let drives_share = at_sync - answered.max(3000);
    assert!(
        at_sync >= 3000 && at_sync - 3000 <= 1 + drives_share,
        "latched {} cycles after the fault, {drives_share} of them the drive's: {text}",
        at_sync.saturating_sub(3000)
    );
    println!("platform_fault: {fault:?}");
    // The run's end left the fault for the operator, not reset.
    let finish = log.meta("platform_finish", "note").unwrap_or_default();
    assert!(
        finish.starts_with("the drive is left in fault, and pre-operational: EMCY 0x4310"),
        "{finish}"
    );
}

/// The stage shared: `tether mock-balance --cia402-node 5` serves the
/// balance and, on the same bus, a drive whose position loop is the
/// balance's own pitch stage, so the insect feels what the drive does.
/// Over the angle series the host's model of that stage (the drive's
/// servo, each SYNC's target in force from the first sample after the
/// SYNC, placed on the device's sample clock) is held against the
/// position the drive reports at each SYNC.
#[test]
#[ignore = "needs vcan0 and the tether binary in the VM: run through tests/vcan/run.sh"]
fn the_host_models_the_stage_of_a_drive_that_carries_the_balance() {
    // (Before the shared drive took its frames on the balance's sample
    // thread, a VM stall of one thread or the other put tens of
    // milliseconds of SYNCs on one sample: the stage jumped, its inertial
    // load saturated My, and 4 runs in 10 on two emulated CPUs stopped on
    // that sensor fault in their first seconds.)
    let (out, log, _) = run_rig_can("cia402-shared", DriveProcess::SharedStage, 1000);
    let stdout = common::succeeded(&out);
    let faults = common::faults_in_log(&log);
    assert!(faults.is_empty(), "{faults:?}\n{stdout}");
    // A mock that cannot keep its rate (one emulated CPU at 2 kHz) leaves
    // the host's clock of it ahead, and no model of the SYNCs holds. The
    // log's measured arrival rate, within the 1 % the summary allows
    // before it says BALANCE OFF ITS RATE.
    let arrivals_hz: f64 = tether_rig::log::read_log(&log)
        .unwrap()
        .meta("balance_rate", "arrival_rate_hz")
        .and_then(|v| v.parse().ok())
        .expect("the log's balance_rate.arrival_rate_hz");
    assert!(
        (arrivals_hz / 1000.0 - 1.0).abs() <= 0.01,
        "the VM did not keep the balance's rate ({arrivals_hz} Hz): give it two CPUs (TETHER_VCAN_SMP=2)\n{stdout}"
    );
    let (frames, worst_mrad, beyond) = common::stage_model_in_log(&log);
    // The model is the stage to the encoder's count wherever the host
    // placed the SYNC on the sample the drive applied it at; a sample off
    // (a SYNC that reached the drive just after the host's estimate of
    // the sample) it differs by a sample's motion, and a VM stall of a
    // few milliseconds mid-move by that much motion: 1.3-6.9 mrad at
    // worst over ten runs on two emulated CPUs since the drive takes its
    // frames on the sample thread (2.2-26 mrad before, when it took them
    // on a thread of its own, in wall time). A wrong model is far worse: a ramp
    // started from the last target instead of where the drive stood, or
    // SYNCs placed on a clock that ran ahead of the device, gave 100-244
    // mrad (the full 14 degrees of the series). 50 mrad parts the two.
    // (At 2 kHz, two samples a cycle, the ramp cut short by a SYNC is
    // unit-tested in run.rs against the drive's code; in the VM one CI
    // run gave 31 mrad there, with 6 111 commands superseded in their
    // batches: the CSP command path's open item, so this runs at 1 kHz.)
    assert!(frames > 1_000.0, "{stdout}");
    assert!(worst_mrad < 50.0, "{stdout}");
    println!("{beyond} of {frames} frames beyond 0.01 mrad");
}

/// The kernel's own count of frames a full receive queue dropped
/// (`SO_RXQ_OVFL`), against the frames sent: what a reader that does not
/// read keeps is the first frames, in order, and the rest are counted,
/// told with the first frame queued after them.
#[test]
#[ignore = "needs vcan0 and the tether binary in the VM: run through tests/vcan/run.sh"]
fn a_socket_that_overflows_counts_every_frame_it_dropped() {
    use tether_rig::canopen::bus::CanBus;
    use tether_rig::canopen::cia301::CanFrame;
    let mut reader = SocketCanBus::open(INTERFACE).expect("open vcan0");
    reader.set_receive_buffer(4096).unwrap();
    let mut writer = SocketCanBus::open(INTERFACE).expect("open vcan0");
    const SENT: u32 = 2000;
    for k in 0..SENT {
        writer
            .send(&CanFrame::new(0x321, &k.to_le_bytes()).unwrap())
            .unwrap();
    }
    let mut received = Vec::new();
    while let Some(frame) = reader.recv(std::time::Duration::from_millis(50)).unwrap() {
        if frame.id == 0x321 {
            let d = frame.data();
            received.push(u32::from_le_bytes([d[0], d[1], d[2], d[3]]));
        }
    }
    // The kernel stamps each frame with the drops before it was queued:
    // the frames that filled the queue say 0, and the next to get in
    // carries the count.
    assert_eq!(reader.frames_dropped(), 0);
    writer.send(&CanFrame::new(0x322, &[]).unwrap()).unwrap();
    let after = reader.recv(std::time::Duration::from_millis(500)).unwrap();
    assert_eq!(after.map(|f| f.id), Some(0x322));
    let dropped = reader.frames_dropped();
    println!(
        "sent {SENT}, received {}, dropped {dropped}",
        received.len()
    );
    assert!(dropped > 0 && !received.is_empty());
    assert_eq!(received.len() as u64 + dropped, u64::from(SENT));
    assert!(received.iter().zip(0..).all(|(&r, k)| r == k));
}

/// The master's socket allocates nothing per frame, sending or receiving
/// (nix's control-message buffer, made per call, allocated once a frame):
/// 2,000 frames each way on vcan0, watched. The positive control shows
/// the counter live in this binary.
#[test]
#[ignore = "needs vcan0 in the VM: run through tests/vcan/run.sh"]
fn the_master_socket_allocates_nothing_per_frame() {
    use counting_alloc::allocations_in;
    use tether_rig::canopen::bus::CanBus;
    use tether_rig::canopen::cia301::CanFrame;
    let mut reader = SocketCanBus::open(INTERFACE).expect("open vcan0");
    let mut writer = SocketCanBus::open(INTERFACE).expect("open vcan0");
    let ((), control) = allocations_in(|| {
        std::hint::black_box(vec![0u8; 16]);
    });
    assert_eq!(control, 1, "the counter is live");
    const FRAMES: u32 = 2000;
    let (received, allocations) = allocations_in(|| {
        let mut received = 0u32;
        for k in 0..FRAMES {
            writer
                .send(&CanFrame::new(0x321, &k.to_le_bytes()).unwrap())
                .unwrap();
            match reader.recv(std::time::Duration::from_millis(100)) {
                Ok(Some(f)) if f.id == 0x321 && f.data() == k.to_le_bytes() => received += 1,
                _ => {}
            }
        }
        received
    });
    println!("{received} of {FRAMES} frames through vcan0, {allocations} allocations");
    assert_eq!(received, FRAMES);
    assert_eq!(allocations, 0);
}
