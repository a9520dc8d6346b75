//! What the end-to-end tests share.

/// A rig name of this test's own: runs in parallel must not share one
/// (a second run on a rig refuses to start).
pub fn unique_rig() -> String {
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("test-{}-{n}", std::process::id())
}

/// One lockstep pair (host and mock balance) at a time within a test
/// binary: the mock is not real-time, and several pairs on two cores
/// starve each other's mock past its timeouts.
#[allow(dead_code)]
pub fn one_mock_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// `tether replay` on a log: it must rebuild the run from the log alone
/// and find every state and command identical. Returns its report.
#[allow(dead_code)]
pub fn replay_report(log: &std::path::Path) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("replay")
        .arg(log)
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success() && report.contains(" 0 mismatches"),
        "{report}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    report
}

/// How fast a run reacted to a fault that began after sample `onset`:
/// the first fault event's sample, and the wall time from the host's
/// receipt of `onset` to the loop's raising of the event, ms. Printed, so
/// the fault matrix's timings are on record in the test output.
#[allow(dead_code)]
pub fn reaction(log: &std::path::Path, onset: u64) -> (u64, f64) {
    use tether_rig::log::schema as pb;
    use tether_rig::log::{read_log, topics};
    let contents = read_log(log).unwrap();
    let raw: Vec<pb::RawSample> = contents.decode_all(topics::RAW).unwrap();
    let events: Vec<pb::Event> = contents.decode_all(topics::EVENTS).unwrap();
    let fault = events
        .iter()
        .find(|e| e.kind == pb::event::Kind::Fault as i32)
        .expect("no fault event in the log");
    let received = raw
        .iter()
        .find(|r| r.sample == onset)
        .expect("the onset sample is not in the log")
        .host_receive_ns;
    let wall_ms = fault.host_ns.saturating_sub(received) as f64 / 1e6;
    println!(
        "{}: {:?} detected at sample {} ({} after the onset at {onset}), {wall_ms:.2} ms of wall time after the host received sample {onset}",
        log.display(),
        fault.text,
        fault.sample,
        fault.sample.saturating_sub(onset)
    );
    (fault.sample, wall_ms)
}
