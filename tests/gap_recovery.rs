//! Link events mid-trial on realistic stages, sample for sample (issue 27,
//! item 2): a 3 ms stall, a 200 ms stall and a burst of corrupt frames
//! (p = 0.05 for 0.5 s) must cost the trial at most, never a jerk the
//! balance feels at full scale.
//!
//! The device is the simulated rig of rig-config/sim.toml on its own
//! clock, behind the platform firmware's latch (`firmware_proto::latch`,
//! the rule the wire spec states): each tick it takes the setpoints that
//! reached it by then, steps its stages under the one in force, and makes
//! that tick's balance sample, which the host receives 50 µs later, or at
//! the end of a stall, or never (a corrupt frame). The host is the real
//! link core. Time moves only when the test moves it. The truth held
//! against is the simulated balance's own saturation flags and the
//! stages' simulated motion.

use crate::common;

use std::cell::Cell;
use std::collections::VecDeque;
use std::rc::Rc;
use std::time::Duration;

use firmware_proto::latch::{SetpointLatch, StageSetpoint};
use tether_rig::balance::ReceivedSample;
use tether_rig::control::{
    Experiment, ExperimentInputs, ExperimentPlan, FirstTrial, Phase, PlatformCommand, TrialEnd,
    build_experiment, stage_setpoint,
};
use tether_rig::log::{LogHeader, LogOptions, LogWriter};
use tether_rig::platform::{Delivery, Platform, PlatformError, PlatformStatus};
use tether_rig::rig::Hardware;
use tether_rig::run::{LinkCore, LinkKind, LinkStop};
use tether_rig::simulated_rig::SimulatedRig;
use tether_rig::stages::PlatformPose;

const RATE: u32 = 10_000;
const LATCH: u32 = 20;
const PERIOD_NS: u64 = 100_000;
/// Where the device's tick 0 lies on the fake host clock.
const ORIGIN_NS: u64 = 1_000_000_000;
/// A sample's way from the balance to the host, and a setpoint's from the
/// host to the platform, when the link is well.
const SAMPLE_TRANSIT_NS: u64 = 50_000;
const SETPOINT_TRANSIT_NS: u64 = 100_000;
/// How often the host's driver polls while nothing comes.
const POLL_NS: u64 = 10_000_000;

/// The platform as the firmware keeps it: setpoints in flight to it, and
/// its latch. The host's commands go in through [`Platform`].
struct Firmware {
    latch: SetpointLatch<StageSetpoint>,
    in_flight: VecDeque<(u64, u32, StageSetpoint)>,
    now: Rc<Cell<u64>>,
    status: PlatformStatus,
}

impl Firmware {
    /// Latches what reached the platform by `at_ns`; the setpoint in force
    /// at `tick`.
    fn tick(&mut self, tick: u32, at_ns: u64) -> StageSetpoint {
        while let Some(&(arrives, sequence, setpoint)) = self.in_flight.front() {
            if arrives > at_ns {
                break;
            }
            self.in_flight.pop_front();
            let _ = self.latch.receive(sequence, setpoint);
        }
        *self.latch.tick(tick)
    }
}

impl Platform for Firmware {
    fn command(
        &mut self,
        sequence: u32,
        command: &PlatformCommand,
    ) -> Result<Delivery, PlatformError> {
        let now = self.now.get();
        self.in_flight
            .push_back((now + SETPOINT_TRANSIT_NS, sequence, stage_setpoint(command)));
        Ok(Delivery::Latched)
    }

    fn poll(&mut self) -> Result<&PlatformStatus, PlatformError> {
        Ok(&self.status)
    }

    /// The link kind here has no lifecycle, so the core sends none.
    fn control(&mut self, command: firmware_proto::PlatformCommand) -> Result<(), PlatformError> {
        panic!("a lifecycle command on a link without one: {command:?}")
    }
}

/// What a link event does to the balance's frames from its first tick on.
#[derive(Clone, Copy, Debug)]
enum LinkEvent {
    /// Nothing reaches the host for `ticks`; then everything made
    /// meanwhile comes at once.
    Stall { ticks: u64 },
    /// `count` such stalls, their onsets `every` ticks apart.
    Stalls { ticks: u64, every: u64, count: u64 },
    /// Each frame for `ticks` is corrupt, and rejected, with probability
    /// `probability` (a fixed pseudo-random sequence).
    CorruptFrames { ticks: u64, probability: f64 },
}

/// How a flight went, by the simulated rig's truth and the host's report.
#[derive(Debug)]
struct Flight {
    /// Ticks whose balance sample saturated a channel.
    saturated: Vec<u64>,
    /// The stages' largest pitch acceleration, rad/s², and the one whose
    /// inertial load alone fills the balance's range.
    peak_pitch_acceleration: f64,
    full_scale_pitch_acceleration: f64,
    /// The link event's first tick in each trial it struck.
    struck: Vec<u64>,
    /// Samples the host never received.
    lost: u64,
    trials: Vec<tether_rig::control::TrialSummary>,
    fault: Option<TrialEnd>,
    stop: Option<LinkStop>,
}

/// Flies rig-config/sim.toml's realistic rig (the insect flying from the
/// start, behind a 20-tick latch) as a free-running device for
/// `seconds`, `event` striking `into_trial` samples into every trial.
fn fly(event: LinkEvent, into_trial: u64, seconds: f64) -> Flight {
    let sim = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/rig-config/sim.toml"))
        .expect("rig-config/sim.toml");
    // Without the payload calibration, which needs the insect at rest: the
    // host takes the simulated balance's bias and payload as configured.
    let calibration = sim
        .find("[payload_calibration]")
        .expect("sim.toml calibrates");
    let calibration_end = calibration + sim[calibration..].find("\n\n").expect("a blank line");
    let sim = format!("{}{}", &sim[..calibration], &sim[calibration_end..]);
    let config_text = sim
        .replace(
            "rest_bouts_s = [[0.0, 8.0], [20.0, 22.0]]",
            "rest_bouts_s = []",
        )
        .replace(
            "[sim]\n",
            &format!("[sim]\nsetpoint_latency_samples = {LATCH}\n"),
        );
    assert!(config_text.contains("rest_bouts_s = []") && config_text.contains("latency_samples"));
    let inputs = ExperimentInputs {
        plan: ExperimentPlan {
            duration_s: Some(seconds),
            first_trial: Some(FirstTrial::OnSteadyFlight),
            ..ExperimentPlan::closed_loop(100, 2.0, 0.2)
        },
        config_text,
        config_name: "rig-config/sim.toml".into(),
        model_text: None,
        flight_model_text: None,
        protocol_text: None,
        playback_text: None,
    };
    let (mut experiment, setup) = build_experiment(&inputs).expect("the plan builds");
    assert_eq!(setup.sample_rate_hz, RATE);
    assert_eq!(setup.host.setpoint_latency_samples, LATCH);
    let Hardware::Simulated(rig_config) = &setup.hardware else {
        panic!("sim.toml is simulated");
    };
    let mut rig = SimulatedRig::new(&setup.model, (**rig_config).clone());
    let now = Rc::new(Cell::new(ORIGIN_NS));
    let trim = experiment.command();
    let mut firmware = Firmware {
        latch: SetpointLatch::new(
            LATCH,
            firmware_proto::latch::LineRule::platform(LATCH, RATE),
            stage_setpoint(&trim),
        ),
        in_flight: VecDeque::new(),
        now: now.clone(),
        status: PlatformStatus::default(),
    };
    let dir = common::TempDir::new("gap-recovery");
    let header = LogHeader {
        sample_rate_hz: RATE,
        ..LogHeader::default()
    };
    let (writer, mut sink) = LogWriter::start(
        &dir.path().join("gap.mcap"),
        header,
        LogOptions::default(),
        None,
    )
    .expect("the log opens");
    let kind = LinkKind {
        lockstep: false,
        stream_watchdog: Duration::from_millis(500),
        drops_late: true,
        on_sample_clock: true,
        lifecycle: false,
        feedback_tolerance_rad: tether_rig::run::link::DEFAULT_FEEDBACK_TOLERANCE_RAD,
    };
    let mut core = LinkCore::start(&mut experiment, &setup, kind, None, &mut sink, now.get());
    let full_scale_pitch_acceleration = setup
        .host
        .payload
        .pitch_acceleration_at_full_scale(&setup.host.balance_full_scale);
    let mut flight = Flight {
        saturated: Vec::new(),
        peak_pitch_acceleration: 0.0,
        full_scale_pitch_acceleration,
        struck: Vec::new(),
        lost: 0,
        trials: Vec::new(),
        fault: None,
        stop: None,
    };
    // Frames on their way to the host: (arrival, sample).
    let mut to_host: VecDeque<ReceivedSample> = VecDeque::new();
    let mut striking: Option<(u64, LinkEvent)> = None;
    let mut struck_trial = None;
    let mut noise = 0x2545_f491_4f6c_dd1d_u64;
    let mut last_poll = ORIGIN_NS;
    let mut batch = Vec::new();
    let ticks = (seconds * f64::from(RATE)) as u64;
    'flight: for tick in 0..ticks {
        let tick_ns = ORIGIN_NS + tick * PERIOD_NS;
        // The host: every frame that reached it by this tick, as one
        // batch, or a poll that found none.
        batch.clear();
        while to_host
            .front()
            .is_some_and(|s| s.host_receive_ns <= tick_ns)
        {
            batch.push(to_host.pop_front().unwrap());
        }
        if let Some(last) = batch.last() {
            now.set(last.host_receive_ns);
            last_poll = now.get();
            let step = core
                .on_batch(&mut experiment, &batch, &mut firmware, &mut sink, &|| {
                    now.get()
                })
                .expect("the firmware takes every command");
            if step.stop.is_some() {
                flight.stop = step.stop;
                break 'flight;
            }
        } else if tick_ns >= last_poll + POLL_NS {
            now.set(tick_ns);
            last_poll = tick_ns;
            if let Some(stop) = core.on_silence(&mut experiment, &mut sink, tick_ns, 0) {
                flight.stop = Some(stop);
                break 'flight;
            }
        }

        // The link event, once a trial has run `into_trial` samples.
        if let Experiment::ClosedLoop(closed) = &experiment
            && let Phase::Running { trial, since } = closed.session.phase()
            && core.samples() >= since + into_trial
            && struck_trial != Some(trial)
            && striking.is_none()
        {
            struck_trial = Some(trial);
            striking = Some((tick, event));
            flight.struck.push(tick);
        }
        // The device: this tick's setpoint, the stages under it, and the
        // balance's sample.
        let setpoint = firmware.tick(tick as u32, tick_ns);
        let pose = PlatformPose {
            pitch: f64::from(setpoint.position[0]),
            surge: f64::from(setpoint.position[1]),
            heave: f64::from(setpoint.position[2]),
        };
        let (mut sample, truth) = rig.step(pose, f64::from(setpoint.tunnel_m_per_s));
        sample.sequence = tick as u32;

        if sample.status.any_saturated() {
            flight.saturated.push(tick);
        }
        flight.peak_pitch_acceleration = flight
            .peak_pitch_acceleration
            .max(truth.kinematics.pitch_acceleration.abs());
        let mut arrival = tick_ns + SAMPLE_TRANSIT_NS;
        match striking {
            Some((from, LinkEvent::Stall { ticks })) if tick < from + ticks => {
                arrival = ORIGIN_NS + (from + ticks) * PERIOD_NS + SAMPLE_TRANSIT_NS;
            }
            Some((
                from,
                LinkEvent::Stalls {
                    ticks,
                    every,
                    count,
                },
            )) if tick < from + every * count => {
                let onset = from + (tick - from) / every * every;
                if tick < onset + ticks {
                    arrival = ORIGIN_NS + (onset + ticks) * PERIOD_NS + SAMPLE_TRANSIT_NS;
                }
            }
            Some((from, LinkEvent::CorruptFrames { ticks, probability }))
                if tick < from + ticks =>
            {
                // xorshift64: the same burst every run.
                noise ^= noise << 13;
                noise ^= noise >> 7;
                noise ^= noise << 17;
                if (noise >> 11) as f64 / (1u64 << 53) as f64 <= probability {
                    flight.lost += 1;
                    continue;
                }
            }
            Some(_) => striking = None,
            None => {}
        }
        to_host.push_back(ReceivedSample {
            sample,
            host_receive_ns: arrival,
        });
    }
    if let Experiment::ClosedLoop(closed) = &experiment {
        flight.trials = closed.session.trials.clone();
        flight.fault = closed.session.fault_cause();
    }
    let report = writer.finish(sink);
    assert_eq!(report.error, None);
    flight
}

/// No sample saturated, every trial ended by the flight or by the link
/// event, and no fault: the event cost a trial at most.
fn assert_recovered(flight: &Flight, event: &str) {
    assert!(
        flight.struck.len() >= 2,
        "{event} struck {} trials: {flight:#?}",
        flight.struck.len()
    );
    assert_eq!(flight.saturated, Vec::<u64>::new(), "{event}: {flight:#?}");
    assert_eq!(flight.fault, None, "{event}: {flight:#?}");
    assert_eq!(flight.stop, None, "{event}: {flight:#?}");
    for trial in &flight.trials {
        assert!(
            matches!(
                trial.end,
                TrialEnd::LeftEnvelope | TrialEnd::TimeLimit | TrialEnd::LinkGap
            ),
            "{event}: {trial:?}"
        );
    }
    println!(
        "{event}: {} trials ({} ended by the link), struck at {:?}, {} frames lost; stage pitch acceleration peak {:.0} rad/s² ({:.0} % of the balance's range)",
        flight.trials.len(),
        flight
            .trials
            .iter()
            .filter(|t| t.end == TrialEnd::LinkGap)
            .count(),
        flight.struck,
        flight.lost,
        flight.peak_pitch_acceleration,
        100.0 * flight.peak_pitch_acceleration / flight.full_scale_pitch_acceleration
    );
}

#[test]
fn a_3_ms_stall_mid_trial_costs_at_most_the_trial_and_no_jerk() {
    let flight = fly(LinkEvent::Stall { ticks: 30 }, 600, 6.0);
    assert_recovered(&flight, "3 ms stall");
}

#[test]
fn a_200_ms_stall_mid_trial_costs_at_most_the_trial_and_no_jerk() {
    let flight = fly(LinkEvent::Stall { ticks: 2000 }, 600, 6.0);
    assert_recovered(&flight, "200 ms stall");
    assert!(
        flight.trials.iter().any(|t| t.end == TrialEnd::LinkGap),
        "a 200 ms stall outlasts the latch's 20 ticks: {flight:#?}"
    );
}

#[test]
fn a_burst_of_corrupt_frames_mid_trial_costs_at_most_the_trial_and_no_jerk() {
    let flight = fly(
        LinkEvent::CorruptFrames {
            ticks: 5000,
            probability: 0.05,
        },
        300,
        4.0,
    );
    assert!(flight.lost > 0);
    assert_recovered(&flight, "corrupt frames p = 0.05 for 0.5 s");
}

/// The same flight with no link event, for the peaks above: what the
/// stages' pitch acceleration reaches in trials alone.
#[test]
fn without_a_link_event_no_sample_saturates_either() {
    let flight = fly(LinkEvent::Stall { ticks: 0 }, 600, 6.0);
    assert_eq!(flight.saturated, Vec::<u64>::new(), "{flight:#?}");
    assert_eq!(flight.fault, None, "{flight:#?}");
    assert!(flight.trials.iter().all(|t| t.end != TrialEnd::LinkGap));
    println!(
        "no link event: {} trials; stage pitch acceleration peak {:.0} rad/s² ({:.0} % of the balance's range)",
        flight.trials.len(),
        flight.peak_pitch_acceleration,
        100.0 * flight.peak_pitch_acceleration / flight.full_scale_pitch_acceleration
    );
}

/// A stall that outlasts the latch's line, wherever in the wing beat and
/// the trial it strikes: 4.5 ms (the platform is braking when the link
/// comes back) and 13 ms (it is at rest), at 21 onsets 7.3 ms apart. Each
/// flight must end its trial as LINK GAP and never saturate the balance.
/// (Under the version-2 latch, which held the stages where the line
/// ended, 3 of the 21 4.5 ms stalls saturated it, at up to 104 % of its
/// range.)
#[test]
fn a_stall_past_the_line_never_saturates_wherever_it_strikes() {
    let mut worst: f64 = 0.0;
    for ticks in [45u64, 130] {
        for into_trial in (20..1500).step_by(73) {
            let flight = fly(LinkEvent::Stall { ticks }, into_trial, 3.0);
            let event = format!("{ticks}-tick stall {into_trial} samples into the trial");
            assert!(!flight.struck.is_empty(), "{event}: {flight:#?}");
            assert_eq!(flight.saturated, Vec::<u64>::new(), "{event}: {flight:#?}");
            assert_eq!(flight.fault, None, "{event}: {flight:#?}");
            assert_eq!(flight.stop, None, "{event}: {flight:#?}");
            assert_eq!(
                flight.trials[0].end,
                TrialEnd::LinkGap,
                "{event}: {flight:#?}"
            );
            worst =
                worst.max(flight.peak_pitch_acceleration / flight.full_scale_pitch_acceleration);
        }
    }
    println!(
        "42 stalls past the line: stage pitch acceleration peak {:.0} % of the balance's range",
        100.0 * worst
    );
}

/// Stalls the latch rides out along its line, twenty in a row 9.7 ms
/// apart (a loaded machine's pattern), wherever in the trial they begin:
/// 2.6 ms and 3.4 ms of silence, which leave the platform 6 and 14 ticks
/// on its line. After each, the setpoints go on from the line and fade
/// onto the plan, so the balance never saturates and the stages' pitch
/// acceleration stays within 80 % of what fills its range. (Sent whole,
/// the plan's next setpoint stepped the stages back onto it at once: the
/// 3.4 ms stalls reached 94 % of full scale.)
#[test]
fn repeated_stalls_inside_the_line_fade_back_onto_the_plan_without_a_jerk() {
    let mut worst: f64 = 0.0;
    for ticks in [26u64, 34] {
        for into_trial in (20..1500).step_by(61) {
            let flight = fly(
                LinkEvent::Stalls {
                    ticks,
                    every: 97,
                    count: 20,
                },
                into_trial,
                3.0,
            );
            let event = format!("20 {ticks}-tick stalls from {into_trial} samples into the trial");
            assert!(!flight.struck.is_empty(), "{event}: {flight:#?}");
            assert_eq!(flight.saturated, Vec::<u64>::new(), "{event}: {flight:#?}");
            assert_eq!(flight.fault, None, "{event}: {flight:#?}");
            assert!(
                flight.trials.iter().all(|t| t.end != TrialEnd::LinkGap),
                "{event}: the latch rode every stall out: {flight:#?}"
            );
            let peak = flight.peak_pitch_acceleration / flight.full_scale_pitch_acceleration;
            assert!(
                peak < 0.8,
                "{event}: peak {:.0} % of full scale",
                100.0 * peak
            );
            worst = worst.max(peak);
        }
    }
    println!(
        "50 runs of 20 stalls inside the line: stage pitch acceleration peak {:.0} % of the balance's range",
        100.0 * worst
    );
}
