//! A single-pass decoder for the messages replay reads once per sample.
//!
//! prost's generic decoding is a third of replay's work: a call per field
//! for its key and another for its value. These four messages are flat
//! (varints and doubles), so one loop over their fields does it inline.
//! Anything it does not expect (a wire type other than the schema's, a
//! field cut short, a group) sends the whole message to prost instead, so
//! every result and every error is prost's own; the tests compare the two.

use super::schema as pb;

/// One field's value as it is on the wire.
pub enum Value {
    Varint(u64),
    Fixed64(u64),
}

/// The fields of a flat message, or `None` at anything unexpected.
fn fields(mut data: &[u8], mut each: impl FnMut(u32, Value) -> bool) -> Option<()> {
    while !data.is_empty() {
        // prost refuses a key past 32 bits; so does this, by handing it on.
        let key = u32::try_from(varint(&mut data)?).ok()?;
        let tag = key >> 3;
        let value = match key & 7 {
            0 => Value::Varint(varint(&mut data)?),
            1 => {
                let (bytes, rest) = data.split_first_chunk::<8>()?;
                data = rest;
                Value::Fixed64(u64::from_le_bytes(*bytes))
            }
            _ => return None,
        };
        if tag == 0 || !each(tag, value) {
            return None;
        }
    }
    Some(())
}

/// A base-128 varint of at most ten bytes, as prost reads it.
fn varint(data: &mut &[u8]) -> Option<u64> {
    let mut value = 0u64;
    for (i, &byte) in data.iter().enumerate().take(10) {
        if i == 9 && byte > 1 {
            return None;
        }
        value |= u64::from(byte & 0x7F) << (7 * i);
        if byte < 0x80 {
            *data = &data[i + 1..];
            return Some(value);
        }
    }
    None
}

fn sint32(v: u64) -> i32 {
    let v = v as u32;
    ((v >> 1) as i32) ^ -((v & 1) as i32)
}

/// A message the single pass decodes; `field` says whether it took the
/// field (a known tag with its schema's wire type, or an unknown tag).
pub trait FlatMessage: prost::Message + Default {
    fn field(&mut self, tag: u32, value: Value) -> bool;
}

/// Decodes `data` in one pass, or through prost where that pass cannot.
pub fn decode<M: FlatMessage>(data: &[u8]) -> Result<M, prost::DecodeError> {
    let mut message = M::default();
    match fields(data, |tag, value| message.field(tag, value)) {
        Some(()) => Ok(message),
        None => M::decode(data),
    }
}

impl FlatMessage for pb::RawSample {
    fn field(&mut self, tag: u32, value: Value) -> bool {
        match (tag, value) {
            (1, Value::Varint(v)) => self.sample = v,
            (2, Value::Varint(v)) => self.sequence = v,
            (3, Value::Varint(v)) => self.device_time_us = v,
            (4, Value::Varint(v)) => self.host_receive_ns = v,
            (5, Value::Varint(v)) => self.status = v as u32,
            (6, Value::Varint(v)) => self.fx_counts = sint32(v),
            (7, Value::Varint(v)) => self.fy_counts = sint32(v),
            (8, Value::Varint(v)) => self.fz_counts = sint32(v),
            (9, Value::Varint(v)) => self.mx_counts = sint32(v),
            (10, Value::Varint(v)) => self.my_counts = sint32(v),
            (11, Value::Varint(v)) => self.mz_counts = sint32(v),
            (12, Value::Varint(v)) => self.filled = v != 0,
            (1..=12, _) => return false,
            _ => {}
        }
        true
    }
}

impl FlatMessage for pb::PlatformFeedback {
    fn field(&mut self, tag: u32, value: Value) -> bool {
        match (tag, value) {
            (1, Value::Varint(v)) => self.sample = v,
            (2, Value::Fixed64(v)) => self.pitch_rad = f64::from_bits(v),
            (3, Value::Fixed64(v)) => self.pitch_rate_rad_per_s = f64::from_bits(v),
            (4, Value::Fixed64(v)) => self.pitch_acceleration_rad_per_s2 = f64::from_bits(v),
            (5, Value::Fixed64(v)) => self.acceleration_x_m_per_s2 = f64::from_bits(v),
            (6, Value::Fixed64(v)) => self.acceleration_y_m_per_s2 = f64::from_bits(v),
            (7, Value::Fixed64(v)) => self.acceleration_z_m_per_s2 = f64::from_bits(v),
            (8, Value::Fixed64(v)) => self.achieved_alpha_rad = f64::from_bits(v),
            (9, Value::Fixed64(v)) => self.achieved_speed_m_per_s = f64::from_bits(v),
            (1..=9, _) => return false,
            _ => {}
        }
        true
    }
}

impl FlatMessage for pb::State {
    fn field(&mut self, tag: u32, value: Value) -> bool {
        match (tag, value) {
            (1, Value::Varint(v)) => self.sample = v,
            (2, Value::Fixed64(v)) => self.time_s = f64::from_bits(v),
            (3, Value::Varint(v)) => self.trial = v as u32,
            (4, Value::Fixed64(v)) => self.u_m_per_s = f64::from_bits(v),
            (5, Value::Fixed64(v)) => self.w_m_per_s = f64::from_bits(v),
            (6, Value::Fixed64(v)) => self.q_rad_per_s = f64::from_bits(v),
            (7, Value::Fixed64(v)) => self.theta_rad = f64::from_bits(v),
            (8, Value::Fixed64(v)) => self.alpha_rad = f64::from_bits(v),
            (9, Value::Fixed64(v)) => self.speed_m_per_s = f64::from_bits(v),
            (10, Value::Fixed64(v)) => self.x_m = f64::from_bits(v),
            (11, Value::Fixed64(v)) => self.z_m = f64::from_bits(v),
            (12, Value::Varint(v)) => self.inside_envelope = v != 0,
            (13, Value::Varint(v)) => self.extrapolating = v != 0,
            (1..=13, _) => return false,
            _ => {}
        }
        true
    }
}

impl FlatMessage for pb::PlatformCommand {
    fn field(&mut self, tag: u32, value: Value) -> bool {
        match (tag, value) {
            (1, Value::Varint(v)) => self.sample = v,
            (2, Value::Fixed64(v)) => self.pitch_rad = f64::from_bits(v),
            (3, Value::Fixed64(v)) => self.surge_m = f64::from_bits(v),
            (4, Value::Fixed64(v)) => self.heave_m = f64::from_bits(v),
            (5, Value::Fixed64(v)) => self.tunnel_m_per_s = f64::from_bits(v),
            (6, Value::Fixed64(v)) => self.horizon_theta_rad = f64::from_bits(v),
            (1..=6, _) => return false,
            _ => {}
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;
    use rand::{Rng, SeedableRng};

    /// Both decoders on the same bytes: equal messages (compared by their
    /// encodings, so doubles bit for bit), or both refuse.
    fn agree<M: FlatMessage + std::fmt::Debug>(bytes: &[u8]) {
        match (decode::<M>(bytes), M::decode(bytes)) {
            (Ok(fast), Ok(reference)) => {
                assert_eq!(
                    fast.encode_to_vec(),
                    reference.encode_to_vec(),
                    "{bytes:02x?}"
                )
            }
            (Err(_), Err(_)) => {}
            (fast, reference) => panic!("{bytes:02x?}: {fast:?} against prost's {reference:?}"),
        }
    }

    fn any_f64(rng: &mut impl Rng) -> f64 {
        f64::from_bits(rng.random())
    }

    /// Every field at a random value, with zeros (which proto3 leaves
    /// out), NaN, -0 and infinity among them.
    fn random_messages(rng: &mut impl Rng) -> Vec<(Vec<u8>, usize)> {
        let mut out = Vec::new();
        let raw = pb::RawSample {
            sample: rng.random(),
            sequence: rng.random::<u32>().into(),
            device_time_us: rng.random(),
            host_receive_ns: rng.random(),
            status: rng.random::<u8>().into(),
            fx_counts: rng.random(),
            fy_counts: rng.random_range(-8_388_608..8_388_608),
            fz_counts: -rng.random_range(0..100),
            mx_counts: rng.random(),
            my_counts: 0,
            mz_counts: i32::MIN,
            filled: rng.random(),
        };
        out.push((raw.encode_to_vec(), 0));
        let feedback = pb::PlatformFeedback {
            sample: rng.random(),
            pitch_rad: any_f64(rng),
            pitch_rate_rad_per_s: any_f64(rng),
            pitch_acceleration_rad_per_s2: f64::NAN,
            acceleration_x_m_per_s2: -0.0,
            acceleration_y_m_per_s2: any_f64(rng),
            acceleration_z_m_per_s2: any_f64(rng),
            achieved_alpha_rad: any_f64(rng),
            achieved_speed_m_per_s: any_f64(rng),
        };
        out.push((feedback.encode_to_vec(), 1));
        let state = pb::State {
            sample: rng.random(),
            time_s: any_f64(rng),
            trial: rng.random(),
            u_m_per_s: any_f64(rng),
            w_m_per_s: any_f64(rng),
            q_rad_per_s: any_f64(rng),
            theta_rad: any_f64(rng),
            alpha_rad: any_f64(rng),
            speed_m_per_s: any_f64(rng),
            x_m: f64::INFINITY,
            z_m: any_f64(rng),
            inside_envelope: rng.random(),
            extrapolating: rng.random(),
        };
        out.push((state.encode_to_vec(), 2));
        let command = pb::PlatformCommand {
            sample: rng.random(),
            pitch_rad: any_f64(rng),
            surge_m: any_f64(rng),
            heave_m: 0.0,
            tunnel_m_per_s: any_f64(rng),
            horizon_theta_rad: any_f64(rng),
        };
        out.push((command.encode_to_vec(), 3));
        out
    }

    fn agree_as(kind: usize, bytes: &[u8]) {
        match kind {
            0 => agree::<pb::RawSample>(bytes),
            1 => agree::<pb::PlatformFeedback>(bytes),
            2 => agree::<pb::State>(bytes),
            _ => agree::<pb::PlatformCommand>(bytes),
        }
    }

    #[test]
    fn the_single_pass_decodes_what_prost_decodes() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(7);
        for _ in 0..2_000 {
            for (bytes, kind) in random_messages(&mut rng) {
                agree_as(kind, &bytes);
                // A known field repeated (the last one counts), an unknown
                // field, and the message as another's bytes.
                let mut twice = bytes.clone();
                twice.extend_from_slice(&bytes);
                agree_as(kind, &twice);
                let mut unknown = bytes.clone();
                unknown.extend_from_slice(&[0xF8, 0x01, 0x05]);
                agree_as(kind, &unknown);
                agree_as((kind + 1) % 4, &bytes);
            }
        }
    }

    #[test]
    fn damaged_bytes_give_what_prost_gives() {
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(11);
        for _ in 0..5_000 {
            for (mut bytes, kind) in random_messages(&mut rng) {
                match rng.random_range(0..3) {
                    0 => {
                        let cut = rng.random_range(0..bytes.len());
                        bytes.truncate(cut);
                    }
                    1 => {
                        let at = rng.random_range(0..bytes.len());
                        bytes[at] ^= 1 << rng.random_range(0..8);
                    }
                    _ => {
                        let at = rng.random_range(0..bytes.len());
                        bytes[at] = rng.random();
                    }
                }
                agree_as(kind, &bytes);
            }
        }
        // Overlong varints, groups, a zero tag, a length-delimited field.
        for bytes in [
            &[
                0x08, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0x7F,
            ][..],
            &[
                0x08, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF, 0x01,
            ],
            &[0x0B, 0x0C],
            &[0x00, 0x01],
            &[0x0A, 0x01, 0x00],
            &[0x7A, 0x02, 0x00, 0x00],
            &[0x80, 0x80, 0x80, 0x80, 0x20, 0x00],
        ] {
            for kind in 0..4 {
                agree_as(kind, bytes);
            }
        }
    }
}
