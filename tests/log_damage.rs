//! Damaged logs never make the tools panic: a log cut at 1000 random
//! offsets and one with bytes flipped at 1000 random places each give an
//! error, or a partial result that says it is partial, from the reader
//! (strict, and salvaging past damaged chunks), from replay's
//! verification, from `tether inspect`, and every tenth from `tether
//! recover`, whose copy is then whole; and a class-1 log, damaged the same
//! 2000 ways, from `fit`.

use std::panic::AssertUnwindSafe;
use std::path::PathBuf;
use std::process::Command;

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use rayon::prelude::*;
use tether_rig::fit::logs::recordings_from_logs;
use tether_rig::fit::series::{FitOptions, fit_series};
use tether_rig::log::schema as pb;
use tether_rig::log::{LogReadError, read_log, topics};

use crate::common;
use common::unique_rig;

const CASES: usize = 1000;

const SIM_IDEAL: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim-ideal.toml");

fn small_log(dir: &std::path::Path, config: &std::path::Path, experiment: &[&str]) -> Vec<u8> {
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .args(["run", "--as-fast-as-possible", "--name", "run"])
        .arg("--config")
        .arg(config)
        .args(experiment)
        .args(["--rig", &unique_rig(), "--out-dir"])
        .arg(dir)
        .output()
        .unwrap();
    assert!(out.status.success());
    std::fs::read(dir.join("run.mcap")).unwrap()
}

/// `CASES` copies of `original` cut at random offsets, then `CASES` with
/// one to eight bits flipped: (case, the copy, whether it was cut).
fn damaged_copies(original: &[u8], seed: u64) -> impl Iterator<Item = (usize, Vec<u8>, bool)> + '_ {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    (0..2 * CASES).map(move |case| {
        let mut bytes = original.to_vec();
        let cut = case < CASES;
        if cut {
            bytes.truncate(rng.random_range(0..original.len()));
        } else {
            for _ in 0..rng.random_range(1..=8) {
                let at = rng.random_range(0..bytes.len());
                bytes[at] ^= 1 << rng.random_range(0..8);
            }
        }
        (case, bytes, cut)
    })
}

/// What the library makes of a damaged file; panics propagate.
fn read_everything(path: &std::path::Path) -> Result<bool, String> {
    let log = read_log(path).map_err(|e| e.to_string())?;
    let mut decoded = 0u64;
    log.for_each_message(|m| {
        // Each message decodes or gives an error naming it.
        let _ = match topics::ALL[m.topic] {
            t if t == topics::RAW => log.decode::<pb::RawSample>(&m, decoded).map(|_| ()),
            t if t == topics::STATE => log.decode::<pb::State>(&m, decoded).map(|_| ()),
            t if t == topics::EVENTS => log.decode::<pb::Event>(&m, decoded).map(|_| ()),
            _ => Ok(()),
        };
        decoded += 1;
        Ok::<(), LogReadError>(())
    })
    .map_err(|e| e.to_string())?;
    tether_rig::run::replay::verify(&log, |_| {}).map_err(|e| e.to_string())?;
    // Salvaging: past damaged chunks, every one reported.
    let salvaged = read_log(path).map_err(|e| e.to_string())?.salvaging();
    salvaged
        .for_each_message(|_| Ok::<(), LogReadError>(()))
        .map_err(|e| e.to_string())?;
    Ok(log.is_complete() && salvaged.problems().is_empty())
}

#[test]
fn cut_or_flipped_logs_give_errors_or_say_they_are_partial_and_never_panic() {
    let dir = common::fresh_dir("damage");
    let original = small_log(
        &dir,
        SIM_IDEAL.as_ref(),
        &["--trials", "2", "--trial-time", "0.05", "--rest", "0.05"],
    );
    let damaged = dir.join("damaged.mcap");
    let (mut errors, mut partial, mut whole, mut inspect_failures) = (0, 0, 0, 0);
    let mut recoveries = 0;
    for (case, bytes, cut) in damaged_copies(&original, 0x0dea_d106) {
        std::fs::write(&damaged, &bytes).unwrap();
        match std::panic::catch_unwind(AssertUnwindSafe(|| read_everything(&damaged))) {
            Err(_) => panic!(
                "case {case} ({}) panicked; the file is {}",
                if cut { "cut" } else { "flipped" },
                damaged.display()
            ),
            Ok(Err(_)) => errors += 1,
            Ok(Ok(false)) => partial += 1,
            Ok(Ok(true)) => {
                // A cut file is never complete.
                assert!(!cut, "case {case}: a cut file read as complete");
                whole += 1;
            }
        }
        // The command line's inspect: an error or a report, never a panic.
        let out = Command::new(env!("CARGO_BIN_EXE_tether"))
            .arg("inspect")
            .arg(&damaged)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !stderr.contains("panicked"),
            "case {case}: inspect panicked: {stderr}"
        );
        // Every tenth: recovery, whose copy is whole or which fails
        // naming the file, and never touches its input.
        if case % 10 == 0 {
            let copy = dir.join("damaged-recovered.mcap");
            let _ = std::fs::remove_file(&copy);
            let recovered = Command::new(env!("CARGO_BIN_EXE_tether"))
                .arg("recover")
                .arg(&damaged)
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&recovered.stderr);
            assert!(
                !err.contains("panicked"),
                "case {case}: recover panicked: {err}"
            );
            assert_eq!(
                std::fs::read(&damaged).unwrap(),
                bytes,
                "case {case}: input changed"
            );
            if recovered.status.success() {
                let read = read_log(&copy).unwrap();
                assert!(read.is_complete(), "case {case}: the copy is not finished");
                recoveries += 1;
            } else {
                assert!(err.contains("damaged.mcap"), "case {case}: {err}");
                assert!(!copy.exists(), "case {case}: a failed recovery left a file");
            }
        }
        if !out.status.success() {
            assert!(
                stderr.contains("damaged.mcap"),
                "case {case}: the error does not name the file: {stderr}"
            );
            inspect_failures += 1;
        } else if cut && bytes.len() > 8 {
            assert!(
                String::from_utf8_lossy(&out.stdout).contains("TRUNCATED"),
                "case {case}: inspect did not say the file is cut"
            );
        }
    }
    println!(
        "{} damaged logs: {errors} errors, {partial} partial reads that say so, {whole} flipped files that read whole (the flips fell in indexes or the summary, which the reader rebuilds from the chunks, or in a metadata record, reported by its checksum), inspect refused {inspect_failures}; {recoveries} of {} recoveries wrote a whole copy",
        2 * CASES,
        2 * CASES / 10
    );
    assert!(recoveries > 0, "no damaged log was recovered");
    let _ = std::fs::remove_dir_all(&dir);
}

/// One short class-1 series on the simulated rig at 1 kHz, 1 s (some 20
/// wing beats) a recording: `(label, angle deg, speed m/s)` per segment.
fn short_series(dir: &std::path::Path, name: &str, segments: &[(String, f64, f64)]) -> PathBuf {
    let mut protocol = format!(
        "name = \"{name}\"\ntransition_pitch_rate_deg_per_s = 20.0\ntransition_speed_rate_m_per_s2 = 0.5\n"
    );
    for (label, alpha, speed) in segments {
        protocol += &format!(
            "\n[[segments]]\nlabel = \"{label}\"\nalpha_deg = {alpha:?}\nspeed_m_per_s = {speed:?}\nduration_s = 1.0\n"
        );
    }
    let protocol_path = dir.join(format!("{name}.toml"));
    std::fs::write(&protocol_path, protocol).unwrap();
    let config = std::fs::read_to_string(SIM_IDEAL)
        .unwrap()
        .replace("sample_rate_hz = 10000", "sample_rate_hz = 1000");
    let config_path = dir.join("rig.toml");
    std::fs::write(&config_path, config).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_tether"))
        .arg("run")
        .arg("--as-fast-as-possible")
        .arg("--config")
        .arg(&config_path)
        .arg("--protocol")
        .arg(&protocol_path)
        .args(["--name", name, "--rig", &unique_rig(), "--out-dir"])
        .arg(dir)
        .output()
        .unwrap();
    assert!(out.status.success());
    dir.join(format!("{name}.mcap"))
}

/// `fit` on damaged class-1 logs: a short angle series (four angles, each
/// followed by a reference at 7 degrees) and a short speed series; each
/// case damages one of the two. The recordings are refused with an error
/// naming the damaged file, or fitted, and a cut log says it was cut.
#[test]
fn damaged_protocol_logs_give_fit_an_error_or_a_result_that_says_it_is_partial() {
    let dir = common::fresh_dir("damage-fit");
    let angles: Vec<(String, f64, f64)> = [0.0, 14.0, 4.0, 10.0]
        .iter()
        .flat_map(|&a| {
            [
                (format!("angle {a}"), a, 3.5),
                ("reference".to_string(), 7.0, 3.5),
            ]
        })
        .collect();
    let speeds: Vec<(String, f64, f64)> = [2.5, 4.5, 3.0, 4.0]
        .iter()
        .map(|&u| (format!("speed {u}"), 7.0, u))
        .collect();
    let series = [
        short_series(&dir, "angles", &angles),
        short_series(&dir, "speeds", &speeds),
    ];
    let options = FitOptions::seed("damaged", 2e-3, 5e-7);
    let fit = |paths: &[PathBuf]| -> Result<(Vec<String>, bool), String> {
        let inputs = recordings_from_logs(paths).map_err(|e| e.to_string())?;
        let fitted = fit_series(&inputs.recordings, &options, &mut |_, _, _| {});
        Ok((inputs.skipped, fitted.is_ok()))
    };
    let (notes, fitted) = fit(&series).unwrap();
    assert!(fitted && notes.is_empty(), "the undamaged logs: {notes:?}");
    let originals = series.clone().map(|p| std::fs::read(p).unwrap());
    // (refused, fitted, of those cut, read but unfit), on both cores. The
    // copies are made a batch at a time: 2000 of them would fill memory.
    let mut copies = damaged_copies(&originals[0], 0x0f17_da3a)
        .zip(damaged_copies(&originals[1], 0x5eed_da3a))
        .map(|(a, s)| if a.0 % 2 == 0 { (0, a) } else { (1, s) })
        .peekable();
    let mut tally = [0u32; 4];
    while copies.peek().is_some() {
        let batch: Vec<_> = copies.by_ref().take(16).collect();
        let counts = batch
            .par_iter()
            .map(|(which, (case, bytes, cut))| {
                let damaged = dir.join(format!("damaged-{case}.mcap"));
                std::fs::write(&damaged, bytes).unwrap();
                let mut paths = series.clone();
                paths[*which] = damaged.clone();
                let outcome = std::panic::catch_unwind(AssertUnwindSafe(|| fit(&paths)));
                let _ = std::fs::remove_file(&damaged);
                match outcome {
                    Err(_) => panic!(
                        "case {case} ({} {}) panicked in fit",
                        if *cut { "cut" } else { "flipped" },
                        ["angles", "speeds"][*which]
                    ),
                    Ok(Err(e)) => {
                        assert!(
                            e.contains(&format!("damaged-{case}.mcap")),
                            "case {case}: {e}"
                        );
                        [1, 0, 0, 0]
                    }
                    Ok(Ok((notes, fit_ok))) => {
                        if *cut {
                            assert!(
                                notes.iter().any(|n| n.contains("TRUNCATED")),
                                "case {case}: a cut log was fitted without saying so"
                            );
                        }
                        [
                            0,
                            u32::from(fit_ok),
                            u32::from(fit_ok && *cut),
                            u32::from(!fit_ok),
                        ]
                    }
                }
            })
            .reduce(|| [0; 4], |a, b| std::array::from_fn(|i| a[i] + b[i]));
        tally = std::array::from_fn(|i| tally[i] + counts[i]);
    }
    let [refused, fitted, said_cut, fit_errors] = tally;
    println!(
        "{} damaged class-1 logs through fit: {refused} refused naming the file, {fitted} fitted ({said_cut} of them cut, each saying so), {fit_errors} read but too damaged to fit (an error)",
        2 * CASES
    );
    assert!(
        fitted > 0 && refused > 0,
        "the damage never let a fit through, or never stopped one"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
