//! A second implementation of the firmware side, in Python and written
//! from `firmware-proto/WIRE-FORMAT.md` alone (`tests/firmware-py/`),
//! against tether's real drivers over real ptys: it must match every test
//! vector, stream a balance the host decodes with no gap, and keep the
//! platform's lifecycle and latch as the spec states them. The host's own
//! lifecycle then flies it end to end.

use crate::common;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use firmware_proto::latch::SetpointLatch;
use firmware_proto::{BalanceCommand, DriveState, Message, PlatformCommand};
use tether_rig::balance::{BalanceSource, SerialBalance};
use tether_rig::control::{FlightDetector, FlightDetectorConfig, PlatformCommand as Command_};
use tether_rig::platform::{Platform, PlatformStatus, SerialPlatform};

const FIRMWARE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/firmware-py/firmware.py");
const VECTORS: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/firmware-proto/test-vectors.txt"
);
const RATE: u32 = 2000;

/// A directory of the test's own, removed with everything in it.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        let dir = common::fresh_dir(&format!("pyfw-{name}"));
        Self(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The Python firmware serving, killed when dropped.
struct Firmware {
    child: Child,
    balance: String,
    platform: String,
}

impl Drop for Firmware {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(args: &[&str]) -> Firmware {
    let mut child = Command::new("python3")
        .args([FIRMWARE, "serve", "--rate", &RATE.to_string()])
        .args(args)
        .stdout(Stdio::piped())
        .spawn()
        .expect("python3 runs tests/firmware-py/firmware.py");
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut path = |device: &str| {
        let line = lines
            .next()
            .expect("the firmware announces its ptys")
            .unwrap();
        line.strip_prefix(&format!("{device} "))
            .unwrap_or_else(|| panic!("{line:?}"))
            .to_owned()
    };
    let balance = path("balance");
    let platform = path("platform");
    Firmware {
        child,
        balance,
        platform,
    }
}

fn check_vectors(path: &Path) -> std::process::ExitStatus {
    Command::new("python3")
        .args([FIRMWARE, "check"])
        .arg(path)
        .stdout(Stdio::null())
        .status()
        .expect("python3 runs the vector check")
}

/// Every frame, CAN form, stream and latch scenario of test-vectors.txt,
/// reproduced by the Python implementation; and the check fails on a
/// vector changed by one value, so it is not one that cannot fail.
#[test]
fn the_python_firmware_reproduces_every_test_vector() {
    assert!(check_vectors(Path::new(VECTORS)).success());
    let dir = TempDir::new("vectors");
    let vectors = std::fs::read_to_string(VECTORS).unwrap();
    let edits = [
        // A latch outcome, a stream's expected error, a frame's CRC byte.
        ("tick 113 -> 0.099999994", "tick 113 -> 0.1"),
        (
            r#"yields: [{"error":"TooShort"}]"#,
            r#"yields: [{"error":"Crc"}]"#,
        ),
        ("frame: 08 03 05 02", "frame: 08 03 05 03"),
    ];
    for (from, to) in edits {
        assert!(vectors.contains(from), "{from}");
        let changed = dir.0.join("changed.txt");
        std::fs::write(&changed, vectors.replacen(from, to, 1)).unwrap();
        assert!(!check_vectors(&changed).success(), "{from} -> {to}");
    }
}

/// The Python balance at 2 kHz through tether's serial driver: its
/// identity as served, 4000 samples in order with no gap, no rejected
/// frame and no duplicate, and a Z the flight detector calls flying.
#[test]
fn the_python_balance_streams_to_tethers_driver_with_no_gap() {
    let firmware = serve(&["--duration", "30"]);
    let mut balance = SerialBalance::open(&firmware.balance, 3_000_000).unwrap();
    balance
        .send(&Message::BalanceCommand(BalanceCommand::RequestIdentity))
        .unwrap();
    balance
        .send(&Message::BalanceCommand(BalanceCommand::StartStream))
        .unwrap();
    let mut detector = FlightDetector::new(FlightDetectorConfig::default(), RATE);
    let mut sequences = Vec::new();
    let mut flying = false;
    let deadline = Instant::now() + Duration::from_secs(20);
    while sequences.len() < 4000 && Instant::now() < deadline {
        balance
            .poll(Duration::from_millis(50), &mut |s, _| {
                sequences.push(s.sample.sequence);
                flying = detector.update(f64::from(s.sample.counts[2]) / 2e7).flying;
            })
            .unwrap();
    }
    assert!(sequences.len() >= 4000, "{} samples", sequences.len());
    assert!(sequences.windows(2).all(|w| w[1] == w[0] + 1));
    assert_eq!(
        sequences[0], 0,
        "the stream starts at the firmware's sample 0"
    );
    let stats = balance.stats();
    assert_eq!(
        (
            stats.missing_samples,
            stats.rejected_frames(),
            stats.duplicates
        ),
        (0, 0, 0)
    );
    let identity = balance.identity().expect("the balance answered");
    assert_eq!(
        (identity.protocol_version, identity.sample_rate_hz),
        (firmware_proto::PROTOCOL_VERSION, RATE)
    );
    assert_eq!(identity.counts_per_unit, [2e7, 2e7, 2e7, 1e9, 1e9, 1e9]);
    assert!(flying, "a 15 mN, 20 Hz wing beat in Z is flight");
}

/// Polls until `done` holds of the platform's status, or panics naming
/// `what` after `seconds`.
fn until(
    platform: &mut SerialPlatform,
    balance: &mut SerialBalance,
    seconds: f64,
    what: &str,
    mut done: impl FnMut(&PlatformStatus) -> bool,
) -> PlatformStatus {
    let deadline = Instant::now() + Duration::from_secs_f64(seconds);
    loop {
        balance
            .poll(Duration::from_millis(5), &mut |_, _| {})
            .unwrap();
        let status = *platform.poll().unwrap();
        if done(&status) {
            return status;
        }
        assert!(
            Instant::now() < deadline,
            "no {what} within {seconds} s: {status:?}"
        );
    }
}

fn state(status: &PlatformStatus) -> Option<DriveState> {
    status.heartbeat.map(|h| h.state)
}

fn pitch_command(pitch: f64) -> Command_ {
    Command_ {
        pose: tether_rig::stages::PlatformPose {
            pitch,
            surge: 0.0,
            heave: 0.0,
        },
        tunnel_speed: 3.0,
        horizon_theta: 0.0,
    }
}

/// The Python platform through tether's serial platform driver, one
/// lifecycle at driver level: its identity (the latch of 1000 ticks it was
/// configured with), Disabled at power-up with the start pose in its
/// feedback, setpoints ignored while Disabled, then Enabled: a ramp of
/// setpoints, one per balance sample, whose feedback equals
/// firmware_proto::latch's model of what was sent (an ideal stage); a
/// quick stop to rest; Disable; an injected fault, which Enable does not
/// leave and FaultReset does.
#[test]
fn the_python_platform_keeps_the_lifecycle_and_the_latch() {
    // 0.5 s at 2 kHz: the Python process and this test share a loaded
    // machine, and a setpoint later than its latch is dropped (as it must be).
    const LATCH: u32 = 1000;
    let dir = TempDir::new("platform");
    let events = dir.0.join("events.jsonl");
    let firmware = serve(&[
        "--duration",
        "60",
        "--latch",
        &LATCH.to_string(),
        "--start-pitch",
        "0.1",
        "--events",
        events.to_str().unwrap(),
    ]);
    let mut balance = SerialBalance::open(&firmware.balance, 3_000_000).unwrap();
    let mut platform = SerialPlatform::open(&firmware.platform, 3_000_000).unwrap();
    balance
        .send(&Message::BalanceCommand(BalanceCommand::StartStream))
        .unwrap();
    platform.control(PlatformCommand::RequestIdentity).unwrap();
    let status = until(&mut platform, &mut balance, 5.0, "identity", |s| {
        s.identity.is_some() && s.feedback.is_some() && s.heartbeat.is_some()
    });
    let identity = status.identity.unwrap();
    assert_eq!(
        (
            identity.protocol_version,
            identity.sample_rate_hz,
            identity.latch_ticks
        ),
        (firmware_proto::PROTOCOL_VERSION, RATE, LATCH)
    );
    assert_eq!(state(&status), Some(DriveState::Disabled));
    assert_eq!(status.feedback.unwrap().position, [0.1, 0.0, 0.0]);

    // Disabled: a setpoint far away is ignored, for longer than its latch.
    let mut last = 0;
    balance
        .poll(Duration::from_millis(50), &mut |s, _| {
            last = s.sample.sequence
        })
        .unwrap();
    platform.command(last, &pitch_command(0.5)).unwrap();
    let wait_until = last + 2 * LATCH;
    let status = until(
        &mut platform,
        &mut balance,
        5.0,
        "feedback past the latch",
        |s| s.feedback.is_some_and(|f| f.sequence > wait_until),
    );
    assert_eq!(status.feedback.unwrap().position[0], 0.1);

    platform.control(PlatformCommand::Enable).unwrap();
    until(&mut platform, &mut balance, 2.0, "Enabled", |s| {
        state(s) == Some(DriveState::Enabled)
    });
    // The ramp, one setpoint per sample as it comes; the model is the
    // latch fed what was sent, each in time.
    let start = tether_rig::platform::as_sent(&pitch_command(0.1)).0;
    let mut model = SetpointLatch::new(
        LATCH,
        firmware_proto::latch::LineRule::platform(LATCH, RATE),
        firmware_proto::latch::StageSetpoint {
            position: start,
            tunnel_m_per_s: 0.0,
        },
    );
    let mut sent = Vec::new();
    let mut compared = 0;
    let mut mismatched = Vec::new();
    let mut first = None;
    let mut checked_up_to = 0;
    let deadline = Instant::now() + Duration::from_secs(20);
    while compared < 100 && Instant::now() < deadline {
        let mut samples = Vec::new();
        balance
            .poll(Duration::from_millis(5), &mut |s, _| {
                samples.push(s.sample.sequence)
            })
            .unwrap();
        for q in samples {
            let first = *first.get_or_insert(q);
            let pitch = 0.1 + 1e-4 * f64::from(q - first);
            platform.command(q, &pitch_command(pitch)).unwrap();
            sent.push((q, tether_rig::platform::as_sent(&pitch_command(pitch)).0));
        }
        let Some(feedback) = platform.poll().unwrap().feedback else {
            continue;
        };
        let Some(first) = first else { continue };
        if feedback.sequence <= checked_up_to || feedback.sequence < first + LATCH + 2 {
            continue;
        }
        checked_up_to = feedback.sequence;
        for (q, position) in sent.drain(..) {
            model.receive(
                q,
                firmware_proto::latch::StageSetpoint {
                    position,
                    tunnel_m_per_s: 0.0,
                },
            );
        }
        let expected = model.tick(feedback.sequence).position;
        compared += 1;
        if expected != feedback.position {
            mismatched.push((feedback.sequence, expected, feedback.position));
        }
    }
    assert!(compared >= 100, "{compared} feedback frames compared");
    assert_eq!(mismatched, vec![], "feedback against the latch's model");

    platform.control(PlatformCommand::QuickStop).unwrap();
    until(
        &mut platform,
        &mut balance,
        2.0,
        "QuickStopActive at rest",
        |s| {
            state(s) == Some(DriveState::QuickStopActive)
                && s.feedback.is_some_and(|f| f.velocity == [0.0; 3])
        },
    );
    platform.control(PlatformCommand::Disable).unwrap();
    until(&mut platform, &mut balance, 2.0, "Disabled", |s| {
        state(s) == Some(DriveState::Disabled)
    });

    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(firmware.child.id() as i32),
        nix::sys::signal::Signal::SIGUSR1,
    )
    .unwrap();
    let status = until(&mut platform, &mut balance, 2.0, "Fault", |s| {
        state(s) == Some(DriveState::Fault)
    });
    assert_eq!(status.heartbeat.unwrap().fault_code, 0x5441);
    platform.control(PlatformCommand::Enable).unwrap();
    // Five heartbeats after the Enable: still in Fault.
    let counter = status.heartbeat.unwrap().counter;
    let status = until(&mut platform, &mut balance, 2.0, "5 heartbeats", |s| {
        s.heartbeat
            .is_some_and(|h| h.counter.wrapping_sub(counter) >= 5)
    });
    assert_eq!(state(&status), Some(DriveState::Fault));
    platform.control(PlatformCommand::FaultReset).unwrap();
    until(
        &mut platform,
        &mut balance,
        2.0,
        "Disabled after FaultReset",
        |s| state(s) == Some(DriveState::Disabled),
    );
    // The firmware's own record: every command in order, with its states.
    let log: Vec<serde_json::Value> = std::fs::read_to_string(&events)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let steps: Vec<(String, String)> = log
        .iter()
        .map(|e| {
            (
                e.get("command")
                    .map_or("fault".into(), |c| c.as_str().unwrap().to_owned()),
                e["state"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    let expected = [
        ("RequestIdentity", "Disabled"),
        ("Enable", "Enabled"),
        ("QuickStop", "QuickStopActive"),
        ("Disable", "Disabled"),
        ("fault", "Fault"),
        ("Enable", "Fault"),
        ("FaultReset", "Disabled"),
    ]
    .map(|(c, s)| (c.to_owned(), s.to_owned()));
    assert_eq!(steps, expected);
}

/// The rig config of rig-config/rig-serial.toml pointed at the Python
/// firmware's ptys, at its rate and latch, the identity calibration, and
/// its stage: ideal (left on the reference rig's "realistic" servo, the
/// host's model of the stage lags the Python one by 90 mrad in a trial's
/// first 20 ms, and the run stops as PLATFORM FAULT, as it must).
fn rig_config(dir: &Path, firmware: &Firmware) -> PathBuf {
    let shipped = include_str!("../rig-config/rig-serial.toml");
    assert!(shipped.contains("\nstages = \"realistic\"\n"));
    let text = shipped
        .replacen("/dev/ttyUSB0", &firmware.balance, 1)
        .replacen("/dev/ttyUSB1", &firmware.platform, 1)
        .replacen(
            "sample_rate_hz = 10000",
            &format!("sample_rate_hz = {RATE}"),
            1,
        )
        .replacen("\nstages = \"realistic\"\n", "\nstages = \"ideal\"\n", 1);
    // This balance stores no matrix: the identity calibration.
    let matrix_at = text.find("matrix = [").unwrap();
    let matrix_end = matrix_at + text[matrix_at..].find("\n]\n").unwrap() + 3;
    let text = format!("{}{}", &text[..matrix_at], &text[matrix_end..]);
    let path = dir.join("rig-python.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// End to end: `tether run` identifies the Python devices, enables the
/// platform, moves it to trim from where it stood (pitch 0, by its own
/// feedback), flies at least one trial and disables it; by the
/// firmware's record of the commands it took, and the run's log.
#[test]
fn tether_run_enables_moves_to_trim_flies_and_disables_the_python_platform() {
    let dir = TempDir::new("run");
    let events = dir.0.join("events.jsonl");
    let firmware = serve(&["--duration", "60", "--events", events.to_str().unwrap()]);
    let config = rig_config(&dir.0, &firmware);
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--rig",
            "pyfw-run",
            "--duration",
            "5",
            "--name",
            "run",
        ])
        .arg("--out-dir")
        .arg(&dir.0)
        .arg("--config")
        .arg(&config)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let log = std::fs::read_to_string(&events).unwrap();
    let commands: Vec<(u64, String)> = log
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|e| Some((e["tick"].as_u64()?, e["command"].as_str()?.to_owned())))
        .collect();
    let names: Vec<&str> = commands.iter().map(|(_, c)| c.as_str()).collect();
    assert_eq!(names, ["RequestIdentity", "Enable", "Disable"]);

    let run = tether_rig::log::read_log(&dir.0.join("run.mcap")).unwrap();
    let moved = &run.metadata["trim_move"];
    let field = |key: &str| moved[key].parse::<f64>().unwrap();
    // The stage stood at the firmware's --start-pitch, 0, and the move to
    // trim took time: a slow move, not a step.
    assert_eq!(field("from_pitch_rad"), 0.0, "{moved:?}");
    assert!(field("duration_s") > 0.5, "{moved:?}");
    let enabled_at = commands[1].0;
    let flight_from = field("flight_from_sequence") as u64;
    assert!(enabled_at <= field("first_sequence") as u64, "{moved:?}");
    let starts: Vec<u64> = run
        .decode_all::<tether_rig::log::schema::Event>(tether_rig::log::topics::EVENTS)
        .unwrap()
        .iter()
        .filter(|e| e.kind == tether_rig::log::schema::event::Kind::TrialStart as i32)
        .map(|e| e.sample)
        .collect();
    assert!(!starts.is_empty(), "no trial flew");
    assert!(commands[2].0 > flight_from, "disabled before flight");
}

/// End to end: a platform Fault during the run: the host sends
/// QuickStop and exits non-zero.
#[test]
fn tether_run_quick_stops_a_faulted_python_platform_and_exits_non_zero() {
    let dir = TempDir::new("fault");
    let events = dir.0.join("events.jsonl");
    let firmware = serve(&[
        "--duration",
        "60",
        "--fault-after",
        "4",
        "--events",
        events.to_str().unwrap(),
    ]);
    let config = rig_config(&dir.0, &firmware);
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--rig",
            "pyfw-fault",
            "--duration",
            "20",
            "--out-dir",
        ])
        .arg(&dir.0)
        .arg("--config")
        .arg(&config)
        .output()
        .unwrap();
    // 12: the session stopped on a PLATFORM FAULT (docs/exit-codes.md).
    assert_eq!(
        out.status.code(),
        Some(12),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let log = std::fs::read_to_string(&events).unwrap();
    let after_fault: Vec<String> = log
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .skip_while(|e| e.get("fault").is_none())
        .filter_map(|e| e["command"].as_str().map(str::to_owned))
        .collect();
    // The quick stop, and nothing after it: in Fault the spec's table
    // ignores Disable, and clearing a fault (FaultReset) is the
    // operator's decision, not the host's.
    assert_eq!(after_fault, ["QuickStop"]);
}
