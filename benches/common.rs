//! What the benchmark binaries share. Each uses a part of it.
#![allow(dead_code)]

use std::time::Instant;

use tether_rig::control::{ExperimentInputs, ExperimentPlan, SampleRecord, build_experiment};
use tether_rig::simulated_rig::SimulatedRig;

/// The median wall time of `repeats` calls of `f`, s.
pub fn median_seconds(repeats: usize, mut f: impl FnMut()) -> f64 {
    let mut times: Vec<f64> = (0..repeats)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64()
        })
        .collect();
    times.sort_by(f64::total_cmp);
    times[times.len() / 2]
}

/// Real records: the closed loop on the simulated rig (sensor noise,
/// turbulence, wander), as `tether run` makes them.
pub fn sample_records(samples: u64) -> Vec<SampleRecord> {
    let inputs = ExperimentInputs {
        plan: ExperimentPlan::closed_loop(1_000_000, 5.0, 0.5),
        config_text: std::fs::read_to_string(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/rig-config/sim-ideal.toml"
        ))
        .unwrap(),
        config_name: "rig-config/sim-ideal.toml".into(),
        model_text: None,
        flight_model_text: None,
        protocol_text: None,
        playback_text: None,
    };
    let (mut experiment, setup) = build_experiment(&inputs).unwrap();
    let tether_rig::rig::Hardware::Simulated(rig_config) = &setup.hardware else {
        panic!("sim-ideal.toml describes the simulated rig");
    };
    let mut rig = SimulatedRig::new(&setup.model, (**rig_config).clone());
    let mut command = experiment.command();
    (0..samples)
        .map(|k| {
            let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
            let outcome = experiment.on_sample(&truth.sample_input(k, &sample));
            command = outcome.command;
            outcome.record
        })
        .collect()
}
