//! `tether mock-balance`: the simulated rig as a separate process.

use std::io::Write;

use anyhow::{Context, Result, bail};

use crate::balance::CanLayout;
use crate::canopen::cia301::NodeId;
use crate::cli::exit::BadArgument;
use crate::cli::{CanLayoutArg, MockBalanceArgs, NetftOutputArg};
use crate::faults::ScheduledFault;
use crate::model::load_builtin;
use crate::simulated_rig::cia402_drive::{DriveConfig, DriveFault, report_line};
use crate::simulated_rig::{
    MockBalanceOptions, NetftOptions, NetftOutput, RigConfig, SharedDrive, serve_can, serve_netft,
    serve_serial,
};

/// A free-running mock's latch when nothing sets one: the reference
/// firmware's, as `rig-config/rig-serial.toml` states it.
const FREE_RUNNING_LATCH: u32 = 20;

pub fn run(args: MockBalanceArgs) -> Result<()> {
    if let Some(parent) = args.exit_with_parent {
        crate::rt::exit_with_parent(parent).map_err(|e| anyhow::anyhow!(e))?;
    }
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
            return Err(
                BadArgument::new("--rate", format!("must be 1..=100000 Hz, got {rate}")).into(),
            );
        }
        rig.sample_rate_hz = rate;
    }
    if let Some(d) = args.duration.filter(|d| !(d.is_finite() && *d > 0.0)) {
        return Err(BadArgument::new(
            "--duration",
            format!("must be positive and finite, got {d}"),
        )
        .into());
    }
    if let Some(s) = args
        .idle_exit_s
        .filter(|s| !(s.is_finite() && *s > 0.0 && *s <= 1e6))
    {
        return Err(BadArgument::new(
            "--idle-exit-s",
            format!("must be positive and at most 1e6 s, got {s}"),
        )
        .into());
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
        rig.faults.push(
            ScheduledFault::parse(text).map_err(|e| BadArgument::new("--fault", e.to_string()))?,
        );
    }
    if args.trim_equilibrium {
        let trim = crate::model::forward_flight(&locust)?;
        rig.initial_pose = crate::stages::PlatformPose {
            pitch: trim.alpha,
            surge: 0.0,
            heave: 0.0,
        };
        rig.tunnel_speed = trim.speed;
    }
    if args.setpoint_latency_samples == Some(0) {
        return Err(BadArgument::new(
            "--setpoint-latency-samples",
            "must be at least 1: sample q is made before its setpoint exists",
        )
        .into());
    }
    // The command line's latch, else the config's when it is one, else a
    // free-running device's the reference firmware's.
    let setpoint_latency_samples = args
        .setpoint_latency_samples
        .or((rig.setpoint_latency_samples > 1).then_some(rig.setpoint_latency_samples))
        .or((!args.lockstep).then_some(FREE_RUNNING_LATCH));
    let drive = match args.cia402_node {
        Some(node) => {
            let node = NodeId::new(node)
                .ok_or_else(|| BadArgument::new("--cia402-node", "must be 1..=127"))?;
            let positive = |v: f64, what: &str| {
                if v.is_finite() && v > 0.0 {
                    Ok(v)
                } else {
                    Err(BadArgument::new(
                        what,
                        format!("must be positive and finite, got {v}"),
                    ))
                }
            };
            let mut config = DriveConfig::new(node);
            config.servo_hz = positive(args.cia402_servo_hz, "--cia402-servo-hz")?;
            config.damping = positive(args.cia402_damping, "--cia402-damping")?;
            for f in &args.cia402_fault {
                config.faults.push(
                    DriveFault::parse(f)
                        .map_err(|e| BadArgument::new("--cia402-fault", e.to_string()))?,
                );
            }
            Some(SharedDrive {
                config,
                interface: args
                    .cia402_interface
                    .clone()
                    .or(args.can.clone())
                    .unwrap_or_default(),
                counts_per_rad: positive(args.cia402_counts_per_rad, "--cia402-counts-per-rad")?,
            })
        }
        None => None,
    };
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
        drive,
        platform_enabled_at_start: args.platform_enabled_at_start,
        idle_exit_ns: args.idle_exit_s.map(|s| (s * 1e9) as u64),
    };
    // The announcements are how a host finds the ports; a host that stops
    // listening afterwards must not bring the device down (no println!,
    // which panics on a closed pipe).
    let mut out = std::io::stdout();
    if let Some(address) = args.netft {
        return serve_netft_box(&args, &options, address, &mut out);
    }
    let outcome = match &args.can {
        Some(interface) => {
            let layout = match args.can_layout {
                CanLayoutArg::Fd => CanLayout::Fd,
                CanLayoutArg::Classic => CanLayout::Classic,
            };
            let _ = writeln!(out, "can: {interface}");
            if let Some(d) = &options.drive {
                let _ = writeln!(
                    out,
                    "cia402 drive: node {} on {}, moving the pitch stage",
                    d.config.node.get(),
                    d.interface
                );
            }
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
    report_outcome(&outcome, &mut out);
    Ok(())
}

/// `--netft`: the simulated Net F/T on loopback, the platform on a pty.
fn serve_netft_box(
    args: &MockBalanceArgs,
    options: &MockBalanceOptions,
    address: std::net::SocketAddr,
    out: &mut std::io::Stdout,
) -> Result<()> {
    let counts = |v: f64, what: &str| {
        if v.is_finite() && v > 0.0 {
            Ok(v)
        } else {
            Err(BadArgument::new(
                what,
                format!("must be positive and finite, got {v}"),
            ))
        }
    };
    let mut netft = NetftOptions::on(address);
    netft.output = match args.netft_output {
        NetftOutputArg::Ft => NetftOutput::Ft {
            counts_per_n: counts(args.netft_counts_per_n, "--netft-counts-per-n")?,
            counts_per_n_m: counts(args.netft_counts_per_n_m, "--netft-counts-per-n-m")?,
        },
        NetftOutputArg::Gauges => NetftOutput::Gauges,
    };
    if !(1..=40).contains(&args.netft_buffer) {
        bail!(
            "--netft-buffer must be 1..=40 records, got {}",
            args.netft_buffer
        );
    }
    netft.records_per_datagram = args.netft_buffer;
    if args.netft_ft_per_sample == 0 {
        bail!("--netft-ft-per-sample must be at least 1");
    }
    netft.ft_per_sample = args.netft_ft_per_sample;
    if args.lockstep || options.drive.is_some() || options.link.is_some() {
        bail!("--netft is a free-running box: no --lockstep, --link or CiA 402 drive");
    }
    let (outcome, box_report) = serve_netft(options, &netft, |what, path| {
        let _ = writeln!(out, "{what}: {path}");
        let _ = out.flush();
    })
    .with_context(|| format!("simulated Net F/T on {address}"))?;
    let _ = writeln!(
        out,
        "netft: answered {} requests ({} unreadable), sent {} records in {} datagrams",
        box_report.requests,
        box_report.bad_requests,
        box_report.records_sent,
        box_report.datagrams_sent
    );
    report_outcome(&outcome, out);
    Ok(())
}

fn report_outcome(outcome: &crate::simulated_rig::MockOutcome, out: &mut std::io::Stdout) {
    for fault in &outcome.injected {
        let _ = writeln!(
            out,
            "injected: samples {}..{}: {:?}",
            fault.start_sample, fault.end_sample, fault.fault
        );
    }
    if let Some((c, state)) = outcome.drive {
        let _ = writeln!(out, "{}", report_line(&c, state));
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
}
