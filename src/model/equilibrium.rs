//! Quasi-static equilibria, eqs (4.11)–(4.13): the zeroth harmonics in
//! balance with weight, and zero net pitching moment.
//!
//! The moment equation is linear in (alpha, U), so the solutions lie on a
//! line; along it the force equations ask |(X̄, Z̄)| = m g, a quadratic.
//! Hence the seed's "two exact solutions", found here in closed form.

use super::eom::BodyState;
use super::file::LocustModel;
use super::force::Series;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Equilibrium {
    /// Angle of the relative flow to the body x-axis, rad.
    pub alpha: f64,
    /// Flight speed, m/s.
    pub speed: f64,
    /// Pitch attitude, rad.
    pub theta: f64,
    /// Whether this is the upright forward-flight solution (Table 4); the
    /// other is the seed's inverted "fast descent" far outside the data.
    pub forward_flight: bool,
}

impl Equilibrium {
    pub fn u(&self) -> f64 {
        self.speed * self.alpha.cos()
    }
    pub fn w(&self) -> f64 {
        self.speed * self.alpha.sin()
    }
    /// The NLTI fixed point `(u_e, w_e, 0, theta_e)`.
    pub fn state(&self) -> BodyState {
        [self.u(), self.w(), 0.0, self.theta]
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EquilibriumError {
    #[error("model {model}: M_alpha and M_U are both zero, so eq (4.13) does not fix (alpha, U)")]
    DegenerateMoment { model: String },
    #[error(
        "model {model}: no quasi-static equilibrium: along the zero-moment line the aerodynamic \
         force never reaches the weight m g = {weight:.4e} N (closest {closest:.4e} N)"
    )]
    NoSolution {
        model: String,
        weight: f64,
        closest: f64,
    },
    #[error("model {model}: neither equilibrium is upright forward flight (cos theta > 0, U > 0)")]
    NoForwardFlight { model: String },
}

/// Both exact solutions of (4.11)–(4.13), forward flight first.
pub fn equilibria(model: &LocustModel) -> Result<[Equilibrium; 2], EquilibriumError> {
    let c0 = |s: Series| model.table.c(s, 0);
    let (m0, m_alpha, m_speed) = (c0(Series::MRef), c0(Series::MAlpha), c0(Series::MU));
    let norm_sq = m_alpha * m_alpha + m_speed * m_speed;
    if norm_sq == 0.0 {
        return Err(EquilibriumError::DegenerateMoment {
            model: model.name.clone(),
        });
    }
    // Zero-moment line: (dα, dU) = P + s·D with D ⟂ (M_α, M_U).
    let (p_alpha, p_speed) = (-m0 * m_alpha / norm_sq, -m0 * m_speed / norm_sq);
    let (d_alpha, d_speed) = (-m_speed / norm_sq.sqrt(), m_alpha / norm_sq.sqrt());
    let along = |reference: Series, per_alpha: Series, per_speed: Series| {
        let (r, a, u) = (c0(reference), c0(per_alpha), c0(per_speed));
        (r + a * p_alpha + u * p_speed, a * d_alpha + u * d_speed)
    };
    let (x0, x1) = along(Series::XRef, Series::XAlpha, Series::XU);
    let (z0, z1) = along(Series::ZRef, Series::ZAlpha, Series::ZU);
    let weight = model.mass.value * model.gravity;
    // (x0 + x1 s)^2 + (z0 + z1 s)^2 = weight^2
    let qa = x1 * x1 + z1 * z1;
    let qb = 2.0 * (x0 * x1 + z0 * z1);
    let qc = x0 * x0 + z0 * z0 - weight * weight;
    let discriminant = qb * qb - 4.0 * qa * qc;
    if qa == 0.0 || discriminant < 0.0 {
        let s_closest = if qa == 0.0 { 0.0 } else { -qb / (2.0 * qa) };
        let closest = (x0 + x1 * s_closest).hypot(z0 + z1 * s_closest);
        return Err(EquilibriumError::NoSolution {
            model: model.name.clone(),
            weight,
            closest,
        });
    }
    // Cancellation-free pair of roots.
    let q = -0.5 * (qb + qb.signum() * discriminant.sqrt());
    let roots = [
        q / qa,
        if q != 0.0 {
            qc / q
        } else {
            -qb / (2.0 * qa) - q / qa
        },
    ];
    let mut solutions = roots.map(|s| {
        let x = x0 + x1 * s;
        let z = z0 + z1 * s;
        Equilibrium {
            alpha: model.alpha_ref + p_alpha + s * d_alpha,
            speed: model.speed_ref + p_speed + s * d_speed,
            // X̄ = m g sin θ, Z̄ = -m g cos θ
            theta: x.atan2(-z),
            forward_flight: false,
        }
    });
    let upright = |e: &Equilibrium| e.theta.cos() > 0.0 && e.speed > 0.0;
    let distance = |e: &Equilibrium| (e.alpha - model.alpha_ref).abs();
    let forward = match (upright(&solutions[0]), upright(&solutions[1])) {
        (true, false) => 0,
        (false, true) => 1,
        (true, true) => usize::from(distance(&solutions[1]) < distance(&solutions[0])),
        (false, false) => {
            return Err(EquilibriumError::NoForwardFlight {
                model: model.name.clone(),
            });
        }
    };
    solutions[forward].forward_flight = true;
    if forward == 1 {
        solutions.swap(0, 1);
    }
    Ok(solutions)
}

/// The forward-flight equilibrium (Table 4).
pub fn forward_flight(model: &LocustModel) -> Result<Equilibrium, EquilibriumError> {
    Ok(equilibria(model)?[0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{FlightModel, load_builtin};
    use crate::ode::OdeSystem;

    #[test]
    fn both_solutions_satisfy_4_11_to_4_13_and_are_fixed_points() {
        for name in ["R", "G", "B"] {
            let model = load_builtin(name).unwrap();
            let nlti = FlightModel::nlti(&model);
            for e in equilibria(&model).unwrap() {
                let mut d = [0.0; 4];
                nlti.derivative(0.0, &e.state(), &mut d);
                // q' is M / I_yy, with terms of order |M_ref| / I_yy.
                let moment_scale = model.table.c(Series::MRef, 0).abs() / model.pitch_inertia.value;
                assert!(
                    d[0].abs() < 1e-12 && d[1].abs() < 1e-12 && d[3] == 0.0,
                    "{name}: {d:?}"
                );
                assert!(d[2].abs() < 1e-14 * moment_scale, "{name}: {d:?}");
            }
        }
    }

    #[test]
    fn unsolvable_models_are_reported() {
        let mut model = load_builtin("G").unwrap();
        // Linear forces grow without bound along the zero-moment line, so
        // only a weight below their minimum there has no balance.
        model.mass.value = 1e-8;
        assert!(matches!(
            equilibria(&model),
            Err(EquilibriumError::NoSolution { .. })
        ));
        let mut model = load_builtin("G").unwrap();
        model.table.c[Series::MAlpha as usize][0] = 0.0;
        model.table.c[Series::MU as usize][0] = 0.0;
        assert!(matches!(
            equilibria(&model),
            Err(EquilibriumError::DegenerateMoment { .. })
        ));
    }
}
