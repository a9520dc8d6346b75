//! `tether`: a hardware-in-the-loop controller for tethered-insect flight
//! rigs, and the offline tools that build and analyse the models it flies.
//!
//! Each stage of the data flow has its own module: [`model`] holds the
//! physics (force model, equations of motion, equilibria), [`ode`] the
//! integrators, [`offline`] the `tether sim` scenarios, [`plot`] the
//! figures, [`analysis`] the stability analysis and [`cli`] the command
//! line.

// Index loops over small fixed arrays read like the equations they code.
#![allow(clippy::needless_range_loop)]

pub mod analysis;
pub mod balance;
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
pub mod sim;
pub mod stages;
