//! Platform drivers: where the loop's commands go. One trait, so the
//! serial and CAN drivers of the wire protocol, the CiA 402 master
//! ([`cia402`]) and the in-process simulated rig plug in unchanged.

mod can;
pub mod cia402;

pub use can::{CanPlatform, send_fd_message};

use std::io::{Read, Write};
use std::time::Duration;

use firmware_proto::serial::{FrameDecoder, MAX_FRAME_LEN, encode_frame};
use firmware_proto::{
    Message, PlatformFeedback, PlatformHeartbeat, PlatformIdentity, PlatformSetpoint,
    TunnelSetpoint,
};

use crate::control::PlatformCommand;

#[derive(Debug, thiserror::Error)]
pub enum PlatformError {
    #[error("cannot open platform port {path}: {cause}")]
    Open {
        path: String,
        cause: serialport::Error,
    },
    #[error("platform port {path}: {cause}")]
    Io { path: String, cause: std::io::Error },
}

/// What the platform last reported.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlatformStatus {
    pub feedback: Option<PlatformFeedback>,
    pub heartbeat: Option<PlatformHeartbeat>,
    /// What the platform answered to `PlatformCommand::RequestIdentity`.
    pub identity: Option<PlatformIdentity>,
    pub messages: u64,
}

impl PlatformStatus {
    /// Takes in one message from the platform; whether it was one.
    pub fn take(&mut self, message: Message) -> bool {
        match message {
            Message::PlatformFeedback(f) => self.feedback = Some(f),
            Message::PlatformHeartbeat(h) => self.heartbeat = Some(h),
            Message::PlatformIdentity(i) => self.identity = Some(i),
            _ => return false,
        }
        self.messages += 1;
        true
    }
}

/// What became of a command at the platform: what the host's model of
/// the stages must take in.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Delivery {
    /// Sent as the setpoint of the sample it was computed from, which the
    /// platform's latch (`firmware_proto::latch`) places.
    Latched,
    /// Not sent: the drive takes one target a cycle, and this command
    /// fell between cycles.
    Skipped,
    /// A cycle went out: SYNC number `sync` (counted as the drive's
    /// feedback counts them). It applies the target the drive received a
    /// cycle ago, `position` on stage axis `axis` (0 pitch, 1 surge, 2
    /// heave) as the encoder's counts round it, which the drive's
    /// position loop reaches over the next `interpolated_over` samples
    /// (0x60C2, one cycle), linearly from the last. This command's own
    /// target waits for the next SYNC.
    Synced {
        axis: usize,
        position: f64,
        sync: u64,
        interpolated_over: u32,
    },
}

pub trait Platform {
    /// Sends the command computed from balance sample `sequence`.
    fn command(
        &mut self,
        sequence: u32,
        command: &PlatformCommand,
    ) -> Result<Delivery, PlatformError>;
    /// Takes in whatever the platform has sent, without waiting.
    fn poll(&mut self) -> Result<&PlatformStatus, PlatformError>;
    /// Sends a lifecycle command (Enable, Disable, QuickStop, FaultReset,
    /// RequestIdentity). Its effect is seen in the next heartbeats (or the
    /// identity in [`PlatformStatus::identity`]), not here.
    fn control(&mut self, command: firmware_proto::PlatformCommand) -> Result<(), PlatformError>;
    /// Leaves the platform safe at the run's end; what was done, for the
    /// run's output.
    fn finish(&mut self) -> Result<Option<String>, PlatformError> {
        Ok(None)
    }
    /// Why the platform reports a fault, decoded, where its protocol says
    /// more than a code (a CiA 402 drive's EMCY).
    fn fault_text(&self) -> Option<String> {
        None
    }
    /// Whether the platform keeps `firmware_proto::latch`'s rule: a
    /// setpoint past its tick dropped, a missed tick continued along the
    /// line. A CiA 402 drive instead takes a late target at its next SYNC
    /// and otherwise holds.
    fn drops_late_setpoints(&self) -> bool {
        true
    }
    /// Whether the feedback's `sequence` is the balance sample it was made
    /// at (a platform on the balance's sample clock), so that the host can
    /// hold its model against it. A CiA 402 drive's is the SYNC its TPDO
    /// answered, which [`Delivery::Synced`] places.
    fn reports_on_sample_clock(&self) -> bool {
        true
    }
    /// Whether the platform walks the wire protocol's lifecycle (identity,
    /// Enable, QuickStop, Disable, each seen in its heartbeat), which the
    /// host then runs (`run::lifecycle`). A CiA 402 drive walks its own
    /// state machine at start-up and finish instead.
    fn has_lifecycle(&self) -> bool {
        false
    }
}

/// The platform on a serial port speaking `firmware-proto`.
pub struct SerialPlatform {
    path: String,
    port: Box<dyn serialport::SerialPort>,
    decoder: FrameDecoder,
    status: PlatformStatus,
    last_tunnel: Option<f32>,
}

impl SerialPlatform {
    pub fn open(path: &str, baud: u32) -> Result<Self, PlatformError> {
        let port = serialport::new(path, baud)
            .timeout(Duration::from_millis(100))
            .open()
            .map_err(|cause| PlatformError::Open {
                path: path.to_owned(),
                cause,
            })?;
        Ok(Self {
            path: path.to_owned(),
            port,
            decoder: FrameDecoder::new(),
            status: PlatformStatus::default(),
            last_tunnel: None,
        })
    }

    fn send(&mut self, message: &Message) -> Result<(), PlatformError> {
        let mut frame = [0u8; MAX_FRAME_LEN];
        let n = encode_frame(message, &mut frame).map_err(|e| PlatformError::Io {
            path: self.path.clone(),
            cause: std::io::Error::other(format!("cannot frame {message:?}: {e:?}")),
        })?;
        self.port
            .write_all(&frame[..n])
            .map_err(|cause| PlatformError::Io {
                path: self.path.clone(),
                cause,
            })
    }
}

/// The exact values a platform receives for a command: the wire carries
/// `f32`, and the loop's own estimate of the stage's motion must use what
/// the stage was actually told.
pub fn as_sent(command: &PlatformCommand) -> ([f32; 3], f32) {
    let p = command.pose;
    (
        [p.pitch as f32, p.surge as f32, p.heave as f32],
        command.tunnel_speed as f32,
    )
}

/// The messages of a command, in the order they go out: the tunnel's
/// setpoint first (only when it changed), because a lockstep device
/// advances on the platform's.
pub fn setpoint_messages(
    sequence: u32,
    command: &PlatformCommand,
    last_tunnel: &mut Option<f32>,
) -> (Option<Message>, Message) {
    let (position, tunnel) = as_sent(command);
    let tunnel_message = (*last_tunnel != Some(tunnel)).then(|| {
        *last_tunnel = Some(tunnel);
        Message::TunnelSetpoint(TunnelSetpoint {
            speed_m_per_s: tunnel,
        })
    });
    (
        tunnel_message,
        Message::PlatformSetpoint(PlatformSetpoint {
            sample_sequence: sequence,
            position,
        }),
    )
}

impl Platform for SerialPlatform {
    fn has_lifecycle(&self) -> bool {
        true
    }

    fn command(
        &mut self,
        sequence: u32,
        command: &PlatformCommand,
    ) -> Result<Delivery, PlatformError> {
        let (tunnel, setpoint) = setpoint_messages(sequence, command, &mut self.last_tunnel);
        if let Some(tunnel) = tunnel {
            self.send(&tunnel)?;
        }
        self.send(&setpoint)?;
        Ok(Delivery::Latched)
    }

    fn control(&mut self, command: firmware_proto::PlatformCommand) -> Result<(), PlatformError> {
        self.send(&Message::PlatformCommand(command))
    }

    fn poll(&mut self) -> Result<&PlatformStatus, PlatformError> {
        let waiting = self.port.bytes_to_read().map_err(|e| PlatformError::Io {
            path: self.path.clone(),
            cause: e.into(),
        })?;
        let mut buf = [0u8; 1024];
        let mut left = waiting as usize;
        while left > 0 {
            let n = self
                .port
                .read(&mut buf[..left.min(1024)])
                .map_err(|cause| PlatformError::Io {
                    path: self.path.clone(),
                    cause,
                })?;
            if n == 0 {
                break;
            }
            left = left.saturating_sub(n);
            for b in &buf[..n] {
                if let Some(Ok(message)) = self.decoder.push(*b) {
                    self.status.take(message);
                }
            }
        }
        Ok(&self.status)
    }
}
