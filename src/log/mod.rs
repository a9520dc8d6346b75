//! The run log: one MCAP file per run, protobuf messages whose schemas
//! travel in the file, so Foxglove and the PyPI `mcap` readers decode it
//! without anything of ours.
//!
//! The loop never touches the file: it pushes `Copy` records into a
//! bounded lock-free queue ([`LogSink`]) and a writer thread of its own
//! encodes, compresses and flushes them ([`writer`]). Every loss is
//! counted and logged; reading ([`reader`]) tolerates a file cut short by
//! a crash and says how much is missing.

mod fast_decode;
mod lz4_frame;
pub mod reader;
pub mod recover;
pub mod writer;

pub use reader::{LogContents, LogReadError, read_log};
pub use writer::{
    LogCompression, LogHeader, LogOptions, LogSink, LogTrouble, LogWriteError, LogWriter,
    MessageOut, OverflowPolicy, RecordTap, StateTrajectory, TapFactory, WriterReport,
    event_message, sample_messages, write_state_log,
};

/// The generated message types of `tether.proto`.
pub mod schema {
    #![allow(clippy::all, missing_docs)]
    include!(concat!(env!("OUT_DIR"), "/tether.v1.rs"));

    impl RawSample {
        /// The six channels, Fx Fy Fz Mx My Mz, as the balance sent them.
        pub fn counts(&self) -> [i32; 6] {
            [
                self.fx_counts,
                self.fy_counts,
                self.fz_counts,
                self.mx_counts,
                self.my_counts,
                self.mz_counts,
            ]
        }
    }
}

/// The FileDescriptorSet of `tether.proto`, as each MCAP schema embeds it.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/tether.fds"));

/// The revision the binary was built from.
pub const GIT_REVISION: &str = env!("TETHER_GIT_REVISION");

/// The channels of a log: topic and the message type on it.
pub mod topics {
    pub const RAW: (&str, &str) = ("/balance/raw", "tether.v1.RawSample");
    pub const WRENCH: (&str, &str) = ("/body/wrench", "tether.v1.Wrench");
    pub const STATE: (&str, &str) = ("/flight/state", "tether.v1.State");
    pub const COMMAND: (&str, &str) = ("/platform/command", "tether.v1.PlatformCommand");
    pub const FEEDBACK: (&str, &str) = ("/platform/feedback", "tether.v1.PlatformFeedback");
    pub const CUEING: (&str, &str) = ("/cueing/error", "tether.v1.CueingError");
    pub const FLIGHT: (&str, &str) = ("/flight/detector", "tether.v1.Flight");
    pub const STATS: (&str, &str) = ("/loop/stats", "tether.v1.LoopStats");
    pub const EVENTS: (&str, &str) = ("/events", "tether.v1.Event");
    pub const TRUTH: (&str, &str) = ("/sim/truth", "tether.v1.Truth");
    pub const ALL: [(&str, &str); 10] = [
        RAW, WRENCH, STATE, COMMAND, FEEDBACK, CUEING, FLIGHT, STATS, EVENTS, TRUTH,
    ];
}
