//! The fit's report (tables like the seed's Tables 2, 3 and 4) and its
//! figures (like Figs 2–7: force against wing-beat phase per condition,
//! the per-condition Fourier fits beside the linear periodic model).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::series::{COMPONENTS, Kind, Recording, SeriesFit};
use crate::model::{ForceModel, SERIES_NAMES};
use crate::plot::{Line, LineStyle, Panel, PlotError, panels, ramp_of};

/// The §4.3 choice, stated in every report and model file.
pub const ALIGNMENT_NOTE: &str = "phase alignment (section 4.3) by a time shift: each recording's \
     phases are shifted by Z's first-harmonic phase phi_1 so that phi_n -> phi_n - n*phi_1 for \
     every component (the waveform is only delayed), not phi_n -> phi_n - phi_1";

/// The outlier criterion, stated in the report.
pub const OUTLIER_NOTE: &str = "outlier conditions (section 4.6): the externally studentised \
     residual of each condition's mean force (corrected c_0) about its straight line in the \
     condition variable, Student t on n-3 dof, Bonferroni-corrected over the conditions and \
     X, Z, M; flagged below the family-wise level, reported, and dropped only with \
     --drop-outliers";

/// SI to the units of Table 2, per component: mN, mN, µN m.
pub const COMPONENT_SCALE: [(f64, &str); 3] = [(1e3, "mN"), (1e3, "mN"), (1e6, "uN m")];

/// The median ratio, per component, of the spread of the reference
/// recordings' aligned a_n, b_n (n ≥ 2, one condition recorded again and
/// again) to their nominal standard errors: how optimistic the nominal
/// intervals are under correlated noise and an estimated phase.
pub fn nominal_optimism(fit: &SeriesFit, recordings: &[Recording]) -> [f64; 3] {
    let refs: Vec<usize> = (0..recordings.len())
        .filter(|&i| recordings[i].kind == Kind::Reference)
        .collect();
    [0, 1, 2].map(|c| {
        if refs.len() < 3 {
            return f64::NAN;
        }
        let mut ratios = Vec::new();
        for n in 2..=fit.options.harmonics {
            for part in 0..2 {
                let values: Vec<f64> = refs
                    .iter()
                    .map(|&r| {
                        let p = &fit.recordings[r].aligned[c];
                        let (a, b) = super::fourier::from_polar(p.c[n], p.phi[n]);
                        if part == 0 { a } else { b }
                    })
                    .collect();
                let mean = values.iter().sum::<f64>() / values.len() as f64;
                let sd = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>()
                    / (values.len() - 1) as f64)
                    .sqrt();
                let se = refs
                    .iter()
                    .map(|&r| fit.recordings[r].fit[c].standard_errors[2 * n - 1 + part])
                    .sum::<f64>()
                    / refs.len() as f64;
                if se > 0.0 {
                    ratios.push(sd / se);
                }
            }
        }
        ratios.sort_by(f64::total_cmp);
        ratios.get(ratios.len() / 2).copied().unwrap_or(f64::NAN)
    })
}

/// The report's text.
pub fn report_text(
    fit: &SeriesFit,
    recordings: &[Recording],
    logs: &[String],
    date: &str,
) -> String {
    let mut out = String::new();
    let o = &fit.options;
    let _ = writeln!(out, "tether fit: locust {} ({date})", o.name);
    for l in logs {
        let _ = writeln!(out, "  log {l}");
    }
    let _ = writeln!(
        out,
        "  m = {:.4e} kg, I_yy = {:.4e} kg m^2 (entered); alpha_ref {:.2} deg, U_ref {:.2} m/s",
        o.mass.value,
        o.pitch_inertia.value,
        o.alpha_ref.to_degrees(),
        o.speed_ref
    );
    let _ = writeln!(out, "  {ALIGNMENT_NOTE}");
    let _ = writeln!(
        out,
        "  zeroth-coefficient correction (section 4.4): {}",
        if o.correct_zeroth {
            "on (angle series: paired reference's c_0 out, mean reference c_0 in)"
        } else {
            "OFF"
        }
    );
    let _ = writeln!(
        out,
        "\nRecordings (section 4.2; h = {} first, significant harmonics at p < {} of that fit; h = {} carried on)",
        o.initial_harmonics, o.significance, o.harmonics
    );
    let _ = writeln!(
        out,
        "{:>3} {:<12} {:<9} {:>6} {:>5} {:>5} {:>6} {:>11} {:>8} {:>9} {:>9} {:>9}",
        "#",
        "label",
        "kind",
        "a(deg)",
        "U",
        "beats",
        "f(Hz)",
        "T min/max",
        "sig XZM",
        "X0(mN)",
        "Z0(mN)",
        "M0(uNm)"
    );
    for (i, (r, f)) in recordings.iter().zip(&fit.recordings).enumerate() {
        let (lo, hi) = f.phase.period_spread();
        let _ = writeln!(
            out,
            "{i:>3} {:<12} {:<9} {:>6.2} {:>5.2} {:>5} {:>6.2} {:>5.3}/{:>5.3} {:>2},{:>2},{:>2} {:>9.3} {:>9.3} {:>9.2}{}",
            r.label.chars().take(12).collect::<String>(),
            format!("{:?}", r.kind),
            r.alpha.to_degrees(),
            r.speed,
            f.phase.beats(),
            f.frequency,
            lo,
            hi,
            f.significant[0],
            f.significant[1],
            f.significant[2],
            f.corrected_c0[0] * 1e3,
            f.corrected_c0[1] * 1e3,
            f.corrected_c0[2] * 1e6,
            if fit.dropped.contains(&i) {
                "  (dropped)"
            } else {
                ""
            }
        );
    }
    let optimism = nominal_optimism(fit, recordings);
    let _ = writeln!(
        out,
        "\nNominal standard errors against the spread of the repeated reference recordings (a_n, b_n, n >= 2): \
         the spread is {:.1}x (X), {:.1}x (Z), {:.1}x (M) the nominal SE (median): correlated noise and the \
         estimated phase make the nominal intervals that much too narrow.",
        optimism[0], optimism[1], optimism[2]
    );

    let _ = writeln!(
        out,
        "\nReference model (section 4.5, {} references aligned and concatenated) beside the angle-series X_ref:",
        recordings
            .iter()
            .filter(|r| r.kind == Kind::Reference)
            .count()
    );
    for c in 0..3 {
        let p = fit.reference_model[c].polar();
        let (scale, unit) = COMPONENT_SCALE[c];
        let _ = write!(
            out,
            "  {}_ref ({unit}): c_0 {:.3} vs {:.3};",
            COMPONENTS[c],
            p.c[0] * scale,
            fit.model.table.c[c][0] * scale
        );
        for n in 1..=2 {
            let _ = write!(
                out,
                " c_{n} {:.3} ({:.2}) vs {:.3} ({:.2});",
                p.c[n] * scale,
                p.phi[n],
                fit.model.table.c[c][n] * scale,
                fit.model.table.phi[c][n]
            );
        }
        let _ = writeln!(out);
    }

    let _ = writeln!(
        out,
        "\nTable 2: the linear periodic model, eq (4.10), c_n (phi_n); * = significant (p < {}) in its GLM \
         (error dof {} for the angle series, {} for the speed series)",
        o.significance, fit.angle.fits[0].degrees_of_freedom, fit.speed.fits[0].degrees_of_freedom
    );
    let _ = writeln!(
        out,
        "units: X, Z 1e-3 N; M 1e-6 N m; alpha columns per rad, U columns per m/s"
    );
    let mut header = format!("{:>2}", "n");
    for name in SERIES_NAMES {
        let _ = write!(header, " {:>16}", name);
    }
    let _ = writeln!(out, "{header}");
    for n in 0..=fit.model.table.harmonics {
        let mut row = format!("{n:>2}");
        for s in 0..9 {
            let scale = COMPONENT_SCALE[s % 3].0;
            let c = fit.model.table.c[s][n] * scale;
            let mark = if fit.significant[s][n] { "*" } else { " " };
            let cell = if n == 0 {
                format!("{c:.2}{mark}")
            } else {
                format!("{c:.2}({:.2}){mark}", fit.model.table.phi[s][n])
            };
            let _ = write!(row, " {cell:>16}");
        }
        let _ = writeln!(out, "{row}");
    }

    let _ = writeln!(out, "\n{OUTLIER_NOTE} (level {})", o.outlier_level);
    for scan in [&fit.angle_outliers, &fit.speed_outliers] {
        let flagged = scan.outliers();
        let worst = scan
            .residuals
            .iter()
            .max_by(|a, b| a.t.abs().total_cmp(&b.t.abs()));
        let _ = match worst {
            Some(w) => writeln!(
                out,
                "  {} series: {} flagged; largest |t| {:.2} ({}, {}, corrected p {:.3e})",
                scan.series,
                flagged.len(),
                w.t.abs(),
                recordings[w.recording].label,
                COMPONENTS[w.component],
                w.p_corrected
            ),
            None => writeln!(out, "  {} series: too few conditions to test", scan.series),
        };
        for f in flagged {
            let _ = writeln!(
                out,
                "    OUTLIER {} ({}): {} t = {:.2}, corrected p = {:.3e}{}",
                recordings[f.recording].label,
                recordings[f.recording].source,
                COMPONENTS[f.component],
                f.t,
                f.p_corrected,
                if fit.dropped.contains(&f.recording) {
                    ", dropped"
                } else {
                    ", kept"
                }
            );
        }
    }

    let _ = writeln!(
        out,
        "\nTable 3: r^2 of observed against predicted instantaneous force ({} points): full model (zeroth harmonics only)",
        fit.r_squared_points
    );
    let _ = writeln!(
        out,
        "  X {:.3} ({:.3})   Z {:.3} ({:.3})   M {:.3} ({:.3})",
        fit.r_squared[0].0,
        fit.r_squared[0].1,
        fit.r_squared[1].0,
        fit.r_squared[1].1,
        fit.r_squared[2].0,
        fit.r_squared[2].1
    );
    let _ = writeln!(
        out,
        "\nTable 4: quasi-static equilibrium of the fitted model (section 4.8)"
    );
    let _ = match &fit.equilibrium {
        Ok(e) => writeln!(
            out,
            "  theta {:.2} deg, alpha {:.2} deg, U {:.3} m/s; wing-beat frequency {:.3} Hz",
            e.theta.to_degrees(),
            e.alpha.to_degrees(),
            e.speed,
            fit.model.wingbeat_frequency.value
        ),
        Err(e) => writeln!(out, "  none: {e}"),
    };
    out
}

/// Figures like the seed's Figs 2–7 in `dir`: for X, Z and M against the
/// angle and the speed series, the per-condition Fourier fits (above) and
/// the linear periodic model at the same conditions (below).
pub fn figures(
    fit: &SeriesFit,
    recordings: &[Recording],
    dir: &Path,
    stem: &str,
) -> Result<Vec<PathBuf>, PlotError> {
    let model = ForceModel::periodic(&fit.model);
    let mut written = Vec::new();
    let points = 200;
    for (figure, (component, series)) in [
        (0, Kind::Angle),
        (0, Kind::Speed),
        (1, Kind::Angle),
        (1, Kind::Speed),
        (2, Kind::Angle),
        (2, Kind::Speed),
    ]
    .into_iter()
    .enumerate()
    {
        let (scale, unit) = COMPONENT_SCALE[component];
        let mut conditions: Vec<usize> = (0..recordings.len())
            .filter(|&i| recordings[i].kind == series)
            .collect();
        let variable = |i: usize| {
            if series == Kind::Angle {
                recordings[i].alpha
            } else {
                recordings[i].speed
            }
        };
        conditions.sort_by(|&a, &b| variable(a).total_cmp(&variable(b)));
        let mut measured = Vec::new();
        let mut fitted = Vec::new();
        let mut labels = Vec::new();
        for &i in &conditions {
            let mut polar = fit.recordings[i].aligned[component].clone();
            polar.c[0] = fit.recordings[i].corrected_c0[component];
            let phases =
                (0..=points).map(|j| 2.0 * std::f64::consts::PI * j as f64 / points as f64);
            measured.push(
                phases
                    .clone()
                    .map(|p| (p, polar.value(p) * scale))
                    .collect::<Vec<_>>(),
            );
            fitted.push(
                phases
                    .map(|p| {
                        let f =
                            model.forces_at_phase(p, recordings[i].alpha, recordings[i].speed, 0.0);
                        (p, [f.x, f.z, f.m][component] * scale)
                    })
                    .collect::<Vec<_>>(),
            );
            labels.push(if series == Kind::Angle {
                format!("{:.0} deg", recordings[i].alpha.to_degrees())
            } else {
                format!("{:.2} m/s", recordings[i].speed)
            });
        }
        let y_label = format!("{} ({unit})", COMPONENTS[component]);
        // One colour per condition along an ordered scale (no two alike),
        // the same in both panels, named in the top panel's legend.
        let n = labels.len();
        fn line<'a>(points: &'a [(f64, f64)], k: usize, n: usize, label: &'a str) -> Line<'a> {
            Line {
                label,
                points,
                colour: ramp_of(k, n),
                style: LineStyle::Solid,
            }
        }
        let top = Panel {
            y_label: &y_label,
            lines: measured
                .iter()
                .zip(&labels)
                .enumerate()
                .map(|(k, (p, label))| line(p, k, n, label))
                .collect(),
            legend: true,
            y_range: None,
        };
        let bottom = Panel {
            y_label: &y_label,
            lines: fitted
                .iter()
                .enumerate()
                .map(|(k, p)| line(p, k, n, ""))
                .collect(),
            legend: false,
            y_range: None,
        };
        let range = match (labels.first(), labels.last()) {
            (Some(a), Some(b)) => format!("{a} to {b}"),
            _ => String::new(),
        };
        let path = dir.join(format!("{stem}-fig{}.png", figure + 2));
        let title = format!(
            "{} against wing-beat phase, {} series ({range}): per-condition fits (top), eq (4.10) (bottom)",
            COMPONENTS[component],
            if series == Kind::Angle {
                "angle"
            } else {
                "speed"
            }
        );
        panels(&path, &title, "wing-beat phase (rad)", &[top, bottom])?;
        written.push(path);
    }
    Ok(written)
}
