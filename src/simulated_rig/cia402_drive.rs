//! A simulated CiA 402 servo drive: the object dictionary, NMT with
//! boot-up and heartbeat, the SDO server, PDO mapping through SDO, SYNC
//! counting, the power state machine, a second-order servo and injectable
//! faults with EMCY. Sans-I/O ([`SimDrive`]); [`serve`] runs it on a bus,
//! and `tether mock-cia402` runs that as its own process.
//!
//! Timing follows CSP: a setpoint received after SYNC k is applied at
//! SYNC k+1, where the TPDOs sample the drive; the servo then integrates
//! one communication cycle (0x1006) toward it. The model advances by SYNC,
//! not by the wall clock, so a slow host changes no result.

use std::time::Duration;

use crate::canopen::bus::CanBus;
use crate::canopen::cia301::{
    AbortCode, Address, CanFrame, Emcy, MappingEntry, NmtCommand, NmtState, NodeId,
    ObjectDictionary, PDO_INVALID, SYNC_COUNTER_OVERFLOWS, SdoServer, cob, decode_nmt, decode_sync,
    heartbeat_frame, rpdo_id, tpdo_id, unpack_pdo,
};
use crate::canopen::cia402::{
    Command, MODE_CSP, State, decode_controlword, statusword_state_bits, sw, transition,
};
use crate::clock::monotonic_ns;

/// A second-order position servo with velocity feed-forward `v`:
/// x'' = wn^2 (r - x) + 2 zeta wn (v - x').
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ServoModel {
    pub natural_hz: f64,
    pub damping: f64,
    pub position: f64,
    pub velocity: f64,
}

impl ServoModel {
    pub fn new(natural_hz: f64, damping: f64, position: f64) -> Self {
        Self {
            natural_hz,
            damping,
            position,
            velocity: 0.0,
        }
    }

    /// Advances `dt` toward the constant target `r` (RK4, 20 substeps).
    pub fn step(&mut self, dt: f64, r: f64) {
        self.step_with_velocity(dt, r, 0.0);
    }

    /// The same with a velocity feed-forward `vff` (0x60B1), held over `dt`.
    pub fn step_with_velocity(&mut self, dt: f64, r: f64, vff: f64) {
        let wn = 2.0 * std::f64::consts::PI * self.natural_hz;
        let z = self.damping;
        let f = |x: f64, v: f64| (v, wn * wn * (r - x) + 2.0 * z * wn * (vff - v));
        let h = dt / 20.0;
        for _ in 0..20 {
            let (x, v) = (self.position, self.velocity);
            let (k1x, k1v) = f(x, v);
            let (k2x, k2v) = f(x + 0.5 * h * k1x, v + 0.5 * h * k1v);
            let (k3x, k3v) = f(x + 0.5 * h * k2x, v + 0.5 * h * k2v);
            let (k4x, k4v) = f(x + h * k3x, v + h * k3v);
            self.position += h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x);
            self.velocity += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
        }
    }
}

/// A fault to inject: at SYNC number `at_sync` (counted from NMT start),
/// EMCY `code`, and the drive faults.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DriveFault {
    pub at_sync: u64,
    pub code: u16,
}

impl DriveFault {
    /// `SYNC:CODE`, e.g. `3000:0x4310`.
    pub fn parse(text: &str) -> Result<Self, ArgumentError> {
        let (at, code) = text.split_once(':').ok_or_else(|| ArgumentError::Form {
            text: text.to_string(),
            form: "SYNC:CODE, e.g. 3000:0x4310",
        })?;
        let at_sync = at.trim().parse().map_err(|e| ArgumentError::Number {
            text: at.to_string(),
            problem: e,
        })?;
        let code = parse_u32(code)?;
        let code = u16::try_from(code).map_err(|_| ArgumentError::Beyond16Bits(code))?;
        Ok(Self { at_sync, code })
    }
}

/// A drive option that does not read.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ArgumentError {
    #[error("{text:?}: expected {form}")]
    Form { text: String, form: &'static str },
    #[error("{text:?}: {problem}")]
    Number {
        text: String,
        problem: std::num::ParseIntError,
    },
    #[error("{0:#x} does not fit 16 bits")]
    Beyond16Bits(u32),
}

/// A decimal or `0x` hexadecimal number.
pub fn parse_u32(text: &str) -> Result<u32, ArgumentError> {
    let t = text.trim();
    match t.strip_prefix("0x").or_else(|| t.strip_prefix("0X")) {
        Some(hex) => u32::from_str_radix(hex, 16),
        None => t.parse(),
    }
    .map_err(|problem| ArgumentError::Number {
        text: t.to_string(),
        problem,
    })
}

#[derive(Clone, Debug, PartialEq)]
pub struct DriveConfig {
    pub node: NodeId,
    pub servo_hz: f64,
    pub damping: f64,
    pub initial_counts: i32,
    pub faults: Vec<DriveFault>,
    /// Objects the drive refuses to map (abort 0x06040041).
    pub refuse_mapping: Vec<u16>,
    /// Writes the drive answers with an abort, as a misconfigured drive.
    pub abort_writes: Vec<(Address, AbortCode)>,
    /// 0x6061 ignores 0x6060 (a drive without CSP).
    pub ignore_mode: bool,
    /// The motor is someone else's to move: a simulated balance carrying
    /// the stage steps it on its sample clock from
    /// [`SimDrive::position_loop_tick`] and reports it back through
    /// [`SimDrive::set_stage`], so the insect feels what the drive does.
    pub external_stage: bool,
}

impl DriveConfig {
    pub fn new(node: NodeId) -> Self {
        Self {
            node,
            // As the simulated rig's pitch stage (ServoConfig::pitch_stage).
            servo_hz: 100.0,
            damping: 0.7,
            initial_counts: 0,
            faults: Vec::new(),
            refuse_mapping: Vec::new(),
            abort_writes: Vec::new(),
            ignore_mode: false,
            external_stage: false,
        }
    }
}

/// Vendor objects: the drive's own counts, read over SDO by tests.
pub mod vendor {
    /// SYNCs received while operational.
    pub const SYNCS: u16 = 0x2100;
    /// SYNCs lost, by gaps in the SYNC counter.
    pub const MISSED_SYNCS: u16 = 0x2101;
    /// SYNCs in operation enabled without a fresh RPDO since the last.
    pub const STALE_SETPOINTS: u16 = 0x2102;
    /// SYNC intervals longer than 1.5 periods of 0x1006 (wall clock).
    pub const LATE_SYNCS: u16 = 0x2103;
    /// Writing a code injects that fault at the next SYNC.
    pub const INJECT_FAULT: u16 = 0x2200;
    /// Writing 1 trips the drive's quick-stop input at the next SYNC:
    /// operation enabled goes to quick stop active with no fault.
    pub const QUICK_STOP_INPUT: u16 = 0x2201;
    /// A communication error, handled as CiA 301's error behaviour
    /// (0x1029:01) says for the value written: 0 drops the drive to NMT
    /// pre-operational (no SYNC, no PDO, SDO still answered), 1 changes
    /// nothing, 2 stops it (NMT commands and its heartbeat only).
    pub const COMMUNICATION_ERROR: u16 = 0x2202;
}

#[derive(Clone, Debug)]
struct Pdo {
    cob_id: u32,
    transmission: u8,
    count: u8,
    entries: [u32; 8],
}

impl Pdo {
    fn new(cob_id: u16, first: Option<MappingEntry>) -> Self {
        let mut entries = [0u32; 8];
        if let Some(e) = first {
            entries[0] = e.raw();
        }
        Self {
            cob_id: u32::from(cob_id),
            transmission: 0xff,
            count: u8::from(first.is_some()),
            entries,
        }
    }
    fn valid(&self) -> bool {
        self.cob_id & PDO_INVALID == 0 && self.count > 0
    }
    fn mapping(&self) -> Vec<MappingEntry> {
        self.entries[..usize::from(self.count)]
            .iter()
            .map(|r| MappingEntry::from_raw(*r))
            .collect()
    }
}

/// The drive's counts, as reported on exit.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DriveCounts {
    pub syncs: u32,
    pub missed_syncs: u32,
    pub stale_setpoints: u32,
    pub late_syncs: u32,
    pub faults: u32,
    pub emcys: u32,
}

/// The object dictionary and everything it reflects.
struct Od {
    config: DriveConfig,
    nmt: NmtState,
    state: State,
    error_register: u8,
    error_code: u16,
    sync_period_us: u32,
    /// 0x1019: the SYNC counter's overflow; 0 for SYNCs without data.
    sync_overflow: u8,
    heartbeat_ms: u16,
    rpdo: [Pdo; 2],
    tpdo: [Pdo; 2],
    controlword: u16,
    last_controlword: u16,
    /// An SDO wrote the controlword: outside NMT operational the state
    /// machine reads it at once, since no SYNC comes there.
    controlword_by_sdo: bool,
    mode: i8,
    target: i32,
    velocity_offset: i32,
    following_error_window: u32,
    limits: [i32; 2],
    interpolation: (u8, i8),
    servo: ServoModel,
    counts: DriveCounts,
    pending_fault: Option<u16>,
    pending_quick_stop: bool,
    limit_active: bool,
}

fn int(v: &[u8], n: usize) -> Result<i64, AbortCode> {
    if v.len() != n {
        return Err(if v.len() > n {
            AbortCode(0x0607_0012)
        } else {
            AbortCode(0x0607_0013)
        });
    }
    let mut raw = [0u8; 8];
    raw[..n].copy_from_slice(v);
    Ok(i64::from_le_bytes(raw))
}

impl Od {
    fn new(config: DriveConfig) -> Self {
        let node = config.node;
        let servo = ServoModel::new(
            config.servo_hz,
            config.damping,
            f64::from(config.initial_counts),
        );
        let mut od = Self {
            config,
            nmt: NmtState::PreOperational,
            state: State::NotReadyToSwitchOn,
            error_register: 0,
            error_code: 0,
            sync_period_us: 0,
            sync_overflow: 0,
            heartbeat_ms: 0,
            rpdo: [
                Pdo::new(
                    rpdo_id(node, 0).unwrap_or(0),
                    Some(MappingEntry::new(0x6040, 0, 16)),
                ),
                Pdo::new(rpdo_id(node, 1).unwrap_or(0), None),
            ],
            tpdo: [
                Pdo::new(
                    tpdo_id(node, 0).unwrap_or(0),
                    Some(MappingEntry::new(0x6041, 0, 16)),
                ),
                Pdo::new(tpdo_id(node, 1).unwrap_or(0), None),
            ],
            controlword: 0,
            last_controlword: 0,
            controlword_by_sdo: false,
            mode: 0,
            target: 0,
            velocity_offset: 0,
            following_error_window: 0,
            limits: [i32::MIN, i32::MAX],
            interpolation: (1, -3),
            servo,
            counts: DriveCounts::default(),
            pending_fault: None,
            pending_quick_stop: false,
            limit_active: false,
        };
        od.target = od.actual();
        od
    }

    fn actual(&self) -> i32 {
        self.servo
            .position
            .round()
            .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
    }

    fn statusword(&self) -> u16 {
        let mut s = statusword_state_bits(self.state) | sw::REMOTE;
        if !matches!(
            self.state,
            State::NotReadyToSwitchOn | State::SwitchOnDisabled
        ) {
            s |= sw::VOLTAGE_ENABLED;
        }
        if self.state == State::OperationEnabled && self.mode_display() == MODE_CSP {
            s |= sw::DRIVE_FOLLOWS;
        }
        if self.limit_active {
            s |= sw::INTERNAL_LIMIT;
        }
        if self.error_code == 0x8611 {
            s |= sw::FOLLOWING_ERROR;
        }
        s
    }

    fn mode_display(&self) -> i8 {
        if self.config.ignore_mode {
            0
        } else {
            self.mode
        }
    }

    fn following_error(&self) -> i32 {
        self.target.saturating_sub(self.actual())
    }

    /// Whether `index` may be mapped, and in which direction.
    fn mappable(&self, index: u16, sub: u8, receive: bool) -> Result<u8, AbortCode> {
        if self.config.refuse_mapping.contains(&index) {
            return Err(AbortCode::NOT_MAPPABLE);
        }
        let (bits, rx) = match (index, sub) {
            (0x6040, 0) => (16, true),
            (0x607a, 0) => (32, true),
            (0x60b1, 0) => (32, true),
            (0x60b2, 0) => (16, true),
            (0x6041, 0) => (16, false),
            (0x6064, 0) => (32, false),
            (0x60f4, 0) => (32, false),
            (0x6061, 0) => (8, false),
            (0x603f, 0) => (16, false),
            _ => {
                return Err(match self.read_value(Address::new(index, sub)) {
                    Ok(_) => AbortCode::NOT_MAPPABLE,
                    Err(e) => e,
                });
            }
        };
        if rx != receive {
            return Err(AbortCode::NOT_MAPPABLE);
        }
        Ok(bits)
    }

    fn read_value(&self, a: Address) -> Result<Vec<u8>, AbortCode> {
        let pdo = |list: &[Pdo; 2], base: u16, mapping: bool| -> Result<Vec<u8>, AbortCode> {
            let p = list
                .get(usize::from(a.index - base))
                .ok_or(AbortCode::NO_OBJECT)?;
            Ok(match (mapping, a.sub) {
                (false, 0) => vec![2],
                (false, 1) => p.cob_id.to_le_bytes().to_vec(),
                (false, 2) => vec![p.transmission],
                (true, 0) => vec![p.count],
                (true, s @ 1..=8) => p.entries[usize::from(s - 1)].to_le_bytes().to_vec(),
                _ => return Err(AbortCode::NO_SUBINDEX),
            })
        };
        let c = &self.counts;
        Ok(match (a.index, a.sub) {
            (0x1000, 0) => 0x0002_0192u32.to_le_bytes().to_vec(),
            (0x1001, 0) => vec![self.error_register],
            (0x1006, 0) => self.sync_period_us.to_le_bytes().to_vec(),
            (0x1019, 0) => vec![self.sync_overflow],
            (0x1008, 0) => b"tether simulated CiA 402 drive".to_vec(),
            (0x1017, 0) => self.heartbeat_ms.to_le_bytes().to_vec(),
            (0x1018, 0) => vec![1],
            (0x1018, 1) => 0x0000_7e7eu32.to_le_bytes().to_vec(),
            (0x1400..=0x1401, _) => return pdo(&self.rpdo, 0x1400, false),
            (0x1600..=0x1601, _) => return pdo(&self.rpdo, 0x1600, true),
            (0x1800..=0x1801, _) => return pdo(&self.tpdo, 0x1800, false),
            (0x1a00..=0x1a01, _) => return pdo(&self.tpdo, 0x1a00, true),
            (0x603f, 0) => self.error_code.to_le_bytes().to_vec(),
            (0x6040, 0) => self.controlword.to_le_bytes().to_vec(),
            (0x6041, 0) => self.statusword().to_le_bytes().to_vec(),
            (0x6060, 0) => self.mode.to_le_bytes().to_vec(),
            (0x6061, 0) => self.mode_display().to_le_bytes().to_vec(),
            (0x6064, 0) => self.actual().to_le_bytes().to_vec(),
            (0x6065, 0) => self.following_error_window.to_le_bytes().to_vec(),
            (0x607a, 0) => self.target.to_le_bytes().to_vec(),
            (0x607d, 0) => vec![2],
            (0x607d, s @ 1..=2) => self.limits[usize::from(s - 1)].to_le_bytes().to_vec(),
            (0x60c2, 0) => vec![2],
            (0x60c2, 1) => vec![self.interpolation.0],
            (0x60c2, 2) => self.interpolation.1.to_le_bytes().to_vec(),
            (0x60f4, 0) => self.following_error().to_le_bytes().to_vec(),
            (0x60b1, 0) => self.velocity_offset.to_le_bytes().to_vec(),
            (0x60b2, 0) => 0i16.to_le_bytes().to_vec(),
            (vendor::SYNCS, 0) => c.syncs.to_le_bytes().to_vec(),
            (vendor::MISSED_SYNCS, 0) => c.missed_syncs.to_le_bytes().to_vec(),
            (vendor::STALE_SETPOINTS, 0) => c.stale_setpoints.to_le_bytes().to_vec(),
            (vendor::LATE_SYNCS, 0) => c.late_syncs.to_le_bytes().to_vec(),
            (0x1000..=0x1fff | 0x6000..=0x6fff | 0x2000..=0x2fff, 0) => {
                return Err(AbortCode::NO_OBJECT);
            }
            (0x1000 | 0x1001 | 0x1006 | 0x1008 | 0x1017 | 0x1019 | 0x6040 | 0x6041 | 0x6060, _) => {
                return Err(AbortCode::NO_SUBINDEX);
            }
            _ => return Err(AbortCode::NO_OBJECT),
        })
    }

    fn write_pdo(
        &mut self,
        a: Address,
        v: &[u8],
        receive: bool,
        mapping: bool,
    ) -> Result<(), AbortCode> {
        let base = match (receive, mapping) {
            (true, false) => 0x1400,
            (true, true) => 0x1600,
            (false, false) => 0x1800,
            (false, true) => 0x1a00,
        };
        let n = usize::from(a.index - base);
        if n >= 2 {
            return Err(AbortCode::NO_OBJECT);
        }
        let (invalid, count) = {
            let p = if receive {
                &self.rpdo[n]
            } else {
                &self.tpdo[n]
            };
            (p.cob_id & PDO_INVALID != 0, p.count)
        };
        match (mapping, a.sub) {
            (false, 1) => {
                let raw = int(v, 4)? as u32;
                let p = if receive {
                    &mut self.rpdo[n]
                } else {
                    &mut self.tpdo[n]
                };
                p.cob_id = raw;
            }
            (false, 2) => {
                let t = int(v, 1)? as u8;
                if !receive && !(1..=240).contains(&t) {
                    // This drive has synchronous TPDOs only.
                    return Err(AbortCode::INVALID_VALUE);
                }
                let p = if receive {
                    &mut self.rpdo[n]
                } else {
                    &mut self.tpdo[n]
                };
                p.transmission = t;
            }
            (true, 0) => {
                let k = int(v, 1)? as u8;
                if !invalid {
                    return Err(AbortCode::DEVICE_STATE);
                }
                if k > 8 {
                    return Err(AbortCode::VALUE_TOO_HIGH);
                }
                let p = if receive {
                    &self.rpdo[n]
                } else {
                    &self.tpdo[n]
                };
                let bits: u32 = p.entries[..usize::from(k)]
                    .iter()
                    .map(|r| u32::from(MappingEntry::from_raw(*r).bits))
                    .sum();
                if bits > 64 {
                    return Err(AbortCode::PDO_TOO_LONG);
                }
                let p = if receive {
                    &mut self.rpdo[n]
                } else {
                    &mut self.tpdo[n]
                };
                p.count = k;
            }
            (true, s @ 1..=8) => {
                if !invalid || count != 0 {
                    return Err(AbortCode::DEVICE_STATE);
                }
                let e = MappingEntry::from_raw(int(v, 4)? as u32);
                let bits = self.mappable(e.address.index, e.address.sub, receive)?;
                if bits != e.bits {
                    return Err(AbortCode(0x0604_0043));
                }
                let p = if receive {
                    &mut self.rpdo[n]
                } else {
                    &mut self.tpdo[n]
                };
                p.entries[usize::from(s - 1)] = e.raw();
            }
            (_, 0) => return Err(AbortCode::READ_ONLY),
            _ => return Err(AbortCode::NO_SUBINDEX),
        }
        Ok(())
    }

    /// An object written by SDO or an RPDO.
    fn write_value(&mut self, a: Address, v: &[u8]) -> Result<(), AbortCode> {
        if let Some((_, code)) = self.config.abort_writes.iter().find(|(w, _)| *w == a) {
            return Err(*code);
        }
        match (a.index, a.sub) {
            (0x1006, 0) => self.sync_period_us = int(v, 4)? as u32,
            // CiA 301: only while the SYNC cycle is stopped (0x1006 = 0).
            (0x1019, 0) if self.sync_period_us != 0 => return Err(AbortCode::DEVICE_STATE),
            (0x1019, 0) => match int(v, 1)? as u8 {
                c if c == 0 || SYNC_COUNTER_OVERFLOWS.contains(&c) => self.sync_overflow = c,
                _ => return Err(AbortCode::INVALID_VALUE),
            },
            (0x1017, 0) => self.heartbeat_ms = int(v, 2)? as u16,
            (0x1400..=0x1401, _) => return self.write_pdo(a, v, true, false),
            (0x1600..=0x1601, _) => return self.write_pdo(a, v, true, true),
            (0x1800..=0x1801, _) => return self.write_pdo(a, v, false, false),
            (0x1a00..=0x1a01, _) => return self.write_pdo(a, v, false, true),
            (0x6040, 0) => self.controlword = int(v, 2)? as u16,
            (0x6060, 0) => {
                let m = int(v, 1)? as u8 as i8;
                if m != 0 && m != MODE_CSP {
                    return Err(AbortCode::INVALID_VALUE);
                }
                self.mode = m;
            }
            (0x6065, 0) => self.following_error_window = int(v, 4)? as u32,
            (0x607a, 0) => self.target = int(v, 4)? as i32,
            (0x607d, s @ 1..=2) => self.limits[usize::from(s - 1)] = int(v, 4)? as i32,
            (0x60c2, 1) => self.interpolation.0 = int(v, 1)? as u8,
            (0x60c2, 2) => self.interpolation.1 = int(v, 1)? as u8 as i8,
            (0x60b1, 0) => self.velocity_offset = int(v, 4)? as i32,
            (0x60b2, 0) => {
                int(v, 2)?;
            }
            (vendor::INJECT_FAULT, 0) => self.pending_fault = Some(int(v, 2)? as u16),
            (vendor::QUICK_STOP_INPUT, 0) => self.pending_quick_stop = int(v, 1)? == 1,
            (vendor::COMMUNICATION_ERROR, 0) => match int(v, 1)? {
                0 if self.nmt == NmtState::Operational => self.nmt = NmtState::PreOperational,
                0 | 1 => {}
                2 => self.nmt = NmtState::Stopped,
                _ => return Err(AbortCode::INVALID_VALUE),
            },
            _ => {
                return Err(match self.read_value(a) {
                    Ok(_) => AbortCode::READ_ONLY,
                    Err(e) => e,
                });
            }
        }
        Ok(())
    }

    fn mapped_value(&self, e: &MappingEntry) -> i64 {
        let raw = self.read_value(e.address).unwrap_or_default();
        let mut b = [0u8; 8];
        let n = raw.len().min(8);
        b[..n].copy_from_slice(&raw[..n]);
        let shift = 64 - 8 * n.max(1) as u32;
        (i64::from_le_bytes(b) << shift) >> shift
    }
}

impl ObjectDictionary for Od {
    fn read(&mut self, a: Address) -> Result<Vec<u8>, AbortCode> {
        self.read_value(a)
    }
    /// An SDO's write; an RPDO's goes straight to `write_value`.
    fn write(&mut self, a: Address, v: &[u8]) -> Result<(), AbortCode> {
        self.write_value(a, v)?;
        self.controlword_by_sdo |= a == Address::new(0x6040, 0);
        Ok(())
    }
}

/// The simulated drive, sans I/O: frames in, frames out.
pub struct SimDrive {
    od: Od,
    sdo: SdoServer,
    /// Received since the last SYNC: (RPDO number, values).
    pending_rpdo: Vec<(usize, Vec<i64>)>,
    last_sync_counter: Option<u8>,
    last_sync_ns: Option<u64>,
    next_heartbeat_ns: u64,
    booted: bool,
    /// An external stage's position-loop reference: from where it stood
    /// at the last SYNC toward that SYNC's target, over one cycle.
    ramp: Ramp,
}

/// The reference's way from `from` to the target (counts): `ticks` of
/// the position loop taken, of the cycle's `of`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Ramp {
    from: f64,
    ticks: u32,
    of: u32,
}

impl SimDrive {
    pub fn new(config: DriveConfig) -> Self {
        let node = config.node;
        Self {
            od: Od::new(config),
            sdo: SdoServer::new(node),
            pending_rpdo: Vec::new(),
            last_sync_counter: None,
            last_sync_ns: None,
            next_heartbeat_ns: 0,
            booted: false,
            ramp: Ramp {
                from: 0.0,
                ticks: 1,
                of: 1,
            },
        }
    }

    pub fn node(&self) -> NodeId {
        self.od.config.node
    }
    pub fn state(&self) -> State {
        self.od.state
    }
    pub fn nmt(&self) -> NmtState {
        self.od.nmt
    }
    pub fn counts(&self) -> DriveCounts {
        self.od.counts
    }
    pub fn position_counts(&self) -> f64 {
        self.od.servo.position
    }

    /// One tick of the external stage's position loop, `tick_s` long:
    /// where it drives the motor, counts. While CSP runs that is the
    /// SYNC's target interpolated linearly over the cycle (0x60C2) from
    /// where the reference stood at the SYNC, as CSP drives interpolate
    /// between the master's targets, so a setpoint never steps the
    /// servo's acceleration; in a quick stop the motor's own position;
    /// `None` when the power stage is off.
    pub fn position_loop_tick(&mut self, tick_s: f64) -> Option<f64> {
        self.ramp.of = self.cycle_ticks(tick_s);
        match self.od.state {
            State::OperationEnabled if self.od.mode_display() == MODE_CSP => {
                self.ramp.ticks = self.ramp.ticks.saturating_add(1).min(self.ramp.of);
                self.reference()
            }
            State::QuickStopActive => Some(self.od.servo.position),
            _ => None,
        }
    }

    /// A drive moving an external stage, enabled in CSP at target 0 with
    /// a cycle of `sync_period_us`: for tests of what follows a SYNC.
    #[cfg(test)]
    pub(crate) fn external_stage_in_csp(sync_period_us: u32) -> Self {
        let mut config = DriveConfig::new(NodeId::new(5).expect("a valid node"));
        config.external_stage = true;
        let mut drive = SimDrive::new(config);
        let enable = Command::EnableOperation.controlword();
        let od = &mut drive.od;
        od.nmt = NmtState::Operational;
        od.state = State::OperationEnabled;
        od.mode = MODE_CSP;
        od.sync_period_us = sync_period_us;
        od.controlword = enable;
        od.last_controlword = enable;
        od.target = 0;
        drive
    }

    /// A SYNC that applies `target`, as the RPDO before it would have.
    #[cfg(test)]
    pub(crate) fn sync_to(&mut self, target: i32) {
        self.on_sync(None, 0, &mut Vec::new());
        self.od.target = target;
    }

    /// Position-loop ticks in a communication cycle (0x1006; 1 ms unset).
    fn cycle_ticks(&self, tick_s: f64) -> u32 {
        let cycle_s = match self.od.sync_period_us {
            0 => 1e-3,
            us => f64::from(us) * 1e-6,
        };
        (cycle_s / tick_s).round().clamp(1.0, f64::from(u32::MAX)) as u32
    }

    /// Where the reference stands on its ramp, while CSP runs.
    fn reference(&self) -> Option<f64> {
        let running =
            self.od.state == State::OperationEnabled && self.od.mode_display() == MODE_CSP;
        running.then(|| {
            let target = f64::from(self.od.target);
            let Ramp { from, ticks, of } = self.ramp;
            from + (target - from) * f64::from(ticks.min(of)) / f64::from(of.max(1))
        })
    }

    /// The externally moved motor's state: what 0x6064 and 0x60F4 report
    /// at the next SYNC.
    pub fn set_stage(&mut self, position_counts: f64, velocity_counts_per_s: f64) {
        self.od.servo.position = position_counts;
        self.od.servo.velocity = velocity_counts_per_s;
    }

    fn emcy(&mut self, code: u16, register: u8, out: &mut Vec<CanFrame>) {
        self.od.error_code = code;
        self.od.error_register = register;
        self.od.counts.emcys += 1;
        // The manufacturer bytes carry the SYNC count of the event, so a
        // test can measure how fast the master stopped.
        let s = self.od.counts.syncs.to_le_bytes();
        let emcy = Emcy {
            error_code: code,
            error_register: register,
            manufacturer: [s[0], s[1], s[2], s[3], 0],
        };
        out.push(emcy.frame(self.node()));
    }

    fn fault(&mut self, code: u16, out: &mut Vec<CanFrame>) {
        if matches!(self.od.state, State::Fault | State::FaultReactionActive) {
            return;
        }
        self.od.counts.faults += 1;
        self.od.state = State::FaultReactionActive;
        let class = match code >> 12 {
            0x2 => 0x02,
            0x3 => 0x04,
            0x4 => 0x08,
            0x8 => 0x10,
            _ => 0x80,
        };
        self.emcy(code, 0x01 | class, out);
    }

    /// Boot-up: (re)initialisation ends in pre-operational with the boot-up
    /// message. As CiA 301 has it, a reset of communication returns only
    /// the communication area (0x1000–0x1FFF) to its power-on values; a
    /// reset of the application (`application`) returns everything, the
    /// 402 side with it. The motor stays where it is either way.
    fn reset(&mut self, application: bool, out: &mut Vec<CanFrame>) {
        let fresh = Od::new(self.od.config.clone());
        if application {
            let (servo, counts) = (self.od.servo, self.od.counts);
            self.od = fresh;
            self.od.servo = servo;
            self.od.servo.velocity = 0.0;
            self.od.target = self.od.actual();
            self.od.counts = counts;
        } else {
            let od = &mut self.od;
            od.nmt = fresh.nmt;
            od.sync_period_us = fresh.sync_period_us;
            od.sync_overflow = fresh.sync_overflow;
            od.heartbeat_ms = fresh.heartbeat_ms;
            od.rpdo = fresh.rpdo;
            od.tpdo = fresh.tpdo;
        }
        self.pending_rpdo.clear();
        self.last_sync_counter = None;
        self.last_sync_ns = None;
        self.booted = true;
        out.push(heartbeat_frame(self.node(), NmtState::BootUp));
    }

    /// Time passes: boot-up on the first call, heartbeats when due.
    pub fn tick(&mut self, now_ns: u64) -> Vec<CanFrame> {
        let mut out = Vec::new();
        if !self.booted {
            self.reset(true, &mut out);
            self.next_heartbeat_ns = now_ns;
        }
        if self.od.state == State::NotReadyToSwitchOn {
            // Transition 1: self-test done.
            self.od.state = State::SwitchOnDisabled;
        }
        if self.od.heartbeat_ms > 0 && now_ns >= self.next_heartbeat_ns {
            out.push(heartbeat_frame(self.node(), self.od.nmt));
            let period = u64::from(self.od.heartbeat_ms) * 1_000_000;
            self.next_heartbeat_ns = now_ns.max(self.next_heartbeat_ns) + period;
            if self.next_heartbeat_ns < now_ns {
                self.next_heartbeat_ns = now_ns + period;
            }
        }
        out
    }

    pub fn on_frame(&mut self, frame: &CanFrame, now_ns: u64) -> Vec<CanFrame> {
        let mut out = Vec::new();
        let node = self.node();
        if frame.id == cob::NMT {
            if let Ok((command, target)) = decode_nmt(frame)
                && (target == 0 || target == node.get())
            {
                match command {
                    NmtCommand::Start => self.od.nmt = NmtState::Operational,
                    NmtCommand::Stop => self.od.nmt = NmtState::Stopped,
                    NmtCommand::EnterPreOperational => self.od.nmt = NmtState::PreOperational,
                    NmtCommand::ResetNode => self.reset(true, &mut out),
                    NmtCommand::ResetCommunication => self.reset(false, &mut out),
                }
            }
            return out;
        }
        if frame.id == cob::SYNC {
            if self.od.nmt == NmtState::Operational {
                // A SYNC whose length 0x1019 does not ask for is the
                // consumer's EMCY 0x8240 (unexpected SYNC data length).
                match decode_sync(frame) {
                    Ok(counter) if counter.is_some() == (self.od.sync_overflow != 0) => {
                        self.on_sync(counter, now_ns, &mut out)
                    }
                    _ => self.emcy(0x8240, 0x11, &mut out),
                }
            }
            return out;
        }
        if self.od.nmt != NmtState::Stopped
            && let Some(answer) = self.sdo.on_frame(frame, &mut self.od)
        {
            out.push(answer);
            // In operational the controlword is the RPDO's, read at SYNC.
            if std::mem::take(&mut self.od.controlword_by_sdo)
                && self.od.nmt != NmtState::Operational
            {
                self.run_state_machine(&mut out);
            }
            return out;
        }
        if self.od.nmt == NmtState::Operational {
            for n in 0..2 {
                let p = &self.od.rpdo[n];
                if p.valid() && p.cob_id & 0x7ff == u32::from(frame.id) {
                    match unpack_pdo(&p.mapping(), frame.data()) {
                        Some(values) => {
                            if p.transmission <= 240 {
                                self.pending_rpdo.retain(|(k, _)| *k != n);
                                self.pending_rpdo.push((n, values.as_slice().to_vec()));
                            } else {
                                self.apply_rpdo(n, values.as_slice());
                            }
                        }
                        None => self.emcy(0x8210, 0x11, &mut out),
                    }
                }
            }
        }
        out
    }

    fn apply_rpdo(&mut self, n: usize, values: &[i64]) {
        let mapping = self.od.rpdo[n].mapping();
        for (e, v) in mapping.iter().zip(values) {
            let bytes = v.to_le_bytes();
            let _ = self
                .od
                .write_value(e.address, &bytes[..usize::from(e.bits / 8)]);
        }
    }

    /// The power state machine reads the controlword: at each SYNC, and,
    /// outside NMT operational, at once when an SDO writes it (a drive's
    /// own cycle runs whatever the bus does).
    fn run_state_machine(&mut self, out: &mut Vec<CanFrame>) {
        let od = &mut self.od;
        let cw = od.controlword;
        match od.state {
            State::FaultReactionActive => od.state = State::Fault,
            state => {
                if let Some(command) = decode_controlword(cw, od.last_controlword)
                    && let Some(next) = transition(state, command)
                {
                    if command == Command::FaultReset {
                        od.error_code = 0;
                        od.error_register = 0;
                        od.last_controlword = cw;
                        let mut reset = Vec::new();
                        self.emcy(0, 0, &mut reset);
                        self.od.error_code = 0;
                        out.extend(reset);
                    }
                    let od = &mut self.od;
                    if next == State::OperationEnabled && state != State::QuickStopActive {
                        // CSP starts from where the drive stands.
                        od.servo.velocity = 0.0;
                    }
                    od.state = next;
                }
            }
        }
        self.od.last_controlword = cw;
    }

    fn on_sync(&mut self, counter: Option<u8>, now_ns: u64, out: &mut Vec<CanFrame>) {
        // An external stage's reference as it stands, before this SYNC's
        // target: the next ramp starts there.
        let reference = self.reference();
        let od = &mut self.od;
        od.counts.syncs = od.counts.syncs.wrapping_add(1);
        if let (Some(c), Some(last)) = (counter, self.last_sync_counter) {
            // The counter runs 1..=overflow (0x1019); a gap, counted
            // across the wrap, is SYNCs lost.
            let overflow = u32::from(od.sync_overflow.max(1));
            let expected = u32::from(last) % overflow + 1;
            od.counts.missed_syncs += (u32::from(c) + overflow - expected) % overflow;
        }
        self.last_sync_counter = counter;
        if let Some(last) = self.last_sync_ns
            && od.sync_period_us > 0
            && now_ns.saturating_sub(last) > u64::from(od.sync_period_us) * 1500
        {
            od.counts.late_syncs += 1;
        }
        self.last_sync_ns = Some(now_ns);
        // The setpoints of the last cycle take effect now.
        let fresh = !self.pending_rpdo.is_empty();
        if !fresh && self.od.state == State::OperationEnabled {
            self.od.counts.stale_setpoints += 1;
        }
        for (n, values) in std::mem::take(&mut self.pending_rpdo) {
            self.apply_rpdo(n, &values);
        }
        self.run_state_machine(out);
        let scheduled = self
            .od
            .config
            .faults
            .iter()
            .find(|f| f.at_sync == u64::from(self.od.counts.syncs))
            .map(|f| f.code);
        if let Some(code) = scheduled.or(self.od.pending_fault.take()) {
            self.fault(code, out);
        }
        if std::mem::take(&mut self.od.pending_quick_stop)
            && self.od.state == State::OperationEnabled
        {
            self.od.state = State::QuickStopActive;
        }
        let od = &mut self.od;
        let enabled = od.state == State::OperationEnabled && od.mode_display() == MODE_CSP;
        if enabled {
            let clamped = od
                .target
                .clamp(od.limits[0], od.limits[1].max(od.limits[0]));
            od.limit_active = clamped != od.target;
            od.target = clamped;
            let window = od.following_error_window;
            if window > 0 && od.following_error().unsigned_abs() > window {
                self.fault(0x8611, out);
            }
        } else {
            // Not driven: the target follows the motor.
            od.target = od.actual();
        }
        // Synchronous TPDOs sample the drive now.
        let syncs = self.od.counts.syncs;
        for n in 0..2 {
            let p = &self.od.tpdo[n];
            if p.valid() && p.transmission >= 1 && syncs.is_multiple_of(u32::from(p.transmission)) {
                let mut data = Vec::with_capacity(8);
                for e in p.mapping() {
                    let v = self.od.mapped_value(&e);
                    data.extend_from_slice(&v.to_le_bytes()[..usize::from(e.bits / 8)]);
                }
                if let Some(f) = CanFrame::new((p.cob_id & 0x7ff) as u16, &data) {
                    out.push(f);
                }
            }
        }
        // Then the servo moves one cycle toward the target.
        let od = &mut self.od;
        let dt = if od.sync_period_us > 0 {
            f64::from(od.sync_period_us) * 1e-6
        } else {
            1e-3
        };
        if od.config.external_stage {
            self.ramp = Ramp {
                from: reference.unwrap_or(f64::from(self.od.target)),
                ticks: 0,
                ..self.ramp
            };
            return;
        }
        match od.state {
            State::OperationEnabled if od.mode_display() == MODE_CSP => od
                .servo
                .step_with_velocity(dt, f64::from(od.target), f64::from(od.velocity_offset)),
            State::QuickStopActive => {
                // Quick stop: brake to rest where it is.
                let here = od.servo.position;
                od.servo.step(dt, here);
            }
            _ => od.servo.velocity = 0.0,
        }
    }
}

/// How long [`serve`] runs.
#[derive(Clone, Copy, Debug)]
pub struct ServeLimits {
    pub duration: Option<Duration>,
    /// Exit after this long without a frame once something was received.
    pub idle_exit: Option<Duration>,
}

/// The drive's counts and state as its process prints them at exit, the
/// line tests read back.
pub fn report_line(c: &DriveCounts, state: State) -> String {
    format!(
        "syncs {} missed {} stale {} late {} faults {} emcys {} state {state:?}",
        c.syncs, c.missed_syncs, c.stale_setpoints, c.late_syncs, c.faults, c.emcys
    )
}

/// Runs the drive on a bus until a limit ends it; returns its counts.
pub fn serve(
    bus: &mut dyn CanBus,
    drive: &mut SimDrive,
    limits: ServeLimits,
) -> std::io::Result<DriveCounts> {
    let start = monotonic_ns();
    let mut last_frame_ns: Option<u64> = None;
    loop {
        let now = monotonic_ns();
        if limits
            .duration
            .is_some_and(|d| now - start > d.as_nanos() as u64)
        {
            break;
        }
        if let (Some(idle), Some(last)) = (limits.idle_exit, last_frame_ns)
            && now - last > idle.as_nanos() as u64
        {
            break;
        }
        let mut out = drive.tick(now);
        match bus.recv(Duration::from_millis(1)) {
            Ok(Some(frame)) => {
                let now = monotonic_ns();
                last_frame_ns = Some(now);
                out.extend(drive.on_frame(&frame, now));
            }
            Ok(None) => {}
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => break,
            Err(e) => return Err(e),
        }
        for f in &out {
            match bus.send(f) {
                Ok(()) => {}
                // The other end is gone: the test or master is done.
                Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => {
                    return Ok(drive.counts());
                }
                Err(e) => return Err(e),
            }
        }
    }
    Ok(drive.counts())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::cia301::SdoClient;

    /// An external stage's reference ramps linearly from where it stood
    /// at a SYNC to that SYNC's target over one cycle of position-loop
    /// ticks, then holds; a SYNC mid-ramp starts the next ramp from where
    /// the reference stood. Unpowered, there is none.
    #[test]
    fn an_external_stage_reference_interpolates_each_target_over_the_cycle() {
        let mut config = DriveConfig::new(NodeId::new(5).unwrap());
        config.external_stage = true;
        let mut drive = SimDrive::new(config);
        assert_eq!(drive.position_loop_tick(1e-4), None, "not enabled");
        let mut drive = SimDrive::external_stage_in_csp(1000);
        // At 10 kHz, ten ticks a cycle.
        let sync = |drive: &mut SimDrive, target: i32, _: &mut Vec<CanFrame>| drive.sync_to(target);
        let mut out = Vec::new();
        sync(&mut drive, 1000, &mut out);
        let ramp: Vec<f64> = (0..12)
            .map(|_| drive.position_loop_tick(1e-4).unwrap())
            .collect();
        let expected = [
            100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0, 900.0, 1000.0, 1000.0, 1000.0,
        ];
        for (got, want) in ramp.iter().zip(expected) {
            assert!((got - want).abs() < 1e-9, "{ramp:?}");
        }
        sync(&mut drive, 2000, &mut out);
        for k in 1..=5 {
            let got = drive.position_loop_tick(1e-4).unwrap();
            assert!(
                (got - (1000.0 + 100.0 * f64::from(k))).abs() < 1e-9,
                "{got}"
            );
        }
        sync(&mut drive, 3000, &mut out);
        for k in 1..=10 {
            let got = drive.position_loop_tick(1e-4).unwrap();
            let want = 1500.0 + 150.0 * f64::from(k);
            assert!((got - want).abs() < 1e-9, "tick {k}: {got} against {want}");
        }
        // The servo is the stage's: the drive integrated nothing itself.
        assert_eq!(drive.position_counts(), 0.0);
    }

    /// The analytic step response of the under-damped second-order servo.
    #[test]
    fn the_servo_matches_its_analytic_step_response() {
        let (fnat, zeta) = (40.0, 0.5);
        let wn = 2.0 * std::f64::consts::PI * fnat;
        let wd = wn * (1.0f64 - zeta * zeta).sqrt();
        let mut servo = ServoModel::new(fnat, zeta, 0.0);
        let dt = 1e-3;
        let mut worst = 0.0f64;
        for k in 1..=200 {
            servo.step(dt, 1000.0);
            let t = k as f64 * dt;
            let exact = 1000.0
                * (1.0
                    - (-zeta * wn * t).exp()
                        * ((wd * t).cos() + zeta / (1.0 - zeta * zeta).sqrt() * (wd * t).sin()));
            worst = worst.max((servo.position - exact).abs());
        }
        assert!(worst < 1e-6, "{worst}");
    }

    #[test]
    fn a_ramp_lags_by_two_zeta_over_wn() {
        // The steady-state error of a type-1 loop to a ramp v: 2 zeta v / wn.
        let (fnat, zeta, v) = (40.0, 0.8, 10_000.0);
        let wn = 2.0 * std::f64::consts::PI * fnat;
        let mut servo = ServoModel::new(fnat, zeta, 0.0);
        let dt = 1e-4;
        for k in 1..=20_000 {
            servo.step(dt, v * k as f64 * dt);
        }
        let lag = v * 2.0 - servo.position;
        // Each step holds the target at its end value: v dt / 2 ahead.
        let expected = 2.0 * zeta * v / wn - v * dt / 2.0;
        assert!(
            (lag - expected).abs() < 0.05 * expected,
            "{lag} vs {expected}"
        );
    }

    /// Random frames on every ID the drive listens to: answers, never a
    /// panic, and the drive still works afterwards.
    #[test]
    fn no_frame_panics_the_drive() {
        use crate::canopen::cia301::{Address, SdoClient, SdoEvent, nmt_frame};
        let node = NodeId::new(3).unwrap();
        let mut drive = SimDrive::new(DriveConfig::new(node));
        drive.tick(0);
        drive.on_frame(&nmt_frame(NmtCommand::Start, None), 0);
        let ids = [0x000, 0x080, 0x203, 0x303, 0x603, 0x183, 0x703];
        let mut seed = 99u64;
        for k in 0..50_000u64 {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let bytes = seed.to_le_bytes();
            let len = (seed >> 59) as usize % 9;
            let id = ids[(seed >> 33) as usize % ids.len()];
            // Keep it out of reset and stop, which would end the test early.
            if id == 0 {
                continue;
            }
            let frame = CanFrame::new(id, &bytes[..len]).unwrap();
            drive.on_frame(&frame, k * 1000);
            drive.tick(k * 1000);
        }
        // Still an SDO server.
        let mut client = SdoClient::new(node, 1);
        let request = client.upload(Address::new(0x1000, 0), 0).unwrap();
        let answers = drive.on_frame(&request, 0);
        let answer = answers.iter().find(|f| f.id == 0x583).unwrap();
        assert_eq!(
            client.on_frame(answer, 0),
            SdoEvent::Uploaded(vec![0x92, 0x01, 0x02, 0x00])
        );
    }

    /// Node 3 after its boot-up (pre-operational), and an SDO client for it.
    fn booted_drive() -> (SimDrive, SdoClient) {
        let node = NodeId::new(3).unwrap();
        let mut drive = SimDrive::new(DriveConfig::new(node));
        let _ = drive.tick(0);
        (drive, SdoClient::new(node, 1))
    }

    /// What an SDO write of `index`:00 came to: downloaded (None) or the
    /// abort's code.
    fn sdo_write(
        client: &mut SdoClient,
        drive: &mut SimDrive,
        index: u16,
        value: &[u8],
    ) -> Option<AbortCode> {
        use crate::canopen::cia301::{SdoError, SdoEvent, sdo_response_id};
        let request = client.download(Address::new(index, 0), value, 0).unwrap();
        let answers = drive.on_frame(&request, 0);
        let answer = answers
            .iter()
            .find(|f| f.id == sdo_response_id(drive.node()))
            .unwrap();
        match client.on_frame(answer, 0) {
            SdoEvent::Downloaded => None,
            SdoEvent::Failed(SdoError::Aborted { code, .. }, _) => Some(code),
            other => panic!("{other:?}"),
        }
    }

    /// 0x1019 as CiA 301 has it: set only while the SYNC cycle is stopped,
    /// to 0 or 2..=240; and a SYNC of a length it does not ask for is an
    /// EMCY 0x8240, not a SYNC.
    #[test]
    fn the_sync_counter_overflow_sets_the_sync_length_the_drive_takes() {
        use crate::canopen::cia301::{Emcy, NmtCommand, emcy_id, nmt_frame, sync_frame};
        let (mut drive, mut client) = booted_drive();
        let node = drive.node();
        let mut write = |drive: &mut SimDrive, index: u16, value: &[u8]| {
            sdo_write(&mut client, drive, index, value)
        };
        assert_eq!(write(&mut drive, 0x1006, &1000u32.to_le_bytes()), None);
        // Not while the cycle runs.
        assert_eq!(
            write(&mut drive, 0x1019, &[240]),
            Some(AbortCode::DEVICE_STATE)
        );
        assert_eq!(write(&mut drive, 0x1006, &0u32.to_le_bytes()), None);
        assert_eq!(
            write(&mut drive, 0x1019, &[1]),
            Some(AbortCode::INVALID_VALUE)
        );
        let start = NmtCommand::Start;
        let _ = drive.on_frame(&nmt_frame(start, Some(node)), 0);
        let emcys = |frames: Vec<CanFrame>| {
            frames
                .iter()
                .filter(|f| f.id == emcy_id(node))
                .map(|f| Emcy::decode(f).unwrap().1.error_code)
                .collect::<Vec<_>>()
        };
        // 0x1019 = 0: a SYNC with a counter is refused, one without taken.
        assert_eq!(emcys(drive.on_frame(&sync_frame(Some(1)), 0)), [0x8240]);
        assert_eq!(emcys(drive.on_frame(&sync_frame(None), 0)), [0u16; 0]);
        let _ = drive.on_frame(&nmt_frame(NmtCommand::EnterPreOperational, Some(node)), 0);
        assert_eq!(write(&mut drive, 0x1019, &[240]), None);
        let _ = drive.on_frame(&nmt_frame(start, Some(node)), 0);
        assert_eq!(emcys(drive.on_frame(&sync_frame(None), 0)), [0x8240]);
        // Counting 239, 240, 1, 3 across the wrap: one SYNC lost (2).
        for c in [239, 240, 1, 3] {
            assert_eq!(emcys(drive.on_frame(&sync_frame(Some(c)), 0)), [0u16; 0]);
        }
        assert_eq!(drive.counts().missed_syncs, 1);
    }

    #[test]
    fn a_reset_of_communication_keeps_the_application_objects() {
        use crate::canopen::cia301::{NmtCommand, nmt_frame};
        let node = NodeId::new(3).unwrap();
        let mut drive = SimDrive::new(DriveConfig::new(node));
        let _ = drive.tick(0);
        let window = Address::new(0x6065, 0);
        let heartbeat = Address::new(0x1017, 0);
        let power_on = (drive.od.read(window), drive.od.read(heartbeat));
        drive.od.write(window, &1234u32.to_le_bytes()).unwrap();
        drive.od.write(heartbeat, &50u16.to_le_bytes()).unwrap();
        let reset = |drive: &mut SimDrive, command| {
            let out = drive.on_frame(&nmt_frame(command, Some(node)), 0);
            assert_eq!(out, [heartbeat_frame(node, NmtState::BootUp)], "boot-up");
        };
        reset(&mut drive, NmtCommand::ResetCommunication);
        assert_eq!(drive.od.read(window), Ok(1234u32.to_le_bytes().to_vec()));
        assert_eq!(drive.od.read(heartbeat), power_on.1);
        drive.od.write(heartbeat, &50u16.to_le_bytes()).unwrap();
        reset(&mut drive, NmtCommand::ResetNode);
        assert_eq!((drive.od.read(window), drive.od.read(heartbeat)), power_on);
    }

    /// A controlword written by SDO acts at once outside NMT operational,
    /// where no SYNC comes (a drive's own cycle runs whatever the bus
    /// does), and at the SYNC in operational, as an RPDO's. A
    /// communication error does what 0x1029's value says.
    #[test]
    fn an_sdo_controlword_acts_at_once_and_a_communication_error_leaves_operational() {
        use crate::canopen::cia301::{NmtCommand, nmt_frame, sync_frame};
        let (mut drive, mut client) = booted_drive();
        let node = drive.node();
        let mut write = |drive: &mut SimDrive, index: u16, value: &[u8]| {
            sdo_write(&mut client, drive, index, value)
        };
        assert_eq!(
            (drive.nmt(), drive.state()),
            (NmtState::PreOperational, State::SwitchOnDisabled)
        );
        let shutdown = Command::Shutdown.controlword().to_le_bytes();
        assert_eq!(write(&mut drive, 0x6040, &shutdown), None);
        assert_eq!(drive.state(), State::ReadyToSwitchOn);
        let disable_voltage = Command::DisableVoltage.controlword().to_le_bytes();
        assert_eq!(write(&mut drive, 0x6040, &disable_voltage), None);
        assert_eq!(drive.state(), State::SwitchOnDisabled);

        // Operational, the controlword is read at the SYNC.
        let _ = drive.on_frame(&nmt_frame(NmtCommand::Start, Some(node)), 0);
        assert_eq!(write(&mut drive, 0x6040, &shutdown), None);
        assert_eq!(drive.state(), State::SwitchOnDisabled);
        let _ = drive.on_frame(&sync_frame(None), 0);
        assert_eq!(drive.state(), State::ReadyToSwitchOn);
        assert_eq!(write(&mut drive, 0x6040, &disable_voltage), None);
        let _ = drive.on_frame(&nmt_frame(NmtCommand::EnterPreOperational, Some(node)), 0);
        let _ = drive.on_frame(&sync_frame(None), 0);
        assert_eq!(drive.state(), State::ReadyToSwitchOn, "no SYNC taken");

        let error = vendor::COMMUNICATION_ERROR;
        assert_eq!(write(&mut drive, error, &[0]), None);
        assert_eq!(
            drive.nmt(),
            NmtState::PreOperational,
            "not operational: no change"
        );
        let _ = drive.on_frame(&nmt_frame(NmtCommand::Start, Some(node)), 0);
        assert_eq!(write(&mut drive, error, &[1]), None);
        assert_eq!(drive.nmt(), NmtState::Operational);
        assert_eq!(
            write(&mut drive, error, &[3]),
            Some(AbortCode::INVALID_VALUE)
        );
        assert_eq!(write(&mut drive, error, &[0]), None);
        assert_eq!(drive.nmt(), NmtState::PreOperational);
        let _ = drive.on_frame(&nmt_frame(NmtCommand::Start, Some(node)), 0);
        assert_eq!(write(&mut drive, error, &[2]), None);
        assert_eq!(drive.nmt(), NmtState::Stopped);
        // Stopped, it answers no SDO.
        let request = SdoClient::new(node, 1)
            .upload(Address::new(0x6041, 0), 0)
            .unwrap();
        assert_eq!(drive.on_frame(&request, 0), []);
    }

    #[test]
    fn fault_texts_parse() {
        assert_eq!(
            DriveFault::parse("3000:0x4310"),
            Ok(DriveFault {
                at_sync: 3000,
                code: 0x4310
            })
        );
        assert!(matches!(
            DriveFault::parse("3000"),
            Err(ArgumentError::Form { text, .. }) if text == "3000"
        ));
        assert!(matches!(
            DriveFault::parse("x:1"),
            Err(ArgumentError::Number { text, .. }) if text == "x"
        ));
        assert_eq!(
            DriveFault::parse("1:0x12345"),
            Err(ArgumentError::Beyond16Bits(0x12345))
        );
    }
}
