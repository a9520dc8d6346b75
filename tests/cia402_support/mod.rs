//! Shared by the CiA 402 tests: a closed-loop run's pitch trajectory, and
//! the drive's servo replayed on it as the reference the drive must match.

#![allow(dead_code)]

use tether_rig::canopen::cia402::State;
use tether_rig::control::{ForceHold, LoopConfig, LoopCore};
use tether_rig::model::{forward_flight, load_builtin};
use tether_rig::simulated_rig::cia402_drive::ServoModel;
use tether_rig::simulated_rig::{RigConfig, SimulatedRig};
use tether_rig::stages::PlatformPose;

/// The states a disable walks an enabled drive through: disable
/// operation (the drive's own ramp), shutdown, disable voltage.
pub const DISABLE_WALK: [State; 4] = [
    State::OperationEnabled,
    State::SwitchedOn,
    State::ReadyToSwitchOn,
    State::SwitchOnDisabled,
];

/// The pitch the loop commanded, one value per `1/rate_hz`, for
/// `seconds`: locust G in virtual free flight on the simulated rig (with
/// its sensor noise). Past the envelope exit, the run is played backwards
/// and forwards again, so the trajectory stays continuous.
pub fn closed_loop_pitch(rate_hz: u32, seconds: f64) -> Vec<f64> {
    let model = load_builtin("G").unwrap();
    let eq = forward_flight(&model).unwrap();
    let mut rig_config = RigConfig::reference(&model);
    rig_config.sample_rate_hz = rate_hz;
    rig_config.ideal_actuators = true;
    rig_config.initial_pose = PlatformPose {
        pitch: eq.alpha,
        surge: 0.0,
        heave: 0.0,
    };
    rig_config.tunnel_speed = eq.speed;
    let mut rig = SimulatedRig::new(&model, rig_config.clone());
    let mut core = LoopCore::new(LoopConfig {
        force_hold: ForceHold::ZeroOrder,
        ..LoopConfig::trimmed_free_flight(
            &model,
            &eq,
            rate_hz,
            rig.sensor().calibration().clone(),
            rig_config.payload,
            rig_config.mount,
        )
    });
    let n = (seconds * f64::from(rate_hz)) as usize;
    let mut command = core.initial_command();
    let mut run = vec![command.pose.pitch];
    while run.len() < n {
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        let out = core.step(&sample.counts, &truth.kinematics);
        if !out.inside_envelope {
            break;
        }
        command = out.command;
        run.push(command.pose.pitch);
    }
    let mut out = Vec::with_capacity(n);
    let mut forward = true;
    while out.len() < n {
        if forward {
            out.extend(run.iter().copied());
        } else {
            out.extend(run.iter().rev().copied());
        }
        forward = !forward;
    }
    out.truncate(n);
    out
}

/// Where the drive must be after each cycle's TPDO, replaying its servo on
/// the targets sent (counts): TPDO k samples the motion after the target
/// of cycle k-2 took effect at SYNC k-1 (one cycle of latency, one of
/// motion).
pub fn replay_servo(targets: &[i32], start: f64, servo_hz: f64, damping: f64, dt: f64) -> Vec<f64> {
    let mut servo = ServoModel::new(servo_hz, damping, start);
    let mut out = Vec::with_capacity(targets.len());
    let mut latched = start;
    for &t in targets {
        out.push(servo.position);
        servo.step(dt, latched);
        latched = f64::from(t);
    }
    out
}
