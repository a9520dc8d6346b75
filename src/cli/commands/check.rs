//! `tether check --config RIG`: maps the arguments onto
//! [`crate::run::check::check_rig`] and prints its report, as text or JSON.

use anyhow::Result;

use crate::cli::CheckArgs;
use crate::cli::exit::{BadArgument, Outcome};
use crate::files::FileError;
use crate::rig::{Hardware, RigSpec};
use crate::run::check::{CheckPlan, CheckReport, MAX_MOVE_RAD, check_rig};

pub fn run(args: CheckArgs) -> Result<Outcome> {
    if !(args.move_rad.is_finite() && args.move_rad != 0.0 && args.move_rad.abs() <= MAX_MOVE_RAD) {
        return Err(BadArgument::new(
            "--move-rad",
            format!(
                "must be non-zero and within ±{MAX_MOVE_RAD} rad, found {}",
                args.move_rad
            ),
        )
        .into());
    }
    let spec = RigSpec::load(&args.config)?;
    let Hardware::Devices(devices) = &spec.hardware else {
        return Err(FileError::invalid(
            &args.config,
            "sim",
            "this config describes the simulated rig; tether check brings up real devices \
             ([balance.serial] and [platform.serial], as in rig-config/rig-serial.toml)",
        )
        .into());
    };
    let report = check_rig(
        devices,
        spec.sample_rate_hz,
        &spec.host,
        &spec.stream,
        CheckPlan {
            move_rad: args.move_rad,
        },
    )?;
    if args.json {
        say!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_report(&report);
    }
    Ok(Outcome::Checked {
        first_failure: report.failures.first().map(|f| f.kind),
    })
}

fn print_report(report: &CheckReport) {
    if let Some(b) = &report.balance {
        say!("balance on {}", b.device);
        if let (Some(serial), Some(firmware)) = (b.serial_number, b.firmware_version) {
            say!("  identity: serial {serial:#x}, firmware {firmware:?}");
        }
        say!(
            "  rate: config {} Hz, identity {}, measured {}",
            b.config_rate_hz,
            b.identity_rate_hz
                .map_or("none in its protocol".into(), |r| format!("{r} Hz")),
            b.measured_rate_hz
                .map_or("not measured".into(), |r| format!("{r:.2} Hz"))
        );
        say!(
            "  at rest: {} samples, {} missing, {} rejected",
            b.samples,
            b.missing,
            b.rejected
        );
        say!("  channel      mean          std       max |x|   margin   config tare");
        for c in &b.channels {
            say!(
                "  {:2} {:>4} {:>12.4e} {:>12.4e} {:>12.4e} {:>7.1} % {:>12.4e}",
                c.name,
                format!("[{}]", c.unit.replace(' ', "")),
                c.mean,
                c.std,
                c.max_abs,
                100.0 * c.margin,
                c.config_bias
            );
        }
    }
    if let Some(p) = &report.platform {
        say!("platform on {}", p.device);
        match (
            p.serial_number,
            p.firmware_version,
            p.latch_ticks,
            p.sample_rate_hz,
        ) {
            (Some(serial), Some(firmware), Some(latch), Some(rate)) => say!(
                "  identity: serial {serial:#x}, firmware {firmware:?}, latch {latch} ticks at {rate} Hz"
            ),
            _ => say!("  identity: see its start-up below"),
        }
        say!(
            "  found {} at pitch {:.5} rad, surge {:.5} m, heave {:.5} m",
            p.found_state,
            p.pose[0],
            p.pose[1],
            p.pose[2]
        );
        say!(
            "  heartbeat: {}, longest gap {}",
            p.heartbeat_hz
                .map_or("not timed".into(), |h| format!("{h:.1} Hz")),
            p.longest_heartbeat_gap_s
                .map_or("-".into(), |g| format!("{:.1} ms", g * 1e3))
        );
        if let Some(m) = &p.moved {
            say!(
                "  move: {:+.3} rad and back, {:.2} s each way; feedback reached {:.5} rad and ended at {:.5} rad",
                m.move_rad,
                m.duration_s,
                m.peak_pitch_rad,
                m.end_pitch_rad
            );
            say!(
                "  feedback against {}: {} frames, worst {:.2e} rad (bound {} rad); {} setpoints sent, {} withheld as late",
                m.held_against,
                m.compared,
                m.worst_rad,
                m.tolerance_rad,
                m.setpoints_sent,
                m.setpoints_withheld
            );
        }
    }
    say!(
        "platform left: {}",
        report
            .platform_left
            .as_deref()
            .unwrap_or("as found (not commanded)")
    );
    for n in &report.balance_notes {
        say!("balance start-up: {n}");
    }
    for n in &report.platform_notes {
        say!("platform start-up: {n}");
    }
    for s in &report.skipped {
        say!("skipped: {s}");
    }
    for f in &report.failures {
        say!("FAILED {} {}: {}", f.device, f.field, f.message);
    }
    say!(
        "{}",
        if report.passed() {
            "check passed".to_string()
        } else {
            format!("check FAILED: {} problem(s)", report.failures.len())
        }
    );
}
