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
