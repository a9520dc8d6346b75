//! What the loop hands the log writer: plain `Copy` values, so a record
//! crosses the lock-free queue without allocating, and the writer thread
//! does all the encoding, formatting and statistics.

use firmware_proto::BalanceSample;

use super::{FlightStatus, OperatorCommand, Phase, PlatformCommand, TrialEnd};
use crate::compensation::{PayloadFit, PayloadFitError, PlatformKinematics};
use crate::faults::Fault;
use crate::model::{BodyState, LongitudinalForces};

/// The virtual free-flight state after a sample of a running trial.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StateRecord {
    pub trial: u32,
    /// Model time at the end of the step, s.
    pub time: f64,
    pub state: BodyState,
    pub alpha: f64,
    pub speed: f64,
    /// Earth-frame x (forward) and z (down) since the trial began, m.
    pub position: [f64; 2],
    pub inside_envelope: bool,
    pub extrapolating: bool,
}

/// The simulated rig's ground truth for a sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthRecord {
    pub wingbeat_phase: f64,
    pub forces: LongitudinalForces,
    pub alpha: f64,
    pub speed: f64,
}

/// Everything the loop knew and did at one balance sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SampleRecord {
    /// Index of the sample in the run (0, 1, 2, … with nothing skipped).
    pub sample: u64,
    /// The sample as received; `sequence` widened over wraps.
    pub raw: BalanceSample,
    pub sequence: u64,
    /// Not received: stands in for a lost sample under the gap policy.
    pub filled: bool,
    pub host_receive_ns: u64,
    /// The platform's motion the loop compensated with, and the flow the
    /// insect got: loop inputs, which replay feeds back as logged.
    pub feedback: PlatformKinematics,
    pub achieved: (f64, f64),
    pub forces: LongitudinalForces,
    pub flight: FlightStatus,
    pub state: Option<StateRecord>,
    pub command: PlatformCommand,
    /// Achieved flow minus the flow the equations asked for: angle, speed.
    pub cueing_error: Option<(f64, f64)>,
    pub truth: Option<TruthRecord>,
    pub compute_ns: u32,
    /// From the sample's arrival to its command leaving; 0 where the rig
    /// runs on the sample clock in process.
    pub arrival_to_command_ns: u64,
}

/// What an event says, in a form that needs no allocation to build.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum EventDetail {
    None,
    Text(&'static str),
    TrialEnd(TrialEnd),
    Phase(Phase),
    /// A protocol segment starts, ends, is interrupted or is lost: its
    /// index, flow angle (rad) and speed (m/s).
    Segment {
        index: u32,
        mark: SegmentMark,
        alpha: f64,
        speed: f64,
    },
    /// The simulated rig's injected fault (ground truth) and its end sample.
    Injected {
        fault: Fault,
        end_sample: u64,
    },
    Flight {
        flying: bool,
    },
    /// Records the queue refused so far.
    Dropped(u64),
    /// What the payload-calibration phase found.
    PayloadCalibration(Result<PayloadFit, PayloadFitError>),
    /// A suspected step in a balance channel's bias.
    BiasJump(crate::control::BiasJump),
    Operator(OperatorCommand),
}

/// What a segment event marks. The log's text names it in its third
/// word ("segment 3 start: …"), where `fit` reads it back.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SegmentMark {
    Start,
    /// The segment is recorded; the event's sample is one past its last.
    End,
    /// Flight stopped: the attempt is void, and the segment is recorded
    /// again; `repeat` attempts were interrupted before this one.
    Interrupted {
        repeat: u32,
    },
    /// Given up; the protocol moves on.
    Lost(crate::control::SegmentLoss),
}

impl SegmentMark {
    /// The word the log's text carries.
    pub fn word(self) -> &'static str {
        match self {
            Self::Start => "start",
            Self::End => "end",
            Self::Interrupted { .. } => "interrupted",
            Self::Lost(_) => "lost",
        }
    }

    /// The mark a segment event's text names, by its word; `None` for a
    /// text that is not a segment event's.
    pub fn word_of(text: &str) -> Option<&str> {
        let mut words = text.split_whitespace();
        (words.next() == Some("segment")).then_some(())?;
        words.next()?;
        let word = words.next()?.trim_end_matches(':');
        ["start", "end", "interrupted", "lost"]
            .into_iter()
            .find(|w| *w == word)
    }
}

/// Why an event was logged; the kinds mirror `tether.v1.Event.Kind`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EventKind {
    TrialStart,
    TrialEnd,
    Phase,
    Segment,
    /// A fault and its reaction. Faults the loop finds in a sample are its
    /// own; those from outside the samples (a stalled stream, the
    /// platform) are `external`, and replay re-applies them.
    Fault {
        external: bool,
    },
    /// An operator's command (Ctrl-C, `tether ctl`); replay re-applies it.
    Operator,
    /// The link's own hold of a closed loop until it keeps up, and its
    /// release (`Operator(Hold)`, `Operator(Resume)`); replay re-applies
    /// them.
    LinkHold,
    InjectedFault,
    LogOverflow,
    Flight,
    Note,
    /// Something the experimenter should know that does not stop motion.
    Warning,
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EventRecord {
    /// For loop events, the sample that caused it. For events from outside
    /// (`applies_before_sample`), the first sample processed after it.
    pub sample: u64,
    pub kind: EventKind,
    pub detail: EventDetail,
}

impl EventRecord {
    /// Events that came from outside the samples: replay re-applies them
    /// before the sample they are stamped with.
    pub fn applies_before_sample(&self) -> bool {
        matches!(
            self.kind,
            EventKind::Operator | EventKind::LinkHold | EventKind::Fault { external: true }
        )
    }
}

/// Samples dominate the queue, so its slots are sample-sized; boxing the
/// large variant would allocate in the loop.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LogRecord {
    Sample(SampleRecord),
    /// An event and CLOCK_MONOTONIC when the loop raised it, ns.
    Event(EventRecord, u64),
}

impl LogRecord {
    /// An event raised now.
    pub fn event(event: EventRecord) -> Self {
        Self::Event(event, crate::clock::monotonic_ns())
    }
}
