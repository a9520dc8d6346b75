//! The loop core in closed loop with the simulated rig, in process: with
//! ideal actuators, no noise and no wing-beat wander, virtual free flight
//! must be the NLTP solution of `tether sim` (seed §6.2: the insect moves
//! as it would fly), up to the sample-and-hold discretisation, which must
//! shrink at first order as the rate rises.

use tether_rig::control::{ForceHold, LoopConfig, LoopCore};
use tether_rig::model::{BodyState, Dynamics, Envelope, forward_flight, load_builtin};
use tether_rig::ode::{AdaptiveOptions, Method, Output};
use tether_rig::offline::{Scenario, most_persistent_t0, simulate};
use tether_rig::simulated_rig::{RigConfig, SimulatedRig};
use tether_rig::stages::PlatformPose;

struct Flight {
    /// `(time since release, state)` at every sample.
    trajectory: Vec<(f64, BodyState)>,
    exit_after: Option<f64>,
}

fn closed_loop(rate_hz: u32, t0: f64, max_time: f64, hold: ForceHold) -> Flight {
    let model = load_builtin("G").unwrap();
    let eq = forward_flight(&model).unwrap();
    let mut rig_config = RigConfig::reference(&model);
    rig_config.sample_rate_hz = rate_hz;
    rig_config.ideal_actuators = true;
    rig_config.sensor.noise_counts = 0.0;
    // An ideal stage starts the trial with a step in velocity (free flight
    // has α̇ ≠ 0 at release, the stage is at rest): an impulsive pitch
    // acceleration of ~3e4 rad/s² for one sample, whose payload couple a
    // real balance would clip. This balance is ranged for it (±4 N,
    // ±84 mN m) so that the comparison sees the loop's discretisation
    // alone; the test checks that nothing saturated.
    rig_config.sensor.counts_per_unit = [2e6, 2e6, 2e6, 1e8, 1e8, 1e8];
    rig_config.initial_pose = PlatformPose {
        pitch: eq.alpha,
        surge: 0.0,
        heave: 0.0,
    };
    rig_config.tunnel_speed = eq.speed;
    rig_config.locust.initial_phase = (model.omega() * t0).rem_euclid(2.0 * std::f64::consts::PI);
    let mut rig = SimulatedRig::new(&model, rig_config.clone());
    let mut core = LoopCore::new(LoopConfig {
        force_hold: hold,
        start_time: t0,
        ..LoopConfig::trimmed_free_flight(
            &model,
            &eq,
            rate_hz,
            rig.sensor().calibration().clone(),
            rig_config.payload,
            rig_config.mount,
        )
    });
    let mut command = core.initial_command();
    let mut trajectory = Vec::new();
    let mut exit_after = None;
    for _ in 0..(max_time * f64::from(rate_hz)) as usize {
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        assert!(
            !sample.status.any_saturated(),
            "saturated at sample {}",
            sample.sequence
        );
        let out = core.step(&sample.counts, &truth.kinematics);
        trajectory.push((out.time - t0, out.state));
        if !out.inside_envelope {
            exit_after = Some(out.time - t0);
            break;
        }
        command = out.command;
    }
    Flight {
        trajectory,
        exit_after,
    }
}

fn free_flight(t0: f64, max_time: f64, step: f64) -> Flight {
    let model = load_builtin("G").unwrap();
    let run = simulate(&Scenario {
        label: "reference".into(),
        model,
        dynamics: Dynamics::Nltp,
        perturbation: [0.0; 4],
        t0,
        duration: max_time,
        envelope: Some(Envelope::free_flight()),
        integrator: AdaptiveOptions::new(Method::Dopri5, 1e-11, 1e-13),
        output: Output::Every(step),
    })
    .unwrap();
    let trajectory = run
        .trajectory
        .times
        .iter()
        .zip(&run.trajectory.states)
        .map(|(t, y)| (t - t0, *y))
        .collect();
    Flight {
        trajectory,
        exit_after: run.exit_after,
    }
}

/// Largest discrepancy of each state over `horizon`, as a fraction of
/// that state's range in the reference.
fn discrepancy(rig: &Flight, reference: &Flight, horizon: f64) -> [f64; 4] {
    let mut range = [(f64::INFINITY, f64::NEG_INFINITY); 4];
    for (t, y) in &reference.trajectory {
        if *t <= horizon {
            for i in 0..4 {
                range[i] = (range[i].0.min(y[i]), range[i].1.max(y[i]));
            }
        }
    }
    let mut worst = [0.0f64; 4];
    let last = reference.trajectory.len() - 1;
    for (i, ((t, a), (tr, b))) in rig
        .trajectory
        .iter()
        .zip(reference.trajectory.iter().skip(1))
        .enumerate()
    {
        if (t - tr).abs() > 1e-9 {
            // Only the reference's final point, its exact exit, is off the grid.
            assert_eq!(i + 1, last, "time grids differ: {t} vs {tr}");
            break;
        }
        if *t > horizon {
            break;
        }
        for i in 0..4 {
            worst[i] = worst[i].max((a[i] - b[i]).abs() / (range[i].1 - range[i].0));
        }
    }
    worst
}

#[test]
fn closed_loop_virtual_free_flight_is_the_nltp_solution() {
    let model = load_builtin("G").unwrap();
    let persistent = most_persistent_t0(&model).unwrap();
    let max_time = 3.0;
    for t0 in [0.0, persistent] {
        let reference = free_flight(t0, max_time, 1e-4);
        let ref_exit = reference.exit_after.unwrap();
        for hold in [ForceHold::ZeroOrder, ForceHold::Linear] {
            let rig = closed_loop(10_000, t0, max_time, hold);
            let rig_exit = rig.exit_after.unwrap();
            let worst = discrepancy(&rig, &reference, rig_exit.min(ref_exit));
            println!(
                "10 kHz, {hold:?} hold, t0 = {t0:.4} s: exit {rig_exit:.4} s vs NLTP {ref_exit:.4} s; worst discrepancy to exit: \
                 u {:.2}%, w {:.2}%, q {:.2}%, theta {:.2}% of range",
                100.0 * worst[0],
                100.0 * worst[1],
                100.0 * worst[2],
                100.0 * worst[3]
            );
            if hold == ForceHold::Linear {
                assert!(worst.iter().all(|w| *w < 0.02), "{worst:?}");
                assert!(
                    (rig_exit - ref_exit).abs() < 1e-3,
                    "exits {rig_exit} vs {ref_exit}"
                );
            }
        }
    }
}

#[test]
fn halving_the_sample_interval_shows_each_holds_order() {
    let model = load_builtin("G").unwrap();
    let t0 = most_persistent_t0(&model).unwrap();
    // A horizon well inside both exits, the same for every rate.
    let horizon = 0.4;
    for (hold, order) in [(ForceHold::ZeroOrder, 1.0), (ForceHold::Linear, 2.0)] {
        let mut errors = Vec::new();
        for rate in [5_000u32, 10_000, 20_000] {
            let reference = free_flight(t0, horizon + 0.01, 1.0 / f64::from(rate));
            let rig = closed_loop(rate, t0, horizon + 0.01, hold);
            let worst = discrepancy(&rig, &reference, horizon);
            errors.push(worst.iter().copied().fold(0.0, f64::max));
        }
        let ratios = [errors[0] / errors[1], errors[1] / errors[2]];
        println!(
            "{hold:?} hold, max discrepancy by 0.4 s: 5 kHz {:.4}%, 10 kHz {:.4}%, 20 kHz {:.4}%; ratios {:.2}, {:.2}",
            100.0 * errors[0],
            100.0 * errors[1],
            100.0 * errors[2],
            ratios[0],
            ratios[1]
        );
        // Halving the interval divides the error by 2^order: at least 1.8
        // for first order, as the issue asks; for the linear hold at least
        // 2.8, since at 20 kHz the balance's quantisation (5e-7 N a count
        // on this widely ranged balance) starts to show.
        let needed = if order == 1.0 { 1.8 } else { 2.8 };
        assert!(ratios.iter().all(|r| *r >= needed), "{hold:?}: {errors:?}");
    }
}

/// A trial's model time starts at its release: after a reset the next
/// step is at t0 + dt, not where the trial before left the clock. A loop
/// configured as the logs before it were (`clock_per_trial` false, which
/// a logged plan without the key gives) runs the clock on, so their
/// replay still matches.
#[test]
fn each_trial_restarts_the_model_clock_unless_the_plan_predates_it() {
    let model = load_builtin("G").unwrap();
    let eq = forward_flight(&model).unwrap();
    let rig_config = RigConfig::reference(&model);
    let rate = rig_config.sample_rate_hz;
    let dt = 1.0 / f64::from(rate);
    let plan_without_key: tether_rig::control::ExperimentPlan = toml::from_str(
        r#"class = "closed_loop"
trials = 2
trial_time_s = 1.0
rest_s = 1.0
force_hold = "linear"
coupling_alpha = 1.0
coupling_speed = 1.0
protocol_time_scale = 1.0
"#,
    )
    .unwrap();
    assert!(!plan_without_key.clock_per_trial);
    for clock_per_trial in [true, false] {
        let mut rig = SimulatedRig::new(&model, rig_config.clone());
        let mut core = LoopCore::new(LoopConfig {
            start_time: 0.5,
            clock_per_trial,
            ..LoopConfig::trimmed_free_flight(
                &model,
                &eq,
                rate,
                rig.sensor().calibration().clone(),
                rig_config.payload,
                rig_config.mount,
            )
        });
        let command = core.initial_command();
        let mut step = |core: &mut LoopCore| {
            let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
            core.step(&sample.counts, &truth.kinematics).time
        };
        let first = step(&mut core);
        for _ in 0..99 {
            step(&mut core);
        }
        core.reset();
        let after_reset = step(&mut core);
        assert_eq!(first, 0.5 + dt);
        let expected = if clock_per_trial {
            first
        } else {
            0.5 + 100.0 * dt + dt
        };
        assert_eq!(after_reset, expected, "clock_per_trial {clock_per_trial}");
    }
}
