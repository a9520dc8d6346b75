//! Everything between the balance's wire and the samples the loop uses:
//! stream decoding with full loss accounting, and (next) the serial and
//! CAN drivers and calibration.

mod serial;
mod stream;

pub use serial::{BalanceError, BalanceSource, SerialBalance};

pub use stream::{ReceivedSample, SampleOrder, SequenceTracker, SerialSampleDecoder, StreamStats};
