//! The platform's setpoint latch: when a setpoint moves the stages.
//!
//! A free-running platform shares the balance's sample clock. The setpoint
//! computed from sample q takes effect at tick q + latency, never at
//! another tick. A setpoint that reaches the latch after its tick is
//! dropped and counted: applied late, it would jerk the stages at a moment
//! the host did not plan, and the host would compensate the payload's
//! inertial load for motion that did not happen. A tick whose setpoint
//! has not come continues the line through the last two setpoints that
//! did, for at most `extrapolation_ticks` ticks, as a CSP servo drive
//! rides out a missed cycle; then the line brakes to rest over
//! `braking_ticks` at a constant deceleration, and holds. The stages'
//! acceleration thus stays continuous through a short dropout on the
//! link, and bounded through a long one: a pitch stage swinging at the
//! wing beat's 20 rad/s, stopped dead, loads the balance past its range.
//!
//! The host runs the same latch on what it sent, so its model of the
//! stages equals the platform's whenever what it sent came in time. One
//! implementation serves both, generic over what a setpoint carries, so
//! the rule cannot drift apart.

/// Ticks a setpoint can wait in the latch. More than any configured
/// latency (the host refuses latencies above 1000 samples).
pub const LATCH_CAPACITY: usize = 1024;

/// How the latch continues a tick whose setpoint has not come.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LineRule {
    /// Ticks along the line through the last two setpoints.
    pub extrapolation_ticks: u32,
    /// Ticks after those over which the line's speed falls to zero.
    pub braking_ticks: u32,
}

impl LineRule {
    /// The rule of a platform speaking this protocol with a latch of
    /// `latency` ticks on a `sample_rate_hz` clock: the line for as many
    /// ticks as the latch's delay, the link's own budget (longer, and a
    /// line through two setpoints a millisecond old would carry the stages
    /// where nobody planned them), then braked over 10 ms.
    pub fn platform(latency: u32, sample_rate_hz: u32) -> Self {
        Self {
            extrapolation_ticks: latency,
            braking_ticks: platform_braking_ticks(sample_rate_hz),
        }
    }

    /// A line continued for `extrapolation_ticks`, then held where it ended
    /// (a CiA 402 drive's own rule for a missed SYNC; 0 holds at once).
    pub fn hold_after(extrapolation_ticks: u32) -> Self {
        Self {
            extrapolation_ticks,
            braking_ticks: 0,
        }
    }

    /// How far along the line a tick `since` ticks after its last setpoint
    /// stands: `numerator / denominator` of the step between the line's
    /// two setpoints, which were `apart` ticks apart. Exact integers, so
    /// that every implementation rounds the one quotient alike.
    pub fn progress(&self, apart: u32, since: u32) -> (u64, u64) {
        let apart = u64::from(apart.max(1));
        let since = u64::from(since);
        let line = u64::from(self.extrapolation_ticks);
        if since <= line {
            return (since, apart);
        }
        // Braking tick j (1-based) steps 1 − j/(B+1) of a tick's travel:
        // after k of them the line has gone L + k − k(k+1)/(2(B+1)).
        let b1 = u64::from(self.braking_ticks) + 1;
        let k = (since - line).min(b1 - 1);
        (2 * b1 * (line + k) - k * (k + 1), 2 * b1 * apart)
    }
}

/// The ticks a platform speaking this protocol brakes the line over at
/// `sample_rate_hz`: a hundredth of the rate, to the nearest tick (10 ms).
/// From the wing beat's 20 rad/s that is 2000 rad/s², a quarter of what
/// fills the reference balance with the reference payload; shorter, and a
/// stop loads the balance as a hold does.
pub fn platform_braking_ticks(sample_rate_hz: u32) -> u32 {
    sample_rate_hz.saturating_add(50) / 100
}

/// What a latched setpoint carries, and how it is continued along a line.
pub trait Extrapolate: Copy {
    /// The value past `last` by `numerator / denominator` of the step from
    /// `previous` to `last` (`denominator` ≥ 1).
    fn extrapolate(previous: &Self, last: &Self, numerator: u64, denominator: u64) -> Self;
}

/// The latch's line: what a tick `since` ticks after the last setpoint
/// that took effect (`last`, `apart` ticks after `previous`) is given when
/// no setpoint of its own came, by `rule`. The host's setpoint bridge
/// calls this too, so both follow one rule.
pub fn continue_line<S: Extrapolate>(
    previous: &S,
    last: &S,
    apart: u32,
    since: u32,
    rule: LineRule,
) -> S {
    let (numerator, denominator) = rule.progress(apart, since);
    S::extrapolate(previous, last, numerator, denominator)
}

/// A single coordinate in the host's own precision.
impl Extrapolate for f64 {
    fn extrapolate(previous: &Self, last: &Self, numerator: u64, denominator: u64) -> Self {
        let fraction = numerator as f64 / denominator as f64;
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
    fn extrapolate(previous: &Self, last: &Self, numerator: u64, denominator: u64) -> Self {
        // Each integer rounded to the nearest f32, then the quotient (§5).
        let fraction = numerator as f32 / denominator as f32;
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
    /// Ticks with no setpoint of their own, past the extrapolation limit,
    /// braking the line.
    pub braked: u64,
    /// Ticks with no setpoint of their own, at rest where the line ended.
    pub held: u64,
}

/// The latch. `S` is what a setpoint carries; all ticks and sequences are
/// the balance's 32-bit sample sequence and wrap with it.
#[derive(Clone, Debug)]
pub struct SetpointLatch<S: Extrapolate> {
    latency: u32,
    rule: LineRule,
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
    pub fn new(latency: u32, rule: LineRule, initial: S) -> Self {
        Self {
            latency: latency.clamp(1, LATCH_CAPACITY as u32 - 1),
            rule,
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

    pub fn rule(&self) -> LineRule {
        self.rule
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
                let past_line = since.saturating_sub(self.rule.extrapolation_ticks);
                if past_line == 0 {
                    self.counts.extrapolated += 1;
                } else if past_line <= self.rule.braking_ticks {
                    self.counts.braked += 1;
                } else {
                    self.counts.held += 1;
                }
                let apart = last_tick.wrapping_sub(previous_tick);
                self.in_force = continue_line(&previous, &last, apart, since, self.rule);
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
        let mut latch = SetpointLatch::new(3, LineRule::hold_after(3), at(0.0));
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
        let mut latch = SetpointLatch::new(2, LineRule::hold_after(3), at(0.0));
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

    /// Past the line, the speed falls by the same step each tick to zero
    /// over the braking ticks (0.5 a tick: 0.375, 0.25, 0.125), and the
    /// stages rest where it ended.
    #[test]
    fn past_the_line_the_latch_brakes_to_rest_then_holds() {
        let rule = LineRule {
            extrapolation_ticks: 2,
            braking_ticks: 3,
        };
        let mut latch = SetpointLatch::new(1, rule, at(0.0));
        latch.tick(0);
        latch.receive(0, at(0.0));
        latch.tick(1);
        latch.receive(1, at(0.5));
        assert_eq!(latch.tick(2).position[0], 0.5);
        let expected = [1.0, 1.5, 1.875, 2.125, 2.25, 2.25, 2.25];
        for (t, want) in (3..).zip(expected) {
            assert_eq!(latch.tick(t).position[0], want, "tick {t}");
        }
        let c = latch.counts();
        assert_eq!((c.extrapolated, c.braked, c.held), (2, 3, 2 + 1));
    }

    /// Braking over 0 ticks is the hold, bit for bit, and a platform's
    /// braking is 10 ms of its ticks.
    #[test]
    fn no_braking_ticks_hold_where_the_line_ends() {
        for since in 0..40 {
            let braked = continue_line(&at(0.1), &at(0.7), 3, since, LineRule::hold_after(5));
            let held = 0.7f32 + (0.7f32 - 0.1f32) * (since.min(5) as f32 / 3.0);
            assert_eq!(braked.position[0], held, "since {since}");
        }
        assert_eq!(platform_braking_ticks(10_000), 100);
        assert_eq!(platform_braking_ticks(2_000), 20);
        assert_eq!(platform_braking_ticks(1_049), 10);
    }

    #[test]
    fn sequences_wrap_with_the_sample_counter() {
        let start = u32::MAX - 2;
        let mut latch = SetpointLatch::new(2, LineRule::hold_after(4), at(0.0));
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
        let mut latch = SetpointLatch::new(1, LineRule::hold_after(5), at(0.0));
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
