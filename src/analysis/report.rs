//! The terminal report of `tether analyze`.

use std::fmt::Write as _;

use super::{C64, LocustAnalysis};

fn complex(z: &C64) -> String {
    if z.im.abs() < 1e-12 * z.re.abs().max(1e-300) || z.im == 0.0 {
        format!("{:+.5}", z.re)
    } else {
        format!(
            "{:+.5} {} {:.5}i",
            z.re,
            if z.im < 0.0 { "-" } else { "+" },
            z.im.abs()
        )
    }
}

fn state(s: &[f64; 4]) -> String {
    format!(
        "u {:.4} m/s, w {:.4} m/s, q {:.4} rad/s, theta {:.3} deg",
        s[0],
        s[1],
        s[2],
        s[3].to_degrees()
    )
}

/// The report as text: one section per stage of the analysis.
pub fn print_report(a: &LocustAnalysis) -> String {
    let mut o = String::new();
    let m = &a.model;
    let _ = writeln!(
        o,
        "== locust {}: m = {:.4e} kg, I_yy = {:.3e} kg m^2, f = {} Hz (T = {:.4} s), M_q = {:.3e} N m s/rad",
        m.name, m.mass_kg, m.pitch_inertia_kg_m2, m.wingbeat_frequency_hz, m.period_s, m.m_q
    );
    let _ = writeln!(o, "\nEquilibria, eqs (4.11)-(4.13), both exact solutions:");
    for e in &a.equilibria {
        let _ = writeln!(
            o,
            "  {}{}: alpha {:.3} deg, U {:.4} m/s, theta {:.3} deg, u {:.4} m/s, w {:.4} m/s",
            e.label,
            if e.forward_flight {
                " (forward flight)"
            } else {
                " (not forward flight)"
            },
            e.alpha_deg,
            e.speed_m_s,
            e.theta_deg,
            e.u_m_s,
            e.w_m_s
        );
    }
    let _ = writeln!(o, "\nLTI modes at forward flight (A of eq 2.5a):");
    for row in &a.lti.a {
        let _ = writeln!(
            o,
            "  [{}]",
            row.iter()
                .map(|v| format!("{v:>12.5e}"))
                .collect::<Vec<_>>()
                .join(" ")
        );
    }
    for mode in &a.lti.modes {
        let timing = match (mode.time_to_half_s, mode.time_to_double_s) {
            (Some(t), _) => format!("time to half {t:.4} s"),
            (_, Some(t)) => format!("time to double {t:.4} s"),
            _ => "neutral".into(),
        };
        let oscillation = if mode.frequency_rad_s > 0.0 {
            format!(
                ", {:.3} rad/s ({:.3} Hz), damping ratio {:.4}",
                mode.frequency_rad_s, mode.frequency_hz, mode.damping_ratio
            )
        } else {
            String::new()
        };
        let _ = writeln!(
            o,
            "  {:<13} lambda {}{}{oscillation}, {timing}; mostly {} (|dU/U|, |d alpha|, |d theta| = {:.3}, {:.3}, {:.3})",
            mode.name,
            complex(&mode.eigenvalue),
            if mode.frequency_rad_s > 0.0 {
                " (and conjugate)"
            } else {
                ""
            },
            mode.dominant,
            mode.structure[0],
            mode.structure[1],
            mode.structure[2]
        );
    }
    let _ = writeln!(o, "\nNLTI fixed points (section 5.3):");
    for f in &a.fixed_points {
        let c = &f.class;
        let _ = writeln!(
            o,
            "  {}: {} ({}-D stable, {}-D unstable manifold); roots {}",
            f.label,
            c.label(),
            c.stable_manifold_dimension,
            c.unstable_manifold_dimension,
            c.eigenvalues
                .iter()
                .map(complex)
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let _ = writeln!(
        o,
        "\nNLTP T-periodic orbits (Newton shooting on the stroboscopic map, t0 = phase 0):"
    );
    for orbit in &a.orbits {
        if !orbit.found {
            let _ = writeln!(
                o,
                "  near {}: no orbit found from the fixed point: {}",
                orbit.near,
                orbit.error.as_deref().unwrap_or("")
            );
            continue;
        }
        let _ = writeln!(o, "  near {}: {}", orbit.near, orbit.classification);
        if let Some(x0) = &orbit.x0 {
            let _ = writeln!(o, "    x(t0)   {}", state(x0));
        }
        if let Some(r) = &orbit.range {
            let _ = writeln!(
                o,
                "    range   u {:.4}..{:.4} m/s, w {:.4}..{:.4} m/s, q {:.3}..{:.3} rad/s, theta {:.3}..{:.3} deg",
                r.min[0],
                r.max[0],
                r.min[1],
                r.max[1],
                r.min[2],
                r.max[2],
                r.min[3].to_degrees(),
                r.max[3].to_degrees()
            );
            let _ = writeln!(
                o,
                "            alpha {:.3}..{:.3} deg, U {:.4}..{:.4} m/s; mean {}",
                r.alpha_deg[0],
                r.alpha_deg[1],
                r.speed_m_s[0],
                r.speed_m_s[1],
                state(&r.mean)
            );
        }
        let _ = writeln!(
            o,
            "    mean lies {} from the fixed points",
            orbit
                .mean_distance_from
                .iter()
                .map(|(l, d)| format!("{d:.3e} ({l})"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        let _ = writeln!(
            o,
            "    multipliers {}",
            orbit
                .multipliers
                .iter()
                .zip(&orbit.moduli)
                .map(|(m, r)| format!("{} |{r:.5}|", complex(m)))
                .collect::<Vec<_>>()
                .join(", ")
        );
        let _ = writeln!(
            o,
            "    exponents   {} 1/s",
            orbit
                .exponents
                .iter()
                .map(complex)
                .collect::<Vec<_>>()
                .join(", ")
        );
        let _ = writeln!(
            o,
            "    Newton residuals {}",
            orbit
                .newton_residuals
                .iter()
                .map(|r| format!("{r:.2e}"))
                .collect::<Vec<_>>()
                .join(" ")
        );
    }
    if let Some(c) = &a.continuation {
        let _ = writeln!(
            o,
            "\nContinuation of the orbit near {} in {} from {:.4e} to {:.4e} ({} steps):",
            c.started_near, c.label, c.from, c.to, c.steps
        );
        let r = &c.result;
        let every = (r.points.len() / 10).max(1);
        for (i, p) in r.points.iter().enumerate() {
            if i % every == 0 || i + 1 == r.points.len() {
                let _ = writeln!(
                    o,
                    "  {:>12.4e}  max |mu| {:.5}  unstable dimension {}{}{}",
                    p.parameter,
                    p.moduli.iter().fold(0.0f64, |m, v| m.max(*v)),
                    p.unstable_dimension,
                    match p.inside_envelope {
                        Some(false) => "  (leaves the envelope)",
                        _ => "",
                    },
                    if p.restarted { "  (restarted)" } else { "" }
                );
            }
        }
        for e in &r.branch_ends {
            let _ = writeln!(
                o,
                "  the branch ends at {:.6e} (+-{:.1e}), nearest multiplier to +1 there {} (a fold); {}",
                e.parameter,
                e.resolution,
                complex(&e.multiplier),
                if e.restarted {
                    "restarted from the fixed point onto another orbit"
                } else {
                    "no orbit found beyond it from the fixed point"
                }
            );
            if let (Some(first), Some(last)) = (e.partner.first(), e.partner.last()) {
                let stable: Vec<f64> = e
                    .partner
                    .iter()
                    .filter(|p| p.unstable_dimension == 0)
                    .map(|p| p.parameter)
                    .collect();
                let lifelike: Vec<f64> = e
                    .partner
                    .iter()
                    .filter(|p| p.unstable_dimension == 0 && p.inside_envelope == Some(true))
                    .map(|p| p.parameter)
                    .collect();
                let _ = writeln!(
                    o,
                    "    the orbit it meets there, followed back from {:.4e} to {:.4e}: unstable dimension {} -> {}, max |mu| {:.5} -> {:.5}; {}",
                    first.parameter,
                    last.parameter,
                    first.unstable_dimension,
                    last.unstable_dimension,
                    first.moduli.iter().fold(0.0f64, |m, v| m.max(*v)),
                    last.moduli.iter().fold(0.0f64, |m, v| m.max(*v)),
                    match (stable.first(), stable.last()) {
                        (Some(a), Some(b)) => format!(
                            "asymptotically orbitally stable at {} of its {} points, {a:.4e} to {b:.4e}",
                            stable.len(),
                            e.partner.len()
                        ),
                        _ => "never asymptotically orbitally stable".into(),
                    }
                );
                if let (Some(a), Some(b)) = (lifelike.first(), lifelike.last()) {
                    let _ = writeln!(
                        o,
                        "    stable and wholly inside the free-flight envelope at {} points, {a:.4e} to {b:.4e}",
                        lifelike.len()
                    );
                }
            }
        }
        if r.crossings.is_empty() {
            let _ = writeln!(o, "  no multiplier crosses the unit circle in range");
        }
        for x in &r.crossings {
            let _ = writeln!(
                o,
                "  crossing at {:.6e} (+-{:.1e}) through {}: unstable dimension {} -> {}, mu {}",
                x.parameter,
                x.resolution,
                x.through,
                x.unstable_before,
                x.unstable_after,
                complex(&x.multiplier)
            );
        }
        match r.first_stable {
            Some(p) => {
                let _ = writeln!(
                    o,
                    "  the continued orbit is asymptotically orbitally stable from {} = {p:.6e}",
                    c.label
                );
            }
            None => {
                let _ = writeln!(
                    o,
                    "  the continued orbit is never asymptotically orbitally stable in [{:.4e}, {:.4e}]",
                    c.from.min(c.to),
                    c.from.max(c.to)
                );
            }
        }
        if let Some(why) = &r.stopped {
            let _ = writeln!(o, "  gaps: {why}");
        }
    }
    if let Some(s) = &a.sweep {
        let _ = writeln!(
            o,
            "\nTime inside the envelope ({}) against release time over one wing beat, NLTP from equilibrium:",
            s.envelope
        );
        for row in &s.rows {
            let _ = writeln!(
                o,
                "  du {:+.4} m/s: most persistent t0 {} s, inside {:.4} s (shortest {:.4} s over {} release times)",
                row.du,
                row.most_persistent_t0
                    .map_or("-".into(), |t| format!("{t:.5}")),
                row.longest_inside_s,
                row.shortest_inside_s,
                row.points.len()
            );
        }
    }
    for f in &a.figures {
        let _ = writeln!(o, "wrote {f}");
    }
    o
}
