//! What the end-to-end tests share.

/// A rig name of this test's own: runs in parallel must not share one
/// (a second run on a rig refuses to start).
pub fn unique_rig() -> String {
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let n = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("test-{}-{n}", std::process::id())
}
