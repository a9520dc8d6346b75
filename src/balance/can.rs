//! The CAN balance driver over SocketCAN: CAN FD (one frame a sample) or
//! classic CAN (three frames a sample, reassembled), read blocking in the
//! caller's thread like the serial driver.
//!
//! The kernel filter passes only the balance's IDs, so the sample stream
//! never wakes the reader for platform traffic; error frames are enabled
//! and counted as bus errors.

use std::time::Duration;

use firmware_proto::can::{
    BusTiming, ClassicReassembler, FD_SAMPLE_LEN, RateTooHigh, check_sample_rate, decode_fd_sample,
    id,
};
use firmware_proto::{BalanceIdentity, BalanceSample, Message};
use socketcan::{
    CanAnyFrame, CanFdSocket, CanFilter, EmbeddedFrame, Frame, ShouldRetry, Socket, SocketOptions,
};

use super::serial::{BalanceError, BalanceSource};
use super::stream::{
    ReceivedSample, SampleOrder, StreamAccounting, StreamStats, extend_sequence_24,
};

/// Which frame layout the balance uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum CanLayout {
    Fd,
    Classic,
}

/// A balance rate the configured bus cannot carry; it shows the arithmetic.
#[derive(Clone, Copy, Debug, PartialEq, thiserror::Error)]
#[error("{}", describe_refusal(*timing, refusal))]
pub struct CanRateRefused {
    pub timing: BusTiming,
    pub refusal: RateTooHigh,
}

/// Refuses a rate the configured bus cannot carry; the bus load it takes.
pub fn check_can_rate(
    timing: BusTiming,
    rate_hz: u32,
    max_load: f64,
) -> Result<f64, CanRateRefused> {
    check_sample_rate(timing, rate_hz, max_load)
        .map_err(|refusal| CanRateRefused { timing, refusal })
}

fn describe_refusal(timing: BusTiming, e: &RateTooHigh) -> String {
    let c = e.cost;
    let per_frame = match timing.data_bps {
        None => format!(
            "{} bits at {} bit/s",
            c.nominal_bits_per_frame, timing.nominal_bps
        ),
        Some(data) => format!(
            "{} bits at {} bit/s + {} bits at {} bit/s",
            c.nominal_bits_per_frame, timing.nominal_bps, c.data_bits_per_frame, data
        ),
    };
    format!(
        "a balance rate of {} Hz does not fit this CAN bus: one sample is {} frame(s) of {per_frame} \
         (worst-case bit stuffing) = {:.1} us, so {} Hz needs {:.0}% of the bus, above the {:.0}% allowed; \
         the highest rate is {} Hz",
        e.rate_hz,
        c.frames,
        c.seconds * 1e6,
        e.rate_hz,
        e.load * 100.0,
        e.max_load * 100.0,
        e.max_rate_hz
    )
}

pub struct CanBalance {
    interface: String,
    socket: CanFdSocket,
    layout: CanLayout,
    sample_rate_hz: u32,
    reassembler: ClassicReassembler,
    accounting: StreamAccounting,
    identity: Option<BalanceIdentity>,
}

impl CanBalance {
    /// Opens `interface` after checking that `sample_rate_hz` fits `timing`
    /// at `max_load`; the error for a rate that does not fit shows why.
    pub fn open(
        interface: &str,
        layout: CanLayout,
        timing: BusTiming,
        sample_rate_hz: u32,
        max_load: f64,
    ) -> Result<Self, BalanceError> {
        let io = |cause| BalanceError::Io {
            path: interface.to_owned(),
            cause,
        };
        let wants_fd = layout == CanLayout::Fd;
        if wants_fd != timing.data_bps.is_some() {
            return Err(io(std::io::Error::other(
                "the CAN FD layout needs a data-phase bit rate, and the classic layout must not have one",
            )));
        }
        check_can_rate(timing, sample_rate_hz, max_load)
            .map_err(|m| io(std::io::Error::other(m)))?;
        let socket = CanFdSocket::open(interface).map_err(io)?;
        // A stall of the reading thread must cost latency, not samples: the
        // receive buffer holds about a second of frames (a frame costs the
        // kernel ~1 KB), past the ~0.4 s stalls seen on shared machines.
        // Forced past rmem_max where allowed; otherwise as large as it may.
        {
            use nix::sys::socket::{setsockopt, sockopt};
            const RECEIVE_BUFFER_BYTES: usize = 16 << 20;
            let fd = std::os::fd::AsFd::as_fd(&socket);
            if setsockopt(&fd, sockopt::RcvBufForce, &RECEIVE_BUFFER_BYTES).is_err() {
                let _ = setsockopt(&fd, sockopt::RcvBuf, &RECEIVE_BUFFER_BYTES);
            }
        }
        let filters: Vec<CanFilter> = id::FROM_BALANCE
            .iter()
            .map(|i| CanFilter::new(u32::from(*i), 0x7ff))
            .collect();
        socket.set_filters(&filters).map_err(io)?;
        socket.set_error_filter_accept_all().map_err(io)?;
        Ok(Self {
            interface: interface.to_owned(),
            socket,
            layout,
            sample_rate_hz,
            reassembler: ClassicReassembler::new(),
            accounting: StreamAccounting::default(),
            identity: None,
        })
    }

    /// Samples abandoned with classic parts missing.
    pub fn incomplete_samples(&self) -> u32 {
        self.reassembler.incomplete
    }

    fn handle(&mut self, frame: CanAnyFrame, deliver: &mut dyn FnMut(ReceivedSample, SampleOrder)) {
        let received_ns = crate::clock::monotonic_ns();
        let mut deliver = |s, o| deliver(s, o);
        self.accounting.stats.bytes += match &frame {
            CanAnyFrame::Normal(f) => f.data().len() as u64,
            CanAnyFrame::Fd(f) => f.data().len() as u64,
            _ => 0,
        };
        match (frame, self.layout) {
            (CanAnyFrame::Error(_), _) => self.accounting.stats.bus_errors += 1,
            (CanAnyFrame::Fd(f), CanLayout::Fd)
                if !f.is_extended() && f.raw_id() == u32::from(id::BALANCE_SAMPLE) =>
            {
                match decode_fd_sample(f.data(), self.sample_rate_hz) {
                    Ok(sample) => self.accounting.sample(sample, received_ns, &mut deliver),
                    Err(_) => self.count_bad_frame(),
                }
            }
            (CanAnyFrame::Normal(f), CanLayout::Classic)
                if !f.is_extended()
                    && (u32::from(id::BALANCE_SAMPLE)..=u32::from(id::BALANCE_SAMPLE_PART_2))
                        .contains(&f.raw_id()) =>
            {
                let part = (f.raw_id() - u32::from(id::BALANCE_SAMPLE)) as u8;
                match self.reassembler.push(part, f.data()) {
                    None => {}
                    Some(Ok(classic)) => {
                        let sequence = extend_sequence_24(
                            self.accounting.last_sequence(),
                            classic.sequence_24,
                        );
                        let sample = BalanceSample {
                            sequence,
                            device_time_us: u64::from(sequence) * 1_000_000
                                / u64::from(self.sample_rate_hz.max(1)),
                            counts: classic.counts,
                            status: classic.status,
                        };
                        self.accounting.sample(sample, received_ns, &mut deliver);
                    }
                    Some(Err(_)) => self.count_bad_frame(),
                }
            }
            (CanAnyFrame::Fd(f), _) if f.raw_id() == u32::from(id::BALANCE_IDENTITY) => {
                match firmware_proto::can::decode_fd_message(id::BALANCE_IDENTITY, f.data()) {
                    Ok(Message::BalanceIdentity(identity)) => {
                        self.identity = Some(identity);
                        self.accounting.stats.frames += 1;
                        self.accounting.stats.other_messages += 1;
                    }
                    _ => self.count_bad_frame(),
                }
            }
            // A sample frame in the other layout, or one the filter let by.
            _ => self.count_bad_frame(),
        }
    }

    fn count_bad_frame(&mut self) {
        self.accounting.stats.framing_errors += 1;
    }
}

impl BalanceSource for CanBalance {
    fn poll(
        &mut self,
        timeout: Duration,
        deliver: &mut dyn FnMut(ReceivedSample, SampleOrder),
    ) -> Result<usize, BalanceError> {
        let mut delivered = 0;
        let mut count = |s: ReceivedSample, o: SampleOrder| {
            delivered += 1;
            deliver(s, o)
        };
        // Block for the first frame, then drain what is already queued.
        let first = match self.socket.read_frame_timeout(timeout) {
            Ok(frame) => frame,
            Err(e)
                if e.should_retry()
                    || matches!(
                        e.kind(),
                        std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock
                    ) =>
            {
                return Ok(0);
            }
            Err(e) if e.raw_os_error() == Some(19) || e.raw_os_error() == Some(6) => {
                return Err(BalanceError::Disconnected {
                    path: self.interface.clone(),
                });
            }
            Err(cause) => {
                return Err(BalanceError::Io {
                    path: self.interface.clone(),
                    cause,
                });
            }
        };
        self.handle(first, &mut count);
        self.socket
            .set_nonblocking(true)
            .map_err(|cause| BalanceError::Io {
                path: self.interface.clone(),
                cause,
            })?;
        while let Ok(frame) = self.socket.read_frame() {
            self.handle(frame, &mut count);
        }
        self.socket
            .set_nonblocking(false)
            .map_err(|cause| BalanceError::Io {
                path: self.interface.clone(),
                cause,
            })?;
        Ok(delivered)
    }

    fn stats(&self) -> &StreamStats {
        &self.accounting.stats
    }

    fn identity(&self) -> Option<BalanceIdentity> {
        self.identity
    }

    fn send(&mut self, message: &firmware_proto::Message) -> Result<(), BalanceError> {
        crate::platform::send_fd_message(&self.socket, message).map_err(|cause| BalanceError::Io {
            path: self.interface.clone(),
            cause,
        })
    }
}

/// Sends balance samples on a CAN interface: the balance side, for the
/// simulated rig and the tests.
pub struct CanSampleWriter {
    socket: CanFdSocket,
    layout: CanLayout,
}

impl CanSampleWriter {
    pub fn open(interface: &str, layout: CanLayout) -> std::io::Result<Self> {
        Ok(Self {
            socket: CanFdSocket::open(interface)?,
            layout,
        })
    }

    pub fn send(&self, sample: &BalanceSample) -> std::io::Result<()> {
        let invalid = |e| std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("{e:?}"));
        let standard =
            |raw: u16| socketcan::StandardId::new(raw).expect("IDs in the map are 11-bit");
        match self.layout {
            CanLayout::Fd => {
                let data: [u8; FD_SAMPLE_LEN] =
                    firmware_proto::can::encode_fd_sample(sample).map_err(invalid)?;
                let mut frame = socketcan::CanFdFrame::new(standard(id::BALANCE_SAMPLE), &data)
                    .ok_or_else(|| std::io::Error::other("CAN FD frame construction"))?;
                frame.set_brs(true);
                self.socket.write_frame_insist(&frame)
            }
            CanLayout::Classic => {
                for (part, data) in firmware_proto::can::encode_classic_sample(sample)
                    .map_err(invalid)?
                    .iter()
                    .enumerate()
                {
                    let frame = socketcan::CanDataFrame::new(
                        standard(id::BALANCE_SAMPLE + part as u16),
                        data,
                    )
                    .ok_or_else(|| std::io::Error::other("CAN frame construction"))?;
                    self.socket.write_frame_insist(&frame)?;
                }
                Ok(())
            }
        }
    }
}
