//! The stages' dynamics in a rig config: `"ideal"`, `"realistic"` (the
//! reference rig's), or a table giving each stage's servo and the fan,
//! for a platform that is not the reference rig's. One spelling for
//! `[platform] stages` and `[sim] actuators`, so the simulated rig can be
//! given the stages a real one has.

use std::fmt;

use serde::Deserialize;
use serde::de::{self, Deserializer, MapAccess, Visitor};

use crate::files::FileError;
use crate::stages::FanModel;
use crate::stages::{ServoConfig, StageDynamics, Stages};

/// A preset's name or the stages' table, as written.
pub enum RawStages {
    Ideal,
    Realistic,
    Table(Box<RawStageTable>),
}

impl<'de> Deserialize<'de> for RawStages {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Either;
        impl<'de> Visitor<'de> for Either {
            type Value = RawStages;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str(
                    "\"ideal\", \"realistic\" or a table of the stages (pitch, surge, heave, fan)",
                )
            }
            fn visit_str<E: de::Error>(self, name: &str) -> Result<RawStages, E> {
                match name {
                    "ideal" => Ok(RawStages::Ideal),
                    "realistic" => Ok(RawStages::Realistic),
                    other => Err(E::unknown_variant(other, &["ideal", "realistic"])),
                }
            }
            fn visit_map<M: MapAccess<'de>>(self, map: M) -> Result<RawStages, M::Error> {
                // Through the table's own type, so that an unknown or
                // missing key is named as such.
                RawStageTable::deserialize(de::value::MapAccessDeserializer::new(map))
                    .map(|table| RawStages::Table(Box::new(table)))
            }
        }
        d.deserialize_any(Either)
    }
}

/// Every stage and the fan: a table names them all, so nothing of a
/// third-party platform is taken from the reference rig unsaid.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RawStageTable {
    pitch: RawRotaryStage,
    surge: RawLinearStage,
    heave: RawLinearStage,
    fan: RawFan,
}

/// A rotary stage's position loop, as its drive's tuning sheet gives it.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRotaryStage {
    bandwidth_hz: f64,
    damping: f64,
    delay_s: f64,
    position_min_rad: f64,
    position_max_rad: f64,
    rate_limit_rad_per_s: f64,
    acceleration_limit_rad_per_s2: f64,
    update_rate_hz: f64,
}

/// A linear stage's position loop.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLinearStage {
    bandwidth_hz: f64,
    damping: f64,
    delay_s: f64,
    position_min_m: f64,
    position_max_m: f64,
    rate_limit_m_per_s: f64,
    acceleration_limit_m_per_s2: f64,
    update_rate_hz: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFan {
    time_constant_s: f64,
    max_speed_m_per_s: f64,
}

impl RawRotaryStage {
    fn servo(&self) -> (ServoConfig, StageUnits) {
        (
            ServoConfig {
                bandwidth_hz: self.bandwidth_hz,
                damping: self.damping,
                delay_s: self.delay_s,
                position_min: self.position_min_rad,
                position_max: self.position_max_rad,
                rate_limit: self.rate_limit_rad_per_s,
                acceleration_limit: self.acceleration_limit_rad_per_s2,
                update_rate_hz: self.update_rate_hz,
            },
            StageUnits {
                position: "rad",
                rate: "rad_per_s",
                acceleration: "rad_per_s2",
                // A rotary stage turns less than half a turn each way.
                travel: std::f64::consts::PI,
            },
        )
    }
}

impl RawLinearStage {
    fn servo(&self) -> (ServoConfig, StageUnits) {
        (
            ServoConfig {
                bandwidth_hz: self.bandwidth_hz,
                damping: self.damping,
                delay_s: self.delay_s,
                position_min: self.position_min_m,
                position_max: self.position_max_m,
                rate_limit: self.rate_limit_m_per_s,
                acceleration_limit: self.acceleration_limit_m_per_s2,
                update_rate_hz: self.update_rate_hz,
            },
            StageUnits {
                position: "m",
                rate: "m_per_s",
                acceleration: "m_per_s2",
                // A stage under a balance in a tunnel: a metre each way is
                // a typo, not a stage.
                travel: 1.0,
            },
        )
    }
}

/// How an axis's keys end, and how far from 0 its travel may reach.
struct StageUnits {
    position: &'static str,
    rate: &'static str,
    acceleration: &'static str,
    travel: f64,
}

/// The longest transport delay a stage may have, s: the cueing
/// extrapolates the flow over it, and a tenth of a second is several
/// wing beats.
const MAX_DELAY_S: f64 = 0.1;
/// The fastest position loop the servo model steps, Hz: a thousand
/// updates a sample at the slowest sample rate.
const MAX_UPDATE_RATE_HZ: f64 = 1e6;

/// The stages `raw` describes; `section` is its key (`platform.stages`),
/// for the errors.
pub(crate) fn stages(
    raw: &RawStages,
    section: &str,
    invalid: &impl Fn(&str, String) -> FileError,
) -> Result<Stages, FileError> {
    let table = match raw {
        RawStages::Ideal => return Ok(Stages::Ideal),
        RawStages::Realistic => return Ok(Stages::realistic()),
        RawStages::Table(table) => table,
    };
    let key = |axis: &str, k: &str| format!("{section}.{axis}.{k}");
    let axis = |name: &str, (servo, units): (ServoConfig, StageUnits)| {
        let bad = |k: &str, problem: String| Err(invalid(&key(name, k), problem));
        let positive = |k: &str, v: f64| super::positive(invalid, &key(name, k), v);
        positive("update_rate_hz", servo.update_rate_hz)?;
        if servo.update_rate_hz > MAX_UPDATE_RATE_HZ {
            return bad(
                "update_rate_hz",
                format!(
                    "must be at most {MAX_UPDATE_RATE_HZ:e} Hz, found {}",
                    servo.update_rate_hz
                ),
            );
        }
        positive("bandwidth_hz", servo.bandwidth_hz)?;
        // The servo is stepped at its position loop's rate; a loop that
        // updates only a few times a period is not the second-order
        // servo the cueing inverts.
        if servo.bandwidth_hz > servo.update_rate_hz / 10.0 {
            return bad(
                "bandwidth_hz",
                format!(
                    "must be at most a tenth of update_rate_hz ({} Hz), found {}",
                    servo.update_rate_hz, servo.bandwidth_hz
                ),
            );
        }
        positive("damping", servo.damping)?;
        if !(servo.delay_s.is_finite() && (0.0..=MAX_DELAY_S).contains(&servo.delay_s)) {
            return bad(
                "delay_s",
                format!("must be 0 to {MAX_DELAY_S} s, found {}", servo.delay_s),
            );
        }
        let (min, max) = (servo.position_min, servo.position_max);
        let within = |v: f64| v.is_finite() && v.abs() <= units.travel;
        if !within(min) {
            return bad(
                &format!("position_min_{}", units.position),
                format!(
                    "must be within ±{} {}, found {min}",
                    units.travel, units.position
                ),
            );
        }
        if !(within(max) && max > min) {
            return bad(
                &format!("position_max_{}", units.position),
                format!(
                    "must exceed position_min_{} ({min}) and be within ±{} {}, found {max}",
                    units.position, units.travel, units.position
                ),
            );
        }
        positive(&format!("rate_limit_{}", units.rate), servo.rate_limit)?;
        positive(
            &format!("acceleration_limit_{}", units.acceleration),
            servo.acceleration_limit,
        )?;
        Ok(servo)
    };
    let fan_positive = |k: &str, v: f64| super::positive(invalid, &key("fan", k), v);
    Ok(Stages::Modelled(StageDynamics {
        pitch: axis("pitch", table.pitch.servo())?,
        surge: axis("surge", table.surge.servo())?,
        heave: axis("heave", table.heave.servo())?,
        fan: FanModel {
            time_constant_s: fan_positive("time_constant_s", table.fan.time_constant_s)?,
            max_speed: fan_positive("max_speed_m_per_s", table.fan.max_speed_m_per_s)?,
        },
    }))
}
