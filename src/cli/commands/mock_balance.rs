//! `tether mock-balance`: the simulated rig as a separate process.

use std::io::Write;

use anyhow::{Context, Result, anyhow, bail};

use crate::balance::CanLayout;
use crate::cli::{CanLayoutArg, MockBalanceArgs};
use crate::model::load_builtin;
use crate::sim::{MockBalanceOptions, RigConfig, ScheduledFault, serve_can, serve_serial};

pub fn run(args: MockBalanceArgs) -> Result<()> {
    let (locust, mut rig) = match &args.config {
        Some(path) => {
            let spec = crate::rig::RigSpec::load(path)?;
            let rig = spec.simulated(path)?.clone();
            (spec.model, rig)
        }
        None => {
            let locust = load_builtin("G")?;
            let mut rig = RigConfig::reference(&locust);
            rig.sensor.noise_counts = 20.0;
            (locust, rig)
        }
    };
    let locust = match &args.locust {
        Some(name) => {
            let chosen = load_builtin(name)?;
            rig.retarget(&chosen);
            chosen
        }
        None => locust,
    };
    if let Some(rate) = args.rate {
        if rate == 0 || rate > 100_000 {
            bail!("--rate must be 1..=100000 Hz, got {rate}");
        }
        rig.sample_rate_hz = rate;
    }
    if let Some(d) = args.duration.filter(|d| !(d.is_finite() && *d > 0.0)) {
        bail!("--duration must be positive and finite, got {d}");
    }
    if let Some(noise) = args.noise_counts {
        if !(noise.is_finite() && noise >= 0.0) {
            bail!("--noise-counts must be finite and not negative, got {noise}");
        }
        rig.sensor.noise_counts = noise;
    }
    if let Some(ppm) = args.clock_ppm {
        if !ppm.is_finite() || ppm.abs() > 1e4 {
            bail!("--clock-ppm must be finite and within ±10000, got {ppm}");
        }
        rig.clock_ppm = ppm;
    }
    if let Some(seed) = args.seed {
        rig.seed = seed;
    }
    if args.realistic {
        rig.ideal_actuators = false;
    }
    if args.ideal {
        rig.ideal_actuators = true;
    }
    for text in &args.fault {
        rig.faults
            .push(ScheduledFault::parse(text).map_err(|e| anyhow!("--fault: {e}"))?);
    }
    if args.trim_equilibrium {
        let trim = crate::model::forward_flight(&locust)?;
        rig.initial_pose = crate::sim::PlatformPose {
            pitch: trim.alpha,
            surge: 0.0,
            heave: 0.0,
        };
        rig.tunnel_speed = trim.speed;
    }
    if args.setpoint_latency_samples == Some(0) {
        bail!(
            "--setpoint-latency-samples must be at least 1: sample q is made before its setpoint exists"
        );
    }
    // The command line's latch, else the config's when it is one.
    let setpoint_latency_samples = args
        .setpoint_latency_samples
        .or((rig.setpoint_latency_samples > 1).then_some(rig.setpoint_latency_samples));
    let rate = rig.sample_rate_hz;
    let options = MockBalanceOptions {
        rig,
        locust,
        samples: args.duration.map(|d| (d * f64::from(rate)).round() as u64),
        autostart: args.autostart,
        lockstep: args.lockstep,
        setpoint_latency_samples,
        link: args.link.clone(),
        truth: args.truth.clone(),
    };
    // The announcements are how a host finds the ports; a host that stops
    // listening afterwards must not bring the device down (no println!,
    // which panics on a closed pipe).
    let mut out = std::io::stdout();
    let outcome = match &args.can {
        Some(interface) => {
            let layout = match args.can_layout {
                CanLayoutArg::Fd => CanLayout::Fd,
                CanLayoutArg::Classic => CanLayout::Classic,
            };
            let _ = writeln!(out, "can: {interface}");
            let _ = out.flush();
            serve_can(&options, interface, layout)
                .with_context(|| format!("mock balance on {interface}"))?
        }
        None => serve_serial(&options, |what, path| {
            let _ = writeln!(out, "{what}: {path}");
            let _ = out.flush();
        })
        .context("mock balance")?,
    };
    for fault in &outcome.injected {
        let _ = writeln!(
            out,
            "injected: samples {}..{}: {:?}",
            fault.start_sample, fault.end_sample, fault.fault
        );
    }
    let report = outcome.report;
    let _ = writeln!(
        out,
        "made {} samples ({} sent late after a stall), answered {} commands, took {} setpoints, \
         dropped {} unread platform frames, dropped {} setpoints that came after their tick, \
         extrapolated {} ticks",
        report.samples_made,
        report.sent_late,
        report.commands,
        report.setpoints,
        report.platform_frames_dropped,
        report.setpoints_late,
        report.ticks_extrapolated
    );
    Ok(())
}
