//! Flight envelopes in (U, alpha): where a simulation stops, and where the
//! rig's safety layer acts.

use super::eom::{BodyState, flow_angle_and_speed};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Envelope {
    pub speed_min: f64,
    pub speed_max: f64,
    pub alpha_min: f64,
    pub alpha_max: f64,
}

impl Envelope {
    /// The conditions the forces were measured in (seed Figs 8–9):
    /// 2.0–5.5 m/s, 0–14°.
    pub fn fitted() -> Self {
        Self::from_degrees(2.0, 5.5, 0.0, 14.0)
    }

    /// Speeds and body angles of free-flying locusts (Figs 10–12):
    /// 2.0–5.5 m/s, −5–30°.
    pub fn free_flight() -> Self {
        Self::from_degrees(2.0, 5.5, -5.0, 30.0)
    }

    pub fn from_degrees(
        speed_min: f64,
        speed_max: f64,
        alpha_min_deg: f64,
        alpha_max_deg: f64,
    ) -> Self {
        Self {
            speed_min,
            speed_max,
            alpha_min: alpha_min_deg.to_radians(),
            alpha_max: alpha_max_deg.to_radians(),
        }
    }

    /// Signed distance to the nearest bound, each normalised by its range:
    /// positive inside, zero on the boundary. Continuous, so it serves as
    /// an integrator event function.
    pub fn margin(&self, state: &BodyState) -> f64 {
        let (alpha, speed) = flow_angle_and_speed(state);
        let speed_range = self.speed_max - self.speed_min;
        let alpha_range = self.alpha_max - self.alpha_min;
        ((speed - self.speed_min) / speed_range)
            .min((self.speed_max - speed) / speed_range)
            .min((alpha - self.alpha_min) / alpha_range)
            .min((self.alpha_max - alpha) / alpha_range)
    }

    pub fn contains(&self, state: &BodyState) -> bool {
        self.margin(state) > 0.0
    }
}
