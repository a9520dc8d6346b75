//! The phase vector of a recording (seed §4.2).
//!
//! The wing-beat frequency wanders through a recording, so `ωt` smears
//! the harmonics; each beat instead gets its own linear phase ramp.
//! 1. Approximate beat boundaries: negative-slope crossings of Z through
//!    its mean, on Z down-sampled to 0.5 kHz (block means, which also
//!    remove the higher content that makes spurious crossings).
//! 2. Each boundary refined at full rate by exhaustive search in the
//!    2 ms window those crossings resolve, sequentially, minimising
//!    |Z_first − Z_last| of each beat. Consecutive beats share their
//!    boundary sample (the last sample of one beat is the first of the
//!    next), so the search keeps every beat's ends at one level of Z.
//! 3. Φ runs linearly from 0 to 2π over each beat; the recording is
//!    trimmed to whole beats, as the seed trimmed its traces.

/// Rate the crossings are found at, Hz.
pub const CROSSING_RATE_HZ: f64 = 500.0;
/// Width of the refinement window, s.
pub const REFINE_WINDOW_S: f64 = 0.002;

#[derive(Clone, Debug, PartialEq)]
pub struct PhaseVector {
    /// Sample indices of the beat boundaries, increasing; the recording
    /// is used from `boundaries[0]` to `boundaries[last]` (exclusive).
    pub boundaries: Vec<usize>,
    /// Φ for each used sample, in [0, 2π).
    pub phase: Vec<f64>,
}

impl PhaseVector {
    pub fn beats(&self) -> usize {
        self.boundaries.len().saturating_sub(1)
    }
    /// First used sample.
    pub fn start(&self) -> usize {
        self.boundaries[0]
    }
    /// One past the last used sample.
    pub fn end(&self) -> usize {
        *self.boundaries.last().unwrap_or(&0)
    }
    /// Mean wing-beat frequency over the used samples, Hz.
    pub fn mean_frequency(&self, sample_rate: f64) -> f64 {
        self.beats() as f64 * sample_rate / (self.end() - self.start()).max(1) as f64
    }
    /// The longest and shortest beat against the mean period.
    pub fn period_spread(&self) -> (f64, f64) {
        let mean = (self.end() - self.start()) as f64 / self.beats().max(1) as f64;
        let lengths = self.boundaries.windows(2).map(|w| (w[1] - w[0]) as f64);
        let (lo, hi) = lengths.fold((f64::INFINITY, 0.0f64), |(lo, hi), l| {
            (lo.min(l), hi.max(l))
        });
        (lo / mean, hi / mean)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PhaseError {
    #[error("too short for a phase vector: {samples} samples at {rate} Hz")]
    TooShort { samples: usize, rate: f64 },
    #[error("Z never crosses its mean downwards twice: no whole wing beat")]
    NoBeats,
    #[error("non-finite Z at sample {index}")]
    NonFinite { index: usize },
}

/// Builds the phase vector of one recording of Z sampled at `rate` Hz.
pub fn phase_vector(z: &[f64], rate: f64) -> Result<PhaseVector, PhaseError> {
    if let Some(index) = z.iter().position(|v| !v.is_finite()) {
        return Err(PhaseError::NonFinite { index });
    }
    let block = (rate / CROSSING_RATE_HZ).round().max(1.0) as usize;
    let coarse: Vec<f64> = z
        .chunks_exact(block)
        .map(|c| c.iter().sum::<f64>() / block as f64)
        .collect();
    if coarse.len() < 4 {
        return Err(PhaseError::TooShort {
            samples: z.len(),
            rate,
        });
    }
    let mean = coarse.iter().sum::<f64>() / coarse.len() as f64;
    let sd = (coarse.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / coarse.len() as f64).sqrt();
    // Hysteresis: a new downward crossing only after Z has been well
    // above the mean again, so noise near the datum cannot double a beat.
    let band = 0.2 * sd;
    let mut approximate = Vec::new();
    let mut armed = false;
    for j in 0..coarse.len() - 1 {
        if coarse[j] > mean + band {
            armed = true;
        }
        if armed && coarse[j] >= mean && coarse[j + 1] < mean {
            // Linear interpolation between block centres, at full rate.
            let f = (coarse[j] - mean) / (coarse[j] - coarse[j + 1]);
            let centre = (j as f64 + 0.5 + f) * block as f64 - 0.5;
            approximate.push(centre.round().max(0.0) as usize);
            armed = false;
        }
    }
    let half = ((REFINE_WINDOW_S * rate) / 2.0).round() as usize;
    let window = |c: usize| (c.saturating_sub(half), (c + half).min(z.len() - 1));
    let mut boundaries: Vec<usize> = Vec::with_capacity(approximate.len());
    for &c in &approximate {
        let (lo, hi) = window(c);
        let target = boundaries.last().map_or(mean, |&b| z[b]);
        let lo = boundaries.last().map_or(lo, |&b| lo.max(b + 1));
        if lo > hi {
            continue;
        }
        let best = (lo..=hi)
            .min_by(|&a, &b| (z[a] - target).abs().total_cmp(&(z[b] - target).abs()))
            .unwrap_or(c);
        boundaries.push(best);
    }
    if boundaries.len() < 2 {
        return Err(PhaseError::NoBeats);
    }
    let two_pi = 2.0 * std::f64::consts::PI;
    let mut phase = Vec::with_capacity(boundaries[boundaries.len() - 1] - boundaries[0]);
    for w in boundaries.windows(2) {
        let length = (w[1] - w[0]) as f64;
        phase.extend((0..w[1] - w[0]).map(|i| two_pi * i as f64 / length));
    }
    Ok(PhaseVector { boundaries, phase })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_wandering_beat_is_tracked_to_a_few_samples() {
        // Z of locust R's reference (first two harmonics) with a 5%
        // frequency swing and a little noise; the true phase is known.
        let rate = 10_000.0;
        let mut truth = Vec::new();
        let mut phase = 0.4f64;
        for k in 0..30_000 {
            let f = 20.0 * (1.0 + 0.05 * (k as f64 / rate * 0.7).sin());
            truth.push(phase);
            phase += 2.0 * std::f64::consts::PI * f / rate;
        }
        let mut noise = crate::fit::test_noise(99);
        let z: Vec<f64> = truth
            .iter()
            .map(|p| {
                -14.4e-3 + 21.8e-3 * p.sin() + 1.97e-3 * (2.0 * p - 3.08).sin() + 2e-4 * noise()
            })
            .collect();
        let pv = phase_vector(&z, rate).unwrap();
        assert!(pv.beats() >= 58, "{} beats", pv.beats());
        // Φ differs from the true phase by one constant (the crossing's
        // phase), up to the search's resolution.
        let raw: Vec<f64> = pv
            .phase
            .iter()
            .zip(&truth[pv.start()..pv.end()])
            .map(|(p, t)| t - p)
            .collect();
        // Relative to the first, so the constant may sit anywhere on the circle.
        let offsets: Vec<f64> = raw
            .iter()
            .map(|o| crate::fit::fourier::wrap_angle(o - raw[0]))
            .collect();
        let mean = offsets.iter().sum::<f64>() / offsets.len() as f64;
        let worst = offsets.iter().map(|o| (o - mean).abs()).fold(0.0, f64::max);
        let rms =
            (offsets.iter().map(|o| (o - mean).powi(2)).sum::<f64>() / offsets.len() as f64).sqrt();
        // Sequential level matching walks by up to half a sample a beat
        // (0.3 mN of Z a sample here): over 60 beats a few samples, where
        // a constant frequency would be radians off after the 5% swing.
        assert!(
            worst < 0.06 && rms < 0.03,
            "phase error up to {worst} rad, RMS {rms}"
        );
        let f = pv.mean_frequency(rate);
        let expected = (truth[pv.end()] - truth[pv.start()])
            / (2.0 * std::f64::consts::PI * (pv.end() - pv.start()) as f64 / rate);
        assert!((f - expected).abs() < 0.05, "{f} Hz, truly {expected}");
    }

    #[test]
    fn flat_or_broken_signals_are_errors_not_panics() {
        assert_eq!(
            phase_vector(&[0.0; 10], 10_000.0).unwrap_err(),
            PhaseError::TooShort {
                samples: 10,
                rate: 10_000.0
            }
        );
        assert_eq!(
            phase_vector(&vec![1.0; 5000], 10_000.0).unwrap_err(),
            PhaseError::NoBeats
        );
        let mut z = vec![0.0; 5000];
        z[17] = f64::NAN;
        assert_eq!(
            phase_vector(&z, 10_000.0).unwrap_err(),
            PhaseError::NonFinite { index: 17 }
        );
    }
}
