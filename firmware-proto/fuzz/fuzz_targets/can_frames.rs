//! Arbitrary CAN payloads through every CAN decoder: never a panic.
#![no_main]

use firmware_proto::can::{ClassicReassembler, decode_fd_message, decode_fd_sample};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if data.len() < 3 {
        return;
    }
    let id = u16::from_le_bytes([data[0], data[1]]) & 0x7ff;
    let body = &data[2..];
    let _ = decode_fd_sample(body, u32::from(id));
    let _ = decode_fd_message(id, body);
    let mut r = ClassicReassembler::new();
    for chunk in body.chunks(9) {
        if let Some((part, frame)) = chunk.split_first() {
            let _ = r.push(part % 4, frame);
        }
    }
});
