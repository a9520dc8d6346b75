//! The physics core against the seed paper's own numbers (Tables 4 and
//! the mode structure of Taylor & Thomas 2003 Table 8) and against
//! independent truth (analytic growth rates, tolerance convergence, a
//! second integrator).

use tether_rig::model::{
    Dynamics, Envelope, FlightModel, LinearModel, equilibria, flow_angle_and_speed, forward_flight,
    load_builtin,
};
use tether_rig::ode::{AdaptiveOptions, Method, Output, integrate};
use tether_rig::offline::{Scenario, simulate};

const LOCUSTS: [&str; 3] = ["R", "G", "B"];

/// Table 4 as printed: theta (deg), alpha (deg), U (m/s).
const TABLE_4: [(&str, f64, f64, f64); 3] = [
    ("R", 26.0, 6.0, 4.48),
    ("G", 5.0, 12.0, 2.93),
    ("B", 23.0, 9.0, 4.79),
];

#[test]
fn forward_flight_equilibria_match_table_4() {
    for (name, theta_deg, alpha_deg, speed) in TABLE_4 {
        let model = load_builtin(name).unwrap();
        let [forward, other] = equilibria(&model).unwrap();
        println!(
            "{name}: forward theta {:.3} deg, alpha {:.3} deg, U {:.4} m/s | other theta {:.2} deg, alpha {:.2} deg, U {:.4} m/s",
            forward.theta.to_degrees(),
            forward.alpha.to_degrees(),
            forward.speed,
            other.theta.to_degrees(),
            other.alpha.to_degrees(),
            other.speed
        );
        assert!(forward.forward_flight && !other.forward_flight);
        assert!(
            (forward.theta.to_degrees() - theta_deg).abs() <= 0.5,
            "{name} theta"
        );
        assert!(
            (forward.alpha.to_degrees() - alpha_deg).abs() <= 0.5,
            "{name} alpha"
        );
        assert!((forward.speed - speed).abs() <= 0.005, "{name} U");
        // The second solution is the inverted one (theta beyond 90 deg).
        assert!(
            other.theta.cos() < 0.0,
            "{name}: second solution should be inverted"
        );
    }
}

fn positive_real_eigenvalue(lti: &LinearModel) -> f64 {
    lti.eigenvalues()
        .into_iter()
        .filter(|(re, im)| *re > 0.0 && im.abs() < 1e-9)
        .map(|(re, _)| re)
        .fold(f64::NAN, f64::max)
}

#[test]
fn nlti_started_at_equilibrium_stays_and_round_off_grows_at_the_lti_rate() {
    for name in LOCUSTS {
        let model = load_builtin(name).unwrap();
        let nlti = FlightModel::nlti(&model);
        let eq = forward_flight(&model).unwrap().state();
        let lti = LinearModel::about(&nlti, eq);
        let lambda = positive_real_eigenvalue(&lti);
        // No step cap: with steps of a millisecond or less, h·f at the
        // equilibrium is below half an ulp of u and the round-off seed is
        // rounded away instead of integrated, so the drift would stall.
        let opts = AdaptiveOptions::new(Method::Dopri5, 1e-12, 1e-14);
        let traj = integrate(&nlti, 0.0, eq, 2.0, &opts, Output::Every(0.01), None).unwrap();
        let drift: Vec<(f64, f64)> = traj
            .times
            .iter()
            .zip(&traj.states)
            .map(|(t, y)| (*t, (0..4).map(|i| (y[i] - eq[i]).abs()).fold(0.0, f64::max)))
            .collect();
        let within_first_second = drift
            .iter()
            .filter(|(t, _)| *t <= 1.0)
            .map(|d| d.1)
            .fold(0.0, f64::max);
        assert!(
            within_first_second < 1e-9,
            "{name}: drifted {within_first_second:e} within 1 s"
        );
        // A solver that is not integrating would leave the drift at zero.
        let final_drift = drift.last().unwrap().1;
        assert!(final_drift > 0.0, "{name}: no drift at all");
        // Least-squares slope of log(drift) where it stands clear of the
        // round-off floor (~1e-14), so the unstable mode dominates.
        let fit: Vec<(f64, f64)> = drift
            .iter()
            .filter(|(_, d)| *d > 1e-12)
            .map(|(t, d)| (*t, d.ln()))
            .collect();
        let span = fit.last().unwrap().0 - fit[0].0;
        assert!(
            span >= 0.5,
            "{name}: only {span} s of growth above the round-off floor"
        );
        let n = fit.len() as f64;
        let (mt, ml) = (
            fit.iter().map(|p| p.0).sum::<f64>() / n,
            fit.iter().map(|p| p.1).sum::<f64>() / n,
        );
        let slope = fit.iter().map(|(t, l)| (t - mt) * (l - ml)).sum::<f64>()
            / fit.iter().map(|(t, _)| (t - mt).powi(2)).sum::<f64>();
        println!(
            "{name}: drift {within_first_second:.2e} within 1 s, {final_drift:.2e} at 2 s; log-drift slope {slope:.3}/s vs LTI eigenvalue {lambda:.3}/s"
        );
        assert!(
            (slope - lambda).abs() <= 0.1 * lambda,
            "{name}: slope {slope} vs {lambda}"
        );
    }
}

fn scenario(
    name: &str,
    dynamics: Dynamics,
    du: f64,
    envelope: Option<Envelope>,
    duration: f64,
) -> Scenario {
    Scenario {
        label: format!("{name} {} du={du}", dynamics.label()),
        model: load_builtin(name).unwrap(),
        dynamics,
        perturbation: [du, 0.0, 0.0, 0.0],
        t0: 0.0,
        duration,
        envelope,
        integrator: AdaptiveOptions::new(Method::Dopri5, 1e-10, 1e-12),
        output: Output::Every(1e-3),
    }
}

#[test]
fn perturbed_nlti_diverges_monotonically_out_of_the_fitted_envelope() {
    for name in LOCUSTS {
        for du in [-0.001, 0.001] {
            let run = simulate(&scenario(
                name,
                Dynamics::Nlti,
                du,
                Some(Envelope::fitted()),
                5.0,
            ))
            .unwrap();
            let exit = run
                .exit_after
                .expect("the NLTI model is unstable and must leave the envelope");
            println!("{name} NLTI u0 = u_e {du:+}: leaves the fitted envelope after {exit:.3} s");
            assert!(exit > 0.1 && exit < 2.0, "{name} {du}: exit at {exit}");
            // Monotonic: the speed error keeps the sign of the kick and
            // grows from one wing-beat period to the next.
            let u_e = run.equilibrium.u();
            let period = 0.05;
            let every = (period / 1e-3) as usize;
            let deviations: Vec<f64> = run
                .trajectory
                .states
                .iter()
                .step_by(every)
                .map(|y| y[0] - u_e)
                .collect();
            assert!(
                deviations.iter().all(|d| d * du > 0.0),
                "{name} {du}: u crossed u_e"
            );
            assert!(
                deviations.windows(2).all(|w| w[1].abs() > w[0].abs()),
                "{name} {du}: |u - u_e| not monotonic: {deviations:?}"
            );
        }
    }
}

#[test]
fn lti_modes_have_the_taylor_thomas_structure() {
    for name in LOCUSTS {
        let model = load_builtin(name).unwrap();
        let nlti = FlightModel::nlti(&model);
        let lti = LinearModel::about(&nlti, forward_flight(&model).unwrap().state());
        let roots = lti.eigenvalues();
        println!(
            "{name}: LTI eigenvalues {}",
            roots
                .iter()
                .map(|(r, i)| format!("{r:.3}{i:+.3}i"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        let oscillatory: Vec<_> = roots.iter().filter(|(_, im)| im.abs() > 1e-9).collect();
        let real: Vec<f64> = roots
            .iter()
            .filter(|(_, im)| im.abs() <= 1e-9)
            .map(|(re, _)| *re)
            .collect();
        assert_eq!(oscillatory.len(), 2, "{name}: one oscillatory pair");
        assert!(
            oscillatory.iter().all(|(re, _)| *re < 0.0),
            "{name}: the pair is stable"
        );
        assert_eq!(real.len(), 2);
        assert_eq!(
            real.iter().filter(|r| **r > 0.0).count(),
            1,
            "{name}: one divergence"
        );
        assert_eq!(
            real.iter().filter(|r| **r < 0.0).count(),
            1,
            "{name}: one subsidence"
        );
        // I_yy was calibrated to Table 8's short-period frequency.
        let table_8 = match name {
            "R" => 62.0,
            "G" => 100.0,
            _ => 55.0,
        };
        let omega = oscillatory[0].1.abs();
        assert!(
            (omega - table_8).abs() < 0.02 * table_8,
            "{name}: short period {omega} rad/s"
        );
    }
}

fn nltp_final_state(method: Method, rtol: f64) -> [f64; 4] {
    // The models diverge at ~10/s, so a local error grows ~e^8 over 1 s:
    // agreement across tolerances shows the answer is converged.
    let mut s = scenario("G", Dynamics::Nltp, 0.0, None, 1.0);
    s.integrator = AdaptiveOptions::new(method, rtol, rtol * 1e-2);
    s.output = Output::EndOnly;
    simulate(&s).unwrap().trajectory.final_state()
}

#[test]
fn nltp_solution_converges_with_tolerance_and_agrees_across_methods() {
    let max_diff =
        |a: [f64; 4], b: [f64; 4]| (0..4).map(|i| (a[i] - b[i]).abs()).fold(0.0, f64::max);
    // The second method, at a tolerance neither is tested at, is the truth.
    let reference = nltp_final_state(Method::Extrapolation, 1e-13);
    // DOPRI5, the offline default, at the tolerances.
    let dopri_loose = nltp_final_state(Method::Dopri5, 1e-8);
    let dopri_tight = nltp_final_state(Method::Dopri5, 1e-10);
    let diff = max_diff(dopri_loose, dopri_tight);
    let to_reference = max_diff(dopri_tight, reference);
    println!(
        "Dopri5: |x(1e-8) - x(1e-10)| = {diff:.2e}, |x(1e-10) - x_extrapolation(1e-13)| = {to_reference:.2e}"
    );
    assert!(diff < 1e-6, "DOPRI5 rtol 1e-8 vs 1e-10 differ by {diff:e}");
    assert!(
        to_reference < 1e-6,
        "DOPRI5 differs from extrapolation by {to_reference:e}"
    );
    // Extrapolation takes fewer, larger steps, each near its tolerance, so
    // its global error at rtol 1e-8 is ~3x DOPRI5's (1.1e-6 measured):
    // it is the tight-tolerance method and is held to 1e-10 vs 1e-12.
    let gbs_loose = nltp_final_state(Method::Extrapolation, 1e-10);
    let gbs_tight = nltp_final_state(Method::Extrapolation, 1e-12);
    let diff = max_diff(gbs_loose, gbs_tight);
    println!(
        "Extrapolation: |x(1e-10) - x(1e-12)| = {diff:.2e}, rtol 1e-8: {:.2e}",
        max_diff(nltp_final_state(Method::Extrapolation, 1e-8), gbs_tight)
    );
    assert!(
        diff < 1e-7,
        "extrapolation rtol 1e-10 vs 1e-12 differ by {diff:e}"
    );
    let (alpha, speed) = flow_angle_and_speed(&reference);
    println!(
        "G NLTP after 1 s: {reference:?}, alpha {:.3} deg, U {speed:.4} m/s",
        alpha.to_degrees()
    );
}

/// Issue 29 item 7: locust G released at half a wing beat leaves the free
/// flight envelope once, briefly, about 0.400 s in. At tight tolerances
/// an extrapolation step spans about 5 ms and the exit and return fell
/// inside one (it reported 0.445 s, the next exit). Both methods, each
/// at two tolerances, must now agree on the first exit; the second
/// method and the tolerance convergence are the independent truth.
#[test]
fn every_method_finds_the_same_first_exit_from_the_envelope() {
    let model = load_builtin("G").unwrap();
    let t0 = 0.5 * model.wingbeat_period();
    let mut exits = Vec::new();
    for method in [Method::Dopri5, Method::Extrapolation] {
        for (rtol, atol) in [(1e-10, 1e-12), (1e-12, 1e-14)] {
            let run = simulate(&Scenario {
                t0,
                integrator: AdaptiveOptions::new(method, rtol, atol),
                output: Output::EndOnly,
                ..scenario("G", Dynamics::Nltp, 0.0, Some(Envelope::free_flight()), 5.0)
            })
            .unwrap();
            let exit = run.exit_after.expect("G leaves the free-flight envelope");
            println!(
                "{method:?} rtol {rtol:e}: first exit {exit:.9} s after release ({} steps)",
                run.trajectory.stats.accepted_steps
            );
            exits.push((method, rtol, exit));
        }
    }
    let reference = exits[0].2;
    for (method, rtol, exit) in &exits {
        assert!(
            (exit - reference).abs() < 1e-8,
            "{method:?} rtol {rtol:e}: {exit} vs DOPRI5's {reference}"
        );
    }
    assert!((reference - 0.400).abs() < 5e-4, "{reference}");
}

/// The run summary's comparison: released at 0 and at half a wing beat,
/// G's flights leave the envelope after the times single runs give, by
/// the other integrator (extrapolation; the sweep uses DOPRI5).
#[test]
fn persistence_over_a_beat_spans_the_single_releases_exits() {
    let model = load_builtin("G").unwrap();
    let exit_at = |t0: f64| {
        simulate(&Scenario {
            t0,
            integrator: AdaptiveOptions::new(Method::Extrapolation, 1e-12, 1e-14),
            output: Output::EndOnly,
            ..scenario("G", Dynamics::Nltp, 0.0, Some(Envelope::free_flight()), 5.0)
        })
        .unwrap()
        .exit_after
        .expect("G leaves the free-flight envelope")
    };
    let (at_zero, at_half) = (exit_at(0.0), exit_at(0.5 * model.wingbeat_period()));
    let (shortest, longest, exits) =
        tether_rig::offline::persistence_over_a_beat(&model, 2).unwrap();
    assert_eq!(exits, 2);
    assert!(
        (shortest - at_zero.min(at_half)).abs() < 1e-6
            && (longest - at_zero.max(at_half)).abs() < 1e-6,
        "{shortest} {longest} against {at_zero} {at_half}"
    );
}
