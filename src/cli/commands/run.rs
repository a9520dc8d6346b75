//! `tether run`: closed-loop virtual free flight in trials.
//!
//! Today the rig is the simulated one, in process and sample-clocked, so
//! a run is deterministic. The platform's kinematics for compensation come
//! from the simulated stages, standing in for platform feedback. The
//! real-time loop thread, the serial and CAN paths and logging to MCAP
//! come next.

use std::io::Write;
use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};

use crate::cli::{HoldArg, RunArgs};
use crate::control::{Coupling, ForceHold, LoopConfig, LoopCore, Session, SessionConfig, TrialEnd};
use crate::model::{Envelope, RigidBody, forward_flight};
use crate::plot::{Curve, time_histories};
use crate::sim::{PlatformPose, SimRigSpec, SimulatedRig};

const EMBEDDED_SIM: &str = include_str!("../../../rig-config/sim.toml");

pub fn run(args: RunArgs) -> Result<()> {
    for (name, v) in [("trial-time", args.trial_time), ("rest", args.rest)] {
        if !(v.is_finite() && v > 0.0) {
            bail!("--{name} must be positive and finite, got {v}");
        }
    }
    for (name, v) in [
        ("coupling-alpha", args.coupling_alpha),
        ("coupling-speed", args.coupling_speed),
    ] {
        if !(0.0..=1.0).contains(&v) {
            bail!("--{name} must be in [0, 1], got {v}");
        }
    }
    let spec = match &args.config {
        Some(path) => SimRigSpec::load(path)?,
        None => SimRigSpec::parse(EMBEDDED_SIM, Path::new("rig-config/sim.toml (embedded)"))?,
    };
    let model = spec.locust;
    let trim = forward_flight(&model)?;
    let mut rig_config = spec.rig;
    rig_config.initial_pose = PlatformPose {
        pitch: trim.alpha,
        surge: 0.0,
        heave: 0.0,
    };
    rig_config.tunnel_speed = trim.speed;
    let rate = rig_config.sample_rate_hz;
    let mut rig = SimulatedRig::new(&model, rig_config.clone());
    let core = LoopCore::new(LoopConfig {
        force_hold: match args.hold {
            HoldArg::Linear => ForceHold::Linear,
            HoldArg::Zero => ForceHold::ZeroOrder,
        },
        sample_rate_hz: rate,
        calibration: rig.sensor().calibration().clone(),
        payload: rig_config.payload,
        mount: rig_config.mount,
        body: RigidBody::of(&model),
        coupling: Coupling {
            alpha: args.coupling_alpha,
            speed: args.coupling_speed,
        },
        reference_alpha: trim.alpha,
        reference_speed: trim.speed,
        envelope: Envelope::free_flight(),
        initial_state: trim.state(),
        start_time: 0.0,
    });
    let mut session = Session::new(
        core,
        SessionConfig {
            trials: args.trials,
            trial_time_limit: args.trial_time,
            rest_time: args.rest,
            return_pitch_rate: 1.0,
            return_speed_rate: 2.0,
        },
    );
    println!(
        "tether run: closed-loop virtual free flight of locust {} on the simulated rig ({} actuators, {rate} Hz), {} trials",
        model.name,
        if rig_config.ideal_actuators {
            "ideal"
        } else {
            "realistic"
        },
        args.trials
    );
    println!(
        "trim: forward-flight equilibrium alpha {:.2} deg, U {:.3} m/s, theta {:.2} deg",
        trim.alpha.to_degrees(),
        trim.speed,
        trim.theta.to_degrees()
    );
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("cannot create {}", args.out_dir.display()))?;
    let csv_path = args.out_dir.join(format!("{}.csv", args.name));
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(&csv_path)
            .with_context(|| format!("cannot write {}", csv_path.display()))?,
    );
    writeln!(
        csv,
        "sample,trial,t_s,u_m_per_s,w_m_per_s,q_rad_per_s,theta_rad,alpha_rad,U_m_per_s,X_N,Z_N,M_N_m,\
         cmd_pitch_rad,cmd_tunnel_m_per_s,achieved_alpha_rad,achieved_U_m_per_s,true_X_N,true_Z_N,true_M_N_m"
    )?;
    let mut compute_ns: Vec<u32> = Vec::new();
    let mut cueing_alpha: Vec<f64> = Vec::new();
    let mut cueing_speed: Vec<f64> = Vec::new();
    let mut curves: Vec<(Vec<f64>, Vec<[f64; 4]>)> = Vec::new();
    let mut desired = (trim.alpha, trim.speed);
    let mut command = session.command();
    let limit =
        (f64::from(args.trials) * (args.trial_time + args.rest + 2.0) * f64::from(rate)) as u64;
    let mut saturated = 0u64;
    for k in 0..limit {
        let (sample, truth) = rig.step(command.pose, command.tunnel_speed);
        let start = Instant::now();
        let step = session.step(&sample.counts, &truth.kinematics);
        compute_ns.push(start.elapsed().as_nanos().min(u128::from(u32::MAX)) as u32);
        if let Some((out, trial, since)) = step.flight {
            if sample.status.any_saturated() {
                saturated += 1;
            }
            // Cueing error: the flow the insect got against the flow the
            // equations asked for at this sample.
            cueing_alpha.push(truth.alpha - desired.0);
            cueing_speed.push(truth.speed - desired.1);
            let t = (k + 1 - since) as f64 / f64::from(rate);
            if curves.len() <= trial as usize {
                curves.push((Vec::new(), Vec::new()));
            }
            let curve = &mut curves[trial as usize];
            if k % 10 == 0 {
                curve.0.push(t);
                curve.1.push(out.state);
            }
            let [u, w, q, theta] = out.state;
            writeln!(
                csv,
                "{k},{trial},{t:.6},{u:.9e},{w:.9e},{q:.9e},{theta:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e}",
                out.alpha,
                out.speed,
                out.forces.x,
                out.forces.z,
                out.forces.m,
                out.command.pose.pitch,
                out.command.tunnel_speed,
                truth.alpha,
                truth.speed,
                truth.locust.forces.x,
                truth.locust.forces.z,
                truth.locust.forces.m
            )?;
            desired = (out.alpha, out.speed);
        } else {
            desired = (step.command.pose.pitch, step.command.tunnel_speed);
        }
        command = step.command;
        if step.phase == crate::control::Phase::Done {
            break;
        }
    }
    csv.flush()?;
    println!(
        "{:<6} {:>10} {:>16} {:>18} {:>18}",
        "trial", "duration", "ended by", "alpha range (deg)", "U range (m/s)"
    );
    for t in &session.trials {
        let ended = match t.end {
            TrialEnd::LeftEnvelope => "envelope exit",
            TrialEnd::TimeLimit => "time limit",
            TrialEnd::NonFiniteMeasurement => "bad measurement",
        };
        println!(
            "{:<6} {:>9.4}s {:>16} {:>8.2} .. {:>6.2} {:>8.3} .. {:>6.3}",
            t.index + 1,
            t.duration,
            ended,
            t.alpha_range.0.to_degrees(),
            t.alpha_range.1.to_degrees(),
            t.speed_range.0,
            t.speed_range.1
        );
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let max_abs = |v: &[f64]| v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
    println!(
        "cueing error: alpha RMS {:.3} deg, max {:.3} deg; U RMS {:.4} m/s, max {:.4} m/s",
        rms(&cueing_alpha).to_degrees(),
        max_abs(&cueing_alpha).to_degrees(),
        rms(&cueing_speed),
        max_abs(&cueing_speed)
    );
    compute_ns.sort_unstable();
    let pct = |p: f64| {
        compute_ns
            .get(((compute_ns.len().max(1) - 1) as f64 * p) as usize)
            .copied()
            .unwrap_or(0)
    };
    println!(
        "loop compute per sample: p50 {:.2} us, p99 {:.2} us, max {:.2} us over {} samples; lost 0 (in process), saturated samples in trials {saturated}",
        f64::from(pct(0.5)) / 1e3,
        f64::from(pct(0.99)) / 1e3,
        f64::from(pct(1.0)) / 1e3,
        compute_ns.len()
    );
    println!("wrote {}", csv_path.display());
    let labels: Vec<String> = (1..=curves.len()).map(|i| format!("trial {i}")).collect();
    let plot: Vec<Curve<'_>> = curves
        .iter()
        .zip(&labels)
        .enumerate()
        .map(|(i, ((times, states), label))| Curve {
            label,
            times,
            states,
            group: i,
            dashed: false,
        })
        .collect();
    let png = args.out_dir.join(format!("{}.png", args.name));
    time_histories(
        &png,
        "tether run: closed-loop virtual free flight, simulated rig",
        &plot,
    )?;
    println!("wrote {}", png.display());
    Ok(())
}
