//! The session's reactions, against the simulated rig's scheduled faults
//! and flight bouts: a saturated channel stops motion at once; a locust
//! that stops flying ends the trial, and the next waits for flight.

use tether_rig::control::{
    Coupling, FirstTrial, LoopConfig, LoopCore, Phase, Session, SessionConfig, TrialEnd,
};
use tether_rig::faults::{Fault, ScheduledFault};
use tether_rig::model::{Envelope, forward_flight, load_builtin};
use tether_rig::simulated_rig::{RigConfig, SimulatedRig};
use tether_rig::stages::PlatformPose;

/// A session whose first trial starts at the first sample, so that faults
/// and bouts scheduled by sample land inside it.
fn session_and_rig(configure: impl FnOnce(&mut RigConfig)) -> (Session, SimulatedRig) {
    session_and_rig_starting(FirstTrial::AtFirstSample, configure)
}

fn session_and_rig_starting(
    first_trial: FirstTrial,
    configure: impl FnOnce(&mut RigConfig),
) -> (Session, SimulatedRig) {
    let model = load_builtin("G").unwrap();
    let trim = forward_flight(&model).unwrap();
    let mut rig_config = RigConfig::reference(&model);
    rig_config.sensor.counts_per_unit = [2e6, 2e6, 2e6, 1e8, 1e8, 1e8];
    rig_config.initial_pose = PlatformPose {
        pitch: trim.alpha,
        surge: 0.0,
        heave: 0.0,
    };
    rig_config.tunnel_speed = trim.speed;
    configure(&mut rig_config);
    let rig = SimulatedRig::new(&model, rig_config.clone());
    let core = LoopCore::new(LoopConfig {
        // Speed held: with pitch only the trials last, so bouts and
        // faults land inside them.
        coupling: Coupling {
            alpha: 1.0,
            speed: 0.0,
        },
        envelope: Envelope::from_degrees(0.1, 100.0, -80.0, 80.0),
        ..LoopConfig::trimmed_free_flight(
            &model,
            &trim,
            10_000,
            rig.sensor().calibration().clone(),
            rig_config.payload,
            rig_config.mount,
        )
    });
    let config = SessionConfig {
        trials: 3,
        trial_time_limit: 1.0,
        rest_time: 0.1,
        return_pitch_rate: 1.0,
        return_pitch_acceleration: 1000.0,
        return_speed_rate: 2.0,
        first_trial,
    };
    (Session::new(core, config), rig)
}

#[test]
fn a_saturated_channel_stops_motion_at_once() {
    let (mut session, mut rig) = session_and_rig(|c| {
        c.faults = vec![ScheduledFault {
            at_sample: Some(1500),
            at_s: None,
            fault: Fault::SaturateChannel {
                channel: 4,
                duration_s: 0.01,
            },
        }];
    });
    let mut command = session.command();
    let mut frozen = None;
    for k in 0..4000u64 {
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        let step = session.step(&sample.counts, sample.status, &truth.kinematics);
        if k < 1500 {
            assert!(
                matches!(step.phase, Phase::Running { .. }),
                "{k}: {:?}",
                step.phase
            );
        } else {
            assert_eq!(step.phase, Phase::Fault { sample: 1500 }, "sample {k}");
            // The command never moves again.
            assert_eq!(*frozen.get_or_insert(step.command), step.command);
        }
        command = step.command;
    }
    assert_eq!(
        session.trials.last().map(|t| t.end),
        Some(TrialEnd::SensorFault)
    );
    // The summary names the trigger.
    assert_eq!(session.fault_cause(), Some(TrialEnd::SensorFault));
}

#[test]
fn a_locust_that_stops_flying_ends_the_trial_and_the_next_waits_for_flight() {
    let (mut session, mut rig) = session_and_rig(|c| c.locust.bouts = vec![(0.15, 3.0)]);
    let mut command = session.command();
    let mut second_trial_started = None;
    for k in 0..40_000u64 {
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        let step = session.step(&sample.counts, sample.status, &truth.kinematics);
        if let (Phase::Running { trial: 1, since }, None) = (step.phase, second_trial_started) {
            second_trial_started = Some(since);
        }
        command = step.command;
        let _ = k;
    }
    let first = session.trials[0];
    assert_eq!(first.end, TrialEnd::StoppedFlying, "{first:?}");
    // The rest began at 0.15 s; the detector's verdict follows within 0.4 s.
    assert!(first.duration > 0.15 && first.duration < 0.55, "{first:?}");
    // Back at trim and rested long before the locust flies again at 3 s:
    // the next trial waits for flight to be seen (the detector's hold-off,
    // ~0.1–0.2 s), to be steady (0.5 s more), and for a wing beat to
    // start (at most one 50 ms beat).
    let since = second_trial_started.expect("a second trial");
    let t = since as f64 * 1e-4;
    assert!(t > 3.5 && t < 3.8, "second trial at {t} s");
    println!(
        "stopped flying: trial 1 ended after {:.3} s; trial 2 began at {:.3} s",
        first.duration,
        since as f64 * 1e-4
    );
}

/// The first trial's start, its first sample as the session reports it,
/// and every command before it (the session's phases until then).
fn until_the_first_trial(
    session: &mut Session,
    rig: &mut SimulatedRig,
    samples: u64,
) -> (
    Option<u64>,
    Vec<Phase>,
    Vec<tether_rig::control::PlatformCommand>,
) {
    let mut command = session.command();
    let (mut phases, mut commands) = (Vec::new(), Vec::new());
    for _ in 0..samples {
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        let step = session.step(&sample.counts, sample.status, &truth.kinematics);
        if let Phase::Running { since, .. } = step.phase {
            return (Some(since), phases, commands);
        }
        phases.push(step.phase);
        commands.push(step.command);
        command = step.command;
    }
    (None, phases, commands)
}

/// By default no trial starts before the detector has seen flight: a
/// locust resting for the first second is not moved at all, and its first
/// trial starts once flight is seen (the hold-off, ~0.1–0.2 s), steady
/// (0.5 s) and at a wing beat's start (at most one 50 ms beat).
#[test]
fn a_locust_resting_at_the_start_is_not_moved_until_it_flies() {
    let (mut session, mut rig) = session_and_rig_starting(FirstTrial::OnSteadyFlight, |c| {
        c.locust.bouts = vec![(0.0, 1.0)]
    });
    let trim = session.command();
    let (since, phases, commands) = until_the_first_trial(&mut session, &mut rig, 30_000);
    let since = since.expect("a trial once the locust flies");
    let t = since as f64 * 1e-4;
    assert!(t > 1.5 && t < 1.8, "first trial at {t} s");
    assert!(phases.iter().all(|p| *p == Phase::Armed), "{phases:?}");
    assert!(commands.iter().all(|c| *c == trim), "moved before flight");
    println!("rest 0–1 s: the first trial began at {t:.4} s");
}

/// A locust flying from the first sample still waits for the detector to
/// see it: the verdict is earned, not assumed.
#[test]
fn a_locust_flying_from_the_start_flies_its_first_trial_once_flight_is_seen() {
    let (mut session, mut rig) = session_and_rig_starting(FirstTrial::OnSteadyFlight, |_| {});
    let (since, phases, _) = until_the_first_trial(&mut session, &mut rig, 30_000);
    let t = since.expect("a first trial") as f64 * 1e-4;
    assert!(t > 0.5 && t < 0.8, "first trial at {t} s");
    assert!(phases.iter().all(|p| *p == Phase::Armed), "{phases:?}");
    println!("flying from 0 s: the first trial began at {t:.4} s");
}

/// Told the locust flies from the first sample when it rests, the session
/// starts trial 0 there and ends it as stopped flying once the detector's
/// hold-off has passed with no beat: a tenth of a second, then a return.
#[test]
fn a_first_trial_at_the_first_sample_on_a_resting_locust_ends_as_stopped_flying() {
    let (mut session, mut rig) = session_and_rig(|c| c.locust.bouts = vec![(0.0, 1.0)]);
    let mut command = session.command();
    for _ in 0..5000u64 {
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        command = session
            .step(&sample.counts, sample.status, &truth.kinematics)
            .command;
    }
    let first = session.trials[0];
    assert_eq!(
        (first.first_sample, first.end),
        (0, TrialEnd::StoppedFlying),
        "{first:?}"
    );
    assert!(first.duration >= 0.1 && first.duration < 0.25, "{first:?}");
}

/// A session held before its first sample (as `tether run` holds a closed
/// loop until a free-running link keeps up) waits armed, and once
/// released flies its first trial as trial 0: the hold costs no trial
/// and no return from a trial that never began.
#[test]
fn a_hold_before_the_first_sample_keeps_the_first_trial() {
    let (mut session, mut rig) = session_and_rig(|_| {});
    session.hold_for_link(true);
    let mut command = session.command();
    let mut first_running = None;
    for k in 0..6000u64 {
        if k == 2000 {
            session.hold_for_link(false);
        }
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        let step = session.step(&sample.counts, sample.status, &truth.kinematics);
        if k < 2000 {
            assert!(
                !matches!(step.phase, Phase::Running { .. } | Phase::Returning { .. }),
                "held, at {k}: {:?}",
                step.phase
            );
        }
        if let Phase::Running { trial, .. } = step.phase {
            first_running.get_or_insert((k, trial));
        }
        command = step.command;
    }
    let (at, trial) = first_running.expect("never flew");
    assert!(at >= 2000, "flew at {at}, while held");
    assert_eq!(trial, 0, "the first trial flown");
    assert!(
        session.trials.iter().all(|t| t.end != TrialEnd::Operator),
        "{:?}",
        session.trials
    );
}

/// An operator's hold taken while the link's own hold lasts outlives the
/// link's release: no trial flies until the operator resumes.
#[test]
fn an_operator_s_hold_outlives_the_link_s_release() {
    let (mut session, mut rig) = session_and_rig(|_| {});
    session.hold_for_link(true);
    let mut command = session.command();
    let mut first_running = None;
    for k in 0..8000u64 {
        match k {
            1000 => session.hold(true),
            2000 => session.hold_for_link(false),
            4000 => session.hold(false),
            _ => {}
        }
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        let step = session.step(&sample.counts, sample.status, &truth.kinematics);
        if let Phase::Running { trial, .. } = step.phase {
            first_running.get_or_insert((k, trial));
        }
        command = step.command;
    }
    let (at, trial) = first_running.expect("never flew");
    assert!(at >= 4000, "flew at {at}, while the operator held it");
    assert_eq!(trial, 0);
}

/// A gap on the platform's link longer than its latch rides out, found
/// mid-trial by the loop, ends that trial as a link gap: the stages
/// return to trim and rest, and the next trial flies, where a fault
/// would have ended the session.
#[test]
fn a_link_gap_mid_trial_ends_that_trial_and_the_next_flies() {
    let (mut session, mut rig) = session_and_rig(|_| {});
    let mut command = session.command();
    let mut gap_at = None;
    let mut phases_after = Vec::new();
    for k in 0..30_000u64 {
        if gap_at.is_none()
            && matches!(session.phase(), Phase::Running { trial: 0, since } if k > since + 500)
        {
            session.end_trial(TrialEnd::LinkGap);
            assert!(
                matches!(session.phase(), Phase::Returning { trial: 0 }),
                "{:?}",
                session.phase()
            );
            gap_at = Some(k);
        }
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        let step = session.step(&sample.counts, sample.status, &truth.kinematics);
        if gap_at.is_some() {
            phases_after.push(step.phase);
        }
        command = step.command;
    }
    let gap_at = gap_at.expect("trial 0 ran for 500 samples");
    let first = session.trials[0];
    assert_eq!(first.end, TrialEnd::LinkGap, "{first:?}");
    // It ended at the gap: 500 samples in, 0.05 s.
    assert!(
        (first.duration - 0.05).abs() < 2e-4,
        "{first:?} (gap at {gap_at})"
    );
    assert!(
        phases_after
            .iter()
            .any(|p| matches!(p, Phase::Resting { trial: 0, .. }))
    );
    assert!(
        phases_after
            .iter()
            .any(|p| matches!(p, Phase::Running { trial: 1, .. }))
    );
    assert!(
        !phases_after
            .iter()
            .any(|p| matches!(p, Phase::Fault { .. }))
    );
    assert_eq!(session.fault_cause(), None);
}
