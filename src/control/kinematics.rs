//! The stage's motion as the loop can know it without feedback: what the
//! stages do with the commands they were sent. The ideal estimate mirrors
//! the ideal stage exactly (same finite differences, same f32 commands),
//! so with ideal actuators compensation is exact.

use firmware_proto::latch::{Extrapolate, LineRule, StageSetpoint, continue_line};
use nalgebra::Vector3;

use super::PlatformCommand;
use crate::compensation::PlatformKinematics;
use crate::stages::{PlatformModel, PlatformPose, ServoConfig, Stages};

#[derive(Clone, Copy, Debug)]
pub struct IdealStageEstimate {
    dt: f64,
    position: f64,
    velocity: f64,
    acceleration: f64,
}

impl IdealStageEstimate {
    pub fn new(dt: f64, initial_pitch: f64) -> Self {
        Self {
            dt,
            position: initial_pitch,
            velocity: 0.0,
            acceleration: 0.0,
        }
    }

    /// The stage's state at the next sample, the pitch command in force
    /// for it being `pitch`.
    pub fn apply(&mut self, pitch: f64) -> PlatformKinematics {
        let velocity = (pitch - self.position) / self.dt;
        self.acceleration = (velocity - self.velocity) / self.dt;
        self.velocity = velocity;
        self.position = pitch;
        PlatformKinematics {
            pitch: self.position,
            pitch_rate: self.velocity,
            pitch_acceleration: self.acceleration,
            linear_acceleration: Vector3::zeros(),
        }
    }
}

/// The stage's motion for compensation and the flow the insect got, as
/// the loop can know them from the commands it sent: the ideal stage's,
/// or a model of the configured stages run on those commands (the same
/// servo and fan models the simulated rig runs). Exact in lockstep with a
/// model that is the plant; a real rig's would be corrected by the
/// platform's feedback, which is not done yet.
pub enum StageEstimate {
    Ideal(IdealStageEstimate),
    Modelled {
        platform: Box<PlatformModel>,
        dt: f64,
    },
}

impl StageEstimate {
    /// `drive`: the pitch stage's model when it is a servo drive's (the
    /// cueing's, whose delay is the drive's latch, modelled apart by the
    /// host's latch); its position loop then replaces the configured
    /// pitch stage.
    pub fn new(
        stages: &Stages,
        drive: Option<&crate::cueing::StageModel>,
        dt: f64,
        pose: PlatformPose,
        tunnel_speed: f64,
    ) -> Self {
        let Stages::Modelled(dynamics) = stages else {
            return Self::Ideal(IdealStageEstimate::new(dt, pose.pitch));
        };
        let mut dynamics = *dynamics;
        if let Some(m) = drive {
            dynamics.pitch = ServoConfig {
                bandwidth_hz: m.bandwidth_hz,
                damping: m.damping,
                delay_s: 0.0,
                position_min: m.position_min,
                position_max: m.position_max,
                rate_limit: f64::INFINITY,
                acceleration_limit: m.acceleration_limit,
                update_rate_hz: 1.0 / m.update_period_s,
            };
        }
        Self::Modelled {
            platform: Box::new(PlatformModel::modelled(&dynamics, dt, pose, tunnel_speed)),
            dt,
        }
    }

    /// The stages' state at the next sample under the command in force for
    /// it (as sent, in f32), and the flow they give: angle (rad), speed
    /// (m/s).
    pub fn apply(&mut self, position: [f32; 3], tunnel: f32) -> (PlatformKinematics, (f64, f64)) {
        match self {
            Self::Ideal(ideal) => (
                ideal.apply(f64::from(position[0])),
                (f64::from(position[0]), f64::from(tunnel)),
            ),
            Self::Modelled { platform, dt } => {
                platform.step(
                    *dt,
                    PlatformPose::from_setpoint(position),
                    f64::from(tunnel),
                );
                let (alpha, speed, _) = platform.relative_flow();
                (platform.kinematics(), (alpha, speed))
            }
        }
    }
}

/// The platform's setpoint latch as the host models it: the setpoint
/// computed from sample q drives the stages from sample q + `latency` on
/// (1 in lockstep; a firmware setting on a free-running rig, whose
/// platform shares the balance's sample clock), and a sample whose
/// setpoint never went out (it would have come late) sees the latch's own
/// continuation. The rule is `firmware_proto::latch`'s, the platform's
/// own, so the estimate knows which command each sample was made under.
pub struct SetpointLatch<S: Extrapolate> {
    latch: Box<firmware_proto::latch::SetpointLatch<S>>,
}

impl<S: Extrapolate> SetpointLatch<S> {
    /// `rule`: how the platform continues a tick without a setpoint of its
    /// own.
    pub fn new(latency: u32, rule: LineRule, initial: S) -> Self {
        Self {
            latch: Box::new(firmware_proto::latch::SetpointLatch::new(
                latency, rule, initial,
            )),
        }
    }

    /// The latch of a platform that speaks `firmware-proto` on a
    /// `sample_rate_hz` clock, whose rule this is.
    pub fn for_platform(latency: u32, sample_rate_hz: u32, initial: S) -> Self {
        Self::new(
            latency,
            LineRule::platform(latency, sample_rate_hz),
            initial,
        )
    }

    /// A setpoint computed from sample `sequence` went out. The host sends
    /// after the sample's own tick, so its model always latches it.
    pub fn sent(&mut self, sequence: u64, setpoint: S) {
        let _ = self.latch.receive(sequence as u32, setpoint);
    }

    /// A setpoint the platform put in force from tick `tick` on, whatever
    /// sample it was computed from (a CiA 402 drive's SYNC).
    pub fn applied_from(&mut self, tick: u64, setpoint: S) {
        let from = tick.saturating_sub(u64::from(self.latch.latency()));
        let _ = self.latch.receive(from as u32, setpoint);
    }

    /// What the stages were under when sample `sequence` was made.
    pub fn in_force_at(&mut self, sequence: u64) -> &S {
        self.latch.tick(sequence as u32)
    }
}

/// The controller's command continues along a line as the platform's
/// setpoint does: the stages' pose is extrapolated; the tunnel and the
/// horizon hold.
impl Extrapolate for PlatformCommand {
    fn extrapolate(previous: &Self, last: &Self, numerator: u64, denominator: u64) -> Self {
        let along = |p: f64, l: f64| f64::extrapolate(&p, &l, numerator, denominator);
        Self {
            pose: PlatformPose {
                pitch: along(previous.pose.pitch, last.pose.pitch),
                surge: along(previous.pose.surge, last.pose.surge),
                heave: along(previous.pose.heave, last.pose.heave),
            },
            ..*last
        }
    }
}

/// The setpoint as it went over the wire, which is what the platform's
/// latch holds.
pub fn stage_setpoint(command: &PlatformCommand) -> StageSetpoint {
    let p = command.pose;
    StageSetpoint {
        position: [p.pitch as f32, p.surge as f32, p.heave as f32],
        tunnel_m_per_s: command.tunnel_speed as f32,
    }
}

/// Keeps what the platform latches continuous when the host could not
/// send every setpoint. After ticks the host withheld (their setpoints
/// would have come late), the platform stands where its latch's rule put
/// it, continued along the line and then braked to rest, while the plan
/// has moved on; sent whole, the next setpoint would jump the stages
/// there, and the inertial answer of the payload to that jump can clip
/// the balance.
/// - After a gap the latch rode out along its line, the setpoints go on
///   from the line and fade onto the plan over [`FADE_S`]: the offset
///   from the plan shrinks from all of it to none with zero slope at both
///   ends (the plan's own steps pass through unchanged).
/// - After a gap longer than the line, until it has caught up, each
///   setpoint is the plan reached at a bounded acceleration from where
///   and how fast the latch left the stages.
///
/// A plan the platform followed tick by tick goes out unchanged. (Bridging
/// every short gap at the bounded acceleration filtered the cueing's lead
/// out of the commands for whole trials, and the stages fell behind the
/// flight; a fade that also carried the line's speed over took it from a
/// single tick's step, which the commands' sample-to-sample noise
/// dominates, and made things worse.)
#[derive(Clone, Debug)]
pub struct SetpointBridge {
    line_rule: LineRule,
    /// Per axis (pitch, surge, heave): the largest change of the
    /// setpoint's step from one tick to the next.
    step_change_limit: [f64; 3],
    axes: [BridgedAxis; 3],
    /// The tick of the last setpoint sent, and of the one before it.
    last_tick: u64,
    previous_tick: Option<u64>,
    /// The first tick of a fade back onto the plan under way, and the
    /// fade's length in ticks.
    fade_from: Option<u64>,
    fade_ticks: u64,
    bridged: u64,
    gaps_beyond_extrapolation: u64,
}

#[derive(Clone, Copy, Debug)]
struct BridgedAxis {
    /// The last setpoint sent and the one before it: the latch's line.
    sent: f64,
    sent_before: f64,
    /// The setpoint's step into the last tick sent (per tick).
    step: f64,
    /// The plan for the last tick seen, sent or not.
    planned: f64,
    /// Whether the sent setpoints have left the plan.
    bridging: bool,
    /// After a short gap: how far the setpoint at the fade's first tick
    /// stood from the plan.
    fade_offset: f64,
}

/// How long the setpoints take to rejoin the plan after a gap the latch
/// rode out along its line, s: an order longer than the stages' own
/// response (1.6 ms for the reference pitch stage), so that what the plan
/// curved away meanwhile is taken up at a fraction of the acceleration a
/// step back onto it would ask of them.
pub const FADE_S: f64 = 0.02;

/// The share of a fade's offset left after `x` of its length: 1 at its
/// start and 0 at its end, with zero slope at both, so the setpoints
/// leave the line without a step and join the plan without a kink.
fn fade_weight(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    1.0 - x * x * (3.0 - 2.0 * x)
}

impl SetpointBridge {
    /// `acceleration_limits`: pitch (rad/s²), surge and heave (m/s²), the
    /// most a setpoint's own acceleration may be while it catches up;
    /// `dt` the tick; the platform's latch rests at `initial` before the
    /// first setpoint and continues a missed tick by `line_rule`.
    pub fn new(
        initial: &PlatformCommand,
        acceleration_limits: [f64; 3],
        dt: f64,
        line_rule: LineRule,
    ) -> Self {
        let p = initial.pose;
        let axis = |x: f64| BridgedAxis {
            sent: x,
            sent_before: x,
            step: 0.0,
            planned: x,
            bridging: false,
            fade_offset: 0.0,
        };
        Self {
            fade_from: None,
            fade_ticks: (FADE_S / dt).round().max(1.0) as u64,
            line_rule,
            step_change_limit: acceleration_limits.map(|a| a * dt * dt),
            axes: [axis(p.pitch), axis(p.surge), axis(p.heave)],
            last_tick: 0,
            previous_tick: None,
            bridged: 0,
            gaps_beyond_extrapolation: 0,
        }
    }

    /// Gaps in what was sent longer than the latch continues the line
    /// through: each left the stages standing while the plan moved on.
    pub fn gaps_beyond_extrapolation(&self) -> u64 {
        self.gaps_beyond_extrapolation
    }

    /// How the platform's latch continues a tick without a setpoint.
    pub fn line_rule(&self) -> LineRule {
        self.line_rule
    }

    /// The tick the last setpoint sent was due at (0 before any).
    pub fn last_due(&self) -> u64 {
        self.last_tick
    }

    /// Setpoints that went out changed from the plan.
    pub fn bridged(&self) -> u64 {
        self.bridged
    }

    /// The plan for tick `due` will not be sent.
    pub fn withheld(&mut self, planned: &PlatformCommand) {
        for (axis, x) in self.axes.iter_mut().zip(pose_of(planned)) {
            axis.planned = x;
        }
    }

    /// `command` went out for tick `due` without the bridge (the slow
    /// move to trim before the loop flies): the latch's line now runs
    /// through it.
    pub fn sent_directly(&mut self, due: u64, command: &PlatformCommand) {
        for (axis, x) in self.axes.iter_mut().zip(pose_of(command)) {
            axis.step = x - axis.sent;
            axis.sent_before = axis.sent;
            axis.sent = x;
            axis.planned = x;
            axis.bridging = false;
        }
        self.previous_tick = Some(self.last_tick);
        self.last_tick = due;
    }

    /// What to send for tick `due` (later than any sent before), planned
    /// as `planned`.
    pub fn send(&mut self, due: u64, planned: &PlatformCommand) -> PlatformCommand {
        // Before the first setpoint nothing was missed.
        let missed = if self.previous_tick.is_some() {
            due.saturating_sub(self.last_tick + 1)
        } else {
            0
        };
        // The latch's line through the last two setpoints sent, `apart`
        // ticks apart (the platform's own rule).
        let ticks = |n: u64| u32::try_from(n).unwrap_or(u32::MAX);
        let apart = ticks(
            self.previous_tick
                .map_or(1, |t| self.last_tick.saturating_sub(t)),
        );
        let beyond_line = missed > u64::from(self.line_rule.extrapolation_ticks);
        self.gaps_beyond_extrapolation += u64::from(beyond_line);
        // A gap the latch rode out along its line starts a fade back onto
        // the plan; one past the line ends any fade, for the bridge.
        let fade_starts = missed > 0 && !beyond_line;
        if fade_starts {
            self.fade_from = Some(due);
        } else if beyond_line {
            self.fade_from = None;
        }
        let fade_share = self.fade_from.map(|from| {
            let j = due.saturating_sub(from);
            fade_weight(j as f64 / self.fade_ticks as f64)
        });
        if fade_share.is_some_and(|weight| weight == 0.0) {
            self.fade_from = None;
        }
        let mut out = [0.0; 3];
        let mut changed = false;
        for ((axis, wanted), (limit, sent)) in self
            .axes
            .iter_mut()
            .zip(pose_of(planned))
            .zip(self.step_change_limit.iter().zip(out.iter_mut()))
        {
            let (position, step) = if missed == 0 {
                (axis.sent, axis.step)
            } else {
                let line = |since| {
                    continue_line(&axis.sent_before, &axis.sent, apart, since, self.line_rule)
                };
                // Along the line or braking it, the stages step by the
                // line's last step; at rest, by none.
                let position = line(ticks(missed));
                (position, position - line(ticks(missed) - 1))
            };
            // Past the line, the plan has left the braked stages behind:
            // the bridge catches it at a bounded acceleration. Within the
            // line, the plan curved away from it meanwhile: the setpoints
            // go on from where the line would put them and fade onto the
            // plan.
            axis.bridging |= beyond_line;
            if fade_starts && !axis.bridging {
                axis.fade_offset = position + step - wanted;
            }
            let value = if axis.bridging {
                let reached = approach(position, step, wanted, wanted - axis.planned, *limit);
                if reached == wanted {
                    axis.bridging = false;
                } else {
                    changed = true;
                }
                reached
            } else if let Some(weight) = fade_share {
                let value = wanted + axis.fade_offset * weight;
                changed |= !on_plan(value, wanted);
                value
            } else {
                wanted
            };
            axis.step = value - position;
            axis.sent_before = axis.sent;
            axis.sent = value;
            axis.planned = wanted;
            *sent = value;
        }
        self.previous_tick = Some(self.last_tick);
        self.last_tick = due;
        self.bridged += u64::from(changed);
        PlatformCommand {
            pose: PlatformPose {
                pitch: out[0],
                surge: out[1],
                heave: out[2],
            },
            ..*planned
        }
    }
}

fn pose_of(command: &PlatformCommand) -> [f64; 3] {
    let p = command.pose;
    [p.pitch, p.surge, p.heave]
}

/// One tick of a setpoint at `position`, having stepped by `step`, toward
/// a plan now at `wanted` that itself stepped by `planned_step`: the
/// step changes by `limit` at most, and the lag closes no faster than it
/// can be braked out at that limit, so the setpoint lands on the plan
/// (exactly, when within reach) instead of swinging past it.
fn approach(position: f64, step: f64, wanted: f64, planned_step: f64, limit: f64) -> f64 {
    let lag = (wanted - planned_step) - position;
    // The largest relative step from which steps shrinking by `limit` a
    // tick still stop within the lag: n + (n − a) + (n − 2a) + … ≤ lag.
    let brakeable = limit * ((2.0 * lag.abs() / limit + 0.25).sqrt() - 0.5);
    let closing = lag.signum() * lag.abs().min(brakeable);
    let next_step = step + (planned_step + closing - step).clamp(-limit, limit);
    let reached = position + next_step;
    if on_plan(reached, wanted) {
        wanted
    } else {
        reached
    }
}

/// Whether a setpoint is the plan but for rounding.
fn on_plan(value: f64, wanted: f64) -> bool {
    (value - wanted).abs() <= 1e-12 * wanted.abs().max(1.0)
}

/// The host's model of the stages against what the platform reports of
/// them: the pitch the model gave each sample, looked up when the
/// platform's feedback for that sample comes. Where the model is the
/// plant and every setpoint took effect as modelled, they agree to the
/// wire's f32; a setpoint the platform dropped that the host counted in
/// force shows here, and compensation was wrong by the difference.
#[derive(Clone, Debug)]
pub struct ModelAgainstFeedback {
    modelled: Vec<Option<(u64, f64)>>,
    /// Reports for samples the loop has not modelled yet (a drive's
    /// feedback placed on a sample the host has not received).
    reported: Vec<Option<(u64, f64)>>,
    report: DivergenceReport,
    latest: Option<Compared>,
}

/// One frame of feedback held against the model: the pitch each gave
/// sample `sequence`, rad.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Compared {
    pub sequence: u64,
    pub modelled: f64,
    pub reported: f64,
}

impl Compared {
    /// |reported − modelled|, rad (not a number if either is not).
    pub fn difference(&self) -> f64 {
        (self.reported - self.modelled).abs()
    }

    /// Whether the platform stood off the model by more than
    /// [`MODEL_DIVERGENCE_RAD`], or a position was not a number: a
    /// setpoint the model counted in force did not take effect.
    pub fn off_model(&self) -> bool {
        let difference = self.difference();
        difference > MODEL_DIVERGENCE_RAD || difference.is_nan()
    }
}

/// Samples the model's pitch is kept for: the feedback for a sample comes
/// within a few milliseconds of it.
const MODELLED_KEPT: usize = 4096;

/// A difference beyond the f32 the position crosses the wire in, rad.
pub const MODEL_DIVERGENCE_RAD: f64 = 1e-5;

/// What a run's comparison found.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DivergenceReport {
    pub compared: u64,
    /// The largest difference (rad) and the sample sequence it was at.
    pub worst: (f64, u64),
    /// Frames beyond [`MODEL_DIVERGENCE_RAD`], and the first of them.
    pub over: u64,
    pub first_over: Option<u64>,
}

impl Default for ModelAgainstFeedback {
    fn default() -> Self {
        Self {
            modelled: vec![None; MODELLED_KEPT],
            reported: vec![None; MODELLED_KEPT],
            report: DivergenceReport::default(),
            latest: None,
        }
    }
}

impl ModelAgainstFeedback {
    /// The model's pitch for sample `sequence`.
    pub fn modelled(&mut self, sequence: u64, pitch: f64) {
        let slot = sequence as usize % MODELLED_KEPT;
        self.modelled[slot] = Some((sequence, pitch));
        if let Some((at, reported)) = self.reported[slot].take()
            && at == sequence
        {
            self.compare(sequence, pitch, reported);
        }
    }

    /// The platform reported `pitch` at sample `sequence`.
    pub fn reported(&mut self, sequence: u64, pitch: f64) {
        let slot = sequence as usize % MODELLED_KEPT;
        match self.modelled[slot] {
            Some((at, modelled)) if at == sequence => self.compare(sequence, modelled, pitch),
            _ => self.reported[slot] = Some((sequence, pitch)),
        }
    }

    fn compare(&mut self, sequence: u64, modelled: f64, reported: f64) {
        let compared = Compared {
            sequence,
            modelled,
            reported,
        };
        self.latest = Some(compared);
        let difference = compared.difference();
        let r = &mut self.report;
        r.compared += 1;
        if difference > r.worst.0 || difference.is_nan() {
            r.worst = (difference, sequence);
        }
        if compared.off_model() {
            r.over += 1;
            r.first_over.get_or_insert(sequence);
        }
    }

    /// The last frame compared, so a caller can act at the sample it was
    /// found at.
    pub fn latest(&self) -> Option<Compared> {
        self.latest
    }

    pub fn report(&self) -> DivergenceReport {
        self.report
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pitch(p: f64) -> PlatformCommand {
        PlatformCommand {
            pose: PlatformPose {
                pitch: p,
                surge: 0.0,
                heave: 0.0,
            },
            tunnel_speed: 3.0,
            horizon_theta: 0.0,
        }
    }

    /// A 20 Hz, 0.1 rad swing about 0.2 rad at tick `k`: 12.6 rad/s at its
    /// fastest (ticks 0, 250, …), 1600 rad/s² at its peaks (125, 375, …).
    fn wing_beat(k: u64) -> PlatformCommand {
        pitch(0.2 + 0.1 * (k as f64 * 2.0 * std::f64::consts::PI * 20.0 * DT).sin())
    }

    /// The largest change of step from one tick to the next.
    fn largest_change_of_step(positions: &[f64]) -> f64 {
        positions
            .windows(3)
            .map(|w| (w[2] - 2.0 * w[1] + w[0]).abs())
            .fold(0.0, f64::max)
    }

    /// `ticks` samples through `bridge` into the platform's `latch`, each
    /// setpoint for `latency` ticks after its sample, the plan `plan`, and
    /// none sent for the samples in `gap`. `on_sent(sample, due, sent,
    /// planned)` sees each that went out. Returns the pitch the latch had
    /// in force at each tick.
    fn fly_through_gap(
        bridge: &mut SetpointBridge,
        latch: &mut SetpointLatch<PlatformCommand>,
        latency: u32,
        plan: impl Fn(u64) -> PlatformCommand,
        (gap, ticks): (std::ops::Range<u64>, u64),
        mut on_sent: impl FnMut(u64, u64, PlatformCommand, PlatformCommand),
    ) -> Vec<f64> {
        let mut in_force = Vec::new();
        for q in 0..ticks {
            in_force.push(latch.in_force_at(q).pose.pitch);
            let due = q + u64::from(latency);
            let planned = plan(due);
            if gap.contains(&q) {
                bridge.withheld(&planned);
                continue;
            }
            let sent = bridge.send(due, &planned);
            latch.sent(q, sent);
            on_sent(q, due, sent, planned);
        }
        in_force
    }

    #[test]
    fn a_setpoint_takes_effect_latency_samples_after_its_sample() {
        let mut latch = SetpointLatch::new(3, LineRule::hold_after(0), pitch(0.0));
        latch.sent(10, pitch(1.0));
        latch.sent(11, pitch(2.0));
        assert_eq!(latch.in_force_at(12).pose.pitch, 0.0);
        assert_eq!(latch.in_force_at(13).pose.pitch, 1.0);
        assert_eq!(latch.in_force_at(14).pose.pitch, 2.0);
        // Commands that never went out: the last holds (no
        // extrapolation here), and the next is in force from its own tick.
        latch.sent(20, pitch(3.0));
        assert_eq!(latch.in_force_at(22).pose.pitch, 2.0);
        assert_eq!(latch.in_force_at(40).pose.pitch, 3.0);
    }

    #[test]
    fn in_lockstep_the_command_from_the_last_sample_is_in_force() {
        let mut latch = SetpointLatch::new(1, LineRule::hold_after(0), pitch(0.0));
        for k in 0..5 {
            assert_eq!(latch.in_force_at(k).pose.pitch, k as f64);
            latch.sent(k, pitch(k as f64 + 1.0));
        }
    }

    /// Where the controller's commands stop, the model continues them along
    /// the line through the last two, for as many ticks as the platform
    /// does, in the commands' own precision.
    #[test]
    fn commands_that_never_went_out_continue_the_line_then_hold() {
        let mut latch = SetpointLatch::new(2, LineRule::hold_after(2), pitch(0.0));
        for k in 0..4 {
            latch.in_force_at(k);
            latch.sent(k, pitch(0.1 * k as f64));
        }
        assert_eq!(latch.in_force_at(5).pose.pitch, 0.1 * 3.0);
        let line: Vec<f64> = (6..9).map(|k| latch.in_force_at(k).pose.pitch).collect();
        let (last, step) = (0.1 * 3.0, 0.1 * 3.0 - 0.1 * 2.0);
        assert_eq!(line, [last + step, last + 2.0 * step, last + 2.0 * step]);
        assert_eq!(latch.in_force_at(8).tunnel_speed, 3.0);
    }

    const RATE: u32 = 10_000;
    const DT: f64 = 1e-4;
    const LIMITS: [f64; 3] = [4000.0, 100.0, 100.0];
    /// A platform's rule with a latch of 10 ticks at 10 kHz: the line for
    /// 10 ticks, braked over 100.
    const PLATFORM: LineRule = LineRule {
        extrapolation_ticks: 10,
        braking_ticks: 100,
    };

    /// A plan the platform followed tick by tick goes out as planned, bit
    /// for bit, whatever its steps (the cueing bounds those).
    #[test]
    fn a_plan_sent_tick_by_tick_goes_out_unchanged() {
        let mut bridge = SetpointBridge::new(&pitch(0.0), LIMITS, DT, PLATFORM);
        for k in 1..500u64 {
            let plan = pitch(if k % 37 == 0 {
                0.005
            } else {
                (k as f64 * 0.01).sin() * 0.2
            });
            assert_eq!(bridge.send(k, &plan), plan, "tick {k}");
        }
        assert_eq!(bridge.bridged(), 0);
    }

    /// A gap within the latch's extrapolation on a straight plan: the
    /// platform continued along the plan itself, so nothing is bridged.
    #[test]
    fn a_short_gap_on_a_straight_plan_needs_no_bridge() {
        let ramp = |k: u64| pitch(0.1 + 3.5e-5 * k as f64);
        let mut bridge = SetpointBridge::new(&ramp(0), LIMITS, DT, PLATFORM);
        for k in 1..100u64 {
            if (40..46).contains(&k) {
                bridge.withheld(&ramp(k));
            } else {
                let sent = bridge.send(k, &ramp(k));
                assert!(
                    (sent.pose.pitch - ramp(k).pose.pitch).abs() < 1e-15,
                    "tick {k}"
                );
            }
        }
        assert_eq!(bridge.bridged(), 0);
    }

    /// A gap within the latch's extrapolation on a curved plan (20 Hz,
    /// 0.1 rad), at the wave's fastest curving: the platform rode it out
    /// along the line while the plan curved away by ½·a·t². Sent whole,
    /// the next setpoint would step the stages back onto the plan in one
    /// tick. The bridge instead goes on from the line and fades onto the
    /// plan over [`FADE_S`]: what the platform has in force never changes
    /// its step by more than a fifth of that step, and from the fade's
    /// end on it is the plan again, bit for bit.
    #[test]
    fn a_short_gap_on_a_curved_plan_leaves_the_line_without_a_step_and_fades_onto_the_plan() {
        let latency = 10;
        let mut bridge = SetpointBridge::new(&wing_beat(0), LIMITS, DT, PLATFORM);
        let mut latch = SetpointLatch::new(latency, PLATFORM, wing_beat(0));
        // At the wave's peak, where it curves hardest.
        let (gap_start, gap_end) = (1125u64, 1125 + 10);
        let fade_ticks = (FADE_S / DT).round() as u64;
        let in_force = fly_through_gap(
            &mut bridge,
            &mut latch,
            latency,
            wing_beat,
            (gap_start..gap_end, 3000),
            |q, due, sent, plan| {
                if q >= gap_end + fade_ticks {
                    assert_eq!(sent, plan, "tick {due}: the fade is over");
                } else if q >= gap_end {
                    assert_ne!(sent, plan, "tick {due}: fading");
                }
            },
        );
        assert_eq!(bridge.gaps_beyond_extrapolation(), 0);
        assert_eq!(bridge.bridged(), fade_ticks);
        // What the plan curved away from the line over the gap: the step
        // a whole setpoint would have made.
        let resume = (gap_end + u64::from(latency)) as usize;
        let line_at_resume = in_force[resume - 1] + (in_force[resume - 1] - in_force[resume - 2]);
        let step_back = (wing_beat(resume as u64).pose.pitch - line_at_resume).abs();
        assert!(step_back > 1e-4, "{step_back}");
        let worst = largest_change_of_step(&in_force[gap_start as usize..]);
        assert!(
            worst < 0.2 * step_back,
            "{worst} against a step of {step_back}"
        );
    }

    /// A gap that outlasts the line while the stages swing at the wing
    /// beat (20 Hz, 0.1 rad: 12.6 rad/s, 1600 rad/s²), for a latch of 10
    /// ticks, ending 50 ticks into the platform's braking or long after it.
    /// What the platform has in force never changes its step by more than
    /// the bridge's acceleration limit: the line brakes at
    /// 12.6 rad/s / 10 ms, and the bridge takes the stages on from where
    /// and how fast the braking left them. (Held where the line ended, the
    /// stages would stop from 12.6 rad/s in a tick: 30 times the limit.)
    #[test]
    fn a_gap_past_the_line_at_full_swing_brakes_and_catches_at_bounded_acceleration() {
        let latency = 10;
        for gap in [10 + 50, 10 + 300] {
            let mut bridge =
                SetpointBridge::new(&wing_beat(0), LIMITS, DT, LineRule::platform(latency, RATE));
            let mut latch = SetpointLatch::for_platform(latency, RATE, wing_beat(0));
            // The gap starts where the wave is at its fastest.
            let (gap_start, gap_end) = (1000u64, 1000 + gap);
            let mut caught = false;
            let in_force = fly_through_gap(
                &mut bridge,
                &mut latch,
                latency,
                wing_beat,
                (gap_start..gap_end, 3000),
                |q, _, sent, plan| caught |= q > gap_end && sent == plan,
            );
            assert!(caught, "gap {gap}: never caught the plan");
            assert!(bridge.bridged() > 0, "gap {gap}");
            assert_eq!(bridge.gaps_beyond_extrapolation(), 1);
            let limit = LIMITS[0] * DT * DT;
            // From the gap on (the wave's start is a step from rest).
            let worst = largest_change_of_step(&in_force[gap_start as usize..]);
            assert!(
                worst <= limit * (1.0 + 1e-9),
                "gap {gap}: {worst} against {limit}"
            );
            // The swing itself changes its step by 1.6e-5 a tick at most;
            // the braking's is 1.26e-3 / 101; the hold's would be 1.26e-3.
            assert!(worst > 1.0e-5, "gap {gap}: {worst}");
        }
    }

    /// After a long gap the latch braked the stages to rest while the plan moved on
    /// (a class-1 ramp, 0.35 rad/s, for 0.2 s). What the platform then has
    /// in force, by its own latch, never changes its step by more than the
    /// acceleration limit allows, does not swing past the plan, and lands on
    /// it within the time a bang-bang approach needs, after which it is
    /// the plan again.
    #[test]
    fn after_a_long_gap_the_platform_catches_the_plan_at_bounded_acceleration() {
        let latency = 10;
        // At rest, then down at 0.35 rad/s.
        let ramp = |k: u64| pitch(0.2 - 3.5e-5 * k.saturating_sub(100) as f64);
        let mut bridge =
            SetpointBridge::new(&ramp(0), LIMITS, DT, LineRule::platform(latency, RATE));
        let mut latch = SetpointLatch::for_platform(latency, RATE, ramp(0));
        let (gap_start, gap_end) = (300u64, 2300u64);
        let mut landed = None;
        let in_force = fly_through_gap(
            &mut bridge,
            &mut latch,
            latency,
            ramp,
            (gap_start..gap_end, 4000),
            |q, due, sent, plan| {
                if q > gap_end && sent == plan && landed.is_none() {
                    landed = Some(q);
                }
                if q > gap_end {
                    // Past the plan by less than one tick's change of step
                    // (the braking's discreteness): the ramp runs down, so
                    // the stages stay above it.
                    let under = plan.pose.pitch - sent.pose.pitch;
                    assert!(under < LIMITS[0] * DT * DT, "tick {due}: {under}");
                }
                if landed.is_some() {
                    assert_eq!(sent, plan, "left the plan again at tick {due}");
                }
            },
        );
        let limit = LIMITS[0] * DT * DT;
        for (k, w) in in_force.windows(3).enumerate() {
            let change = w[2] - 2.0 * w[1] + w[0];
            assert!(
                change.abs() <= limit * (1.0 + 1e-9),
                "tick {}: {change}",
                k + 2
            );
        }
        // The lag when the link came back: the plan's travel through the
        // gap beyond the latch's line. Bang-bang from rest to a ramp covers
        // it in about 2 sqrt(lag / a) plus the time to match the ramp's
        // rate; allow the discrete braking 20 % over that.
        let lag = 3.5e-5 * (gap_end - gap_start - u64::from(latency)) as f64;
        let ticks = (2.0 * (lag / limit).sqrt() + 3.5e-5 / limit) * 1.2;
        let landed = landed.expect("never caught the plan") - gap_end;
        assert!((landed as f64) < ticks, "{landed} ticks against {ticks:.0}");
        assert_eq!(
            bridge.bridged(),
            landed,
            "bridged from the gap until it landed"
        );
        // The one gap the latch could not ride out, which ends a trial.
        assert_eq!(bridge.gaps_beyond_extrapolation(), 1);
    }

    /// The comparison pairs each report with the model's pitch for the
    /// same sample only, and counts what differs beyond the wire's f32.
    #[test]
    fn the_model_is_compared_with_the_platform_at_the_same_sample() {
        let mut check = ModelAgainstFeedback::default();
        for k in 0..5000u64 {
            check.modelled(k, 0.2 + 1e-4 * k as f64);
        }
        // In agreement, to f32.
        check.reported(4990, f64::from((0.2 + 1e-4 * 4990.0) as f32));
        // A sample overwritten since (kept 4096): not compared.
        check.reported(10, 0.0);
        // Never modelled: not compared.
        check.reported(6000, 0.0);
        // One tick's step behind.
        check.reported(4995, 0.2 + 1e-4 * 4994.0);
        let report = check.report();
        assert_eq!(report.compared, 2);
        assert_eq!(report.over, 1);
        assert_eq!(report.first_over, Some(4995));
        assert!((report.worst.0 - 1e-4).abs() < 1e-12 && report.worst.1 == 4995);
        // A report that comes before its sample is modelled (a drive's
        // feedback placed on a sample the host has yet to take in) is
        // compared when the model gets there; one overtaken by a sample
        // 4096 later is dropped.
        check.reported(6000, 0.5);
        check.reported(5001, 0.0);
        for k in 5000..=6000u64 {
            check.modelled(k, 0.5);
        }
        check.modelled(5001 + 4096, 0.0);
        let report = check.report();
        assert_eq!(report.compared, 4);
        assert_eq!(report.over, 2);
        assert_eq!(report.worst, (0.5, 5001));
    }
}
