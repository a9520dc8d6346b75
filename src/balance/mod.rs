//! Everything between the balance's wire and the wrench the loop uses:
//! stream decoding with full loss accounting, the serial driver, and the
//! calibration from counts to body-axis forces.

mod ati_cal;
mod calibration;
mod can;
mod gaps;
mod rdt;
mod serial;
mod stream;

pub use ati_cal::{AtiCalError, AtiCalibration, force_unit_newtons, torque_unit_newton_metres};
pub use calibration::{Calibration, SensorMount, Wrench, pitch_rotation};
pub use can::{CanBalance, CanLayout, CanRateRefused, CanSampleWriter, check_can_rate};
pub use gaps::{GapFill, GapFiller, StreamPolicy, StreamVerdict};
pub use rdt::{
    RDT_PORT, RDT_RECORD_LEN, RdtBalance, RdtCommand, RdtDecoder, RdtRecord, RdtRequest,
    RdtSocketOptions, RdtStats, sample_status as rdt_sample_status, status_word as rdt_status_word,
};
pub use serial::{BalanceError, BalanceSource, SerialBalance};
pub use stream::{
    ReceivedSample, SampleOrder, SequenceTracker, SerialSampleDecoder, StreamAccounting,
    StreamStats, extend_sequence_24, extend_sequence_32,
};
