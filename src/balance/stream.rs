//! Turning a byte stream into samples without losing count of anything:
//! every byte, frame, rejection, gap, duplicate and late arrival is
//! counted, so a run can say exactly what it did not see.

use firmware_proto::serial::{FrameDecoder, FrameError};
use firmware_proto::{BalanceSample, Message};

/// A sample as the host received it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ReceivedSample {
    pub sample: BalanceSample,
    /// Host monotonic clock when its last byte was read, ns.
    pub host_receive_ns: u64,
}

/// Counters of one balance stream. All are totals since the start.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StreamStats {
    pub bytes: u64,
    /// Frames that decoded to a message.
    pub frames: u64,
    pub crc_failures: u64,
    /// Frames that were not valid COBS, too short, or too long.
    pub framing_errors: u64,
    pub version_mismatches: u64,
    /// Frames with a good CRC that did not decode (a peer bug).
    pub payload_errors: u64,
    /// Times the decoder discarded bytes to find the next frame: one per
    /// rejected frame.
    pub resyncs: u64,
    /// Sequence jumps forward, and the samples they skipped.
    pub gaps: u64,
    pub missing_samples: u64,
    pub duplicates: u64,
    /// Samples older than one already delivered (reordered); dropped,
    /// because the loop runs on the sample clock and cannot go back.
    pub stale: u64,
    /// Samples whose host delay exceeded the late threshold.
    pub late: u64,
    /// Decoded messages that were not samples (identity, replies).
    pub other_messages: u64,
    /// CAN error frames (bus errors, error-passive, bus-off) received.
    pub bus_errors: u64,
}

impl StreamStats {
    pub fn rejected_frames(&self) -> u64 {
        self.crc_failures + self.framing_errors + self.version_mismatches + self.payload_errors
    }
}

/// How a sample's sequence number relates to the stream so far.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SampleOrder {
    First,
    InOrder,
    /// `missing` samples were skipped before this one.
    AfterGap {
        missing: u32,
    },
    Duplicate,
    Stale,
}

impl SampleOrder {
    /// Whether the sample should go on to the loop.
    pub fn is_new(self) -> bool {
        matches!(self, Self::First | Self::InOrder | Self::AfterGap { .. })
    }
}

/// Classifies device sequence numbers, wrapping at `u32::MAX`.
#[derive(Clone, Copy, Debug, Default)]
pub struct SequenceTracker {
    last: Option<u32>,
}

impl SequenceTracker {
    pub fn observe(&mut self, sequence: u32) -> SampleOrder {
        let Some(last) = self.last else {
            self.last = Some(sequence);
            return SampleOrder::First;
        };
        let ahead = sequence.wrapping_sub(last);
        match ahead {
            0 => SampleOrder::Duplicate,
            1 => {
                self.last = Some(sequence);
                SampleOrder::InOrder
            }
            // Within half the sequence space ahead: a forward jump.
            n if n < 1 << 31 => {
                self.last = Some(sequence);
                SampleOrder::AfterGap { missing: n - 1 }
            }
            _ => SampleOrder::Stale,
        }
    }
}

/// Host delay above the stream's best is "late" past this, ns.
const DEFAULT_LATE_THRESHOLD_NS: u64 = 2_000_000;

/// Per-sample accounting shared by every transport: sequence order, loss
/// and lateness, into one [`StreamStats`].
#[derive(Clone, Debug)]
pub struct StreamAccounting {
    sequence: SequenceTracker,
    pub stats: StreamStats,
    late_threshold_ns: u64,
    /// Smallest `host_receive − device_time` seen: the transport's
    /// best-case latency plus the clock offset.
    min_offset_ns: Option<i128>,
}

impl Default for StreamAccounting {
    fn default() -> Self {
        Self {
            sequence: SequenceTracker::default(),
            stats: StreamStats::default(),
            late_threshold_ns: DEFAULT_LATE_THRESHOLD_NS,
            min_offset_ns: None,
        }
    }
}

impl StreamAccounting {
    /// Classifies and counts a decoded sample; delivers it if it is new.
    pub fn sample(
        &mut self,
        sample: BalanceSample,
        host_receive_ns: u64,
        deliver: &mut impl FnMut(ReceivedSample, SampleOrder),
    ) {
        self.stats.frames += 1;
        let order = self.sequence.observe(sample.sequence);
        match order {
            SampleOrder::Duplicate => self.stats.duplicates += 1,
            SampleOrder::Stale => self.stats.stale += 1,
            SampleOrder::AfterGap { missing } => {
                self.stats.gaps += 1;
                self.stats.missing_samples += u64::from(missing);
            }
            SampleOrder::First | SampleOrder::InOrder => {}
        }
        if order.is_new() {
            self.count_lateness(&sample, host_receive_ns);
            deliver(
                ReceivedSample {
                    sample,
                    host_receive_ns,
                },
                order,
            );
        }
    }

    /// Counts a rejected serial frame.
    pub fn rejected(&mut self, error: FrameError) {
        self.stats.resyncs += 1;
        match error {
            FrameError::Crc => self.stats.crc_failures += 1,
            FrameError::Oversize | FrameError::Cobs | FrameError::TooShort => {
                self.stats.framing_errors += 1
            }
            FrameError::Version { .. } => self.stats.version_mismatches += 1,
            FrameError::Payload => self.stats.payload_errors += 1,
        }
    }

    /// The last sequence delivered, for transports that carry fewer bits.
    pub fn last_sequence(&self) -> Option<u32> {
        self.sequence.last
    }

    fn count_lateness(&mut self, sample: &BalanceSample, host_receive_ns: u64) {
        let offset = i128::from(host_receive_ns) - i128::from(sample.device_time_us) * 1000;
        let best = *self.min_offset_ns.get_or_insert(offset);
        if offset < best {
            self.min_offset_ns = Some(offset);
        } else if offset - best > i128::from(self.late_threshold_ns) {
            self.stats.late += 1;
        }
    }
}

/// Widens a 24-bit sequence to 32 bits: the value with those low bits
/// closest ahead of (or at most 2^23 behind) the last one seen.
pub fn extend_sequence_24(last: Option<u32>, low_24: u32) -> u32 {
    let Some(last) = last else { return low_24 };
    let ahead = low_24.wrapping_sub(last) & 0xff_ffff;
    if ahead < 1 << 23 {
        last.wrapping_add(ahead)
    } else {
        last.wrapping_sub((1 << 24) - ahead)
    }
}

/// Widens a 32-bit wire sequence to 64 bits, as [`extend_sequence_24`]
/// does: the value closest ahead of (or at most 2^31 behind) the last.
pub fn extend_sequence_32(last: Option<u64>, low_32: u32) -> u64 {
    let Some(last) = last else {
        return u64::from(low_32);
    };
    let ahead = low_32.wrapping_sub(last as u32);
    if ahead < 1 << 31 {
        last.wrapping_add(u64::from(ahead))
    } else {
        last.wrapping_sub(u64::from(ahead.wrapping_neg()))
    }
}

/// The serial path's sans-I/O core: bytes in, classified samples out.
pub struct SerialSampleDecoder {
    frames: FrameDecoder,
    accounting: StreamAccounting,
}

impl Default for SerialSampleDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl SerialSampleDecoder {
    pub fn new() -> Self {
        Self {
            frames: FrameDecoder::new(),
            accounting: StreamAccounting::default(),
        }
    }

    pub fn with_late_threshold_ns(mut self, threshold: u64) -> Self {
        self.accounting.late_threshold_ns = threshold;
        self
    }

    pub fn stats(&self) -> &StreamStats {
        &self.accounting.stats
    }

    /// Drops a partial frame (the link was re-established mid-frame);
    /// counting and sequence tracking carry on.
    pub fn reset_framing(&mut self) {
        if self.frames.pending() > 0 {
            self.accounting.stats.resyncs += 1;
            self.accounting.stats.framing_errors += 1;
        }
        self.frames = FrameDecoder::new();
    }

    /// Feeds bytes read at `host_receive_ns`; calls `deliver` for every new
    /// sample in stream order. Non-sample messages go to `other`.
    pub fn feed(
        &mut self,
        bytes: &[u8],
        host_receive_ns: u64,
        mut deliver: impl FnMut(ReceivedSample, SampleOrder),
        mut other: impl FnMut(Message),
    ) {
        self.accounting.stats.bytes += bytes.len() as u64;
        for &byte in bytes {
            match self.frames.push(byte) {
                None => {}
                Some(Err(error)) => self.accounting.rejected(error),
                Some(Ok(Message::BalanceSample(sample))) => {
                    self.accounting
                        .sample(sample, host_receive_ns, &mut deliver)
                }
                Some(Ok(message)) => {
                    self.accounting.stats.frames += 1;
                    self.accounting.stats.other_messages += 1;
                    other(message);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use firmware_proto::SampleStatus;
    use firmware_proto::serial::{MAX_FRAME_LEN, encode_frame};

    fn frame(sequence: u32) -> Vec<u8> {
        let sample = BalanceSample {
            sequence,
            device_time_us: 100 * u64::from(sequence),
            counts: [sequence as i32, -1, 2, -3, 4, -5],
            status: SampleStatus::default(),
        };
        let mut buf = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(&Message::BalanceSample(sample), &mut buf).unwrap();
        buf[..n].to_vec()
    }

    #[test]
    fn sequences_widen_from_24_bits_across_the_wrap() {
        assert_eq!(extend_sequence_24(None, 5), 5);
        assert_eq!(
            extend_sequence_24(Some(0x00ff_fffe), 0x00ff_ffff),
            0x00ff_ffff
        );
        assert_eq!(
            extend_sequence_24(Some(0x00ff_ffff), 0x0000_0001),
            0x0100_0001
        );
        assert_eq!(
            extend_sequence_24(Some(0x0100_0001), 0x00ff_fff0),
            0x00ff_fff0
        );
        assert_eq!(extend_sequence_24(Some(u32::MAX), 0x0000_0000), 0);
    }

    #[test]
    fn sequence_tracker_classifies_across_the_wrap() {
        let mut t = SequenceTracker::default();
        assert_eq!(t.observe(u32::MAX - 1), SampleOrder::First);
        assert_eq!(t.observe(u32::MAX), SampleOrder::InOrder);
        assert_eq!(t.observe(0), SampleOrder::InOrder);
        assert_eq!(t.observe(0), SampleOrder::Duplicate);
        assert_eq!(t.observe(5), SampleOrder::AfterGap { missing: 4 });
        assert_eq!(t.observe(3), SampleOrder::Stale);
        assert_eq!(t.observe(6), SampleOrder::InOrder);
    }

    /// A deterministic xorshift, so the garbage is the same every run.
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
    }

    #[test]
    fn garbage_truncation_and_duplicates_give_exact_counts() {
        let mut rng = Rng(0x9e3779b97f4a7c15);
        let mut stream = Vec::new();
        let mut expected = StreamStats::default();
        let mut expected_samples = Vec::new();
        let mut sequence = 0u32;
        for _ in 0..20_000 {
            match rng.next() % 10 {
                // Garbage without a zero byte, then a delimiter: one
                // rejected frame (almost surely by CRC or COBS).
                0 => {
                    let len = 1 + rng.next() % 60;
                    stream.extend((0..len).map(|_| (rng.next() % 255 + 1) as u8));
                    stream.push(0);
                    expected.resyncs += 1;
                }
                // A truncated frame: its tail is lost, the delimiter kept.
                1 => {
                    let f = frame(sequence);
                    let keep = 1 + (rng.next() as usize % (f.len() - 2));
                    stream.extend_from_slice(&f[..keep]);
                    stream.push(0);
                    expected.resyncs += 1;
                    sequence += 1;
                }
                // A repeat of the last frame that got through.
                2 if !expected_samples.is_empty() => {
                    stream.extend(frame(*expected_samples.last().unwrap()));
                    expected.frames += 1;
                    expected.duplicates += 1;
                }
                _ => {
                    stream.extend(frame(sequence));
                    expected.frames += 1;
                    expected_samples.push(sequence);
                    sequence += 1;
                }
            }
        }
        // Gaps: each run of truncated frames between delivered samples.
        for pair in expected_samples.windows(2) {
            if pair[1] != pair[0] + 1 {
                expected.gaps += 1;
                expected.missing_samples += u64::from(pair[1] - pair[0] - 1);
            }
        }
        expected.bytes = stream.len() as u64;
        assert!(
            expected.resyncs > 3000 && expected.duplicates > 1000 && expected.gaps > 1000,
            "{expected:?}"
        );
        let mut decoder = SerialSampleDecoder::new();
        let mut delivered = Vec::new();
        // Feed in uneven chunks, as reads return them.
        let mut at = 0;
        while at < stream.len() {
            let n = (1 + rng.next() as usize % 300).min(stream.len() - at);
            decoder.feed(
                &stream[at..at + n],
                0,
                |s, _| delivered.push(s.sample.sequence),
                |_| {},
            );
            at += n;
        }
        let stats = *decoder.stats();
        let first_difference = delivered
            .iter()
            .zip(&expected_samples)
            .position(|(a, b)| a != b);
        assert_eq!(
            first_difference, None,
            "delivered samples differ from those sent intact"
        );
        assert_eq!(delivered.len(), expected_samples.len());
        assert_eq!(stats.rejected_frames(), expected.resyncs);
        let counted = StreamStats {
            crc_failures: 0,
            framing_errors: 0,
            version_mismatches: 0,
            payload_errors: 0,
            late: 0,
            ..stats
        };
        assert_eq!(counted, expected, "{stats:?}");
        // Every sample up to the last delivered one is either delivered or
        // counted missing.
        let last = u64::from(*delivered.last().unwrap());
        assert_eq!(delivered.len() as u64 + stats.missing_samples, last + 1);
    }

    #[test]
    fn late_samples_are_counted_against_the_best_observed_delay() {
        let mut decoder = SerialSampleDecoder::new().with_late_threshold_ns(1_000_000);
        // Device ticks 100 µs per sample; the host sees sample 2 stalled by 5 ms.
        for (seq, delay_ns) in [(0u32, 50_000u64), (1, 60_000), (2, 5_050_000), (3, 40_000)] {
            let rx = 100_000 * u64::from(seq) + delay_ns;
            decoder.feed(&frame(seq), rx, |_, _| {}, |_| {});
        }
        assert_eq!(decoder.stats().late, 1);
    }
}
