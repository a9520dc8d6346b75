//! `tether mock-balance`: the simulated balance as a separate process.

use std::io::Write;

use anyhow::{Context, Result, bail};

use crate::cli::MockBalanceArgs;
use crate::model::load_builtin;
use crate::sim::{MockBalanceOptions, serve_serial};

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
    let options = MockBalanceOptions {
        sample_rate_hz: args.rate,
        samples: args
            .duration
            .map(|d| (d * f64::from(args.rate)).round() as u64),
        locust: load_builtin(&args.locust)?,
        seed: args.seed,
        noise_counts: args.noise_counts,
        autostart: args.autostart,
    };
    let report = serve_serial(&options, |path| {
        println!("serial: {path}");
        let _ = std::io::stdout().flush();
    })
    .context("mock balance")?;
    println!(
        "streamed {} samples ({} sent late after a stall), answered {} commands",
        report.samples_sent, report.sent_late, report.commands
    );
    Ok(())
}
