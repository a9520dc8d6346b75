//! The simulated rig's section of a rig config (`rig-config/sim.toml`):
//! what the mock balance simulates, in SI with units in the key names.
//!
//! Errors name the file and the key; values are checked before anything
//! is opened or streamed.

use std::path::Path;

use serde::Deserialize;

use super::locust::LocustSimConfig;
use super::rig::RigConfig;
use crate::faults::ScheduledFault;
use crate::model::LocustModel;
use crate::rig::{RawMount, RawPayload};
use crate::stages::Stages;

/// Errors reading a rig config (or the model it names): they name the
/// file and the key.
pub type RigConfigError = crate::files::FileError;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawSim {
    /// A built-in locust (R, G, B) or a model file path.
    locust: String,
    seed: u64,
    /// "ideal", "realistic" or the stages' table, as `[platform] stages`.
    actuators: crate::rig::RawStages,
    #[serde(default)]
    clock_ppm: f64,
    /// The platform's setpoint latch, samples (default 1, the next sample).
    setpoint_latency_samples: Option<u32>,
    #[serde(default)]
    locust_behaviour: RawLocust,
    #[serde(default)]
    sensor: RawSensor,
    payload: Option<RawPayload>,
    mount: Option<RawMount>,
    #[serde(default)]
    faults: Vec<ScheduledFault>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
#[allow(non_snake_case)]
struct RawTriple {
    x_N: f64,
    z_N: f64,
    m_N_m: f64,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
#[allow(non_snake_case)]
struct RawLocust {
    #[serde(default)]
    frequency_wander: f64,
    frequency_wander_time_s: Option<f64>,
    #[serde(default)]
    turbulence_rms: RawTriple,
    turbulence_cutoff_hz: Option<f64>,
    #[serde(default)]
    drift_rms: RawTriple,
    drift_time_s: Option<f64>,
    #[serde(default, deserialize_with = "crate::files::exact_pairs")]
    rest_bouts_s: Vec<[f64; 2]>,
    random_bouts: Option<RawRandomBouts>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRandomBouts {
    mean_flying_s: f64,
    mean_resting_s: f64,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
#[allow(non_snake_case)]
struct RawSensor {
    #[serde(default)]
    noise_counts: f64,
    counts_per_N: Option<f64>,
    counts_per_N_m: Option<f64>,
    #[serde(default, deserialize_with = "crate::files::exact_array_opt")]
    bias_force_N: Option<[f64; 3]>,
    #[serde(default, deserialize_with = "crate::files::exact_array_opt")]
    bias_moment_N_m: Option<[f64; 3]>,
    #[serde(default)]
    bias_drift_force_N_per_sqrt_s: f64,
    #[serde(default)]
    bias_drift_moment_N_m_per_sqrt_s: f64,
}

/// The simulated rig a `[sim]` section describes, sampling at `rate`:
/// the locust it simulates (and the loop flies), that model's text, and
/// the rig's truth.
pub(crate) fn simulated_rig(
    sim: RawSim,
    rate: u32,
    path: &Path,
    model: Option<(&str, &Path)>,
) -> Result<(LocustModel, String, RigConfig), RigConfigError> {
    {
        let invalid = |key: &str, problem: String| RigConfigError::invalid(path, key, problem);
        let check = |key: &str, value: f64, ok: bool, what: &str| {
            if value.is_finite() && ok {
                Ok(value)
            } else {
                Err(invalid(key, format!("{what}, found {value}")))
            }
        };
        let (locust, model_text) =
            crate::rig::resolve_model(&sim.locust, "sim.locust", path, model)?;
        let mut rig = RigConfig::reference(&locust);
        rig.sample_rate_hz = rate;
        rig.seed = sim.seed;
        match crate::rig::stages(&sim.actuators, "sim.actuators", &invalid)? {
            Stages::Ideal => rig.ideal_actuators = true,
            Stages::Modelled(dynamics) => {
                rig.ideal_actuators = false;
                rig.stage_dynamics = dynamics;
            }
        }
        if let Some(d) = sim.setpoint_latency_samples {
            if !(1..=1000).contains(&d) {
                return Err(invalid(
                    "sim.setpoint_latency_samples",
                    format!("must be 1..=1000 samples, found {d}"),
                ));
            }
            rig.setpoint_latency_samples = d;
        }
        rig.clock_ppm = check(
            "sim.clock_ppm",
            sim.clock_ppm,
            sim.clock_ppm.abs() <= 1e4,
            "must be within ±10000",
        )?;
        let b = &sim.locust_behaviour;
        let non_negative = |key: &str, v: f64| check(key, v, v >= 0.0, "must not be negative");
        let positive = |key: &str, v: f64| check(key, v, v > 0.0, "must be positive");
        let defaults = LocustSimConfig::default();
        rig.locust = LocustSimConfig {
            frequency_wander: check(
                "sim.locust_behaviour.frequency_wander",
                b.frequency_wander,
                (0.0..0.5).contains(&b.frequency_wander),
                "must be a fraction in [0, 0.5)",
            )?,
            frequency_wander_time: positive(
                "sim.locust_behaviour.frequency_wander_time_s",
                b.frequency_wander_time_s
                    .unwrap_or(defaults.frequency_wander_time),
            )?,
            turbulence_rms: [
                non_negative(
                    "sim.locust_behaviour.turbulence_rms.x_N",
                    b.turbulence_rms.x_N,
                )?,
                non_negative(
                    "sim.locust_behaviour.turbulence_rms.z_N",
                    b.turbulence_rms.z_N,
                )?,
                non_negative(
                    "sim.locust_behaviour.turbulence_rms.m_N_m",
                    b.turbulence_rms.m_N_m,
                )?,
            ],
            turbulence_cutoff_hz: positive(
                "sim.locust_behaviour.turbulence_cutoff_hz",
                b.turbulence_cutoff_hz
                    .unwrap_or(defaults.turbulence_cutoff_hz),
            )?,
            drift_rms: [
                non_negative("sim.locust_behaviour.drift_rms.x_N", b.drift_rms.x_N)?,
                non_negative("sim.locust_behaviour.drift_rms.z_N", b.drift_rms.z_N)?,
                non_negative("sim.locust_behaviour.drift_rms.m_N_m", b.drift_rms.m_N_m)?,
            ],
            drift_time: positive(
                "sim.locust_behaviour.drift_time_s",
                b.drift_time_s.unwrap_or(defaults.drift_time),
            )?,
            bouts: b
                .rest_bouts_s
                .iter()
                .map(|[stop, resume]| (*stop, *resume))
                .collect(),
            random_bouts: match &b.random_bouts {
                Some(r) => Some((
                    positive(
                        "sim.locust_behaviour.random_bouts.mean_flying_s",
                        r.mean_flying_s,
                    )?,
                    positive(
                        "sim.locust_behaviour.random_bouts.mean_resting_s",
                        r.mean_resting_s,
                    )?,
                )),
                None => None,
            },
            ..defaults
        };
        for (i, [stop, resume]) in b.rest_bouts_s.iter().enumerate() {
            if !(stop.is_finite() && resume.is_finite() && *stop >= 0.0 && resume > stop) {
                return Err(invalid(
                    &format!("sim.locust_behaviour.rest_bouts_s[{i}]"),
                    format!(
                        "needs [stop, resume] with 0 <= stop < resume, found [{stop}, {resume}]"
                    ),
                ));
            }
        }
        let s = &sim.sensor;
        rig.sensor.noise_counts = non_negative("sim.sensor.noise_counts", s.noise_counts)?;
        if let Some(c) = s.counts_per_N {
            let c = crate::rig::plausible(
                &invalid,
                "sim.sensor.counts_per_N",
                c,
                crate::rig::COUNTS_PER_N_RANGE,
                "counts/N",
            )?;
            rig.sensor.counts_per_unit[..3].fill(c);
        }
        if let Some(c) = s.counts_per_N_m {
            let c = crate::rig::plausible(
                &invalid,
                "sim.sensor.counts_per_N_m",
                c,
                crate::rig::COUNTS_PER_N_M_RANGE,
                "counts/(N m)",
            )?;
            rig.sensor.counts_per_unit[3..].fill(c);
        }
        if let Some(f) = s.bias_force_N {
            rig.sensor.bias[..3].copy_from_slice(&f);
        }
        if let Some(m) = s.bias_moment_N_m {
            rig.sensor.bias[3..].copy_from_slice(&m);
        }
        if let Some(i) = rig.sensor.bias.iter().position(|v| !v.is_finite()) {
            return Err(invalid(
                if i < 3 {
                    "sim.sensor.bias_force_N"
                } else {
                    "sim.sensor.bias_moment_N_m"
                },
                "must be finite".into(),
            ));
        }
        let drift_f = non_negative(
            "sim.sensor.bias_drift_force_N_per_sqrt_s",
            s.bias_drift_force_N_per_sqrt_s,
        )?;
        let drift_m = non_negative(
            "sim.sensor.bias_drift_moment_N_m_per_sqrt_s",
            s.bias_drift_moment_N_m_per_sqrt_s,
        )?;
        rig.sensor.bias_drift = [drift_f, drift_f, drift_f, drift_m, drift_m, drift_m];
        if let Some(p) = &sim.payload {
            rig.payload = crate::rig::payload_model(p, "sim.payload", locust.gravity, &invalid)?;
        }
        if let Some(m) = &sim.mount {
            rig.mount = crate::rig::sensor_mount(m, "sim.mount", &invalid)?;
        }
        rig.faults = sim
            .faults
            .into_iter()
            .enumerate()
            .map(|(i, f)| {
                f.validated()
                    .map_err(|e| invalid(&format!("sim.faults[{i}]"), e.to_string()))
            })
            .collect::<Result<_, _>>()?;
        Ok((locust, model_text, rig))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SIM: &str = include_str!("../../rig-config/sim.toml");

    #[test]
    fn the_shipped_sim_config_loads() {
        let path = Path::new("rig-config/sim.toml");
        let spec = crate::rig::RigSpec::parse(SIM, path).unwrap();
        assert_eq!(spec.model.name, "G");
        let rig = spec.simulated(path).unwrap();
        assert_eq!(rig.sample_rate_hz, 10_000);
        assert!(!rig.ideal_actuators);
        assert!(rig.locust.frequency_wander > 0.0);
    }

    #[test]
    fn errors_name_the_file_and_key() {
        let bad = |from: &str, to: &str| {
            let text = SIM.replace(from, to);
            assert_ne!(text, SIM, "test edit {from:?} did not apply");
            crate::rig::RigSpec::parse(&text, Path::new("sim.toml"))
                .err()
                .expect("must fail")
                .to_string()
        };
        let e = bad("sample_rate_hz = 10000", "sample_rate_hz = 0");
        assert!(
            e.contains("sim.toml") && e.contains("balance.sample_rate_hz"),
            "{e}"
        );
        let e = bad("frequency_wander = 0.015", "frequency_wander = -1.0");
        assert!(e.contains("sim.locust_behaviour.frequency_wander"), "{e}");
        let e = bad("actuators = \"realistic\"", "actuators = \"magic\"");
        assert!(e.contains("sim.toml") && e.contains("magic"), "{e}");
        let e = bad("mass_kg = 2.032e-3", "mass_kg = 0.0");
        assert!(e.contains("sim.payload.mass_kg"), "{e}");
        let e = bad("locust = \"G\"", "locust = \"missing.toml\"");
        assert!(e.contains("missing.toml"), "{e}");
        let e = bad("noise_counts = 20.0", "noise_counts = 20.0\ncolour = 1");
        assert!(e.contains("colour"), "{e}");
    }
}
