//! `test-vectors.txt`: hex frames with their decoded meaning, byte
//! streams a receiver must reject (with the error), and latch scenarios
//! tick by tick, for firmware authors in any language. This test
//! regenerates the file's content and requires the committed file to
//! match byte for byte, and decodes every committed frame back to its
//! message. Set `TETHER_UPDATE_VECTORS=1` to rewrite it after an
//! intentional protocol change.

use firmware_proto::can;
use firmware_proto::latch::{LineRule, Receipt, SetpointLatch, StageSetpoint};
use firmware_proto::serial::{FrameDecoder, FrameError, MAX_FRAME_LEN, decode_frame, encode_frame};
use firmware_proto::*;

fn vectors() -> Vec<(&'static str, Message)> {
    vec![
        (
            "balance sample, all channels at zero",
            Message::BalanceSample(BalanceSample {
                sequence: 0,
                device_time_us: 0,
                counts: [0; 6],
                status: SampleStatus(0),
            }),
        ),
        (
            "balance sample, mixed counts, channel 2 saturated",
            Message::BalanceSample(BalanceSample {
                sequence: 123_456,
                device_time_us: 12_345_600,
                counts: [1, -1, 8_388_607, -8_388_608, 300, -70_000],
                status: SampleStatus(0).with_saturated(2),
            }),
        ),
        (
            "balance sample, ADC fault, sequence about to wrap",
            Message::BalanceSample(BalanceSample {
                sequence: u32::MAX,
                device_time_us: u64::MAX,
                counts: [i32::MAX, i32::MIN, 0, 0, 0, 0],
                status: SampleStatus(0).with_adc_fault(),
            }),
        ),
        (
            "balance identity without a stored matrix",
            Message::BalanceIdentity(BalanceIdentity {
                serial_number: 4242,
                firmware_version: [1, 2, 3],
                protocol_version: PROTOCOL_VERSION,
                sample_rate_hz: 10_000,
                counts_per_unit: [1.0e6, 1.0e6, 1.0e6, 2.5e8, 2.5e8, 2.5e8],
                calibration: None,
            }),
        ),
        (
            "balance identity with the identity matrix stored",
            Message::BalanceIdentity(BalanceIdentity {
                serial_number: 7,
                firmware_version: [0, 9, 0],
                protocol_version: PROTOCOL_VERSION,
                sample_rate_hz: 5000,
                counts_per_unit: [1.0; 6],
                calibration: Some(core::array::from_fn(|i| {
                    core::array::from_fn(|j| if i == j { 1.0 } else { 0.0 })
                })),
            }),
        ),
        (
            "start stream",
            Message::BalanceCommand(BalanceCommand::StartStream),
        ),
        (
            "stop stream",
            Message::BalanceCommand(BalanceCommand::StopStream),
        ),
        (
            "set rate 10 kHz",
            Message::BalanceCommand(BalanceCommand::SetRate { hz: 10_000 }),
        ),
        (
            "request identity",
            Message::BalanceCommand(BalanceCommand::RequestIdentity),
        ),
        (
            "platform setpoint: pitch 0.1 rad, surge -2 mm, heave 0",
            Message::PlatformSetpoint(PlatformSetpoint {
                sample_sequence: 99,
                position: [0.1, -0.002, 0.0],
            }),
        ),
        (
            "platform feedback",
            Message::PlatformFeedback(PlatformFeedback {
                sequence: 5,
                device_time_us: 1_000_000,
                position: [0.1, 0.0, 0.0],
                velocity: [1.5, 0.0, 0.0],
                following_error: [1e-4, 0.0, 0.0],
            }),
        ),
        (
            "platform enable",
            Message::PlatformCommand(PlatformCommand::Enable),
        ),
        (
            "platform disable",
            Message::PlatformCommand(PlatformCommand::Disable),
        ),
        (
            "platform quick stop",
            Message::PlatformCommand(PlatformCommand::QuickStop),
        ),
        (
            "platform fault reset",
            Message::PlatformCommand(PlatformCommand::FaultReset),
        ),
        (
            "platform request identity",
            Message::PlatformCommand(PlatformCommand::RequestIdentity),
        ),
        (
            "platform heartbeat, disabled",
            Message::PlatformHeartbeat(PlatformHeartbeat {
                counter: 0,
                state: DriveState::Disabled,
                fault_code: 0,
            }),
        ),
        (
            "platform heartbeat, enabled",
            Message::PlatformHeartbeat(PlatformHeartbeat {
                counter: 300,
                state: DriveState::Enabled,
                fault_code: 0,
            }),
        ),
        (
            "platform heartbeat, quick stop active",
            Message::PlatformHeartbeat(PlatformHeartbeat {
                counter: 301,
                state: DriveState::QuickStopActive,
                fault_code: 0,
            }),
        ),
        (
            "platform heartbeat in fault 0x2310",
            Message::PlatformHeartbeat(PlatformHeartbeat {
                counter: 17,
                state: DriveState::Fault,
                fault_code: 0x2310,
            }),
        ),
        (
            "tunnel setpoint 3.5 m/s",
            Message::TunnelSetpoint(TunnelSetpoint { speed_m_per_s: 3.5 }),
        ),
        (
            "tunnel feedback 3.49 m/s",
            Message::TunnelFeedback(TunnelFeedback {
                device_time_us: 2_000_000,
                measured_speed_m_per_s: 3.49,
            }),
        ),
        (
            "platform identity: latch of 20 ticks at 10 kHz",
            Message::PlatformIdentity(PlatformIdentity {
                serial_number: 31,
                firmware_version: [2, 0, 1],
                protocol_version: PROTOCOL_VERSION,
                sample_rate_hz: 10_000,
                latch_ticks: 20,
            }),
        ),
    ]
}

fn hex(bytes: &[u8]) -> String {
    bytes
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect::<Vec<_>>()
        .join(" ")
}

fn frame_of(message: &Message) -> Vec<u8> {
    let mut frame = [0u8; MAX_FRAME_LEN];
    let len = encode_frame(message, &mut frame).unwrap();
    frame[..len].to_vec()
}

/// A frame of any version byte and payload, with a good CRC-32C: what a
/// peer on another protocol version, or with a bug, would send.
fn raw_frame(version: u8, payload: &[u8]) -> Vec<u8> {
    const CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);
    let mut raw = vec![version];
    raw.extend_from_slice(payload);
    let crc = CRC.checksum(&raw);
    raw.extend_from_slice(&crc.to_le_bytes());
    let mut out = vec![0u8; cobs::max_encoding_length(raw.len())];
    let n = cobs::encode(&raw, &mut out);
    out.truncate(n);
    out.push(0);
    out
}

/// Byte streams fed to a stream decoder, and what it must yield.
fn stream_vectors() -> Vec<(&'static str, Vec<u8>)> {
    let start = Message::BalanceCommand(BalanceCommand::StartStream);
    let good = frame_of(&start);
    let mut bad_crc = good.clone();
    let at = bad_crc.len() - 2;
    bad_crc[at] ^= 0x01;
    // The previous version's StartStream, CRC good: a peer on protocol 2.
    let wrong_version = raw_frame(PROTOCOL_VERSION - 1, &[2, 0]);
    let mut truncated = good[..good.len() - 3].to_vec();
    truncated.push(0);
    let feedback = frame_of(&Message::PlatformFeedback(PlatformFeedback {
        sequence: 5,
        device_time_us: 1_000_000,
        position: [0.1, 0.0, 0.0],
        velocity: [1.5, 0.0, 0.0],
        following_error: [1e-4, 0.0, 0.0],
    }));
    let mut feedback_truncated = feedback[..feedback.len() - 6].to_vec();
    feedback_truncated.push(0);
    // The longest body a receiver takes (MAX_FRAME_LEN - 1 bytes before
    // the delimiter), and one byte more.
    let longest = [vec![0x01; MAX_FRAME_LEN - 1], vec![0]].concat();
    let oversize = [vec![0x01; MAX_FRAME_LEN], vec![0]].concat();
    let mut with_idle = vec![0, 0, 0];
    with_idle.extend_from_slice(&good);
    with_idle.extend_from_slice(&[0, 0]);
    with_idle.extend_from_slice(&good);
    vec![
        ("idle delimiters alone: no frame, no error", vec![0; 8]),
        ("idle delimiters around two good frames", with_idle),
        ("bad CRC: one bit of the CRC flipped", bad_crc),
        (
            "wrong version: StartStream of protocol 1, CRC good",
            wrong_version,
        ),
        (
            "truncated: the last 3 bytes of a StartStream frame lost (its COBS code runs past the end)",
            truncated,
        ),
        (
            "truncated: a feedback frame 6 bytes short (valid COBS, the CRC fails)",
            feedback_truncated,
        ),
        ("too short: one byte decoded", vec![0x01, 0x01, 0x00]),
        (
            "CRC good, unknown message index 42",
            raw_frame(PROTOCOL_VERSION, &[42]),
        ),
        (
            "CRC good, a message with a trailing byte",
            raw_frame(PROTOCOL_VERSION, &[2, 0, 0]),
        ),
        (
            "CRC good, a message cut short (SetRate without its rate)",
            raw_frame(PROTOCOL_VERSION, &[2, 2]),
        ),
        (
            "the longest body taken (MAX_FRAME_LEN - 1 bytes), which fails its CRC",
            longest,
        ),
        (
            "oversize: MAX_FRAME_LEN bytes without a delimiter, then a good frame",
            [oversize, good.clone()].concat(),
        ),
        (
            "garbage (invalid COBS) then a good frame: back in step at the delimiter",
            [vec![0x55, 0xaa, 0x13, 0x00], good].concat(),
        ),
    ]
}

fn error_json(error: FrameError) -> serde_json::Value {
    match error {
        FrameError::Version { found } => serde_json::json!({ "error": "Version", "found": found }),
        other => serde_json::json!({ "error": format!("{other:?}") }),
    }
}

fn decode_stream(bytes: &[u8]) -> Vec<serde_json::Value> {
    let mut decoder = FrameDecoder::new();
    bytes
        .iter()
        .filter_map(|b| decoder.push(*b))
        .map(|result| match result {
            Ok(message) => serde_json::json!({ "message": message }),
            Err(error) => error_json(error),
        })
        .collect()
}

/// One step of a latch scenario: a tick the platform observes, or a
/// setpoint that reaches it (computed from sample `q`, pitch value).
#[derive(Clone, Copy)]
enum Step {
    Tick(u32),
    Receive(u32, f32),
}

struct LatchScenario {
    name: &'static str,
    latency: u32,
    /// The ticks the line is braked over once its L ticks are out (a
    /// platform's is a hundredth of its sample rate, 100 at 10 kHz; the
    /// scenarios take fewer to stay short).
    braking_ticks: u32,
    initial: f32,
    steps: Vec<Step>,
}

fn latch_scenarios() -> Vec<LatchScenario> {
    use Step::{Receive, Tick};
    // Every setpoint in time: sent at the tick of its own sample.
    let mut in_time = Vec::new();
    for q in 100..110 {
        in_time.push(Tick(q));
        in_time.push(Receive(q, 0.01 * (q - 100) as f32));
    }
    in_time.extend((110..114).map(Tick));
    vec![
        LatchScenario {
            name: "in time: each setpoint sent at its sample's tick takes effect L = 3 ticks later",
            latency: 3,
            braking_ticks: 2,
            initial: 0.0,
            steps: in_time,
        },
        LatchScenario {
            name: "the boundary: a setpoint due at tick d is in time until tick d is observed, late after",
            latency: 2,
            braking_ticks: 2,
            initial: 0.0,
            steps: vec![
                Tick(0),
                Receive(0, 1.0),
                Tick(1),
                // Due at 3, received after tick 2 and before tick 3: in time.
                Tick(2),
                Receive(1, 2.0),
                Tick(3),
                // Due at 4, received after tick 4: late.
                Tick(4),
                Receive(2, 3.0),
                Tick(5),
            ],
        },
        LatchScenario {
            name: "late: setpoints held up for 4 ticks on the link arrive after their ticks and are dropped",
            latency: 2,
            braking_ticks: 2,
            initial: 0.0,
            steps: vec![
                Tick(0),
                Receive(0, 0.0),
                Tick(1),
                Receive(1, 0.5),
                Tick(2),
                Tick(3),
                Tick(4),
                Tick(5),
                Tick(6),
                Receive(2, 1.0),
                Receive(3, 1.5),
                Receive(4, 2.0),
                Receive(5, 2.5),
                Receive(6, 3.0),
                Tick(7),
                Tick(8),
                Tick(9),
            ],
        },
        LatchScenario {
            name: "missed ticks: continued along the line through the last two for L = 3 ticks, braked to rest over B = 4, held, then a fresh setpoint",
            latency: 3,
            braking_ticks: 4,
            initial: 0.0,
            steps: vec![
                Tick(0),
                Receive(0, 0.0),
                Receive(1, 0.5),
                Tick(3),
                Tick(4),
                Tick(5),
                Tick(6),
                Tick(7),
                Tick(8),
                Tick(9),
                Tick(10),
                Tick(11),
                Tick(12),
                Receive(12, 3.0),
                Tick(13),
                Tick(14),
                Tick(15),
                Tick(16),
            ],
        },
        LatchScenario {
            name: "braking in f32: a line whose step is no f32 fraction, braked over B = 7, every tick compared bit for bit",
            latency: 2,
            braking_ticks: 7,
            initial: 0.1,
            steps: {
                let mut steps = vec![Tick(40), Receive(40, 0.1), Tick(41), Receive(41, 0.37)];
                steps.extend((42..56).map(Tick));
                steps
            },
        },
        LatchScenario {
            name: "ticks observed out of reach (balance frames lost on the platform's receive line): the ticks between are evaluated in order",
            latency: 1,
            braking_ticks: 2,
            initial: 0.25,
            steps: vec![
                Tick(20),
                Receive(20, 0.5),
                Receive(21, 1.0),
                Receive(22, 1.5),
                Tick(24),
                Tick(25),
            ],
        },
        LatchScenario {
            name: "the sequence wraps at 2^32 with the balance's",
            latency: 2,
            braking_ticks: 2,
            initial: 0.0,
            steps: vec![
                Tick(u32::MAX - 1),
                Receive(u32::MAX - 1, 1.0),
                Tick(u32::MAX),
                Receive(u32::MAX, 2.0),
                Tick(0),
                Receive(0, 3.0),
                Tick(1),
                Tick(2),
                Tick(3),
            ],
        },
        LatchScenario {
            name: "too early: a setpoint due LATCH_CAPACITY (1024) or more ticks ahead is dropped",
            latency: 2,
            braking_ticks: 2,
            initial: 0.0,
            steps: vec![Tick(10), Receive(1032, 1.0), Receive(1031, 2.0), Tick(1033)],
        },
    ]
}

fn receipt_text(receipt: Receipt) -> String {
    match receipt {
        Receipt::Latched { due } => format!("latched due {due}"),
        Receipt::Late { due, tick } => format!("late due {due} tick {tick}"),
        Receipt::TooEarly { due, tick } => format!("too_early due {due} tick {tick}"),
    }
}

fn render_latch(scenario: &LatchScenario) -> String {
    let at = |pitch: f32| StageSetpoint {
        position: [pitch, 0.0, 0.0],
        tunnel_m_per_s: 0.0,
    };
    let rule = LineRule {
        extrapolation_ticks: scenario.latency,
        braking_ticks: scenario.braking_ticks,
    };
    let mut latch = SetpointLatch::new(scenario.latency, rule, at(scenario.initial));
    let mut text = format!(
        "\n# latch scenario: {}\nlatch: latency {} extrapolation_ticks {} braking_ticks {} initial {:?}\n",
        scenario.name,
        scenario.latency,
        rule.extrapolation_ticks,
        rule.braking_ticks,
        scenario.initial
    );
    for step in &scenario.steps {
        text.push_str(&match *step {
            Step::Tick(t) => format!("tick {t} -> {:?}\n", latch.tick(t).position[0]),
            Step::Receive(q, value) => format!(
                "receive {q} {value:?} -> {}\n",
                receipt_text(latch.receive(q, at(value)))
            ),
        });
    }
    let c = latch.counts();
    text.push_str(&format!(
        "counts: latched {} late {} too_early {} extrapolated {} braked {} held {}\n",
        c.latched, c.late, c.too_early, c.extrapolated, c.braked, c.held
    ));
    text
}

fn render() -> String {
    let mut text = String::from(
        "# tether wire protocol test vectors (generated by firmware-proto/tests/test_vectors.rs)\n\
         # See WIRE-FORMAT.md, section \"Test vectors\", for every line's form.\n\
         # Frames: a description, the message (Rust debug form and `json:`), and the complete\n\
         # serial frame in hex, delimiter included: COBS(version || postcard(message) || CRC-32C LE) || 00,\n\
         # and where the message has a CAN form, its CAN FD frame and classic frames (ID: data).\n\
         # Streams: bytes fed to a receiver's stream decoder and what it must yield, in order.\n\
         # Latch scenarios: the ticks a platform observes and the setpoints it receives, each with\n\
         # its outcome (the pitch in force after a tick, the receipt of a setpoint).\n",
    );
    text.push_str(&format!(
        "protocol_version: {PROTOCOL_VERSION}\nmax_frame_len: {MAX_FRAME_LEN}\n"
    ));
    for (description, message) in vectors() {
        text.push_str(&format!(
            "\n# {description}\nmessage: {message:?}\njson: {}\nframe: {}\n",
            serde_json::to_string(&message).unwrap(),
            hex(&frame_of(&message))
        ));
        if let Message::BalanceSample(sample) = &message {
            // CAN layouts carry 24-bit counts; the extreme vector does not fit.
            if let (Ok(fd), Ok(parts)) = (
                can::encode_fd_sample(sample),
                can::encode_classic_sample(sample),
            ) {
                text.push_str(&format!(
                    "can_fd 0x{:03x}: {}\n",
                    can::id::BALANCE_SAMPLE,
                    hex(&fd)
                ));
                for (part, bytes) in parts.iter().enumerate() {
                    let id = can::id::BALANCE_SAMPLE + part as u16;
                    text.push_str(&format!("can_classic 0x{id:03x}: {}\n", hex(bytes)));
                }
            }
        } else {
            let mut buf = [0u8; 64];
            if let Ok((id, len)) = can::encode_fd_message(&message, &mut buf) {
                text.push_str(&format!("can_fd 0x{id:03x}: {}\n", hex(&buf[..len])));
            }
        }
    }
    for (description, bytes) in stream_vectors() {
        text.push_str(&format!(
            "\n# stream: {description}\nstream: {}\nyields: {}\n",
            hex(&bytes),
            serde_json::Value::Array(decode_stream(&bytes))
        ));
    }
    for scenario in latch_scenarios() {
        text.push_str(&render_latch(&scenario));
    }
    text
}

fn parse_hex(h: &str) -> Vec<u8> {
    h.split(' ')
        .map(|b| u8::from_str_radix(b, 16).unwrap())
        .collect()
}

#[test]
fn committed_vectors_match_the_encoder_and_decode_back() {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/test-vectors.txt");
    let fresh = render();
    if std::env::var_os("TETHER_UPDATE_VECTORS").is_some() {
        std::fs::write(path, &fresh).unwrap();
    }
    let committed = std::fs::read_to_string(path).expect("test-vectors.txt is committed");
    assert_eq!(
        committed, fresh,
        "the encoder no longer produces the committed vectors"
    );
    let frames: Vec<Vec<u8>> = committed
        .lines()
        .filter_map(|l| l.strip_prefix("frame: "))
        .map(parse_hex)
        .collect();
    let expected = vectors();
    assert_eq!(frames.len(), expected.len());
    let json: Vec<Message> = committed
        .lines()
        .filter_map(|l| l.strip_prefix("json: "))
        .map(|j| serde_json::from_str(j).unwrap())
        .collect();
    for ((frame, (description, message)), from_json) in frames.iter().zip(&expected).zip(&json) {
        assert_eq!(frame.last(), Some(&0), "{description}");
        assert_eq!(
            decode_frame(&frame[..frame.len() - 1]),
            Ok(*message),
            "{description}"
        );
        assert_eq!(from_json, message, "{description}: its json line");
    }
    // Every committed CAN FD frame decodes back to a message of the list.
    let mut can_checked = 0;
    for line in committed
        .lines()
        .filter_map(|l| l.strip_prefix("can_fd 0x"))
    {
        let (id, data) = line.split_once(": ").unwrap();
        let id = u16::from_str_radix(id, 16).unwrap();
        let data = parse_hex(data);
        let found = if id == can::id::BALANCE_SAMPLE {
            let s = can::decode_fd_sample(&data, 10_000).unwrap();
            expected.iter().any(|(_, m)| {
                matches!(m, Message::BalanceSample(e) if e.sequence == s.sequence && e.counts == s.counts)
            })
        } else {
            let m = can::decode_fd_message(id, &data).unwrap();
            expected.iter().any(|(_, e)| *e == m)
        };
        assert!(found, "CAN FD vector 0x{line}");
        can_checked += 1;
    }
    assert!(can_checked >= 12, "{can_checked}");
}

/// The stream vectors say what they claim: each rejecting one yields the
/// error its description names, checked here against the one-frame
/// decoder too, so the file cannot drift into vectors that test nothing.
#[test]
fn stream_vectors_reject_what_they_name() {
    let yields: Vec<Vec<serde_json::Value>> = stream_vectors()
        .iter()
        .map(|(_, bytes)| decode_stream(bytes))
        .collect();
    let error = |v: &serde_json::Value| v["error"].as_str().map(str::to_owned);
    let errors: Vec<Vec<Option<String>>> = yields
        .iter()
        .map(|y| y.iter().map(error).collect())
        .collect();
    let none = || None::<String>;
    let err = |e: &str| Some(e.to_owned());
    assert_eq!(
        errors,
        vec![
            vec![],
            vec![none(), none()],
            vec![err("Crc")],
            vec![err("Version")],
            vec![err("Cobs")],
            vec![err("Crc")],
            vec![err("TooShort")],
            vec![err("Payload")],
            vec![err("Payload")],
            vec![err("Payload")],
            vec![err("Crc")],
            vec![err("Oversize"), none()],
            vec![err("Cobs"), none()],
        ]
    );
    assert_eq!(yields[3][0]["found"], PROTOCOL_VERSION - 1);
    // The one-frame decoder agrees with the stream decoder on each
    // frame that fits it.
    for (description, bytes) in stream_vectors() {
        let from_stream = decode_stream(&bytes);
        let frames: Vec<&[u8]> = bytes.split(|b| *b == 0).filter(|f| !f.is_empty()).collect();
        let whole: Vec<serde_json::Value> = frames
            .iter()
            .map(|f| match decode_frame(f) {
                Ok(message) => serde_json::json!({ "message": message }),
                Err(e) => error_json(e),
            })
            .collect();
        assert_eq!(whole, from_stream, "{description}");
    }
}

/// The latch scenarios show what they claim: the late one drops, the
/// missed one extrapolates then holds, the in-time one drops nothing.
#[test]
fn latch_scenarios_show_their_rule() {
    let text: String = latch_scenarios().iter().map(render_latch).collect();
    let counts: Vec<&str> = text
        .lines()
        .filter_map(|l| l.strip_prefix("counts: "))
        .collect();
    // Ticks 100..=102 come before any setpoint is due; 113's sample was
    // never sent, so it continues the line.
    assert_eq!(
        counts[0],
        "latched 10 late 0 too_early 0 extrapolated 1 braked 0 held 3"
    );
    assert!(counts[1].contains("late 1 "), "{}", counts[1]);
    // Samples 2, 3, 4 (due 4, 5, 6) came after tick 6: late; 5 and 6 in time.
    assert!(counts[2].contains("late 3 "), "{}", counts[2]);
    // Ticks 5, 6, 7 continue the line (L = 3) at 0.5 a tick; 8 to 11 brake
    // it (steps 0.4, 0.3, 0.2, 0.1) and 12 on rest where it ended; 16
    // continues the new line from tick 4 to tick 15.
    assert!(
        counts[3].contains("extrapolated 4 braked 4 held 6"),
        "{}",
        counts[3]
    );
    assert!(
        text.contains("tick 7 -> 2.0\ntick 8 -> 2.4\ntick 9 -> 2.7\ntick 10 -> 2.9\ntick 11 -> 3.0\ntick 12 -> 3.0\n"),
        "{text}"
    );
    // Braked over B = 7 from 0.27 a tick: the line's two ticks, then half
    // of B's worth of steps more, 0.37 + 0.27 * (2 + 3.5).
    assert!(
        text.contains("tick 52 -> 1.855\ntick 53 -> 1.855\n"),
        "{text}"
    );
    assert!(counts[7].contains("too_early 1"), "{}", counts[7]);
    // The boundary: due at tick 3 and received before it is in time.
    assert!(text.contains("receive 1 2.0 -> latched due 3\n"), "{text}");
    assert!(
        text.contains("receive 2 3.0 -> late due 4 tick 4\n"),
        "{text}"
    );
}
