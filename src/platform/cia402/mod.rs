//! A CANopen CiA 402 master in cyclic synchronous position mode, behind
//! the [`Platform`](super::Platform) trait.

pub mod budget;
pub mod cia301;
pub mod drive;
