//! The host's model of a CiA 402 drive's cyclic synchronous position
//! mode: which target each SYNC applied, ramped over the drive's
//! interpolation period, and whether the cycles kept to the sample clock.
//! A CSP drive takes a late target at its next SYNC instead of dropping
//! it, so its latch is not `firmware_proto::latch`'s; this is the one
//! model of it the loop over a link runs.

use crate::clock::SampleClock;
use crate::control::{SetpointLatch, stage_setpoint};
use crate::platform::Delivery;

pub const SYNC_TRANSIT_NS: u64 = 60_000;

/// What the host's model of the platform's latch takes in from each
/// command it sent. A firmware-proto platform latches the command for its
/// own tick. A CiA 402 drive applies at each SYNC the target it received
/// a cycle before, interpolated from the last over the cycle from the
/// first sample the balance makes after the SYNC reached it, which the
/// device's sample clock places; the other axes stay as they started.
pub struct CspTargets {
    applied: firmware_proto::latch::StageSetpoint,
    /// The last SYNCs and the first sample each was in force for.
    syncs: [Option<(u64, u64)>; RECENT_SYNCS],
    /// Per axis, the last cycle's ramp: a SYNC that comes before it ends
    /// starts the next from where the drive's reference stood.
    ramps: [Option<CspRamp>; 3],
    /// SYNCs placed, and the samples of the first and the last: whether
    /// the cycles kept to the sample clock.
    pub(crate) cycles: Option<CspCycles>,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CspCycles {
    pub syncs: u64,
    pub first: u64,
    pub last: u64,
    pub samples_per_cycle: u32,
    /// Samples each SYNC reached the drive after the one following its
    /// command's sample, summed and at most: delay the cueing's stage
    /// model does not lead by.
    late_total: u64,
    pub late_max: u64,
}

impl CspCycles {
    pub(crate) fn starting_at(reached: u64, samples_per_cycle: u32) -> Self {
        Self {
            syncs: 0,
            first: reached,
            last: reached,
            samples_per_cycle,
            late_total: 0,
            late_max: 0,
        }
    }

    /// A SYNC that reached the drive at sample `reached`, carrying the
    /// command computed from sample `from`.
    pub(crate) fn placed(&mut self, reached: u64, from: u64) {
        self.syncs += 1;
        self.last = reached;
        let late = reached.saturating_sub(from + 1);
        self.late_total += late;
        self.late_max = self.late_max.max(late);
    }

    /// Samples between SYNCs on average; the cycle asks for
    /// `samples_per_cycle`.
    pub(crate) fn mean_spacing(&self) -> Option<f64> {
        (self.syncs > 1).then(|| (self.last - self.first) as f64 / (self.syncs - 1) as f64)
    }

    pub(crate) fn mean_lateness(&self) -> f64 {
        self.late_total as f64 / self.syncs.max(1) as f64
    }
}

/// A drive's reference on its way over one cycle: from `from` at the
/// tick before `first_tick` to `to`, a `ticks`-th of the way a tick.
#[derive(Clone, Copy, Debug)]
struct CspRamp {
    first_tick: u64,
    from: f64,
    to: f64,
    ticks: u32,
}

impl CspRamp {
    /// Where the reference stood after the ticks before `tick`.
    fn before(&self, tick: u64) -> f64 {
        let taken = tick
            .saturating_sub(self.first_tick)
            .min(u64::from(self.ticks));
        self.from + (self.to - self.from) * taken as f64 / f64::from(self.ticks)
    }
}

/// SYNCs whose samples are kept: a TPDO answers its SYNC at once.
const RECENT_SYNCS: usize = 64;

/// The most samples a cycle's interpolation is modelled over: well within
/// the latch's capacity (a 10 ms cycle at 50 kHz).
const MAX_INTERPOLATION_TICKS: u32 = 500;

impl CspTargets {
    pub(crate) fn new(initial: firmware_proto::latch::StageSetpoint) -> Self {
        Self {
            applied: initial,
            syncs: [None; RECENT_SYNCS],
            ramps: [None; 3],
            cycles: None,
        }
    }

    /// The sample whose stage a TPDO answering SYNC `sync` (as its low 32
    /// bits) reports: the last one the balance made before the SYNC came.
    pub(crate) fn reported_at(&self, sync: u32) -> Option<u64> {
        self.syncs
            .iter()
            .flatten()
            .find(|(s, _)| *s as u32 == sync)
            .and_then(|(_, reached)| reached.checked_sub(1))
    }

    /// `sent` was computed from sample `from`; `newest` is the newest
    /// sample the loop has taken in.
    /// `now_ns` is when the SYNC was written, on the host's clock.
    pub(crate) fn took(
        &mut self,
        latch: &mut SetpointLatch<firmware_proto::latch::StageSetpoint>,
        delivery: Delivery,
        (from, newest): (u64, u64),
        sent: &crate::control::PlatformCommand,
        (device_clock, now_ns): (&SampleClock, u64),
    ) {
        match delivery {
            Delivery::Latched => latch.sent(from, stage_setpoint(sent)),
            Delivery::Skipped => {}
            Delivery::Synced {
                axis,
                position,
                sync,
                interpolated_over,
            } => {
                let reached = device_clock
                    .tick_at(now_ns + SYNC_TRANSIT_NS)
                    .map_or(0, |tick| tick.ceil().max(0.0) as u64)
                    .max(newest + 1);
                self.cycles
                    .get_or_insert(CspCycles::starting_at(reached, interpolated_over))
                    .placed(reached, from);
                self.synced(latch, (axis, position), sync, interpolated_over, reached);
            }
        }
    }

    /// SYNC `sync` made the drive ramp `axis` to `to` over `ticks` samples
    /// from sample `reached` on, starting where its reference stood.
    pub(crate) fn synced(
        &mut self,
        latch: &mut SetpointLatch<firmware_proto::latch::StageSetpoint>,
        (axis, to): (usize, f64),
        sync: u64,
        ticks: u32,
        reached: u64,
    ) {
        let (Some(&target), Some(last)) = (self.applied.position.get(axis), self.ramps.get(axis))
        else {
            return;
        };
        let from = last.map_or(f64::from(target), |ramp| ramp.before(reached));
        let ticks = ticks.clamp(1, MAX_INTERPOLATION_TICKS);
        for tick in 1..=ticks {
            let along = f64::from(tick) / f64::from(ticks);
            let mut setpoint = self.applied;
            setpoint.position[axis] = (from + (to - from) * along) as f32;
            latch.applied_from(reached + u64::from(tick - 1), setpoint);
        }
        self.applied.position[axis] = to as f32;
        self.ramps[axis] = Some(CspRamp {
            first_tick: reached,
            from,
            to,
            ticks,
        });
        self.syncs[sync as usize % RECENT_SYNCS] = Some((sync, reached));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::simulated_rig::cia402_drive::SimDrive;
    use firmware_proto::latch::{LineRule, StageSetpoint};

    /// The host's model of a CSP drive's interpolation against the
    /// simulated drive itself, two balance ticks to a cycle. The SYNCs
    /// come as a loop that stalls and catches up sends them: most a cycle
    /// apart, some on consecutive ticks, some twice before a tick, some
    /// after a gap, so many land mid-ramp. At every tick the model is the
    /// drive's reference (positions in counts, which f32 holds exactly).
    #[test]
    fn the_host_models_a_csp_ramp_cut_short_by_the_next_sync_as_the_drive_runs_it() {
        let tick_s = 5e-4;
        let mut drive = SimDrive::external_stage_in_csp(1000);
        let initial = StageSetpoint {
            position: [0.0; 3],
            tunnel_m_per_s: 0.0,
        };
        let mut latch = SetpointLatch::new(1, LineRule::hold_after(0), initial);
        let mut host = CspTargets::new(initial);
        // Ticks before each SYNC (0: on the same tick as the last).
        let pattern = [2u64, 2, 1, 2, 0, 3, 1, 1, 2, 5, 0, 0, 2, 1, 2, 2];
        let mut tick = 0u64;
        let (mut mid_ramp, mut worst) = (0, 0.0f64);
        for (sync, &apart) in (1u64..).zip(pattern.iter().cycle().take(200)) {
            for _ in 0..apart {
                let reference = drive.position_loop_tick(tick_s).expect("enabled in CSP");
                let modelled = f64::from(latch.in_force_at(tick).position[0]);
                worst = worst.max((reference - modelled).abs());
                tick += 1;
            }
            mid_ramp += usize::from(apart < 2);
            let target = ((sync * 7919) % 4000) as i32 - 2000;
            drive.sync_to(target);
            host.synced(&mut latch, (0, f64::from(target)), sync, 2, tick);
        }
        assert!(mid_ramp > 50, "{mid_ramp} SYNCs mid-ramp");
        assert!(worst < 1e-3, "the model was {worst} counts off the drive");
    }
}
