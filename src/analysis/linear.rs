//! Linear analysis about the NLTI fixed points: the LTI modes at forward
//! flight (eq 2.5) and the class of each fixed point (§5.3).

use nalgebra::Complex;
use serde::Serialize;

use super::floquet::{eigenvalues, eigenvector};
use crate::model::BodyState;

/// A complex number as JSON writes it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct C64 {
    pub re: f64,
    pub im: f64,
}

impl From<Complex<f64>> for C64 {
    fn from(z: Complex<f64>) -> Self {
        Self { re: z.re, im: z.im }
    }
}

/// Eigenvalues with imaginary parts below this (1/s, relative to the
/// modulus) are real: a complex pair's partner must be found, and
/// round-off leaves real roots with tiny imaginary parts.
const REAL_TOLERANCE: f64 = 1e-9;

fn is_real(z: Complex<f64>) -> bool {
    z.im.abs() <= REAL_TOLERANCE * z.norm().max(1.0)
}

/// One mode of the LTI model: a real root or a complex pair.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Mode {
    /// "short period", "phugoid", "divergence" or "subsidence".
    pub name: String,
    /// The state the eigenvector moves most, once nondimensional:
    /// "speed" (dU/U), "incidence" (d alpha) or "pitch attitude" (d theta).
    pub dominant: String,
    /// The root with non-negative imaginary part (its conjugate is implied).
    pub eigenvalue: C64,
    /// Unit eigenvector over (u, w, q, theta).
    pub eigenvector: [C64; 4],
    /// The eigenvector's (dU/U, d alpha, d theta) moduli, the structure the
    /// name is read from.
    pub structure: [f64; 3],
    /// Damped frequency, rad/s (0 for a real root).
    pub frequency_rad_s: f64,
    pub frequency_hz: f64,
    /// Undamped natural frequency |λ|, rad/s.
    pub natural_frequency_rad_s: f64,
    /// `−Re λ / |λ|`.
    pub damping_ratio: f64,
    /// `ln 2 / |Re λ|`.
    pub time_to_half_s: Option<f64>,
    pub time_to_double_s: Option<f64>,
}

/// The modes of `a`, linearised about `equilibrium`, named from their
/// eigenvectors.
///
/// An oscillatory pair whose eigenvector changes the incidence more than
/// the relative speed is the short period, the other the phugoid (two
/// pairs of one kind are told apart by the same ratio). A real root is a
/// divergence if positive, a subsidence if negative. The frequencies do
/// not enter, so a model whose phugoid were faster than its short period
/// would still be named right.
pub fn modes(a: &[[f64; 4]; 4], equilibrium: &BodyState) -> Vec<Mode> {
    let (u_e, w_e) = (equilibrium[0], equilibrium[1]);
    let speed_sq = u_e * u_e + w_e * w_e;
    let structure = |v: &[Complex<f64>]| {
        // Linearised dU/U and d alpha from (du, dw).
        let relative_speed = (v[0] * u_e + v[1] * w_e) / speed_sq;
        let incidence = (v[1] * u_e - v[0] * w_e) / speed_sq;
        [relative_speed.norm(), incidence.norm(), v[3].norm()]
    };
    // (root, eigenvector, structure) per mode.
    type Found = (Complex<f64>, Vec<Complex<f64>>, [f64; 3]);
    let mut found: Vec<Found> = Vec::new();
    for lambda in eigenvalues(a) {
        if !is_real(lambda) && lambda.im < 0.0 {
            continue;
        }
        let lambda = if is_real(lambda) {
            Complex::new(lambda.re, 0.0)
        } else {
            lambda
        };
        let v = eigenvector(a, lambda);
        let s = structure(&v);
        found.push((lambda, v, s));
    }
    // Incidence-to-speed ratio of each oscillatory pair.
    let ratio = |s: &[f64; 3]| s[1] / s[0].max(f64::MIN_POSITIVE);
    let pairs: Vec<f64> = found
        .iter()
        .filter(|(l, _, _)| l.im != 0.0)
        .map(|(_, _, s)| ratio(s))
        .collect();
    found
        .into_iter()
        .map(|(lambda, v, s)| {
            let name = if lambda.im != 0.0 {
                let short_period = if pairs.len() == 2 {
                    ratio(&s) >= pairs.iter().copied().fold(f64::NEG_INFINITY, f64::max)
                } else {
                    s[1] >= s[0]
                };
                if short_period {
                    "short period"
                } else {
                    "phugoid"
                }
            } else if lambda.re > 0.0 {
                "divergence"
            } else {
                "subsidence"
            };
            let dominant = ["speed", "incidence", "pitch attitude"]
                [(0..3).max_by(|&i, &j| s[i].total_cmp(&s[j])).unwrap_or(0)];
            let natural = lambda.norm();
            let halving = std::f64::consts::LN_2 / lambda.re.abs();
            Mode {
                name: name.to_string(),
                dominant: dominant.to_string(),
                eigenvalue: lambda.into(),
                eigenvector: [v[0].into(), v[1].into(), v[2].into(), v[3].into()],
                structure: s,
                frequency_rad_s: lambda.im,
                frequency_hz: lambda.im / (2.0 * std::f64::consts::PI),
                natural_frequency_rad_s: natural,
                damping_ratio: if natural > 0.0 {
                    -lambda.re / natural
                } else {
                    0.0
                },
                time_to_half_s: (lambda.re < 0.0).then_some(halving),
                time_to_double_s: (lambda.re > 0.0).then_some(halving),
            }
        })
        .collect()
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum FixedPointKind {
    /// All roots real, all of one sign.
    Node,
    /// Roots of one sign, some complex: paths spiral.
    Focus,
    /// Real roots of both signs.
    Saddle,
    /// Roots of both signs, some complex: a spiral on one manifold.
    SaddleFocus,
    /// A root on the imaginary axis: linearisation does not decide.
    NonHyperbolic,
}

impl FixedPointKind {
    pub fn label(self) -> &'static str {
        match self {
            Self::Node => "node",
            Self::Focus => "focus",
            Self::Saddle => "saddle",
            Self::SaddleFocus => "saddle-focus",
            Self::NonHyperbolic => "non-hyperbolic point",
        }
    }
}

/// A fixed point's class from the eigenvalues of its Jacobian.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FixedPointClass {
    pub stable: bool,
    pub kind: FixedPointKind,
    pub stable_manifold_dimension: usize,
    pub unstable_manifold_dimension: usize,
    /// Whether paths spiral near it (a complex pair): the seed's "focus",
    /// which it uses for 4-D points of either sign mix (§5.3).
    pub spiralling: bool,
    pub eigenvalues: Vec<C64>,
}

impl FixedPointClass {
    pub fn label(&self) -> String {
        format!(
            "{} {}",
            if self.stable { "stable" } else { "unstable" },
            self.kind.label()
        )
    }
}

pub fn classify_fixed_point(jacobian: &[[f64; 4]; 4]) -> FixedPointClass {
    let roots = eigenvalues(jacobian);
    let scale = roots.iter().fold(1.0f64, |m, z| m.max(z.norm()));
    let unstable = roots.iter().filter(|z| z.re > 0.0).count();
    let stable_count = roots.iter().filter(|z| z.re < 0.0).count();
    let centre = roots.iter().any(|z| z.re.abs() <= 1e-12 * scale);
    let spiralling = roots.iter().any(|z| !is_real(*z));
    let kind = match (centre, unstable > 0 && stable_count > 0, spiralling) {
        (true, _, _) => FixedPointKind::NonHyperbolic,
        (false, false, false) => FixedPointKind::Node,
        (false, false, true) => FixedPointKind::Focus,
        (false, true, false) => FixedPointKind::Saddle,
        (false, true, true) => FixedPointKind::SaddleFocus,
    };
    FixedPointClass {
        stable: unstable == 0 && !centre,
        kind,
        stable_manifold_dimension: stable_count,
        unstable_manifold_dimension: unstable,
        spiralling,
        eigenvalues: roots.into_iter().map(C64::from).collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Nelson, Flight Stability and Automatic Control (2nd ed., example
    /// 4.2): the Navion's longitudinal A matrix in (u, w, q, theta), ft
    /// and s, at u0 = 176 ft/s. The book gives the short period as
    /// −2.51 ± 2.59i and the phugoid as −0.017 ± 0.213i (rounded: the
    /// matrix as printed gives −2.489 ± 2.598i).
    const NAVION: [[f64; 4]; 4] = [
        [-0.045, 0.036, 0.0, -32.2],
        [-0.369, -2.02, 176.0, 0.0],
        [0.0019, -0.0396, -2.948, 0.0],
        [0.0, 0.0, 1.0, 0.0],
    ];

    #[test]
    fn the_navion_modes_are_named_as_the_textbook_names_them() {
        let m = modes(&NAVION, &[176.0, 0.0, 0.0, 0.0]);
        let find = |name: &str| m.iter().find(|m| m.name == name).unwrap();
        let sp = find("short period");
        let ph = find("phugoid");
        assert!((sp.eigenvalue.re + 2.51).abs() < 0.03 && (sp.eigenvalue.im - 2.59).abs() < 0.03);
        assert!(
            (ph.eigenvalue.re + 0.017).abs() < 0.003 && (ph.eigenvalue.im - 0.213).abs() < 0.003
        );
        assert!(sp.damping_ratio > 0.6 && ph.damping_ratio < 0.1);
        assert_eq!(m.len(), 2);
    }

    #[test]
    fn names_follow_the_eigenvectors_not_the_frequencies() {
        // A = P B P⁻¹ with the speed–attitude pair at 10 rad/s and the
        // incidence–pitch-rate pair at 1 rad/s: the phugoid is the faster.
        let (u_e, w_e) = (3.0f64, 0.4f64);
        let speed = (u_e * u_e + w_e * w_e).sqrt();
        let along = [u_e / speed, w_e / speed, 0.0, 0.0];
        let across = [-w_e / speed, u_e / speed, 0.0, 0.0];
        let p = nalgebra::Matrix4::from_columns(&[
            nalgebra::Vector4::from(along),
            nalgebra::Vector4::new(0.0, 0.0, 0.0, 0.3),
            nalgebra::Vector4::from(across) * 0.1,
            nalgebra::Vector4::new(0.0, 0.0, 1.0, 0.0),
        ]);
        #[rustfmt::skip]
        let b = nalgebra::Matrix4::new(
            -0.2, 10.0, 0.0, 0.0,
            -10.0, -0.2, 0.0, 0.0,
            0.0, 0.0, -3.0, 1.0,
            0.0, 0.0, -1.0, -3.0,
        );
        let a = p * b * p.try_inverse().unwrap();
        let a: [[f64; 4]; 4] = std::array::from_fn(|i| std::array::from_fn(|j| a[(i, j)]));
        let m = modes(&a, &[u_e, w_e, 0.0, 0.0]);
        let sp = m.iter().find(|m| m.name == "short period").unwrap();
        let ph = m.iter().find(|m| m.name == "phugoid").unwrap();
        assert!((sp.frequency_rad_s - 1.0).abs() < 1e-9, "{m:?}");
        assert!((ph.frequency_rad_s - 10.0).abs() < 1e-9, "{m:?}");
        assert!((sp.time_to_half_s.unwrap() - std::f64::consts::LN_2 / 3.0).abs() < 1e-9);
    }

    #[test]
    fn fixed_points_are_classified_by_their_roots() {
        let diag = |d: [f64; 4]| {
            std::array::from_fn(|i| std::array::from_fn(|j| if i == j { d[i] } else { 0.0 }))
        };
        let c = classify_fixed_point(&diag([-1.0, -2.0, -3.0, -4.0]));
        assert_eq!((c.kind, c.stable), (FixedPointKind::Node, true));
        let c = classify_fixed_point(&diag([1.0, -2.0, -3.0, -4.0]));
        assert_eq!((c.kind, c.stable), (FixedPointKind::Saddle, false));
        assert_eq!(
            (c.unstable_manifold_dimension, c.stable_manifold_dimension),
            (1, 3)
        );
        let rot = |s: f64, w: f64, r3: f64, r4: f64| {
            [
                [s, w, 0.0, 0.0],
                [-w, s, 0.0, 0.0],
                [0.0, 0.0, r3, 0.0],
                [0.0, 0.0, 0.0, r4],
            ]
        };
        let c = classify_fixed_point(&rot(0.5, 3.0, 1.0, 2.0));
        assert_eq!((c.kind, c.stable), (FixedPointKind::Focus, false));
        let c = classify_fixed_point(&rot(-0.5, 3.0, -1.0, -2.0));
        assert_eq!((c.kind, c.stable), (FixedPointKind::Focus, true));
        let c = classify_fixed_point(&rot(-0.5, 3.0, 1.0, -2.0));
        assert_eq!((c.kind, c.stable), (FixedPointKind::SaddleFocus, false));
        assert_eq!(c.unstable_manifold_dimension, 1);
        let c = classify_fixed_point(&rot(0.0, 3.0, -1.0, -2.0));
        assert_eq!(c.kind, FixedPointKind::NonHyperbolic);
    }
}
