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
