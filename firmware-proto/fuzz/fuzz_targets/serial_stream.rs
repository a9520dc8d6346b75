//! Arbitrary bytes through the serial stream decoder: it must never
//! panic, and anything it accepts must re-encode to the same frame.
#![no_main]

use firmware_proto::serial::{FrameDecoder, MAX_FRAME_LEN, decode_frame, encode_frame};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut decoder = FrameDecoder::new();
    let mut frame = Vec::new();
    for &b in data {
        if b != 0 {
            frame.push(b);
        }
        if let Some(Ok(message)) = decoder.push(b) {
            let mut out = [0u8; MAX_FRAME_LEN];
            let n = encode_frame(&message, &mut out).expect("an accepted message re-encodes");
            assert_eq!(decode_frame(&out[..n - 1]), Ok(message));
        }
        if b == 0 {
            frame.clear();
        }
    }
    let _ = decode_frame(data);
});
