//! `tether fit` end to end (seed §4): the mock locust R flies the angle
//! and speed series as protocols through `tether run`, shortened to 3 s
//! a recording (about 59 wing beats, against the seed's ~250 in 15 s),
//! and the fit must recover Table 2 and Table 4 of locust R:
//!
//! - every harmonic with c_n at least 10% of its series' first: c_n within
//!   the larger of 10% and its 95% CI, phi_n within 0.1 rad;
//! - every zeroth harmonic within 3%;
//! - the forward-flight equilibrium within 0.5 deg and 0.02 m/s.
//!
//! Then: the §4.4 correction against a drifting insect, with and without;
//! an outlier condition injected into the speed series and found.

#![allow(clippy::needless_range_loop)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use tether_rig::control::SegmentMark;
use tether_rig::fit::fourier::wrap_angle;
use tether_rig::fit::logs::recordings_from_logs;
use tether_rig::fit::report::nominal_optimism;
use tether_rig::fit::series::{FitOptions, Kind, Recording, SeriesFit, fit_series};
use tether_rig::log::schema as pb;
use tether_rig::log::{read_log, topics};
use tether_rig::model::{LocustModel, SERIES_NAMES, forward_flight, load_builtin};

use crate::common;
use common::unique_rig;

const TIME_SCALE: &str = "0.2";

/// Flies one protocol series with a rig config; the log's path.
fn fly(series: &str, config: &Path, dir: &Path) -> PathBuf {
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args([
            "run",
            "--as-fast-as-possible",
            "--rig",
            &unique_rig(),
            "--protocol",
        ])
        .arg(format!(
            "{}/rig-config/protocols/{series}.toml",
            env!("CARGO_MANIFEST_DIR")
        ))
        .args(["--time-scale", TIME_SCALE, "--config"])
        .arg(config)
        .arg("--out-dir")
        .arg(dir)
        .args(["--name", series])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir.join(format!("{series}.mcap"))
}

/// Flies both series with `config` once per test binary; the logs' paths.
fn logs(config: &str, cell: &'static OnceLock<[PathBuf; 2]>) -> [PathBuf; 2] {
    cell.get_or_init(|| {
        let dir = common::fresh_dir(&format!("fit-{}", config.trim_end_matches(".toml")));
        let path = PathBuf::from(format!(
            "{}/tests/data/{config}",
            env!("CARGO_MANIFEST_DIR")
        ));
        ["angle-series", "speed-series"].map(|series| fly(series, &path, &dir))
    })
    .clone()
}

static LOW_DRIFT: OnceLock<[PathBuf; 2]> = OnceLock::new();
static DRIFT: OnceLock<[PathBuf; 2]> = OnceLock::new();

fn options(truth: &LocustModel) -> FitOptions {
    FitOptions::seed("R-fit", truth.mass.value, truth.pitch_inertia.value)
}

fn fit(recordings: &[Recording], options: &FitOptions) -> SeriesFit {
    fit_series(recordings, options, &mut |_, _, _| {}).unwrap()
}

/// Units of Table 2 per column: mN or µN m.
fn scale(series: usize) -> f64 {
    if series % 3 == 2 { 1e6 } else { 1e3 }
}

#[test]
fn round_trip_recovers_table_2_and_table_4_of_locust_r() {
    let truth = load_builtin("R").unwrap();
    let [angle, speed] = logs("fit-R.toml", &LOW_DRIFT);
    // The command as a user runs it: model file, report, figures.
    let out_dir = angle.parent().unwrap().join("fit-out");
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("fit")
        .args([&angle, &speed])
        .args(["--mass-kg", &truth.mass.value.to_string()])
        .args([
            "--pitch-inertia-kg-m2",
            &truth.pitch_inertia.value.to_string(),
        ])
        .args(["--name", "R-fit", "--out-dir"])
        .arg(&out_dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("time shift") && stdout.contains("Table 3"),
        "{stdout}"
    );
    for k in 2..=7 {
        assert!(
            out_dir
                .join(format!("R-fit-fig{k}.png"))
                .metadata()
                .unwrap()
                .len()
                > 10_000
        );
    }
    let written = LocustModel::load(&out_dir.join("R-fit.toml")).unwrap();
    let text = std::fs::read_to_string(out_dir.join("R-fit.toml")).unwrap();
    assert!(
        text.contains("angle-series.mcap") && text.contains("date = "),
        "provenance"
    );

    let recordings = recordings_from_logs(&[angle, speed]).unwrap().recordings;
    let result = fit(&recordings, &options(&truth));
    let beats: usize = result.recordings.iter().map(|r| r.phase.beats()).sum();
    let model = &result.model;
    // The file holds the same model (9 significant digits).
    for s in 0..9 {
        for n in 0..=8 {
            let (a, b) = (written.table.c[s][n], model.table.c[s][n]);
            assert!(
                (a - b).abs() <= 1e-8 * b.abs().max(1e-12),
                "{} c_{n}",
                SERIES_NAMES[s]
            );
        }
    }
    println!(
        "{} recordings, {beats} wing beats in all ({:.0} a recording)",
        recordings.len(),
        beats as f64 / recordings.len() as f64
    );
    println!(
        "{:<8} {:>2} {:>10} {:>10} {:>8} {:>8} {:>7} {:>7}  verdict",
        "series", "n", "true c", "fitted c", "error", "allowed", "true phi", "d phi"
    );
    let (mut checked, mut within, mut worst_c, mut worst_phi) =
        (0, 0, (0.0f64, String::new()), (0.0f64, String::new()));
    let (mut in_ci, mut harmonics) = (0, 0);
    for s in 0..9 {
        let k = scale(s);
        let first = truth.table.c[s][1];
        for n in 0..=8 {
            let (c_true, c_fit) = (truth.table.c[s][n], model.table.c[s][n]);
            let ci = 1.96 * result.amplitude_se[s][n];
            let name = format!("{} c_{n}", SERIES_NAMES[s]);
            let (allowed, d_phi, tested) = if n == 0 {
                (0.03 * c_true.abs(), 0.0, true)
            } else {
                let d_phi = wrap_angle(model.table.phi[s][n] - truth.table.phi[s][n]);
                ((0.1 * c_true).max(ci), d_phi, c_true >= 0.1 * first)
            };
            let error = c_fit - c_true;
            if n > 0 {
                harmonics += 1;
                if error.abs() <= ci {
                    in_ci += 1;
                }
            }
            let ok = error.abs() <= allowed && d_phi.abs() <= 0.1;
            if tested {
                checked += 1;
                if ok {
                    within += 1;
                }
                let rel = error.abs() / allowed;
                if rel > worst_c.0 {
                    worst_c = (rel, name.clone());
                }
                if d_phi.abs() > worst_phi.0 {
                    worst_phi = (d_phi.abs(), name.clone());
                }
            }
            println!(
                "{:<8} {n:>2} {:>10.3} {:>10.3} {:>8.3} {:>8.3} {:>7.2} {:>7.3}  {}",
                SERIES_NAMES[s],
                c_true * k,
                c_fit * k,
                error * k,
                allowed * k,
                if n == 0 {
                    f64::NAN
                } else {
                    truth.table.phi[s][n]
                },
                d_phi,
                match (tested, ok) {
                    (false, _) => "below 10% of c_1: not held to a tolerance",
                    (true, true) => "within",
                    (true, false) => "OUTSIDE",
                }
            );
        }
    }
    let optimism = nominal_optimism(&result, &recordings);
    println!(
        "{within} of {checked} tested coefficients within tolerance; worst amplitude {} at {:.2} of its allowance, worst phase {} off by {:.3} rad",
        worst_c.1, worst_c.0, worst_phi.1, worst_phi.0
    );
    println!(
        "nominal 95% CIs of the section 4.6 GLMs hold the truth for {in_ci} of {harmonics} harmonic amplitudes; \
         the repeated references scatter {:.1}x (X), {:.1}x (Z), {:.1}x (M) their nominal SEs",
        optimism[0], optimism[1], optimism[2]
    );
    let (e_true, e_fit) = (
        forward_flight(&truth).unwrap(),
        *result.equilibrium.as_ref().unwrap(),
    );
    println!(
        "equilibrium: alpha {:.3} deg (true {:.3}), U {:.4} m/s (true {:.4}), theta {:.3} deg (true {:.3})",
        e_fit.alpha.to_degrees(),
        e_true.alpha.to_degrees(),
        e_fit.speed,
        e_true.speed,
        e_fit.theta.to_degrees(),
        e_true.theta.to_degrees()
    );
    println!("r^2 full (zeroth only): {:?}", result.r_squared);
    assert_eq!(within, checked, "coefficients outside tolerance");
    assert!((e_fit.alpha - e_true.alpha).abs().to_degrees() <= 0.5);
    assert!((e_fit.speed - e_true.speed).abs() <= 0.02);
    // The references are the same condition again and again: their
    // coefficients' scatter shows the nominal SEs are too small.
    assert!(optimism.iter().all(|o| *o > 1.0), "{optimism:?}");
    // No false outliers on a linear insect.
    assert!(
        result.angle_outliers.outliers().is_empty() && result.speed_outliers.outliers().is_empty()
    );
    // Beats counted: about 20 Hz over 37 recordings of 3 s.
    assert!((2000..2400).contains(&beats), "{beats} beats");
}

#[test]
fn an_injected_outlier_speed_is_detected_and_can_be_dropped() {
    let truth = load_builtin("R").unwrap();
    let [angle, speed] = logs("fit-R.toml", &LOW_DRIFT);
    let mut recordings = recordings_from_logs(&[angle, speed]).unwrap().recordings;
    // One speed flown with a biased mean force, as locust G at 2.70 m/s.
    let target = recordings
        .iter()
        .position(|r| r.kind == Kind::Speed && (r.speed - 4.5).abs() < 1e-9)
        .unwrap();
    let bias = 1.5e-3; // N on Z: 7% of Z_ref's first harmonic
    for z in &mut recordings[target].forces[1] {
        *z += bias;
    }
    let result = fit(&recordings, &options(&truth));
    let flagged: Vec<_> = result
        .speed_outliers
        .outliers()
        .into_iter()
        .map(|o| (o.recording, o.component, o.t))
        .collect();
    println!(
        "injected +{:.1} mN on Z at {}: flagged {flagged:?}",
        bias * 1e3,
        recordings[target].label
    );
    assert!(
        flagged.iter().any(|&(r, c, _)| r == target && c == 1),
        "{flagged:?}"
    );
    assert!(flagged.iter().all(|&(r, _, _)| r == target), "{flagged:?}");
    assert!(result.angle_outliers.outliers().is_empty());
    assert!(result.dropped.is_empty(), "dropped only when asked");
    let zu = |f: &SeriesFit| f.model.table.c[7][0];
    let mut drop = options(&truth);
    drop.drop_outliers = true;
    let dropped = fit(&recordings, &drop);
    assert_eq!(dropped.dropped, vec![target]);
    assert_eq!(dropped.speed.fits[0].degrees_of_freedom, 6 * 500 - 34);
    let true_zu = truth.table.c[7][0];
    println!(
        "Z_U c_0: true {:.3}, with the outlier {:.3}, dropped {:.3} mN/(m/s)",
        true_zu * 1e3,
        zu(&result) * 1e3,
        zu(&dropped) * 1e3
    );
    assert!((zu(&dropped) - true_zu).abs() < (zu(&result) - true_zu).abs());
}

#[test]
fn the_zeroth_coefficient_correction_removes_most_of_a_slow_drift() {
    let truth = load_builtin("R").unwrap();
    let [angle, speed] = logs("fit-R-drift.toml", &DRIFT);
    let recordings = recordings_from_logs(&[angle, speed]).unwrap().recordings;
    let corrected = fit(&recordings, &options(&truth));
    let mut off = options(&truth);
    off.correct_zeroth = false;
    let uncorrected = fit(&recordings, &off);
    // Each angle condition's c_0 against the true eq (4.10) mean there,
    // up to one constant: the series' mean drift is in the references
    // too, and no correction can tell it from the reference level.
    let condition_error = |f: &SeriesFit, c: usize| -> f64 {
        let angles: Vec<usize> = (0..recordings.len())
            .filter(|&i| recordings[i].kind == Kind::Angle)
            .collect();
        let errors: Vec<f64> = angles
            .iter()
            .map(|&i| {
                let r = &recordings[i];
                let expected = truth.table.c[c][0]
                    + truth.table.c[c + 3][0] * (r.alpha - truth.alpha_ref)
                    + truth.table.c[c + 6][0] * (r.speed - truth.speed_ref);
                f.recordings[i].corrected_c0[c] - expected
            })
            .collect();
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        (errors.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / errors.len() as f64).sqrt()
    };
    let mut ratios = Vec::new();
    for (c, name) in ["X", "Z", "M"].iter().enumerate() {
        let (with, without) = (
            condition_error(&corrected, c),
            condition_error(&uncorrected, c),
        );
        ratios.push(with / without);
        println!(
            "{name}: RMS error of the 15 angle conditions' c_0 (about their mean error): {:.4} corrected, {:.4} uncorrected ({} units; ratio {:.2})",
            with * scale(c),
            without * scale(c),
            if c == 2 { "uN m" } else { "mN" },
            with / without
        );
        for s in [c, c + 3] {
            let t = truth.table.c[s][0];
            println!(
                "  {} c_0: true {:.3}, corrected {:.3} ({:+.2}%), uncorrected {:.3} ({:+.2}%)",
                SERIES_NAMES[s],
                t * scale(s),
                corrected.model.table.c[s][0] * scale(s),
                100.0 * (corrected.model.table.c[s][0] / t - 1.0),
                uncorrected.model.table.c[s][0] * scale(s),
                100.0 * (uncorrected.model.table.c[s][0] / t - 1.0)
            );
        }
    }
    let mean = ratios.iter().sum::<f64>() / 3.0;
    println!("mean ratio corrected/uncorrected {mean:.2}");
    assert!(mean < 0.8, "{ratios:?}");
    assert!(ratios.iter().all(|r| *r < 1.0), "{ratios:?}");
}

#[test]
fn a_log_that_is_not_a_protocol_run_is_an_error_naming_it() {
    let dir = common::fresh_dir("fit-bad");
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"not an mcap file at all").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("fit")
        .arg(&junk)
        .args([
            "--mass-kg",
            "1e-3",
            "--pitch-inertia-kg-m2",
            "1e-7",
            "--out-dir",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("junk.mcap"), "{stderr}");
    // A bad argument is refused before any log is read.
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("fit")
        .arg(dir.join("missing.mcap"))
        .args(["--mass-kg=-1", "--pitch-inertia-kg-m2", "1e-7"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("--mass-kg"),
        "{stderr}"
    );
    assert!(!stderr.contains("missing.mcap"), "{stderr}");
}

/// A rest bout inside a segment: the run records that segment again once
/// the insect flies, so the fit gets all seven, none at rest.
#[test]
fn a_segment_in_which_the_insect_stopped_flying_is_recorded_again_and_fitted() {
    let config = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/fit-R.toml"
    ))
    .unwrap()
    .replace("rest_bouts_s = []", "rest_bouts_s = [[4.0, 5.0]]");
    assert!(config.contains("[[4.0, 5.0]]"));
    let dir = common::fresh_dir("fit-stop");
    let config_path = dir.join("stop.toml");
    std::fs::write(&config_path, config).unwrap();
    let log = fly("speed-series", &config_path, &dir);
    let inputs = recordings_from_logs(std::slice::from_ref(&log)).unwrap();
    assert!(inputs.skipped.is_empty(), "{:?}", inputs.skipped);
    assert_eq!(inputs.recordings.len(), 7);
    // The speed series' first segment (3.00 m/s) began before 4 s; it was
    // interrupted, and its recording is the repeat after the rest.
    let events: Vec<pb::Event> = read_log(&log).unwrap().decode_all(topics::EVENTS).unwrap();
    let marks: Vec<(u64, i64, &str)> = events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::Segment as i32)
        .filter_map(|e| SegmentMark::word_of(&e.text).map(|w| (e.sample, e.code, w)))
        .collect();
    let interrupted: Vec<_> = marks.iter().filter(|m| m.2 == "interrupted").collect();
    assert_eq!(interrupted.len(), 1, "{marks:?}");
    assert_eq!(interrupted[0].1, 0);
    let repeat_start = marks
        .iter()
        .find(|m| m.1 == 0 && m.2 == "start" && m.0 > interrupted[0].0)
        .expect("segment 0 was not started again");
    assert!(repeat_start.0 >= 50_000, "{marks:?}");
}

#[test]
fn a_log_cut_short_loses_only_its_unfinished_segments() {
    let [_, speed] = logs("fit-R.toml", &LOW_DRIFT);
    let bytes = std::fs::read(&speed).unwrap();
    let dir = speed.parent().unwrap();
    for (k, fraction) in [0.1, 0.5, 0.9].into_iter().enumerate() {
        let cut = dir.join(format!("cut-{k}.mcap"));
        std::fs::write(&cut, &bytes[..(bytes.len() as f64 * fraction) as usize]).unwrap();
        // Either fewer whole segments or an error naming the file; never a panic.
        match recordings_from_logs(std::slice::from_ref(&cut)) {
            Ok(inputs) => {
                assert!(
                    inputs.recordings.len() < 7,
                    "{fraction}: {}",
                    inputs.recordings.len()
                );
                assert!(
                    inputs
                        .recordings
                        .iter()
                        .all(|r| r.forces[1].len() == 30_000)
                );
            }
            Err(e) => assert!(e.to_string().contains("cut-"), "{e}"),
        }
    }
}
