//! Virtual free flight on realistic stages: the cueing's lag compensation
//! against the ideal rig (the reference) and against commanding the lagging
//! stages directly; and the envelope-exit reaction on those stages.

use tether_rig::control::{
    FirstTrial, LoopConfig, LoopCore, Phase, Session, SessionConfig, TrialSummary,
};
use tether_rig::cueing::CueingConfig;
use tether_rig::model::{Envelope, forward_flight, load_builtin};
use tether_rig::simulated_rig::{RigConfig, SimulatedRig};
use tether_rig::stages::{PlatformPose, Stages};

const RATE: u32 = 10_000;

struct Flown {
    trials: Vec<TrialSummary>,
    /// RMS and max of achieved − desired flow in trials: alpha (rad), U (m/s).
    alpha_error: (f64, f64),
    speed_error: (f64, f64),
    saturated_samples: u64,
    /// The pitch stage's extreme positions over the run, rad.
    pitch_range: (f64, f64),
    done: bool,
    /// The first trial's flow angle, a sample at a time, rad.
    first_trial_alpha: Vec<f64>,
    /// Each envelope exit: the first sample whose state was outside, the
    /// sample whose phase turned to the return, the stage's pitch rate
    /// then and 30 ms later (rad/s).
    exits: Vec<(u64, u64, f64, f64)>,
    /// Samples from reaching trim to the next trial's start.
    rests: Vec<u64>,
    /// The largest change of the pitch command's step from one sample to
    /// the next on the returns, after their first 10 ms, rad.
    return_command_jerk: f64,
}

fn fly(realistic_stages: bool, cueing: CueingConfig) -> Flown {
    let model = load_builtin("G").unwrap();
    let trim = forward_flight(&model).unwrap();
    let mut rig_config = RigConfig::reference(&model);
    rig_config.ideal_actuators = !realistic_stages;
    rig_config.initial_pose = PlatformPose {
        pitch: trim.alpha,
        surge: 0.0,
        heave: 0.0,
    };
    rig_config.tunnel_speed = trim.speed;
    let mut rig = SimulatedRig::new(&model, rig_config.clone());
    let core = LoopCore::new(LoopConfig {
        envelope: Envelope::free_flight(),
        cueing,
        ..LoopConfig::trimmed_free_flight(
            &model,
            &trim,
            RATE,
            rig.sensor().calibration().clone(),
            rig_config.payload,
            rig_config.mount,
        )
    });
    let mut session = Session::new(
        core,
        SessionConfig {
            trials: 3,
            trial_time_limit: 2.0,
            rest_time: 0.2,
            return_pitch_rate: 1.0,
            return_pitch_acceleration: 2500.0,
            return_speed_rate: 2.0,
            first_trial: FirstTrial::AtFirstSample,
        },
    );
    let mut command = session.command();
    let mut desired: Option<(f64, f64)> = None;
    let (mut alpha_sq, mut speed_sq, mut n) = (0.0, 0.0, 0u64);
    let (mut alpha_max, mut speed_max) = (0.0f64, 0.0f64);
    let mut saturated_samples = 0;
    let mut pitch_range = (f64::INFINITY, f64::NEG_INFINITY);
    let mut first_trial_alpha = Vec::new();
    let mut exits: Vec<(u64, u64, f64, f64)> = Vec::new();
    let mut first_outside: Option<u64> = None;
    let mut rests = Vec::new();
    let mut rest_began: Option<u64> = None;
    let mut previous_phase = session.phase();
    let mut return_commands: Vec<f64> = Vec::new();
    let mut return_command_jerk = 0.0f64;
    for k in 0..u64::from(20 * RATE) {
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        if sample.status.any_saturated() {
            saturated_samples += 1;
        }
        let pitch = truth.kinematics.pitch;
        pitch_range = (pitch_range.0.min(pitch), pitch_range.1.max(pitch));
        let step = session.step(&sample.counts, sample.status, &truth.kinematics);
        // The flow the insect got at this sample against what the
        // equations asked for at the last one.
        if let (Some((alpha, speed)), Some(_)) = (desired, step.flight) {
            let (da, du) = (truth.alpha - alpha, truth.speed - speed);
            alpha_sq += da * da;
            speed_sq += du * du;
            alpha_max = alpha_max.max(da.abs());
            speed_max = speed_max.max(du.abs());
            n += 1;
        }
        if let Some((out, ..)) = step.flight
            && !out.inside_envelope
        {
            first_outside.get_or_insert(k);
        }
        match (previous_phase, step.phase) {
            (Phase::Running { .. }, Phase::Returning { .. }) => {
                if let Some(outside) = first_outside.take() {
                    exits.push((outside, k, truth.kinematics.pitch_rate, f64::NAN));
                }
            }
            (Phase::Returning { .. }, Phase::Resting { .. }) => rest_began = Some(k),
            (Phase::Resting { .. }, Phase::Running { .. }) => {
                rests.extend(rest_began.take().map(|began| k - began));
            }
            _ => {}
        }
        previous_phase = step.phase;
        if let Some(exit) = exits.last_mut()
            && k == exit.1 + u64::from(RATE) * 3 / 100
        {
            exit.3 = truth.kinematics.pitch_rate;
        }
        desired = step.flight.map(|(out, ..)| (out.alpha, out.speed));
        if let Some((out, 0, _)) = step.flight {
            first_trial_alpha.push(out.alpha);
        }
        command = step.command;
        if matches!(step.phase, Phase::Returning { .. }) {
            return_commands.push(command.pose.pitch);
            if let [.., a, b, c] = return_commands[..]
                && return_commands.len() > (RATE / 100) as usize
            {
                return_command_jerk = return_command_jerk.max((c - 2.0 * b + a).abs());
            }
        } else {
            return_commands.clear();
        }
        if matches!(step.phase, Phase::Done | Phase::Fault { .. }) {
            break;
        }
    }
    let rms = |sq: f64| (sq / n.max(1) as f64).sqrt();
    Flown {
        done: session.phase() == Phase::Done,
        trials: session.trials.clone(),
        alpha_error: (rms(alpha_sq), alpha_max),
        speed_error: (rms(speed_sq), speed_max),
        saturated_samples,
        pitch_range,
        return_command_jerk,
        first_trial_alpha,
        exits,
        rests,
    }
}

#[test]
fn realistic_stages_through_the_cueing_fly_the_trials_the_ideal_rig_flies() {
    let ideal = fly(false, CueingConfig::ideal(RATE));
    let cued = fly(true, CueingConfig::for_stages(&Stages::realistic(), RATE));
    let direct = fly(true, CueingConfig::ideal(RATE));
    for (name, run) in [("ideal", &ideal), ("cued", &cued), ("direct", &direct)] {
        println!(
            "{name:>6}: trials {:?}; alpha error RMS {:.3} deg, max {:.3} deg; U error RMS {:.4} m/s, max {:.4} m/s; {} saturated samples; pitch stage {:.1}..{:.1} deg",
            run.trials
                .iter()
                .map(|t| (format!("{:.4} s", t.duration), t.end))
                .collect::<Vec<_>>(),
            run.alpha_error.0.to_degrees(),
            run.alpha_error.1.to_degrees(),
            run.speed_error.0,
            run.speed_error.1,
            run.saturated_samples,
            run.pitch_range.0.to_degrees(),
            run.pitch_range.1.to_degrees(),
        );
    }
    // Three trials, each ended by the envelope, returned from and rested
    // after, with nothing saturated on the way, and the stage inside its
    // ±40° throughout.
    assert!(cued.done, "{:?}", cued.trials);
    assert_eq!(cued.trials.len(), 3);
    assert_eq!(cued.saturated_samples, 0);
    assert!(cued.pitch_range.0 > -40f64.to_radians() && cued.pitch_range.1 < 40f64.to_radians());
    // Each envelope exit: the return begins on the very sample whose state
    // left, the stage brakes from its exit rate (tens of rad/s) to a few
    // within 30 ms, and the next trial waits out the rest.
    println!(
        "envelope exits (outside, reaction, pitch rate then and 30 ms on): {:?}",
        cued.exits
    );
    assert_eq!(cued.exits.len(), 3);
    for &(outside, reaction, rate_then, rate_later) in &cued.exits {
        assert_eq!(outside, reaction);
        assert!(
            rate_later.abs() < 5.0 && rate_later.abs() < rate_then.abs(),
            "{rate_then} then {rate_later}"
        );
    }
    // The returns brake and approach without chatter: no command whose
    // step changes by 2 mrad from one sample to the next, which would jerk
    // the 100 Hz servo by ωn²·2e-3 ≈ 790 rad/s², a third of the return's
    // acceleration limit. (Switching between braking and the approach
    // once did that every 11–17 samples, at 20 mrad.)
    println!("return command jerk {:.3e} rad", cued.return_command_jerk);
    assert!(
        cued.return_command_jerk < 2e-3,
        "{}",
        cued.return_command_jerk
    );
    assert!(
        cued.rests.len() == 2 && cued.rests.iter().all(|&r| r >= u64::from(RATE) / 5),
        "{:?}",
        cued.rests
    );
    // The first trial starts from the same trim on the same wing beat as
    // the ideal rig's and flies the same trajectory: within 2% of its
    // alpha range for 0.4 s. (The model is unstable, so small differences
    // grow: the exit times differ by more.)
    let horizon = (0.4 * f64::from(RATE)) as usize;
    let reference = &ideal.first_trial_alpha[..horizon];
    let range = reference.iter().copied().fold(f64::NEG_INFINITY, f64::max)
        - reference.iter().copied().fold(f64::INFINITY, f64::min);
    let worst = reference
        .iter()
        .zip(&cued.first_trial_alpha)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    println!(
        "first trial: cued against ideal alpha within {:.2}% of its range over 0.4 s; exits at {:.4} s and {:.4} s",
        100.0 * worst / range,
        cued.trials[0].duration,
        ideal.trials[0].duration
    );
    assert!(worst < 0.02 * range, "{worst} rad of a {range} rad range");
    assert!(
        cued.alpha_error.0 < 0.3f64.to_radians(),
        "{:?}",
        cued.alpha_error
    );
    assert!(cued.speed_error.0 < 0.01, "{:?}", cued.speed_error);
    // Commanding the same stages directly, the lag makes a different,
    // faster-diverging loop: its first trial is over in a fraction of the
    // time, with an order of magnitude more flow error.
    assert!(
        direct.trials[0].duration < 0.2 * ideal.trials[0].duration,
        "direct {} s",
        direct.trials[0].duration
    );
    assert!(direct.alpha_error.0 > 10.0 * cued.alpha_error.0);
}
