//! Every key of the simulated rig's config given a bad value, one at a
//! time: each is refused before anything moves, with an error that names
//! the file and the key. (The model files' keys have their own tests in
//! `src/model/file.rs`.)

use std::path::Path;

use tether_rig::control::{ExperimentInputs, ExperimentPlan, FirstTrial, build_experiment};
use tether_rig::rig::RigSpec;

const SIM: &str = include_str!("../rig-config/sim.toml");

/// `(line as in sim.toml, its bad replacement, what the error must name)`.
const CASES: &[(&str, &str, &str)] = &[
    (
        "sample_rate_hz = 10000\n",
        "sample_rate_hz = 10000\n[balance.full_scale]\nforce_N = 1.0\nmoment_N_m = 0.1\n",
        "balance.full_scale",
    ),
    (
        "sample_rate_hz = 10000",
        "sample_rate_hz = 0",
        "balance.sample_rate_hz",
    ),
    (
        "sample_rate_hz = 10000",
        "sample_rate_hz = \"fast\"",
        "sample_rate_hz",
    ),
    (
        "locust = \"G\"",
        "locust = \"no-such-locust.toml\"",
        "no-such-locust.toml",
    ),
    ("seed = 1", "seed = -1", "seed"),
    (
        "actuators = \"realistic\"",
        "actuators = \"magic\"",
        "actuators",
    ),
    ("clock_ppm = 20.0", "clock_ppm = 1e6", "sim.clock_ppm"),
    (
        "frequency_wander = 0.015",
        "frequency_wander = 0.7",
        "sim.locust_behaviour.frequency_wander",
    ),
    (
        "frequency_wander_time_s = 2.0",
        "frequency_wander_time_s = 0.0",
        "sim.locust_behaviour.frequency_wander_time_s",
    ),
    (
        "turbulence_rms = { x_N = 2e-4, z_N = 2e-4, m_N_m = 5e-6 }",
        "turbulence_rms = { x_N = -2e-4, z_N = 2e-4, m_N_m = 5e-6 }",
        "sim.locust_behaviour.turbulence_rms.x_N",
    ),
    (
        "turbulence_rms = { x_N = 2e-4, z_N = 2e-4, m_N_m = 5e-6 }",
        "turbulence_rms = { x_N = 2e-4, z_N = 2e-4 }",
        "m_N_m",
    ),
    (
        "turbulence_cutoff_hz = 50.0",
        "turbulence_cutoff_hz = -50.0",
        "sim.locust_behaviour.turbulence_cutoff_hz",
    ),
    (
        "drift_rms = { x_N = 5e-4, z_N = 5e-4, m_N_m = 1e-5 }",
        "drift_rms = { x_N = 5e-4, z_N = nan, m_N_m = 1e-5 }",
        "sim.locust_behaviour.drift_rms.z_N",
    ),
    (
        "drift_time_s = 30.0",
        "drift_time_s = 0.0",
        "sim.locust_behaviour.drift_time_s",
    ),
    (
        "rest_bouts_s = [[0.0, 8.0], [20.0, 22.0]]",
        "rest_bouts_s = [[0.0, 8.0], [22.0, 20.0]]",
        "sim.locust_behaviour.rest_bouts_s[1]",
    ),
    (
        "noise_counts = 20.0",
        "noise_counts = -1.0",
        "sim.sensor.noise_counts",
    ),
    (
        "counts_per_N = 2e7",
        "counts_per_N = 0.0",
        "sim.sensor.counts_per_N",
    ),
    (
        "counts_per_N_m = 1e9",
        "counts_per_N_m = -1e9",
        "sim.sensor.counts_per_N_m",
    ),
    (
        "bias_force_N = [2e-3, -1e-3, 3e-3]",
        "bias_force_N = [2e-3, inf, 3e-3]",
        "sim.sensor.bias_force_N",
    ),
    (
        "bias_force_N = [2e-3, -1e-3, 3e-3]",
        "bias_force_N = [2e-3, -1e-3]",
        "bias_force_N",
    ),
    (
        "bias_moment_N_m = [2e-5, -3e-5, 1e-5]",
        "bias_moment_N_m = [2e-5, nan, 1e-5]",
        "sim.sensor.bias_moment_N_m",
    ),
    (
        "bias_drift_force_N_per_sqrt_s = 1e-6",
        "bias_drift_force_N_per_sqrt_s = -1e-6",
        "sim.sensor.bias_drift_force_N_per_sqrt_s",
    ),
    (
        "bias_drift_moment_N_m_per_sqrt_s = 1e-8",
        "bias_drift_moment_N_m_per_sqrt_s = -1e-8",
        "sim.sensor.bias_drift_moment_N_m_per_sqrt_s",
    ),
    ("mass_kg = 2.032e-3", "mass_kg = 0.0", "sim.payload.mass_kg"),
    (
        "centre_of_mass_m = [0.015, 0.0, 0.005]",
        "centre_of_mass_m = [0.015, nan, 0.005]",
        "sim.payload.centre_of_mass_m",
    ),
    (
        "pitch_inertia_kg_m2 = 5.48e-7",
        "pitch_inertia_kg_m2 = -5.48e-7",
        "sim.payload.pitch_inertia_kg_m2",
    ),
    (
        "pitch_deg = 0.0",
        "pitch_deg = 120.0",
        "sim.mount.pitch_deg",
    ),
    (
        "centre_of_mass_m = [0.012, 0.0, 0.004]",
        "centre_of_mass_m = [0.012, 0.0, inf]",
        "sim.mount.centre_of_mass_m",
    ),
    (
        "angles_deg = [-20.0, 5.0, 30.0]",
        "angles_deg = [-20.0, 5.0]",
        "payload_calibration.angles_deg",
    ),
    (
        "angles_deg = [-20.0, 5.0, 30.0]",
        "angles_deg = [-20.0, 5.0, 60.0]",
        "payload_calibration.angles_deg",
    ),
    // Three holds, two angles: the payload's fit could not separate its
    // unknowns, and the run would fail after the holds (exit 14).
    (
        "angles_deg = [-20.0, 5.0, 30.0]",
        "angles_deg = [5.0, 5.0, 30.0]",
        "payload_calibration.angles_deg",
    ),
    (
        "settle_s = 0.2",
        "settle_s = -0.2",
        "payload_calibration.settle_s",
    ),
    ("hold_s = 1.0", "hold_s = 0.0", "payload_calibration.hold_s"),
    ("gap_fill = \"hold\"", "gap_fill = \"guess\"", "gap_fill"),
    (
        "max_gap_s = 0.005",
        "max_gap_s = -0.005",
        "stream.max_gap_s",
    ),
    (
        "max_gap_s = 0.005",
        "max_gap_s = 0.5",
        "stream.good_fraction_window_s",
    ),
    (
        "min_good_fraction = 0.5",
        "min_good_fraction = 50",
        "stream.min_good_fraction",
    ),
    (
        "good_fraction_window_s = 0.1",
        "good_fraction_window_s = 0.0",
        "stream.good_fraction_window_s",
    ),
    ("max_gap_s = 0.005", "max_gap_ms = 5", "max_gap_ms"),
    (
        "pitch_rate_deg_per_s = 60.0",
        "pitch_rate_deg_per_s = nan",
        "payload_calibration.pitch_rate_deg_per_s",
    ),
    (
        "pitch_acceleration_deg_per_s2 = 500.0",
        "pitch_acceleration_deg_per_s2 = 0.0",
        "payload_calibration.pitch_acceleration_deg_per_s2",
    ),
    (
        "clock_ppm = 20.0",
        "clock_ppm = 20.0\nsetpoint_latency_samples = 0",
        "sim.setpoint_latency_samples",
    ),
    // A fixed-length array with an element too many (serde's arrays
    // ignored the extra one).
    (
        "centre_of_mass_m = [0.015, 0.0, 0.005]",
        "centre_of_mass_m = [0.015, 0.0, 0.005, 99]",
        "centre_of_mass_m",
    ),
    (
        "centre_of_mass_m = [0.012, 0.0, 0.004]",
        "centre_of_mass_m = [0.012, 0.0, 0.004, 99]",
        "centre_of_mass_m",
    ),
    (
        "bias_force_N = [2e-3, -1e-3, 3e-3]",
        "bias_force_N = [2e-3, -1e-3, 3e-3, 0.0]",
        "bias_force_N",
    ),
    (
        "bias_moment_N_m = [2e-5, -3e-5, 1e-5]",
        "bias_moment_N_m = [2e-5, -3e-5]",
        "bias_moment_N_m",
    ),
    (
        "rest_bouts_s = [[0.0, 8.0], [20.0, 22.0]]",
        "rest_bouts_s = [[0.0, 8.0, 9.0], [20.0, 22.0]]",
        "rest_bouts_s",
    ),
    // Physically absurd magnitudes: an exponent too many.
    (
        "counts_per_N = 2e7",
        "counts_per_N = 1e300",
        "sim.sensor.counts_per_N",
    ),
    (
        "counts_per_N_m = 1e9",
        "counts_per_N_m = 1e-300",
        "sim.sensor.counts_per_N_m",
    ),
    (
        "settle_s = 0.2",
        "settle_s = 1e300",
        "payload_calibration.settle_s",
    ),
    ("hold_s = 1.0", "hold_s = 1e6", "payload_calibration.hold_s"),
    // An unknown key is a typo until proven otherwise.
    ("seed = 1", "seed = 1\nsede = 2", "sede"),
    (
        "hold_s = 1.0",
        "hold_s = 1.0\nhold_time_s = 2.0",
        "hold_time_s",
    ),
];

/// What a refusal of `bad` (in place of `good`) must say is allowed,
/// where the edit is one of issue 29's: an array of another length must
/// say the length (`good`'s innermost array's), and an absurd magnitude
/// (a hundred orders or more off) the plausible range.
fn what_is_allowed(good: &str, bad: &str) -> Option<String> {
    let (key, good) = good.split_once(" = ")?;
    let (_, bad) = bad.split_once(" = ")?;
    // The one list of numbers whose length is free (3 to 8 angles).
    if key == "angles_deg" {
        return None;
    }
    let innermost = |v: &str| {
        let inner = v.trim_start_matches('[').split(']').next().unwrap_or("");
        inner.split(',').count()
    };
    if good.starts_with('[') {
        let wanted = innermost(good);
        return (innermost(bad) != wanted)
            .then(|| format!("expected an array of {wanted} numbers"));
    }
    let (good, bad): (f64, f64) = (good.parse().ok()?, bad.parse().ok()?);
    let orders = (bad.abs() / good.abs()).log10().abs();
    (good != 0.0 && bad != 0.0 && orders >= 100.0).then(|| "plausible range".to_string())
}

/// Each case's edit of its config must be refused with an error naming
/// the config and the key, and saying what is allowed (an array's length,
/// a number's plausible range); returns what was not.
fn unrefused<'a>(
    cases: impl Iterator<Item = (&'a str, &'a str, &'a str, &'a str, &'a str)>,
) -> Vec<String> {
    let mut failures = Vec::new();
    for (base, name, good, bad, key) in cases {
        assert!(base.contains(good), "{name} no longer has {good:?}");
        let text = base.replacen(good, bad, 1);
        match RigSpec::parse(&text, Path::new(name)) {
            Ok(_) => failures.push(format!("{name}: {bad:?} was accepted")),
            Err(e) => {
                let message = e.to_string();
                if !(message.contains(name) && message.contains(key)) {
                    failures.push(format!(
                        "{name}: {bad:?}: {message:?} does not name {key:?}"
                    ));
                }
                if let Some(allowed) = what_is_allowed(good, bad)
                    && !message.contains(&allowed)
                {
                    failures.push(format!(
                        "{name}: {bad:?}: {message:?} does not say {allowed:?}"
                    ));
                }
            }
        }
    }
    failures
}

#[test]
fn every_bad_value_is_refused_naming_the_file_and_the_key() {
    let name = "rig-config/sim.toml";
    assert!(
        RigSpec::parse(SIM, Path::new(name)).is_ok(),
        "the config itself must load"
    );
    let failures = unrefused(
        CASES
            .iter()
            .map(|(good, bad, key)| (SIM, name, *good, *bad, *key)),
    );
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    println!(
        "{} bad values refused, each naming sim.toml and its key",
        CASES.len()
    );
}

const RIG_SERIAL: &str = include_str!("../rig-config/rig-serial.toml");
const RIG_CAN: &str = include_str!("../rig-config/rig-can.toml");

/// The real rigs' keys: `(config, line as in it, bad replacement, what the
/// error must name)`.
const REAL_CASES: &[(&str, &str, &str, &str)] = &[
    (
        "serial",
        "counts_per_N = 2e7",
        "counts_per_N = 1e300",
        "balance.calibration.counts_per_N",
    ),
    (
        "serial",
        "force_N = 0.419",
        "force_N = 1e300",
        "balance.full_scale.force_N",
    ),
    (
        "can",
        "moment_N_m = 0.00839",
        "moment_N_m = 1e300",
        "balance.full_scale.moment_N_m",
    ),
    (
        "serial",
        "bias_force_N = [2e-3, -1e-3, 3e-3]",
        "bias_force_N = [2e-3, -1e-3, 3e-3, 1.0]",
        "bias_force_N",
    ),
    (
        "can",
        "bias_moment_N_m = [2e-5, -3e-5, 1e-5]",
        "bias_moment_N_m = [2e-5, -3e-5, 1e-5, 1e-5]",
        "bias_moment_N_m",
    ),
    (
        "serial",
        "centre_of_mass_m = [0.015, 0.0, 0.005]",
        "centre_of_mass_m = [0.015, 0.0, 0.005, 99]",
        "centre_of_mass_m",
    ),
    (
        "can",
        "limits_rad = [-0.6, 0.6]",
        "limits_rad = [-0.6, 0.6, 0.7]",
        "limits_rad",
    ),
    (
        "serial",
        "model = \"G\"",
        "model = \"no-such.toml\"",
        "flight.model",
    ),
    ("serial", "model = \"G\"\n", "", "model"),
    (
        "serial",
        "path = \"/dev/ttyUSB0\"",
        "path = \"\"",
        "balance.serial.path",
    ),
    ("serial", "path = \"/dev/ttyUSB0\"", "path = 7", "path"),
    (
        "serial",
        "baud = 3000000\n\n[balance.calibration]",
        "baud = 0\n\n[balance.calibration]",
        "balance.serial.baud",
    ),
    (
        "serial",
        "[balance.serial]",
        "[balance.serial_port]",
        "serial_port",
    ),
    (
        "serial",
        "force_N = 0.419",
        "force_N = 0.0",
        "balance.full_scale.force_N",
    ),
    (
        "can",
        "moment_N_m = 0.00839",
        "moment_N_m = -0.00839",
        "balance.full_scale.moment_N_m",
    ),
    ("serial", "moment_N_m = 0.00839\n", "", "moment_N_m"),
    (
        "serial",
        "[balance.full_scale]",
        "[balance.rated_range]",
        "rated_range",
    ),
    (
        "can",
        "force_N = 0.419\nmoment_N_m = 0.00839\n",
        "",
        "balance.full_scale",
    ),
    (
        "serial",
        "counts_per_N = 2e7",
        "counts_per_N = 0.0",
        "balance.calibration.counts_per_N",
    ),
    (
        "serial",
        "counts_per_N_m = 1e9",
        "counts_per_N_m = -1e9",
        "balance.calibration.counts_per_N_m",
    ),
    (
        "serial",
        "    [0.01, 0.008, 0.006, 0.004, 0.002, 1.0],\n",
        "",
        "balance.calibration.matrix",
    ),
    (
        "serial",
        "[0.01, 0.008, 0.006, 0.004, 0.002, 1.0]",
        "[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]",
        "singular",
    ),
    (
        "serial",
        "[0.01, 0.008, 0.006, 0.004, 0.002, 1.0]",
        "[0.01, 0.008, 0.006, 0.004, 1.0]",
        "balance.calibration.matrix",
    ),
    (
        "serial",
        "[0.01, 0.008, 0.006, 0.004, 0.002, 1.0]",
        "[0.01, 0.008, 0.006, 0.004, 0.002, nan]",
        "balance.calibration.matrix",
    ),
    (
        "serial",
        "bias_force_N = [2e-3, -1e-3, 3e-3]",
        "bias_force_N = [2e-3, -1e-3]",
        "bias_force_N",
    ),
    (
        "serial",
        "bias_moment_N_m = [2e-5, -3e-5, 1e-5]",
        "bias_moment_N_m = [2e-5, -3e-5, nan]",
        "balance.calibration.bias_moment_N_m",
    ),
    (
        "serial",
        "[balance.calibration]\n",
        "[balance.calibration_typo]\n",
        "calibration_typo",
    ),
    (
        "serial",
        "mass_kg = 2.032e-3",
        "mass_kg = 0.0",
        "payload.mass_kg",
    ),
    (
        "serial",
        "centre_of_mass_m = [0.015, 0.0, 0.005]",
        "centre_of_mass_m = [0.015, inf, 0.005]",
        "payload.centre_of_mass_m",
    ),
    (
        "serial",
        "pitch_inertia_kg_m2 = 5.48e-7",
        "pitch_inertia_kg_m2 = -5.48e-7",
        "payload.pitch_inertia_kg_m2",
    ),
    ("serial", "[payload]\n", "[payload_typo]\n", "payload"),
    (
        "serial",
        "pitch_deg = 0.0",
        "pitch_deg = 120.0",
        "mount.pitch_deg",
    ),
    (
        "serial",
        "centre_of_mass_m = [0.012, 0.0, 0.004]",
        "centre_of_mass_m = [0.012, 0.0, nan]",
        "mount.centre_of_mass_m",
    ),
    ("serial", "[mount]\n", "[mount_typo]\n", "mount"),
    (
        "serial",
        "stages = \"realistic\"",
        "stages = \"perfect\"",
        "perfect",
    ),
    (
        "serial",
        "setpoint_latency_samples = 20",
        "setpoint_latency_samples = 0",
        "platform.setpoint_latency_samples",
    ),
    (
        "serial",
        "setpoint_latency_samples = 20\n",
        "",
        "platform.setpoint_latency_samples",
    ),
    (
        "serial",
        "path = \"/dev/ttyUSB1\"",
        "path = \" \"",
        "platform.serial.path",
    ),
    (
        "serial",
        "[platform.serial]",
        "[platform.can]\ninterface = \"can0\"\n[platform.serial]",
        "more than one link",
    ),
    (
        "serial",
        "[platform.serial]\n",
        "[platform.serial_typo]\n",
        "serial_typo",
    ),
    (
        "serial",
        "[platform]\n",
        "[run]\ntransport = \"mock-serial\"\n[platform]\n",
        "run.transport",
    ),
    (
        "serial",
        "[flight]",
        "[sim]\nlocust = \"G\"\nseed = 1\nactuators = \"ideal\"\n[flight]",
        "flight",
    ),
    (
        "serial",
        "max_gap_s = 0.005",
        "max_gap_s = -1.0",
        "stream.max_gap_s",
    ),
    ("can", "layout = \"fd\"", "layout = \"fdx\"", "fdx"),
    ("can", "data_bps = 8000000\n", "", "balance.can.data_bps"),
    (
        "can",
        "nominal_bps = 1000000",
        "nominal_bps = 1000",
        "balance.can",
    ),
    (
        "can",
        "max_bus_load = 0.9",
        "max_bus_load = 1.5",
        "balance.can.max_bus_load",
    ),
    (
        "can",
        "interface = \"can0\"",
        "interface = \"\"",
        "balance.can.interface",
    ),
    (
        "can",
        "[balance.can]",
        "[balance.serial]\npath = \"/dev/ttyUSB0\"\nbaud = 115200\n[balance.can]",
        "both",
    ),
    (
        "can",
        "interface = \"can1\"",
        "interface = \"\"",
        "platform.cia402.interface",
    ),
    ("can", "node = 1", "node = 0", "platform.cia402.node"),
    ("can", "node = 1", "node = 300", "node"),
    (
        "can",
        "counts_per_rad = 100000.0",
        "counts_per_rad = 0.0",
        "platform.cia402.counts_per_rad",
    ),
    (
        "can",
        "cycle_s = 0.001",
        "cycle_s = 0.00015",
        "platform.cia402.cycle_s",
    ),
    (
        "can",
        "cycle_s = 0.001",
        "cycle_s = -0.001",
        "platform.cia402.cycle_s",
    ),
    (
        "can",
        "limits_rad = [-0.6, 0.6]",
        "limits_rad = [0.6, -0.6]",
        "platform.cia402.limits_rad",
    ),
    (
        "can",
        "following_error_window_rad = 0.15",
        "following_error_window_rad = 0.0",
        "platform.cia402.following_error_window_rad",
    ),
    (
        "can",
        "heartbeat_consumer_ms = 250",
        "heartbeat_consumer_ms = 40",
        "platform.cia402.heartbeat_consumer_ms",
    ),
    (
        "can",
        "heartbeat_producer_ms = 50",
        "heartbeat_producer_ms = 70000",
        "heartbeat_producer_ms",
    ),
    (
        "can",
        "heartbeat_producer_ms = 50",
        "heartbeat_producer_ms = 0",
        "platform.cia402.heartbeat_producer_ms",
    ),
    (
        "can",
        "bit_rate = 1000000",
        "bit_rate = 125000",
        "platform.cia402",
    ),
    (
        "can",
        "bit_rate = 1000000",
        "bit_rate = 0",
        "platform.cia402.bit_rate",
    ),
    (
        "can",
        "max_bus_load = 0.5",
        "max_bus_load = 0.0",
        "platform.cia402.max_bus_load",
    ),
    (
        "can",
        "velocity_feed_forward = false",
        "velocity_feed_forward = 1",
        "velocity_feed_forward",
    ),
    (
        "can",
        "sync_counter_overflow = 240",
        "sync_counter_overflow = 1",
        "platform.cia402.sync_counter_overflow",
    ),
    (
        "can",
        "sync_counter_overflow = 240",
        "sync_counter_overflow = 241",
        "platform.cia402.sync_counter_overflow",
    ),
    (
        "can",
        "servo_bandwidth_hz = 100.0",
        "servo_bandwidth_hz = 0.0",
        "platform.cia402.servo_bandwidth_hz",
    ),
    (
        "can",
        "servo_damping = 0.7",
        "servo_damping = -0.7",
        "platform.cia402.servo_damping",
    ),
    (
        "can",
        "acceleration_limit_rad_per_s2 = 20000.0",
        "acceleration_limit_rad_per_s2 = 0.0",
        "platform.cia402.acceleration_limit_rad_per_s2",
    ),
    (
        "can",
        "servo_update_rate_hz = 10000.0",
        "servo_update_rate_hz = -1.0",
        "platform.cia402.servo_update_rate_hz",
    ),
    (
        "can",
        "stages = \"realistic\"",
        "stages = \"realistic\"\nsetpoint_latency_samples = 10",
        "platform.setpoint_latency_samples",
    ),
];

#[test]
fn every_bad_value_of_a_real_rig_is_refused_naming_the_file_and_the_key() {
    let configs = [
        ("serial", RIG_SERIAL, "rig-config/rig-serial.toml"),
        ("can", RIG_CAN, "rig-config/rig-can.toml"),
    ];
    for (_, text, name) in configs {
        RigSpec::parse(text, Path::new(name)).unwrap_or_else(|e| panic!("{name} must load: {e}"));
    }
    let failures = unrefused(REAL_CASES.iter().map(|(which, good, bad, key)| {
        let (_, base, name) = configs.iter().find(|(w, ..)| w == which).unwrap();
        (*base, *name, *good, *bad, *key)
    }));
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    println!(
        "{} bad values of the real rigs' configs refused, each naming its file and key",
        REAL_CASES.len()
    );
}

#[test]
fn a_missing_config_or_section_says_which() {
    let Err(missing) = RigSpec::load(Path::new("rig-config/no-such.toml")) else {
        panic!("a missing file loaded");
    };
    assert!(missing.to_string().contains("no-such.toml"), "{missing}");
    let without_balance = SIM.replacen("[balance]", "[balance_typo]", 1);
    let Err(e) = RigSpec::parse(&without_balance, Path::new("sim.toml")) else {
        panic!("a config without [balance] loaded");
    };
    assert!(e.to_string().contains("balance"), "{e}");
}

fn closed_loop_plan(coupling_speed: f64, first_trial: Option<FirstTrial>) -> ExperimentPlan {
    ExperimentPlan {
        coupling_speed,
        first_trial,
        ..ExperimentPlan::closed_loop(1, 1.0, 0.5)
    }
}

/// A payload calibration needs the insect still, so a plan that takes it
/// to fly from the first sample is refused before any motion, naming the
/// section; starting on steady flight, or a plan from before the choice
/// existed, builds.
#[test]
fn a_first_trial_at_the_first_sample_with_a_payload_calibration_is_refused() {
    let inputs = |first_trial| ExperimentInputs {
        plan: closed_loop_plan(1.0, first_trial),
        config_text: SIM.to_string(),
        config_name: "rig-config/sim.toml".into(),
        model_text: None,
        flight_model_text: None,
        protocol_text: None,
        playback_text: None,
    };
    let Err(e) = build_experiment(&inputs(Some(FirstTrial::AtFirstSample))) else {
        panic!("a first trial at the first sample was built with a payload calibration");
    };
    let text = e.to_string();
    assert!(
        text.contains("sim.toml")
            && text.contains("payload_calibration")
            && text.contains("--first-trial at-first-sample"),
        "{text}"
    );
    assert!(build_experiment(&inputs(Some(FirstTrial::OnSteadyFlight))).is_ok());
    assert!(build_experiment(&inputs(None)).is_ok());
}

/// A CiA 402 drive moves the pitch stage only: a closed loop on it that
/// would couple the flow speed is refused before any motion, naming the
/// drive's section; holding the speed, the same plan builds.
#[test]
fn a_closed_loop_coupling_the_speed_on_a_pitch_only_drive_is_refused() {
    let inputs = |coupling_speed: f64| ExperimentInputs {
        plan: closed_loop_plan(coupling_speed, None),
        config_text: RIG_CAN.to_string(),
        config_name: "rig-config/rig-can.toml".into(),
        model_text: None,
        flight_model_text: None,
        protocol_text: None,
        playback_text: None,
    };
    let Err(e) = build_experiment(&inputs(0.5)) else {
        panic!("a speed-coupled closed loop on a pitch-only drive was built");
    };
    let text = e.to_string();
    assert!(
        text.contains("rig-can.toml")
            && text.contains("platform.cia402")
            && text.contains("--coupling-speed 0"),
        "{text}"
    );
    assert!(build_experiment(&inputs(0.0)).is_ok());
}
