#![allow(clippy::needless_range_loop)]
//! `tether fit` at the seed's full size: an angle series (15 angles, 15
//! references) and a speed series (7 speeds), 15 s at 10 kHz each, 5.55
//! million samples, from the mock locust R (wander, turbulence, drift).
//!
//! Prints the median time of the whole §4 pipeline (`fit_series`: phase
//! vectors, h = 10 and h = 8 fits, alignment, §4.4–4.8) and of its
//! per-recording Fourier fits alone, the part `compare-numpy-fit.sh` sets
//! against NumPy's `lstsq` on the same design matrices.
//!
//! `cargo bench --bench fit -- [--json] [--dump FILE]`: `--dump` writes
//! each recording's phase vector and X, Z, M (f64, little-endian) for
//! the NumPy side.

use std::hint::black_box;
use std::io::Write;
use std::time::Instant;

use tether_rig::fit::series::{FitOptions, Kind, Recording, fit_series};
use tether_rig::fit::{fit_fourier_multi, phase_vector};
use tether_rig::model::load_builtin;
use tether_rig::simulated_rig::{LocustSimConfig, SimulatedLocust};

const RATE: f64 = 10_000.0;
const SAMPLES: usize = 150_000;

#[path = "common.rs"]
mod common;
use common::median_seconds;

fn series() -> Vec<Recording> {
    let model = load_builtin("R").expect("built-in model");
    let config = LocustSimConfig {
        frequency_wander: 0.015,
        turbulence_rms: [2e-4, 2e-4, 5e-6],
        drift_rms: [5e-4, 5e-4, 1e-5],
        ..Default::default()
    };
    let mut plan: Vec<(Kind, f64, f64)> = Vec::new();
    for k in 0..15 {
        let angle = [0, 14, 7, 3, 11, 1, 13, 5, 9, 2, 12, 6, 8, 4, 10][k] as f64;
        plan.push((Kind::Angle, angle.to_radians(), 3.5));
        plan.push((Kind::Reference, 7f64.to_radians(), 3.5));
    }
    for speed in [3.0, 4.0, 2.5, 4.5, 2.0, 5.0, 5.5] {
        plan.push((Kind::Speed, 7f64.to_radians(), speed));
    }
    let mut recordings: Vec<Recording> = plan
        .iter()
        .enumerate()
        .map(|(i, &(kind, alpha, speed))| {
            let mut locust = SimulatedLocust::new(&model, config.clone(), 100 + i as u64);
            let mut forces: [Vec<f64>; 3] = Default::default();
            for _ in 0..SAMPLES {
                let f = locust.step(1.0 / RATE, alpha, speed, 0.0).forces;
                forces[0].push(f.x);
                forces[1].push(f.z);
                forces[2].push(f.m);
            }
            Recording {
                label: format!("{kind:?} {i}"),
                kind,
                alpha,
                speed,
                sample_rate: RATE,
                source: format!("bench recording {i}"),
                forces,
                paired_reference: None,
            }
        })
        .collect();
    tether_rig::fit::logs::pair_references(&mut recordings, 0);
    recordings
}

fn main() -> std::io::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let json = args.iter().any(|a| a == "--json");
    let dump = args
        .iter()
        .position(|a| a == "--dump")
        .and_then(|i| args.get(i + 1));
    let recordings = series();
    let model = load_builtin("R").expect("built-in model");
    let options = FitOptions::seed("bench", model.mass.value, model.pitch_inertia.value);
    // One untimed run, which also says where its time goes by stage.
    let mut stages: Vec<(String, Instant)> = vec![("start".into(), Instant::now())];
    let fit = fit_series(&recordings, &options, &mut |stage, done, total| {
        if done == total {
            stages.push((stage.to_string(), Instant::now()));
        }
    })
    .expect("fit");
    let samples: usize = recordings.iter().map(|r| r.forces[0].len()).sum();
    let t_pipeline = median_seconds(5, || {
        black_box(fit_series(&recordings, &options, &mut |_, _, _| {}).expect("fit"));
    });
    let phases: Vec<_> = recordings
        .iter()
        .map(|r| phase_vector(&r.forces[1], RATE).expect("phase vector"))
        .collect();
    let t_fourier = median_seconds(5, || {
        for (r, p) in recordings.iter().zip(&phases) {
            let y: Vec<&[f64]> = r.forces.iter().map(|f| &f[p.start()..p.end()]).collect();
            black_box(fit_fourier_multi(&p.phase, &y, &[10, 8]).expect("fit"));
        }
    });
    if let Some(path) = dump {
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        out.write_all(&(recordings.len() as u64).to_le_bytes())?;
        for (r, p) in recordings.iter().zip(&phases) {
            out.write_all(&(p.phase.len() as u64).to_le_bytes())?;
            for v in &p.phase {
                out.write_all(&v.to_le_bytes())?;
            }
            for c in 0..3 {
                for v in &r.forces[c][p.start()..p.end()] {
                    out.write_all(&v.to_le_bytes())?;
                }
            }
        }
        out.flush()?;
    }
    let first = &fit.recordings[0].fit[1];
    if json {
        println!(
            "{{\"recordings\": {}, \"samples\": {samples}, \"pipeline_median_s\": {t_pipeline}, \
             \"fourier_median_s\": {t_fourier}, \"first_z_coefficients\": {:?}}}",
            recordings.len(),
            first.coefficients
        );
    } else {
        println!(
            "tether fit, full series: {} recordings, {samples} samples ({:.0} s at 10 kHz)",
            recordings.len(),
            samples as f64 / RATE
        );
        println!(
            "  whole section 4 pipeline:            {:8.3} s (median of 5)",
            t_pipeline
        );
        println!("  per-recording fits (h = 10 and 8):   {:8.3} s", t_fourier);
        for w in stages.windows(2) {
            println!(
                "    stage {:<34} {:8.3} s",
                w[1].0,
                (w[1].1 - w[0].1).as_secs_f64()
            );
        }
        if let Ok(e) = &fit.equilibrium {
            println!(
                "  equilibrium alpha {:.2} deg, U {:.3} m/s",
                e.alpha.to_degrees(),
                e.speed
            );
        }
    }
    Ok(())
}
