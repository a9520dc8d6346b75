//! A run killed while it made its live services leaves a shared-memory
//! segment of 0 bytes, write-only, that iceoryx2 (0.10) waits on forever
//! when it cleans up after the dead node: CI once hung 17 minutes there.
//! The next run must start, and end, all the same.
//!
//! The remains are made as a kill at that instant leaves them: a real
//! `tether run` killed with SIGKILL, its services' dynamic segments then
//! cut to 0 bytes and made write-only, as iceoryx2 leaves them between
//! creating a segment and sizing it. A killed run can also leave a
//! service's static config locked (read-write), as iceoryx2 keeps it until
//! the service is made: the next run on that rig must not be refused.
//! (Its own binary: it watches every segment in /dev/shm, and every static
//! config, that appears while it runs.)

mod common;

use std::collections::BTreeSet;
use std::os::unix::fs::PermissionsExt;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, SystemTime};

const SIM_IDEAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml");

fn dynamic_segments() -> BTreeSet<PathBuf> {
    std::fs::read_dir("/dev/shm")
        .map(|entries| {
            entries
                .flatten()
                .map(|e| e.path())
                .filter(|p| {
                    let name = p.file_name().unwrap_or_default().to_string_lossy();
                    name.starts_with("iox2_") && name.ends_with(".dynamic")
                })
                .collect()
        })
        .unwrap_or_default()
}

fn static_configs() -> BTreeSet<PathBuf> {
    std::fs::read_dir(tether_rig::live::static_config_dir())
        .map(|entries| {
            entries
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == "service"))
                .collect()
        })
        .unwrap_or_default()
}

/// A real run on `rig`, killed with SIGKILL once its services exist: the
/// dynamic segments and the static configs it made.
fn killed_run(rig: &str, dir: &std::path::Path) -> (BTreeSet<PathBuf>, BTreeSet<PathBuf>) {
    let before = dynamic_segments();
    let configs_before = static_configs();
    let mut child = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["run", "--config", SIM_IDEAL, "--trials", "100000"])
        .args(["--duration", "60", "--rig", rig, "--name", rig])
        .arg("--out-dir")
        .arg(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // The run's services exist once their three dynamic segments are sized.
    let mut made = BTreeSet::new();
    for _ in 0..3000 {
        made = dynamic_segments()
            .difference(&before)
            .filter(|p| std::fs::metadata(p).is_ok_and(|m| m.len() > 0))
            .cloned()
            .collect();
        if made.len() >= 3 {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(made.len() >= 3, "the run made no live services: {made:?}");
    child.kill().unwrap();
    child.wait().unwrap();
    let configs = static_configs()
        .difference(&configs_before)
        .cloned()
        .collect();
    (made, configs)
}

/// A real run on `rig` killed with SIGKILL once its services exist, its
/// dynamic segments then left as a kill between creating and sizing them
/// leaves them.
fn remains_of_a_killed_run(rig: &str, dir: &std::path::Path) -> BTreeSet<PathBuf> {
    let (made, _) = killed_run(rig, dir);
    let long_ago = SystemTime::now() - Duration::from_secs(10);
    for path in &made {
        let file = std::fs::OpenOptions::new().write(true).open(path).unwrap();
        file.set_len(0).unwrap();
        file.set_modified(long_ago).unwrap();
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o200)).unwrap();
    }
    made
}

/// One test at a time: each takes every segment and static config that
/// appears while its run starts for that run's, so another test's
/// services made meanwhile would be taken, and damaged, too.
fn alone() -> std::sync::MutexGuard<'static, ()> {
    static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());
    TURN.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

fn within_two_minutes<T>(what: &str, finished: &std::sync::mpsc::Receiver<T>) -> T {
    finished
        .recv_timeout(Duration::from_secs(120))
        .unwrap_or_else(|_| panic!("{what} hung on a killed run's remains"))
}

#[test]
fn a_run_killed_while_it_made_its_services_hangs_neither_the_next_start_nor_an_end() {
    let _turn = alone();
    let dir = common::fresh_dir("live-remains");
    let rig = format!("remains-{}", std::process::id());
    let made = remains_of_a_killed_run(&rig, &dir);
    // The next run on the rig, on a thread of its own (a hang is a
    // failure, not a wait): it checks the rig is free and publishes; told
    // to, it ends.
    let (started, start_seen) = std::sync::mpsc::channel();
    let (end, end_told) = std::sync::mpsc::channel::<()>();
    let (ended, end_seen) = std::sync::mpsc::channel();
    let next_rig = rig.clone();
    std::thread::spawn(move || {
        let in_use = tether_rig::live::rig_in_use(&next_rig).unwrap();
        let tap = tether_rig::live::LiveTap::new(&next_rig).unwrap();
        let _ = started.send(in_use);
        let _ = end_told.recv();
        drop(tap);
        let _ = ended.send(());
    });
    let in_use = within_two_minutes("the next run's start", &start_seen);
    assert!(!in_use, "the killed run is taken for a live one");
    let left: Vec<_> = made.iter().filter(|p| p.exists()).collect();
    assert!(left.is_empty(), "the remains are still there: {left:?}");

    // While it flies, a run on another rig is killed; then it ends.
    let other = format!("remains-other-{}", std::process::id());
    let made = remains_of_a_killed_run(&other, &dir);
    end.send(()).unwrap();
    within_two_minutes("a run's end", &end_seen);
    // The next start removes them.
    let (swept, sweep_seen) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = swept.send(tether_rig::live::remove_dead_nodes());
    });
    within_two_minutes("the sweep", &sweep_seen);
    let left: Vec<_> = made.iter().filter(|p| p.exists()).collect();
    assert!(left.is_empty(), "the remains are still there: {left:?}");
}

/// A killed run's static configs left locked (read-write, as iceoryx2
/// keeps one until its service is made) refused every later run on that
/// rig with `HangsInCreation`: 22 such files were found here, from test
/// runs whose pid (and so rig name) came round again. The next run on
/// the rig starts and publishes, and the locked files are gone.
#[test]
fn a_service_left_locked_by_a_killed_run_does_not_refuse_the_next_run_on_its_rig() {
    let _turn = alone();
    let dir = common::fresh_dir("live-locked");
    let rig = format!("locked-{}", std::process::id());
    let (_, configs) = killed_run(&rig, &dir);
    assert!(
        configs.len() >= 3,
        "the run made no static configs: {configs:?}"
    );
    let long_ago = SystemTime::now() - Duration::from_secs(10);
    for path in &configs {
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600)).unwrap();
        let file = std::fs::OpenOptions::new().write(true).open(path).unwrap();
        file.set_modified(long_ago).unwrap();
    }
    let (started, start_seen) = std::sync::mpsc::channel();
    let next_rig = rig.clone();
    std::thread::spawn(move || {
        let start = tether_rig::live::rig_in_use(&next_rig).and_then(|in_use| {
            let tap = tether_rig::live::LiveTap::new(&next_rig)?;
            drop(tap);
            Ok(in_use)
        });
        let _ = started.send(start.map_err(|e| e.to_string()));
    });
    let start = within_two_minutes("the next run's start", &start_seen);
    assert_eq!(start, Ok(false), "the next run on the rig");
    let locked: Vec<_> = configs
        .iter()
        .filter(|p| std::fs::metadata(p).is_ok_and(|m| m.permissions().mode() & 0o777 == 0o600))
        .collect();
    assert!(locked.is_empty(), "still locked: {locked:?}");
}
