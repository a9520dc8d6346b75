//! Every key of the simulated rig's config given a bad value, one at a
//! time: each is refused before anything moves, with an error that names
//! the file and the key. (The model files' keys have their own tests in
//! `src/model/file.rs`.)

use std::path::Path;

use tether_rig::sim::SimRigSpec;

const SIM: &str = include_str!("../rig-config/sim.toml");

/// `(line as in sim.toml, its bad replacement, what the error must name)`.
const CASES: &[(&str, &str, &str)] = &[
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
    // An unknown key is a typo until proven otherwise.
    ("seed = 1", "seed = 1\nsede = 2", "sede"),
    (
        "hold_s = 1.0",
        "hold_s = 1.0\nhold_time_s = 2.0",
        "hold_time_s",
    ),
];

#[test]
fn every_bad_value_is_refused_naming_the_file_and_the_key() {
    let path = Path::new("rig-config/sim.toml");
    assert!(
        SimRigSpec::parse(SIM, path).is_ok(),
        "the config itself must load"
    );
    let mut failures = Vec::new();
    for (good, bad, key) in CASES {
        assert!(SIM.contains(good), "sim.toml no longer has {good:?}");
        let text = SIM.replacen(good, bad, 1);
        match SimRigSpec::parse(&text, path) {
            Ok(_) => failures.push(format!("{bad:?} was accepted")),
            Err(e) => {
                let message = e.to_string();
                if !(message.contains("rig-config/sim.toml") && message.contains(key)) {
                    failures.push(format!("{bad:?}: {message:?} does not name {key:?}"));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    println!(
        "{} bad values refused, each naming sim.toml and its key",
        CASES.len()
    );
}

#[test]
fn a_missing_config_or_section_says_which() {
    let Err(missing) = SimRigSpec::load(Path::new("rig-config/no-such.toml")) else {
        panic!("a missing file loaded");
    };
    assert!(missing.to_string().contains("no-such.toml"), "{missing}");
    let without_balance = SIM.replacen("[balance]", "[balance_typo]", 1);
    let Err(e) = SimRigSpec::parse(&without_balance, Path::new("sim.toml")) else {
        panic!("a config without [balance] loaded");
    };
    assert!(e.to_string().contains("balance"), "{e}");
}
