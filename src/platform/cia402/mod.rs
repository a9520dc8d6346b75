//! A CANopen CiA 402 master in cyclic synchronous position mode (CSP,
//! mode 8), behind the [`Platform`] trait: one drive, one platform axis.
//!
//! Start-up: NMT reset communication and the boot-up message; SDO
//! configuration of 0x1017, 0x1006, 0x60C2, 0x607D, 0x6065 and the PDO
//! mapping; mode 8 checked in 0x6061; NMT start, observed in the
//! heartbeat; then the power state machine walked to operation enabled,
//! each state observed in the statusword.
//!
//! Each cycle: SYNC (with counter), then RPDO1 (controlword, 0x607A) and,
//! with velocity feed-forward, RPDO2 (0x60B1). The drive answers the SYNC with TPDO1 (statusword, 0x6064) and TPDO2
//! (0x60F4). The drive applies a setpoint at the next SYNC: the latency
//! is one cycle, [`LATENCY_CYCLES`], for the cueing's delay compensation.
//!
//! A fault in the statusword, any EMCY but "error reset", a heartbeat
//! older than the consumer time or the drive leaving NMT operational
//! latches a stop: the status reports the drive in fault, so the loop's
//! platform watchdog stops the run at once, and from then on the master
//! sends quick stop.

pub mod budget;
pub mod enabler;

use std::fmt;
use std::time::Duration;

use firmware_proto::{DriveState, PlatformFeedback, PlatformHeartbeat};

use self::budget::{BudgetError, BusLoad, BusPlan};
use self::enabler::{Enabler, Goal, Step};
use super::{Delivery, Platform, PlatformError, PlatformStatus};
use crate::canopen::bus::CanBus;
use crate::canopen::cia301::{
    Address, CanFrame, Emcy, MappingEntry, NmtCommand, NmtState, NodeId, PDO_INVALID,
    SYNC_COUNTER_OVERFLOWS, SdoClient, SdoError, SdoEvent, decode_heartbeat, emcy_id, heartbeat_id,
    mapping_bytes, nmt_frame, pack_pdo, rpdo_id, sdo_response_id, sync_frame, tpdo_id, unpack_pdo,
};
use crate::canopen::cia402::{Command, MODE_CSP, State, decode_statusword};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::control::PlatformCommand;
use crate::stages::PlatformAxis;

/// Cycles from a setpoint sent to the drive acting on it.
pub const LATENCY_CYCLES: u32 = 1;

/// The SYNC counter's overflow value (0x1019 of a consumer).
pub const SYNC_OVERFLOW: u8 = 240;

pub const RPDO1: [MappingEntry; 2] = [
    MappingEntry::new(0x6040, 0, 16),
    MappingEntry::new(0x607a, 0, 32),
];
pub const TPDO1: [MappingEntry; 2] = [
    MappingEntry::new(0x6041, 0, 16),
    MappingEntry::new(0x6064, 0, 32),
];
pub const TPDO2: [MappingEntry; 1] = [MappingEntry::new(0x60f4, 0, 32)];
/// With velocity feed-forward: RPDO2 carries the velocity offset 0x60B1.
pub const RPDO2: [MappingEntry; 1] = [MappingEntry::new(0x60b1, 0, 32)];

#[derive(Clone, Debug, PartialEq)]
pub struct Cia402Config {
    pub node: NodeId,
    pub cycle_s: f64,
    pub axis: PlatformAxis,
    /// Encoder counts per radian (pitch) or metre (surge, heave).
    pub counts_per_unit: f64,
    /// Software position limits 0x607D, rad or m.
    pub limits: [f64; 2],
    /// Following-error window 0x6065, rad or m.
    pub following_error_window: f64,
    pub heartbeat_producer_ms: u16,
    /// A heartbeat older than this stops the run.
    pub heartbeat_consumer_ms: u16,
    pub sdo_timeout: Duration,
    pub boot_timeout: Duration,
    /// Cycles each state-machine transition may take.
    pub transition_cycles: u32,
    pub bit_rate: u32,
    /// The largest share of the bus this config may take.
    pub max_bus_load: f64,
    /// Loop commands per CSP cycle (a 10 kHz loop on a 1 kHz bus: 10).
    pub commands_per_cycle: u32,
    /// Sends the setpoint's velocity (counts/s) in RPDO2 as 0x60B1.
    pub velocity_feed_forward: bool,
    /// The SYNC counter's overflow (2..=240), so a drive can count lost
    /// SYNCs; `None` for a SYNC without data, for drives that answer a
    /// counter they were not set up for with EMCY 0x8240.
    pub sync_counter: Option<u8>,
}

impl Cia402Config {
    pub fn pitch(node: NodeId, counts_per_rad: f64) -> Self {
        Self {
            node,
            cycle_s: 1e-3,
            axis: PlatformAxis::Pitch,
            counts_per_unit: counts_per_rad,
            limits: [-0.6, 0.6],
            // Virtual free flight's wing-beat pitch (~20 rad/s) lags a 100 Hz
            // stage by ~0.05 rad.
            following_error_window: 0.15,
            heartbeat_producer_ms: 50,
            heartbeat_consumer_ms: 250,
            sdo_timeout: Duration::from_millis(500),
            boot_timeout: Duration::from_secs(5),
            transition_cycles: 200,
            bit_rate: 1_000_000,
            max_bus_load: 0.5,
            commands_per_cycle: 1,
            velocity_feed_forward: false,
            sync_counter: Some(SYNC_OVERFLOW),
        }
    }

    /// The bus this config takes: one axis, RPDO1 (+ RPDO2) + TPDO1 +
    /// TPDO2 a cycle.
    pub fn bus_plan(&self) -> BusPlan {
        let mut pdos = vec![&RPDO1[..], &TPDO1[..], &TPDO2[..]];
        if self.velocity_feed_forward {
            pdos.push(&RPDO2[..]);
        }
        BusPlan {
            bit_rate: self.bit_rate,
            cycle_s: self.cycle_s,
            axes: 1,
            pdo_bytes_per_axis: pdos.iter().map(|m| mapping_bytes(m).unwrap_or(9)).collect(),
            sync_bytes: usize::from(self.sync_counter.is_some()),
            heartbeat_s: f64::from(self.heartbeat_producer_ms) * 1e-3,
            max_load: self.max_bus_load,
        }
    }

    /// The cueing's model of a stage on this drive: its servo, and the
    /// software limits as the stroke. Its delay is the CSP latency (a
    /// target sent after SYNC k applies at SYNC k+1; the replayed servo in
    /// the tests confirms it) and the cycle over which the drive
    /// interpolates to it (0x60C2), less one update of its position loop
    /// (`update_rate_hz`, never slower than the samples), which acts on
    /// its target with the position of the update before: two cycles
    /// less an update.
    pub fn stage_model(
        &self,
        bandwidth_hz: f64,
        damping: f64,
        acceleration_limit: f64,
        update_rate_hz: f64,
    ) -> crate::cueing::StageModel {
        let sample_s = self.cycle_s / f64::from(self.commands_per_cycle.max(1));
        let (_, update_s) = crate::stages::position_loop_updates(update_rate_hz, sample_s);
        crate::cueing::StageModel {
            bandwidth_hz,
            damping,
            delay_s: f64::from(LATENCY_CYCLES + 1) * self.cycle_s - update_s,
            position_min: self.limits[0],
            position_max: self.limits[1],
            acceleration_limit,
            acceleration_step_limit: f64::INFINITY,
            update_period_s: update_s,
        }
    }

    fn counts(&self, si: f64) -> Result<i32, Cia402Error> {
        let c = (si * self.counts_per_unit).round();
        if c.is_finite() && c >= f64::from(i32::MIN) && c <= f64::from(i32::MAX) {
            Ok(c as i32)
        } else {
            Err(Cia402Error::Config(format!(
                "{si} at {} counts per unit is beyond a 32-bit position",
                self.counts_per_unit
            )))
        }
    }
}

/// Why the master stopped the drive.
#[derive(Clone, Debug, PartialEq)]
pub enum StopReason {
    Fault {
        statusword: u16,
    },
    Emcy(Emcy),
    HeartbeatLost {
        silent_ms: u64,
    },
    LeftOperational(NmtState),
    /// The master's receive queue dropped frames: a TPDO's SYNC, or an
    /// EMCY, may be among them.
    FramesLost {
        total: u64,
    },
    /// The drive left operation enabled without a fault (its own quick
    /// stop input, a drop of the power stage): enable operation, sent on,
    /// could bring it back and jump it to the target.
    LeftOperationEnabled {
        statusword: u16,
        state: Option<State>,
    },
    /// A TPDO or EMCY of the drive's that does not decode: a TPDO not
    /// counted would put every later position on the wrong SYNC.
    BadFrame {
        id: u16,
        len: usize,
    },
}

impl StopReason {
    /// The code the loop logs: the EMCY's, or the CiA 301 code of the event.
    pub fn code(&self) -> u16 {
        match self {
            StopReason::Emcy(e) => e.error_code,
            StopReason::Fault { .. } => 0x1000,
            StopReason::HeartbeatLost { .. } | StopReason::LeftOperational(_) => 0x8130,
            // CiA 301: CAN overrun, objects lost.
            StopReason::FramesLost { .. } => 0x8110,
            // CiA 402: device-specific, generic.
            StopReason::LeftOperationEnabled { .. } => 0xff00,
            // CiA 301: PDO not processed due to a length error; protocol
            // error for any other frame.
            StopReason::BadFrame { id, .. } if *id & 0x780 == 0x080 => 0x8200,
            StopReason::BadFrame { .. } => 0x8210,
        }
    }
}

impl fmt::Display for StopReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            StopReason::Fault { statusword } => {
                write!(f, "drive fault (statusword {statusword:#06x})")
            }
            StopReason::Emcy(e) => write!(f, "{e}"),
            StopReason::HeartbeatLost { silent_ms } => {
                write!(f, "heartbeat lost: none for {silent_ms} ms")
            }
            StopReason::LeftOperational(s) => write!(f, "the drive left NMT operational: {s:?}"),
            StopReason::FramesLost { total } => write!(
                f,
                "the master's CAN receive queue dropped {total} frame(s) so far"
            ),
            StopReason::LeftOperationEnabled { statusword, state } => write!(
                f,
                "the drive left operation enabled by itself: {state:?} (statusword {statusword:#06x})"
            ),
            StopReason::BadFrame { id, len } => write!(
                f,
                "a frame of the drive's on {id:#05x} ({len} bytes) does not decode"
            ),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Cia402Error {
    #[error("CAN bus: {0}")]
    Bus(#[from] std::io::Error),
    #[error("{0}")]
    Budget(#[from] BudgetError),
    #[error("config: {0}")]
    Config(String),
    #[error("no boot-up message from node {node} within {ms} ms of NMT reset communication")]
    NoBootUp { node: u8, ms: u128 },
    #[error("start-up stopped before motion: {what}: {source}")]
    Sdo { what: String, source: SdoError },
    #[error("node {node} is not a CiA 402 drive: device type 0x1000 = {device_type:#010x}")]
    NotA402 { node: u8, device_type: u32 },
    #[error(
        "mode of operation: 0x6060 was set to {requested} ({}), but 0x6061 shows {reported} ({})",
        crate::canopen::cia402::mode_name(*requested),
        crate::canopen::cia402::mode_name(*reported)
    )]
    Mode { requested: i8, reported: i8 },
    #[error("NMT: the drive did not report {expected:?} within {ms} ms (last {last:?})")]
    Nmt {
        expected: NmtState,
        last: Option<NmtState>,
        ms: u128,
    },
    #[error(
        "the drive did not reach {goal:?} within {cycles} cycles; {}{}",
        states_seen(.seen),
        emcy_during(.emcy)
    )]
    Transition {
        goal: Goal,
        cycles: u32,
        seen: Vec<State>,
        /// The last EMCY the drive sent during the walk: often the reason.
        emcy: Option<Emcy>,
    },
    #[error("the statusword {0:#06x} codes no CiA 402 state")]
    Statusword(u16),
    #[error("the drive stopped: {0}")]
    Stopped(StopReason),
    #[error("{what}: {source}")]
    SdoAtFinish { what: String, source: SdoError },
    #[error("{pdo}; over SDO then: {sdo}")]
    NotDisabled {
        pdo: Box<Cia402Error>,
        sdo: Box<Cia402Error>,
    },
}

fn states_seen(seen: &[State]) -> String {
    if seen.is_empty() {
        "no TPDO answered its SYNCs".to_owned()
    } else {
        format!("states seen: {seen:?}")
    }
}

fn emcy_during(emcy: &Option<Emcy>) -> String {
    emcy.map(|e| format!("; during the walk the drive sent {e}"))
        .unwrap_or_default()
}

/// What the master knows of the drive.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DriveView {
    pub statusword: u16,
    pub state: Option<State>,
    pub nmt: Option<NmtState>,
    pub position_counts: i32,
    pub following_error_counts: i32,
    /// TPDO1s received, and the SYNC the last answered (TPDO i answers
    /// SYNC i, however late it comes).
    pub tpdos: u64,
    pub last_tpdo_sync: u64,
    /// EMCYs received, and the last with the SYNC count when it came
    /// (counted, not kept: a drive may send them without end).
    pub emcys: u64,
    pub last_emcy: Option<(u64, Emcy)>,
    /// The last that was not an error reset (0x0000): after a fault
    /// reset, the drive's reset EMCY would hide the reason.
    pub last_error_emcy: Option<(u64, Emcy)>,
    /// Every TPDO1 position in order when recording: the TPDOs of every
    /// SYNC since SYNC `history_from` (TPDO i answers SYNC i).
    pub history: Option<Vec<i32>>,
    pub history_from: u64,
}

pub struct Cia402Platform<B: CanBus> {
    bus: B,
    label: String,
    config: Cia402Config,
    sdo: SdoClient,
    controlword: u16,
    target_counts: i32,
    velocity_counts: i32,
    syncs_sent: u64,
    /// The sample sequence from which the next CSP cycle is due: cycles
    /// keep to the sample clock, whatever commands a backlog withheld.
    next_cycle_at: Option<u32>,
    last_heartbeat_ns: u64,
    view: DriveView,
    stop: Option<(u64, StopReason)>,
    /// SYNCs the drive had not yet answered when the stop latched: the
    /// share of the stop's latency that was the drive's, not the master's.
    unanswered_at_stop: u64,
    /// The bus's dropped-frame count last seen: a rise stops the drive.
    frames_dropped: u64,
    /// Enabled and cycling: from here any state but operation enabled is
    /// a stop (during a walk the states change by request).
    in_operation: bool,
    status: PlatformStatus,
    /// Start-up notes: what was configured, the states walked.
    pub notes: Vec<String>,
    pub bus_load: BusLoad,
}

impl<B: CanBus> Cia402Platform<B> {
    /// Checks the bus budget, brings the drive up and enables it.
    pub fn start(bus: B, label: &str, config: Cia402Config) -> Result<Self, Cia402Error> {
        let bus_load = config.bus_plan().check()?;
        if !(config.counts_per_unit.is_finite() && config.counts_per_unit > 0.0)
            || config.commands_per_cycle == 0
            || config.limits[0] >= config.limits[1]
            || config
                .sync_counter
                .is_some_and(|c| !SYNC_COUNTER_OVERFLOWS.contains(&c))
            || config.heartbeat_producer_ms == 0
        {
            return Err(Cia402Error::Config(
                "counts per unit must be positive, limits ordered, commands per cycle at least 1, \
                 a SYNC counter overflow within 2..=240, and a heartbeat producer time above 0 \
                 (start-up sees the drive operational in its heartbeat)"
                    .into(),
            ));
        }
        let mut me = Self::unstarted(bus, label, config, bus_load);
        me.notes.push(format!("bus load: {}", me.bus_load));
        me.boot()?;
        me.configure()?;
        me.operational()?;
        let seen = me.enable()?;
        me.notes.push(format!("enabled through {seen:?}"));
        Ok(me)
    }

    /// The master before start-up: nothing sent, nothing known.
    fn unstarted(bus: B, label: &str, config: Cia402Config, bus_load: BusLoad) -> Self {
        Self {
            bus,
            label: label.to_owned(),
            sdo: SdoClient::new(
                config.node,
                u64::try_from(config.sdo_timeout.as_nanos()).unwrap_or(u64::MAX),
            ),
            config,
            controlword: 0,
            target_counts: 0,
            velocity_counts: 0,
            syncs_sent: 0,
            next_cycle_at: None,
            last_heartbeat_ns: monotonic_ns(),
            view: DriveView::default(),
            stop: None,
            unanswered_at_stop: 0,
            frames_dropped: 0,
            in_operation: false,
            status: PlatformStatus::default(),
            notes: Vec::new(),
            bus_load,
        }
    }

    pub fn config(&self) -> &Cia402Config {
        &self.config
    }
    pub fn view(&self) -> &DriveView {
        &self.view
    }
    pub fn syncs_sent(&self) -> u64 {
        self.syncs_sent
    }
    /// The stop latched, with the SYNC count when it was seen.
    pub fn stopped(&self) -> Option<&(u64, StopReason)> {
        self.stop.as_ref()
    }
    /// SYNCs the master had sent that the drive had not answered when the
    /// stop latched (0 before any stop).
    pub fn unanswered_at_stop(&self) -> u64 {
        self.unanswered_at_stop
    }
    /// Keeps every TPDO1 position from now on (for tests and logs).
    pub fn record(&mut self) {
        if self.view.history.is_none() {
            self.view.history = Some(Vec::new());
            self.view.history_from = self.view.tpdos;
        }
    }

    pub fn position(&self) -> f64 {
        f64::from(self.view.position_counts) / self.config.counts_per_unit
    }

    fn boot(&mut self) -> Result<(), Cia402Error> {
        let node = self.config.node;
        while self.bus.recv(Duration::ZERO)?.is_some() {}
        self.bus
            .send(&nmt_frame(NmtCommand::ResetCommunication, Some(node)))?;
        let start = monotonic_ns();
        let limit = self.config.boot_timeout;
        while monotonic_ns() - start < limit.as_nanos() as u64 {
            if let Some(f) = self.bus.recv(Duration::from_millis(10))?
                && f.id == heartbeat_id(node)
                && let Ok((_, NmtState::BootUp)) = decode_heartbeat(&f)
            {
                self.view.nmt = Some(NmtState::PreOperational);
                self.last_heartbeat_ns = monotonic_ns();
                return Ok(());
            }
        }
        Err(Cia402Error::NoBootUp {
            node: node.get(),
            ms: limit.as_millis(),
        })
    }

    /// One SDO transfer to completion, taking in other frames meanwhile.
    /// A bus error ends the transfer too, so the next one can start.
    fn sdo(
        &mut self,
        what: &str,
        write: Option<&[u8]>,
        a: Address,
    ) -> Result<Vec<u8>, Cia402Error> {
        let result = self.sdo_transfer(what, write, a);
        if result.is_err()
            && let Some(abort) = self.sdo.cancel()
        {
            let _ = self.bus.send(&abort);
        }
        result
    }

    fn sdo_transfer(
        &mut self,
        what: &str,
        write: Option<&[u8]>,
        a: Address,
    ) -> Result<Vec<u8>, Cia402Error> {
        let wrap = |source| Cia402Error::Sdo {
            what: what.to_owned(),
            source,
        };
        let now = monotonic_ns();
        let first = match write {
            Some(v) => self.sdo.download(a, v, now),
            None => self.sdo.upload(a, now),
        }
        .map_err(wrap)?;
        self.bus.send(&first)?;
        loop {
            if let Some((e, abort)) = self.sdo.check_timeout(monotonic_ns()) {
                self.bus.send(&abort)?;
                return Err(wrap(e));
            }
            let Some(f) = self.bus.recv(Duration::from_millis(5))? else {
                continue;
            };
            if f.id != sdo_response_id(self.config.node) {
                self.take(&f);
                continue;
            }
            match self.sdo.on_frame(&f, monotonic_ns()) {
                SdoEvent::Ignored => {}
                SdoEvent::Send(next) => self.bus.send(&next)?,
                SdoEvent::Downloaded => return Ok(Vec::new()),
                SdoEvent::Uploaded(v) => return Ok(v),
                SdoEvent::Failed(e, abort) => {
                    if let Some(abort) = abort {
                        self.bus.send(&abort)?;
                    }
                    return Err(wrap(e));
                }
            }
        }
    }

    fn write(&mut self, what: &str, a: Address, v: &[u8]) -> Result<(), Cia402Error> {
        self.sdo(what, Some(v), a).map(|_| ())
    }

    fn read_u32(&mut self, what: &str, a: Address) -> Result<u32, Cia402Error> {
        let v = self.sdo(what, None, a)?;
        let mut b = [0u8; 4];
        let n = v.len().min(4);
        b[..n].copy_from_slice(&v[..n]);
        Ok(u32::from_le_bytes(b))
    }

    /// Reads an object over SDO. It blocks, and no SYNC goes out meanwhile:
    /// for set-up and diagnostics, not between cycles in motion.
    pub fn read_object(&mut self, index: u16, sub: u8) -> Result<u32, Cia402Error> {
        self.read_u32(
            &format!("reading {:#06x}:{sub:02x}", index),
            Address::new(index, sub),
        )
    }

    /// Writes an object over SDO; blocks as [`Self::read_object`].
    pub fn write_object(&mut self, index: u16, sub: u8, value: &[u8]) -> Result<(), Cia402Error> {
        self.write(
            &format!("writing {:#06x}:{sub:02x}", index),
            Address::new(index, sub),
            value,
        )
    }

    fn map(
        &mut self,
        name: &str,
        comm: u16,
        mapping: u16,
        cob_id: u16,
        entries: &[MappingEntry],
    ) -> Result<(), Cia402Error> {
        let cob = u32::from(cob_id);
        self.write(
            &format!("disabling {name} ({comm:#06x}:01)"),
            Address::new(comm, 1),
            &(cob | PDO_INVALID).to_le_bytes(),
        )?;
        self.write(
            &format!("clearing the {name} mapping ({mapping:#06x}:00 = 0)"),
            Address::new(mapping, 0),
            &[0],
        )?;
        for (i, e) in entries.iter().enumerate() {
            let sub = i as u8 + 1;
            self.write(
                &format!(
                    "mapping {name} entry {sub} ({mapping:#06x}:{sub:02x} = {:#06x}:{:02x}, {} bits)",
                    e.address.index, e.address.sub, e.bits
                ),
                Address::new(mapping, sub),
                &e.raw().to_le_bytes(),
            )?;
        }
        self.write(
            &format!(
                "activating the {name} mapping ({mapping:#06x}:00 = {})",
                entries.len()
            ),
            Address::new(mapping, 0),
            &[entries.len() as u8],
        )?;
        self.write(
            &format!("making {name} synchronous ({comm:#06x}:02 = 1)"),
            Address::new(comm, 2),
            &[1],
        )?;
        self.write(
            &format!("enabling {name} on {cob_id:#05x} ({comm:#06x}:01)"),
            Address::new(comm, 1),
            &cob.to_le_bytes(),
        )
    }

    /// 0x60B1 = 0: an earlier run with feed-forward leaves its last
    /// velocity offset in force, through any reset of communication, until
    /// the first RPDO2 of this run, or for good without feed-forward. A
    /// drive that refuses the write is told of in the notes when
    /// feed-forward is off: the object is optional, and one without it has
    /// no offset to clear. With feed-forward the mapping needs it anyway.
    fn clear_velocity_offset(&mut self, feed_forward: bool) -> Result<(), Cia402Error> {
        match self.write(
            "clearing the velocity offset 0x60B1",
            Address::new(0x60b1, 0),
            &0i32.to_le_bytes(),
        ) {
            Err(Cia402Error::Sdo {
                source: SdoError::Aborted { code, .. },
                ..
            }) if !feed_forward => {
                self.notes.push(format!(
                    "velocity offset 0x60B1 not cleared: the drive answered {code}"
                ));
                Ok(())
            }
            other => other,
        }
    }

    fn configure(&mut self) -> Result<(), Cia402Error> {
        let c = self.config.clone();
        let node = c.node;
        let device_type =
            self.read_u32("reading the device type 0x1000", Address::new(0x1000, 0))?;
        if device_type & 0xffff != 402 {
            return Err(Cia402Error::NotA402 {
                node: node.get(),
                device_type,
            });
        }
        let name = self.sdo(
            "reading the device name 0x1008",
            None,
            Address::new(0x1008, 0),
        )?;
        self.notes.push(format!(
            "node {}: {:?}, device type {device_type:#010x}",
            node.get(),
            String::from_utf8_lossy(&name)
        ));
        self.write(
            "setting the heartbeat producer time 0x1017",
            Address::new(0x1017, 0),
            &c.heartbeat_producer_ms.to_le_bytes(),
        )?;
        // A consumer answers a SYNC of a length it does not expect with
        // EMCY 0x8240, so a counter is set up in 0x1019, which may change
        // only while the SYNC cycle is stopped (CiA 301). Without one, the
        // drive's 0x1019 is left at its default, 0, or absent.
        if let Some(overflow) = c.sync_counter {
            self.write(
                "stopping the communication cycle (0x1006 = 0) to set 0x1019",
                Address::new(0x1006, 0),
                &0u32.to_le_bytes(),
            )?;
            self.write(
                "setting the SYNC counter overflow 0x1019 (a drive without it needs \
                 sync_counter_overflow = 0)",
                Address::new(0x1019, 0),
                &[overflow],
            )?;
        }
        let cycle_us = (c.cycle_s * 1e6).round() as u32;
        self.write(
            "setting the communication cycle period 0x1006",
            Address::new(0x1006, 0),
            &cycle_us.to_le_bytes(),
        )?;
        let (value, index) =
            crate::canopen::cia402::interpolation_period(c.cycle_s).ok_or_else(|| {
                Cia402Error::Config(format!("a cycle of {} s has no 0x60C2 code", c.cycle_s))
            })?;
        self.write(
            "setting the interpolation time period 0x60C2:01",
            Address::new(0x60c2, 1),
            &[value],
        )?;
        self.write(
            "setting the interpolation time index 0x60C2:02",
            Address::new(0x60c2, 2),
            &index.to_le_bytes(),
        )?;
        let [lo, hi] = [c.counts(c.limits[0])?, c.counts(c.limits[1])?];
        self.write(
            "setting the minimum software limit 0x607D:01",
            Address::new(0x607d, 1),
            &lo.to_le_bytes(),
        )?;
        self.write(
            "setting the maximum software limit 0x607D:02",
            Address::new(0x607d, 2),
            &hi.to_le_bytes(),
        )?;
        let window = c.counts(c.following_error_window)?.unsigned_abs();
        self.write(
            "setting the following-error window 0x6065",
            Address::new(0x6065, 0),
            &window.to_le_bytes(),
        )?;
        let ids = (
            rpdo_id(node, 0).unwrap_or(0),
            tpdo_id(node, 0).unwrap_or(0),
            tpdo_id(node, 1).unwrap_or(0),
        );
        self.map("RPDO1", 0x1400, 0x1600, ids.0, &RPDO1)?;
        self.map("TPDO1", 0x1800, 0x1a00, ids.1, &TPDO1)?;
        self.map("TPDO2", 0x1801, 0x1a01, ids.2, &TPDO2)?;
        self.clear_velocity_offset(c.velocity_feed_forward)?;
        if c.velocity_feed_forward {
            let id = rpdo_id(node, 1).unwrap_or(0);
            self.map("RPDO2", 0x1401, 0x1601, id, &RPDO2)?;
        }
        self.write(
            "selecting cyclic synchronous position mode (0x6060 = 8)",
            Address::new(0x6060, 0),
            &MODE_CSP.to_le_bytes(),
        )?;
        let shown = self.sdo(
            "reading the mode display 0x6061",
            None,
            Address::new(0x6061, 0),
        )?;
        let reported = shown.first().map_or(0, |b| *b as i8);
        if reported != MODE_CSP {
            return Err(Cia402Error::Mode {
                requested: MODE_CSP,
                reported,
            });
        }
        self.notes.push(format!(
            "configured: cycle {cycle_us} us, 0x60C2 {value}e{index}, limits {lo}..{hi} counts, \
             following-error window {window} counts, heartbeat {} ms, mode 8",
            c.heartbeat_producer_ms
        ));
        Ok(())
    }

    fn operational(&mut self) -> Result<(), Cia402Error> {
        self.bus
            .send(&nmt_frame(NmtCommand::Start, Some(self.config.node)))?;
        // Observed, not assumed: the next heartbeat must say so.
        let start = monotonic_ns();
        let limit = self.config.boot_timeout;
        while monotonic_ns() - start < limit.as_nanos() as u64 {
            if let Some(f) = self.bus.recv(Duration::from_millis(5))? {
                self.take(&f);
                if f.id == heartbeat_id(self.config.node)
                    && self.view.nmt == Some(NmtState::Operational)
                {
                    return Ok(());
                }
            }
        }
        Err(Cia402Error::Nmt {
            expected: NmtState::Operational,
            last: self.view.nmt,
            ms: limit.as_millis(),
        })
    }

    /// Takes in one frame: TPDOs, EMCY, heartbeat.
    fn take(&mut self, f: &CanFrame) {
        let node = self.config.node;
        let bad = StopReason::BadFrame {
            id: f.id,
            len: f.data().len(),
        };
        if Some(f.id) == tpdo_id(node, 0) {
            let Some(fields) = unpack_pdo(&TPDO1, f.data()) else {
                self.latch(bad);
                return;
            };
            let v = fields.as_slice();
            self.view.statusword = v[0] as u16;
            self.view.state = decode_statusword(self.view.statusword);
            self.view.position_counts = v[1] as i32;
            self.view.tpdos += 1;
            if let Some(h) = &mut self.view.history {
                h.push(self.view.position_counts);
            }
            // Not the SYNCs sent by now: a drive running late answers
            // an earlier one, and its position belongs to that SYNC.
            self.view.last_tpdo_sync = self.view.tpdos.min(self.syncs_sent);
            let statusword = self.view.statusword;
            match self.view.state {
                Some(State::Fault | State::FaultReactionActive) => {
                    self.latch(StopReason::Fault { statusword })
                }
                Some(State::OperationEnabled) => {}
                state if self.in_operation => {
                    self.latch(StopReason::LeftOperationEnabled { statusword, state })
                }
                _ => {}
            }
        } else if Some(f.id) == tpdo_id(node, 1) {
            match unpack_pdo(&TPDO2, f.data()) {
                Some(v) => self.view.following_error_counts = v.as_slice()[0] as i32,
                None => self.latch(bad),
            }
        } else if f.id == emcy_id(node) {
            match Emcy::decode(f) {
                Ok((_, emcy)) => {
                    self.view.emcys += 1;
                    self.view.last_emcy = Some((self.syncs_sent, emcy));
                    if !emcy.is_error_reset() {
                        self.view.last_error_emcy = Some((self.syncs_sent, emcy));
                        self.latch(StopReason::Emcy(emcy));
                    }
                }
                Err(_) => self.latch(bad),
            }
        } else if f.id == heartbeat_id(node)
            && let Ok((_, state)) = decode_heartbeat(f)
        {
            self.last_heartbeat_ns = monotonic_ns();
            self.view.nmt = Some(state);
        }
    }

    fn latch(&mut self, reason: StopReason) {
        // The first cause is the one reported; an EMCY outranks the
        // statusword of the same fault, which says less.
        match &self.stop {
            None => {
                self.stop = Some((self.syncs_sent, reason));
                self.unanswered_at_stop = self.syncs_sent.saturating_sub(self.view.tpdos);
            }
            Some((at, StopReason::Fault { .. })) if matches!(reason, StopReason::Emcy(_)) => {
                self.stop = Some((*at, reason))
            }
            _ => {}
        }
    }

    fn check_watchdogs(&mut self) {
        // Counted by frames, not SYNCs: a lost TPDO would shift every
        // later position onto the wrong SYNC, for good.
        let dropped = self.bus.frames_dropped();
        if dropped > self.frames_dropped {
            self.frames_dropped = dropped;
            self.latch(StopReason::FramesLost { total: dropped });
        }
        let silent_ms = monotonic_ns().saturating_sub(self.last_heartbeat_ns) / 1_000_000;
        if self.config.heartbeat_consumer_ms > 0
            && silent_ms > u64::from(self.config.heartbeat_consumer_ms)
        {
            self.latch(StopReason::HeartbeatLost { silent_ms });
        }
        if let Some(state) = self.view.nmt
            && state != NmtState::Operational
        {
            self.latch(StopReason::LeftOperational(state));
        }
    }

    /// Takes in everything waiting, without blocking.
    pub fn receive(&mut self) -> Result<(), Cia402Error> {
        while let Some(f) = self.bus.recv(Duration::ZERO)? {
            self.take(&f);
        }
        self.check_watchdogs();
        Ok(())
    }

    /// One cycle out: SYNC, then RPDO1 with the controlword and target.
    /// After a stop the drive is held: quick stop, target where it is.
    pub fn cycle(&mut self, target: f64) -> Result<(), Cia402Error> {
        let previous = self.target_counts;
        if self.stop.is_some() {
            self.controlword = Command::QuickStop.controlword();
            self.target_counts = self.view.position_counts;
            self.velocity_counts = 0;
        } else {
            let [lo, hi] = self.config.limits;
            self.target_counts = self.config.counts(target.clamp(lo, hi))?;
            // The setpoint's own velocity over the cycle it will act in.
            let v = f64::from(self.target_counts.saturating_sub(previous)) / self.config.cycle_s;
            self.velocity_counts = v.clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32;
        }
        self.send_cycle()
    }

    fn send_cycle(&mut self) -> Result<(), Cia402Error> {
        self.send_sync()?;
        self.send_setpoint()
    }

    fn send_sync(&mut self) -> Result<(), Cia402Error> {
        let counter = self
            .config
            .sync_counter
            .map(|overflow| (self.syncs_sent % u64::from(overflow)) as u8 + 1);
        self.bus.send(&sync_frame(counter))?;
        self.syncs_sent += 1;
        Ok(())
    }

    /// RPDO1 (controlword, target), and RPDO2 with feed-forward: the
    /// setpoint the drive takes at the next SYNC.
    fn send_setpoint(&mut self) -> Result<(), Cia402Error> {
        let data = pack_pdo(
            &RPDO1,
            &[i64::from(self.controlword), i64::from(self.target_counts)],
        )
        .ok_or_else(|| Cia402Error::Config("RPDO1 does not pack".into()))?;
        let id = rpdo_id(self.config.node, 0).unwrap_or(0);
        let frame = CanFrame::new(id, data.as_slice())
            .ok_or_else(|| Cia402Error::Config("RPDO1".into()))?;
        self.bus.send(&frame)?;
        if self.config.velocity_feed_forward {
            let data = pack_pdo(&RPDO2, &[i64::from(self.velocity_counts)])
                .ok_or_else(|| Cia402Error::Config("RPDO2 does not pack".into()))?;
            let id = rpdo_id(self.config.node, 1).unwrap_or(0);
            let frame = CanFrame::new(id, data.as_slice())
                .ok_or_else(|| Cia402Error::Config("RPDO2".into()))?;
            self.bus.send(&frame)?;
        }
        Ok(())
    }

    /// Walks the state machine to `goal`, one cycle at a time at the cycle
    /// rate, holding the target at the drive's position. Until a TPDO has
    /// told the drive's state and position, SYNCs go out alone: a drive
    /// left enabled by an earlier master, which a reset of communication
    /// leaves enabled, would take a guessed target as one to move to, and
    /// a guessed controlword as a command.
    fn walk(&mut self, goal: Goal) -> Result<Vec<State>, Cia402Error> {
        self.in_operation = false;
        let mut enabler = Enabler::new(goal);
        let period = (self.config.cycle_s * 1e9) as u64;
        let mut next = monotonic_ns();
        let mut seen_tpdos = self.view.tpdos;
        let syncs_before = self.syncs_sent;
        for _ in 0..self.walk_cycles() {
            self.target_counts = self.view.position_counts;
            self.velocity_counts = 0;
            if self.view.tpdos == 0 {
                self.send_sync()?;
            } else {
                self.send_cycle()?;
            }
            next += period;
            sleep_until_ns(next);
            while let Some(f) = self.bus.recv(Duration::ZERO)? {
                self.take(&f);
            }
            if self.view.tpdos == seen_tpdos {
                continue;
            }
            seen_tpdos = self.view.tpdos;
            match enabler.step(self.view.statusword) {
                Ok(Step::Reached) => return Ok(enabler.seen),
                Ok(Step::Send(cw)) => self.controlword = cw,
                Err(sw) => return Err(Cia402Error::Statusword(sw)),
            }
        }
        Err(Cia402Error::Transition {
            goal,
            cycles: self.walk_cycles(),
            seen: enabler.seen,
            emcy: self
                .view
                .last_error_emcy
                .filter(|(sync, _)| *sync > syncs_before)
                .map(|(_, emcy)| emcy),
        })
    }

    /// A walk's bound: room for every transition, with retries.
    fn walk_cycles(&self) -> u32 {
        self.config.transition_cycles.saturating_mul(4)
    }

    /// Enables operation, from any state; clears a latched stop first
    /// (fault reset is part of the walk when the drive is in fault).
    pub fn enable(&mut self) -> Result<Vec<State>, Cia402Error> {
        self.stop = None;
        // The walk sent SYNCs of its own: the next command starts a grid.
        self.next_cycle_at = None;
        self.last_heartbeat_ns = monotonic_ns();
        let seen = self.walk(Goal::OperationEnabled)?;
        // The fault the walk reset is over; only what comes after counts.
        self.stop = None;
        // The first cycle's setpoint starts from where the drive stands
        // now: its applied target, and its feed-forward's velocity. A walk
        // that found the drive enabled at once sent no target at all.
        self.target_counts = self.view.position_counts;
        self.velocity_counts = 0;
        self.controlword = Command::EnableOperation.controlword();
        self.in_operation = true;
        self.receive()?;
        if let Some((_, reason)) = &self.stop {
            return Err(Cia402Error::Stopped(reason.clone()));
        }
        Ok(seen)
    }

    /// Disables the drive (switch on disabled, each transition observed;
    /// a drive in fault is left in fault) and leaves it in NMT
    /// pre-operational.
    pub fn disable(&mut self) -> Result<Vec<State>, Cia402Error> {
        let seen = self.walk(Goal::Disabled)?;
        self.enter_pre_operational()?;
        Ok(seen)
    }

    fn enter_pre_operational(&mut self) -> Result<(), Cia402Error> {
        let command = nmt_frame(NmtCommand::EnterPreOperational, Some(self.config.node));
        Ok(self.bus.send(&command)?)
    }

    /// The disable walk over SDO, for a drive whose PDOs no longer answer
    /// (it dropped out of NMT operational, say). NMT pre-operational goes
    /// first: it reaches a stopped drive too, and ends the RPDOs, so no
    /// controlword of theirs undoes one written here. Each state is read
    /// from 0x6041 before the next controlword goes to 0x6040, so every
    /// transition is observed, as in the PDO walk.
    pub fn disable_over_sdo(&mut self) -> Result<Vec<State>, Cia402Error> {
        self.enter_pre_operational()?;
        let at_finish = |e| match e {
            Cia402Error::Sdo { what, source } => Cia402Error::SdoAtFinish { what, source },
            other => other,
        };
        let mut enabler = Enabler::new(Goal::Disabled);
        let cycle = Duration::from_secs_f64(self.config.cycle_s);
        for _ in 0..self.walk_cycles() {
            let statusword = self
                .read_u32("reading the statusword", Address::new(0x6041, 0))
                .map_err(at_finish)? as u16;
            match enabler.step(statusword) {
                Ok(Step::Reached) => return Ok(enabler.seen),
                Ok(Step::Send(controlword)) => self
                    .write(
                        "writing the controlword",
                        Address::new(0x6040, 0),
                        &controlword.to_le_bytes(),
                    )
                    .map_err(at_finish)?,
                Err(sw) => return Err(Cia402Error::Statusword(sw)),
            }
            std::thread::sleep(cycle);
        }
        Err(Cia402Error::Transition {
            goal: Goal::Disabled,
            cycles: self.walk_cycles(),
            seen: enabler.seen,
            emcy: None,
        })
    }

    fn io(&self, e: Cia402Error) -> PlatformError {
        PlatformError::Io {
            path: self.label.clone(),
            cause: std::io::Error::other(e.to_string()),
        }
    }

    fn axis_value(&self, command: &PlatformCommand) -> f64 {
        match self.config.axis {
            PlatformAxis::Pitch => command.pose.pitch,
            PlatformAxis::Surge => command.pose.surge,
            PlatformAxis::Heave => command.pose.heave,
        }
    }
}

/// Whether the command from sample `sequence` starts a CSP cycle, moving
/// `next` on to the next cycle's first sample. A stall that spans cycles
/// sends one SYNC late, not the missed ones back to back, and keeps the
/// grid. Sequences compare modulo 2^32, as the device counts them.
fn cycle_due(next: &mut Option<u32>, sequence: u32, per_cycle: u32) -> bool {
    let per_cycle = per_cycle.max(1);
    let due = next.is_none_or(|at| sequence.wrapping_sub(at) as i32 >= 0);
    if due {
        let at = next.unwrap_or(sequence);
        let cycles_passed = sequence.wrapping_sub(at) / per_cycle;
        *next = Some(at.wrapping_add((cycles_passed + 1).wrapping_mul(per_cycle)));
    }
    due
}

impl<B: CanBus> Platform for Cia402Platform<B> {
    /// One CSP cycle every `commands_per_cycle` samples, on the grid of
    /// the first command's sample. Counting commands instead would stretch
    /// the SYNC period whenever the loop withholds a backlog's commands.
    fn command(
        &mut self,
        sequence: u32,
        command: &PlatformCommand,
    ) -> Result<Delivery, PlatformError> {
        if !cycle_due(
            &mut self.next_cycle_at,
            sequence,
            self.config.commands_per_cycle,
        ) {
            return Ok(Delivery::Skipped);
        }
        // What the drive said since the last cycle first: an EMCY or a
        // fault latches the stop before another SYNC goes out, however
        // many commands the loop sends between its polls.
        self.receive().map_err(|e| self.io(e))?;
        // This SYNC applies the target the last cycle sent.
        let applied = f64::from(self.target_counts) / self.config.counts_per_unit;
        let target = self.axis_value(command);
        self.cycle(target).map_err(|e| self.io(e))?;
        Ok(Delivery::Synced {
            axis: self.config.axis.index(),
            position: applied,
            sync: self.syncs_sent,
            interpolated_over: self.config.commands_per_cycle,
        })
    }

    /// The lifecycle over the drive's own state machine: Enable walks to
    /// operation enabled (a fault reset on the way), Disable walks to
    /// switch on disabled and stays NMT operational (the run's
    /// [`finish`](Platform::finish) then ends it pre-operational), each
    /// state observed in the statusword; QuickStop and FaultReset are one
    /// cycle's controlword, the target held where the drive stands, their
    /// effect seen in later statuswords. A drive's identity is not the
    /// wire protocol's: RequestIdentity does nothing and
    /// [`PlatformStatus::identity`] stays `None`.
    fn control(&mut self, command: firmware_proto::PlatformCommand) -> Result<(), PlatformError> {
        use firmware_proto::PlatformCommand as Lifecycle;
        let hold_with = |master: &mut Self, command: Command| {
            master.controlword = command.controlword();
            master.target_counts = master.view.position_counts;
            master.velocity_counts = 0;
            master.send_cycle()
        };
        let result = match command {
            Lifecycle::Enable => self.enable().map(drop),
            Lifecycle::Disable => self.walk(Goal::Disabled).map(drop),
            Lifecycle::QuickStop => hold_with(self, Command::QuickStop),
            Lifecycle::FaultReset => {
                self.stop = None;
                hold_with(self, Command::FaultReset)
            }
            Lifecycle::RequestIdentity => Ok(()),
        };
        result.map_err(|e| self.io(e))
    }

    /// The host makes the SYNC, so a target is never late at the drive; a
    /// cycle the host skips holds the last target.
    fn drops_late_setpoints(&self) -> bool {
        false
    }

    /// Its feedback counts SYNCs.
    fn reports_on_sample_clock(&self) -> bool {
        false
    }

    /// Disables the drive, so that no target stays in force once the
    /// master is gone. A drive in fault stays there, for the operator to
    /// read (the walk does not reset it). A walk that does not get there
    /// over PDO (no TPDO answers a drive that left NMT operational) is
    /// made again over SDO.
    fn finish(&mut self) -> Result<Option<String>, PlatformError> {
        let (seen, over_sdo) = match self.disable() {
            Ok(seen) => (seen, None),
            Err(pdo @ Cia402Error::Transition { .. }) => match self.disable_over_sdo() {
                Ok(seen) => (seen, Some(pdo)),
                Err(sdo) => {
                    return Err(self.io(Cia402Error::NotDisabled {
                        pdo: Box::new(pdo),
                        sdo: Box::new(sdo),
                    }));
                }
            },
            Err(e) => return Err(self.io(e)),
        };
        let (how, why_sdo) = match &over_sdo {
            Some(pdo) => (" over SDO", format!(" (over PDO: {pdo})")),
            None => ("", String::new()),
        };
        Ok(Some(if seen.last() == Some(&State::Fault) {
            let why = self
                .fault_text()
                .unwrap_or_else(|| "no stop latched".into());
            format!("the drive is left in fault, and pre-operational{why_sdo}: {why}")
        } else {
            format!("the drive is disabled{how} through {seen:?}, and pre-operational{why_sdo}")
        }))
    }

    fn fault_text(&self) -> Option<String> {
        // The SYNCs answered tell the drive's lag from the master's: a
        // drive not run for a few cycles answers its fault's SYNC late.
        self.stop.as_ref().map(|(sync, reason)| {
            let answered = sync.saturating_sub(self.unanswered_at_stop);
            format!("{reason} (at SYNC {sync}, the drive had answered {answered})")
        })
    }

    fn poll(&mut self) -> Result<&PlatformStatus, PlatformError> {
        self.receive().map_err(|e| self.io(e))?;
        let scale = 1.0 / self.config.counts_per_unit;
        let axis = self.config.axis.index();
        let mut position = [0f32; 3];
        let mut following_error = [0f32; 3];
        position[axis] = (f64::from(self.view.position_counts) * scale) as f32;
        following_error[axis] = (f64::from(self.view.following_error_counts) * scale) as f32;
        self.status.feedback = Some(PlatformFeedback {
            // The SYNC the TPDO answered: the drive sends it at the SYNC.
            sequence: self.view.last_tpdo_sync as u32,
            device_time_us: (self.view.last_tpdo_sync as f64 * self.config.cycle_s * 1e6) as u64,
            position,
            velocity: [0.0; 3],
            following_error,
        });
        let (state, fault_code) = match (&self.stop, self.view.state) {
            (Some((_, reason)), _) => (DriveState::Fault, reason.code()),
            (None, Some(State::OperationEnabled)) => (DriveState::Enabled, 0),
            (None, Some(State::QuickStopActive)) => (DriveState::QuickStopActive, 0),
            (None, Some(State::Fault | State::FaultReactionActive)) => (DriveState::Fault, 0x1000),
            (None, _) => (DriveState::Disabled, 0),
        };
        // The loop's watchdog wants a counter that moves while the drive
        // answers: the TPDOs received.
        self.status.heartbeat = Some(PlatformHeartbeat {
            counter: self.view.tpdos as u32,
            state,
            fault_code,
        });
        self.status.messages = self.view.tpdos;
        Ok(&self.status)
    }
}

#[cfg(test)]
mod tests {
    use super::{Cia402Config, Cia402Error, Cia402Platform, StopReason, cycle_due};
    use crate::canopen::bus::{CanBus, memory_bus_pair};
    use crate::canopen::cia301::{CanFrame, Emcy, NodeId, emcy_id, tpdo_id};

    /// A walk that times out names what the drive said during it: here
    /// an EMCY, and no TPDO at all.
    #[test]
    fn a_walk_that_times_out_names_the_emcy_sent_during_it() {
        let node = NodeId::new(5).unwrap();
        let mut config = Cia402Config::pitch(node, 1e5);
        config.transition_cycles = 2;
        let (bus, mut drive_end) = memory_bus_pair();
        let load = config.bus_plan().check().unwrap();
        let mut master = Cia402Platform::unstarted(bus, "memory", config, load);
        let emcy = Emcy {
            error_code: 0x3210,
            error_register: 0x05,
            manufacturer: [0; 5],
        };
        drive_end.send(&emcy.frame(node)).unwrap();
        // The reset that may follow says nothing of why.
        let reset = Emcy {
            error_code: 0,
            ..emcy
        };
        drive_end.send(&reset.frame(node)).unwrap();
        let error = master.enable().unwrap_err();
        let Cia402Error::Transition {
            seen, emcy: got, ..
        } = &error
        else {
            panic!("{error}");
        };
        assert_eq!((seen.as_slice(), *got), (&[][..], Some(emcy)));
        let text = error.to_string();
        assert!(
            text.contains(
                "within 8 cycles; no TPDO answered its SYNCs; during the walk the drive sent EMCY 0x3210"
            ),
            "{text}"
        );
        // An EMCY from before the walk is not blamed on it.
        let error = master.enable().unwrap_err();
        assert!(
            matches!(error, Cia402Error::Transition { emcy: None, .. }),
            "{error}"
        );
    }

    /// A TPDO or EMCY of the drive's that does not decode stops the drive:
    /// a TPDO1 not counted would put every later position on the wrong
    /// SYNC. A well-formed one after it does not clear the stop.
    #[test]
    fn a_drive_frame_that_does_not_decode_latches_a_stop() {
        let node = NodeId::new(5).unwrap();
        let config = Cia402Config::pitch(node, 1e5);
        for (id, data, code) in [
            (tpdo_id(node, 0).unwrap(), &[0x27, 0, 0, 0, 0][..], 0x8210),
            (tpdo_id(node, 1).unwrap(), &[0, 0][..], 0x8210),
            (emcy_id(node), &[0x10, 0x43, 0x01][..], 0x8200),
        ] {
            let (bus, _drive_end) = memory_bus_pair();
            let load = config.bus_plan().check().unwrap();
            let mut master = Cia402Platform::unstarted(bus, "memory", config.clone(), load);
            master.take(&CanFrame::new(id, data).unwrap());
            let (_, reason) = master.stopped().expect("a stop").clone();
            assert_eq!(
                reason,
                StopReason::BadFrame {
                    id,
                    len: data.len()
                }
            );
            assert_eq!(reason.code(), code);
            let whole = [0x37, 0x02, 0, 0, 0, 0];
            master.take(&CanFrame::new(tpdo_id(node, 0).unwrap(), &whole).unwrap());
            assert_eq!(master.stopped().map(|(_, r)| r), Some(&reason));
        }
    }

    fn cycles(sequences: impl IntoIterator<Item = u32>, per_cycle: u32) -> Vec<u32> {
        let mut next = None;
        sequences
            .into_iter()
            .filter(|&s| cycle_due(&mut next, s, per_cycle))
            .collect()
    }

    #[test]
    fn every_command_sent_keeps_one_cycle_in_per_cycle_samples() {
        let due = cycles(0..100, 10);
        assert_eq!(due, (0..100).step_by(10).collect::<Vec<_>>());
        // The grid is the first command's, wherever the stream started.
        assert_eq!(cycles(7..40, 10), [7, 17, 27, 37]);
    }

    /// A backlog's commands withheld (only every third sent) must not
    /// stretch the SYNC period: counting commands gave 4 cycles here.
    #[test]
    fn withheld_commands_do_not_stretch_the_cycle() {
        let due = cycles((0..100).step_by(3), 10);
        assert_eq!(due, [0, 12, 21, 30, 42, 51, 60, 72, 81, 90]);
    }

    /// A stall over several cycles sends one late SYNC and keeps the
    /// grid: the next is due at the grid's next point, not a cycle on.
    #[test]
    fn a_stall_over_cycles_sends_one_late_cycle_on_the_grid() {
        let sequences = (0..25).chain(57..75);
        assert_eq!(cycles(sequences, 10), [0, 10, 20, 57, 60, 70]);
    }

    #[test]
    fn the_device_sequence_wraps() {
        let start = u32::MAX - 14;
        let sequences = (0..40u32).map(|k| start.wrapping_add(k));
        let due = cycles(sequences, 10);
        assert_eq!(
            due,
            [
                start,
                start.wrapping_add(10),
                start.wrapping_add(20),
                start.wrapping_add(30)
            ]
        );
    }
}
