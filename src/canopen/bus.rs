//! Where CANopen frames go: SocketCAN for the rig and the VM tests, an
//! in-memory pair for tests on a kernel without SocketCAN.

use std::io;
use std::sync::mpsc::{Receiver, RecvTimeoutError, Sender, TryRecvError, channel};
use std::time::Duration;

use socketcan::{CanSocket, EmbeddedFrame, Socket, StandardId};

use super::cia301::CanFrame;

pub trait CanBus: Send {
    fn send(&mut self, frame: &CanFrame) -> io::Result<()>;
    /// The next frame, waiting at most `timeout` (zero: no wait).
    fn recv(&mut self, timeout: Duration) -> io::Result<Option<CanFrame>>;
    /// Frames this end's receive queue dropped so far. A reader that lost
    /// one may have lost an EMCY, and no longer knows which SYNC a TPDO
    /// answers.
    fn frames_dropped(&self) -> u64 {
        0
    }
}

/// A classic CAN raw socket. Error, remote and extended frames are
/// skipped.
pub struct SocketCanBus {
    socket: CanSocket,
    /// Room for a frame's control messages (drop count, receive time),
    /// made once: the loop reads frames every cycle and must not allocate.
    control: Vec<u8>,
    /// The kernel's count of frames dropped from this socket's receive
    /// queue (`SO_RXQ_OVFL`), as stamped on the last frame read: the drops
    /// before that frame was queued. A drop is told by the next frame in.
    dropped: u64,
}

/// `struct can_frame`: the 32-bit ID and flags, the length, three bytes
/// of padding, then 8 data bytes.
const CAN_FRAME_BYTES: usize = 16;
const CAN_ID_FLAGS: u32 = 0xE000_0000;

impl SocketCanBus {
    pub fn open(interface: &str) -> io::Result<Self> {
        use nix::sys::socket::{setsockopt, sockopt};
        let socket = CanSocket::open(interface)?;
        let fd = std::os::fd::AsFd::as_fd(&socket);
        // A stalled reader must cost latency, not frames (as the balance).
        const RECEIVE_BUFFER_BYTES: usize = 4 << 20;
        if setsockopt(&fd, sockopt::RcvBufForce, &RECEIVE_BUFFER_BYTES).is_err() {
            let _ = setsockopt(&fd, sockopt::RcvBuf, &RECEIVE_BUFFER_BYTES);
        }
        // And if frames are lost all the same, the kernel says how many.
        setsockopt(&fd, sockopt::RxqOvfl, &1)?;
        Ok(Self {
            socket,
            control: nix::cmsg_space!(u32, nix::sys::time::TimeSpec),
            dropped: 0,
        })
    }

    /// Has the kernel stamp each frame with its receive time, for
    /// [`Self::try_recv_stamped`].
    pub fn enable_receive_times(&self) -> io::Result<()> {
        use socketcan::SocketOptions;
        self.socket.set_recv_timestamp(true)
    }

    /// Sets the receive queue's size (the kernel doubles it and holds it
    /// to its own limits): a small queue makes the drop count testable.
    pub fn set_receive_buffer(&self, bytes: usize) -> io::Result<()> {
        use nix::sys::socket::{setsockopt, sockopt};
        let fd = std::os::fd::AsFd::as_fd(&self.socket);
        setsockopt(&fd, sockopt::RcvBuf, &bytes)?;
        Ok(())
    }

    /// The next frame already received, with the kernel's receive time on
    /// the monotonic clock; `None` at once when there is none. For a reader
    /// that may run late and must still place each frame when it came.
    pub fn try_recv_stamped(&mut self) -> io::Result<Option<(CanFrame, u64)>> {
        let Some((frame, received)) = self.read(Duration::ZERO)? else {
            return Ok(None);
        };
        let received = received.ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::InvalidData,
                "a frame came without its receive time: call enable_receive_times first",
            )
        })?;
        // The stamp is wall-clock time: its age now, taken off the
        // monotonic clock now.
        let age = std::time::SystemTime::now()
            .duration_since(received)
            .unwrap_or_default();
        let now = crate::clock::monotonic_ns();
        Ok(Some((frame, now.saturating_sub(age.as_nanos() as u64))))
    }

    /// One data frame if one comes within `wait`, with its receive time
    /// when stamping is on; the kernel's drop count is taken on the way.
    fn read(
        &mut self,
        wait: Duration,
    ) -> io::Result<Option<(CanFrame, Option<std::time::SystemTime>)>> {
        use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
        use nix::sys::socket::{ControlMessageOwned, MsgFlags, recvmsg};
        use std::os::fd::AsRawFd;
        // One deadline for the call: frames skipped below (remote, error,
        // extended, CAN FD) must not restart the wait.
        let deadline = std::time::Instant::now().checked_add(wait);
        loop {
            let left = deadline.map_or(wait, |d| {
                d.saturating_duration_since(std::time::Instant::now())
            });
            let wait_ms = i32::try_from(left.as_nanos().div_ceil(1_000_000)).unwrap_or(i32::MAX);
            let fd = std::os::fd::AsFd::as_fd(&self.socket);
            match poll(
                &mut [PollFd::new(fd, PollFlags::POLLIN)],
                PollTimeout::try_from(wait_ms).unwrap_or(PollTimeout::MAX),
            ) {
                Ok(0) | Err(nix::errno::Errno::EINTR) => return Ok(None),
                Ok(_) => {}
                Err(e) => return Err(e.into()),
            }
            let mut raw = [0u8; CAN_FRAME_BYTES];
            let mut received = None;
            let bytes = {
                let mut iov = [io::IoSliceMut::new(&mut raw)];
                let message = recvmsg::<()>(
                    self.socket.as_raw_fd(),
                    &mut iov,
                    Some(&mut self.control),
                    MsgFlags::MSG_DONTWAIT,
                );
                let message = match message {
                    Err(nix::errno::Errno::EAGAIN | nix::errno::Errno::EINTR) => continue,
                    other => other?,
                };
                for c in message.cmsgs()? {
                    match c {
                        ControlMessageOwned::RxqOvfl(count) => {
                            self.dropped = self.dropped.max(u64::from(count));
                        }
                        ControlMessageOwned::ScmTimestampns(t) => {
                            received = Some(
                                std::time::UNIX_EPOCH
                                    + Duration::new(t.tv_sec() as u64, t.tv_nsec() as u32),
                            );
                        }
                        _ => {}
                    }
                }
                message.bytes
            };
            if bytes != CAN_FRAME_BYTES {
                continue;
            }
            let id = u32::from_ne_bytes([raw[0], raw[1], raw[2], raw[3]]);
            if id & CAN_ID_FLAGS != 0 {
                continue;
            }
            let len = usize::from(raw[4]).min(8);
            if let Some(frame) = CanFrame::new(id as u16, &raw[8..8 + len]) {
                return Ok(Some((frame, received)));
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
        Ok(self.read(timeout)?.map(|(frame, _)| frame))
    }

    fn frames_dropped(&self) -> u64 {
        self.dropped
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
