//! LZ4 frames (the MCAP `lz4` chunk compression) decoded block by block.
//!
//! The frames the `mcap` crate writes carry an XXH32 of their content,
//! which liblz4 checks at about 1 GB/s here: slower than decompressing.
//! A chunk whose MCAP header holds the CRC-32 of the same bytes needs no
//! second check, so this decoder skips it; a chunk without a CRC goes
//! through liblz4, which checks it.

/// Why a frame did not decode.
#[derive(Debug, thiserror::Error)]
#[error("lz4 frame at byte {offset} of the chunk's data: {problem}")]
pub struct FrameError {
    pub offset: usize,
    pub problem: String,
}

const MAGIC: u32 = 0x184D_2204;
const WINDOW: usize = 64 << 10;

fn bytes<const N: usize>(input: &[u8], at: usize) -> Option<[u8; N]> {
    input.get(at..at + N)?.try_into().ok()
}

/// Decodes the LZ4 frames in `input`, one after another, into `output`
/// (appended), leaving their content checksums unchecked; more than
/// `limit` bytes is an error (a damaged frame must not grow memory).
pub fn decode_unchecked(
    input: &[u8],
    output: &mut Vec<u8>,
    limit: usize,
) -> Result<(), FrameError> {
    let end = output.len().saturating_add(limit);
    let mut at = 0;
    while at < input.len() {
        at = decode_frame(input, at, output, end)?;
    }
    Ok(())
}

/// One frame from `start`, its output ending by `end`; returns where the
/// next frame begins.
fn decode_frame(
    input: &[u8],
    start: usize,
    output: &mut Vec<u8>,
    end: usize,
) -> Result<usize, FrameError> {
    let fail = |offset: usize, problem: &str| FrameError {
        offset,
        problem: problem.to_string(),
    };
    let short = |offset: usize| fail(offset, "cut short");
    let magic = bytes::<4>(input, start).ok_or_else(|| short(start))?;
    if u32::from_le_bytes(magic) != MAGIC {
        return Err(fail(start, "not an LZ4 frame (its magic number is wrong)"));
    }
    let [flags, block_descriptor] = bytes::<2>(input, start + 4).ok_or_else(|| short(start + 4))?;
    if flags >> 6 != 0b01 {
        return Err(fail(start + 4, "an LZ4 frame version other than 1"));
    }
    if flags & 1 != 0 {
        return Err(fail(start + 4, "a frame that needs a dictionary"));
    }
    let linked = flags & 0b0010_0000 == 0;
    let block_checksums = flags & 0b0001_0000 != 0;
    let content_size = flags & 0b0000_1000 != 0;
    let content_checksum = flags & 0b0000_0100 != 0;
    let block_max = match (block_descriptor >> 4) & 0b111 {
        4 => 64 << 10,
        5 => 256 << 10,
        6 => 1 << 20,
        7 => 4 << 20,
        _ => return Err(fail(start + 5, "an unknown maximum block size")),
    };
    // Flags, descriptor, the content size if given, the header checksum.
    let mut at = start + 6 + if content_size { 8 } else { 0 } + 1;
    let frame_start = output.len();
    loop {
        let word = u32::from_le_bytes(bytes::<4>(input, at).ok_or_else(|| short(at))?);
        at += 4;
        if word == 0 {
            break;
        }
        let size = (word & 0x7FFF_FFFF) as usize;
        let block = input.get(at..at + size).ok_or_else(|| short(at))?;
        let room = block_max.min(end.saturating_sub(output.len()));
        if word & 0x8000_0000 != 0 {
            if size > room {
                return Err(fail(at, "a stored block larger than the room left"));
            }
            output.extend_from_slice(block);
        } else {
            let written = output.len();
            output.resize(written + room, 0);
            let (before, after) = output.split_at_mut(written);
            let window = if linked {
                &before[frame_start.max(written.saturating_sub(WINDOW))..]
            } else {
                &[][..]
            };
            // Output past the room left is an error here, not growth.
            let n = lz4_flex::block::decompress_into_with_dict(block, after, window)
                .map_err(|e| fail(at, &e.to_string()))?;
            output.truncate(written + n);
        }
        at += size + if block_checksums { 4 } else { 0 };
    }
    if content_checksum {
        at += 4;
    }
    if at > input.len() {
        return Err(short(input.len()));
    }
    Ok(at)
}

#[cfg(test)]
mod tests {
    use super::*;
    use lz4::liblz4::{BlockChecksum, BlockMode, BlockSize, ContentChecksum};
    use rand::{Rng, SeedableRng};
    use std::io::Write;

    /// Data like a chunk's: runs that repeat with small changes (so blocks
    /// reach back into earlier ones) and stretches of noise (stored as is).
    fn chunk_like(rng: &mut impl Rng, len: usize) -> Vec<u8> {
        let mut data = Vec::with_capacity(len);
        while data.len() < len {
            if rng.random_bool(0.1) {
                data.extend((0..rng.random_range(1..3000)).map(|_| rng.random::<u8>()));
            } else {
                let back = rng.random_range(1..=data.len().clamp(1, 70_000));
                let from = data.len().saturating_sub(back);
                for i in 0..rng.random_range(4..600) {
                    let byte = data.get(from + i).copied().unwrap_or(7);
                    data.push(if rng.random_bool(0.02) { !byte } else { byte });
                }
            }
        }
        data.truncate(len);
        data
    }

    /// liblz4 (a second implementation) frames `data` as configured.
    fn liblz4_frame(data: &[u8], size: BlockSize, mode: BlockMode, checksums: bool) -> Vec<u8> {
        let mut encoder = lz4::EncoderBuilder::new()
            .block_size(size)
            .block_mode(mode)
            .checksum(if checksums {
                ContentChecksum::ChecksumEnabled
            } else {
                ContentChecksum::NoChecksum
            })
            .block_checksum(if checksums {
                BlockChecksum::BlockChecksumEnabled
            } else {
                BlockChecksum::NoBlockChecksum
            })
            .content_size(if checksums { data.len() as u64 } else { 0 })
            .build(Vec::new())
            .unwrap();
        encoder.write_all(data).unwrap();
        let (framed, result) = encoder.finish();
        result.unwrap();
        framed
    }

    #[test]
    fn frames_from_liblz4_decode_to_what_was_framed() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(3);
        for (size, mode, checksums) in [
            (BlockSize::Max64KB, BlockMode::Linked, true),
            (BlockSize::Max64KB, BlockMode::Linked, false),
            (BlockSize::Max64KB, BlockMode::Independent, false),
            (BlockSize::Max256KB, BlockMode::Linked, false),
            (BlockSize::Max4MB, BlockMode::Independent, true),
        ] {
            for len in [0, 1, 65_536, 700_001] {
                let data = chunk_like(&mut rng, len);
                let independent = matches!(mode, BlockMode::Independent);
                let mode = || {
                    if independent {
                        BlockMode::Independent
                    } else {
                        BlockMode::Linked
                    }
                };
                let mut framed = liblz4_frame(&data, size.clone(), mode(), checksums);
                // Two frames back to back decode to both.
                framed.extend_from_slice(&liblz4_frame(&data, size.clone(), mode(), checksums));
                let mut out = vec![9];
                decode_unchecked(&framed, &mut out, 2 * len).unwrap();
                assert_eq!(out[0], 9, "appended, not overwritten");
                assert!(out[1..len + 1] == data[..] && out[len + 1..] == data[..]);
                // A byte fewer than the frames hold is refused.
                if len > 0 {
                    let mut out = Vec::new();
                    assert!(decode_unchecked(&framed, &mut out, 2 * len - 1).is_err());
                }
            }
        }
    }

    #[test]
    fn damaged_frames_are_errors_or_bounded_output_never_panics() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(5);
        let data = chunk_like(&mut rng, 200_000);
        let framed = liblz4_frame(&data, BlockSize::Max64KB, BlockMode::Linked, true);
        let mut refused = 0;
        for _ in 0..3_000 {
            let mut damaged = framed.clone();
            match rng.random_range(0..3) {
                0 => damaged.truncate(rng.random_range(0..framed.len())),
                1 => damaged[rng.random_range(0..framed.len())] ^= 1 << rng.random_range(0..8),
                _ => {
                    let at = rng.random_range(0..framed.len() - 4);
                    damaged[at..at + 4].copy_from_slice(&rng.random::<[u8; 4]>());
                }
            }
            let mut out = Vec::new();
            match decode_unchecked(&damaged, &mut out, data.len()) {
                Ok(()) => assert!(out.len() <= data.len()),
                Err(_) => refused += 1,
            }
        }
        // Most damage shows here; what does not, the chunk's CRC-32 finds.
        assert!(refused > 1_000, "{refused} of 3000 refused");
    }
}
