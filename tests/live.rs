//! Live state and operator commands over iceoryx2, between real
//! processes: `tether monitor` sees a running `tether run`, `tether ctl`
//! holds, resumes and stops it, and a run killed with `kill -9` leaves
//! nothing that blocks the next.

use crate::common;

use std::process::{Child, Command, Stdio};
use std::time::Duration;

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};

const SIM_IDEAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml");

fn start_run(rig: &str, dir: &std::path::Path) -> Child {
    start_run_named(rig, dir, "run")
}

/// A run named `name` (each a new recording: no run replaces one).
fn start_run_named(rig: &str, dir: &std::path::Path, name: &str) -> Child {
    Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--name",
            name,
            "--transport",
            "mock-serial",
            // Not a test of the watchdog: under a loaded CI the mock can be
            // starved past its 500 ms default.
            "--stream-watchdog-ms",
            "10000",
            "--config",
            SIM_IDEAL,
            "--trials",
            "100000",
            "--duration",
            "60",
            "--rig",
            rig,
            "--out-dir",
        ])
        .arg(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn tether(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

/// The sample a `tether ctl` command was applied before.
fn applied_at(report: &str) -> u64 {
    report
        .split("applied before sample ")
        .nth(1)
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or_else(|| panic!("{report}"))
}

#[test]
fn a_monitor_sees_the_run_and_ctl_holds_resumes_and_stops_it_even_after_a_kill_9() {
    let rig = format!("test-{}", std::process::id());
    let dir = common::fresh_dir("live");

    // A run killed with kill -9 leaves its shared memory behind.
    let mut killed = start_run_named(&rig, &dir, "killed");
    std::thread::sleep(Duration::from_secs(2));
    killed.kill().unwrap();
    killed.wait().unwrap();

    let run = start_run(&rig, &dir);
    std::thread::sleep(Duration::from_secs(2));
    let (ok, report) = tether(&[
        "monitor",
        "--rig",
        &rig,
        "--samples",
        "2000",
        "--seconds",
        "20",
    ]);
    assert!(ok, "{report}");
    let received: u64 = report
        .split("received ")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{report}"));
    assert!(received >= 2000, "{report}");
    assert!(report.contains("flying"), "{report}");

    let (ok, report) = tether(&["ctl", "--rig", &rig, "hold"]);
    assert!(ok, "{report}");
    let held = applied_at(&report);
    std::thread::sleep(Duration::from_millis(500));
    let (ok, report) = tether(&["ctl", "--rig", &rig, "resume"]);
    assert!(ok, "{report}");
    let resumed = applied_at(&report);
    let (ok, report) = tether(&["ctl", "--rig", &rig, "stop"]);
    assert!(ok, "{report}");
    let stopped = applied_at(&report);
    assert!(held < resumed && resumed <= stopped);

    let out = run.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(
        stdout.contains(&format!("held by the operator at sample {held}"))
            && stdout.contains("stopped by the operator"),
        "{stdout}"
    );
    // The log has the commands where they struck; no trial started while
    // held; and the run still replays bit for bit.
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    let operator: Vec<(u64, i64)> = events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::Operator as i32)
        .map(|e| (e.sample, e.code))
        .collect();
    assert_eq!(operator, [(held, 1), (resumed, 2), (stopped, 3)]);
    assert!(
        !events
            .iter()
            .any(|e| e.kind == pb::event::Kind::TrialStart as i32
                && (held..resumed).contains(&e.sample)),
        "a trial started while held"
    );
    let (ok, report) = tether(&["replay", dir.join("run.mcap").to_str().unwrap()]);
    assert!(ok && report.contains("0 mismatches"), "{report}");

    // Nobody listening: ctl says so instead of hanging.
    let (ok, report) = tether(&["ctl", "--rig", &rig, "stop"]);
    assert!(!ok && report.contains("no tether run"), "{report}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Two rigs on one host: a stop sent to one never reaches the other,
/// which flies on, seen by its own monitor, until stopped in turn.
#[test]
fn two_rigs_on_one_host_do_not_cross_talk() {
    let (a, b) = (
        format!("left-{}", std::process::id()),
        format!("right-{}", std::process::id()),
    );
    let dir_a = common::fresh_dir(&format!("live-{a}"));
    let dir_b = common::fresh_dir(&format!("live-{b}"));
    let run_a = start_run(&a, &dir_a);
    let run_b = start_run(&b, &dir_b);
    std::thread::sleep(Duration::from_secs(2));
    let (ok, report) = tether(&["ctl", "--rig", &a, "stop"]);
    assert!(ok, "{report}");
    let out_a = run_a.wait_with_output().unwrap();
    let run_a_said = String::from_utf8_lossy(&out_a.stdout);
    assert!(
        run_a_said.contains("stopped by the operator"),
        "{run_a_said}"
    );
    // B flies on, unstopped: its monitor still receives states.
    let (ok, report) = tether(&[
        "monitor",
        "--rig",
        &b,
        "--samples",
        "500",
        "--seconds",
        "10",
    ]);
    assert!(ok && report.contains("received"), "{report}");
    let (ok, report) = tether(&["ctl", "--rig", &b, "stop"]);
    let out_b = run_b.wait_with_output().unwrap();
    let run_b_said = String::from_utf8_lossy(&out_b.stdout);
    assert!(ok, "{report}\nrun B said:\n{run_b_said}");
    assert!(out_b.status.success());
    let stops = |dir: &std::path::Path| {
        let log = read_log(&dir.join("run.mcap")).unwrap();
        let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
        events
            .iter()
            .filter(|e| e.kind == pb::event::Kind::Operator as i32)
            .count()
    };
    // Each log holds exactly its own stop.
    assert_eq!((stops(&dir_a), stops(&dir_b)), (1, 1));
    let _ = std::fs::remove_dir_all(&dir_a);
    let _ = std::fs::remove_dir_all(&dir_b);
}

/// The main job's payload calibration, watched as it runs (the simulated
/// rig flies in real time): the monitor receives the session's mode as
/// calibrating, not running, and `tether ctl stop` ends it cleanly.
#[test]
fn a_monitor_sees_a_payload_calibration_as_calibrating() {
    use std::io::BufRead;
    use tether_rig::live::{LiveMonitor, MODE_CALIBRATING, mode_name};
    let rig = format!("calibrating-{}", std::process::id());
    let dir = common::fresh_dir("live-cal");
    let mut run = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["run", "--name", "cal", "--rig", &rig, "--out-dir"])
        .arg(&dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Its services exist once it says where it publishes.
    let mut lines = std::io::BufReader::new(run.stdout.take().unwrap()).lines();
    let announced = lines
        .by_ref()
        .map_while(Result::ok)
        .any(|l| l.starts_with("live: state on"));
    assert!(announced, "the run never published");
    let forward = std::thread::spawn(move || lines.map_while(Result::ok).collect::<Vec<_>>());
    let monitor = LiveMonitor::open(&rig).unwrap();
    let (mut states, mut events) = (Vec::new(), Vec::new());
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while states.len() < 10 && std::time::Instant::now() < deadline {
        monitor.poll(&mut states, &mut events);
        std::thread::sleep(Duration::from_millis(20));
    }
    let (ok, report) = tether(&["ctl", "--rig", &rig, "stop"]);
    assert!(ok, "{report}");
    let status = run.wait().unwrap();
    let said = forward.join().unwrap();
    assert!(status.success(), "{said:#?}");
    assert!(states.len() >= 10, "{} states", states.len());
    // sim.toml's insect rests for its first 8 s while the payload is
    // calibrated: every state seen in the first second is calibrating.
    let early: Vec<&str> = states
        .iter()
        .filter(|s| s.sample < 10_000)
        .map(|s| mode_name(s.mode))
        .collect();
    assert!(!early.is_empty(), "no state in the first second");
    assert!(
        states
            .iter()
            .filter(|s| s.sample < 10_000)
            .all(|s| s.mode == MODE_CALIBRATING),
        "{early:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A live view on an address that is not loopback, from the command line
/// or from the config's `[run.live]`, is served with a warning that its
/// server has no authentication; on loopback it is served without one.
#[test]
fn a_live_view_off_loopback_is_warned_of() {
    let dir = common::fresh_dir("live-warn");
    let base = std::fs::read_to_string(SIM_IDEAL).unwrap();
    let in_config = dir.join("rig.toml");
    std::fs::write(
        &in_config,
        format!("{base}\n[run.live]\naddress = \"0.0.0.0:0\"\n"),
    )
    .unwrap();
    let ideal = std::path::PathBuf::from(SIM_IDEAL);
    let cases: [(&str, &std::path::Path, &[&str], bool); 3] = [
        ("flag", &ideal, &["--live", "0.0.0.0:0"], true),
        ("config", &in_config, &[], true),
        ("loopback", &ideal, &["--live", "127.0.0.1:0"], false),
    ];
    for (name, config, extra, warned) in cases {
        let out = Command::new(env!("CARGO_BIN_EXE_tether"))
            .args(["run", "--as-fast-as-possible", "--name", name])
            .args(["--rig", &format!("warn-{name}-{}", std::process::id())])
            .args(["--trials", "1", "--trial-time", "0.2", "--config"])
            .arg(config)
            .args(extra)
            .arg("--out-dir")
            .arg(&dir)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{name}: {stdout}");
        assert_eq!(
            stdout.contains("is not loopback, and its server has no authentication"),
            warned,
            "{name}: {stdout}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A user who cannot reach the live services' shared memory is told it is
/// a permissions problem, naming the path, and the command exits non-zero
/// (iceoryx2 itself says only "InternalError"). The shared memory is made
/// by root first, as on a rig where the run is root's; then `tether
/// monitor` runs as the user nobody.
#[test]
#[ignore = "needs root, to run tether monitor as the user nobody (setpriv); .ci/run runs it"]
fn a_user_without_access_to_the_live_services_is_told_it_is_permissions() {
    let uid = Command::new("id").arg("-u").output().unwrap();
    assert_eq!(
        String::from_utf8_lossy(&uid.stdout).trim(),
        "0",
        "run as root"
    );
    let rig = format!("perm-{}", std::process::id());
    let (_, as_root) = tether(&["monitor", "--rig", &rig, "--seconds", "0.2"]);
    assert!(as_root.contains("received 0 states"), "{as_root}");
    let out = Command::new("setpriv")
        .args([
            "--reuid",
            "nobody",
            "--regid",
            "nogroup",
            "--clear-groups",
            "--",
        ])
        .arg(env!("CARGO_BIN_EXE_tether"))
        .args(["monitor", "--rig", &rig, "--seconds", "0.2"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(stderr.contains("a permissions problem"), "{stderr}");
    assert!(stderr.contains("cannot write /"), "{stderr}");
}
