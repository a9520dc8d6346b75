//! Longitudinal rigid-body equations of motion, eqs (2.1)–(2.4), with the
//! forces supplied three ways: by the periodic model (NLTP, eqs 5.1–5.4),
//! by its zeroth harmonics (NLTI), or held from a measurement (the rig).
//! The LTI model of eq (2.5) linearises the NLTI at an equilibrium.

use super::file::LocustModel;
use super::force::{ForceModel, LongitudinalForces};
use crate::ode::OdeSystem;

/// State `(u, w, q, theta)`: body-axis velocities (m/s), pitch rate
/// (rad/s) and pitch attitude (rad), as the array the integrators use.
pub type BodyState = [f64; 4];

/// Angle of the relative flow to the body x-axis and its speed.
///
/// `atan2` rather than the seed's `tan⁻¹(w/u)`: they agree for `u > 0`,
/// which covers every flight condition in the seed, and `atan2` stays
/// continuous if a trajectory swings through `u = 0`.
#[inline]
pub fn flow_angle_and_speed(state: &BodyState) -> (f64, f64) {
    (state[1].atan2(state[0]), state[0].hypot(state[1]))
}

/// Mass, pitching inertia and gravity: all the equations need beyond the
/// forces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidBody {
    pub mass: f64,
    pub pitch_inertia: f64,
    pub gravity: f64,
}

impl RigidBody {
    pub fn of(model: &LocustModel) -> Self {
        Self {
            mass: model.mass.value,
            pitch_inertia: model.pitch_inertia.value,
            gravity: model.gravity,
        }
    }

    /// Eqs (2.1)–(2.4).
    #[inline]
    pub fn derivative(&self, state: &BodyState, f: &LongitudinalForces) -> BodyState {
        let [u, w, q, theta] = *state;
        let (sin_theta, cos_theta) = theta.sin_cos();
        [
            -w * q + f.x / self.mass - self.gravity * sin_theta,
            u * q + f.z / self.mass + self.gravity * cos_theta,
            f.m / self.pitch_inertia,
            q,
        ]
    }
}

/// The rigid body driven by a measured wrench held constant over a
/// sample interval: the real-time loop's system.
#[derive(Clone, Copy, Debug)]
pub struct HeldForces {
    pub body: RigidBody,
    pub forces: LongitudinalForces,
}

impl OdeSystem<4> for HeldForces {
    #[inline]
    fn derivative(&self, _t: f64, y: &BodyState, dydt: &mut BodyState) {
        *dydt = self.body.derivative(y, &self.forces);
    }
}

/// Which of the seed's models to integrate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Dynamics {
    /// Nonlinear time-periodic: all harmonics, eqs (5.1)–(5.4).
    Nltp,
    /// Nonlinear time-invariant: zeroth harmonics only.
    Nlti,
    /// Linear time-invariant: eq (2.5) about the forward-flight equilibrium.
    Lti,
}

impl Dynamics {
    pub fn label(self) -> &'static str {
        match self {
            Dynamics::Nltp => "NLTP",
            Dynamics::Nlti => "NLTI",
            Dynamics::Lti => "LTI",
        }
    }
}

/// A locust's rigid body with model forces: NLTP or NLTI depending on the
/// [`ForceModel`] it holds.
#[derive(Clone, Debug)]
pub struct FlightModel {
    pub body: RigidBody,
    pub forces: ForceModel,
}

impl FlightModel {
    pub fn nltp(model: &LocustModel) -> Self {
        Self {
            body: RigidBody::of(model),
            forces: ForceModel::periodic(model),
        }
    }

    pub fn nlti(model: &LocustModel) -> Self {
        Self {
            body: RigidBody::of(model),
            forces: ForceModel::time_averaged(model),
        }
    }

    #[inline]
    pub fn forces_at(&self, t: f64, state: &BodyState) -> LongitudinalForces {
        let (alpha, speed) = flow_angle_and_speed(state);
        self.forces.forces(t, alpha, speed, state[2])
    }

    /// Analytic Jacobian `∂f/∂(u, w, q, theta)` at `(t, state)`. At an NLTI
    /// equilibrium it is the A matrix of eq (2.5a); along an NLTP orbit it
    /// drives the variational equations.
    pub fn jacobian(&self, t: f64, state: &BodyState) -> [[f64; 4]; 4] {
        let [u, w, q, theta] = *state;
        let v = self.forces.series_at(t);
        let speed_sq = u * u + w * w;
        let speed = speed_sq.sqrt();
        // alpha = atan2(w, u), U = |(u, w)|
        let (alpha_u, alpha_w) = (-w / speed_sq, u / speed_sq);
        let (speed_u, speed_w) = (u / speed, w / speed);
        let extra = self.forces.extra_derivatives();
        // Dimensional derivatives X_u, X_w, ... of eq (2.5a).
        let partials = |per_alpha: f64, per_speed: f64| {
            (
                per_alpha * alpha_u + per_speed * speed_u,
                per_alpha * alpha_w + per_speed * speed_w,
            )
        };
        let (x_u, x_w) = partials(v[3], v[6]);
        let (z_u, z_w) = partials(v[4], v[7]);
        let (m_u, m_w) = partials(v[5], v[8]);
        let RigidBody {
            mass,
            pitch_inertia,
            gravity,
        } = self.body;
        let (sin_theta, cos_theta) = theta.sin_cos();
        [
            [
                x_u / mass,
                -q + x_w / mass,
                -w + extra.x_q / mass,
                -gravity * cos_theta,
            ],
            [
                q + z_u / mass,
                z_w / mass,
                u + extra.z_q / mass,
                -gravity * sin_theta,
            ],
            [
                m_u / pitch_inertia,
                m_w / pitch_inertia,
                extra.m_q / pitch_inertia,
                0.0,
            ],
            [0.0, 0.0, 1.0, 0.0],
        ]
    }
}

impl OdeSystem<4> for FlightModel {
    #[inline]
    fn derivative(&self, t: f64, y: &BodyState, dydt: &mut BodyState) {
        *dydt = self.body.derivative(y, &self.forces_at(t, y));
    }
}

/// Eq (2.5) written in absolute states: `d/dt x = A (x - x_e)`, so that
/// the same envelope and output code serve all three models.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinearModel {
    pub equilibrium: BodyState,
    pub a: [[f64; 4]; 4],
}

impl LinearModel {
    /// Linearises the NLTI model of `flight` at `equilibrium`.
    pub fn about(flight: &FlightModel, equilibrium: BodyState) -> Self {
        Self {
            equilibrium,
            a: flight.jacobian(0.0, &equilibrium),
        }
    }

    /// Eigenvalues of A as `(re, im)` pairs.
    pub fn eigenvalues(&self) -> Vec<(f64, f64)> {
        let m = nalgebra::Matrix4::from_fn(|i, j| self.a[i][j]);
        m.complex_eigenvalues()
            .iter()
            .map(|z| (z.re, z.im))
            .collect()
    }
}

impl OdeSystem<4> for LinearModel {
    #[inline]
    fn derivative(&self, _t: f64, y: &BodyState, dydt: &mut BodyState) {
        for i in 0..4 {
            dydt[i] = (0..4)
                .map(|j| self.a[i][j] * (y[j] - self.equilibrium[j]))
                .sum();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{forward_flight, load_builtin};

    /// Central differences of the right-hand side, independent of the
    /// analytic Jacobian.
    fn finite_difference_jacobian(system: &FlightModel, t: f64, x: &BodyState) -> [[f64; 4]; 4] {
        let mut jac = [[0.0; 4]; 4];
        for j in 0..4 {
            let h = 1e-6 * x[j].abs().max(1e-2);
            let (mut plus, mut minus) = (*x, *x);
            plus[j] += h;
            minus[j] -= h;
            let (mut fp, mut fm) = ([0.0; 4], [0.0; 4]);
            system.derivative(t, &plus, &mut fp);
            system.derivative(t, &minus, &mut fm);
            for i in 0..4 {
                jac[i][j] = (fp[i] - fm[i]) / (2.0 * h);
            }
        }
        jac
    }

    fn assert_jacobians_agree(a: &[[f64; 4]; 4], b: &[[f64; 4]; 4], what: &str) {
        let scale = a.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
        for i in 0..4 {
            for j in 0..4 {
                assert!(
                    (a[i][j] - b[i][j]).abs() <= 1e-6 * scale,
                    "{what}: A[{i}][{j}] analytic {} vs finite-difference {}",
                    a[i][j],
                    b[i][j]
                );
            }
        }
    }

    #[test]
    fn lti_matrix_agrees_with_finite_difference_jacobian() {
        for name in ["R", "G", "B"] {
            let model = load_builtin(name).unwrap();
            let nlti = FlightModel::nlti(&model);
            let eq = forward_flight(&model).unwrap();
            let lti = LinearModel::about(&nlti, eq.state());
            let fd = finite_difference_jacobian(&nlti, 0.0, &eq.state());
            assert_jacobians_agree(&lti.a, &fd, name);
        }
    }

    #[test]
    fn nltp_jacobian_with_damping_agrees_off_equilibrium() {
        let mut model = load_builtin("G").unwrap();
        model.extra.m_q = -2e-6;
        model.extra.x_q = 1e-4;
        model.extra.z_q = -3e-4;
        let nltp = FlightModel::nltp(&model);
        let x = [2.7, 0.9, 3.0, 0.4];
        for t in [0.0, 0.013, 0.031] {
            assert_jacobians_agree(
                &nltp.jacobian(t, &x),
                &finite_difference_jacobian(&nltp, t, &x),
                "G",
            );
        }
    }

    #[test]
    fn rk4_on_held_forces_matches_the_adaptive_solution_at_fourth_order() {
        use crate::ode::{AdaptiveOptions, Method, Output, integrate, rk4_step};
        // The loop's system: the wrench measured at a sample, held.
        let model = load_builtin("G").unwrap();
        let flight = FlightModel::nltp(&model);
        let x0 = forward_flight(&model).unwrap().state();
        let held = HeldForces {
            body: flight.body,
            forces: flight.forces_at(0.0, &x0),
        };
        let horizon = 0.2;
        let opts = AdaptiveOptions::new(Method::Extrapolation, 1e-13, 1e-15);
        let exact = integrate(&held, 0.0, x0, horizon, &opts, Output::EndOnly, None)
            .unwrap()
            .final_state();
        let error = |steps: usize| {
            let mut y = x0;
            let h = horizon / steps as f64;
            for i in 0..steps {
                rk4_step(&held, i as f64 * h, &mut y, h);
            }
            (0..4).map(|i| (y[i] - exact[i]).abs()).fold(0.0, f64::max)
        };
        // Steps long enough (5 and 2.5 ms) that truncation, not round-off,
        // dominates the error.
        let order = (error(40) / error(80)).log2();
        assert!((order - 4.0).abs() < 0.3, "RK4 order {order}");
    }

    #[test]
    fn pitch_rate_damping_damps_the_short_period() {
        let model = load_builtin("G").unwrap();
        let eq = forward_flight(&model).unwrap().state();
        let short_period_decay = |m_q: f64| {
            let mut m = model.clone();
            m.extra.m_q = m_q;
            let lti = LinearModel::about(&FlightModel::nlti(&m), eq);
            lti.eigenvalues()
                .into_iter()
                .filter(|(_, im)| im.abs() > 1e-9)
                .map(|(re, _)| re)
                .fold(f64::NAN, f64::max)
        };
        // M_q adds M_q / I_yy to A[2][2]: the trace, the sum of the
        // eigenvalues, moves by exactly that much.
        let m_q = -1e-6;
        let base = LinearModel::about(&FlightModel::nlti(&model), eq);
        let mut damped_model = model.clone();
        damped_model.extra.m_q = m_q;
        let damped = LinearModel::about(&FlightModel::nlti(&damped_model), eq);
        let trace = |l: &LinearModel| l.eigenvalues().iter().map(|(re, _)| re).sum::<f64>();
        assert!((trace(&damped) - trace(&base) - m_q / model.pitch_inertia.value).abs() < 1e-9);
        assert!(short_period_decay(m_q) < short_period_decay(0.0));
    }

    #[test]
    fn zero_forces_give_free_fall_and_kinematic_coupling() {
        let body = RigidBody {
            mass: 1e-3,
            pitch_inertia: 1e-7,
            gravity: 9.8066,
        };
        let d = body.derivative(&[3.0, 0.5, 2.0, 0.3], &LongitudinalForces::default());
        assert!((d[0] - (-0.5 * 2.0 - 9.8066 * 0.3f64.sin())).abs() < 1e-15);
        assert!((d[1] - (3.0 * 2.0 + 9.8066 * 0.3f64.cos())).abs() < 1e-15);
        assert_eq!(d[2], 0.0);
        assert_eq!(d[3], 2.0);
    }
}
