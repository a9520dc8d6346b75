//! `tether sim`: runs scenarios, prints a summary, writes CSV and a PNG.

use std::path::Path;

use anyhow::{Context, Result, bail};

use crate::cli::{DynamicsArg, EnvelopeArg, MethodArg, SimArgs};
use crate::model::{Dynamics, Envelope, flow_angle_and_speed};
use crate::ode::{AdaptiveOptions, Method, Output};
use crate::offline::{
    Scenario, SimulationRun, most_persistent, seed_figure, simulate, sweep_t0, write_csv,
};
use crate::plot::{Curve, LineColour, LineStyle, time_histories};

pub fn run(args: SimArgs) -> Result<()> {
    validate(&args)?;
    let (title, scenarios, note, stem) = match args.figure {
        Some(number) => {
            let figure = seed_figure(number)?;
            let stem = args
                .name
                .clone()
                .unwrap_or_else(|| format!("sim-fig{number}"));
            (figure.title, figure.scenarios, figure.note, stem)
        }
        None => {
            let scenarios = scenarios_from_args(&args)?;
            // The runs, named: a figure must read without its command.
            let labels: Vec<&str> = scenarios.iter().map(|s| s.label.as_str()).collect();
            let named = match labels.len() {
                0..=4 => labels.join(", "),
                n => format!("{}, and {} more", labels[..3].join(", "), n - 3),
            };
            (
                format!("tether sim: {named} (du in m/s, t0 in s); body states from release"),
                scenarios,
                None,
                args.name.clone().unwrap_or_else(|| "sim".into()),
            )
        }
    };
    std::fs::create_dir_all(&args.out_dir)
        .with_context(|| format!("cannot create output directory {}", args.out_dir.display()))?;
    if let Some(points) = args.sweep_t0 {
        return sweep(
            &scenarios,
            points,
            &args.out_dir.join(format!("{stem}-sweep-t0.csv")),
        );
    }
    say!("{title}");
    if let Some(note) = &note {
        say!("note: {note}");
    }
    let mut runs = Vec::new();
    for scenario in &scenarios {
        runs.push(simulate(scenario)?);
    }
    print_summary(&runs);
    for (i, run) in runs.iter().enumerate() {
        let path = args.out_dir.join(format!(
            "{stem}-{}-{}.csv",
            i + 1,
            crate::files::file_name_part(&run.label)
        ));
        write_csv(&path, run)?;
        say!("wrote {}", path.display());
    }
    let since_release: Vec<Vec<f64>> = runs
        .iter()
        .map(|r| r.trajectory.times.iter().map(|t| t - r.t0).collect())
        .collect();
    let locust_names: Vec<&str> = scenarios.iter().map(|s| s.model.name.as_str()).collect();
    let curves: Vec<Curve<'_>> = runs
        .iter()
        .zip(&since_release)
        .enumerate()
        .map(|(i, (run, times))| Curve {
            label: &run.label,
            times,
            states: &run.trajectory.states,
            colour: LineColour::Group(group_of(&locust_names, i)),
            // A locust's runs after its first: dashed, dotted, long dashes.
            style: match locust_names[..i]
                .iter()
                .filter(|n| **n == locust_names[i])
                .count()
                % 4
            {
                0 => LineStyle::Solid,
                1 => LineStyle::Dashed,
                2 => LineStyle::Dotted,
                _ => LineStyle::LongDashed,
            },
        })
        .collect();
    let png = args.out_dir.join(format!("{stem}.png"));
    time_histories(&png, &title, &curves, Vec::new())?;
    say!("wrote {}", png.display());
    // The same state channel as a rig's log: trial i is run i.
    let log = args.out_dir.join(format!("{stem}.mcap"));
    let start_unix_ns = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    let labels: std::collections::BTreeMap<String, String> = runs
        .iter()
        .enumerate()
        .map(|(i, r)| (format!("trial_{i}"), r.label.clone()))
        .chain([
            ("title".to_string(), title.clone()),
            (
                "command_line".to_string(),
                std::env::args().collect::<Vec<_>>().join(" "),
            ),
            (
                "git_revision".to_string(),
                crate::log::GIT_REVISION.to_string(),
            ),
        ])
        .collect();
    let trajectories: Vec<crate::log::StateTrajectory<'_>> = runs
        .iter()
        .zip(&since_release)
        .map(|(run, times)| crate::log::StateTrajectory {
            times,
            states: &run.trajectory.states,
        })
        .collect();
    crate::log::write_state_log(
        &log,
        &crate::log::LogHeader {
            sample_rate_hz: 0,
            start_unix_ns,
            metadata: vec![("sim".to_string(), labels)],
            attachments: Vec::new(),
        },
        &trajectories,
    )
    .map_err(|e| anyhow::anyhow!(e))?;
    say!("wrote {}", log.display());
    Ok(())
}

/// Same colour per locust in every figure: the seed's R, G and B red,
/// green and blue; other models the colours after those, in order.
fn group_of(names: &[&str], i: usize) -> usize {
    let seed = |name: &str| ["R", "G", "B"].iter().position(|n| *n == name);
    if let Some(k) = seed(names[i]) {
        return k;
    }
    let mut others: Vec<&str> = Vec::new();
    for name in &names[..=i] {
        if seed(name).is_none() && !others.contains(name) {
            others.push(name);
        }
    }
    3 + others.iter().position(|n| *n == names[i]).unwrap_or(0)
}

fn validate(args: &SimArgs) -> Result<()> {
    let positive = |name: &str, v: f64| -> Result<()> {
        if !(v.is_finite() && v > 0.0) {
            bail!("--{name} must be positive and finite, got {v}");
        }
        Ok(())
    };
    positive("duration", args.duration)?;
    positive("rtol", args.rtol)?;
    positive("atol", args.atol)?;
    positive("output-step", args.output_step)?;
    for (name, values) in [("du", &args.du), ("t0", &args.t0)] {
        if let Some(v) = values.iter().find(|v| !v.is_finite()) {
            bail!("--{name} must be finite, got {v}");
        }
    }
    for (name, v) in [
        ("dw", args.dw),
        ("dq", args.dq),
        ("dtheta-deg", args.dtheta_deg),
    ] {
        if !v.is_finite() {
            bail!("--{name} must be finite, got {v}");
        }
    }
    if args.sweep_t0 == Some(0) {
        bail!("--sweep-t0 needs at least one point");
    }
    Ok(())
}

fn scenarios_from_args(args: &SimArgs) -> Result<Vec<Scenario>> {
    let models = super::load_models(&args.locust, &args.model)?;
    let dynamics: Vec<Dynamics> = if args.dynamics.is_empty() {
        vec![Dynamics::Nltp]
    } else {
        args.dynamics
            .iter()
            .map(|d| match d {
                DynamicsArg::Nltp => Dynamics::Nltp,
                DynamicsArg::Nlti => Dynamics::Nlti,
                DynamicsArg::Lti => Dynamics::Lti,
            })
            .collect()
    };
    let du = if args.du.is_empty() {
        vec![0.0]
    } else {
        args.du.clone()
    };
    let t0s = if args.t0.is_empty() {
        vec![0.0]
    } else {
        args.t0.clone()
    };
    let envelope = match args.envelope.unwrap_or(EnvelopeArg::Free) {
        EnvelopeArg::Fitted => Some(Envelope::fitted()),
        EnvelopeArg::Free => Some(Envelope::free_flight()),
        EnvelopeArg::None => None,
    };
    let method = match args.method {
        MethodArg::Dopri5 => Method::Dopri5,
        MethodArg::Extrapolation => Method::Extrapolation,
    };
    let mut scenarios = Vec::new();
    for model in &models {
        for &d in &dynamics {
            for &du in &du {
                for &t0 in &t0s {
                    scenarios.push(Scenario {
                        label: format!("{} {} du={du:+} t0={t0}", model.name, d.label()),
                        model: model.clone(),
                        dynamics: d,
                        perturbation: [du, args.dw, args.dq, args.dtheta_deg.to_radians()],
                        t0,
                        duration: args.duration,
                        envelope,
                        integrator: AdaptiveOptions::new(method, args.rtol, args.atol),
                        output: Output::Every(args.output_step),
                    });
                }
            }
        }
    }
    Ok(scenarios)
}

fn print_summary(runs: &[SimulationRun]) {
    say!(
        "{:<28} {:>10} {:>9} {:>9} {:>9} {:>9} {:>8} {:>8}",
        "run",
        "inside (s)",
        "U min",
        "U max",
        "alpha min",
        "alpha max",
        "steps",
        "f evals"
    );
    for run in runs {
        let (mut u_lo, mut u_hi, mut a_lo, mut a_hi) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for y in &run.trajectory.states {
            let (alpha, speed) = flow_angle_and_speed(y);
            u_lo = u_lo.min(speed);
            u_hi = u_hi.max(speed);
            a_lo = a_lo.min(alpha.to_degrees());
            a_hi = a_hi.max(alpha.to_degrees());
        }
        let inside = match run.exit_after {
            Some(t) => format!("{t:.4}"),
            None => format!(">{:.1}", run.trajectory.final_time() - run.t0),
        };
        say!(
            "{:<28} {:>10} {:>9.4} {:>9.4} {:>9.2} {:>9.2} {:>8} {:>8}",
            run.label,
            inside,
            u_lo,
            u_hi,
            a_lo,
            a_hi,
            run.trajectory.stats.accepted_steps,
            run.trajectory.stats.evaluations
        );
    }
}

fn sweep(scenarios: &[Scenario], points: usize, csv: &Path) -> Result<()> {
    let mut lines = vec!["run,t0_s,time_inside_s,left_envelope".to_string()];
    for scenario in scenarios {
        let result = sweep_t0(scenario, points)?;
        say!(
            "{}: time inside the envelope for {points} release times over one wing beat ({:.1} ms)",
            scenario.label,
            scenario.model.wingbeat_period() * 1e3
        );
        say!("{:>12} {:>14}", "t0 (s)", "inside (s)");
        for p in &result {
            say!(
                "{:>12.5} {:>14}",
                p.t0,
                if p.left_envelope {
                    format!("{:.4}", p.time_inside)
                } else {
                    format!(">{:.1}", p.time_inside)
                }
            );
            lines.push(format!(
                "{},{:.9},{:.9},{}",
                scenario.label, p.t0, p.time_inside, p.left_envelope
            ));
        }
        if let Some(best) = most_persistent(&result) {
            say!(
                "most persistent: t0 = {:.5} s, inside for {:.4} s",
                best.t0,
                best.time_inside
            );
        }
    }
    std::fs::write(csv, lines.join("\n") + "\n")
        .with_context(|| format!("cannot write {}", csv.display()))?;
    say!("wrote {}", csv.display());
    Ok(())
}
