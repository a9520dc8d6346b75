//! The platform's setpoint latch on the simulated rig in process: with
//! `sim.setpoint_latency_samples = N`, the setpoint computed from sample q
//! drives the stages from sample q + N. With ideal stages the flow the
//! insect got at sample k is then exactly the pitch commanded at k − N,
//! which the log shows; the loop's stage estimate assumes the same latch,
//! so the run replays bit for bit.

use std::process::Command;

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};

mod common;
use common::unique_rig;

const LATENCY: usize = 7;

#[test]
fn a_latched_setpoint_moves_the_stage_latency_samples_later() {
    let dir = std::env::temp_dir().join(format!("tether-latch-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let base = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/rig-config/sim-ideal.toml"
    ))
    .unwrap();
    let config = base.replacen(
        "[sim]\n",
        &format!("[sim]\nsetpoint_latency_samples = {LATENCY}\n"),
        1,
    );
    assert_ne!(config, base);
    let config_path = dir.join("latched.toml");
    std::fs::write(&config_path, config).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["run", "--rig", unique_rig().as_str(), "--trials", "2"])
        .arg("--config")
        .arg(&config_path)
        .arg("--out-dir")
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert_eq!(
        stdout
            .lines()
            .filter(|l| l.contains("envelope exit"))
            .count(),
        2,
        "{stdout}"
    );
    let log = read_log(&dir.join("run.mcap")).unwrap();
    let commands: Vec<pb::PlatformCommand> = log.decode_all(topics::COMMAND).unwrap();
    let feedback: Vec<pb::PlatformFeedback> = log.decode_all(topics::FEEDBACK).unwrap();
    assert_eq!(commands.len(), feedback.len());
    let mut moving = 0;
    for k in LATENCY..feedback.len() {
        let commanded = commands[k - LATENCY].pitch_rad;
        // Equal to rounding: the flow angle is computed from the stage's
        // pose; a sample's shift would differ by ~1e-5 rad.
        assert!(
            (feedback[k].achieved_alpha_rad - commanded).abs() < 1e-12,
            "sample {k}: the flow is at {} rad, not the pitch commanded {LATENCY} samples before ({commanded})",
            feedback[k].achieved_alpha_rad
        );
        if k > LATENCY && commanded != commands[k - LATENCY - 1].pitch_rad {
            moving += 1;
        }
    }
    assert!(moving > 1000, "the stage hardly moved ({moving} samples)");
    common::replay_report(&dir.join("run.mcap"));
    let _ = std::fs::remove_dir_all(&dir);
}
