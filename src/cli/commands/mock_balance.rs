//! `tether mock-balance`: the simulated rig as a separate process.

use std::io::Write;

use anyhow::{Context, Result, anyhow, bail};

use crate::balance::CanLayout;
use crate::cli::{CanLayoutArg, MockBalanceArgs};
use crate::model::load_builtin;
use crate::sim::{MockBalanceOptions, RigConfig, ScheduledFault, serve_can, serve_serial};

pub fn run(args: MockBalanceArgs) -> Result<()> {
    if args.rate == 0 {
        bail!("--rate must be at least 1 Hz");
    }
    if let Some(d) = args.duration.filter(|d| !(d.is_finite() && *d > 0.0)) {
        bail!("--duration must be positive and finite, got {d}");
    }
    if !(args.noise_counts.is_finite() && args.noise_counts >= 0.0) {
        bail!(
            "--noise-counts must be finite and not negative, got {}",
            args.noise_counts
        );
    }
    if !args.clock_ppm.is_finite() || args.clock_ppm.abs() > 1e4 {
        bail!(
            "--clock-ppm must be finite and within ±10000, got {}",
            args.clock_ppm
        );
    }
    let faults = args
        .fault
        .iter()
        .map(|text| ScheduledFault::parse(text).map_err(|e| anyhow!("--fault: {e}")))
        .collect::<Result<Vec<_>>>()?;
    let locust = load_builtin(&args.locust)?;
    let mut rig = RigConfig::reference(&locust);
    rig.sample_rate_hz = args.rate;
    rig.seed = args.seed;
    rig.sensor.noise_counts = args.noise_counts;
    rig.ideal_actuators = !args.realistic;
    rig.clock_ppm = args.clock_ppm;
    rig.faults = faults;
    let options = MockBalanceOptions {
        rig,
        locust,
        samples: args
            .duration
            .map(|d| (d * f64::from(args.rate)).round() as u64),
        autostart: args.autostart,
        lockstep: args.lockstep,
        link: args.link.clone(),
    };
    // The announcements are how a host finds the ports; a host that stops
    // listening afterwards must not bring the device down (no println!,
    // which panics on a closed pipe).
    let mut out = std::io::stdout();
    let report = match &args.can {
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
    let _ = writeln!(
        out,
        "made {} samples ({} sent late after a stall), answered {} commands, took {} setpoints, \
         dropped {} unread platform frames",
        report.samples_made,
        report.sent_late,
        report.commands,
        report.setpoints,
        report.platform_frames_dropped
    );
    Ok(())
}
