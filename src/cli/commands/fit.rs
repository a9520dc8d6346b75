//! `tether fit LOG…`: the seed's §4 force-model identification, from the
//! logs of an angle series and a speed series to a model file, a report
//! with Tables 2–4 and figures like Figs 2–7.

use std::io::Write as _;

use anyhow::{Context, Result, bail};

use crate::cli::FitArgs;
use crate::fit::logs::recordings_from_logs;
use crate::fit::model_file::{FitProvenance, model_toml};
use crate::fit::report::{ALIGNMENT_NOTE, OUTLIER_NOTE, figures, report_text};
use crate::fit::series::{FitOptions, Recording, SeriesFit, fit_series};
use crate::model::LocustModel;

/// UTC now as ISO 8601, from the system clock (no date crate needed).
fn utc_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs()) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil from days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

pub fn run(args: FitArgs) -> Result<()> {
    // Arguments first: nothing is read until they make sense.
    for (flag, value) in [
        ("--mass-kg", args.mass_kg),
        ("--pitch-inertia-kg-m2", args.pitch_inertia_kg_m2),
        ("--speed-ref-m-per-s", args.speed_ref_m_per_s),
    ] {
        if !(value.is_finite() && value > 0.0) {
            bail!("{flag} must be positive and finite, found {value}");
        }
    }
    if !(args.alpha_ref_deg.is_finite() && args.alpha_ref_deg.abs() < 90.0) {
        bail!(
            "--alpha-ref-deg must lie in (-90, 90), found {}",
            args.alpha_ref_deg
        );
    }
    let mut options = FitOptions::seed(&args.name, args.mass_kg, args.pitch_inertia_kg_m2);
    options.alpha_ref = args.alpha_ref_deg.to_radians();
    options.speed_ref = args.speed_ref_m_per_s;
    options.drop_outliers = args.drop_outliers;
    options.correct_zeroth = !args.no_zeroth_correction;
    options.harmonics = usize::from(args.harmonics);
    let spinner = indicatif::ProgressBar::new_spinner();
    spinner.set_message(format!("reading {} log(s)", args.logs.len()));
    spinner.enable_steady_tick(std::time::Duration::from_millis(200));
    let inputs = recordings_from_logs(&args.logs)?;
    spinner.finish_and_clear();
    for note in &inputs.skipped {
        say!("{note}");
    }
    let recordings = inputs.recordings;
    let bar = indicatif::ProgressBar::new(recordings.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{msg:32} [{bar:40}] {pos}/{len} {elapsed}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let fit = fit_series(&recordings, &options, &mut |stage, done, total| {
        bar.set_message(stage.to_string());
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    })?;
    bar.finish_and_clear();
    write_outputs(&args, &recordings, &inputs.skipped, &fit)
}

fn write_outputs(
    args: &FitArgs,
    recordings: &[Recording],
    skipped: &[String],
    fit: &SeriesFit,
) -> Result<()> {
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("cannot create {}", args.out_dir.display()))?;
    let logs: Vec<String> = args.logs.iter().map(|p| p.display().to_string()).collect();
    let date = utc_now();
    let mut notes = vec![ALIGNMENT_NOTE.to_string(), OUTLIER_NOTE.to_string()];
    notes.push(format!(
        "zeroth-coefficient correction (section 4.4): {}",
        if fit.options.correct_zeroth {
            "applied to the angle series"
        } else {
            "not applied"
        }
    ));
    notes.extend(skipped.iter().cloned());
    for &d in &fit.dropped {
        notes.push(format!(
            "dropped as an outlier condition: {}",
            recordings[d].source
        ));
    }
    let text = model_toml(
        &fit.model,
        &FitProvenance {
            logs: &logs,
            date: &date,
            notes: &notes,
        },
    );
    let model_path = args.out_dir.join(format!("{}.toml", args.name));
    // What is written must load with the loader `run`, `sim` and `analyze` use.
    LocustModel::parse(&text, &model_path).context("the fitted model does not load back")?;
    std::fs::write(&model_path, &text)
        .with_context(|| format!("cannot write {}", model_path.display()))?;
    let mut report = report_text(fit, recordings, &logs, &date);
    for note in skipped {
        report.push_str(&format!("\n{note}"));
    }
    let report_path = args.out_dir.join(format!("{}-report.txt", args.name));
    std::fs::write(&report_path, &report)
        .with_context(|| format!("cannot write {}", report_path.display()))?;
    let pngs = figures(fit, recordings, &args.out_dir, &args.name)?;
    if let Some(k) = args.export_recording {
        export_recording(args, recordings, fit, k)?;
    }
    say!("{report}");
    say!(
        "wrote {} and {}",
        model_path.display(),
        report_path.display()
    );
    for p in pngs {
        say!("wrote {}", p.display());
    }
    Ok(())
}

/// One recording's phase vector and forces, and its h = 8 fit's
/// coefficients with SE, t, p and 95% CI, as CSV: what an independent
/// OLS (tests/python/fit_ols.py) checks.
fn export_recording(
    args: &FitArgs,
    recordings: &[Recording],
    fit: &SeriesFit,
    k: usize,
) -> Result<()> {
    let (Some(r), Some(f)) = (recordings.get(k), fit.recordings.get(k)) else {
        bail!(
            "--export-recording {k}: there are only {} recordings",
            recordings.len()
        );
    };
    let data_path = args.out_dir.join(format!("{}-recording{k}.csv", args.name));
    let mut data = std::io::BufWriter::new(
        std::fs::File::create(&data_path)
            .with_context(|| format!("cannot write {}", data_path.display()))?,
    );
    writeln!(data, "phase_rad,x_N,z_N,m_N_m")?;
    for (i, phase) in f.phase.phase.iter().enumerate() {
        let s = f.phase.start() + i;
        writeln!(
            data,
            "{phase:e},{:e},{:e},{:e}",
            r.forces[0][s], r.forces[1][s], r.forces[2][s]
        )?;
    }
    data.flush()?;
    let stats_path = args
        .out_dir
        .join(format!("{}-recording{k}-fit.csv", args.name));
    let mut stats = std::io::BufWriter::new(
        std::fs::File::create(&stats_path)
            .with_context(|| format!("cannot write {}", stats_path.display()))?,
    );
    writeln!(stats, "component,index,coefficient,se,p,ci_low,ci_high,dof")?;
    for (c, component) in ["X", "Z", "M"].iter().enumerate() {
        let fc = &f.fit[c];
        for i in 0..fc.coefficients.len() {
            let (lo, hi) = fc.confidence_interval_95(i);
            writeln!(
                stats,
                "{component},{i},{:e},{:e},{:e},{lo:e},{hi:e},{}",
                fc.coefficients[i],
                fc.standard_errors[i],
                fc.p_value(i),
                fc.degrees_of_freedom
            )?;
        }
    }
    stats.flush()?;
    say!("wrote {} and {}", data_path.display(), stats_path.display());
    Ok(())
}
