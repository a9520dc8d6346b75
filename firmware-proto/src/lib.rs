//! The one definition of what crosses the wire between `tether` and the
//! balance and platform firmware.
//!
//! It is `no_std` and allocation-free so that the same crate compiles
//! unchanged into microcontroller firmware: every buffer is the caller's.
//! Messages are serde types encoded with postcard; on serial links each
//! message travels in a versioned, CRC-checked COBS frame ([`serial`]).
//! The byte-level format is written down in `WIRE-FORMAT.md` and pinned by
//! `test-vectors.txt`, so firmware in any language can be checked.
#![no_std]
#![forbid(unsafe_code)]

pub mod can;
pub mod latch;
pub mod messages;
pub mod serial;

pub use messages::*;

/// Version of the wire protocol: the first byte of every serial frame, and
/// a field of the identity message. A frame of another version is
/// rejected as such, not misread. 3: the latch brakes the line to rest
/// where 2 held it (`latch`), so a host refuses a version-2 platform,
/// whose stages it would misjudge after every long gap.
pub const PROTOCOL_VERSION: u8 = 3;
