//! What the loop does about samples that never arrived. The loop runs on
//! the sample clock, so a missing sample cannot simply be skipped: the
//! equations would lose that interval of time. A short gap is filled
//! (the last good sample held, or a line to the next one) and each filled
//! sample is logged as filled; a long gap, or a stream whose good-sample
//! rate falls too low, stops motion.
//!
//! The counts carry the payload's inertial load as well as the insect's
//! force, so a filled sample is compensated with the stage motion its
//! counts go with ([`GapFill::compensation_kinematics`]), not the motion
//! at its own instant: the insect's force is then what is held or
//! interpolated, and the stage's motion during the gap adds nothing false.

use firmware_proto::BalanceSample;
use serde::Deserialize;

use crate::compensation::PlatformKinematics;

/// How a short gap is filled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GapFill {
    /// The last good sample, repeated: no look-ahead, the safe default.
    Hold,
    /// Counts on the straight line from the last good sample to the one
    /// after the gap: smoother forces for the integrator.
    Interpolate,
}

impl GapFill {
    /// The stage motion to compensate a filled sample with, `fraction` of
    /// the way through the gap: that of the samples its counts came from.
    pub fn compensation_kinematics(
        self,
        before: &PlatformKinematics,
        after: &PlatformKinematics,
        fraction: f64,
    ) -> PlatformKinematics {
        match self {
            Self::Hold => *before,
            Self::Interpolate => before.lerp(after, fraction),
        }
    }
}

/// The rig config's `[stream]` section.
#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamPolicy {
    #[serde(default = "StreamPolicy::default_fill")]
    pub gap_fill: GapFill,
    /// A gap longer than this stops motion, s.
    #[serde(default = "StreamPolicy::default_max_gap")]
    pub max_gap_s: f64,
    /// Good samples per sample due, over each window: below this, motion
    /// stops (a CRC storm that leaves too little to fly on).
    #[serde(default = "StreamPolicy::default_min_good")]
    pub min_good_fraction: f64,
    #[serde(default = "StreamPolicy::default_window")]
    pub good_fraction_window_s: f64,
}

impl Default for StreamPolicy {
    fn default() -> Self {
        Self {
            gap_fill: Self::default_fill(),
            max_gap_s: Self::default_max_gap(),
            min_good_fraction: Self::default_min_good(),
            good_fraction_window_s: Self::default_window(),
        }
    }
}

impl StreamPolicy {
    fn default_fill() -> GapFill {
        GapFill::Hold
    }
    /// 5 ms: a tenth of a wing beat, 50 samples at 10 kHz.
    fn default_max_gap() -> f64 {
        0.005
    }
    fn default_min_good() -> f64 {
        0.5
    }
    fn default_window() -> f64 {
        0.1
    }

    /// The key and the problem with the first bad value.
    pub fn problem(&self) -> Option<(&'static str, String)> {
        if !(self.max_gap_s.is_finite() && self.max_gap_s >= 0.0 && self.max_gap_s <= 1.0) {
            return Some((
                "stream.max_gap_s",
                format!("must be in [0, 1] s, found {}", self.max_gap_s),
            ));
        }
        if !(0.0..=1.0).contains(&self.min_good_fraction) {
            return Some((
                "stream.min_good_fraction",
                format!("must be in [0, 1], found {}", self.min_good_fraction),
            ));
        }
        let w = self.good_fraction_window_s;
        if !(w.is_finite() && w > 0.0 && w <= 60.0) {
            return Some((
                "stream.good_fraction_window_s",
                format!("must be in (0, 60] s, found {w}"),
            ));
        }
        if w < self.max_gap_s {
            return Some((
                "stream.good_fraction_window_s",
                format!(
                    "must not be shorter than stream.max_gap_s ({} s), found {w}",
                    self.max_gap_s
                ),
            ));
        }
        None
    }
}

/// Why the stream can no longer be flown on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum StreamVerdict {
    /// `missing` samples in a row after sequence `after`.
    GapTooLong { after: u64, missing: u64 },
    /// Only `good` of `due` samples arrived in the window ending before
    /// sequence `until`.
    TooFewGood { until: u64, good: u64, due: u64 },
}

/// The gap policy applied to a stream of new samples, in sequence order.
#[derive(Clone, Debug)]
pub struct GapFiller {
    fill: GapFill,
    max_gap_samples: u64,
    min_good_fraction: f64,
    window_samples: u64,
    last: Option<(u64, BalanceSample)>,
    window_start: u64,
    window_good: u64,
}

impl GapFiller {
    pub fn new(policy: &StreamPolicy, sample_rate_hz: u32) -> Self {
        let rate = f64::from(sample_rate_hz.max(1));
        Self {
            fill: policy.gap_fill,
            max_gap_samples: (policy.max_gap_s * rate).round() as u64,
            min_good_fraction: policy.min_good_fraction,
            window_samples: ((policy.good_fraction_window_s * rate).round() as u64).max(1),
            last: None,
            window_start: 0,
            window_good: 0,
        }
    }

    pub fn fill(&self) -> GapFill {
        self.fill
    }

    /// Takes the next new sample (`sequence` widened over wraps), first
    /// handing `fill` the samples that stand in for any gap before it,
    /// each with its widened sequence and how far through the gap it is.
    /// Refuses the stream when the gap or the loss rate is past the
    /// policy; nothing is filled then.
    pub fn admit(
        &mut self,
        sequence: u64,
        sample: &BalanceSample,
        fill: &mut impl FnMut(u64, BalanceSample, f64),
    ) -> Result<(), StreamVerdict> {
        let Some((last_sequence, last)) = self.last else {
            self.last = Some((sequence, *sample));
            self.window_start = sequence;
            self.window_good = 1;
            return Ok(());
        };
        let missing = sequence.saturating_sub(last_sequence).saturating_sub(1);
        if missing > self.max_gap_samples {
            return Err(StreamVerdict::GapTooLong {
                after: last_sequence,
                missing,
            });
        }
        // Windows that closed before this sample.
        while sequence >= self.window_start + self.window_samples {
            let due = self.window_samples;
            let good = self.window_good;
            if (good as f64) < self.min_good_fraction * due as f64 {
                return Err(StreamVerdict::TooFewGood {
                    until: self.window_start + due,
                    good,
                    due,
                });
            }
            self.window_start += due;
            self.window_good = 0;
        }
        self.window_good += 1;
        for i in 1..=missing {
            fill(
                last_sequence + i,
                self.filled_sample(&last, sample, i, missing + 1),
                i as f64 / (missing + 1) as f64,
            );
        }
        self.last = Some((sequence, *sample));
        Ok(())
    }

    /// Sample `i` of the `span` steps from `from` to `to`.
    fn filled_sample(
        &self,
        from: &BalanceSample,
        to: &BalanceSample,
        i: u64,
        span: u64,
    ) -> BalanceSample {
        let fraction = i as f64 / span as f64;
        let between = |a: f64, b: f64| a + (b - a) * fraction;
        let mut filled = *from;
        filled.sequence = from.sequence.wrapping_add(i as u32);
        filled.device_time_us =
            between(from.device_time_us as f64, to.device_time_us as f64).round() as u64;
        if self.fill == GapFill::Interpolate {
            for (c, (&a, &b)) in filled
                .counts
                .iter_mut()
                .zip(from.counts.iter().zip(&to.counts))
            {
                *c = between(f64::from(a), f64::from(b)).round() as i32;
            }
        }
        filled
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use firmware_proto::SampleStatus;

    fn sample(sequence: u32, count: i32) -> BalanceSample {
        BalanceSample {
            sequence,
            device_time_us: u64::from(sequence) * 100,
            counts: [count, -count, 2 * count, 0, 1, count],
            status: SampleStatus::default(),
        }
    }

    fn run(
        policy: StreamPolicy,
        arrivals: &[(u32, i32)],
    ) -> (Vec<BalanceSample>, Option<StreamVerdict>) {
        let mut filler = GapFiller::new(&policy, 10_000);
        let mut out = Vec::new();
        for &(sequence, count) in arrivals {
            let s = sample(sequence, count);
            let mut fills = Vec::new();
            if let Err(verdict) =
                filler.admit(u64::from(sequence), &s, &mut |_, f, _| fills.push(f))
            {
                return (out, Some(verdict));
            }
            out.extend(fills);
            out.push(s);
        }
        (out, None)
    }

    #[test]
    fn a_short_gap_is_held_or_interpolated_on_the_sample_clock() {
        let arrivals = [(10, 0), (11, 100), (15, 500), (16, 600)];
        let (held, verdict) = run(StreamPolicy::default(), &arrivals);
        assert_eq!(verdict, None);
        let sequences: Vec<u32> = held.iter().map(|s| s.sequence).collect();
        assert_eq!(sequences, (10..=16).collect::<Vec<_>>());
        for s in &held[2..5] {
            assert_eq!(
                s.counts,
                sample(11, 100).counts,
                "held at the last good sample"
            );
            assert_eq!(s.device_time_us, u64::from(s.sequence) * 100);
        }
        let policy = StreamPolicy {
            gap_fill: GapFill::Interpolate,
            ..StreamPolicy::default()
        };
        let (line, _) = run(policy, &arrivals);
        // The straight line from 100 at 11 to 500 at 15.
        for (s, expected) in line[2..5].iter().zip([200, 300, 400]) {
            assert_eq!(s.counts, sample(0, expected).counts);
        }
    }

    #[test]
    fn a_gap_past_the_threshold_refuses_the_stream() {
        // 5 ms at 10 kHz: 50 missing samples are filled, 51 are not.
        let (filled, verdict) = run(StreamPolicy::default(), &[(0, 0), (51, 1)]);
        assert_eq!((filled.len(), verdict), (52, None));
        let (_, verdict) = run(StreamPolicy::default(), &[(0, 0), (52, 1)]);
        assert_eq!(
            verdict,
            Some(StreamVerdict::GapTooLong {
                after: 0,
                missing: 51
            })
        );
    }

    #[test]
    fn too_few_good_samples_in_a_window_refuse_the_stream() {
        // Every third sample lost: a third of each window is filled.
        let arrivals: Vec<(u32, i32)> = (0..5000u32)
            .filter(|k| k % 3 != 2)
            .map(|k| (k, 0))
            .collect();
        let (_, verdict) = run(StreamPolicy::default(), &arrivals);
        assert_eq!(verdict, None, "2/3 good is above the default 1/2");
        let strict = StreamPolicy {
            min_good_fraction: 0.7,
            ..StreamPolicy::default()
        };
        let (delivered, verdict) = run(strict, &arrivals);
        // The first 1000-sample window held 667 good samples.
        assert_eq!(
            verdict,
            Some(StreamVerdict::TooFewGood {
                until: 1000,
                good: 667,
                due: 1000
            })
        );
        assert_eq!(delivered.len(), 1000);
    }

    #[test]
    fn contradictory_policies_name_their_key() {
        let bad = StreamPolicy {
            max_gap_s: 0.5,
            good_fraction_window_s: 0.1,
            ..StreamPolicy::default()
        };
        assert_eq!(
            bad.problem().map(|p| p.0),
            Some("stream.good_fraction_window_s")
        );
        let bad = StreamPolicy {
            min_good_fraction: 1.5,
            ..StreamPolicy::default()
        };
        assert_eq!(bad.problem().map(|p| p.0), Some("stream.min_good_fraction"));
        assert_eq!(StreamPolicy::default().problem(), None);
    }
}
