//! Everything between the balance's wire and the wrench the loop uses:
//! stream decoding with full loss accounting, the serial driver, and the
//! calibration from counts to body-axis forces.

mod calibration;
mod can;
mod gaps;
mod serial;
mod stream;

pub use calibration::{Calibration, SensorMount, Wrench, pitch_rotation};
pub use can::{CanBalance, CanLayout, CanSampleWriter, check_can_rate};
pub use gaps::{GapFill, GapFiller, StreamPolicy, StreamVerdict};
pub use serial::{BalanceError, BalanceSource, SerialBalance};
pub use stream::{
    ReceivedSample, SampleOrder, SequenceTracker, SerialSampleDecoder, StreamAccounting,
    StreamStats, extend_sequence_24, extend_sequence_32,
};
