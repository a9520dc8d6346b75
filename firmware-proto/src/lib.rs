//! The one definition of what crosses the wire between `tether` and the
//! balance and platform firmware.
//!
//! It is `no_std` and allocation-free so that the same crate compiles
//! unchanged into microcontroller firmware. The message types, framing and
//! CAN ID map arrive with the wire-protocol work; for now the crate only
//! pins the protocol version both sides must agree on.
#![no_std]
#![forbid(unsafe_code)]

/// Version of the wire protocol. Bumped on any incompatible change, and
/// exchanged in the identity message so mismatched builds are caught at
/// connection time rather than by garbled samples.
pub const PROTOCOL_VERSION: u16 = 0;
