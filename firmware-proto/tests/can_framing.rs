//! CAN layouts: round trips through the real encoders and decoders,
//! reassembly under loss, and the bus arithmetic against the published
//! worst-case formula for classic frames (Davis et al. 2007:
//! 47 + 8n + ⌊(34 + 8n − 1)/4⌋ bits).

use firmware_proto::can::*;
use firmware_proto::*;
use proptest::prelude::*;

mod common;

fn count() -> impl Strategy<Value = i32> {
    -(1i32 << 23)..(1i32 << 23)
}

fn sample() -> impl Strategy<Value = BalanceSample> {
    (any::<u32>(), prop::array::uniform6(count()), any::<u8>()).prop_map(|(sequence, counts, s)| {
        BalanceSample {
            sequence,
            device_time_us: 0,
            counts,
            status: SampleStatus(s),
        }
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(4096))]

    #[test]
    fn fd_samples_round_trip(s in sample(), rate in 1u32..20_000) {
        let frame = encode_fd_sample(&s).unwrap();
        let back = decode_fd_sample(&frame, rate).unwrap();
        prop_assert_eq!(back.sequence, s.sequence);
        prop_assert_eq!(back.counts, s.counts);
        prop_assert_eq!(back.status, s.status);
        prop_assert_eq!(back.device_time_us, u64::from(s.sequence) * 1_000_000 / u64::from(rate));
    }

    #[test]
    fn classic_samples_round_trip_in_any_part_order(s in sample(), order in Just([0u8, 1, 2]).prop_shuffle()) {
        let parts = encode_classic_sample(&s).unwrap();
        let mut r = ClassicReassembler::new();
        let mut out = None;
        for p in order {
            out = r.push(p, &parts[p as usize]);
        }
        let back = out.unwrap().unwrap();
        prop_assert_eq!(back.sequence_24, s.sequence & 0xff_ffff);
        prop_assert_eq!(back.counts, s.counts);
        prop_assert_eq!(back.status, s.status);
        prop_assert_eq!(r.incomplete, 0);
    }

    #[test]
    fn every_message_that_fits_round_trips_through_one_fd_frame(m in common::message()) {
        let mut buf = [0u8; 64];
        match (m, encode_fd_message(&m, &mut buf)) {
            (Message::BalanceSample(s), Err(CanEncodeError::NoCanId)) => {
                // Samples have their own layout; any 24-bit sample round-trips.
                let fits = s.counts.iter().all(|c| (-(1 << 23)..(1 << 23)).contains(c));
                if fits {
                    let back = decode_fd_sample(&encode_fd_sample(&s).unwrap(), 1).unwrap();
                    prop_assert_eq!((back.sequence, back.counts, back.status), (s.sequence, s.counts, s.status));
                }
            }
            (Message::BalanceIdentity(BalanceIdentity { calibration: Some(_), .. }), Err(CanEncodeError::TooLarge)) => {}
            (_, Ok((id, len))) => prop_assert_eq!(decode_fd_message(id, &buf[..len]), Ok(m)),
            (m, Err(e)) => prop_assert!(false, "{m:?} did not encode: {e:?}"),
        }
    }

    #[test]
    fn arbitrary_can_payloads_never_panic(id in any::<u16>(), part in any::<u8>(), data in prop::collection::vec(any::<u8>(), 0..64)) {
        let _ = decode_fd_sample(&data, 10_000);
        let _ = decode_fd_message(id, &data);
        let mut r = ClassicReassembler::new();
        let _ = r.push(part, &data);
    }
}

#[test]
fn small_messages_round_trip_through_one_fd_frame() {
    let messages = [
        Message::BalanceCommand(BalanceCommand::SetRate { hz: 10_000 }),
        Message::PlatformSetpoint(PlatformSetpoint {
            sample_sequence: 9,
            position: [0.1, -0.2, 0.3],
        }),
        Message::PlatformFeedback(PlatformFeedback {
            sequence: 1,
            device_time_us: 2,
            position: [1.0; 3],
            velocity: [2.0; 3],
            following_error: [3.0; 3],
        }),
        Message::PlatformCommand(PlatformCommand::QuickStop),
        Message::PlatformHeartbeat(PlatformHeartbeat {
            counter: 5,
            state: DriveState::Enabled,
            fault_code: 0,
        }),
        Message::TunnelSetpoint(TunnelSetpoint { speed_m_per_s: 3.5 }),
        Message::TunnelFeedback(TunnelFeedback {
            device_time_us: 7,
            measured_speed_m_per_s: 3.4,
        }),
        Message::BalanceIdentity(BalanceIdentity {
            serial_number: 1,
            firmware_version: [1, 0, 0],
            protocol_version: PROTOCOL_VERSION,
            sample_rate_hz: 10_000,
            counts_per_unit: [1e6; 6],
            calibration: None,
        }),
    ];
    for m in messages {
        let mut buf = [0u8; 64];
        let (id, len) = encode_fd_message(&m, &mut buf).unwrap();
        assert_eq!(fd_length(len), len);
        assert_eq!(decode_fd_message(id, &buf[..len]), Ok(m));
        // The same bytes on another ID are refused.
        assert!(decode_fd_message(id ^ 0x400, &buf[..len]).is_err());
    }
    let with_matrix = Message::BalanceIdentity(BalanceIdentity {
        serial_number: 1,
        firmware_version: [1, 0, 0],
        protocol_version: 1,
        sample_rate_hz: 1,
        counts_per_unit: [1.0; 6],
        calibration: Some([[1.0; 6]; 6]),
    });
    assert_eq!(
        encode_fd_message(&with_matrix, &mut [0; 64]),
        Err(CanEncodeError::TooLarge)
    );
}

#[test]
fn lost_parts_abandon_a_sample_and_are_counted() {
    let a = encode_classic_sample(&BalanceSample {
        sequence: 10,
        device_time_us: 0,
        counts: [1; 6],
        status: SampleStatus(0),
    })
    .unwrap();
    let b = encode_classic_sample(&BalanceSample {
        sequence: 11,
        device_time_us: 0,
        counts: [2; 6],
        status: SampleStatus(0),
    })
    .unwrap();
    let mut r = ClassicReassembler::new();
    assert_eq!(r.push(0, &a[0]), None);
    assert_eq!(r.push(1, &a[1]), None);
    // Part 2 of sample 10 is lost; sample 11 arrives whole.
    assert_eq!(r.push(0, &b[0]), None);
    assert_eq!(r.push(1, &b[1]), None);
    let got = r.push(2, &b[2]).unwrap().unwrap();
    assert_eq!((got.sequence_24, got.counts), (11, [2; 6]));
    assert_eq!(r.incomplete, 1);
    // A repeated part restarts the assembly rather than mixing samples.
    assert_eq!(r.push(0, &a[0]), None);
    assert_eq!(r.push(0, &a[0]), None);
    assert_eq!(r.incomplete, 2);
}

#[test]
fn counts_beyond_24_bits_are_refused() {
    let s = BalanceSample {
        sequence: 0,
        device_time_us: 0,
        counts: [0, 0, 1 << 23, 0, 0, 0],
        status: SampleStatus(0),
    };
    assert_eq!(
        encode_fd_sample(&s),
        Err(CanEncodeError::CountOutOfRange { channel: 2 })
    );
    assert_eq!(
        encode_classic_sample(&s),
        Err(CanEncodeError::CountOutOfRange { channel: 2 })
    );
}

#[test]
fn bus_arithmetic_matches_the_worst_case_formula() {
    for n in 0..=8usize {
        let davis = 47 + 8 * n as u32 + (34 + 8 * n as u32 - 1) / 4;
        assert_eq!(classic_frame_bits(n), davis, "{n} bytes");
    }
    assert_eq!(classic_frame_bits(8), 135);
    // Classic 1 Mbit/s: 3 frames x 135 bits = 405 us per sample.
    let classic = BusTiming {
        nominal_bps: 1_000_000,
        data_bps: None,
    };
    let cost = sample_cost(classic);
    assert!((cost.seconds - 405e-6).abs() < 1e-12);
    let refused = check_sample_rate(classic, 10_000, 1.0).unwrap_err();
    assert_eq!(refused.max_rate_hz, 2469);
    assert!(check_sample_rate(classic, 2469, 1.0).is_ok());
    // CAN FD 1/5 Mbit/s: 33 nominal + 279 data bits = 88.8 us.
    let fd = BusTiming {
        nominal_bps: 1_000_000,
        data_bps: Some(5_000_000),
    };
    assert_eq!(fd_frame_bits(FD_SAMPLE_LEN), (33, 279));
    let load = check_sample_rate(fd, 10_000, 0.9).unwrap();
    assert!((load - 0.888).abs() < 1e-9, "{load}");
    let fd8 = BusTiming {
        nominal_bps: 1_000_000,
        data_bps: Some(8_000_000),
    };
    assert!(check_sample_rate(fd8, 10_000, 0.9).unwrap() < 0.7);
}
