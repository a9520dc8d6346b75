//! `tether`: a hardware-in-the-loop controller for tethered-insect flight
//! rigs, and the offline tools that build and analyse the models it flies.
//!
//! Each stage of the data flow has its own module, in the order a sample
//! takes them: [`balance`] reads and calibrates the balance's stream,
//! [`run`] drives the loop over a link, [`control`] is the loop core
//! (session, experiment, the records it hands the log), [`compensation`]
//! subtracts the payload, [`model`] and [`ode`] hold the physics,
//! [`cueing`] turns the state into stage commands, [`platform`] sends
//! them, and [`log`] stores everything as MCAP. Below them, [`stages`]
//! and [`canopen`] are vocabulary both the controller and the simulated
//! rig ([`simulated_rig`]) speak. `docs/architecture.md` walks the sample's path.

// Index loops over small fixed arrays read like the equations they code.
#![allow(clippy::needless_range_loop)]

pub mod analysis;
pub mod balance;
pub mod canopen;
pub mod cli;
pub mod clock;
pub mod compensation;
pub mod control;
pub mod cueing;
pub mod faults;
pub mod files;
pub mod fit;
pub mod live;
pub mod log;
pub mod model;
pub mod ode;
pub mod offline;
pub mod platform;
pub mod plot;
pub mod rig;
pub mod rt;
pub mod run;
pub mod simulated_rig;
pub mod stages;
