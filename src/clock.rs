//! The host clock: `CLOCK_MONOTONIC` in nanoseconds. Every process on the
//! machine reads the same clock, so a mock balance in another process and
//! the controller agree on when a sample was taken and received.

use nix::time::{ClockId, clock_gettime};

/// Nanoseconds of `CLOCK_MONOTONIC`.
pub fn monotonic_ns() -> u64 {
    // CLOCK_MONOTONIC cannot fail on Linux; 0 would only make a latency
    // look large, never corrupt a sample.
    clock_gettime(ClockId::CLOCK_MONOTONIC)
        .map(|t| t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64)
        .unwrap_or(0)
}

/// Sleeps until `deadline_ns` of [`monotonic_ns`]; returns at once if it
/// has passed.
pub fn sleep_until_ns(deadline_ns: u64) {
    let now = monotonic_ns();
    if deadline_ns > now {
        std::thread::sleep(std::time::Duration::from_nanos(deadline_ns - now));
    }
}
