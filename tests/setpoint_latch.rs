//! The platform's setpoint latch on the simulated rig in process: with
//! `sim.setpoint_latency_samples = N`, the setpoint computed from sample q
//! drives the stages from sample q + N. With ideal stages the flow the
//! insect got at sample k is then exactly the pitch commanded at k − N,
//! which the log shows; the loop's stage estimate assumes the same latch,
//! so the run replays bit for bit.

use std::process::Command;

use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};

use crate::common;
use common::unique_rig;

const LATENCY: usize = 7;

#[test]
fn a_latched_setpoint_moves_the_stage_latency_samples_later() {
    let dir = common::fresh_dir("latch");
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
        .args([
            "run",
            "--as-fast-as-possible",
            "--name",
            "run",
            "--rig",
            unique_rig().as_str(),
            "--trials",
            "2",
        ])
        .arg("--config")
        .arg(&config_path)
        .arg("--out-dir")
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert_eq!(
        common::trial_ends(&dir.join("run.mcap")),
        [tether_rig::control::TrialEnd::LeftEnvelope; 2],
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

/// The run's trials as printed: duration and how each ended, and its
/// alpha range (deg).
fn trials(stdout: &str) -> Vec<(String, String, [f64; 2])> {
    stdout
        .lines()
        .filter(|l| l.starts_with(|c: char| c.is_ascii_digit()) && l.contains(" .. "))
        .map(|l| {
            let (head, ranges) = l.split_at(l.find(" .. ").unwrap());
            let head: Vec<&str> = head.split_whitespace().collect();
            let alpha_min = head[head.len() - 1].parse().unwrap();
            let alpha_max = ranges[4..]
                .split_whitespace()
                .next()
                .unwrap()
                .parse()
                .unwrap();
            (
                head[1].to_string(),
                head[2..head.len() - 1].join(" "),
                [alpha_min, alpha_max],
            )
        })
        .collect()
}

/// Setpoints that reach the platform after their tick are dropped, and
/// the latch continues the line through the last two for those ticks
/// (`firmware_proto::latch`); the host, which believed them sent in time,
/// is then off by the line's error for a few samples. The `late_setpoints`
/// fault makes that happen deterministically in lockstep (sim.toml's
/// realistic stages, a latch of 10 samples; the link holds setpoints back
/// for 12 ticks from 1030, so three come after their ticks): the session
/// flies on, its trials end as those of the same run without the fault,
/// and no pitch command steps by more than the cueing's bound. (When the
/// mock applied late setpoints late, one of them stopped the run on
/// SENSOR FAULT at sample 1060, before the bound existed.)
#[test]
fn a_setpoint_applied_late_costs_cueing_error_not_the_session() {
    let _turn = common::one_mock_at_a_time();
    let dir = common::fresh_dir("late");
    let sim = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim.toml"))
        .unwrap();
    let flying = sim
        .replace(
            "clock_ppm = 20.0\n",
            "clock_ppm = 20.0\nsetpoint_latency_samples = 10\n",
        )
        .replace(
            "rest_bouts_s = [[0.0, 8.0], [20.0, 22.0]]",
            "rest_bouts_s = []",
        );
    let start = flying.find("[payload_calibration]").unwrap();
    let end = flying.find("# Samples lost").unwrap();
    let base = format!("{}{}", &flying[..start], &flying[end..]);
    assert!(base.contains("setpoint_latency_samples = 10") && base.contains("rest_bouts_s = []"));
    let late = format!(
        "{base}\n[[sim.faults]]\nkind = \"late_setpoints\"\nsamples = 12\nat_sample = 1030\n"
    );
    let run = |name: &str, config: &str| {
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(&path, config).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_tether"))
            .args(["run", "--rig", unique_rig().as_str(), "--trials", "3"])
            // The locust flies from the first sample, and the fault is
            // scheduled by sample into the first trial.
            .args(["--first-trial", "at-first-sample"])
            .args(["--transport", "mock-serial", "--name", name])
            .args(common::STARVED_MOCK_WATCHDOG)
            .arg("--config")
            .arg(&path)
            .arg("--out-dir")
            .arg(&dir)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.success(), "{stdout}\n{stderr}");
        (stdout, stderr)
    };
    let (clean, _) = run("clean", &base);
    let (faulted, faulted_err) = run("late", &late);
    assert!(
        faulted_err.contains("due at 1039, came after tick 1041: dropped"),
        "the fault did not strike: {faulted_err}"
    );
    assert!(!faulted.contains("FAULT"), "{faulted}");
    // The spike went into the equations of motion for a sample: the
    // trials end at the same samples, for the same reason, over nearly the
    // same ranges.
    let (clean_trials, late_trials) = (trials(&clean), trials(&faulted));
    assert_eq!(clean_trials.len(), 3, "{clean}");
    assert_eq!(late_trials.len(), 3, "{faulted}");
    for (with_fault, without) in late_trials.iter().zip(&clean_trials) {
        assert_eq!(
            (&with_fault.0, &with_fault.1),
            (&without.0, &without.1),
            "{faulted}\n---\n{clean}"
        );
        for (a, b) in with_fault.2.iter().zip(&without.2) {
            assert!(
                (a - b).abs() <= 0.05,
                "alpha range {:?} against {:?}",
                with_fault.2,
                without.2
            );
        }
    }

    // Every pitch command within a trial steps by at most the bound the
    // cueing derives from the balance's range and the payload (sim.toml:
    // ±0.419 N, ±8.39 mN m on a 2.032 g payload at (15, 0, 5) mm with
    // 5.48e-7 kg m²: its moment fills the range at 7943 rad/s²; a quarter
    // of that over ωn² of the 100 Hz pitch servo), and the bound held the
    // spike: some step reached it.
    let wn = 2.0 * std::f64::consts::PI * 100.0;
    let per_unit_moment = 5.48e-7 + 2.032e-3 * (0.015f64.powi(2) + 0.005f64.powi(2));
    let full_scale_moment = ((1 << 23) - 1) as f64 / 1e9;
    let bound = 0.25 * full_scale_moment / per_unit_moment / (wn * wn);
    let log = read_log(&dir.join("late.mcap")).unwrap();
    let commands: Vec<pb::PlatformCommand> = log.decode_all(topics::COMMAND).unwrap();
    let states: Vec<pb::State> = log.decode_all(topics::STATE).unwrap();
    let flying: std::collections::HashSet<u64> = states.iter().map(|s| s.sample).collect();
    let mut largest: f64 = 0.0;
    for pair in commands.windows(2) {
        if flying.contains(&pair[0].sample) && flying.contains(&pair[1].sample) {
            let step = (pair[1].pitch_rad - pair[0].pitch_rad).abs();
            assert!(
                step <= bound * (1.0 + 1e-9),
                "step {step} rad at sample {} over {bound}",
                pair[1].sample
            );
            largest = largest.max(step);
        }
    }
    assert!(
        largest > 0.999 * bound,
        "no step reached the bound {bound} (largest {largest})"
    );
    assert!(common::replay_report(&dir.join("late.mcap")).contains("0 mismatches"));
}
