//! The live view in Foxglove: a WebSocket server (the Foxglove SDK's) that
//! publishes a decimated copy of what the log writes, on the log's own
//! topics and schemas, plus `foxglove.FrameTransform` poses for the 3-D
//! panel and `foxglove.Log` lines for the log panel.
//!
//! The loop never sees it. The log writer thread, which receives every
//! record anyway, hands every `decimation`-th sample, every event and the
//! per-second statistics to [`FoxgloveTap`], which only `try_send`s them
//! into a bounded queue: full means dropped and counted, never waited on.
//! A thread of its own drains the queue, encodes and publishes. The SDK
//! gives each client its own bounded queue and drops the oldest messages
//! of a client that does not read, so a stalled client costs that client
//! messages and nobody else anything.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::thread::JoinHandle;

use foxglove::schemas::{FrameTransform, Log, Quaternion, Timestamp, Vector3, log::Level};
use foxglove::{Channel, Context, PartialMetadata, RawChannel, Schema};
use tokio::sync::mpsc;

use crate::control::{EventKind, EventRecord, LogRecord, SampleRecord};
use crate::log::schema as pb;
use crate::log::{
    FILE_DESCRIPTOR_SET, MessageOut, RecordTap, event_message, sample_messages, topics,
};

/// Where the server listens unless configured otherwise: loopback only,
/// since the protocol has no authentication.
pub const DEFAULT_ADDRESS: SocketAddr = SocketAddr::V4(std::net::SocketAddrV4::new(
    std::net::Ipv4Addr::LOCALHOST,
    8765,
));

/// Samples a second the view gets unless configured otherwise: enough for
/// plots of a 20 Hz wing beat's envelope, a small fraction of 10 kHz.
pub const DEFAULT_RATE_HZ: f64 = 200.0;

/// How long the server's shutdown waits for its clients at the run's end.
const SHUTDOWN_GRACE: std::time::Duration = std::time::Duration::from_secs(1);

/// The pose topic (`foxglove.FrameTransform`) and the event lines
/// (`foxglove.Log`), beside the log's own topics.
pub const POSE_TOPIC: &str = "/tf";
pub const LOG_TOPIC: &str = "/log";

/// The frames of the 3-D view: Foxglove's `world` is z up; the log's
/// earth frame is x forward, z down; the body frame pitches with theta.
pub const WORLD_FRAME: &str = "world";
pub const EARTH_FRAME: &str = "earth";
pub const BODY_FRAME: &str = "locust";

#[derive(Clone, Debug)]
pub struct LiveViewOptions {
    pub address: SocketAddr,
    /// Samples a second published (of the balance's sample clock).
    pub rate_hz: f64,
    /// Records the queue from the writer thread holds.
    pub queue: usize,
}

impl Default for LiveViewOptions {
    fn default() -> Self {
        Self {
            address: DEFAULT_ADDRESS,
            rate_hz: DEFAULT_RATE_HZ,
            queue: 4096,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LiveViewError {
    #[error("live view: cannot start the Foxglove server on {address}: {problem}")]
    Start {
        address: SocketAddr,
        problem: String,
    },
    #[error("live view: rate_hz must be positive and finite, found {0}")]
    Rate(f64),
}

/// What the writer thread hands the publisher.
#[allow(clippy::large_enum_variant)]
enum Item {
    Sample(SampleRecord),
    Event(EventRecord, u64),
    Stats(pb::LoopStats),
}

#[derive(Default)]
struct Counters {
    forwarded: AtomicU64,
    dropped: AtomicU64,
}

/// What the live view did over a run.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LiveViewReport {
    /// Records handed to the publisher.
    pub forwarded: u64,
    /// Records the full queue refused (the publisher fell behind).
    pub dropped: u64,
}

/// The running server and its publishing thread.
pub struct LiveView {
    address: SocketAddr,
    counters: Arc<Counters>,
    thread: Option<JoinHandle<()>>,
}

/// The writer thread's end: never blocks, never fails the log.
pub struct FoxgloveTap {
    queue: mpsc::Sender<Item>,
    decimation: u64,
    counters: Arc<Counters>,
}

impl FoxgloveTap {
    fn offer(&self, item: Item) {
        match self.queue.try_send(item) {
            Ok(()) => self.counters.forwarded.fetch_add(1, Ordering::Relaxed),
            Err(_) => self.counters.dropped.fetch_add(1, Ordering::Relaxed),
        };
    }
}

impl RecordTap for FoxgloveTap {
    fn record(&mut self, record: &LogRecord, _wire_lost: u64, _log_dropped: u64) {
        match record {
            LogRecord::Sample(r) if r.sample % self.decimation == 0 => {
                self.offer(Item::Sample(*r));
            }
            LogRecord::Sample(_) => {}
            LogRecord::Event(e, host_ns) => self.offer(Item::Event(*e, *host_ns)),
        }
    }

    fn stats(&mut self, stats: &pb::LoopStats) {
        self.offer(Item::Stats(stats.clone()));
    }
}

impl LiveView {
    /// Binds the server and starts its thread; the tap goes to the log
    /// writer. `start_unix_ns` and `sample_rate_hz` stamp messages with the
    /// same log times as the log file.
    pub fn start(
        options: &LiveViewOptions,
        start_unix_ns: u64,
        sample_rate_hz: u32,
    ) -> Result<(Self, FoxgloveTap), LiveViewError> {
        if !(options.rate_hz.is_finite() && options.rate_hz > 0.0) {
            return Err(LiveViewError::Rate(options.rate_hz));
        }
        let rate = f64::from(sample_rate_hz.max(1));
        let decimation = (rate / options.rate_hz).round().max(1.0) as u64;
        let (sender, receiver) = mpsc::channel(options.queue.max(1));
        let (started_tx, started_rx) = std::sync::mpsc::sync_channel(1);
        let address = options.address;
        let clock = Clock {
            start_unix_ns,
            period_ns: 1e9 / rate,
        };
        let thread = std::thread::Builder::new()
            .name("tether-foxglove".into())
            .spawn(move || serve(address, clock, receiver, started_tx))
            .map_err(|e| LiveViewError::Start {
                address,
                problem: format!("cannot start its thread: {e}"),
            })?;
        let bound = match started_rx.recv() {
            Ok(Ok(bound)) => bound,
            Ok(Err(problem)) => {
                let _ = thread.join();
                return Err(LiveViewError::Start { address, problem });
            }
            Err(_) => {
                let _ = thread.join();
                return Err(LiveViewError::Start {
                    address,
                    problem: "its thread ended before it bound".into(),
                });
            }
        };
        let counters = Arc::new(Counters::default());
        Ok((
            Self {
                address: bound,
                counters: Arc::clone(&counters),
                thread: Some(thread),
            },
            FoxgloveTap {
                queue: sender,
                decimation,
                counters,
            },
        ))
    }

    /// The address the server listens on (the real port where 0 was asked).
    pub fn address(&self) -> SocketAddr {
        self.address
    }

    /// Waits for the publisher to end (once the tap is dropped, with the
    /// log writer) and stops the server.
    pub fn finish(mut self) -> LiveViewReport {
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
        LiveViewReport {
            forwarded: self.counters.forwarded.load(Ordering::Relaxed),
            dropped: self.counters.dropped.load(Ordering::Relaxed),
        }
    }
}

#[derive(Clone, Copy)]
struct Clock {
    start_unix_ns: u64,
    period_ns: f64,
}

impl Clock {
    fn log_time(&self, sample: u64) -> u64 {
        self.start_unix_ns + (sample as f64 * self.period_ns).round() as u64
    }
}

fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new(
        u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX),
        (ns % 1_000_000_000) as u32,
    )
}

/// The publisher's channels, on a context of its own so nothing else in
/// the process (or the SDK's global context) mixes in.
struct Publisher {
    clock: Clock,
    raw: Vec<((&'static str, &'static str), Arc<RawChannel>)>,
    pose: Channel<FrameTransform>,
    log: Channel<Log>,
    buffer: Vec<u8>,
}

impl Publisher {
    fn new(context: &Arc<Context>, clock: Clock) -> Result<Self, String> {
        let mut raw = Vec::with_capacity(topics::ALL.len());
        for topic in topics::ALL {
            let channel = context
                .channel_builder(topic.0)
                .message_encoding("protobuf")
                .schema(Schema::new(topic.1, "protobuf", FILE_DESCRIPTOR_SET))
                .build_raw()
                .map_err(|e| format!("channel {}: {e}", topic.0))?;
            raw.push((topic, channel));
        }
        Ok(Self {
            clock,
            raw,
            pose: context.channel_builder(POSE_TOPIC).build(),
            log: context.channel_builder(LOG_TOPIC).build(),
            buffer: Vec::with_capacity(512),
        })
    }

    fn publish(&mut self, item: &Item) {
        match item {
            Item::Sample(r) => {
                let _ = sample_messages(r, self);
                if let Some(state) = &r.state {
                    self.pose(r.sample, state.state[3], state.position);
                }
            }
            Item::Event(e, host_ns) => {
                let message = event_message(e, *host_ns);
                let _ = self.put(topics::EVENTS, e.sample, &message);
                if self.log.has_sinks() {
                    let time = self.clock.log_time(e.sample);
                    self.log.log_with_meta(
                        &Log {
                            timestamp: Some(timestamp(time)),
                            level: level(e) as i32,
                            message: format!(
                                "sample {}: {:?} {}",
                                e.sample,
                                message.kind(),
                                message.text
                            ),
                            name: "tether".into(),
                            file: String::new(),
                            line: 0,
                        },
                        PartialMetadata::with_log_time(time),
                    );
                }
            }
            Item::Stats(stats) => {
                let _ = self.put(topics::STATS, stats.first_sample, stats);
            }
        }
    }

    /// The body's pose in the earth frame (x forward, z down; pitch about
    /// the right-wing y axis, nose up positive), and the earth frame in
    /// Foxglove's z-up world: a half turn about x.
    fn pose(&self, sample: u64, theta: f64, position: [f64; 2]) {
        if !self.pose.has_sinks() {
            return;
        }
        let time = self.clock.log_time(sample);
        let transforms = [
            FrameTransform {
                timestamp: Some(timestamp(time)),
                parent_frame_id: WORLD_FRAME.into(),
                child_frame_id: EARTH_FRAME.into(),
                translation: Some(Vector3::default()),
                rotation: Some(Quaternion {
                    x: 1.0,
                    y: 0.0,
                    z: 0.0,
                    w: 0.0,
                }),
            },
            FrameTransform {
                timestamp: Some(timestamp(time)),
                parent_frame_id: EARTH_FRAME.into(),
                child_frame_id: BODY_FRAME.into(),
                translation: Some(Vector3 {
                    x: position[0],
                    y: 0.0,
                    z: position[1],
                }),
                rotation: Some(pitch_quaternion(theta)),
            },
        ];
        for transform in &transforms {
            self.pose
                .log_with_meta(transform, PartialMetadata::with_log_time(time));
        }
    }
}

impl MessageOut for Publisher {
    type Error = std::convert::Infallible;
    fn put<M: prost::Message>(
        &mut self,
        topic: (&str, &str),
        sample: u64,
        message: &M,
    ) -> Result<(), Self::Error> {
        let Some((_, channel)) = self.raw.iter().find(|(t, _)| *t == topic) else {
            return Ok(());
        };
        // Nobody subscribed: nothing to encode.
        if !channel.has_sinks() {
            return Ok(());
        }
        self.buffer.clear();
        if message.encode(&mut self.buffer).is_ok() {
            channel.log_with_meta(
                &self.buffer,
                PartialMetadata::with_log_time(self.clock.log_time(sample)),
            );
        }
        Ok(())
    }
}

/// A pitch of `theta` (rad) about the body's y axis.
fn pitch_quaternion(theta: f64) -> Quaternion {
    Quaternion {
        x: 0.0,
        y: (0.5 * theta).sin(),
        z: 0.0,
        w: (0.5 * theta).cos(),
    }
}

fn level(e: &EventRecord) -> Level {
    match e.kind {
        EventKind::Fault { .. } => Level::Error,
        EventKind::InjectedFault | EventKind::LogOverflow | EventKind::Warning => Level::Warning,
        _ => Level::Info,
    }
}

/// The publisher thread: a single-threaded runtime, so the server takes
/// one thread of the machine and no more, at a low priority, so that on
/// a busy machine the view waits rather than the loop's helpers.
fn serve(
    address: SocketAddr,
    clock: Clock,
    mut queue: mpsc::Receiver<Item>,
    started: std::sync::mpsc::SyncSender<Result<SocketAddr, String>>,
) {
    // Best effort: at normal priority it still works.
    let _ = crate::rt::lower_thread_priority(10);
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(runtime) => runtime,
        Err(e) => {
            let _ = started.send(Err(format!("cannot build its runtime: {e}")));
            return;
        }
    };
    runtime.block_on(async move {
        let context = Context::new();
        let mut publisher = match Publisher::new(&context, clock) {
            Ok(p) => p,
            Err(e) => {
                let _ = started.send(Err(e));
                return;
            }
        };
        let server = context
            .websocket_server()
            .name(format!("tether {}", env!("CARGO_PKG_VERSION")))
            .bind(address.ip().to_string(), address.port())
            .start()
            .await;
        let handle = match server {
            Ok(handle) => handle,
            Err(e) => {
                let _ = started.send(Err(e.to_string()));
                return;
            }
        };
        let _ = started.send(Ok(SocketAddr::new(address.ip(), handle.port())));
        while let Some(item) = queue.recv().await {
            publisher.publish(&item);
        }
        // A client that does not read would hold the server's shutdown
        // (and so the run's end) until its socket gives up: it gets a
        // moment to take the close, then its tasks are dropped.
        let _ = tokio::time::timeout(SHUTDOWN_GRACE, handle.stop().wait()).await;
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pitch_quaternion_is_nalgebras_rotation_about_y() {
        for theta in [-1.0, -0.2, 0.0, 0.3, 1.2] {
            let q = pitch_quaternion(theta);
            let expected = nalgebra::UnitQuaternion::from_euler_angles(0.0, theta, 0.0);
            let e = expected.quaternion();
            for (got, want) in [(q.x, e.i), (q.y, e.j), (q.z, e.k), (q.w, e.w)] {
                assert!(
                    (got - want).abs() < 1e-12,
                    "theta {theta}: {q:?} against {e:?}"
                );
            }
            // Nose up for positive theta: body x points to -z (up) in the
            // z-down earth frame.
            let nose = expected * nalgebra::Vector3::x();
            assert!((nose.z + theta.sin()).abs() < 1e-12);
        }
    }

    #[test]
    fn a_bad_rate_is_refused() {
        let options = LiveViewOptions {
            rate_hz: 0.0,
            ..LiveViewOptions::default()
        };
        assert!(matches!(
            LiveView::start(&options, 0, 10_000),
            Err(LiveViewError::Rate(_))
        ));
    }
}
