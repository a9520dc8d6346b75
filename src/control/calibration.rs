//! The payload-calibration phase, before the first trial: with the insect
//! not flying, the stage holds at a few pitch angles, and the mean raw
//! wrench at each gives the payload's mass and centre of mass and the
//! sensor's bias together (`compensation::identify_payload`). Nothing but
//! a measurement gives the bias: a balance's zero moves between sessions.
//!
//! Sample-clocked and allocation-free, like the rest of the loop.

use nalgebra::Vector6;
use serde::Deserialize;

use super::Ramp;
use crate::balance::Wrench;
use crate::compensation::{
    PayloadFit, PayloadFitError, PlatformKinematics, StaticHold, identify_payload,
};

/// The most holds a calibration can have.
pub const MAX_HOLDS: usize = 8;

/// The longest settle or hold of the payload calibration, s.
const MAX_HOLD_PHASE_S: f64 = 60.0;

/// The `[payload_calibration]` section of a rig config.

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PayloadCalibrationPlan {
    /// Stage pitch of each hold, degrees: at least three distinct.
    pub angles_deg: Vec<f64>,
    /// Time at each angle before averaging starts, s.
    pub settle_s: f64,
    /// Time averaged at each angle, s (the insect not flying).
    pub hold_s: f64,
    pub pitch_rate_deg_per_s: f64,
    pub pitch_acceleration_deg_per_s2: f64,
}

impl PayloadCalibrationPlan {
    /// How long a run should allow for the phase, s: its holds and moves,
    /// and half a minute for the insect to rest and then to fly.
    pub fn allowance_s(&self) -> f64 {
        let travel: f64 = self
            .angles_deg
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .sum::<f64>()
            + 80.0;
        self.angles_deg.len() as f64 * (self.settle_s + self.hold_s)
            + travel / self.pitch_rate_deg_per_s
            + 30.0
    }

    /// The first problem with the plan, with its key.
    pub fn problem(&self) -> Option<(&'static str, String)> {
        let n = self.angles_deg.len();
        if !(3..=MAX_HOLDS).contains(&n) {
            return Some((
                "angles_deg",
                format!("needs 3 to {MAX_HOLDS} angles, found {n}"),
            ));
        }
        if let Some(a) = self
            .angles_deg
            .iter()
            .find(|a| !(a.is_finite() && a.abs() <= 40.0))
        {
            return Some(("angles_deg", format!("must be within ±40°, found {a}")));
        }
        let distinct =
            crate::compensation::distinct_pitches(self.angles_deg.iter().map(|a| a.to_radians()));
        if distinct < 3 {
            return Some((
                "angles_deg",
                format!(
                    "needs 3 distinct angles (at least {:.2}° apart) to identify the payload, found {distinct} in {:?}",
                    crate::compensation::DISTINCT_PITCH_RAD.to_degrees(),
                    self.angles_deg
                ),
            ));
        }
        for (key, value) in [
            ("settle_s", self.settle_s),
            ("hold_s", self.hold_s),
            ("pitch_rate_deg_per_s", self.pitch_rate_deg_per_s),
            (
                "pitch_acceleration_deg_per_s2",
                self.pitch_acceleration_deg_per_s2,
            ),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Some((key, format!("must be positive, found {value}")));
            }
        }
        // A settle or hold of minutes is a typo; the phase would hold the
        // rig for it (1e300 s: for good).
        for (key, value) in [("settle_s", self.settle_s), ("hold_s", self.hold_s)] {
            if value > MAX_HOLD_PHASE_S {
                return Some((
                    key,
                    format!(
                        "must be within the plausible range 0 to {MAX_HOLD_PHASE_S} s, found {value:e}"
                    ),
                ));
            }
        }
        None
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Stage {
    Moving,
    Settling {
        until: u64,
    },
    Holding {
        samples: u64,
    },
    /// Back to the rest pose after the last hold.
    Returning,
}

/// The stage's planned motion and what the phase has found so far.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum CalibrationProgress {
    /// Where the stage should be (rad) and its velocity and acceleration.
    Moving {
        pitch: f64,
        velocity: f64,
        acceleration: f64,
    },
    Done(Result<PayloadFit, PayloadFitError>),
}

/// How many runs of consecutive samples a hold's moment is split into:
/// their means scatter by the moment's noise however it is correlated,
/// as long as a run outlasts the correlation (a tenth of a second-long
/// hold is 100 ms, against turbulence cut off at 50 Hz).
const MOMENT_BATCHES: usize = 10;

/// The standard error of the mean of a hold's `samples` samples whose
/// moment sums by batch are `batches` (the sample `i` of `n` fell in
/// batch `i * B / n`).
fn batch_mean_error(batches: &[f64; MOMENT_BATCHES], samples: u64) -> f64 {
    let b = (MOMENT_BATCHES as u64).min(samples) as usize;
    if b < 2 {
        return 0.0;
    }
    // Batch j holds the samples i with floor(i b / n) = j.
    let size = |j: usize| {
        let first = (j as u64 * samples).div_ceil(b as u64);
        let end = ((j as u64 + 1) * samples).div_ceil(b as u64);
        (end - first) as f64
    };
    let means: [f64; MOMENT_BATCHES] =
        std::array::from_fn(|j| if j < b { batches[j] / size(j) } else { 0.0 });
    let mean = means[..b].iter().sum::<f64>() / b as f64;
    let variance = means[..b].iter().map(|m| (m - mean).powi(2)).sum::<f64>() / (b - 1) as f64;
    (variance / b as f64).sqrt()
}

#[derive(Clone, Debug)]
pub struct PayloadCalibration {
    angles: [f64; MAX_HOLDS],
    count: usize,
    rest_pitch: f64,
    settle_samples: u64,
    hold_samples: u64,
    rate: f64,
    acceleration: f64,
    dt: f64,
    gravity: f64,
    index: usize,
    stage: Stage,
    sample: u64,
    ramp: Ramp,
    pitch: f64,
    sum: Vector6<f64>,
    pitch_sum: f64,
    /// The hold's pitching moment summed in [`MOMENT_BATCHES`] runs of
    /// consecutive samples, for the standard error of its mean.
    moment_batches: [f64; MOMENT_BATCHES],
    holds: [StaticHold; MAX_HOLDS],
    fit: Option<Result<PayloadFit, PayloadFitError>>,
}

impl PayloadCalibration {
    /// A calibration starting with the stage at rest at `rest_pitch`, to
    /// which it returns. The plan must have passed [`problem`].
    ///
    /// [`problem`]: PayloadCalibrationPlan::problem
    pub fn new(
        plan: &PayloadCalibrationPlan,
        rest_pitch: f64,
        sample_rate_hz: u32,
        gravity: f64,
    ) -> Self {
        let rate = f64::from(sample_rate_hz.max(1));
        let mut angles = [0.0; MAX_HOLDS];
        let count = plan.angles_deg.len().min(MAX_HOLDS);
        for (slot, deg) in angles.iter_mut().zip(&plan.angles_deg) {
            *slot = deg.to_radians();
        }
        let still = StaticHold {
            pitch: 0.0,
            wrench: Wrench::zero(),
            moment_error: 0.0,
        };
        Self {
            angles,
            count,
            rest_pitch,
            settle_samples: (plan.settle_s * rate).round() as u64,
            hold_samples: (plan.hold_s * rate).round().max(1.0) as u64,
            rate: plan.pitch_rate_deg_per_s.to_radians(),
            acceleration: plan.pitch_acceleration_deg_per_s2.to_radians(),
            dt: 1.0 / rate,
            gravity,
            index: 0,
            stage: Stage::Moving,
            sample: 0,
            ramp: Ramp::default(),
            pitch: rest_pitch,
            sum: Vector6::zeros(),
            pitch_sum: 0.0,
            moment_batches: [0.0; MOMENT_BATCHES],
            holds: [still; MAX_HOLDS],
            fit: None,
        }
    }

    /// Which hold is under way (0-based; `count` once returning).
    pub fn hold_index(&self) -> usize {
        self.index
    }

    /// One sample: the raw wrench (before any bias), the stage's motion at
    /// that instant, and whether the insect is flying. A flapping insect
    /// spoils a hold, which then starts again.
    pub fn step(
        &mut self,
        raw: &Vector6<f64>,
        kinematics: &PlatformKinematics,
        flying: bool,
    ) -> CalibrationProgress {
        let k = self.sample;
        self.sample += 1;
        if let Some(fit) = self.fit {
            return CalibrationProgress::Done(fit);
        }
        let velocity_before = self.ramp.velocity;
        match self.stage {
            Stage::Moving | Stage::Returning => {
                let target = if self.stage == Stage::Returning {
                    self.rest_pitch
                } else {
                    self.angles[self.index]
                };
                self.pitch =
                    self.ramp
                        .step(self.pitch, target, self.rate, self.acceleration, self.dt);
                if self.pitch == target && self.ramp.velocity == 0.0 {
                    if self.stage == Stage::Returning {
                        let fit = identify_payload(&self.holds[..self.count], self.gravity);
                        self.fit = Some(fit);
                        return CalibrationProgress::Done(fit);
                    }
                    self.stage = Stage::Settling {
                        until: k + self.settle_samples,
                    };
                }
            }
            Stage::Settling { until } => {
                if k >= until {
                    self.stage = Stage::Holding { samples: 0 };
                    self.sum = Vector6::zeros();
                    self.pitch_sum = 0.0;
                    self.moment_batches = [0.0; MOMENT_BATCHES];
                }
            }
            Stage::Holding { samples } => {
                if flying {
                    self.stage = Stage::Holding { samples: 0 };
                    self.sum = Vector6::zeros();
                    self.pitch_sum = 0.0;
                    self.moment_batches = [0.0; MOMENT_BATCHES];
                } else {
                    self.sum += raw;
                    self.pitch_sum += kinematics.pitch;
                    let b = (MOMENT_BATCHES as u64).min(self.hold_samples);
                    self.moment_batches[(samples * b / self.hold_samples) as usize] += raw[4];
                    let samples = samples + 1;
                    self.stage = Stage::Holding { samples };
                    if samples >= self.hold_samples {
                        let n = samples as f64;
                        self.holds[self.index] = StaticHold {
                            pitch: self.pitch_sum / n,
                            wrench: Wrench::from_vector(&(self.sum / n)),
                            moment_error: batch_mean_error(&self.moment_batches, samples),
                        };
                        self.index += 1;
                        self.stage = if self.index == self.count {
                            Stage::Returning
                        } else {
                            Stage::Moving
                        };
                    }
                }
            }
        }
        CalibrationProgress::Moving {
            pitch: self.pitch,
            velocity: self.ramp.velocity,
            acceleration: (self.ramp.velocity - velocity_before) / self.dt,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The batch-mean error against the batches formed by hand: 25
    /// samples in 10 runs of 3, 2, 3, 2, ... (sample i in run ⌊10 i / 25⌋),
    /// each run's mean, their sample deviation over √10.
    #[test]
    fn a_holds_moment_error_is_the_spread_of_its_batch_means() {
        let samples: Vec<f64> = (0..25).map(|i| ((i * 7919) % 13) as f64 * 1e-7).collect();
        let mut batches = [0.0; MOMENT_BATCHES];
        for (i, m) in samples.iter().enumerate() {
            batches[i * 10 / 25] += m;
        }
        let mut runs: Vec<Vec<f64>> = vec![Vec::new(); 10];
        for (i, m) in samples.iter().enumerate() {
            runs[(i * 10).div_euclid(25)].push(*m);
        }
        let means: Vec<f64> = runs
            .iter()
            .map(|r| r.iter().sum::<f64>() / r.len() as f64)
            .collect();
        let mean = means.iter().sum::<f64>() / 10.0;
        let deviation = (means.iter().map(|m| (m - mean).powi(2)).sum::<f64>() / 9.0).sqrt();
        let expected = deviation / 10f64.sqrt();
        let ours = batch_mean_error(&batches, 25);
        assert!(
            (ours - expected).abs() < 1e-12 * expected,
            "{ours} against {expected}"
        );
        // A constant moment has no error; one sample gives none to measure.
        let mut constant = [0.0; MOMENT_BATCHES];
        for i in 0..25 {
            constant[i * 10 / 25] += 0.5;
        }
        assert_eq!(batch_mean_error(&constant, 25), 0.0);
        assert_eq!(batch_mean_error(&batches, 1), 0.0);
    }
}
