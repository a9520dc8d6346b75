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
