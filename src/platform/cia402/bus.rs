//! Where CANopen frames go: SocketCAN for the rig and the VM tests, an
//! in-memory pair for tests on a kernel without SocketCAN.

use std::io;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, TryRecvError, channel};
use std::time::Duration;

use socketcan::{CanSocket, EmbeddedFrame, Frame, Socket, StandardId};

use super::cia301::CanFrame;

pub trait CanBus: Send {
    fn send(&mut self, frame: &CanFrame) -> io::Result<()>;
    /// The next frame, waiting at most `timeout` (zero: no wait).
    fn recv(&mut self, timeout: Duration) -> io::Result<Option<CanFrame>>;
}

/// A classic CAN raw socket. Error and remote frames are skipped.
pub struct SocketCanBus {
    socket: CanSocket,
}

impl SocketCanBus {
    pub fn open(interface: &str) -> io::Result<Self> {
        let socket = CanSocket::open(interface)?;
        // A stalled reader must cost latency, not frames (as the balance).
        {
            use nix::sys::socket::{setsockopt, sockopt};
            const RECEIVE_BUFFER_BYTES: usize = 4 << 20;
            let fd = std::os::fd::AsFd::as_fd(&socket);
            if setsockopt(&fd, sockopt::RcvBufForce, &RECEIVE_BUFFER_BYTES).is_err() {
                let _ = setsockopt(&fd, sockopt::RcvBuf, &RECEIVE_BUFFER_BYTES);
            }
        }
        Ok(Self { socket })
    }

    /// Has the kernel stamp each frame with its receive time, for
    /// [`Self::try_recv_stamped`].
    pub fn enable_receive_times(&self) -> io::Result<()> {
        use socketcan::SocketOptions;
        self.socket.set_recv_timestamp(true)
    }

    /// The next frame already received, with the kernel's receive time on
    /// the monotonic clock; `None` at once when there is none. For a reader
    /// that may run late and must still place each frame when it came.
    pub fn try_recv_stamped(&mut self) -> io::Result<Option<(CanFrame, u64)>> {
        use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
        loop {
            let fd = std::os::fd::AsFd::as_fd(&self.socket);
            if poll(&mut [PollFd::new(fd, PollFlags::POLLIN)], PollTimeout::ZERO)? == 0 {
                return Ok(None);
            }
            let (frame, received) = self.socket.read_frame_with_timestamp()?;
            let socketcan::CanFrame::Data(f) = frame else {
                continue;
            };
            if f.is_extended() {
                continue;
            }
            if let Some(frame) = CanFrame::new(f.raw_id() as u16, f.data()) {
                // The stamp is wall-clock time: its age now, taken off the
                // monotonic clock now.
                let age = std::time::SystemTime::now()
                    .duration_since(received)
                    .unwrap_or_default();
                let now = crate::clock::monotonic_ns();
                return Ok(Some((frame, now.saturating_sub(age.as_nanos() as u64))));
            }
        }
    }
}

impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &CanFrame) -> io::Result<()> {
        let id =
            StandardId::new(frame.id).ok_or_else(|| io::Error::other("CAN ID beyond 11 bits"))?;
        let f = socketcan::CanFrame::new(id, frame.data())
            .ok_or_else(|| io::Error::other("more than 8 data bytes"))?;
        self.socket.write_frame_insist(&f)
    }

    fn recv(&mut self, timeout: Duration) -> io::Result<Option<CanFrame>> {
        loop {
            match self.socket.read_frame_timeout(timeout) {
                Ok(socketcan::CanFrame::Data(f)) if !f.is_extended() => {
                    if let Some(frame) = CanFrame::new(f.raw_id() as u16, f.data()) {
                        return Ok(Some(frame));
                    }
                }
                Ok(_) => {}
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock
                    ) =>
                {
                    return Ok(None);
                }
                Err(e) => return Err(e),
            }
        }
    }
}

/// One end of an in-memory point-to-point bus.
pub struct MemoryBus {
    tx: Sender<CanFrame>,
    rx: Receiver<CanFrame>,
}

/// Two connected ends: what one sends, the other receives.
pub fn memory_bus_pair() -> (MemoryBus, MemoryBus) {
    let (a_tx, b_rx) = channel();
    let (b_tx, a_rx) = channel();
    (
        MemoryBus { tx: a_tx, rx: a_rx },
        MemoryBus { tx: b_tx, rx: b_rx },
    )
}

impl CanBus for MemoryBus {
    fn send(&mut self, frame: &CanFrame) -> io::Result<()> {
        self.tx
            .send(*frame)
            .map_err(|_| io::Error::new(io::ErrorKind::BrokenPipe, "the other end is gone"))
    }

    fn recv(&mut self, timeout: Duration) -> io::Result<Option<CanFrame>> {
        if timeout.is_zero() {
            return match self.rx.try_recv() {
                Ok(f) => Ok(Some(f)),
                Err(TryRecvError::Empty) => Ok(None),
                Err(TryRecvError::Disconnected) => Err(io::ErrorKind::BrokenPipe.into()),
            };
        }
        match self.rx.recv_timeout(timeout) {
            Ok(f) => Ok(Some(f)),
            Err(RecvTimeoutError::Timeout) => Ok(None),
            Err(RecvTimeoutError::Disconnected) => Err(io::ErrorKind::BrokenPipe.into()),
        }
    }
}
