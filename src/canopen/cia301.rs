//! CiA 301 codecs, sans I/O: NMT, SYNC, heartbeat, EMCY, SDO (client and
//! server, expedited and segmented) and PDO mapping entries. Every decoder
//! checks lengths and returns an error; nothing here panics on wire data.
//!
//! Written here rather than taken from a crate: `canopen-rs` has a
//! sans-I/O SDO client, but it is a months-old 0.x whose API changed
//! through six minor releases, its client keeps no deadline, and the few
//! hundred lines we need are easier to check against the drive manuals
//! (cited at each test vector) than a dependency is.

use std::fmt;

/// A classic CAN base-format data frame. The bus layer converts to and
/// from SocketCAN's frames; everything above it works on this.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    pub id: u16,
    len: u8,
    data: [u8; 8],
}

impl CanFrame {
    /// `None` for an ID beyond 11 bits or more than 8 bytes.
    pub fn new(id: u16, data: &[u8]) -> Option<Self> {
        if id > 0x7ff || data.len() > 8 {
            return None;
        }
        let mut d = [0u8; 8];
        d[..data.len()].copy_from_slice(data);
        Some(Self {
            id,
            len: data.len() as u8,
            data: d,
        })
    }

    pub fn data(&self) -> &[u8] {
        &self.data[..usize::from(self.len)]
    }
}

impl fmt::Debug for CanFrame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:03X}#", self.id)?;
        for b in self.data() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

/// A CANopen node ID, 1..=127.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NodeId(u8);

impl NodeId {
    pub fn new(id: u8) -> Option<Self> {
        (1..=127).contains(&id).then_some(Self(id))
    }
    pub fn get(self) -> u8 {
        self.0
    }
    fn add(self, base: u16) -> u16 {
        base + u16::from(self.0)
    }
}

/// The predefined connection set's COB-IDs (CiA 301 §7.3.5).
pub mod cob {
    pub const NMT: u16 = 0x000;
    pub const SYNC: u16 = 0x080;
    pub const EMCY: u16 = 0x080;
    pub const TPDO: [u16; 4] = [0x180, 0x280, 0x380, 0x480];
    pub const RPDO: [u16; 4] = [0x200, 0x300, 0x400, 0x500];
    /// Server to client (the drive's answers).
    pub const SDO_TX: u16 = 0x580;
    /// Client to server (the master's requests).
    pub const SDO_RX: u16 = 0x600;
    pub const HEARTBEAT: u16 = 0x700;
}

pub fn emcy_id(node: NodeId) -> u16 {
    node.add(cob::EMCY)
}
pub fn sdo_request_id(node: NodeId) -> u16 {
    node.add(cob::SDO_RX)
}
pub fn sdo_response_id(node: NodeId) -> u16 {
    node.add(cob::SDO_TX)
}
pub fn heartbeat_id(node: NodeId) -> u16 {
    node.add(cob::HEARTBEAT)
}
/// PDO `n` (0-based, 0..4) of `node`.
pub fn tpdo_id(node: NodeId, n: usize) -> Option<u16> {
    cob::TPDO.get(n).map(|b| node.add(*b))
}
pub fn rpdo_id(node: NodeId, n: usize) -> Option<u16> {
    cob::RPDO.get(n).map(|b| node.add(*b))
}

#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    #[error("frame {id:03X} has {len} data bytes, expected {expected}")]
    Length {
        id: u16,
        len: usize,
        expected: &'static str,
    },
    #[error("frame {id:03X}: unknown {what} {value:#04x}")]
    Unknown {
        id: u16,
        what: &'static str,
        value: u32,
    },
    #[error("frame {id:03X} is not a {what}")]
    WrongId { id: u16, what: &'static str },
}

/// The node a frame of the function code `base` (a COB-ID of `base +
/// node`) comes from.
fn node_of(frame: &CanFrame, base: u16, what: &'static str) -> Result<NodeId, DecodeError> {
    frame
        .id
        .checked_sub(base)
        .and_then(|n| u8::try_from(n).ok())
        .and_then(NodeId::new)
        .ok_or(DecodeError::WrongId { id: frame.id, what })
}

fn length(frame: &CanFrame, ok: bool, expected: &'static str) -> Result<(), DecodeError> {
    if ok {
        Ok(())
    } else {
        Err(DecodeError::Length {
            id: frame.id,
            len: frame.data().len(),
            expected,
        })
    }
}

// ---------------------------------------------------------------- NMT

/// NMT node-control command specifiers (CiA 301 §7.2.8.3.1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NmtCommand {
    Start = 0x01,
    Stop = 0x02,
    EnterPreOperational = 0x80,
    ResetNode = 0x81,
    ResetCommunication = 0x82,
}

/// To one node, or to all with `None` (node byte 0).
pub fn nmt_frame(command: NmtCommand, node: Option<NodeId>) -> CanFrame {
    let target = node.map_or(0, NodeId::get);
    CanFrame::new(cob::NMT, &[command as u8, target]).expect("2 bytes on ID 0")
}

/// `(command, addressed node; 0 = all)`.
pub fn decode_nmt(frame: &CanFrame) -> Result<(NmtCommand, u8), DecodeError> {
    if frame.id != cob::NMT {
        return Err(DecodeError::WrongId {
            id: frame.id,
            what: "NMT command",
        });
    }
    let d = frame.data();
    length(frame, d.len() == 2, "2")?;
    let command = match d[0] {
        0x01 => NmtCommand::Start,
        0x02 => NmtCommand::Stop,
        0x80 => NmtCommand::EnterPreOperational,
        0x81 => NmtCommand::ResetNode,
        0x82 => NmtCommand::ResetCommunication,
        other => {
            return Err(DecodeError::Unknown {
                id: frame.id,
                what: "NMT command specifier",
                value: u32::from(other),
            });
        }
    };
    Ok((command, d[1]))
}

/// The state a heartbeat carries; `BootUp` is the boot-up message.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NmtState {
    BootUp = 0x00,
    Stopped = 0x04,
    Operational = 0x05,
    PreOperational = 0x7f,
}

pub fn heartbeat_frame(node: NodeId, state: NmtState) -> CanFrame {
    CanFrame::new(heartbeat_id(node), &[state as u8]).expect("1 byte")
}

/// `(node, state)` of a heartbeat or boot-up frame. Bit 7 (the guarding
/// toggle) is masked off.
pub fn decode_heartbeat(frame: &CanFrame) -> Result<(NodeId, NmtState), DecodeError> {
    let node = node_of(frame, cob::HEARTBEAT, "heartbeat")?;
    let d = frame.data();
    length(frame, d.len() == 1, "1")?;
    let state = match d[0] & 0x7f {
        0x00 => NmtState::BootUp,
        0x04 => NmtState::Stopped,
        0x05 => NmtState::Operational,
        0x7f => NmtState::PreOperational,
        other => {
            return Err(DecodeError::Unknown {
                id: frame.id,
                what: "NMT state",
                value: u32::from(other),
            });
        }
    };
    Ok((node, state))
}

// ---------------------------------------------------------------- SYNC

/// The overflow values 0x1019 takes for a counting SYNC (CiA 301); 0
/// there means SYNCs without data.
pub const SYNC_COUNTER_OVERFLOWS: std::ops::RangeInclusive<u8> = 2..=240;

/// SYNC with no data, or with the counter (1..=0x1019's overflow value).
pub fn sync_frame(counter: Option<u8>) -> CanFrame {
    match counter {
        None => CanFrame::new(cob::SYNC, &[]),
        Some(c) => CanFrame::new(cob::SYNC, &[c]),
    }
    .expect("SYNC fits")
}

/// The counter, if the SYNC carries one. The EMCY of node IDs shares the
/// 0x080 base but never ID 0x080 itself, so the ID alone tells them apart.
pub fn decode_sync(frame: &CanFrame) -> Result<Option<u8>, DecodeError> {
    if frame.id != cob::SYNC {
        return Err(DecodeError::WrongId {
            id: frame.id,
            what: "SYNC",
        });
    }
    match frame.data() {
        [] => Ok(None),
        [c] => Ok(Some(*c)),
        _ => Err(DecodeError::Length {
            id: frame.id,
            len: frame.data().len(),
            expected: "0 or 1",
        }),
    }
}

// ---------------------------------------------------------------- EMCY

/// An emergency message: error code (0x603F / 0x1003 style), the error
/// register 0x1001, and five manufacturer-specific bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Emcy {
    pub error_code: u16,
    pub error_register: u8,
    pub manufacturer: [u8; 5],
}

impl Emcy {
    pub fn frame(&self, node: NodeId) -> CanFrame {
        let c = self.error_code.to_le_bytes();
        let m = self.manufacturer;
        CanFrame::new(
            emcy_id(node),
            &[
                c[0],
                c[1],
                self.error_register,
                m[0],
                m[1],
                m[2],
                m[3],
                m[4],
            ],
        )
        .expect("8 bytes")
    }

    /// `(node, emcy)`. CiA 301 fixes the length at 8 bytes.
    pub fn decode(frame: &CanFrame) -> Result<(NodeId, Self), DecodeError> {
        let node = node_of(frame, cob::EMCY, "EMCY")?;
        let d = frame.data();
        length(frame, d.len() == 8, "8")?;
        Ok((
            node,
            Self {
                error_code: u16::from_le_bytes([d[0], d[1]]),
                error_register: d[2],
                manufacturer: [d[3], d[4], d[5], d[6], d[7]],
            },
        ))
    }

    /// 0x0000 reports that the errors were reset, not a new error.
    pub fn is_error_reset(&self) -> bool {
        self.error_code == 0
    }
}

impl fmt::Display for Emcy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "EMCY {:#06x} ({}), error register {:#04x} [{}], manufacturer bytes {:02x?}",
            self.error_code,
            describe_emcy_code(self.error_code),
            self.error_register,
            describe_error_register(self.error_register),
            self.manufacturer
        )
    }
}

/// The meaning of an EMCY error code: the exact codes of CiA 301 Table 21
/// and CiA 402 that a drive is likely to send, else the code's class.
pub fn describe_emcy_code(code: u16) -> &'static str {
    match code {
        0x0000 => "error reset or no error",
        0x1000 => "generic error",
        0x2310 => "continuous over-current (device output side)",
        0x3210 => "DC link over-voltage",
        0x3220 => "DC link under-voltage",
        0x4210 => "excess temperature (device)",
        0x4310 => "excess temperature (drive)",
        0x5530 => "data storage (non-volatile memory)",
        0x6100 => "internal software",
        0x7300 => "sensor",
        0x8110 => "CAN overrun (objects lost)",
        0x8120 => "CAN in error passive mode",
        0x8130 => "life guard error or heartbeat error",
        0x8140 => "recovered from bus off",
        0x8150 => "CAN-ID collision",
        0x8210 => "PDO not processed due to length error",
        0x8220 => "PDO length exceeded",
        0x8240 => "unexpected SYNC data length",
        0x8250 => "RPDO timeout",
        0x8611 => "following error",
        0x8612 => "reference limit",
        _ => match code >> 8 {
            0x10 => "generic error",
            0x20..=0x23 => "current",
            0x30..=0x33 => "voltage",
            0x40..=0x42 => "temperature",
            0x43 => "drive temperature",
            0x50 => "device hardware",
            0x60..=0x63 => "device software",
            0x70 => "additional modules",
            0x73 => "sensor",
            0x80..=0x82 => "monitoring / communication",
            0x84 => "velocity speed controller",
            0x85 => "position controller",
            0x86 => "positioning controller",
            0x90 => "external error",
            0xf0 => "additional functions",
            0xff => "device specific",
            _ => "unclassified",
        },
    }
}

/// The set bits of the error register 0x1001 (CiA 301 §7.5.2.2).
pub fn describe_error_register(register: u8) -> String {
    const BITS: [&str; 8] = [
        "generic",
        "current",
        "voltage",
        "temperature",
        "communication",
        "device profile",
        "reserved",
        "manufacturer",
    ];
    let set: Vec<&str> = (0..8)
        .filter(|b| register & (1 << b) != 0)
        .map(|b| BITS[b])
        .collect();
    if set.is_empty() {
        "none".into()
    } else {
        set.join(", ")
    }
}

// ---------------------------------------------------------------- SDO

/// An SDO abort code (CiA 301 §7.2.4.3.17).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AbortCode(pub u32);

impl AbortCode {
    pub const TOGGLE_BIT: Self = Self(0x0503_0000);
    pub const TIMED_OUT: Self = Self(0x0504_0000);
    pub const COMMAND_SPECIFIER: Self = Self(0x0504_0001);
    pub const UNSUPPORTED_ACCESS: Self = Self(0x0601_0000);
    pub const WRITE_ONLY: Self = Self(0x0601_0001);
    pub const READ_ONLY: Self = Self(0x0601_0002);
    pub const NO_OBJECT: Self = Self(0x0602_0000);
    pub const NOT_MAPPABLE: Self = Self(0x0604_0041);
    pub const PDO_TOO_LONG: Self = Self(0x0604_0042);
    pub const LENGTH_MISMATCH: Self = Self(0x0607_0010);
    pub const NO_SUBINDEX: Self = Self(0x0609_0011);
    pub const INVALID_VALUE: Self = Self(0x0609_0030);
    pub const VALUE_TOO_HIGH: Self = Self(0x0609_0031);
    pub const VALUE_TOO_LOW: Self = Self(0x0609_0032);
    pub const OUT_OF_MEMORY: Self = Self(0x0504_0005);
    pub const GENERAL: Self = Self(0x0800_0000);
    pub const DEVICE_STATE: Self = Self(0x0800_0022);

    pub fn describe(self) -> &'static str {
        match self.0 {
            0x0503_0000 => "toggle bit not alternated",
            0x0504_0000 => "SDO protocol timed out",
            0x0504_0001 => "client/server command specifier not valid or unknown",
            0x0504_0002 => "invalid block size",
            0x0504_0003 => "invalid sequence number",
            0x0504_0004 => "CRC error",
            0x0504_0005 => "out of memory",
            0x0601_0000 => "unsupported access to an object",
            0x0601_0001 => "attempt to read a write-only object",
            0x0601_0002 => "attempt to write a read-only object",
            0x0602_0000 => "object does not exist in the object dictionary",
            0x0604_0041 => "object cannot be mapped to the PDO",
            0x0604_0042 => {
                "number and length of the objects to be mapped would exceed the PDO length"
            }
            0x0604_0043 => "general parameter incompatibility",
            0x0604_0047 => "general internal incompatibility in the device",
            0x0606_0000 => "access failed because of a hardware error",
            0x0607_0010 => "data type does not match, length of service parameter does not match",
            0x0607_0012 => "data type does not match, length of service parameter too high",
            0x0607_0013 => "data type does not match, length of service parameter too low",
            0x0609_0011 => "sub-index does not exist",
            0x0609_0030 => "invalid value for parameter",
            0x0609_0031 => "value of parameter written too high",
            0x0609_0032 => "value of parameter written too low",
            0x0609_0036 => "maximum value is less than minimum value",
            0x060a_0023 => "resource not available: SDO connection",
            0x0800_0000 => "general error",
            0x0800_0020 => "data cannot be transferred or stored to the application",
            0x0800_0021 => "data cannot be transferred or stored because of local control",
            0x0800_0022 => {
                "data cannot be transferred or stored because of the present device state"
            }
            0x0800_0023 => {
                "object dictionary dynamic generation fails or no object dictionary present"
            }
            0x0800_0024 => "no data available",
            _ => "unknown abort code",
        }
    }
}

impl fmt::Display for AbortCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "abort {:#010x} ({})", self.0, self.describe())
    }
}

/// The object an SDO transfer addresses.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Address {
    pub index: u16,
    pub sub: u8,
}

impl Address {
    pub const fn new(index: u16, sub: u8) -> Self {
        Self { index, sub }
    }
    fn put(self, out: &mut [u8; 8]) {
        out[1..3].copy_from_slice(&self.index.to_le_bytes());
        out[3] = self.sub;
    }
    fn get(d: &[u8]) -> Self {
        Self::new(u16::from_le_bytes([d[1], d[2]]), d[3])
    }
}

impl fmt::Debug for Address {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:#06x}:{:02x}", self.index, self.sub)
    }
}
impl fmt::Display for Address {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self, f)
    }
}

#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SdoError {
    #[error("SDO {address}: the drive answered with {code}")]
    Aborted { address: Address, code: AbortCode },
    #[error("SDO {address}: no answer within {timeout_ms} ms")]
    TimedOut { address: Address, timeout_ms: u64 },
    #[error("SDO {address}: protocol error: {what}")]
    Protocol { address: Address, what: String },
    #[error("SDO client busy with {address}")]
    Busy { address: Address },
}

/// The abort request frame's data, either way.
pub fn sdo_abort(address: Address, code: AbortCode) -> [u8; 8] {
    let mut d = [0u8; 8];
    d[0] = 0x80;
    address.put(&mut d);
    d[4..8].copy_from_slice(&code.0.to_le_bytes());
    d
}

#[derive(Debug)]
enum Transfer {
    Idle,
    /// Waiting for the initiate-download answer, then segments from `sent`.
    Download {
        address: Address,
        data: Vec<u8>,
        sent: usize,
        toggle: bool,
        segmented: bool,
        initiated: bool,
    },
    Upload {
        address: Address,
        data: Vec<u8>,
        size: Option<usize>,
        toggle: bool,
        initiated: bool,
    },
}

/// What a server frame did to the transfer in progress.
#[derive(Debug, PartialEq, Eq)]
pub enum SdoEvent {
    /// Not for this client, or no transfer running.
    Ignored,
    /// The next request to send.
    Send(CanFrame),
    Downloaded,
    Uploaded(Vec<u8>),
    /// The transfer failed; `Some` is the abort to send the server.
    Failed(SdoError, Option<CanFrame>),
}

/// A sans-I/O SDO client for one server: start a transfer, feed it every
/// frame from the bus and the time, send what it returns.
#[derive(Debug)]
pub struct SdoClient {
    node: NodeId,
    transfer: Transfer,
    timeout_ns: u64,
    deadline_ns: u64,
    stale_answers: u64,
}

impl SdoClient {
    pub fn new(node: NodeId, timeout_ns: u64) -> Self {
        Self {
            node,
            transfer: Transfer::Idle,
            timeout_ns,
            deadline_ns: 0,
            stale_answers: 0,
        }
    }

    pub fn is_idle(&self) -> bool {
        matches!(self.transfer, Transfer::Idle)
    }

    fn address(&self) -> Option<Address> {
        match &self.transfer {
            Transfer::Idle => None,
            Transfer::Download { address, .. } | Transfer::Upload { address, .. } => Some(*address),
        }
    }

    fn frame(&self, data: [u8; 8]) -> CanFrame {
        CanFrame::new(sdo_request_id(self.node), &data).expect("8 bytes")
    }

    /// Writes `value` to `address`: expedited up to 4 bytes, else segmented.
    pub fn download(
        &mut self,
        address: Address,
        value: &[u8],
        now_ns: u64,
    ) -> Result<CanFrame, SdoError> {
        if let Some(busy) = self.address() {
            return Err(SdoError::Busy { address: busy });
        }
        let mut d = [0u8; 8];
        address.put(&mut d);
        let segmented = value.len() > 4 || value.is_empty();
        if segmented {
            // ccs 1, s = 1, size in bytes 4..8.
            d[0] = 0x21;
            let size = u32::try_from(value.len()).map_err(|_| SdoError::Protocol {
                address,
                what: "value longer than 4 GiB".into(),
            })?;
            d[4..8].copy_from_slice(&size.to_le_bytes());
        } else {
            // ccs 1, n = 4 - len, e = 1, s = 1.
            d[0] = 0x23 | (((4 - value.len()) as u8) << 2);
            d[4..4 + value.len()].copy_from_slice(value);
        }
        self.transfer = Transfer::Download {
            address,
            data: value.to_vec(),
            sent: 0,
            toggle: false,
            segmented,
            initiated: false,
        };
        self.deadline_ns = now_ns + self.timeout_ns;
        Ok(self.frame(d))
    }

    /// Reads `address`; the server chooses expedited or segmented.
    pub fn upload(&mut self, address: Address, now_ns: u64) -> Result<CanFrame, SdoError> {
        if let Some(busy) = self.address() {
            return Err(SdoError::Busy { address: busy });
        }
        let mut d = [0u8; 8];
        d[0] = 0x40;
        address.put(&mut d);
        self.transfer = Transfer::Upload {
            address,
            data: Vec::new(),
            size: None,
            toggle: false,
            initiated: false,
        };
        self.deadline_ns = now_ns + self.timeout_ns;
        Ok(self.frame(d))
    }

    /// Ends a transfer whose server has been silent past the timeout,
    /// returning the error and the abort frame to send.
    pub fn check_timeout(&mut self, now_ns: u64) -> Option<(SdoError, CanFrame)> {
        let address = self.address()?;
        if now_ns < self.deadline_ns {
            return None;
        }
        self.transfer = Transfer::Idle;
        Some((
            SdoError::TimedOut {
                address,
                timeout_ms: self.timeout_ns / 1_000_000,
            },
            self.frame(sdo_abort(address, AbortCode::TIMED_OUT)),
        ))
    }

    /// Ends the transfer under way, if any, for a caller that gave up on
    /// it (its bus failed): the abort to send the server, so the next
    /// transfer is not refused as busy.
    pub fn cancel(&mut self) -> Option<CanFrame> {
        let address = self.address()?;
        self.transfer = Transfer::Idle;
        Some(self.frame(sdo_abort(address, AbortCode::GENERAL)))
    }

    /// Answers the client ignored as late ones to an earlier transfer.
    pub fn stale_answers(&self) -> u64 {
        self.stale_answers
    }

    /// Whether a frame answers an earlier transfer, not this one. Until the
    /// initiate answer comes, only that answer, or an abort, naming this
    /// transfer's object counts: a server can answer a request after the
    /// client's timeout, or cross its abort on the bus, and the late answer
    /// must not be taken for the next request's. Once segments flow, the
    /// toggle bit guards the exchange instead.
    fn is_stale(&self, scs: u8, named: Address) -> bool {
        let (address, expected_scs) = match &self.transfer {
            Transfer::Idle => return false,
            Transfer::Download {
                address,
                initiated: false,
                ..
            } => (*address, 3),
            Transfer::Upload {
                address,
                initiated: false,
                ..
            } => (*address, 2),
            Transfer::Download { .. } | Transfer::Upload { .. } => return false,
        };
        named != address || (scs != expected_scs && scs != 4)
    }

    fn fail(&mut self, address: Address, what: String, abort: Option<AbortCode>) -> SdoEvent {
        self.transfer = Transfer::Idle;
        let frame = abort.map(|c| self.frame(sdo_abort(address, c)));
        SdoEvent::Failed(SdoError::Protocol { address, what }, frame)
    }

    /// Takes one frame from the bus.
    pub fn on_frame(&mut self, frame: &CanFrame, now_ns: u64) -> SdoEvent {
        if frame.id != sdo_response_id(self.node) {
            return SdoEvent::Ignored;
        }
        let Some(address) = self.address() else {
            return SdoEvent::Ignored;
        };
        let d = frame.data();
        if d.len() != 8 {
            return self.fail(
                address,
                format!("an answer of {} bytes, not 8", d.len()),
                Some(AbortCode::GENERAL),
            );
        }
        let scs = d[0] >> 5;
        if self.is_stale(scs, Address::get(d)) {
            self.stale_answers += 1;
            return SdoEvent::Ignored;
        }
        if scs == 4 {
            // An abort; a well-behaved server names our object.
            self.transfer = Transfer::Idle;
            let code = AbortCode(u32::from_le_bytes([d[4], d[5], d[6], d[7]]));
            return SdoEvent::Failed(SdoError::Aborted { address, code }, None);
        }
        self.deadline_ns = now_ns + self.timeout_ns;
        let mut next = [0u8; 8];
        match &mut self.transfer {
            Transfer::Idle => SdoEvent::Ignored,
            Transfer::Download {
                data,
                sent,
                toggle,
                segmented,
                initiated,
                ..
            } => {
                if !*initiated {
                    // `is_stale` let only our initiate answer through.
                    *initiated = true;
                    if !*segmented {
                        self.transfer = Transfer::Idle;
                        return SdoEvent::Downloaded;
                    }
                } else if scs == 1 {
                    // Download segment answer: t must echo ours.
                    if (d[0] & 0x10 != 0) != *toggle {
                        return self.fail(
                            address,
                            "segment answer with the wrong toggle bit".into(),
                            Some(AbortCode::TOGGLE_BIT),
                        );
                    }
                    *toggle = !*toggle;
                    if *sent >= data.len() {
                        self.transfer = Transfer::Idle;
                        return SdoEvent::Downloaded;
                    }
                } else {
                    return self.fail(
                        address,
                        format!("unexpected server command specifier {scs}"),
                        Some(AbortCode::COMMAND_SPECIFIER),
                    );
                }
                // The next segment: ccs 0, t, n = 7 - len, c = last.
                let chunk = &data[*sent..(*sent + 7).min(data.len())];
                let last = *sent + chunk.len() >= data.len();
                next[0] =
                    (u8::from(*toggle) << 4) | (((7 - chunk.len()) as u8) << 1) | u8::from(last);
                next[1..1 + chunk.len()].copy_from_slice(chunk);
                *sent += chunk.len();
                SdoEvent::Send(self.frame(next))
            }
            Transfer::Upload {
                data,
                size,
                toggle,
                initiated,
                ..
            } => {
                if !*initiated {
                    // `is_stale` let only our initiate answer through.
                    let expedited = d[0] & 0x02 != 0;
                    let sized = d[0] & 0x01 != 0;
                    if expedited {
                        let n = if sized {
                            usize::from((d[0] >> 2) & 0x03)
                        } else {
                            0
                        };
                        let value = d[4..8 - n].to_vec();
                        self.transfer = Transfer::Idle;
                        return SdoEvent::Uploaded(value);
                    }
                    *initiated = true;
                    *size = sized.then(|| u32::from_le_bytes([d[4], d[5], d[6], d[7]]) as usize);
                } else {
                    if scs != 0 {
                        return self.fail(
                            address,
                            format!("unexpected server command specifier {scs}"),
                            Some(AbortCode::COMMAND_SPECIFIER),
                        );
                    }
                    if (d[0] & 0x10 != 0) != *toggle {
                        return self.fail(
                            address,
                            "segment with the wrong toggle bit".into(),
                            Some(AbortCode::TOGGLE_BIT),
                        );
                    }
                    *toggle = !*toggle;
                    let n = usize::from((d[0] >> 1) & 0x07);
                    data.extend_from_slice(&d[1..8 - n]);
                    // A server that never ends its segments must not
                    // hold the client for ever.
                    if data.len() > MAX_SEGMENTED {
                        return self.fail(
                            address,
                            format!("more than {MAX_SEGMENTED} bytes uploaded"),
                            Some(AbortCode::OUT_OF_MEMORY),
                        );
                    }
                    let last = d[0] & 0x01 != 0;
                    if let Some(s) = *size
                        && (data.len() > s || (last && data.len() != s))
                    {
                        let got = data.len();
                        return self.fail(
                            address,
                            format!("{got} bytes uploaded, {s} announced"),
                            Some(AbortCode::GENERAL),
                        );
                    }
                    if last {
                        let value = std::mem::take(data);
                        self.transfer = Transfer::Idle;
                        return SdoEvent::Uploaded(value);
                    }
                }
                // Ask for the next segment: ccs 3, t.
                next[0] = 0x60 | (u8::from(*toggle) << 4);
                SdoEvent::Send(self.frame(next))
            }
        }
    }
}

/// The object dictionary an [`SdoServer`] serves.
pub trait ObjectDictionary {
    fn read(&mut self, address: Address) -> Result<Vec<u8>, AbortCode>;
    fn write(&mut self, address: Address, value: &[u8]) -> Result<(), AbortCode>;
}

#[derive(Debug, Default)]
enum ServerTransfer {
    #[default]
    Idle,
    Download {
        address: Address,
        data: Vec<u8>,
        size: Option<usize>,
        toggle: bool,
    },
    Upload {
        data: Vec<u8>,
        sent: usize,
        toggle: bool,
    },
}

/// The longest value taken by a segmented transfer, either way: a peer
/// that sends more is aborted with "out of memory".
pub const MAX_SEGMENTED: usize = 4096;

/// A sans-I/O SDO server: the simulated drive's side.
#[derive(Debug)]
pub struct SdoServer {
    node: NodeId,
    transfer: ServerTransfer,
}

impl SdoServer {
    pub fn new(node: NodeId) -> Self {
        Self {
            node,
            transfer: ServerTransfer::Idle,
        }
    }

    fn frame(&self, d: [u8; 8]) -> CanFrame {
        CanFrame::new(sdo_response_id(self.node), &d).expect("8 bytes")
    }

    fn abort(&mut self, address: Address, code: AbortCode) -> Option<CanFrame> {
        self.transfer = ServerTransfer::Idle;
        Some(self.frame(sdo_abort(address, code)))
    }

    /// Answers one request frame; `None` for frames not addressed to this
    /// server and for the client's aborts.
    pub fn on_frame(
        &mut self,
        frame: &CanFrame,
        od: &mut dyn ObjectDictionary,
    ) -> Option<CanFrame> {
        if frame.id != sdo_request_id(self.node) {
            return None;
        }
        let d = frame.data();
        let zero = Address::new(0, 0);
        if d.len() != 8 {
            return self.abort(zero, AbortCode::GENERAL);
        }
        let ccs = d[0] >> 5;
        let mut out = [0u8; 8];
        match ccs {
            4 => {
                self.transfer = ServerTransfer::Idle;
                None
            }
            1 => {
                let address = Address::get(d);
                let expedited = d[0] & 0x02 != 0;
                let sized = d[0] & 0x01 != 0;
                if expedited {
                    let n = if sized {
                        usize::from((d[0] >> 2) & 0x03)
                    } else {
                        0
                    };
                    if let Err(code) = od.write(address, &d[4..8 - n]) {
                        return self.abort(address, code);
                    }
                    self.transfer = ServerTransfer::Idle;
                } else {
                    let size = sized.then(|| u32::from_le_bytes([d[4], d[5], d[6], d[7]]) as usize);
                    self.transfer = ServerTransfer::Download {
                        address,
                        data: Vec::new(),
                        size,
                        toggle: false,
                    };
                }
                out[0] = 0x60;
                address.put(&mut out);
                Some(self.frame(out))
            }
            0 => {
                let ServerTransfer::Download {
                    address,
                    data,
                    size,
                    toggle,
                } = &mut self.transfer
                else {
                    return self.abort(zero, AbortCode::COMMAND_SPECIFIER);
                };
                let address = *address;
                if (d[0] & 0x10 != 0) != *toggle {
                    return self.abort(address, AbortCode::TOGGLE_BIT);
                }
                let n = usize::from((d[0] >> 1) & 0x07);
                if data.len() + 7 > MAX_SEGMENTED {
                    return self.abort(address, AbortCode(0x0504_0005));
                }
                data.extend_from_slice(&d[1..8 - n]);
                out[0] = 0x20 | (u8::from(*toggle) << 4);
                *toggle = !*toggle;
                if d[0] & 0x01 != 0 {
                    let value = std::mem::take(data);
                    if size.is_some_and(|s| s != value.len()) {
                        return self.abort(address, AbortCode::LENGTH_MISMATCH);
                    }
                    self.transfer = ServerTransfer::Idle;
                    if let Err(code) = od.write(address, &value) {
                        return self.abort(address, code);
                    }
                }
                Some(self.frame(out))
            }
            2 => {
                let address = Address::get(d);
                let value = match od.read(address) {
                    Ok(v) => v,
                    Err(code) => return self.abort(address, code),
                };
                address.put(&mut out);
                if !value.is_empty() && value.len() <= 4 {
                    out[0] = 0x43 | (((4 - value.len()) as u8) << 2);
                    out[4..4 + value.len()].copy_from_slice(&value);
                    self.transfer = ServerTransfer::Idle;
                } else {
                    out[0] = 0x41;
                    out[4..8].copy_from_slice(&(value.len() as u32).to_le_bytes());
                    self.transfer = ServerTransfer::Upload {
                        data: value,
                        sent: 0,
                        toggle: false,
                    };
                }
                Some(self.frame(out))
            }
            3 => {
                let ServerTransfer::Upload { data, sent, toggle } = &mut self.transfer else {
                    return self.abort(zero, AbortCode::COMMAND_SPECIFIER);
                };
                if (d[0] & 0x10 != 0) != *toggle {
                    return self.abort(zero, AbortCode::TOGGLE_BIT);
                }
                let chunk = &data[*sent..(*sent + 7).min(data.len())];
                let last = *sent + chunk.len() >= data.len();
                out[0] =
                    (u8::from(*toggle) << 4) | (((7 - chunk.len()) as u8) << 1) | u8::from(last);
                out[1..1 + chunk.len()].copy_from_slice(chunk);
                *sent += chunk.len();
                *toggle = !*toggle;
                if last {
                    self.transfer = ServerTransfer::Idle;
                }
                Some(self.frame(out))
            }
            _ => self.abort(Address::get(d), AbortCode::COMMAND_SPECIFIER),
        }
    }
}

// ---------------------------------------------------------------- PDO

/// One PDO mapping entry: bits 31..16 index, 15..8 sub-index, 7..0 length
/// in bits (CiA 301 §7.4.7.1).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MappingEntry {
    pub address: Address,
    pub bits: u8,
}

impl MappingEntry {
    pub const fn new(index: u16, sub: u8, bits: u8) -> Self {
        Self {
            address: Address::new(index, sub),
            bits,
        }
    }
    pub const fn raw(self) -> u32 {
        ((self.address.index as u32) << 16) | ((self.address.sub as u32) << 8) | self.bits as u32
    }
    pub const fn from_raw(raw: u32) -> Self {
        Self::new((raw >> 16) as u16, (raw >> 8) as u8, raw as u8)
    }
}

/// Bit 31 of a PDO's COB-ID entry (0x14xx:01, 0x18xx:01): set, the PDO
/// does not exist (is disabled), which must hold while it is remapped.
pub const PDO_INVALID: u32 = 1 << 31;

/// Byte length of a mapping, `None` when it is not whole bytes or beyond 8.
pub fn mapping_bytes(entries: &[MappingEntry]) -> Option<usize> {
    let bits: u32 = entries.iter().map(|e| u32::from(e.bits)).sum();
    (bits <= 64 && entries.iter().all(|e| e.bits > 0 && e.bits % 8 == 0))
        .then_some(bits as usize / 8)
}

/// Up to eight of a PDO's bytes or fields, held without allocating (the
/// loop packs and unpacks PDOs every cycle). A mapping of whole bytes in
/// 8 has at most eight fields.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PdoParts<T> {
    items: [T; 8],
    len: usize,
}

impl<T> PdoParts<T> {
    pub fn as_slice(&self) -> &[T] {
        &self.items[..self.len]
    }
}

/// A PDO's data bytes.
pub type PdoBytes = PdoParts<u8>;
/// A PDO's fields, sign-extended.
pub type PdoFields = PdoParts<i64>;

/// Packs `values` by `entries` (little-endian, each cut to its width);
/// `None` for a mapping that is not whole bytes of at most 8, or values
/// that do not match it.
pub fn pack_pdo(entries: &[MappingEntry], values: &[i64]) -> Option<PdoBytes> {
    let len = mapping_bytes(entries)?;
    if values.len() != entries.len() {
        return None;
    }
    let mut out = PdoBytes { items: [0; 8], len };
    let mut at = 0;
    for (e, v) in entries.iter().zip(values) {
        let n = usize::from(e.bits / 8);
        out.items[at..at + n].copy_from_slice(&v.to_le_bytes()[..n]);
        at += n;
    }
    Some(out)
}

/// Unpacks a PDO, sign-extending each field; `None` for a mapping that
/// is not whole bytes of at most 8, or a frame whose length is not the
/// mapping's (which the caller reports: nothing is allocated here).
pub fn unpack_pdo(entries: &[MappingEntry], data: &[u8]) -> Option<PdoFields> {
    let len = mapping_bytes(entries)?;
    if data.len() != len {
        return None;
    }
    let mut at = 0;
    let mut out = PdoFields {
        items: [0; 8],
        len: entries.len(),
    };
    for (e, value) in entries.iter().zip(out.items.iter_mut()) {
        let n = usize::from(e.bits / 8);
        let mut raw = [0u8; 8];
        raw[..n].copy_from_slice(&data[at..at + n]);
        let shift = 64 - 8 * n as u32;
        *value = (i64::from_le_bytes(raw) << shift) >> shift;
        at += n;
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f(id: u16, data: &[u8]) -> CanFrame {
        CanFrame::new(id, data).unwrap()
    }
    const N1: NodeId = NodeId(1);

    // Curtis 1030 Acuity manual, Rev. C, §4 "CANopen communications"
    // (NMT): ID 0, byte 0 the command specifier 01/02/80/81/82, byte 1 the
    // node ID or 00 for all. Blink Marine PowerTrack CANopen manual REV1.4,
    // §7 "Stop CANopen node": the example frame 000 [02 15].
    #[test]
    fn nmt_vectors() {
        let n15 = NodeId::new(0x15).unwrap();
        assert_eq!(nmt_frame(NmtCommand::Stop, Some(n15)), f(0, &[0x02, 0x15]));
        assert_eq!(nmt_frame(NmtCommand::Start, None), f(0, &[0x01, 0x00]));
        for (command, byte) in [
            (NmtCommand::Start, 0x01),
            (NmtCommand::Stop, 0x02),
            (NmtCommand::EnterPreOperational, 0x80),
            (NmtCommand::ResetNode, 0x81),
            (NmtCommand::ResetCommunication, 0x82),
        ] {
            let frame = nmt_frame(command, Some(N1));
            assert_eq!(frame.data(), [byte, 1]);
            assert_eq!(decode_nmt(&frame), Ok((command, 1)));
        }
        assert!(decode_nmt(&f(0, &[0x01])).is_err());
        assert!(decode_nmt(&f(0, &[0x03, 1])).is_err());
    }

    // IXXAT CANio 250 Quickstart Manual v1.2, §5.1.8 "Heartbeat message":
    // ID 0x700 + node, one byte, 00 boot-up, 05 operational, 04 stopped,
    // 7F pre-operational. PowerTrack manual REV1.4, §8 "Boot-up service":
    // node 0x15 sends 715 [00].
    #[test]
    fn heartbeat_and_boot_up_vectors() {
        let n15 = NodeId::new(0x15).unwrap();
        assert_eq!(heartbeat_frame(n15, NmtState::BootUp), f(0x715, &[0x00]));
        for (state, byte) in [
            (NmtState::BootUp, 0x00),
            (NmtState::Stopped, 0x04),
            (NmtState::Operational, 0x05),
            (NmtState::PreOperational, 0x7f),
        ] {
            assert_eq!(decode_heartbeat(&f(0x701, &[byte])), Ok((N1, state)));
        }
        // The node-guarding toggle bit is not part of the state.
        assert_eq!(
            decode_heartbeat(&f(0x701, &[0x85])),
            Ok((N1, NmtState::Operational))
        );
        assert!(decode_heartbeat(&f(0x701, &[])).is_err());
        assert!(decode_heartbeat(&f(0x701, &[5, 0])).is_err());
        assert!(decode_heartbeat(&f(0x700, &[5])).is_err());
        assert!(decode_heartbeat(&f(0x701, &[0x06])).is_err());
    }

    // CANopenNode's CANopenEditor minimal_project.xdd, objects 0x1005,
    // 0x1006, 0x1019: SYNC on COB-ID 0x80; with counter overflow 0 the
    // SYNC has no data, with 2..240 one byte carrying the counter.
    #[test]
    fn sync_vectors() {
        assert_eq!(sync_frame(None), f(0x080, &[]));
        assert_eq!(sync_frame(Some(5)), f(0x080, &[5]));
        assert_eq!(decode_sync(&f(0x080, &[])), Ok(None));
        assert_eq!(decode_sync(&f(0x080, &[240])), Ok(Some(240)));
        assert!(decode_sync(&f(0x080, &[1, 2])).is_err());
        assert!(decode_sync(&f(0x081, &[])).is_err());
    }

    // FAULHABER MC 5010 Communications Manual, 4th ed. 2018, §3.6
    // "Emergency object": ID 0x80 + node, 8 bytes: Error0 (LB), Error1
    // (HB), error register 0x1001, FAULHABER error register FE0/FE1, then
    // 0 0 0; code 0x3210 is over-voltage (its Tab. 9, error mask 0x0004,
    // register bit 2). Rockwell 20-COMM-K User Manual, Table C.C: bytes 0-1
    // code, 2 register, 3-7 manufacturer specific.
    #[test]
    fn emcy_vectors() {
        let frame = f(0x081, &[0x10, 0x32, 0x05, 0x04, 0x00, 0, 0, 0]);
        let (node, emcy) = Emcy::decode(&frame).unwrap();
        assert_eq!(node, N1);
        assert_eq!(emcy.error_code, 0x3210);
        assert_eq!(emcy.error_register, 0x05);
        assert_eq!(emcy.manufacturer, [0x04, 0, 0, 0, 0]);
        assert_eq!(emcy.frame(N1), frame);
        let text = emcy.to_string();
        assert!(text.contains("0x3210 (DC link over-voltage)"), "{text}");
        assert!(text.contains("[generic, voltage]"), "{text}");
        assert_eq!(describe_emcy_code(0x4310), "excess temperature (drive)");
        assert_eq!(
            describe_emcy_code(0x8130),
            "life guard error or heartbeat error"
        );
        assert_eq!(describe_emcy_code(0xff42), "device specific");
        assert!(Emcy::decode(&f(0x081, &[0x10, 0x32, 0x05])).is_err());
        assert!(Emcy::decode(&f(0x080, &[0; 8])).is_err());
    }

    // Vacon NX OPTC6 CANopen User Manual, Appendix B "SDO messages":
    // upload request 601 [40 idx-lo idx-hi sub 00 00 00 00], answer 0x43
    // for 4 data bytes; download of 2 bytes 0x2B, answer 581 [60 idx sub].
    #[test]
    fn expedited_sdo_vectors() {
        let mut client = SdoClient::new(N1, 100_000_000);
        let request = client.upload(Address::new(0x1000, 0), 0).unwrap();
        assert_eq!(request, f(0x601, &[0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0]));
        let answer = f(0x581, &[0x43, 0x00, 0x10, 0x00, 0x92, 0x01, 0x02, 0x00]);
        assert_eq!(
            client.on_frame(&answer, 1),
            SdoEvent::Uploaded(vec![0x92, 0x01, 0x02, 0x00])
        );
        // 0x6040 = 0x000F: two bytes, n = 2.
        let request = client
            .download(Address::new(0x6040, 0), &0x000fu16.to_le_bytes(), 2)
            .unwrap();
        assert_eq!(
            request,
            f(0x601, &[0x2b, 0x40, 0x60, 0x00, 0x0f, 0x00, 0, 0])
        );
        // A frame for another node changes nothing.
        assert_eq!(
            client.on_frame(&f(0x582, &[0x60, 0x40, 0x60, 0, 0, 0, 0, 0]), 3),
            SdoEvent::Ignored
        );
        let answer = f(0x581, &[0x60, 0x40, 0x60, 0x00, 0, 0, 0, 0]);
        assert_eq!(client.on_frame(&answer, 3), SdoEvent::Downloaded);
        // 4 bytes is 0x23, 1 byte 0x2F.
        let r = client
            .download(Address::new(0x1006, 0), &1000u32.to_le_bytes(), 4)
            .unwrap();
        assert_eq!(r.data()[0], 0x23);
        assert_eq!(&r.data()[4..], &[0xe8, 0x03, 0, 0]);
        client.on_frame(&f(0x581, &[0x60, 0x06, 0x10, 0, 0, 0, 0, 0]), 5);
        let r = client.download(Address::new(0x6060, 0), &[8], 6).unwrap();
        assert_eq!(r, f(0x601, &[0x2f, 0x60, 0x60, 0x00, 0x08, 0, 0, 0]));
    }

    // ABB FCAN-01 User Manual, "Initiate SDO Upload Protocol" (p. 126):
    // e = 0, s = 1 puts the byte count in d. Danfoss FC 300 CANopen
    // MG.33.J1.02, "Upload segment" (p. 42): request ccs = 3 with the
    // toggle in bit 4; answer bit 4 toggle, bits 3..1 n (unused bytes),
    // bit 0 c (last segment).
    #[test]
    fn segmented_upload_vectors() {
        let mut client = SdoClient::new(N1, 100_000_000);
        let name = b"tether402"; // 9 bytes: 7 + 2.
        let r = client.upload(Address::new(0x1008, 0), 0).unwrap();
        assert_eq!(r.data()[0], 0x40);
        let initiate = f(0x581, &[0x41, 0x08, 0x10, 0x00, 9, 0, 0, 0]);
        assert_eq!(
            client.on_frame(&initiate, 1),
            SdoEvent::Send(f(0x601, &[0x60, 0, 0, 0, 0, 0, 0, 0]))
        );
        let mut seg1 = [0u8; 8];
        seg1[1..8].copy_from_slice(&name[..7]);
        assert_eq!(
            client.on_frame(&f(0x581, &seg1), 2),
            SdoEvent::Send(f(0x601, &[0x70, 0, 0, 0, 0, 0, 0, 0]))
        );
        // Toggle 1, n = 5, c = 1: 0x10 | 0x0A | 0x01.
        let seg2 = f(0x581, &[0x1b, b'0', b'2', 0, 0, 0, 0, 0]);
        assert_eq!(client.on_frame(&seg2, 3), SdoEvent::Uploaded(name.to_vec()));
        // Against our server: the same bytes on the wire.
        let mut od = TestOd::default();
        let mut server = SdoServer::new(N1);
        let r = client.upload(Address::new(0x1008, 0), 4).unwrap();
        assert_eq!(server.on_frame(&r, &mut od), Some(initiate));
        let r = f(0x601, &[0x60, 0, 0, 0, 0, 0, 0, 0]);
        assert_eq!(server.on_frame(&r, &mut od), Some(f(0x581, &seg1)));
    }

    // The download counterpart (ccs 1 initiate with s = 1, then ccs 0
    // segments answered by scs 1 with the same toggle), as in ICP DAS
    // PM-3133i User's Manual v1.02, §8.2.1.2.
    #[test]
    fn segmented_download_vectors() {
        let mut client = SdoClient::new(N1, 100_000_000);
        let value = b"ABCDEFGHIJ"; // 10 bytes: 7 + 3.
        let r = client.download(Address::new(0x2000, 0), value, 0).unwrap();
        assert_eq!(r, f(0x601, &[0x21, 0x00, 0x20, 0x00, 10, 0, 0, 0]));
        let ack = f(0x581, &[0x60, 0x00, 0x20, 0x00, 0, 0, 0, 0]);
        assert_eq!(
            client.on_frame(&ack, 1),
            SdoEvent::Send(f(0x601, &[0x00, b'A', b'B', b'C', b'D', b'E', b'F', b'G']))
        );
        // Toggle 1, n = 4, c = 1: 0x10 | 0x08 | 0x01.
        assert_eq!(
            client.on_frame(&f(0x581, &[0x20, 0, 0, 0, 0, 0, 0, 0]), 2),
            SdoEvent::Send(f(0x601, &[0x19, b'H', b'I', b'J', 0, 0, 0, 0]))
        );
        assert_eq!(
            client.on_frame(&f(0x581, &[0x30, 0, 0, 0, 0, 0, 0, 0]), 3),
            SdoEvent::Downloaded
        );
        // A server answering with the wrong toggle is aborted with 0x05030000.
        client.download(Address::new(0x2000, 0), value, 4).unwrap();
        client.on_frame(&ack, 5);
        match client.on_frame(&f(0x581, &[0x30, 0, 0, 0, 0, 0, 0, 0]), 6) {
            SdoEvent::Failed(SdoError::Protocol { .. }, Some(abort)) => {
                assert_eq!(
                    abort,
                    f(0x601, &[0x80, 0x00, 0x20, 0x00, 0x00, 0x00, 0x03, 0x05])
                )
            }
            other => panic!("{other:?}"),
        }
    }

    // ABB FCAN-01 User Manual, abort code table (p. 129): 0602 0000h
    // object does not exist, 0604 0041h cannot be mapped, 0604 0042h
    // exceeds the PDO length, 0504 0000h SDO protocol time-out. The abort
    // frame is scs 4 (0x80), the object, and the code little-endian.
    #[test]
    fn abort_vectors_and_timeout() {
        let mut client = SdoClient::new(N1, 100_000_000);
        client.upload(Address::new(0x2000, 0), 0).unwrap();
        let abort = f(0x581, &[0x80, 0x00, 0x20, 0x00, 0x00, 0x00, 0x02, 0x06]);
        let SdoEvent::Failed(e, None) = client.on_frame(&abort, 1) else {
            panic!()
        };
        assert_eq!(
            e,
            SdoError::Aborted {
                address: Address::new(0x2000, 0),
                code: AbortCode::NO_OBJECT
            }
        );
        assert_eq!(
            e.to_string(),
            "SDO 0x2000:00: the drive answered with abort 0x06020000 \
             (object does not exist in the object dictionary)"
        );
        assert_eq!(
            AbortCode(0x0604_0041).describe(),
            "object cannot be mapped to the PDO"
        );
        assert!(
            AbortCode(0x0604_0042)
                .describe()
                .contains("exceed the PDO length")
        );
        // Timeout: nothing before the deadline, then the error and an
        // abort 0x05040000 for the server.
        client.upload(Address::new(0x6041, 0), 1_000).unwrap();
        assert!(client.check_timeout(100_000_999).is_none());
        let (e, frame) = client.check_timeout(100_001_000).unwrap();
        assert!(matches!(
            e,
            SdoError::TimedOut {
                timeout_ms: 100,
                ..
            }
        ));
        assert_eq!(
            frame,
            f(0x601, &[0x80, 0x41, 0x60, 0x00, 0x00, 0x00, 0x04, 0x05])
        );
        assert!(client.is_idle());
        // Short or malformed answers are errors, not panics.
        client.upload(Address::new(0x6041, 0), 0).unwrap();
        assert!(matches!(
            client.on_frame(&f(0x581, &[0x43, 0x41]), 1),
            SdoEvent::Failed(..)
        ));
    }

    /// A transfer its caller gave up on (the bus failed under it) is
    /// cancelled with an abort 0x08000000, and the next one starts: the
    /// client is not left busy for good.
    #[test]
    fn a_cancelled_transfer_frees_the_client() {
        let mut client = SdoClient::new(N1, 100_000_000);
        assert!(client.cancel().is_none(), "nothing to cancel");
        client
            .download(Address::new(0x6065, 0), &[1, 0, 0, 0], 0)
            .unwrap();
        assert!(matches!(
            client.upload(Address::new(0x6041, 0), 1),
            Err(SdoError::Busy { .. })
        ));
        assert_eq!(
            client.cancel(),
            Some(f(0x601, &[0x80, 0x65, 0x60, 0x00, 0x00, 0x00, 0x00, 0x08]))
        );
        assert!(client.is_idle());
        client.upload(Address::new(0x6041, 0), 2).unwrap();
    }

    /// A segmented upload with no announced size that never ends is
    /// aborted past MAX_SEGMENTED, not collected for ever.
    #[test]
    fn an_endless_segmented_upload_is_aborted() {
        let mut client = SdoClient::new(N1, 100_000_000);
        client.upload(Address::new(0x1008, 0), 0).unwrap();
        // Initiate answer: scs 2, segmented, no size.
        let initiate = f(0x581, &[0x40, 0x08, 0x10, 0x00, 0, 0, 0, 0]);
        assert!(matches!(client.on_frame(&initiate, 1), SdoEvent::Send(_)));
        let mut toggle = 0u8;
        for k in 0.. {
            let segment = f(0x581, &[toggle, b'x', b'x', b'x', b'x', b'x', b'x', b'x']);
            toggle ^= 0x10;
            match client.on_frame(&segment, 2 + k) {
                SdoEvent::Send(_) => assert!(k * 7 <= MAX_SEGMENTED as u64),
                SdoEvent::Failed(_, Some(abort)) => {
                    assert_eq!(abort.data()[4..8], 0x0504_0005u32.to_le_bytes());
                    break;
                }
                other => panic!("{other:?}"),
            }
        }
        assert!(client.is_idle());
    }

    // Parker COMPAX-S CANopen manual, §6.7.3: 0x1600:01 default 0x60400010
    // (control word 0x6040:00, 16 bits). TR-Electronic LP-46 manual p. 101:
    // bits 31-16 index, 15-8 sub-index, 7-0 length, e.g. 0x6020:01 of 32
    // bits. Kendrion MIX 04 manual p. 322: 0x73300308 is 0x7330:03, 8 bits.
    #[test]
    fn pdo_mapping_entry_vectors() {
        assert_eq!(MappingEntry::new(0x6040, 0, 16).raw(), 0x6040_0010);
        assert_eq!(
            MappingEntry::from_raw(0x6020_0120),
            MappingEntry::new(0x6020, 1, 32)
        );
        assert_eq!(
            MappingEntry::from_raw(0x7330_0308),
            MappingEntry::new(0x7330, 3, 8)
        );
        let rpdo = [
            MappingEntry::new(0x6040, 0, 16),
            MappingEntry::new(0x607a, 0, 32),
        ];
        assert_eq!(mapping_bytes(&rpdo), Some(6));
        let data = pack_pdo(&rpdo, &[0x000f, -2]).unwrap();
        assert_eq!(data.as_slice(), [0x0f, 0x00, 0xfe, 0xff, 0xff, 0xff]);
        let fields = unpack_pdo(&rpdo, data.as_slice()).unwrap();
        assert_eq!(fields.as_slice(), [0x000f, -2]);
        assert!(unpack_pdo(&rpdo, &data.as_slice()[..5]).is_none());
        let too_long = [MappingEntry::new(0x607a, 0, 32); 3];
        assert_eq!(mapping_bytes(&too_long), None);
        assert_eq!(mapping_bytes(&[MappingEntry::new(0x6040, 0, 0)]), None);
    }

    #[derive(Default)]
    struct TestOd {
        blob: Vec<u8>,
    }
    impl ObjectDictionary for TestOd {
        fn read(&mut self, a: Address) -> Result<Vec<u8>, AbortCode> {
            match (a.index, a.sub) {
                (0x1008, 0) => Ok(b"tether402".to_vec()),
                (0x2000, 0) => Ok(self.blob.clone()),
                _ => Err(AbortCode::NO_OBJECT),
            }
        }
        fn write(&mut self, a: Address, v: &[u8]) -> Result<(), AbortCode> {
            match (a.index, a.sub) {
                (0x2000, 0) => {
                    self.blob = v.to_vec();
                    Ok(())
                }
                (0x1008, 0) => Err(AbortCode::READ_ONLY),
                _ => Err(AbortCode::NO_OBJECT),
            }
        }
    }

    /// Runs one transfer between our client and server to completion.
    fn exchange(
        client: &mut SdoClient,
        server: &mut SdoServer,
        od: &mut TestOd,
        first: CanFrame,
    ) -> SdoEvent {
        let mut request = first;
        for _ in 0..100 {
            let answer = server.on_frame(&request, od).expect("an answer");
            match client.on_frame(&answer, 0) {
                SdoEvent::Send(next) => request = next,
                done => return done,
            }
        }
        panic!("no end")
    }

    #[test]
    fn client_and_server_round_trip_every_length() {
        let mut od = TestOd::default();
        let mut server = SdoServer::new(N1);
        let mut client = SdoClient::new(N1, 1);
        for len in 0..40usize {
            let value: Vec<u8> = (0..len as u8).map(|b| b.wrapping_mul(37)).collect();
            let first = client.download(Address::new(0x2000, 0), &value, 0).unwrap();
            assert_eq!(
                exchange(&mut client, &mut server, &mut od, first),
                SdoEvent::Downloaded
            );
            assert_eq!(od.blob, value);
            let first = client.upload(Address::new(0x2000, 0), 0).unwrap();
            assert_eq!(
                exchange(&mut client, &mut server, &mut od, first),
                SdoEvent::Uploaded(value)
            );
        }
        let first = client.download(Address::new(0x1008, 0), b"x", 0).unwrap();
        assert!(matches!(
            exchange(&mut client, &mut server, &mut od, first),
            SdoEvent::Failed(
                SdoError::Aborted {
                    code: AbortCode::READ_ONLY,
                    ..
                },
                None
            )
        ));
    }

    /// A server that answers after the client's timeout, or whose answer
    /// crosses the client's abort: the late answer, abort or segment is
    /// not the next request's, and the real answer still completes it.
    /// The old client failed the next transfer on the late answer
    /// ("initiate answer for 0x1000:00", "unexpected server command
    /// specifier 2"), as two vcan runs in CI did.
    #[test]
    fn a_late_answer_to_a_timed_out_request_is_not_taken_for_the_next() {
        let mut od = TestOd::default();
        let mut server = SdoServer::new(N1);
        let mut client = SdoClient::new(N1, 1_000);
        // The device type read times out; the server answers it late.
        let slow = client.upload(Address::new(0x1000, 0), 0).unwrap();
        let late_upload = server.on_frame(&slow, &mut od).unwrap();
        assert!(client.check_timeout(1_000).is_some());
        let late_abort = f(0x581, &[0x80, 0x00, 0x10, 0x00, 0x00, 0x00, 0x04, 0x05]);
        let late_segment = f(0x581, &[0x00, 0x00, 0x10, 0x00, 1, 2, 3, 4]);
        // The next transfers: a download, then an upload of another
        // object, each fed every late frame before its own answer.
        let first = client
            .download(Address::new(0x2000, 0), &[7, 8], 2_000)
            .unwrap();
        for late in [&late_upload, &late_abort, &late_segment] {
            assert_eq!(client.on_frame(late, 2_001), SdoEvent::Ignored);
        }
        assert_eq!(
            exchange(&mut client, &mut server, &mut od, first),
            SdoEvent::Downloaded
        );
        let first = client.upload(Address::new(0x2000, 0), 3_000).unwrap();
        for late in [&late_upload, &late_abort] {
            assert_eq!(client.on_frame(late, 3_001), SdoEvent::Ignored);
        }
        assert_eq!(
            exchange(&mut client, &mut server, &mut od, first),
            SdoEvent::Uploaded(vec![7, 8])
        );
        assert_eq!(client.stale_answers(), 5);
        // A segmented download's first segment answer is not stale: the
        // initiate answer came, and the toggle bit guards from there.
        let first = client
            .download(Address::new(0x2000, 0), &[1; 12], 4_000)
            .unwrap();
        assert_eq!(
            exchange(&mut client, &mut server, &mut od, first),
            SdoEvent::Downloaded
        );
        assert_eq!((od.blob.len(), client.stale_answers()), (12, 5));
        // An abort for our own object still fails the transfer.
        client.upload(Address::new(0x6041, 0), 5_000).unwrap();
        let ours = f(0x581, &[0x80, 0x41, 0x60, 0x00, 0x00, 0x00, 0x02, 0x06]);
        assert!(matches!(
            client.on_frame(&ours, 5_001),
            SdoEvent::Failed(SdoError::Aborted { .. }, None)
        ));
    }

    #[test]
    fn no_frame_panics_the_decoders() {
        let mut client = SdoClient::new(N1, 1);
        let mut server = SdoServer::new(N1);
        let mut od = TestOd::default();
        let mut seed = 12345u64;
        for _ in 0..20_000 {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let len = (seed >> 60) as usize % 9;
            let bytes = seed.to_le_bytes();
            let id = [0x000, 0x080, 0x081, 0x581, 0x601, 0x701][(seed >> 40) as usize % 6];
            let frame = f(id, &bytes[..len]);
            let _ = decode_nmt(&frame);
            let _ = decode_sync(&frame);
            let _ = decode_heartbeat(&frame);
            let _ = Emcy::decode(&frame);
            if client.is_idle() {
                let _ = client.upload(Address::new(0x2000, 0), 0);
            }
            let _ = client.on_frame(&frame, 0);
            let _ = server.on_frame(&frame, &mut od);
        }
    }
}
