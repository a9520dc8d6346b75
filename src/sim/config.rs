//! The simulated rig's section of a rig config (`rig-config/sim.toml`):
//! what the mock balance simulates, in SI with units in the key names.
//!
//! Errors name the file and the key; values are checked before anything
//! is opened or streamed.

use std::path::Path;

use nalgebra::Vector3;
use serde::Deserialize;

use super::faults::ScheduledFault;
use super::locust::LocustSimConfig;
use super::rig::RigConfig;
use crate::balance::SensorMount;
use crate::control::PayloadCalibrationPlan;
use crate::model::{LocustModel, builtin_model_text, load_builtin};

/// Errors reading a rig config (or the model it names): they name the
/// file and the key.
pub type RigConfigError = crate::files::FileError;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFile {
    balance: RawBalance,
    sim: RawSim,
    #[serde(default)]
    run: RunSection,
    payload_calibration: Option<PayloadCalibrationPlan>,
    #[serde(default)]
    stream: crate::balance::StreamPolicy,
}

/// How `tether run` reaches the simulated rig, unless its command line
/// says otherwise.
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSection {
    pub transport: Option<ConfigTransport>,
    /// The SocketCAN interface of the `mock-can` transport.
    pub can_interface: Option<String>,
    /// `[run.live]`: its presence starts the Foxglove live view.
    pub live: Option<LiveSection>,
}

/// The Foxglove live view of `tether run` (`--live` on the command line).
#[derive(Clone, Debug, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LiveSection {
    /// Where the server listens (default 127.0.0.1:8765, loopback only).
    pub address: Option<std::net::SocketAddr>,
    /// Samples a second published (default 200).
    pub rate_hz: Option<f64>,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ConfigTransport {
    /// The simulated rig in the controller's process, on the sample clock.
    InProcess,
    /// The mock as a child process over ptys (the real serial drivers).
    MockSerial,
    /// The mock as a child process over CAN FD.
    MockCan,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBalance {
    sample_rate_hz: u32,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSim {
    /// A built-in locust (R, G, B) or a model file path.
    locust: String,
    seed: u64,
    actuators: Actuators,
    #[serde(default)]
    clock_ppm: f64,
    #[serde(default)]
    locust_behaviour: RawLocust,
    #[serde(default)]
    sensor: RawSensor,
    payload: Option<RawPayload>,
    mount: Option<RawMount>,
    #[serde(default)]
    faults: Vec<ScheduledFault>,
}

#[derive(Deserialize, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
enum Actuators {
    Ideal,
    Realistic,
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
    #[serde(default)]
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
    bias_force_N: Option<[f64; 3]>,
    bias_moment_N_m: Option<[f64; 3]>,
    #[serde(default)]
    bias_drift_force_N_per_sqrt_s: f64,
    #[serde(default)]
    bias_drift_moment_N_m_per_sqrt_s: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPayload {
    mass_kg: f64,
    centre_of_mass_m: [f64; 3],
    pitch_inertia_kg_m2: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMount {
    pitch_deg: f64,
    centre_of_mass_m: [f64; 3],
}

/// A validated simulated rig: its locust model and the rig itself.
pub struct SimRigSpec {
    pub locust: LocustModel,
    /// The model file's text, so a log carries the model it flew.
    pub model_text: String,
    pub rig: RigConfig,
    pub run: RunSection,
    /// The controller's payload-calibration phase; without it the
    /// balance's bias and the payload are taken as known.
    pub payload_calibration: Option<PayloadCalibrationPlan>,
    /// What the loop does about samples that never arrive.
    pub stream: crate::balance::StreamPolicy,
}

impl SimRigSpec {
    pub fn load(path: &Path) -> Result<Self, RigConfigError> {
        let text = crate::files::read_text(path)?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self, RigConfigError> {
        Self::parse_with_model(text, path, None)
    }

    /// As [`parse`](Self::parse), but with the model given as text (from a
    /// log, or a what-if replay's `--model`) instead of the one it names.
    pub fn parse_with_model(
        text: &str,
        path: &Path,
        model: Option<(&str, &Path)>,
    ) -> Result<Self, RigConfigError> {
        let raw: RawFile = crate::files::parse_toml(text, path)?;
        let invalid = |key: &str, problem: String| RigConfigError::invalid(path, key, problem);
        let check = |key: &str, value: f64, ok: bool, what: &str| {
            if value.is_finite() && ok {
                Ok(value)
            } else {
                Err(invalid(key, format!("{what}, found {value}")))
            }
        };
        let rate = raw.balance.sample_rate_hz;
        if !(1..=100_000).contains(&rate) {
            return Err(invalid(
                "balance.sample_rate_hz",
                format!("must be 1..=100000 Hz, found {rate}"),
            ));
        }
        let sim = raw.sim;
        let (locust, model_text) = match model {
            Some((model_text, model_path)) => (
                LocustModel::parse(model_text, model_path)?,
                model_text.to_string(),
            ),
            None => match builtin_model_text(&sim.locust) {
                Some(builtin) => (load_builtin(&sim.locust)?, builtin.to_string()),
                None => {
                    // The model's own error names its file and key; this
                    // says which config and key sent us there.
                    let relative = path.parent().unwrap_or(Path::new(".")).join(&sim.locust);
                    let referenced = |e: RigConfigError| invalid("sim.locust", e.to_string());
                    let model_text = crate::files::read_text(&relative).map_err(referenced)?;
                    (
                        LocustModel::load(&relative).map_err(referenced)?,
                        model_text,
                    )
                }
            },
        };
        let mut rig = RigConfig::reference(&locust);
        rig.sample_rate_hz = rate;
        rig.seed = sim.seed;
        rig.ideal_actuators = sim.actuators == Actuators::Ideal;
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
            let c = positive("sim.sensor.counts_per_N", c)?;
            rig.sensor.counts_per_unit[..3].fill(c);
        }
        if let Some(c) = s.counts_per_N_m {
            let c = positive("sim.sensor.counts_per_N_m", c)?;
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
            rig.payload.mass = positive("sim.payload.mass_kg", p.mass_kg)?;
            rig.payload.pitch_inertia =
                positive("sim.payload.pitch_inertia_kg_m2", p.pitch_inertia_kg_m2)?;
            rig.payload.centre_of_mass =
                finite3(&invalid, "sim.payload.centre_of_mass_m", p.centre_of_mass_m)?;
        }
        if let Some(m) = &sim.mount {
            let pitch = check(
                "sim.mount.pitch_deg",
                m.pitch_deg,
                m.pitch_deg.abs() <= 90.0,
                "must be within ±90°",
            )?;
            rig.mount = SensorMount::pitched(
                pitch.to_radians(),
                finite3(&invalid, "sim.mount.centre_of_mass_m", m.centre_of_mass_m)?,
            );
        }
        rig.faults = sim
            .faults
            .into_iter()
            .enumerate()
            .map(|(i, f)| {
                f.validated()
                    .map_err(|e| invalid(&format!("sim.faults[{i}]"), e))
            })
            .collect::<Result<_, _>>()?;
        if let Some((key, problem)) = raw
            .payload_calibration
            .as_ref()
            .and_then(PayloadCalibrationPlan::problem)
        {
            return Err(invalid(&format!("payload_calibration.{key}"), problem));
        }
        if let Some((key, problem)) = raw.stream.problem() {
            return Err(invalid(key, problem));
        }
        Ok(Self {
            locust,
            model_text,
            rig,
            run: raw.run,
            payload_calibration: raw.payload_calibration,
            stream: raw.stream,
        })
    }
}

fn finite3(
    invalid: &impl Fn(&str, String) -> RigConfigError,
    key: &str,
    v: [f64; 3],
) -> Result<Vector3<f64>, RigConfigError> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(Vector3::from(v))
    } else {
        Err(invalid(key, format!("must be finite, found {v:?}")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SIM: &str = include_str!("../../rig-config/sim.toml");

    #[test]
    fn the_shipped_sim_config_loads() {
        let spec = SimRigSpec::parse(SIM, Path::new("rig-config/sim.toml")).unwrap();
        assert_eq!(spec.locust.name, "G");
        assert_eq!(spec.rig.sample_rate_hz, 10_000);
        assert!(!spec.rig.ideal_actuators);
        assert!(spec.rig.locust.frequency_wander > 0.0);
    }

    #[test]
    fn errors_name_the_file_and_key() {
        let bad = |from: &str, to: &str| {
            let text = SIM.replace(from, to);
            assert_ne!(text, SIM, "test edit {from:?} did not apply");
            SimRigSpec::parse(&text, Path::new("sim.toml"))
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
