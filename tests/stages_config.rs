//! The stages' dynamics in a rig config (issue 27, item 5): the preset
//! "realistic" is the table docs/hardware.md writes out, bit for bit, in
//! `[platform]` and in `[sim]`; every key of a table is checked, each bad
//! value refused naming the file and the key.

use std::path::Path;

use tether_rig::cueing::CueingConfig;
use tether_rig::rig::{Hardware, RigSpec};
use tether_rig::stages::{StageDynamics, Stages};

use crate::common;
use common::{documented_stages_table, third_party_stages_table, with_stages_table};

const RIG_SERIAL: &str = include_str!("../rig-config/rig-serial.toml");
const RIG_CAN: &str = include_str!("../rig-config/rig-can.toml");
const SIM: &str = include_str!("../rig-config/sim.toml");
const PRESET: &str = "stages = \"realistic\"";
const SIM_PRESET: &str = "actuators = \"realistic\"";

fn parsed(text: &str, name: &str) -> RigSpec {
    RigSpec::parse(text, Path::new(name)).unwrap_or_else(|e| panic!("{e}"))
}

fn simulated_stages(spec: &RigSpec) -> Stages {
    match &spec.hardware {
        Hardware::Simulated(rig) => rig.stages(),
        Hardware::Devices(_) => panic!("not the simulated rig"),
    }
}

/// The numbers a user would copy from the docs are the preset's, to the
/// bit: a config written out as a table flies what "realistic" flies, the
/// cueing's inverse models included.
#[test]
fn the_documented_table_is_the_realistic_preset_bit_for_bit() {
    let preset = parsed(RIG_SERIAL, "rig-serial.toml");
    assert_eq!(preset.host.stages, Stages::realistic());
    let table = parsed(
        &with_stages_table(
            RIG_SERIAL,
            PRESET,
            &documented_stages_table("platform.stages"),
        ),
        "rig-serial.toml",
    );
    assert_eq!(table.host.stages, preset.host.stages);
    assert_eq!(table.host.stages.label(), "realistic");
    assert_eq!(
        CueingConfig::for_stages(&table.host.stages, 10_000),
        CueingConfig::for_stages(&preset.host.stages, 10_000)
    );

    let sim_preset = parsed(SIM, "sim.toml");
    let sim_table = parsed(
        &with_stages_table(SIM, SIM_PRESET, &documented_stages_table("sim.actuators")),
        "sim.toml",
    );
    assert_eq!(simulated_stages(&sim_preset), Stages::realistic());
    assert_eq!(simulated_stages(&sim_table), Stages::realistic());
    // The host of the simulated rig models what the rig runs.
    assert_eq!(sim_table.host.stages, Stages::realistic());
}

#[test]
fn a_third_party_table_reaches_the_host_and_the_simulated_rig() {
    let host = parsed(
        &with_stages_table(
            RIG_SERIAL,
            PRESET,
            &third_party_stages_table("platform.stages"),
        ),
        "rig-serial.toml",
    );
    let sim = parsed(
        &with_stages_table(SIM, SIM_PRESET, &third_party_stages_table("sim.actuators")),
        "sim.toml",
    );
    let reference = StageDynamics::reference();
    let expected = Stages::Modelled(StageDynamics {
        pitch: tether_rig::stages::ServoConfig {
            bandwidth_hz: 60.0,
            damping: 0.5,
            delay_s: 0.001,
            ..reference.pitch
        },
        ..reference
    });
    assert_eq!(host.host.stages, expected);
    assert_eq!(host.host.stages.label(), "configured");
    assert_eq!(simulated_stages(&sim), expected);
    assert_eq!(sim.host.stages, expected);
    // The cueing inverts the configured pitch servo.
    let pitch = CueingConfig::for_stages(&host.host.stages, 10_000)
        .pitch
        .unwrap();
    assert_eq!((pitch.bandwidth_hz, pitch.damping), (60.0, 0.5));
}

/// `(line as in the table, its bad replacement, what the error must name)`,
/// `§` standing for the table's section.
const TABLE_CASES: &[(&str, &str, &str)] = &[
    (
        "bandwidth_hz = 100.0",
        "bandwidth_hz = -100.0",
        "§.pitch.bandwidth_hz",
    ),
    // A tenth of the 10 kHz position loop at most.
    (
        "bandwidth_hz = 100.0",
        "bandwidth_hz = 1001.0",
        "§.pitch.bandwidth_hz",
    ),
    ("damping = 0.7", "damping = 0.0", "§.pitch.damping"),
    ("delay_s = 0.0005", "delay_s = 0.5", "§.pitch.delay_s"),
    ("delay_s = 0.001", "delay_s = -0.001", "§.surge.delay_s"),
    (
        "position_min_rad = -0.6981317007977318",
        "position_min_rad = -4.0",
        "§.pitch.position_min_rad",
    ),
    (
        "position_max_rad = 0.6981317007977318",
        "position_max_rad = -0.7",
        "§.pitch.position_max_rad",
    ),
    (
        "position_min_m = -0.02",
        "position_min_m = nan",
        "§.surge.position_min_m",
    ),
    (
        "rate_limit_rad_per_s = 60.0",
        "rate_limit_rad_per_s = 0.0",
        "§.pitch.rate_limit_rad_per_s",
    ),
    (
        "acceleration_limit_m_per_s2 = 50.0",
        "acceleration_limit_m_per_s2 = inf",
        "§.surge.acceleration_limit_m_per_s2",
    ),
    (
        "update_rate_hz = 10000.0",
        "update_rate_hz = 0.0",
        "§.pitch.update_rate_hz",
    ),
    (
        "update_rate_hz = 10000.0",
        "update_rate_hz = 1e7",
        "§.pitch.update_rate_hz",
    ),
    (
        "time_constant_s = 0.7",
        "time_constant_s = 0.0",
        "§.fan.time_constant_s",
    ),
    (
        "max_speed_m_per_s = 8.0",
        "max_speed_m_per_s = -8.0",
        "§.fan.max_speed_m_per_s",
    ),
    // A typo, a key left out, a stage misnamed, a unit of the other axis.
    ("damping = 0.7", "damping = 0.7\nzeta = 0.7", "zeta"),
    ("update_rate_hz = 10000.0\n", "", "update_rate_hz"),
    ("[§.heave]", "[§.heavy]", "heavy"),
    (
        "position_min_rad = -0.6981317007977318",
        "position_min_m = -0.6981317007977318",
        "position_min_m",
    ),
];

/// Each case's edit of the stages table under `section`, in place of
/// `preset` in `config`, must be refused with an error naming the config
/// and the key; returns what was not. (The edit is the table's: the
/// shipped configs' comments show its keys too.)
fn unrefused(config: &str, preset: &str, section: &str, name: &str) -> Vec<String> {
    let table = documented_stages_table(section);
    let mut failures = Vec::new();
    for case in TABLE_CASES {
        let [good, bad, key] = [case.0, case.1, case.2].map(|s| s.replace('§', section));
        assert!(table.contains(&good), "the table has no {good:?}");
        let text = with_stages_table(config, preset, &table.replacen(&good, &bad, 1));
        match RigSpec::parse(&text, Path::new(name)) {
            Ok(_) => failures.push(format!("{name}: {bad:?} was accepted")),
            Err(e) if !(e.to_string().contains(name) && e.to_string().contains(&key)) => {
                failures.push(format!("{name}: {bad:?}: {e:?} does not name {key:?}"));
            }
            Err(_) => {}
        }
    }
    failures
}

#[test]
fn every_bad_value_of_a_stages_table_is_refused_naming_the_file_and_the_key() {
    // The simulated rig's table is checked by the same rules.
    let mut failures = unrefused(
        RIG_SERIAL,
        PRESET,
        "platform.stages",
        "rig-config/rig-serial.toml",
    );
    failures.extend(unrefused(
        SIM,
        SIM_PRESET,
        "sim.actuators",
        "rig-config/sim.toml",
    ));
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    println!(
        "{} bad stage-table values refused in [platform] and in [sim], each naming its file and key",
        TABLE_CASES.len()
    );
}

/// A CiA 402 drive's pitch servo is its own keys: a table beside them
/// would say two things of one stage.
#[test]
fn a_stages_table_beside_a_cia402_drive_is_refused() {
    let text = with_stages_table(RIG_CAN, PRESET, &documented_stages_table("platform.stages"));
    let Err(e) = RigSpec::parse(&text, Path::new("rig-can.toml")) else {
        panic!("a table beside [platform.cia402] was accepted");
    };
    let message = e.to_string();
    assert!(
        message.contains("rig-can.toml")
            && message.contains("platform.stages")
            && message.contains("[platform.cia402]"),
        "{message}"
    );
}
