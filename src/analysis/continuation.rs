//! Natural-parameter continuation of a T-periodic orbit: the orbit and its
//! multipliers as one model parameter varies, and where a multiplier
//! crosses the unit circle.

use serde::Serialize;

use super::floquet::{FloquetSpectrum, PeriodicSystem, ShootingOptions, find_periodic_orbit};
use super::linear::C64;

/// A point of a continuation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ContinuationPoint {
    pub parameter: f64,
    pub x0: [f64; 4],
    pub multipliers: Vec<C64>,
    pub moduli: Vec<f64>,
    pub unstable_dimension: usize,
    /// Whether this point was found afresh from the restart guess after
    /// the branch before it ended, so it may lie on another branch.
    pub restarted: bool,
    /// Whether the whole orbit lies inside the free-flight envelope
    /// (filled in by the caller, which knows what the states mean).
    pub inside_envelope: Option<bool>,
}

/// Where the continued branch ends: Newton from the last orbit no longer
/// converges, as at a fold where the orbit meets another and both vanish
/// (a multiplier tends to +1 there).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct BranchEnd {
    /// Last parameter value with an orbit on the branch, bisected.
    pub parameter: f64,
    pub resolution: f64,
    /// The multiplier nearest +1 at that last orbit.
    pub multiplier: C64,
    /// Whether a restart from the fixed point found an orbit beyond it.
    pub restarted: bool,
    /// The other orbit that meets this branch at the fold, continued back
    /// over the parameter values already passed (empty if none was found).
    pub partner: Vec<ContinuationPoint>,
}

/// Where the number of multipliers outside the unit circle changes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Crossing {
    /// Parameter value, bisected to `resolution`.
    pub parameter: f64,
    pub resolution: f64,
    /// Unstable dimension just before and just after, in the direction of
    /// the continuation.
    pub unstable_before: usize,
    pub unstable_after: usize,
    /// "+1" (fold), "-1" (flip: period doubling) or "complex pair"
    /// (Neimark–Sacker: a torus), from the multiplier nearest the circle.
    pub through: String,
    pub multiplier: C64,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Continuation {
    pub points: Vec<ContinuationPoint>,
    pub crossings: Vec<Crossing>,
    pub branch_ends: Vec<BranchEnd>,
    /// The first parameter value from which the orbit is asymptotically
    /// stable, if any in range.
    pub first_stable: Option<f64>,
    /// Where the range was not covered, if anywhere, and why.
    pub stopped: Option<String>,
}

/// Continues the orbit through `(t0, x_start)` over `values`, with
/// `system_at(p)` the system at parameter `p`. Where the branch ends the
/// search restarts from `restart` (the fixed point the orbit was first
/// found from), so that an orbit beyond a fold is still found.
pub fn continue_orbit<S, F>(
    system_at: F,
    t0: f64,
    x_start: [f64; 4],
    restart: [f64; 4],
    values: &[f64],
    options: &ShootingOptions,
) -> Continuation
where
    S: PeriodicSystem<4>,
    F: Fn(f64) -> S,
{
    let solve = |p: f64, guess: [f64; 4]| {
        let system = system_at(p);
        find_periodic_orbit::<4, 20, _>(&system, t0, guess, options).map(|orbit| {
            let spectrum = FloquetSpectrum::from_multipliers(orbit.multipliers(), orbit.period);
            (orbit.x0, spectrum)
        })
    };
    let span = match (values.first(), values.last()) {
        (Some(a), Some(b)) => (b - a).abs(),
        _ => 0.0,
    };
    let resolution = 1e-6 * span.max(f64::MIN_POSITIVE);
    let mut points: Vec<ContinuationPoint> = Vec::new();
    let mut branch_ends = Vec::new();
    let mut stopped = None;
    // Points since the last restart: the secant predictor must not
    // extrapolate across branches.
    let mut on_branch = 0usize;
    // Parameter values with no orbit found, after the branch was lost.
    let mut missing: Vec<f64> = Vec::new();
    for (i, &p) in values.iter().enumerate() {
        if i > 0 && on_branch == 0 {
            // Off any branch: look afresh from the fixed point.
            match solve(p, restart) {
                Ok((x0, spectrum)) => {
                    points.push(point(p, x0, &spectrum, true));
                    on_branch = 1;
                }
                Err(_) => missing.push(p),
            }
            continue;
        }
        let guess = match (points.len(), on_branch) {
            (0, _) => x_start,
            (n, 1) => points[n - 1].x0,
            (n, _) => {
                let (a, b) = (&points[n - 2], &points[n - 1]);
                let s = (p - b.parameter) / (b.parameter - a.parameter);
                std::array::from_fn(|k| b.x0[k] + s * (b.x0[k] - a.x0[k]))
            }
        };
        match solve(p, guess) {
            Ok((x0, spectrum)) => {
                points.push(point(p, x0, &spectrum, false));
                on_branch += 1;
                continue;
            }
            Err(e) if points.is_empty() => {
                stopped = Some(format!("no orbit at the start, parameter {p:.6e}: {e}"));
                break;
            }
            Err(_) => {}
        }
        // The branch ended between the last point and p: bisect for its
        // end, continuing from the last orbit each time.
        let Some(last) = points.last().cloned() else {
            break;
        };
        let (mut good, mut bad) = (last.clone(), p);
        while (bad - good.parameter).abs() > resolution {
            let mid = 0.5 * (good.parameter + bad);
            match solve(mid, good.x0) {
                Ok((x0, spectrum)) => good = point(mid, x0, &spectrum, false),
                Err(_) => bad = mid,
            }
        }
        let restarted = solve(p, restart);
        let near_one = good
            .multipliers
            .iter()
            .min_by(|a, b| {
                let d = |m: &C64| (m.re - 1.0).hypot(m.im);
                d(a).total_cmp(&d(b))
            })
            .copied()
            .unwrap_or(C64 {
                re: f64::NAN,
                im: f64::NAN,
            });
        // Near a fold the two orbits lie symmetric about the fold point,
        // so the partner of the last orbit is about its mirror image there.
        let mut partner: Vec<ContinuationPoint> = Vec::new();
        let mirror: [f64; 4] = std::array::from_fn(|k| 2.0 * good.x0[k] - last.x0[k]);
        let gap = (0..4).fold(0.0f64, |m, k| m.max((good.x0[k] - last.x0[k]).abs()));
        for &q in values[..i].iter().rev() {
            let guess = match partner.len() {
                0 => mirror,
                1 => partner[0].x0,
                n => {
                    let (a, b) = (&partner[n - 2], &partner[n - 1]);
                    let s = (q - b.parameter) / (b.parameter - a.parameter);
                    std::array::from_fn(|k| b.x0[k] + s * (b.x0[k] - a.x0[k]))
                }
            };
            let Ok((x0, spectrum)) = solve(q, guess) else {
                break;
            };
            // Newton may fall back onto the branch it came from.
            let on_branch = points
                .iter()
                .find(|p| p.parameter == q && !p.restarted)
                .is_some_and(|p| {
                    (0..4).fold(0.0f64, |m, k| m.max((p.x0[k] - x0[k]).abs())) < 1e-3 * gap
                });
            if on_branch {
                break;
            }
            partner.push(point(q, x0, &spectrum, false));
        }
        branch_ends.push(BranchEnd {
            parameter: good.parameter,
            resolution: (bad - good.parameter).abs(),
            multiplier: near_one,
            restarted: restarted.is_ok(),
            partner,
        });
        match restarted {
            Ok((x0, spectrum)) => {
                points.push(point(p, x0, &spectrum, true));
                on_branch = 1;
            }
            Err(_) => {
                missing.push(p);
                on_branch = 0;
            }
        }
    }
    if !missing.is_empty() {
        stopped = Some(format!(
            "no orbit found from the last orbit or the fixed point at {} of the parameter values, from {:.6e} to {:.6e}",
            missing.len(),
            missing[0],
            missing[missing.len() - 1]
        ));
    }
    let mut crossings = Vec::new();
    for w in points.windows(2) {
        // Across a branch end the dimension may jump without a crossing.
        if w[0].unstable_dimension == w[1].unstable_dimension || w[1].restarted {
            continue;
        }
        // Bisect on the unstable dimension, each trial started from the
        // nearer bracket's orbit.
        let (mut lo, mut hi) = (w[0].clone(), w[1].clone());
        while (hi.parameter - lo.parameter).abs() > resolution {
            let mid = 0.5 * (lo.parameter + hi.parameter);
            let guess = std::array::from_fn(|k| 0.5 * (lo.x0[k] + hi.x0[k]));
            let Ok((x0, spectrum)) = solve(mid, guess) else {
                break;
            };
            let m = point(mid, x0, &spectrum, false);
            if m.unstable_dimension == lo.unstable_dimension {
                lo = m;
            } else {
                hi = m;
            }
        }
        let nearest = |p: &ContinuationPoint| {
            p.multipliers
                .iter()
                .zip(&p.moduli)
                .min_by(|a, b| (a.1 - 1.0).abs().total_cmp(&(b.1 - 1.0).abs()))
                .map(|(mu, _)| *mu)
        };
        let Some(mu) = nearest(&hi).or_else(|| nearest(&lo)) else {
            continue;
        };
        let through = if mu.im.abs() > 1e-6 * mu.re.abs().max(1e-12) {
            "complex pair"
        } else if mu.re > 0.0 {
            "+1"
        } else {
            "-1"
        };
        crossings.push(Crossing {
            parameter: 0.5 * (lo.parameter + hi.parameter),
            resolution: (hi.parameter - lo.parameter).abs(),
            unstable_before: w[0].unstable_dimension,
            unstable_after: w[1].unstable_dimension,
            through: through.to_string(),
            multiplier: mu,
        });
    }
    // The first stable point, refined to its crossing where there is one.
    let first_stable = points
        .iter()
        .enumerate()
        .find(|(_, p)| p.unstable_dimension == 0)
        .map(|(i, p)| {
            if i == 0 || p.restarted {
                return p.parameter;
            }
            let before = points[i - 1].parameter;
            crossings
                .iter()
                .find(|c| {
                    c.unstable_after == 0
                        && (c.parameter - before) * (c.parameter - p.parameter) <= 0.0
                })
                .map_or(p.parameter, |c| c.parameter)
        });
    Continuation {
        points,
        crossings,
        branch_ends,
        first_stable,
        stopped,
    }
}

fn point(
    parameter: f64,
    x0: [f64; 4],
    spectrum: &FloquetSpectrum,
    restarted: bool,
) -> ContinuationPoint {
    ContinuationPoint {
        restarted,
        inside_envelope: None,
        parameter,
        x0,
        multipliers: spectrum.multipliers.iter().map(|&m| m.into()).collect(),
        moduli: spectrum.multipliers.iter().map(|m| m.norm()).collect(),
        unstable_dimension: spectrum.unstable_dimension,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ode::OdeSystem;

    /// A forced oscillator with damping ratio `zeta` beside a damped free
    /// one: its multipliers `exp((−ζω0 ± iω0√(1−ζ²)) T)` leave the unit
    /// circle exactly where ζ turns negative.
    struct Pair {
        zeta: f64,
    }

    impl OdeSystem<4> for Pair {
        fn derivative(&self, t: f64, y: &[f64; 4], d: &mut [f64; 4]) {
            d[0] = y[1];
            d[1] = -2.0 * self.zeta * 2.0 * y[1] - 4.0 * y[0] + 0.7 * (3.0 * t).cos();
            d[2] = y[3];
            d[3] = -0.4 * y[3] - y[2];
        }
    }

    impl PeriodicSystem<4> for Pair {
        fn period(&self) -> f64 {
            2.0 * std::f64::consts::PI / 3.0
        }
        fn jacobian(&self, _t: f64, _y: &[f64; 4]) -> [[f64; 4]; 4] {
            [
                [0.0, 1.0, 0.0, 0.0],
                [-4.0, -4.0 * self.zeta, 0.0, 0.0],
                [0.0, 0.0, 0.0, 1.0],
                [0.0, 0.0, -1.0, -0.4],
            ]
        }
    }

    #[test]
    fn a_complex_pair_crossing_is_found_where_the_damping_changes_sign() {
        let values: Vec<f64> = (0..=15).map(|i| -0.05 + 0.01 * i as f64).collect();
        let c = continue_orbit(
            |zeta| Pair { zeta },
            0.0,
            [0.0; 4],
            [0.0; 4],
            &values,
            &ShootingOptions::default(),
        );
        assert!(c.stopped.is_none() && c.branch_ends.is_empty(), "{c:?}");
        assert_eq!(c.points.len(), values.len());
        assert_eq!(c.crossings.len(), 1, "{:?}", c.crossings);
        let x = &c.crossings[0];
        assert!(x.parameter.abs() <= x.resolution, "{x:?}");
        assert_eq!((x.unstable_before, x.unstable_after), (2, 0));
        assert_eq!(x.through, "complex pair");
        assert!(c.first_stable.is_some_and(|p| p.abs() <= x.resolution));
    }

    /// `x' = p − x² + ε sin t` beside three decaying states: for p > 0 an
    /// unstable orbit near −√p and a stable one near +√p, which meet in a
    /// fold where the mean of x² is p, i.e. at p = ε²/2 to leading order.
    struct Fold {
        p: f64,
    }

    const EPSILON: f64 = 0.1;

    impl OdeSystem<4> for Fold {
        fn derivative(&self, t: f64, y: &[f64; 4], d: &mut [f64; 4]) {
            d[0] = self.p - y[0] * y[0] + EPSILON * t.sin();
            d[1] = -y[1];
            d[2] = -2.0 * y[2] + y[3];
            d[3] = -y[2] - 2.0 * y[3];
        }
    }

    impl PeriodicSystem<4> for Fold {
        fn period(&self) -> f64 {
            2.0 * std::f64::consts::PI
        }
        fn jacobian(&self, _t: f64, y: &[f64; 4]) -> [[f64; 4]; 4] {
            [
                [-2.0 * y[0], 0.0, 0.0, 0.0],
                [0.0, -1.0, 0.0, 0.0],
                [0.0, 0.0, -2.0, 1.0],
                [0.0, 0.0, -1.0, -2.0],
            ]
        }
    }

    #[test]
    fn a_fold_ends_the_branch_and_its_stable_partner_is_followed_back() {
        // From p = 0.1, where the unstable orbit's multiplier is e^(2√p 2π)
        // ≈ 50, down through the fold; the orbit passes x ≈ −0.39 at t = 0.
        let values: Vec<f64> = (0..=20).map(|i| 0.1 - 0.01 * i as f64).collect();
        let c = continue_orbit(
            |p| Fold { p },
            0.0,
            [-0.39, 0.0, 0.0, 0.0],
            [-0.39, 0.0, 0.0, 0.0],
            &values,
            &ShootingOptions::default(),
        );
        assert_eq!(c.branch_ends.len(), 1, "{c:?}");
        let end = &c.branch_ends[0];
        assert!(
            (end.parameter - EPSILON * EPSILON / 2.0).abs() < 1e-3,
            "{end:?}"
        );
        assert!(
            (end.multiplier.re - 1.0).hypot(end.multiplier.im) < 1e-2,
            "{end:?}"
        );
        assert!(c.points.iter().all(|p| p.unstable_dimension == 1), "{c:?}");
        // The partner is the stable orbit on the other side of the fold.
        assert!(!end.partner.is_empty());
        for p in &end.partner {
            assert_eq!(p.unstable_dimension, 0, "{p:?}");
            let unstable = c
                .points
                .iter()
                .find(|b| b.parameter == p.parameter)
                .unwrap();
            assert!(p.x0[0] > unstable.x0[0], "{p:?} vs {unstable:?}");
        }
        assert_eq!(end.partner.last().map(|p| p.parameter), Some(0.1));
        assert!(c.first_stable.is_none());
    }
}
