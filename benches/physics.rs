#![allow(clippy::needless_range_loop)]
//! Physics benchmarks, printed as medians of repeated runs in one process:
//!
//! - 1 s of locust G's NLTP model from equilibrium at rtol 1e-10 (DOPRI5
//!   and extrapolation), the figure `compare-scipy.sh` sets against SciPy;
//! - one evaluation of eq (4.10), by recurrence and by 72 direct sines.
//!
//! `cargo bench --bench physics` prints a table; with `--json` it prints
//! one JSON object for scripts.

use std::hint::black_box;

use tether_rig::model::{FlightModel, ForceModel, forward_flight, load_builtin};
use tether_rig::ode::{AdaptiveOptions, Method, Output, integrate};

#[path = "common.rs"]
mod common;
use common::median_seconds;

fn main() {
    let json = std::env::args().any(|a| a == "--json");
    let model = load_builtin("G").expect("built-in model");
    let nltp = FlightModel::nltp(&model);
    let y0 = forward_flight(&model).expect("equilibrium").state();
    let run = |method| {
        let opts = AdaptiveOptions::new(method, 1e-10, 1e-12);
        integrate(&nltp, 0.0, y0, 1.0, &opts, Output::EndOnly, None).expect("integration")
    };
    let dopri = run(Method::Dopri5);
    let gbs = run(Method::Extrapolation);
    let t_dopri = median_seconds(201, || {
        black_box(run(Method::Dopri5));
    });
    let t_gbs = median_seconds(201, || {
        black_box(run(Method::Extrapolation));
    });

    // Eq (4.10): recurrence against the naive per-harmonic sine sum.
    let forces = ForceModel::periodic(&model);
    let table = model.table.clone();
    let omega = model.omega();
    const EVALS: usize = 100_000;
    let t_recurrence = median_seconds(21, || {
        for i in 0..EVALS {
            black_box(forces.series_at(black_box(i as f64 * 1e-4)));
        }
    }) / EVALS as f64;
    let t_direct = median_seconds(21, || {
        for i in 0..EVALS {
            let t = black_box(i as f64 * 1e-4);
            let mut v = [0.0; 9];
            for s in 0..9 {
                v[s] = table.c[s][0];
                for n in 1..=table.harmonics {
                    v[s] += table.c[s][n] * (n as f64 * omega * t + table.phi[s][n]).sin();
                }
            }
            black_box(v);
        }
    }) / EVALS as f64;

    if json {
        println!(
            "{{\"y0\": {y0:?}, \"dopri5_final\": {:?}, \"extrapolation_final\": {:?}, \"dopri5_median_s\": {t_dopri:e}, \"extrapolation_median_s\": {t_gbs:e}, \"dopri5_evaluations\": {}, \"extrapolation_evaluations\": {}}}",
            dopri.final_state(),
            gbs.final_state(),
            dopri.stats.evaluations,
            gbs.stats.evaluations
        );
        return;
    }
    println!("locust G NLTP, 1 s from equilibrium, rtol 1e-10, atol 1e-12 (median of 201 runs)");
    println!(
        "  DOPRI5:        {:>9.1} us  ({} steps, {} evaluations)",
        t_dopri * 1e6,
        dopri.stats.accepted_steps,
        dopri.stats.evaluations
    );
    println!(
        "  extrapolation: {:>9.1} us  ({} steps, {} evaluations)",
        t_gbs * 1e6,
        gbs.stats.accepted_steps,
        gbs.stats.evaluations
    );
    println!("eq (4.10), nine series of eight harmonics (median of 21 x {EVALS} evaluations)");
    println!("  recurrence (1 sin_cos): {:>7.1} ns", t_recurrence * 1e9);
    println!(
        "  direct (72 sin):        {:>7.1} ns  ({:.1}x slower)",
        t_direct * 1e9,
        t_direct / t_recurrence
    );
}
