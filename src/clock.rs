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

/// Where a free-running device's sample clock is, as the host can place
/// it from when the device's samples arrive. The earliest arrivals bound
/// the link's delay from below: the host time of tick 0 is taken from the
/// earliest one seen, and allowed to creep later at [`Self::CREEP`] so that
/// a device clock running slow against the host's is followed too.
#[derive(Clone, Copy, Debug)]
pub struct SampleClock {
    period_ns: f64,
    /// Host time of tick 0, ns, and the host time it was last moved at.
    origin: Option<(f64, u64)>,
    /// The first and the last arrival, (sequence, host ns): how fast the
    /// device really makes samples. One that cannot keep its rate leaves
    /// this clock ahead of it, further than any creep follows.
    first: Option<(u64, u64)>,
    last: Option<(u64, u64)>,
}

impl SampleClock {
    /// How fast the origin may drift later, s/s: far above a crystal's
    /// 20–50 ppm, far below the link's jitter per sample.
    pub const CREEP: f64 = 200e-6;

    pub fn new(rate_hz: u32) -> Self {
        Self {
            period_ns: 1e9 / f64::from(rate_hz.max(1)),
            origin: None,
            first: None,
            last: None,
        }
    }

    /// The rate the samples came at from the first arrival to the last,
    /// Hz; `None` before two at least a second apart.
    pub fn arrival_rate_hz(&self) -> Option<f64> {
        let ((s0, t0), (s1, t1)) = (self.first?, self.last?);
        (t1 >= t0 + 1_000_000_000).then(|| (s1.saturating_sub(s0)) as f64 * 1e9 / (t1 - t0) as f64)
    }

    /// Sample `sequence` reached the host at `host_ns`.
    pub fn observe(&mut self, sequence: u64, host_ns: u64) {
        self.first.get_or_insert((sequence, host_ns));
        self.last = Some((sequence, host_ns));
        let implied = host_ns as f64 - sequence as f64 * self.period_ns;
        self.origin = Some(match self.origin {
            None => (implied, host_ns),
            Some((origin, since)) => {
                let crept = origin + Self::CREEP * host_ns.saturating_sub(since) as f64;
                (crept.min(implied), host_ns)
            }
        });
    }

    /// The device's tick at `host_ns` (fractional), at the earliest the
    /// arrivals allow; `None` before any sample came.
    pub fn tick_at(&self, host_ns: u64) -> Option<f64> {
        self.origin
            .map(|(origin, _)| (host_ns as f64 - origin) / self.period_ns)
    }
}

/// The rate a free-running device really makes samples at, from its
/// least-delayed arrivals: the one placed earliest (smallest host time
/// less sequence × period) in a window early in the run, against the same
/// in the latest whole window. A host stall or a burst delays arrivals
/// for a moment, never every arrival of a window, so neither reads as a
/// rate; a backlog at the start is left out with the first window.
#[derive(Clone, Copy, Debug)]
pub struct ArrivalRate {
    period_ns: f64,
    /// Host time of the first arrival.
    started: Option<u64>,
    /// The least-delayed arrival of the window after the first.
    anchor: Option<Arrival>,
    /// The least-delayed of the window under way, and its index.
    current: Option<(u64, Arrival)>,
    /// The least-delayed of the last whole window.
    latest: Option<Arrival>,
}

#[derive(Clone, Copy, Debug)]
struct Arrival {
    sequence: u64,
    host_ns: u64,
    /// Host time less sequence × period: smaller is less delayed.
    placed: f64,
}

impl ArrivalRate {
    /// The windows the least-delayed arrival is taken over.
    pub const WINDOW_NS: u64 = 500_000_000;

    pub fn new(rate_hz: u32) -> Self {
        Self {
            period_ns: 1e9 / f64::from(rate_hz.max(1)),
            started: None,
            anchor: None,
            current: None,
            latest: None,
        }
    }

    /// Sample `sequence` reached the host at `host_ns`.
    pub fn observe(&mut self, sequence: u64, host_ns: u64) {
        let started = *self.started.get_or_insert(host_ns);
        let window = host_ns.saturating_sub(started) / Self::WINDOW_NS;
        if window == 0 {
            return;
        }
        let arrival = Arrival {
            sequence,
            host_ns,
            placed: host_ns as f64 - sequence as f64 * self.period_ns,
        };
        match self.current {
            // An arrival stamped before the window's start (the clock read
            // out of order) counts in the window under way.
            Some((w, best)) if w >= window => {
                if arrival.placed < best.placed {
                    self.current = Some((w, arrival));
                }
            }
            previous => {
                if let Some((w, best)) = previous {
                    if w == 1 {
                        self.anchor = Some(best);
                    } else {
                        self.latest = Some(best);
                    }
                }
                self.current = Some((window, arrival));
            }
        }
    }

    /// The device's rate, Hz, and the host time it spans, s; `None`
    /// before two whole windows after the first.
    pub fn rate_hz(&self) -> Option<(f64, f64)> {
        let (from, to) = (self.anchor?, self.latest?);
        let span_ns = to.host_ns.saturating_sub(from.host_ns);
        (span_ns > 0).then(|| {
            (
                to.sequence.saturating_sub(from.sequence) as f64 * 1e9 / span_ns as f64,
                span_ns as f64 * 1e-9,
            )
        })
    }
}

/// The UTC calendar date and time of `unix_s` seconds since the epoch:
/// (year, month, day, hour, minute, second), proleptic Gregorian. Days
/// are counted in 400-year eras of 146 097 days, each year taken from
/// 1 March so the leap day falls last.
pub fn utc_date_time(unix_s: u64) -> (i64, u32, u32, u32, u32, u32) {
    let (days, of_day) = ((unix_s / 86_400) as i64, unix_s % 86_400);
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let day_of_era = z.rem_euclid(146_097);
    let year_of_era =
        (day_of_era - day_of_era / 1460 + day_of_era / 36_524 - day_of_era / 146_096) / 365;
    let day_of_year = day_of_era - (365 * year_of_era + year_of_era / 4 - year_of_era / 100);
    let month_from_march = (5 * day_of_year + 2) / 153;
    let day = (day_of_year - (153 * month_from_march + 2) / 5 + 1) as u32;
    let month = if month_from_march < 10 {
        month_from_march + 3
    } else {
        month_from_march - 9
    } as u32;
    let year = year_of_era + era * 400 + i64::from(month <= 2);
    let of_day = of_day as u32;
    (
        year,
        month,
        day,
        of_day / 3600,
        of_day / 60 % 60,
        of_day % 60,
    )
}

#[cfg(test)]
mod tests {
    use super::{ArrivalRate, SampleClock};

    /// A device at 10 kHz, or 0.9 % or 1 % slow, or 0.5 % fast, its
    /// samples arriving 50 µs after their tick and a jittered 0–2 ms more,
    /// in batches of 10, with a 140 ms host stall (the batches after it
    /// arrive at once) and a 30 ms backlog at the start: the rate is
    /// measured to 0.01 % of the device's own over 3 s.
    #[test]
    fn the_arrival_rate_is_the_devices_own_through_jitter_stalls_and_a_backlog() {
        for share in [1.0, 0.991, 0.99, 1.005] {
            let mut rate = ArrivalRate::new(10_000);
            let device_period_ns = 1e5 / share;
            let mut jitter = 987_654_321u64;
            for first in (0..30_000u64).step_by(10) {
                // The batch's newest sample sets when it is read.
                let newest_tick_ns = 1e9 + (first + 9) as f64 * device_period_ns;
                jitter = jitter
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let mut read_ns = newest_tick_ns + 50_000.0 + ((jitter >> 33) % 2_000_000) as f64;
                // The backlog at the start, and the stall at 2 s.
                read_ns = read_ns.max(1e9 + 30e6);
                if (2.0e9..2.14e9).contains(&newest_tick_ns) {
                    read_ns = read_ns.max(2.14e9);
                }
                for sequence in first..first + 10 {
                    rate.observe(sequence, read_ns as u64);
                }
            }
            let (hz, span_s) = rate.rate_hz().unwrap();
            let want = 1e9 / device_period_ns;
            assert!(span_s > 1.5, "{span_s}");
            assert!(
                (hz / want - 1.0).abs() < 1e-4,
                "{share}: {hz} Hz against the device's {want}"
            );
        }
    }

    /// A device 20 ppm fast or slow, samples arriving 50 µs after their
    /// tick give or take a jittered 0–400 µs: the clock places the device
    /// within the floor's 50 µs (half a tick at 10 kHz) after a minute,
    /// and never ahead of it by more than the creep allows.
    #[test]
    fn the_sample_clock_follows_a_drifting_device_from_its_earliest_arrivals() {
        for ppm in [-20.0, 0.0, 20.0] {
            let mut clock = SampleClock::new(10_000);
            let device_period_ns = 1e5 * (1.0 - ppm * 1e-6);
            let mut jitter = 12345u64;
            for sequence in 0..600_000u64 {
                jitter = jitter
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let late_ns = 50_000.0 + ((jitter >> 33) % 400_000) as f64;
                let tick_ns = 1e9 + sequence as f64 * device_period_ns;
                clock.observe(sequence, (tick_ns + late_ns) as u64);
            }
            let rate = clock.arrival_rate_hz().unwrap();
            let want = 1e9 / device_period_ns;
            assert!(
                (rate / want - 1.0).abs() < 1e-5,
                "{ppm} ppm: arrivals at {rate} Hz against the device's {want} Hz"
            );
            // Where the device is now, against where the clock puts it.
            let now_ns = 1e9 + 600_000.0 * device_period_ns;
            let estimated = clock.tick_at(now_ns as u64).unwrap();
            let behind_ticks = 600_000.0 - estimated;
            assert!(
                (0.0..=1.0).contains(&behind_ticks),
                "{ppm} ppm: the clock puts the device {behind_ticks} ticks behind"
            );
        }
    }
}
