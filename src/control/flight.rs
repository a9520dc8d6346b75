//! Flight detection from Z: locusts stop flying without warning (seed §3).
//!
//! The wing beat shows in Z as a strong oscillation at ~20 Hz. The
//! detector tracks Z's slow mean, times the negative-going crossings of
//! it (the seed's own wing-beat marker, §4.2) for the frequency, and a
//! running mean of |Z − mean| for the amplitude. Flying means both are
//! in their bands; the verdict changes only after a hold-off, so one odd
//! beat does not stop a trial. The first verdict is earned the same way:
//! the detector starts from "not flying", since a trial begun on a resting
//! insect would move it along a trajectory of no flight at all.

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlightDetectorConfig {
    pub frequency_band_hz: (f64, f64),
    /// Smallest mean |Z − mean| that counts as flying, N.
    pub min_amplitude: f64,
    /// How long a verdict must hold before it changes, s.
    pub hold_off: f64,
}

impl Default for FlightDetectorConfig {
    /// 10–40 Hz and 1 mN: a flying locust's Z first harmonic is ~10–20 mN
    /// (Table 2) at ~20 Hz.
    fn default() -> Self {
        Self {
            frequency_band_hz: (10.0, 40.0),
            min_amplitude: 1e-3,
            hold_off: 0.1,
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FlightStatus {
    pub flying: bool,
    /// From the last full wing beat, Hz (0 before the first).
    pub frequency_hz: f64,
    pub amplitude: f64,
    /// This sample is a wing beat's start: Z crossed its mean going down
    /// (the seed's beat boundary, §4.2).
    pub beat_start: bool,
}

#[derive(Clone, Debug)]
pub struct FlightDetector {
    config: FlightDetectorConfig,
    dt: f64,
    mean: f64,
    amplitude: f64,
    above: bool,
    last_crossing: Option<u64>,
    samples: u64,
    frequency: f64,
    flying: bool,
    beat_start: bool,
    disagreeing_since: Option<u64>,
}

impl FlightDetector {
    /// Starts from "not flying": flight counts once it has been seen for
    /// the hold-off.
    pub fn new(config: FlightDetectorConfig, sample_rate_hz: u32) -> Self {
        Self::starting_from(config, sample_rate_hz, false)
    }

    /// Starts from "flying", for a run told the insect flies from its first
    /// sample: the verdict holds through the hold-off, time for the first
    /// beats to confirm it.
    pub fn assuming_flight(config: FlightDetectorConfig, sample_rate_hz: u32) -> Self {
        Self::starting_from(config, sample_rate_hz, true)
    }

    fn starting_from(config: FlightDetectorConfig, sample_rate_hz: u32, flying: bool) -> Self {
        Self {
            config,
            dt: 1.0 / f64::from(sample_rate_hz.max(1)),
            mean: f64::NAN,
            amplitude: 0.0,
            above: false,
            last_crossing: None,
            samples: 0,
            frequency: 0.0,
            flying,
            beat_start: false,
            disagreeing_since: None,
        }
    }

    /// Feeds one Z sample (N).
    pub fn update(&mut self, z: f64) -> FlightStatus {
        let k = self.samples;
        self.samples += 1;
        if !z.is_finite() {
            return self.status();
        }
        // Slow mean over ~0.2 s, amplitude over ~0.1 s.
        let mean_rate = self.dt / 0.2;
        let amplitude_rate = self.dt / 0.1;
        if self.mean.is_nan() {
            self.mean = z;
        }
        self.mean += (z - self.mean) * mean_rate;
        self.amplitude += ((z - self.mean).abs() - self.amplitude) * amplitude_rate;
        let above = z > self.mean;
        self.beat_start = self.above && !above;
        if self.beat_start {
            if let Some(previous) = self.last_crossing {
                self.frequency = 1.0 / ((k - previous) as f64 * self.dt);
            }
            self.last_crossing = Some(k);
        }
        self.above = above;
        // A beat overdue by twice the slowest period means no beat.
        if let Some(previous) = self.last_crossing
            && (k - previous) as f64 * self.dt > 2.0 / self.config.frequency_band_hz.0
        {
            self.frequency = 0.0;
        }
        let (lo, hi) = self.config.frequency_band_hz;
        let looks_flying = self.frequency >= lo
            && self.frequency <= hi
            && self.amplitude >= self.config.min_amplitude;
        if looks_flying == self.flying {
            self.disagreeing_since = None;
        } else {
            let since = *self.disagreeing_since.get_or_insert(k);
            if (k - since) as f64 * self.dt >= self.config.hold_off {
                self.flying = looks_flying;
                self.disagreeing_since = None;
            }
        }
        self.status()
    }

    pub fn status(&self) -> FlightStatus {
        FlightStatus {
            flying: self.flying,
            frequency_hz: self.frequency,
            amplitude: self.amplitude,
            beat_start: self.beat_start,
        }
    }
}
