//! Fault injection on the simulated rig, by sample index or by time, each
//! logged as ground truth so tests check the controller against it. What
//! the faults are, and their schedule, is `crate::faults`'s.

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use firmware_proto::serial::{MAX_FRAME_LEN, encode_frame};
use firmware_proto::{BalanceSample, Message};

use crate::faults::{Fault, ScheduledFault};

/// One injected fault as it happened: the ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct InjectedFault {
    pub start_sample: u64,
    /// First sample after the fault (equal to the start for one-shot faults
    /// applied at a single sample; `count` faults end when spent).
    pub end_sample: u64,
    pub fault: Fault,
}

/// The active state of a schedule, advanced one sample at a time.
pub struct FaultState {
    schedule: Vec<(u64, u64, Fault)>,
    rate_hz: f64,
    rng: Xoshiro256PlusPlus,
    pending_drops: u32,
    pending_duplicates: u32,
    pending_reorders: u32,
    held_frame: Option<Vec<u8>>,
    /// The last frame's delimiter was corrupted: the next frame runs into
    /// it and is lost with it.
    delimiter_corrupted: bool,
    /// The ground truth, in order of onset.
    pub log: Vec<InjectedFault>,
}

/// What sensor-level faults do to a sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SensorFaults {
    pub saturated_channels: u8,
    pub adc_fault: bool,
    pub bias_jump: Option<[f64; 6]>,
}

/// What platform-level faults do at a sample.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlatformFaults {
    /// Setpoints are held back from the latch (a late link).
    pub setpoints_held: bool,
    pub drive_fault: Option<u16>,
    pub heartbeat_lost: bool,
    pub following_error: [f64; 3],
}

impl FaultState {
    pub fn new(schedule: &[ScheduledFault], rate_hz: f64, seed: u64) -> Self {
        let mut entries: Vec<(u64, u64, Fault)> = schedule
            .iter()
            .map(|s| {
                let start = s.start_sample(rate_hz);
                let length = match &s.fault {
                    Fault::CorruptBytes { duration_s, .. }
                    | Fault::Stall { duration_s }
                    | Fault::SaturateChannel { duration_s, .. }
                    | Fault::AdcFault { duration_s }
                    | Fault::Disconnect { duration_s }
                    | Fault::LostHeartbeat { duration_s }
                    | Fault::FollowingError { duration_s, .. } => {
                        (duration_s * rate_hz).round() as u64
                    }
                    Fault::DropFrames { count } | Fault::DuplicateFrames { count } => {
                        u64::from(*count)
                    }
                    Fault::ReorderFrames { count } => 2 * u64::from(*count),
                    Fault::LateSetpoints { samples } => u64::from(*samples),
                    Fault::BiasJump { .. } | Fault::DriveFault { .. } => 0,
                };
                (start, start + length, s.fault)
            })
            .collect();
        entries.sort_by_key(|e| e.0);
        Self {
            schedule: entries,
            rate_hz,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed ^ 0xfa17),
            pending_drops: 0,
            pending_duplicates: 0,
            pending_reorders: 0,
            held_frame: None,
            delimiter_corrupted: false,
            log: Vec::new(),
        }
    }

    fn active(&self, k: u64) -> impl Iterator<Item = &Fault> {
        self.schedule
            .iter()
            .filter(move |(s, e, _)| k >= *s && k < *e)
            .map(|(_, _, f)| f)
    }

    /// Registers the faults starting at sample `k` (call once per sample,
    /// in order) and returns the sensor faults in force.
    pub fn begin_sample(&mut self, k: u64) -> SensorFaults {
        for (start, end, fault) in &self.schedule {
            if *start == k {
                self.log.push(InjectedFault {
                    start_sample: *start,
                    end_sample: *end,
                    fault: *fault,
                });
                match fault {
                    Fault::DropFrames { count } => self.pending_drops += count,
                    Fault::DuplicateFrames { count } => self.pending_duplicates += count,
                    Fault::ReorderFrames { count } => self.pending_reorders += count,
                    _ => {}
                }
            }
        }
        let mut faults = SensorFaults::default();
        for fault in self.active(k) {
            match fault {
                Fault::SaturateChannel { channel, .. } => faults.saturated_channels |= 1 << channel,
                Fault::AdcFault { .. } => faults.adc_fault = true,
                _ => {}
            }
        }
        for (start, _, fault) in &self.schedule {
            if let (true, Fault::BiasJump { step }) = (*start == k, fault) {
                faults.bias_jump = Some(*step);
            }
        }
        faults
    }

    pub fn platform_faults(&self, k: u64) -> PlatformFaults {
        let mut faults = PlatformFaults::default();
        for (start, end, fault) in &self.schedule {
            match fault {
                Fault::DriveFault { code } if k >= *start => faults.drive_fault = Some(*code),
                Fault::LostHeartbeat { .. } if k >= *start && k < *end => {
                    faults.heartbeat_lost = true
                }
                Fault::LateSetpoints { .. } if k >= *start && k < *end => {
                    faults.setpoints_held = true
                }
                Fault::FollowingError { axis, offset, .. } if k >= *start && k < *end => {
                    faults.following_error[*axis as usize] += offset;
                }
                _ => {}
            }
        }
        faults
    }

    /// Whether the link is stalled (frames held back) at sample `k`.
    pub fn stalled(&self, k: u64) -> bool {
        self.active(k).any(|f| matches!(f, Fault::Stall { .. }))
    }

    /// Whether the link is down at sample `k` (frames are lost).
    pub fn disconnected(&self, k: u64) -> bool {
        self.active(k)
            .any(|f| matches!(f, Fault::Disconnect { .. }))
    }

    /// Encodes sample `k` into `out` with the stream faults in force.
    /// Whether its frame went into `out` intact: what a lockstep device
    /// may expect an answer to.
    pub fn emit(&mut self, k: u64, sample: &BalanceSample, out: &mut Vec<u8>) -> bool {
        if self.disconnected(k) {
            return false;
        }
        if self.pending_drops > 0 {
            self.pending_drops -= 1;
            return false;
        }
        let mut frame = [0u8; MAX_FRAME_LEN];
        let Ok(n) = encode_frame(&Message::BalanceSample(*sample), &mut frame) else {
            return false;
        };
        let mut bytes = frame[..n].to_vec();
        let corruption = self.active(k).find_map(|f| match f {
            Fault::CorruptBytes { probability, .. } => Some(*probability),
            _ => None,
        });
        let mut intact = !std::mem::take(&mut self.delimiter_corrupted);
        if let Some(p) = corruption {
            let last = bytes.len().saturating_sub(1);
            for (i, b) in bytes.iter_mut().enumerate() {
                if self.rng.random::<f64>() < p {
                    *b ^= self.rng.random_range(1..=255u8);
                    intact = false;
                    self.delimiter_corrupted |= i == last;
                }
            }
        }
        if let Some(held) = self.held_frame.take() {
            out.extend_from_slice(&bytes);
            out.extend_from_slice(&held);
            return intact;
        }
        if self.pending_reorders > 0 {
            self.pending_reorders -= 1;
            self.held_frame = Some(bytes);
            return false;
        }
        out.extend_from_slice(&bytes);
        if self.pending_duplicates > 0 {
            self.pending_duplicates -= 1;
            out.extend_from_slice(&bytes);
        }
        intact
    }

    pub fn rate_hz(&self) -> f64 {
        self.rate_hz
    }
}
