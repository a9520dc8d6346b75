//! The log writer: a thread of its own that drains the loop's queue into
//! a chunked, LZ4-compressed MCAP file.
//!
//! It finishes a chunk at least every `flush_interval` (a chunk is the
//! unit a reader can recover from a file cut short), counts every record
//! the queue refused and logs that as an event, and on a failed write
//! raises a flag the loop reads, so the experiment stops instead of
//! running on unrecorded.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::reader::{LOG_NEXT_RECORD, LOG_PART_RECORD, METADATA_CRC_KEY, metadata_crc};
use super::schema as pb;
use super::{FILE_DESCRIPTOR_SET, topics};
use crate::control::{
    EventDetail, EventKind, EventRecord, LogRecord, OperatorCommand, SampleRecord, SegmentLoss,
    SegmentMark, TrialEnd,
};
use crate::model::{BodyState, Envelope, flow_angle_and_speed};

/// What a full queue does to the experiment.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OverflowPolicy {
    /// Stop the experiment: a gap in the data ruins it (the default).
    Stop,
    /// Count it, log it, and carry on.
    Continue,
}

/// How a log's chunks are compressed.
///
/// LZ4 is the default: on this project's logs it decompresses about 3.5
/// times faster than zstd and compresses 4 times faster (less of the
/// writer's core taken from the loop's), for files 14 % larger
/// (docs/2026-12-25-replay-speed.md). Every MCAP reader reads both.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogCompression {
    Lz4,
    /// zstd at this level (0: the library's default).
    Zstd {
        level: u32,
    },
}

#[derive(Clone, Debug)]
pub struct LogOptions {
    /// Records the queue holds: 65 536 is 6.5 s of samples at 10 kHz.
    pub queue_capacity: usize,
    pub flush_interval: Duration,
    pub overflow: OverflowPolicy,
    pub compression: LogCompression,
    /// Sleeps this long per record: a deliberately slow writer, for tests
    /// of the overflow path.
    pub throttle: Option<Duration>,
    /// Fails every write once this many bytes are written: a disk that
    /// fills mid-run, for tests of the write-failure path.
    pub fail_after_bytes: Option<u64>,
    /// Starts a new part of the log every this many seconds of samples.
    /// The `mcap` writer keeps an index entry for every chunk until its
    /// file is finished, so one file for a long run grows the writer by
    /// about 2 MiB an hour; a part's index is freed when the part is.
    pub split_every_s: Option<f64>,
    /// Replace a file of that name (outputs recomputed at will, as
    /// `tether sim`'s). A run's log never does: a recording that exists
    /// is never overwritten, so its files are created new.
    pub replace_existing: bool,
}

impl Default for LogOptions {
    fn default() -> Self {
        Self {
            queue_capacity: 1 << 16,
            flush_interval: Duration::from_millis(500),
            overflow: OverflowPolicy::Stop,
            compression: LogCompression::Lz4,
            throttle: None,
            fail_after_bytes: None,
            split_every_s: None,
            replace_existing: false,
        }
    }
}

/// What a log says about its run before the first sample.
#[derive(Clone, Debug, Default)]
pub struct LogHeader {
    pub sample_rate_hz: u32,
    /// Wall-clock time of sample 0, ns since the Unix epoch.
    pub start_unix_ns: u64,
    /// Metadata records: name and key-value pairs.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// Attachments: name, media type, content.
    pub attachments: Vec<(String, String, Vec<u8>)>,
}

/// Why the experiment must stop for its log.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LogTrouble {
    /// The queue was full (and the policy is to stop).
    Overflow,
    /// The writer could not write (a full disk, a failed device).
    WriteFailed,
}

impl LogTrouble {
    pub fn trial_end(self) -> TrialEnd {
        TrialEnd::LogLost
    }
}

#[derive(Default)]
struct Shared {
    dropped: AtomicU64,
    failed: AtomicBool,
    /// Metadata known only once the loop runs (its scheduling policy).
    late_metadata: std::sync::Mutex<Vec<(String, BTreeMap<String, String>)>>,
}

/// The loop's end of the queue. Pushing never blocks or allocates.
pub struct LogSink {
    producer: rtrb::Producer<LogRecord>,
    shared: Arc<Shared>,
    policy: OverflowPolicy,
    /// Wait for room instead of refusing: for producers on a simulated
    /// clock (the in-process rig, replay), which have no deadline to miss.
    wait_when_full: bool,
}

impl LogSink {
    /// Queues a record. A refused record is counted (the writer logs the
    /// count); the error says the experiment must stop.
    #[inline]
    pub fn push(&mut self, record: LogRecord) -> Result<(), LogTrouble> {
        if self.shared.failed.load(Ordering::Relaxed) {
            return Err(LogTrouble::WriteFailed);
        }
        let mut record = record;
        while self.wait_when_full {
            match self.producer.push(record) {
                Ok(()) => return Ok(()),
                Err(rtrb::PushError::Full(back)) => {
                    if self.shared.failed.load(Ordering::Relaxed) {
                        return Err(LogTrouble::WriteFailed);
                    }
                    record = back;
                    std::thread::sleep(Duration::from_micros(100));
                }
            }
        }
        match self.producer.push(record) {
            Ok(()) => Ok(()),
            Err(_) => {
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                match self.policy {
                    OverflowPolicy::Stop => Err(LogTrouble::Overflow),
                    OverflowPolicy::Continue => Ok(()),
                }
            }
        }
    }

    /// Makes [`push`](Self::push) wait for room: only for producers that
    /// run on a simulated clock, never for the real-time loop.
    pub fn wait_when_full(&mut self, wait: bool) {
        self.wait_when_full = wait;
    }

    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Adds a metadata record. It takes a lock: call it before the loop
    /// starts, never inside it.
    pub fn add_metadata(&self, name: &str, pairs: BTreeMap<String, String>) {
        if let Ok(mut late) = self.shared.late_metadata.lock() {
            late.push((name.to_string(), pairs));
        }
    }
}

/// What the writer did, and the run-wide figures it gathered on the way.
#[derive(Clone, Debug, Default)]
pub struct WriterReport {
    pub path: PathBuf,
    /// Messages and samples in the file: in chunks whose write completed.
    pub messages: u64,
    pub bytes: u64,
    pub samples: u64,
    /// Samples the writer took from the queue that are not in the file:
    /// in the chunk whose write failed.
    pub unwritten_samples: u64,
    /// Records the queue refused.
    pub dropped: u64,
    /// The files the log was written to, first to last.
    pub parts: Vec<PathBuf>,
    /// Samples lost or rejected on the wire: missing from the sequence, or
    /// stood in for by the gap policy.
    pub wire_lost: u64,
    /// Of those, the samples the gap policy filled.
    pub filled: u64,
    /// Gaps of over 2 ms between consecutive arrivals, and the longest.
    pub stalls: u64,
    pub longest_stall_ns: u64,
    pub error: Option<String>,
    pub compute_ns: Distribution,
    pub arrival_to_command_ns: Distribution,
    /// Cueing error, angle (rad) and speed (m/s): sum of squares, largest
    /// magnitude, count.
    pub cueing: [(f64, f64); 2],
    pub cueing_samples: u64,
    pub saturated_in_trials: u64,
}

/// A run's distribution of a time, ns: a fixed-size HDR histogram (three
/// significant digits, up to an hour), so an hour-long run's summary costs
/// tens of kilobytes, not a vector of every sample.
#[derive(Clone, Debug)]
pub struct Distribution(hdrhistogram::Histogram<u64>);

impl Default for Distribution {
    fn default() -> Self {
        Self(
            hdrhistogram::Histogram::new_with_bounds(1, 3_600_000_000_000, 3)
                .expect("constant, valid bounds"),
        )
    }
}

impl Distribution {
    pub fn record(&mut self, ns: u64) {
        self.0.saturating_record(ns.max(1));
    }

    pub fn len(&self) -> u64 {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// The value at quantile `q` (0..=1), ns; the exact maximum at 1.
    pub fn quantile(&self, q: f64) -> f64 {
        if q >= 1.0 {
            self.0.max() as f64
        } else {
            self.0.value_at_quantile(q) as f64
        }
    }
}

impl WriterReport {
    pub fn cueing_rms(&self, axis: usize) -> f64 {
        (self.cueing[axis].0 / self.cueing_samples.max(1) as f64).sqrt()
    }
}

pub struct LogWriter {
    thread: JoinHandle<WriterReport>,
}

/// Something else that sees every record the writer writes (the live
/// publisher), on the writer's thread: never on the loop's.
pub trait RecordTap {
    /// `wire_lost` and `log_dropped` are the counts so far.
    fn record(&mut self, record: &LogRecord, wire_lost: u64, log_dropped: u64);
    /// A second's loop statistics, as the log writes them.
    fn stats(&mut self, _stats: &pb::LoopStats) {}
}

/// Several taps, each seeing every record in turn.
impl RecordTap for Vec<Box<dyn RecordTap>> {
    fn record(&mut self, record: &LogRecord, wire_lost: u64, log_dropped: u64) {
        for tap in self.iter_mut() {
            tap.record(record, wire_lost, log_dropped);
        }
    }
    fn stats(&mut self, stats: &pb::LoopStats) {
        for tap in self.iter_mut() {
            tap.stats(stats);
        }
    }
}

/// Builds the tap on the writer thread (iceoryx2 ports stay on the
/// thread that made them).
pub type TapFactory = Box<dyn FnOnce() -> Option<Box<dyn RecordTap>> + Send>;

/// Bucket edges of the per-second histograms, ns: powers of two from
/// 256 ns to 134 ms.
pub const HISTOGRAM_EDGES_NS: [u64; 20] = {
    let mut edges = [0u64; 20];
    let mut i = 0;
    while i < 20 {
        edges[i] = 256 << i;
        i += 1;
    }
    edges
};

/// A sample is late when its command left over this long after arrival.
const LATE_NS: u64 = 1_000_000;
/// An arrival gap over this long is a stall of the host.
const STALL_NS: u64 = 2_000_000;

#[derive(Clone)]
struct Histogram {
    counts: [u64; HISTOGRAM_EDGES_NS.len() + 1],
    max: u64,
}

impl Histogram {
    fn new() -> Self {
        Self {
            counts: [0; HISTOGRAM_EDGES_NS.len() + 1],
            max: 0,
        }
    }
    fn add(&mut self, ns: u64) {
        let bucket = HISTOGRAM_EDGES_NS.partition_point(|&edge| edge <= ns);
        self.counts[bucket] += 1;
        self.max = self.max.max(ns);
    }
    fn to_message(&self) -> pb::Histogram {
        pb::Histogram {
            edges_ns: HISTOGRAM_EDGES_NS.to_vec(),
            counts: self.counts.to_vec(),
            max_ns: self.max,
        }
    }
}

/// One second of loop health, as it accumulates.
struct StatsWindow {
    first_sample: u64,
    samples: u64,
    compute: Histogram,
    latency: Histogram,
    late: u64,
    stalls: u64,
    longest_stall_ns: u64,
}

impl StatsWindow {
    fn new(first_sample: u64) -> Self {
        Self {
            first_sample,
            samples: 0,
            compute: Histogram::new(),
            latency: Histogram::new(),
            late: 0,
            stalls: 0,
            longest_stall_ns: 0,
        }
    }
}

pub(super) struct Channels {
    ids: [u16; topics::ALL.len()],
}

impl Channels {
    fn id(&self, topic: (&str, &str)) -> u16 {
        let index = topics::ALL
            .iter()
            .position(|t| *t == topic)
            .expect("every topic is in topics::ALL");
        self.ids[index]
    }
}

/// The log file, with an optional byte budget after which writes fail
/// as on a full disk; the parts of a split log share one budget.
pub(super) struct LogFile {
    file: File,
    budget: Option<Arc<AtomicU64>>,
}

impl std::io::Write for LogFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if let Some(budget) = &self.budget {
            let left = budget.load(Ordering::Relaxed);
            if left < buf.len() as u64 {
                return Err(std::io::Error::from_raw_os_error(libc::ENOSPC));
            }
            budget.store(left - buf.len() as u64, Ordering::Relaxed);
        }
        self.file.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl std::io::Seek for LogFile {
    fn seek(&mut self, to: std::io::SeekFrom) -> std::io::Result<u64> {
        self.file.seek(to)
    }
}

/// A log part's MCAP writer.
pub(super) type PartWriter = mcap::Writer<BufWriter<LogFile>>;

/// The open part, or an error that says there is none.
fn open_part(mcap: &mut Option<PartWriter>) -> mcap::McapResult<&mut PartWriter> {
    mcap.as_mut()
        .ok_or_else(|| std::io::Error::other("no log part is open").into())
}

struct Encoder {
    /// `None` only while a split has closed one part and not yet opened
    /// the next, or after the next could not be opened.
    mcap: Option<PartWriter>,
    channels: Channels,
    sequence: u32,
    buffer: Vec<u8>,
    start_unix_ns: u64,
    period_ns: f64,
    messages: u64,
}

impl Encoder {
    fn part(&mut self) -> mcap::McapResult<&mut PartWriter> {
        open_part(&mut self.mcap)
    }

    fn log_time(&self, sample: u64) -> u64 {
        self.start_unix_ns + (sample as f64 * self.period_ns).round() as u64
    }

    fn write<M: prost::Message>(
        &mut self,
        topic: (&str, &str),
        sample: u64,
        message: &M,
    ) -> mcap::McapResult<()> {
        let time = self.log_time(sample);
        self.write_at(topic, time, message)
    }

    fn write_at<M: prost::Message>(
        &mut self,
        topic: (&str, &str),
        time: u64,
        message: &M,
    ) -> mcap::McapResult<()> {
        self.buffer.clear();
        message
            .encode(&mut self.buffer)
            .expect("a Vec grows to fit any message");
        self.sequence = self.sequence.wrapping_add(1);
        self.messages += 1;
        let channel_id = self.channels.id(topic);
        open_part(&mut self.mcap)?.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence: self.sequence,
                log_time: time,
                publish_time: time,
            },
            &self.buffer,
        )
    }

    fn sample(&mut self, r: &SampleRecord) -> mcap::McapResult<()> {
        sample_messages(r, self)
    }

    fn event(&mut self, e: &EventRecord, host_ns: u64) -> mcap::McapResult<()> {
        self.write(topics::EVENTS, e.sample, &event_message(e, host_ns))
    }

    fn stats(&mut self, stats: &pb::LoopStats) -> mcap::McapResult<()> {
        self.write(topics::STATS, stats.first_sample, stats)
    }
}

impl MessageOut for Encoder {
    type Error = mcap::McapError;
    fn put<M: prost::Message>(
        &mut self,
        topic: (&str, &str),
        sample: u64,
        message: &M,
    ) -> mcap::McapResult<()> {
        self.write(topic, sample, message)
    }
}

/// Where [`sample_messages`] puts a sample's messages.
pub trait MessageOut {
    type Error;
    /// One message on `topic`, stamped with the balance sample it is of.
    fn put<M: prost::Message>(
        &mut self,
        topic: (&str, &str),
        sample: u64,
        message: &M,
    ) -> Result<(), Self::Error>;
}

/// Hands a sample's messages, one for each of its channels, to `out`: the
/// log and the live view go through this one function, so both carry the
/// same channels and fields.
pub fn sample_messages<O: MessageOut>(r: &SampleRecord, out: &mut O) -> Result<(), O::Error> {
    let k = r.sample;
    out.put(
        topics::RAW,
        k,
        &pb::RawSample {
            sample: k,
            sequence: r.sequence,
            device_time_us: r.raw.device_time_us,
            host_receive_ns: r.host_receive_ns,
            status: u32::from(r.raw.status.0),
            fx_counts: r.raw.counts[0],
            fy_counts: r.raw.counts[1],
            fz_counts: r.raw.counts[2],
            mx_counts: r.raw.counts[3],
            my_counts: r.raw.counts[4],
            mz_counts: r.raw.counts[5],
            filled: r.filled,
        },
    )?;
    out.put(
        topics::FEEDBACK,
        k,
        &pb::PlatformFeedback {
            sample: k,
            pitch_rad: r.feedback.pitch,
            pitch_rate_rad_per_s: r.feedback.pitch_rate,
            pitch_acceleration_rad_per_s2: r.feedback.pitch_acceleration,
            acceleration_x_m_per_s2: r.feedback.linear_acceleration.x,
            acceleration_y_m_per_s2: r.feedback.linear_acceleration.y,
            acceleration_z_m_per_s2: r.feedback.linear_acceleration.z,
            achieved_alpha_rad: r.achieved.0,
            achieved_speed_m_per_s: r.achieved.1,
        },
    )?;
    out.put(
        topics::WRENCH,
        k,
        &pb::Wrench {
            sample: k,
            x_n: r.forces.x,
            z_n: r.forces.z,
            m_n_m: r.forces.m,
        },
    )?;
    out.put(
        topics::FLIGHT,
        k,
        &pb::Flight {
            sample: k,
            wingbeat_hz: r.flight.frequency_hz,
            amplitude_n: r.flight.amplitude,
            flying: r.flight.flying,
        },
    )?;
    if let Some(s) = &r.state {
        out.put(
            topics::STATE,
            k,
            &pb::State {
                sample: k,
                time_s: s.time,
                trial: s.trial,
                u_m_per_s: s.state[0],
                w_m_per_s: s.state[1],
                q_rad_per_s: s.state[2],
                theta_rad: s.state[3],
                alpha_rad: s.alpha,
                speed_m_per_s: s.speed,
                x_m: s.position[0],
                z_m: s.position[1],
                inside_envelope: s.inside_envelope,
                extrapolating: s.extrapolating,
            },
        )?;
    }
    out.put(
        topics::COMMAND,
        k,
        &pb::PlatformCommand {
            sample: k,
            pitch_rad: r.command.pose.pitch,
            surge_m: r.command.pose.surge,
            heave_m: r.command.pose.heave,
            tunnel_m_per_s: r.command.tunnel_speed,
            horizon_theta_rad: r.command.horizon_theta,
        },
    )?;
    if let Some((alpha, speed)) = r.cueing_error {
        out.put(
            topics::CUEING,
            k,
            &pb::CueingError {
                sample: k,
                alpha_rad: alpha,
                speed_m_per_s: speed,
            },
        )?;
    }
    if let Some(t) = &r.truth {
        out.put(
            topics::TRUTH,
            k,
            &pb::Truth {
                sample: k,
                wingbeat_phase_rad: t.wingbeat_phase,
                x_n: t.forces.x,
                z_n: t.forces.z,
                m_n_m: t.forces.m,
                alpha_rad: t.alpha,
                speed_m_per_s: t.speed,
            },
        )?;
    }
    Ok(())
}

/// An event as the log stores it.
pub fn event_message(e: &EventRecord, host_ns: u64) -> pb::Event {
    let (kind, code) = event_kind_and_code(e);
    pb::Event {
        sample: e.sample,
        kind: kind as i32,
        code,
        text: describe(e),
        external: e.applies_before_sample(),
        host_ns,
    }
}

impl StatsWindow {
    /// On the writer's thread: it asks the allocator, which locks, and
    /// reads a file from /proc.
    fn to_message(&self, wire_lost: u64, dropped: u64) -> pb::LoopStats {
        let heap = crate::rt::heap_usage();
        let resident = crate::rt::resident_memory().unwrap_or_default();
        pb::LoopStats {
            first_sample: self.first_sample,
            samples: self.samples,
            compute: Some(self.compute.to_message()),
            arrival_to_command: Some(self.latency.to_message()),
            late: self.late,
            stalls: self.stalls,
            longest_stall_ns: self.longest_stall_ns,
            wire_lost,
            log_dropped: dropped,
            heap_in_use_bytes: heap.in_use,
            heap_free_bytes: heap.free_in_arenas,
            resident_bytes: resident.now,
            resident_peak_bytes: resident.peak,
        }
    }
}

/// The reason codes of `TrialEnd`, as events carry them.
pub fn trial_end_code(end: TrialEnd) -> i64 {
    match end {
        TrialEnd::LeftEnvelope => 1,
        TrialEnd::TimeLimit => 2,
        TrialEnd::NonFiniteMeasurement => 3,
        TrialEnd::StoppedFlying => 4,
        TrialEnd::SensorFault => 5,
        TrialEnd::StreamStall => 6,
        TrialEnd::PlatformFault => 7,
        TrialEnd::LogLost => 8,
        TrialEnd::Operator => 9,
        TrialEnd::StreamGap => 10,
        TrialEnd::StreamDegraded => 11,
        TrialEnd::LinkGap => 12,
    }
}

/// The inverse of [`trial_end_code`].
pub fn trial_end_from_code(code: i64) -> Option<TrialEnd> {
    [
        TrialEnd::LeftEnvelope,
        TrialEnd::TimeLimit,
        TrialEnd::NonFiniteMeasurement,
        TrialEnd::StoppedFlying,
        TrialEnd::SensorFault,
        TrialEnd::StreamStall,
        TrialEnd::PlatformFault,
        TrialEnd::LogLost,
        TrialEnd::Operator,
        TrialEnd::StreamGap,
        TrialEnd::StreamDegraded,
        TrialEnd::LinkGap,
    ]
    .into_iter()
    .find(|&end| trial_end_code(end) == code)
}

/// An event's kind and machine-readable code, as the log stores them.
pub fn event_kind_and_code(e: &EventRecord) -> (pb::event::Kind, i64) {
    use pb::event::Kind;
    let kind = match e.kind {
        EventKind::TrialStart => Kind::TrialStart,
        EventKind::TrialEnd => Kind::TrialEnd,
        EventKind::Phase => Kind::Phase,
        EventKind::Segment => Kind::Segment,
        EventKind::Fault { .. } => Kind::Fault,
        EventKind::Operator => Kind::Operator,
        EventKind::LinkHold => Kind::LinkHold,
        EventKind::InjectedFault => Kind::InjectedFault,
        EventKind::LogOverflow => Kind::LogOverflow,
        EventKind::Flight => Kind::Flight,
        EventKind::Note => Kind::Note,
        EventKind::Warning => Kind::Warning,
    };
    let code = match e.detail {
        EventDetail::TrialEnd(end) => trial_end_code(end),
        EventDetail::Segment { index, .. } => i64::from(index),
        EventDetail::Dropped(n) => n as i64,
        EventDetail::Flight { flying } => i64::from(flying),
        EventDetail::Injected { end_sample, .. } => end_sample as i64,
        EventDetail::Operator(command) => i64::from(command.code()),
        EventDetail::BiasJump(jump) => i64::from(jump.channel),
        EventDetail::Phase(_)
        | EventDetail::Text(_)
        | EventDetail::None
        | EventDetail::PayloadCalibration(_) => 0,
    };
    (kind, code)
}

fn describe(e: &EventRecord) -> String {
    match e.detail {
        EventDetail::None => String::new(),
        EventDetail::Text(text) => text.to_string(),
        EventDetail::TrialEnd(end) => format!("{end:?}"),
        EventDetail::Phase(phase) => format!("{phase:?}"),
        EventDetail::Segment {
            index,
            mark,
            alpha,
            speed,
        } => {
            let why = match mark {
                SegmentMark::Start | SegmentMark::End => String::new(),
                SegmentMark::Interrupted { repeat } => {
                    format!("; flight stopped, recorded again (repeat {})", repeat + 1)
                }
                SegmentMark::Lost(SegmentLoss::Interrupted) => {
                    "; flight stopped in every attempt, not recorded".to_string()
                }
                SegmentMark::Lost(SegmentLoss::NoFlight) => {
                    "; no steady flight within the protocol's wait, not recorded".to_string()
                }
            };
            format!(
                "segment {index} {}: alpha {:.3} deg, U {speed:.3} m/s{why}",
                mark.word(),
                alpha.to_degrees()
            )
        }
        EventDetail::Injected { fault, end_sample } => {
            format!("{fault:?} until sample {end_sample}")
        }
        EventDetail::Flight { flying } => {
            if flying { "flying" } else { "stopped flying" }.to_string()
        }
        EventDetail::Dropped(n) => format!("{n} log records refused by a full queue so far"),
        EventDetail::Operator(command) if e.kind == EventKind::LinkHold => match command {
            OperatorCommand::Hold => "link: closed loop held until the link keeps up".to_string(),
            _ => "link: keeps up, closed loop released".to_string(),
        },
        EventDetail::Operator(command) => format!("operator: {command:?}"),
        EventDetail::PayloadCalibration(Ok(fit)) => format!(
            "payload calibrated: mass {:.4} g, centre of mass ({:.2}, {:.2}, {:.2}) mm (x ± {:.3}, z ± {:.3} mm), bias force ({:.3e}, {:.3e}, {:.3e}) N, moment ({:.3e}, {:.3e}, {:.3e}) N m; residual RMS {:.2e} N, {:.2e} N m",
            fit.mass * 1e3,
            fit.centre_of_mass.x * 1e3,
            fit.centre_of_mass.y * 1e3,
            fit.centre_of_mass.z * 1e3,
            fit.centre_of_mass_uncertainty[0] * 1e3,
            fit.centre_of_mass_uncertainty[1] * 1e3,
            fit.bias.force.x,
            fit.bias.force.y,
            fit.bias.force.z,
            fit.bias.moment.x,
            fit.bias.moment.y,
            fit.bias.moment.z,
            fit.rms_force_residual,
            fit.rms_moment_residual,
        ),
        EventDetail::PayloadCalibration(Err(e)) => format!("payload calibration failed: {e}"),
        EventDetail::BiasJump(jump) => {
            let (channel, unit) = match jump.channel {
                0 => ("X", "N"),
                1 => ("Z", "N"),
                _ => ("M", "N m"),
            };
            format!(
                "bias jump suspected: the mean {channel} stepped by {:+.3e} {unit} under a steady flow; check the balance",
                jump.step
            )
        }
    }
}

/// Why a log could not be written: the file, and what failed.
#[derive(Debug, thiserror::Error)]
pub enum LogWriteError {
    #[error("cannot create {}: {source}", path.display())]
    Create {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot write {}: {cause}", path.display())]
    Write { path: PathBuf, cause: String },
    #[error("cannot start the log writer thread: {0}")]
    Thread(std::io::Error),
    /// The first failure is the one to report; a second after it (the
    /// same full disk, say) is added, not swapped in.
    #[error("{first}; then {then}")]
    Then {
        first: Box<LogWriteError>,
        then: Box<LogWriteError>,
    },
}

impl LogWriteError {
    pub(super) fn write(path: &Path, error: &dyn std::error::Error) -> Self {
        Self::Write {
            path: path.to_owned(),
            cause: with_cause(error),
        }
    }

    fn create(path: &Path, source: std::io::Error) -> Self {
        Self::Create {
            path: path.to_owned(),
            source,
        }
    }
}

/// An error and its causes, as one line: mcap's own messages are generic.
fn with_cause(error: &dyn std::error::Error) -> String {
    let mut text = error.to_string();
    let mut cause = error.source();
    while let Some(c) = cause {
        text.push_str(&format!(": {c}"));
        cause = c.source();
    }
    text
}

fn create_file(path: &Path, replace_existing: bool) -> Result<File, LogWriteError> {
    let mut open = std::fs::OpenOptions::new();
    match replace_existing {
        true => open.write(true).create(true).truncate(true),
        false => open.write(true).create_new(true),
    };
    open.open(path).map_err(|e| LogWriteError::create(path, e))
}

fn create_mcap(
    path: &Path,
    header: &LogHeader,
    options: &LogOptions,
    budget: Option<Arc<AtomicU64>>,
) -> Result<(PartWriter, Channels), LogWriteError> {
    start_mcap(
        path,
        create_file(path, options.replace_existing)?,
        header,
        options,
        budget,
    )
}

/// Writes a log file's header records into `file`, just created at `path`.
fn start_mcap(
    path: &Path,
    file: File,
    header: &LogHeader,
    options: &LogOptions,
    budget: Option<Arc<AtomicU64>>,
) -> Result<(PartWriter, Channels), LogWriteError> {
    let file = LogFile { file, budget };
    let fail = |e: mcap::McapError| LogWriteError::write(path, &e);
    let (compression, level) = match options.compression {
        LogCompression::Lz4 => (mcap::Compression::Lz4, 0),
        LogCompression::Zstd { level } => (mcap::Compression::Zstd, level),
    };
    let mut mcap = mcap::WriteOptions::new()
        .compression(Some(compression))
        .compression_level(level)
        // One core is the loop's: compression stays on this thread.
        .compression_threads(0)
        .chunk_size(Some(4 << 20))
        // Message indexes, which Foxglove's indexed reader requires (it
        // throws on a chunk index without them). They cost 16 B a message
        // in the file and, until its chunk ends, in the writer; a chunk
        // ends every flush interval (0.5 s: about 0.8 MB of entries at
        // 10 kHz), and the crate frees them then, so they add a bounded
        // buffer, not growth (docs/2026-12-24-log-files.md).
        .emit_message_indexes(true)
        .profile("")
        .library(format!("tether {}", env!("CARGO_PKG_VERSION")))
        .create(BufWriter::with_capacity(1 << 20, file))
        .map_err(fail)?;
    let mut ids = [0u16; topics::ALL.len()];
    for (slot, (topic, schema)) in ids.iter_mut().zip(topics::ALL) {
        let schema_id = mcap
            .add_schema(schema, "protobuf", FILE_DESCRIPTOR_SET)
            .map_err(fail)?;
        *slot = mcap
            .add_channel(schema_id, topic, "protobuf", &BTreeMap::new())
            .map_err(fail)?;
    }
    for (name, pairs) in &header.metadata {
        mcap.write_metadata(&checked_metadata(name.clone(), pairs.clone()))
            .map_err(fail)?;
    }
    for (name, media_type, data) in &header.attachments {
        mcap.attach(&mcap::Attachment {
            log_time: header.start_unix_ns,
            create_time: header.start_unix_ns,
            name: name.clone(),
            media_type: media_type.clone(),
            data: std::borrow::Cow::Borrowed(data),
        })
        .map_err(fail)?;
    }
    mcap.flush().map_err(fail)?;
    Ok((mcap, Channels { ids }))
}

/// A new file (never one that exists) with a log's header records, for
/// messages copied as they are stored ([`RawOut`]): recovery's output.
pub(super) fn create_new_mcap(
    path: &Path,
    header: &LogHeader,
    options: &LogOptions,
) -> Result<RawOut, LogWriteError> {
    let (mcap, channels) = start_mcap(path, create_file(path, false)?, header, options, None)?;
    Ok(RawOut { mcap, channels })
}

/// A log file that takes messages already encoded, on the writer's own
/// channels.
pub(super) struct RawOut {
    mcap: PartWriter,
    channels: Channels,
}

impl RawOut {
    /// One message on `topics::ALL[topic]`, its bytes as stored.
    pub(super) fn put_raw(
        &mut self,
        topic: usize,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> mcap::McapResult<()> {
        self.mcap.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: self.channels.ids[topic],
                sequence,
                log_time,
                publish_time,
            },
            data,
        )
    }

    /// A metadata record, with its checksum.
    pub(super) fn metadata(
        &mut self,
        name: &str,
        pairs: BTreeMap<String, String>,
    ) -> mcap::McapResult<()> {
        self.mcap
            .write_metadata(&checked_metadata(name.to_string(), pairs))
    }

    pub(super) fn into_part(self) -> PartWriter {
        self.mcap
    }
}

/// One offline trajectory for [`write_state_log`]: times since release
/// (s) and states.
pub struct StateTrajectory<'a> {
    pub times: &'a [f64],
    pub states: &'a [BodyState],
}

/// Writes offline trajectories (`tether sim`) as a log with the run's
/// state channel, trial `i` for trajectory `i`, so that sim and rig logs
/// are read by the same tools. Returns the messages written.
pub fn write_state_log(
    path: &Path,
    header: &LogHeader,
    trajectories: &[StateTrajectory<'_>],
) -> Result<u64, LogWriteError> {
    let options = LogOptions {
        replace_existing: true,
        ..LogOptions::default()
    };
    let (mcap, channels) = create_mcap(path, header, &options, None)?;
    let mut encoder = Encoder {
        mcap: Some(mcap),
        channels,
        sequence: 0,
        buffer: Vec::with_capacity(256),
        start_unix_ns: header.start_unix_ns,
        period_ns: 0.0,
        messages: 0,
    };
    let fail = |e: mcap::McapError| LogWriteError::write(path, &e);
    let (free, fitted) = (Envelope::free_flight(), Envelope::fitted());
    let mut sample = 0u64;
    for (trial, run) in trajectories.iter().enumerate() {
        let mut position = [0.0f64; 2];
        let mut previous: Option<(f64, [f64; 2])> = None;
        for (&t, state) in run.times.iter().zip(run.states) {
            let [u, w, _, theta] = *state;
            let (sin, cos) = theta.sin_cos();
            let velocity = [u * cos + w * sin, -u * sin + w * cos];
            if let Some((t_prev, v_prev)) = previous {
                for axis in 0..2 {
                    position[axis] += 0.5 * (t - t_prev) * (v_prev[axis] + velocity[axis]);
                }
            }
            previous = Some((t, velocity));
            let (alpha, speed) = flow_angle_and_speed(state);
            let time = header.start_unix_ns + (t.max(0.0) * 1e9).round() as u64;
            encoder
                .write_at(
                    topics::STATE,
                    time,
                    &pb::State {
                        sample,
                        time_s: t,
                        trial: trial as u32,
                        u_m_per_s: u,
                        w_m_per_s: w,
                        q_rad_per_s: state[2],
                        theta_rad: theta,
                        alpha_rad: alpha,
                        speed_m_per_s: speed,
                        x_m: position[0],
                        z_m: position[1],
                        inside_envelope: free.contains(state),
                        extrapolating: !fitted.contains(state),
                    },
                )
                .map_err(fail)?;
            sample += 1;
        }
    }
    if let Some(part) = encoder.mcap.take() {
        close(part, path)?;
    }
    Ok(encoder.messages)
}

impl LogWriter {
    /// Creates the file, writes the header and starts the writer thread.
    pub fn start(
        path: &Path,
        header: LogHeader,
        options: LogOptions,
        tap: Option<TapFactory>,
    ) -> Result<(Self, LogSink), LogWriteError> {
        let budget = options
            .fail_after_bytes
            .map(|bytes| Arc::new(AtomicU64::new(bytes)));
        let (mcap, channels) = create_mcap(path, &header, &options, budget.clone())?;
        let (producer, consumer) = rtrb::RingBuffer::new(options.queue_capacity.max(2));
        let shared = Arc::new(Shared::default());
        let encoder = Encoder {
            mcap: Some(mcap),
            channels,
            sequence: 0,
            buffer: Vec::with_capacity(256),
            start_unix_ns: header.start_unix_ns,
            period_ns: 1e9 / f64::from(header.sample_rate_hz.max(1)),
            messages: 0,
        };
        let policy = options.overflow;
        let thread_shared = Arc::clone(&shared);
        let path = path.to_owned();
        let rate = u64::from(header.sample_rate_hz.max(1));
        let split_every = options
            .split_every_s
            .filter(|s| s.is_finite() && *s > 0.0)
            .map(|s| ((s * rate as f64).round() as u64).max(1));
        let parts = Parts {
            first: path.clone(),
            written: vec![path.clone()],
            split_every,
            next_split: split_every,
            budget,
            sample_rate_hz: header.sample_rate_hz,
            start_unix_ns: header.start_unix_ns,
        };
        let thread = std::thread::Builder::new()
            .name("tether-log".into())
            .spawn(move || {
                let tap = tap.and_then(|make| make());
                drain(
                    encoder,
                    consumer,
                    &thread_shared,
                    &options,
                    rate,
                    parts,
                    tap,
                )
            })
            .map_err(LogWriteError::Thread)?;
        Ok((
            Self { thread },
            LogSink {
                producer,
                shared,
                policy,
                wait_when_full: false,
            },
        ))
    }

    /// Closes the queue, lets the writer drain it and finish the file.
    pub fn finish(self, sink: LogSink) -> WriterReport {
        drop(sink);
        self.thread.join().unwrap_or_else(|_| WriterReport {
            error: Some("the log writer thread panicked".into()),
            ..WriterReport::default()
        })
    }
}

/// The files of a log being written, and when the next begins.
struct Parts {
    first: PathBuf,
    written: Vec<PathBuf>,
    split_every: Option<u64>,
    /// The sample that starts the next part.
    next_split: Option<u64>,
    budget: Option<Arc<AtomicU64>>,
    sample_rate_hz: u32,
    start_unix_ns: u64,
}

/// Part `n` (from 2) of the log at `first`: `run.mcap` goes on in
/// `run.002.mcap`, `run.003.mcap`, …
pub fn part_path(first: &Path, n: usize) -> PathBuf {
    let stem = first
        .file_stem()
        .map_or_else(|| "log".to_string(), |s| s.to_string_lossy().into_owned());
    first.with_file_name(format!("{stem}.{n:03}.mcap"))
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned())
}

/// Finishes a part's file: the summary, then the buffer to the file, so a
/// failed last write is an error here, not lost in a drop.
pub(super) fn close(mut mcap: PartWriter, path: &Path) -> Result<(), LogWriteError> {
    mcap.finish().map_err(|e| LogWriteError::write(path, &e))?;
    mcap.into_inner()
        .into_inner()
        .map_err(|e| LogWriteError::write(path, e.error()))?;
    Ok(())
}

impl Parts {
    /// Finishes the current part, linked to the next, and starts the next
    /// at `sample`.
    fn split(
        &mut self,
        encoder: &mut Encoder,
        sample: u64,
        options: &LogOptions,
    ) -> Result<(), LogWriteError> {
        let every = self.split_every.unwrap_or(u64::MAX).max(1);
        self.next_split = Some((sample / every).saturating_add(1).saturating_mul(every));
        let current = self.current().to_owned();
        let number = self.written.len() + 1;
        let next = part_path(&self.first, number);
        let written = |e: mcap::McapError| LogWriteError::write(&current, &e);
        // The next file first: a part names its successor only once it
        // exists. If it cannot be made, this part ends the log.
        let file = match create_file(&next, options.replace_existing) {
            Ok(file) => file,
            Err(cannot_create) => {
                // The first cause is the one to report; a failed close
                // after it (the same full disk, say) is added, not swapped in.
                return match encoder.mcap.take().map(|part| close(part, &current)) {
                    Some(Err(cannot_close)) => Err(LogWriteError::Then {
                        first: Box::new(cannot_create),
                        then: Box::new(cannot_close),
                    }),
                    _ => Err(cannot_create),
                };
            }
        };
        let run = self.start_unix_ns.to_string();
        encoder
            .part()
            .and_then(|part| {
                part.write_metadata(&checked_metadata(
                    LOG_NEXT_RECORD.to_string(),
                    [
                        ("next".to_string(), file_name(&next)),
                        ("run".to_string(), run.clone()),
                    ]
                    .into(),
                ))
            })
            .map_err(written)?;
        let header = LogHeader {
            sample_rate_hz: self.sample_rate_hz,
            start_unix_ns: self.start_unix_ns,
            metadata: vec![(
                LOG_PART_RECORD.to_string(),
                [
                    ("first".to_string(), file_name(&self.first)),
                    ("part".to_string(), number.to_string()),
                    ("first_sample".to_string(), sample.to_string()),
                    ("run".to_string(), run),
                ]
                .into(),
            )],
            attachments: Vec::new(),
        };
        // The finished part is closed, its compressor and write buffer
        // freed, before the next makes its own: two at once would raise
        // resident memory by one part's buffers at every split.
        if let Some(finished) = encoder.mcap.take() {
            close(finished, &current)?;
        }
        let (mcap, channels) = start_mcap(&next, file, &header, options, self.budget.clone())?;
        encoder.mcap = Some(mcap);
        encoder.channels = channels;
        self.written.push(next);
        Ok(())
    }

    /// The part being written.
    fn current(&self) -> &Path {
        self.written.last().unwrap_or(&self.first)
    }
}

/// A metadata record with the CRC-32 of its pairs among them: MCAP gives
/// metadata no CRC, and the plan and config must not change unseen.
fn checked_metadata(
    name: String,
    mut metadata: BTreeMap<String, String>,
) -> mcap::records::Metadata {
    metadata.remove(METADATA_CRC_KEY);
    let crc = metadata_crc(&name, &metadata);
    metadata.insert(METADATA_CRC_KEY.to_string(), crc);
    mcap::records::Metadata { name, metadata }
}

/// Writes the metadata added since the last call.
fn write_late_metadata(encoder: &mut Encoder, shared: &Shared) -> mcap::McapResult<()> {
    let late = match shared.late_metadata.lock() {
        Ok(mut queued) => std::mem::take(&mut *queued),
        Err(_) => return Ok(()),
    };
    for (name, metadata) in late {
        encoder
            .part()?
            .write_metadata(&checked_metadata(name, metadata))?;
    }
    Ok(())
}

/// The writer thread: drain, encode, flush on time; on a failed write,
/// raise the flag and keep draining so the loop never blocks.
fn drain(
    mut encoder: Encoder,
    mut consumer: rtrb::Consumer<LogRecord>,
    shared: &Shared,
    options: &LogOptions,
    rate: u64,
    mut parts: Parts,
    mut tap: Option<Box<dyn RecordTap>>,
) -> WriterReport {
    let mut report = WriterReport {
        path: parts.first.clone(),
        ..WriterReport::default()
    };
    let mut window = StatsWindow::new(0);
    let mut last_flush = Instant::now();
    // A chunk also ends after a flush interval's worth of samples: when the
    // writer drains a backlog, a chunk of wall-clock time would hold many
    // seconds of samples, and its buffers would grow the heap to that once
    // and keep it.
    let samples_per_chunk =
        ((options.flush_interval.as_secs_f64() * rate as f64).round() as u64).max(1);
    let mut samples_in_chunk = 0u64;
    let mut dropped_logged = 0u64;
    let mut next_sample = 0u64;
    let mut last_sequence: Option<u64> = None;
    let mut last_arrival: Option<u64> = None;
    let mut failure: Option<LogWriteError> = None;
    // (samples, messages) in chunks whose write has completed: a chunk
    // is on the file once a flush or a part's close returns.
    let mut committed = (0u64, 0u64);
    let fail = |error: mcap::McapError, failure: &mut Option<LogWriteError>, part: &Path| {
        if failure.is_none() {
            *failure = Some(LogWriteError::write(part, &error));
            shared.failed.store(true, Ordering::Relaxed);
        }
    };
    loop {
        let record = match consumer.pop() {
            Ok(record) => record,
            Err(_) => {
                if consumer.is_abandoned() && consumer.is_empty() {
                    break;
                }
                std::thread::sleep(Duration::from_micros(500));
                if failure.is_none() && last_flush.elapsed() >= options.flush_interval {
                    match encoder.part().and_then(|part| part.flush()) {
                        Ok(()) => committed = (report.samples, encoder.messages),
                        Err(e) => fail(e, &mut failure, parts.current()),
                    }
                    last_flush = Instant::now();
                    samples_in_chunk = 0;
                }
                continue;
            }
        };
        if failure.is_none()
            && let Err(e) = write_late_metadata(&mut encoder, shared)
        {
            fail(e, &mut failure, parts.current());
        }
        if let Some(pause) = options.throttle {
            std::thread::sleep(pause);
        }
        // Refused records are never silent: the count goes into the log
        // as soon as the writer sees it grow.
        let dropped = shared.dropped.load(Ordering::Relaxed);
        if dropped > dropped_logged && failure.is_none() {
            let event = EventRecord {
                sample: next_sample,
                kind: EventKind::LogOverflow,
                detail: EventDetail::Dropped(dropped),
            };
            if let Err(e) = encoder.event(&event, crate::clock::monotonic_ns()) {
                fail(e, &mut failure, parts.current());
            }
            dropped_logged = dropped;
        }
        if let Some(tap) = &mut tap {
            tap.record(&record, report.wire_lost, dropped);
        }
        if failure.is_some() {
            continue;
        }
        let written = match &record {
            LogRecord::Sample(r) => {
                next_sample = r.sample + 1;
                report.samples += 1;
                if let Some(previous) = last_sequence {
                    report.wire_lost += r.sequence.saturating_sub(previous + 1);
                }
                if r.filled {
                    report.wire_lost += 1;
                    report.filled += 1;
                }
                last_sequence = Some(r.sequence);
                if r.host_receive_ns > 0 {
                    if let Some(previous) = last_arrival {
                        let gap = r.host_receive_ns.saturating_sub(previous);
                        if gap > STALL_NS {
                            window.stalls += 1;
                            window.longest_stall_ns = window.longest_stall_ns.max(gap);
                            report.stalls += 1;
                            report.longest_stall_ns = report.longest_stall_ns.max(gap);
                        }
                    }
                    last_arrival = Some(r.host_receive_ns);
                }
                if parts.next_split.is_some_and(|at| r.sample >= at) {
                    if let Err(e) = parts.split(&mut encoder, r.sample, options) {
                        failure = Some(e);
                        shared.failed.store(true, Ordering::Relaxed);
                        continue;
                    }
                    // This sample is counted and goes into the next part.
                    committed = (report.samples - 1, encoder.messages);
                    samples_in_chunk = 0;
                }
                gather(&mut report, &mut window, r);
                let mut result = encoder.sample(r);
                if result.is_ok() && window.samples >= rate {
                    let stats = window.to_message(report.wire_lost, dropped);
                    result = encoder.stats(&stats);
                    if let Some(tap) = &mut tap {
                        tap.stats(&stats);
                    }
                    window = StatsWindow::new(r.sample + 1);
                }
                result
            }
            LogRecord::Event(e, host_ns) => encoder.event(e, *host_ns),
        };
        if let Err(e) = written {
            fail(e, &mut failure, parts.current());
            continue;
        }
        samples_in_chunk += u64::from(matches!(record, LogRecord::Sample(_)));
        if last_flush.elapsed() >= options.flush_interval || samples_in_chunk >= samples_per_chunk {
            match encoder.part().and_then(|part| part.flush()) {
                Ok(()) => committed = (report.samples, encoder.messages),
                Err(e) => fail(e, &mut failure, parts.current()),
            }
            last_flush = Instant::now();
            samples_in_chunk = 0;
        }
    }
    report.dropped = shared.dropped.load(Ordering::Relaxed);
    if failure.is_none() {
        let mut finish = || -> mcap::McapResult<()> {
            // What the run learned after its last record: how it ended.
            write_late_metadata(&mut encoder, shared)?;
            if report.dropped > dropped_logged {
                encoder.event(
                    &EventRecord {
                        sample: next_sample,
                        kind: EventKind::LogOverflow,
                        detail: EventDetail::Dropped(report.dropped),
                    },
                    crate::clock::monotonic_ns(),
                )?;
            }
            if window.samples > 0 {
                let stats = window.to_message(report.wire_lost, report.dropped);
                encoder.stats(&stats)?;
                if let Some(tap) = &mut tap {
                    tap.stats(&stats);
                }
            }
            Ok(())
        };
        if let Err(e) = finish() {
            fail(e, &mut failure, parts.current());
        }
    }
    if failure.is_none()
        && let Some(part) = encoder.mcap.take()
    {
        match close(part, parts.current()) {
            Ok(()) => committed = (report.samples, encoder.messages),
            Err(e) => failure = Some(e),
        }
    }
    if failure.is_some()
        && let Some(first) = parts.written.first()
    {
        // A chunk whose flush failed may have reached the disk whole (the
        // failure struck the message indexes written after it): the
        // samples are what the file holds, read back, never fewer than
        // the flushes that completed.
        let held = super::reader::read_log(first).ok().and_then(|contents| {
            contents
                .salvaging()
                .decode_all::<pb::RawSample>(topics::RAW)
                .ok()
                .map(|raw| raw.len() as u64)
        });
        if let Some(held) = held {
            committed.0 = held.clamp(committed.0, report.samples);
        }
    }
    report.unwritten_samples = report.samples - committed.0;
    (report.samples, report.messages) = committed;
    report.bytes = parts
        .written
        .iter()
        .map(|p| std::fs::metadata(p).map_or(0, |m| m.len()))
        .sum();
    report.parts = parts.written;
    report.error = failure.map(|e| e.to_string());
    report
}

/// The run-wide and per-second figures a sample adds to.
fn gather(report: &mut WriterReport, window: &mut StatsWindow, r: &SampleRecord) {
    window.samples += 1;
    window.compute.add(u64::from(r.compute_ns));
    report.compute_ns.record(u64::from(r.compute_ns));
    if r.arrival_to_command_ns > 0 {
        window.latency.add(r.arrival_to_command_ns);
        if r.arrival_to_command_ns > LATE_NS {
            window.late += 1;
        }
        report.arrival_to_command_ns.record(r.arrival_to_command_ns);
    }
    if let Some((alpha, speed)) = r.cueing_error {
        report.cueing_samples += 1;
        for (axis, error) in [alpha, speed].into_iter().enumerate() {
            report.cueing[axis].0 += error * error;
            report.cueing[axis].1 = report.cueing[axis].1.max(error.abs());
        }
    }
    if r.state.is_some() && r.raw.status.any_saturated() {
        report.saturated_in_trials += 1;
    }
}

#[cfg(test)]
mod distribution_tests {
    use super::Distribution;

    #[test]
    fn quantiles_and_the_maximum_are_within_a_thousandth() {
        let mut d = Distribution::default();
        // 1 µs .. 1 ms in 1 µs steps, and one 140 ms stall.
        for k in 1..=1000u64 {
            d.record(k * 1000);
        }
        d.record(140_000_000);
        assert_eq!(d.len(), 1001);
        for (q, exact) in [(0.5, 501_000.0), (0.99, 991_000.0), (1.0, 140e6)] {
            let got = d.quantile(q);
            assert!(
                (got / exact - 1.0).abs() < 1e-3,
                "q {q}: {got} against {exact}"
            );
        }
    }
}

#[cfg(test)]
mod late_metadata_tests {
    use super::{LogHeader, LogOptions, LogWriter};
    use crate::log::read_log;

    /// Metadata added once the records have stopped, as a run adds how it
    /// ended after its loop, is in the finished file: with no record left
    /// to pop, the writer used to close without it.
    #[test]
    fn metadata_added_after_the_last_record_reaches_the_file() {
        let dir = std::env::temp_dir().join(format!("tether-late-meta-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("late.mcap");
        let header = LogHeader {
            sample_rate_hz: 1000,
            start_unix_ns: 0,
            metadata: vec![("early".into(), [("k".into(), "v".into())].into())],
            attachments: Vec::new(),
        };
        let (writer, sink) = LogWriter::start(&path, header, LogOptions::default(), None).unwrap();
        sink.add_metadata("how_it_ended", [("note".into(), "disabled".into())].into());
        let report = writer.finish(sink);
        assert_eq!(report.error, None);
        let log = read_log(&path).unwrap();
        assert_eq!(log.meta("early", "k"), Some("v"));
        assert_eq!(log.meta("how_it_ended", "note"), Some("disabled"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
