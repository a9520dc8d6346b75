//! The integration tests that can share a process, in one binary: one
//! link instead of one per file (each file is a module, named as the
//! file was). The tests that install their own global allocator, run
//! in the VM, time the machine's real serial path, or watch all of its
//! shared memory stay binaries of their own (Cargo.toml lists them). Select a file's tests by its module:
//! `cargo test --release --test suite -- fit::`.

mod common;

#[path = "analyze.rs"]
mod analyze;
#[path = "bad_config.rs"]
mod bad_config;
#[path = "bad_model.rs"]
mod bad_model;
#[path = "bias_jump.rs"]
mod bias_jump;
#[path = "check.rs"]
mod check;
#[path = "cia402.rs"]
mod cia402;
#[path = "cli_run.rs"]
mod cli_run;
#[path = "cli_sim.rs"]
mod cli_sim;
#[path = "closed_loop.rs"]
mod closed_loop;
#[path = "cueing.rs"]
mod cueing;
#[path = "exit_codes.rs"]
mod exit_codes;
#[path = "fit.rs"]
mod fit;
#[path = "flight_detection.rs"]
mod flight_detection;
#[path = "gap_recovery.rs"]
mod gap_recovery;
#[path = "layering.rs"]
mod layering;
#[path = "link_core.rs"]
mod link_core;
#[path = "live.rs"]
mod live;
#[path = "live_foxglove.rs"]
mod live_foxglove;
#[path = "log_damage.rs"]
mod log_damage;
#[path = "log_export.rs"]
mod log_export;
#[path = "log_losses.rs"]
mod log_losses;
#[path = "log_replay.rs"]
mod log_replay;
#[path = "log_salvage.rs"]
mod log_salvage;
#[path = "log_split.rs"]
mod log_split;
#[path = "low_rate_returns.rs"]
mod low_rate_returns;
#[path = "mock_process.rs"]
mod mock_process;
#[path = "payload_calibration.rs"]
mod payload_calibration;
#[path = "payload_compensation.rs"]
mod payload_compensation;
#[path = "protocol_flight.rs"]
mod protocol_flight;
#[path = "python_firmware.rs"]
mod python_firmware;
#[path = "readme.rs"]
mod readme;
#[path = "run_devices.rs"]
mod run_devices;
#[path = "run_model.rs"]
mod run_model;
#[path = "run_serial.rs"]
mod run_serial;
#[path = "seed_dynamics.rs"]
mod seed_dynamics;
#[path = "session_safety.rs"]
mod session_safety;
#[path = "setpoint_latch.rs"]
mod setpoint_latch;
#[path = "sim_rig.rs"]
mod sim_rig;
#[path = "stages_config.rs"]
mod stages_config;
#[path = "stream_faults.rs"]
mod stream_faults;
#[path = "table2_transcription.rs"]
mod table2_transcription;
