//! The simulated rig assembled: the platform moves, the insect feels the
//! relative flow that motion makes and answers with its forces, the
//! balance reads those plus the payload's loads, and faults strike on
//! schedule. One [`SimulatedRig::step`] is one balance sample.

use nalgebra::Vector3;

use firmware_proto::{BalanceSample, DriveState, PlatformFeedback, PlatformHeartbeat};

use super::fault_injection::{FaultState, PlatformFaults};
use super::locust::{LocustSimConfig, LocustTruth, SimulatedLocust};
use super::sensor::{SensorConfig, SimulatedSensor, body_to_sensor, payload_sensor_wrench};
use crate::balance::{SensorMount, Wrench};
use crate::compensation::{PayloadModel, PlatformKinematics};
use crate::control::SampleInput;
use crate::faults::ScheduledFault;
use crate::model::LocustModel;
use crate::stages::{PlatformModel, PlatformPose, StageDynamics, Stages};

#[derive(Clone, Debug)]
pub struct RigConfig {
    pub sample_rate_hz: u32,
    /// The balance's clock error: its samples come `(1 + ppm·1e-6)` times
    /// faster than the host clock says they should.
    pub clock_ppm: f64,
    /// The platform latches the setpoint from sample q for sample q + this
    /// (1: the next sample, as in lockstep).
    pub setpoint_latency_samples: u32,
    pub seed: u64,
    pub locust: LocustSimConfig,
    pub sensor: SensorConfig,
    /// The true payload (insect and adapter) on the balance.
    pub payload: PayloadModel,
    pub mount: SensorMount,
    pub ideal_actuators: bool,
    /// The stages' servos and the fan, unless the actuators are ideal (a
    /// CiA 402 drive sharing the stage with this balance brings its own
    /// pitch servo).
    pub stage_dynamics: StageDynamics,
    pub initial_pose: PlatformPose,
    pub tunnel_speed: f64,
    pub faults: Vec<ScheduledFault>,
}

impl RigConfig {
    /// A quiet rig at the model's reference condition: pitch at alpha_ref,
    /// the tunnel at U_ref, ideal actuators, a 2 g payload, no faults.
    pub fn reference(model: &LocustModel) -> Self {
        Self {
            sample_rate_hz: 10_000,
            clock_ppm: 0.0,
            setpoint_latency_samples: 1,
            seed: 1,
            locust: LocustSimConfig::default(),
            sensor: SensorConfig::default(),
            payload: PayloadModel {
                mass: model.mass.value + 0.6e-3,
                centre_of_mass: Vector3::new(0.015, 0.0, 0.005),
                pitch_inertia: model.pitch_inertia.value + 4e-7,
                gravity: model.gravity,
            },
            mount: SensorMount::pitched(0.0, Vector3::new(0.012, 0.0, 0.004)),
            ideal_actuators: true,
            stage_dynamics: StageDynamics::reference(),
            initial_pose: PlatformPose {
                pitch: model.alpha_ref,
                surge: 0.0,
                heave: 0.0,
            },
            tunnel_speed: model.speed_ref,
            faults: Vec::new(),
        }
    }
}

impl RigConfig {
    /// The stages as the host's model of them would be the truth.
    pub fn stages(&self) -> Stages {
        if self.ideal_actuators {
            Stages::Ideal
        } else {
            Stages::Modelled(self.stage_dynamics)
        }
    }

    /// The same rig with another insect: the payload's insect part, the
    /// held pose and the tunnel move to the new model's reference.
    pub fn retarget(&mut self, model: &LocustModel) {
        let reference = Self::reference(model);
        self.payload = reference.payload;
        self.initial_pose = reference.initial_pose;
        self.tunnel_speed = reference.tunnel_speed;
    }
}

/// The ground truth of one sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigTruth {
    pub sequence: u64,
    /// Host-clock time of the sample since the start, s.
    pub time: f64,
    pub locust: LocustTruth,
    pub kinematics: PlatformKinematics,
    /// Relative flow the insect received: angle (rad) and speed (m/s).
    pub alpha: f64,
    pub speed: f64,
    /// What the balance felt, before conversion to counts.
    pub sensor_wrench: Wrench,
    pub platform_faults: PlatformFaults,
}

impl RigTruth {
    /// Sample `sample` of the simulated rig in process, as the loop takes
    /// it in: it is never lost, and its kinematics and flow are the rig's
    /// own truth.
    pub fn sample_input<'a>(&self, sample: u64, raw: &'a BalanceSample) -> SampleInput<'a> {
        SampleInput {
            sample,
            raw,
            sequence: self.sequence,
            host_receive_ns: 0,
            kinematics: self.kinematics,
            achieved: (self.alpha, self.speed),
            filled: false,
        }
    }
}

pub struct SimulatedRig {
    config: RigConfig,
    locust: SimulatedLocust,
    sensor: SimulatedSensor,
    platform: PlatformModel,
    faults: FaultState,
    dt: f64,
    sequence: u64,
    heartbeat: u32,
    /// The balance's own clock, ns: it ticks by the nominal period.
    device_time_ns: u64,
    /// True (host-clock) time since the start, s.
    time: f64,
}

impl SimulatedRig {
    pub fn new(model: &LocustModel, config: RigConfig) -> Self {
        let rate = f64::from(config.sample_rate_hz.max(1));
        let dt = 1.0 / (rate * (1.0 + config.clock_ppm * 1e-6));
        let platform = PlatformModel::new(
            &config.stages(),
            dt,
            config.initial_pose,
            config.tunnel_speed,
        );
        Self {
            locust: SimulatedLocust::new(model, config.locust.clone(), config.seed),
            sensor: SimulatedSensor::new(config.sensor.clone(), config.seed),
            faults: FaultState::new(&config.faults, rate, config.seed),
            platform,
            dt,
            sequence: 0,
            heartbeat: 0,
            device_time_ns: 0,
            time: 0.0,
            config,
        }
    }

    /// Where the balance's own clock reads zero, µs: a device served on
    /// this machine starts it from the host clock, so latencies can be
    /// measured end to end.
    pub fn set_device_clock_origin_us(&mut self, origin_us: u64) {
        self.device_time_ns = origin_us * 1000;
    }

    /// Changes the sample rate from the next sample on (the balance's
    /// `SetRate` command). Fault times given in seconds stay where the
    /// starting rate put them, in samples.
    pub fn set_sample_rate(&mut self, rate_hz: u32) {
        let rate = rate_hz.max(1);
        self.config.sample_rate_hz = rate;
        self.dt = 1.0 / (f64::from(rate) * (1.0 + self.config.clock_ppm * 1e-6));
    }

    pub fn sample_interval(&self) -> f64 {
        self.dt
    }

    pub fn sensor(&self) -> &SimulatedSensor {
        &self.sensor
    }

    pub fn faults(&self) -> &FaultState {
        &self.faults
    }

    pub fn faults_mut(&mut self) -> &mut FaultState {
        &mut self.faults
    }

    pub fn config(&self) -> &RigConfig {
        &self.config
    }

    /// Produces the next balance sample, the stages having moved toward
    /// `command` over the sample interval.
    pub fn step(&mut self, command: PlatformPose, tunnel_speed: f64) -> (BalanceSample, RigTruth) {
        let k = self.sequence;
        let sensor_faults = self.faults.begin_sample(k);
        let platform_faults = self.faults.platform_faults(k);
        if let Some(step) = sensor_faults.bias_jump {
            self.sensor.jump_bias(step);
        }
        // A faulted drive holds where it is.
        let command = if platform_faults.drive_fault.is_some() {
            PlatformPose {
                pitch: self.platform.pitch.position(),
                surge: self.platform.surge.position(),
                heave: self.platform.heave.position(),
            }
        } else {
            command
        };
        self.platform.pitch.disturbance = platform_faults.following_error[0];
        self.platform.surge.disturbance = platform_faults.following_error[1];
        self.platform.heave.disturbance = platform_faults.following_error[2];
        self.platform.step(self.dt, command, tunnel_speed);
        let kinematics = self.platform.kinematics();
        let (alpha, speed, q) = self.platform.relative_flow();
        let locust = self.locust.step(self.dt, alpha, speed, q);
        let p = &self.config.payload;
        let sensor_wrench = payload_sensor_wrench(
            p.mass,
            p.centre_of_mass,
            p.pitch_inertia,
            p.gravity,
            &kinematics,
        ) + body_to_sensor(&self.config.mount, &locust.forces);
        let (mut counts, mut status) = self.sensor.read(&sensor_wrench, self.dt);
        for channel in 0..6 {
            if sensor_faults.saturated_channels & (1 << channel) != 0 {
                counts[channel] = super::sensor::ADC_FULL_SCALE as i32;
                status = status.with_saturated(channel);
            }
        }
        if sensor_faults.adc_fault {
            status = status.with_adc_fault();
        }
        let device_time_us = self.device_time_ns / 1000;
        self.device_time_ns += 1_000_000_000 / u64::from(self.config.sample_rate_hz.max(1));
        let sample = BalanceSample {
            sequence: k as u32,
            device_time_us,
            counts,
            status,
        };
        let truth = RigTruth {
            sequence: k,
            time: self.time,
            locust,
            kinematics,
            alpha,
            speed,
            sensor_wrench,
            platform_faults,
        };
        self.sequence += 1;
        self.time += self.dt;
        (sample, truth)
    }

    /// Encodes `sample` into `out` with the stream faults in force;
    /// whether it went in intact.
    pub fn emit(&mut self, sample: &BalanceSample, out: &mut Vec<u8>) -> bool {
        self.faults.emit(u64::from(sample.sequence), sample, out)
    }

    /// What the platform reports about itself at the last sample stepped.
    pub fn platform_feedback(&self) -> PlatformFeedback {
        let axes = [
            &self.platform.pitch,
            &self.platform.surge,
            &self.platform.heave,
        ];
        let last = self.sequence.saturating_sub(1);
        PlatformFeedback {
            sequence: last as u32,
            device_time_us: last * 1_000_000 / u64::from(self.config.sample_rate_hz.max(1)),
            position: axes.map(|a| a.position() as f32),
            velocity: axes.map(|a| a.velocity() as f32),
            following_error: axes.map(|a| a.following_error() as f32),
        }
    }

    /// The platform's heartbeat at the last sample stepped, or `None`
    /// while a fault suppresses it.
    pub fn platform_heartbeat(&mut self) -> Option<PlatformHeartbeat> {
        let faults = self.faults.platform_faults(self.sequence.saturating_sub(1));
        if faults.heartbeat_lost {
            return None;
        }
        self.heartbeat = self.heartbeat.wrapping_add(1);
        Some(PlatformHeartbeat {
            counter: self.heartbeat,
            state: if faults.drive_fault.is_some() {
                DriveState::Fault
            } else {
                DriveState::Enabled
            },
            fault_code: faults.drive_fault.unwrap_or(0),
        })
    }

    /// The pitch stage's position (rad) and rate (rad/s) at the last
    /// sample stepped, following-error faults included.
    pub fn pitch_stage(&self) -> (f64, f64) {
        (
            self.platform.pitch.position(),
            self.platform.pitch.velocity(),
        )
    }

    pub fn tunnel_speed(&self) -> f64 {
        self.platform.tunnel.speed()
    }
}
