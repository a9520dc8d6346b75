//! The fault matrix's bias-jump row, end to end on the simulated rig: a
//! step in one balance channel's bias, injected at a known sample, is
//! logged as a warning naming the channel and the step, and motion goes
//! on. The same flight without the step, and with the insect stopping and
//! starting again, logs none.

use std::path::Path;
use std::process::Command;

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};

use crate::common;
use common::unique_rig;

/// 12 s of trials held at the reference flow (coupling 0: the flow and the
/// stages never move), in process, with `extra` appended to the config.
fn warnings(dir: &Path, rest_bouts: &str, extra: &str) -> (Vec<pb::Event>, String) {
    let ideal = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/rig-config/sim-ideal.toml"
    ))
    .unwrap();
    let config_text = ideal.replace("rest_bouts_s = []", rest_bouts) + extra;
    // Each call's run is a new recording: the last call's is this test's
    // own scratch, cleared so the name is free (a run never replaces one).
    let _ = std::fs::remove_dir_all(dir);
    std::fs::create_dir_all(dir).unwrap();
    let config = dir.join("rig.toml");
    std::fs::write(&config, config_text).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--as-fast-as-possible",
            "--name",
            "run",
            "--rig",
            unique_rig().as_str(),
        ])
        .args(["--trials", "1000", "--duration", "12"])
        .args(["--coupling-alpha", "0", "--coupling-speed", "0"])
        .arg("--config")
        .arg(&config)
        .arg("--out-dir")
        .arg(dir)
        .output()
        .unwrap();
    let stdout = common::exited(&out, tether_rig::cli::exit::ExitStatus::Success);
    // Motion went on: no fault, and no trial a fault ended.
    let faults = common::faults_in_log(&dir.join("run.mcap"));
    assert!(faults.is_empty(), "{faults:?}\n{stdout}");
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
    let warnings = events
        .into_iter()
        .filter(|e| e.kind == pb::event::Kind::Warning as i32)
        .collect();
    (warnings, stdout)
}

#[test]
fn a_bias_jump_is_warned_of_once_naming_its_channel() {
    let dir = common::fresh_dir("bias-jump");
    // +2 mN on the sensor's Fz (body Z, the mount being level) at 6 s.
    let (found, stdout) = warnings(
        &dir,
        "rest_bouts_s = []",
        "\n[[sim.faults]]\nkind = \"bias_jump\"\nstep = [0.0, 0.0, 2e-3, 0.0, 0.0, 0.0]\nat_s = 6.0\n",
    );
    assert_eq!(found.len(), 1, "{found:?}\n{stdout}");
    let warning = &found[0];
    assert_eq!(warning.code, 1, "channel Z: {warning:?}");
    assert!(
        warning.text.contains("stepped by +2.") && warning.text.contains("e-3 N"),
        "{warning:?}"
    );
    // Within three windows of 0.25 s (plus a beat) of the step.
    assert!(
        (60_000..60_000 + 8_500).contains(&warning.sample),
        "warned at sample {}",
        warning.sample
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// Full virtual free flight on realistic stages (`sim.toml`, with its rest
/// bouts): trials of a few tenths of a second, each followed by the
/// return and a 0.5 s rest, so the only steady stretches are the rests,
/// 3.4 s apart. A +2 mN step on Fz at 30 s is warned of at the rest after
/// it; the same 40 s without it give no warning.
#[test]
fn a_bias_jump_across_the_short_trials_of_a_coupled_loop_is_warned_of() {
    let dir = common::fresh_dir("bias-coupled");
    let sim = include_str!("../rig-config/sim.toml");
    let fault = "\n[[sim.faults]]\nkind = \"bias_jump\"\nstep = [0.0, 0.0, 2e-3, 0.0, 0.0, 0.0]\nat_s = 30.0\n";
    let mut found = Vec::new();
    for (name, config_text) in [("step", format!("{sim}{fault}")), ("none", sim.to_string())] {
        let config = dir.join(format!("{name}.toml"));
        std::fs::write(&config, config_text).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_tether"))
            .args([
                "run",
                "--as-fast-as-possible",
                "--rig",
                unique_rig().as_str(),
            ])
            .args(["--trials", "1000", "--duration", "40", "--name", name])
            .arg("--config")
            .arg(&config)
            .arg("--out-dir")
            .arg(&dir)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        assert!(out.status.success(), "{stdout}");
        let trials = common::trial_ends(&dir.join(format!("{name}.mcap")))
            .into_iter()
            .filter(|end| *end == tether_rig::control::TrialEnd::LeftEnvelope)
            .count();
        assert!(trials >= 5, "a coupled loop of short trials: {stdout}");
        let log = read_log(&dir.join(format!("{name}.mcap"))).unwrap();
        let events: Vec<pb::Event> = log.decode_all(topics::EVENTS).unwrap();
        found.push(
            events
                .into_iter()
                .filter(|e| e.kind == pb::event::Kind::Warning as i32)
                .collect::<Vec<_>>(),
        );
    }
    let [with_step, without] = &found[..] else {
        unreachable!()
    };
    assert!(without.is_empty(), "{without:?}");
    assert_eq!(with_step.len(), 1, "{with_step:?}");
    let warning = &with_step[0];
    assert_eq!(warning.code, 1, "channel Z: {warning:?}");
    assert!(
        warning.text.contains("stepped by +1.") || warning.text.contains("stepped by +2."),
        "{warning:?}"
    );
    // At the first or second rest after the step (3.4 s apart).
    assert!(
        (300_000..300_000 + 70_000).contains(&warning.sample),
        "warned at sample {}",
        warning.sample
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn steady_flight_and_a_rest_bout_are_not_bias_jumps() {
    let dir = common::fresh_dir("bias-none");
    let (found, stdout) = warnings(&dir, "rest_bouts_s = []", "");
    assert!(found.is_empty(), "{found:?}\n{stdout}");
    let (found, stdout) = warnings(&dir, "rest_bouts_s = [[5.0, 7.0]]", "");
    assert!(found.is_empty(), "{found:?}\n{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}
