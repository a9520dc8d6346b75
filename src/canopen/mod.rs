//! CANopen as both ends of the bus speak it, sans I/O but for the bus
//! itself: the CiA 301 codecs (NMT, SYNC, heartbeat, EMCY, SDO, PDO), the
//! CiA 402 drive profile, and where the frames go. Here, below both the
//! platform's master and the simulated drive, so that neither imports
//! the other for it.

pub mod bus;
pub mod cia301;
pub mod cia402;
