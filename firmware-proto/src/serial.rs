//! Serial framing: `COBS(version ‖ postcard(message) ‖ CRC-32C) ‖ 0x00`.
//!
//! COBS makes 0x00 appear only at frame ends, so a receiver that lost its
//! place (garbage, a dropped byte, a corrupted delimiter) is back in step
//! at the next 0x00: it loses at most the frame in flight. The CRC-32C
//! (Castagnoli) rejects every corruption of up to 32 bits and random
//! garbage with probability 1 − 2⁻³², where a 16-bit CRC would let one
//! garbage frame in 65 536 through at 10 kHz. The version byte makes a
//! peer on another protocol version fail loudly, frame by frame.

use crate::{Message, PROTOCOL_VERSION};

/// Largest postcard-encoded message (the identity with its matrix is
/// the largest, under 200 bytes).
pub const MAX_MESSAGE_LEN: usize = 240;
/// Version byte + message + CRC.
const MAX_RAW_LEN: usize = 1 + MAX_MESSAGE_LEN + 4;
/// Largest frame on the wire, including the 0x00 delimiter.
pub const MAX_FRAME_LEN: usize = cobs::max_encoding_length(MAX_RAW_LEN) + 1;

const CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EncodeError {
    /// The message does not fit `MAX_MESSAGE_LEN` (a protocol bug).
    MessageTooLarge,
    /// The output buffer is smaller than the frame.
    BufferTooSmall,
}

/// Why a delimited frame was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FrameError {
    /// More than `MAX_FRAME_LEN` bytes without a delimiter.
    Oversize,
    /// Not valid COBS.
    Cobs,
    /// Too short to hold a version byte and a CRC.
    TooShort,
    /// CRC mismatch.
    Crc,
    /// A valid frame of another protocol version.
    Version { found: u8 },
    /// CRC good but not a message of this version (a protocol bug).
    Payload,
}

/// Encodes `message` as one delimited frame into `out`; returns its length.
pub fn encode_frame(message: &Message, out: &mut [u8]) -> Result<usize, EncodeError> {
    let mut raw = [0u8; MAX_RAW_LEN];
    raw[0] = PROTOCOL_VERSION;
    let payload_len = postcard::to_slice(message, &mut raw[1..1 + MAX_MESSAGE_LEN])
        .map_err(|_| EncodeError::MessageTooLarge)?
        .len();
    let crc_at = 1 + payload_len;
    let crc = CRC.checksum(&raw[..crc_at]);
    raw[crc_at..crc_at + 4].copy_from_slice(&crc.to_le_bytes());
    let raw_len = crc_at + 4;
    if out.len() < cobs::max_encoding_length(raw_len) + 1 {
        return Err(EncodeError::BufferTooSmall);
    }
    let encoded = cobs::encode(&raw[..raw_len], out);
    out[encoded] = 0;
    Ok(encoded + 1)
}

/// Decodes one frame's bytes (without the delimiter).
pub fn decode_frame(encoded: &[u8]) -> Result<Message, FrameError> {
    if encoded.len() > MAX_FRAME_LEN - 1 {
        return Err(FrameError::Oversize);
    }
    let mut buffer = [0u8; MAX_FRAME_LEN];
    buffer[..encoded.len()].copy_from_slice(encoded);
    decode_in_place(&mut buffer[..encoded.len()])
}

fn decode_in_place(buffer: &mut [u8]) -> Result<Message, FrameError> {
    let len = cobs::decode_in_place(buffer).map_err(|_| FrameError::Cobs)?;
    let raw = &buffer[..len];
    if raw.len() < 1 + 4 {
        return Err(FrameError::TooShort);
    }
    let (body, crc) = raw.split_at(raw.len() - 4);
    let expected = u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]);
    if CRC.checksum(body) != expected {
        return Err(FrameError::Crc);
    }
    if body[0] != PROTOCOL_VERSION {
        return Err(FrameError::Version { found: body[0] });
    }
    match postcard::take_from_bytes::<Message>(&body[1..]) {
        Ok((message, [])) => Ok(message),
        _ => Err(FrameError::Payload),
    }
}

/// A sans-I/O stream decoder: feed it bytes as they arrive; it yields a
/// result per delimited frame. Idle delimiters (0x00 between frames) are
/// skipped.
pub struct FrameDecoder {
    buffer: [u8; MAX_FRAME_LEN],
    len: usize,
    overflowed: bool,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    pub const fn new() -> Self {
        Self {
            buffer: [0; MAX_FRAME_LEN],
            len: 0,
            overflowed: false,
        }
    }

    /// Bytes of the frame in progress.
    pub fn pending(&self) -> usize {
        self.len
    }

    /// Feeds one byte; returns `Some` when it completed a frame.
    #[inline]
    pub fn push(&mut self, byte: u8) -> Option<Result<Message, FrameError>> {
        if byte != 0 {
            if self.len < MAX_FRAME_LEN - 1 {
                self.buffer[self.len] = byte;
                self.len += 1;
            } else {
                self.overflowed = true;
            }
            return None;
        }
        if self.len == 0 && !self.overflowed {
            return None;
        }
        let result = if self.overflowed {
            Err(FrameError::Oversize)
        } else {
            decode_in_place(&mut self.buffer[..self.len])
        };
        self.len = 0;
        self.overflowed = false;
        Some(result)
    }
}
