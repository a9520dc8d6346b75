//! The platform's setpoint latch: when a setpoint moves the stages.
//!
//! A free-running platform shares the balance's sample clock. The setpoint
//! computed from sample q takes effect at tick q + latency, never at
//! another tick. A setpoint that reaches the latch after its tick is
//! dropped and counted: applied late, it would jerk the stages at a moment
//! the host did not plan, and the host would compensate the payload's
//! inertial load for motion that did not happen. A tick whose setpoint
//! has not come continues the line through the last two setpoints that
//! did, for at most `extrapolation_ticks` ticks, then holds, as a CSP servo
//! drive rides out a missed cycle. The stages' acceleration thus stays
//! continuous through a short dropout on the link.
//!
//! The host runs the same latch on what it sent, so its model of the
//! stages equals the platform's whenever what it sent came in time. One
//! implementation serves both, generic over what a setpoint carries, so
//! the rule cannot drift apart.

/// Ticks a setpoint can wait in the latch. More than any configured
/// latency (the host refuses latencies above 1000 samples).
pub const LATCH_CAPACITY: usize = 1024;

/// How many ticks without a setpoint of their own a platform speaking
/// this protocol continues along the line: as many as its latch's delay,
/// the link's own budget. Longer, and a line through two setpoints a
/// millisecond old would carry the stages where nobody planned them.
pub const fn platform_extrapolation_ticks(latency: u32) -> u32 {
    latency
}

/// What a latched setpoint carries, and how it is continued along a line.
pub trait Extrapolate: Copy {
    /// The value `ahead` ticks after `last`, on the line from `previous`,
    /// which was `apart` ticks before `last` (`apart` ≥ 1).
    fn extrapolate(previous: &Self, last: &Self, apart: u32, ahead: u32) -> Self;
}

/// The latch's line: what a tick `since` ticks after the last setpoint
/// that took effect (`last`, `apart` ticks after `previous`) is given when
/// no setpoint of its own came. It continues the line for at most
/// `extrapolation_ticks`, then holds where the line ended. The host's
/// setpoint bridge calls this too, so both follow one rule.
pub fn continue_line<S: Extrapolate>(
    previous: &S,
    last: &S,
    apart: u32,
    since: u32,
    extrapolation_ticks: u32,
) -> S {
    S::extrapolate(previous, last, apart.max(1), since.min(extrapolation_ticks))
}

/// A single coordinate in the host's own precision.
impl Extrapolate for f64 {
    fn extrapolate(previous: &Self, last: &Self, apart: u32, ahead: u32) -> Self {
        let fraction = f64::from(ahead) / f64::from(apart);
        last + (last - previous) * fraction
    }
}

/// The stages' setpoint as it crosses the wire: pitch (rad), surge and
/// heave (m), with the tunnel's speed (m/s), which is held, never
/// extrapolated (the fan is slow and its speed must stay a setpoint).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StageSetpoint {
    pub position: [f32; 3],
    pub tunnel_m_per_s: f32,
}

impl Extrapolate for StageSetpoint {
    fn extrapolate(previous: &Self, last: &Self, apart: u32, ahead: u32) -> Self {
        let fraction = ahead as f32 / apart as f32;
        let mut position = last.position;
        for (p, (&l, &q)) in position
            .iter_mut()
            .zip(last.position.iter().zip(previous.position.iter()))
        {
            *p = l + (l - q) * fraction;
        }
        Self {
            position,
            tunnel_m_per_s: last.tunnel_m_per_s,
        }
    }
}

/// What became of a setpoint that reached the latch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Receipt {
    /// It will take effect at tick `due`.
    Latched { due: u32 },
    /// Its tick `due` had passed when it came (the newest tick was
    /// `tick`): dropped.
    Late { due: u32, tick: u32 },
    /// Its tick is further ahead than the latch can hold: dropped. Only a
    /// host ahead of the sample clock sends such a setpoint.
    TooEarly { due: u32, tick: u32 },
}

/// Counts of what the latch did, for the platform's diagnostics.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LatchCounts {
    pub latched: u64,
    pub late: u64,
    pub too_early: u64,
    /// Ticks with no setpoint of their own, continued along the line.
    pub extrapolated: u64,
    /// Ticks with no setpoint of their own, past the extrapolation limit.
    pub held: u64,
}

/// The latch. `S` is what a setpoint carries; all ticks and sequences are
/// the balance's 32-bit sample sequence and wrap with it.
#[derive(Clone, Debug)]
pub struct SetpointLatch<S: Extrapolate> {
    latency: u32,
    extrapolation_ticks: u32,
    /// Waiting setpoints, at their sample sequence modulo the capacity.
    slots: [Option<(u32, S)>; LATCH_CAPACITY],
    /// The last tick evaluated, once one was.
    tick: Option<u32>,
    in_force: S,
    /// The last two setpoints that took effect at their own tick, with
    /// their ticks: the line a missed tick continues.
    last: Option<(u32, S)>,
    previous: Option<(u32, S)>,
    counts: LatchCounts,
}

impl<S: Extrapolate> SetpointLatch<S> {
    /// A latch whose stages rest at `initial` until the first setpoint's
    /// tick. `latency` is at least 1 and below [`LATCH_CAPACITY`].
    pub fn new(latency: u32, extrapolation_ticks: u32, initial: S) -> Self {
        Self {
            latency: latency.clamp(1, LATCH_CAPACITY as u32 - 1),
            extrapolation_ticks,
            slots: [None; LATCH_CAPACITY],
            tick: None,
            in_force: initial,
            last: None,
            previous: None,
            counts: LatchCounts::default(),
        }
    }

    pub fn latency(&self) -> u32 {
        self.latency
    }

    pub fn counts(&self) -> LatchCounts {
        self.counts
    }

    /// Whether any setpoint has taken effect yet.
    pub fn started(&self) -> bool {
        self.last.is_some()
    }

    /// The setpoint in force at the last tick evaluated.
    pub fn in_force(&self) -> &S {
        &self.in_force
    }

    /// A setpoint computed from sample `sample_sequence` reached the latch
    /// after tick [`tick`](Self::tick) was evaluated (or before any was).
    pub fn receive(&mut self, sample_sequence: u32, setpoint: S) -> Receipt {
        let due = sample_sequence.wrapping_add(self.latency);
        if let Some(tick) = self.tick {
            // How far ahead of the newest tick it is due; "behind" when
            // the difference wraps past half the sequence space.
            let ahead = due.wrapping_sub(tick);
            if ahead == 0 || ahead >= 1 << 31 {
                self.counts.late += 1;
                return Receipt::Late { due, tick };
            }
            if ahead as usize >= LATCH_CAPACITY {
                self.counts.too_early += 1;
                return Receipt::TooEarly { due, tick };
            }
        }
        self.slots[sample_sequence as usize % LATCH_CAPACITY] = Some((sample_sequence, setpoint));
        self.counts.latched += 1;
        Receipt::Latched { due }
    }

    /// Evaluates every tick after the last one up to `tick` and returns the
    /// setpoint in force at `tick`. Ticks are evaluated in order; asking
    /// for a tick already evaluated returns what is in force.
    pub fn tick(&mut self, tick: u32) -> &S {
        let mut next = match self.tick {
            None => tick,
            Some(last) => {
                let ahead = tick.wrapping_sub(last);
                if ahead == 0 || ahead >= 1 << 31 {
                    return &self.in_force;
                }
                last.wrapping_add(1)
            }
        };
        loop {
            self.evaluate(next);
            if next == tick {
                return &self.in_force;
            }
            next = next.wrapping_add(1);
        }
    }

    fn evaluate(&mut self, tick: u32) {
        self.tick = Some(tick);
        let from = tick.wrapping_sub(self.latency);
        let slot = &mut self.slots[from as usize % LATCH_CAPACITY];
        if let Some((sequence, setpoint)) = *slot
            && sequence == from
        {
            *slot = None;
            self.in_force = setpoint;
            self.previous = self.last;
            self.last = Some((tick, setpoint));
            return;
        }
        match (self.previous, self.last) {
            (Some((previous_tick, previous)), Some((last_tick, last))) => {
                let since = tick.wrapping_sub(last_tick);
                if since <= self.extrapolation_ticks {
                    self.counts.extrapolated += 1;
                } else {
                    self.counts.held += 1;
                }
                let apart = last_tick.wrapping_sub(previous_tick);
                self.in_force =
                    continue_line(&previous, &last, apart, since, self.extrapolation_ticks);
            }
            // Fewer than two setpoints so far: no line to continue.
            _ => self.counts.held += 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(pitch: f32) -> StageSetpoint {
        StageSetpoint {
            position: [pitch, 0.0, 0.0],
            tunnel_m_per_s: 3.0,
        }
    }

    #[test]
    fn a_setpoint_takes_effect_at_its_tick_and_no_other() {
        let mut latch = SetpointLatch::new(3, 3, at(0.0));
        assert_eq!(latch.tick(10).position[0], 0.0);
        assert_eq!(latch.receive(10, at(1.0)), Receipt::Latched { due: 13 });
        assert_eq!(latch.receive(11, at(2.0)), Receipt::Latched { due: 14 });
        assert_eq!(latch.tick(12).position[0], 0.0);
        assert_eq!(latch.tick(13).position[0], 1.0);
        assert_eq!(latch.tick(14).position[0], 2.0);
        assert_eq!(latch.counts().latched, 2);
    }

    /// A missed tick continues the line through the last two setpoints,
    /// up to the limit, then holds; a setpoint that comes after its tick
    /// is dropped, and the next one in time takes over.
    #[test]
    fn a_missed_tick_is_extrapolated_then_held_and_a_late_setpoint_dropped() {
        let mut latch = SetpointLatch::new(2, 3, at(0.0));
        latch.tick(0);
        latch.receive(0, at(0.0));
        latch.receive(1, at(0.5));
        assert_eq!(latch.tick(3).position[0], 0.5);
        // Nothing for ticks 4..=8: 1.0, 1.5, 2.0 along the line, then held.
        let expected = [1.0, 1.5, 2.0, 2.0, 2.0];
        for (t, want) in (4..=8).zip(expected) {
            assert_eq!(latch.tick(t).position[0], want, "tick {t}");
        }
        assert_eq!(latch.counts().extrapolated, 3);
        assert_eq!(latch.counts().held, 2 + 2); // ticks 0..=2 had no line
        assert_eq!(latch.receive(5, at(9.0)), Receipt::Late { due: 7, tick: 8 });
        assert_eq!(latch.receive(6, at(9.0)), Receipt::Late { due: 8, tick: 8 });
        assert_eq!(latch.receive(7, at(3.0)), Receipt::Latched { due: 9 });
        assert_eq!(latch.tick(9).position[0], 3.0);
        assert_eq!(latch.counts().late, 2);
        // The line now runs from the setpoint at tick 3 to the one at 9.
        assert_eq!(latch.tick(10).position[0], 3.0 + 2.5 / 6.0);
    }

    #[test]
    fn sequences_wrap_with_the_sample_counter() {
        let start = u32::MAX - 2;
        let mut latch = SetpointLatch::new(2, 4, at(0.0));
        latch.tick(start);
        for i in 0..8u32 {
            let tick = start.wrapping_add(i);
            assert_eq!(
                latch.tick(tick).position[0],
                if i >= 2 { (i - 2) as f32 } else { 0.0 }
            );
            assert!(matches!(
                latch.receive(tick, at(i as f32)),
                Receipt::Latched { .. }
            ));
        }
        assert_eq!(latch.counts().late, 0);
        let newest = start.wrapping_add(7);
        assert_eq!(
            latch.receive(newest.wrapping_add(LATCH_CAPACITY as u32), at(0.0)),
            Receipt::TooEarly {
                due: newest.wrapping_add(LATCH_CAPACITY as u32 + 2),
                tick: newest
            }
        );
    }

    #[test]
    fn the_tunnel_is_held_not_extrapolated() {
        let mut latch = SetpointLatch::new(1, 5, at(0.0));
        latch.tick(0);
        latch.receive(
            0,
            StageSetpoint {
                position: [0.0; 3],
                tunnel_m_per_s: 2.0,
            },
        );
        latch.tick(1);
        latch.receive(
            1,
            StageSetpoint {
                position: [1.0; 3],
                tunnel_m_per_s: 4.0,
            },
        );
        latch.tick(2);
        let s = *latch.tick(4);
        assert_eq!(s.position, [3.0; 3]);
        assert_eq!(s.tunnel_m_per_s, 4.0);
    }
}
