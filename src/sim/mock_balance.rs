//! The mock balance: samples on the sample clock, commands answered.

use std::io::{Read, Write};
use std::sync::mpsc;
use std::time::Duration;

use firmware_proto::serial::{FrameDecoder, MAX_FRAME_LEN, encode_frame};
use firmware_proto::{
    BalanceCommand, BalanceIdentity, BalanceSample, Message, PROTOCOL_VERSION, SampleStatus,
};
use nalgebra::{Matrix6, Vector3};
use serialport::{SerialPort, TTYPort};

use crate::balance::{Calibration, Wrench};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::model::{ForceModel, LocustModel};

/// Counts per N for forces and per N m for moments: 0.08 N and 1.6 mN m
/// full scale on a 24-bit ADC, comfortably above a locust's loads.
pub const COUNTS_PER_UNIT: [f64; 6] = [1e8, 1e8, 1e8, 5e9, 5e9, 5e9];
const FULL_SCALE: i64 = (1 << 23) - 1;

#[derive(Clone, Debug)]
pub struct MockBalanceOptions {
    pub sample_rate_hz: u32,
    /// Stop after this many samples; `None` streams until stopped.
    pub samples: Option<u64>,
    pub locust: LocustModel,
    pub seed: u64,
    /// White noise on every channel, counts RMS (uniform).
    pub noise_counts: f64,
    /// Stream without waiting for `StartStream`.
    pub autostart: bool,
}

/// The sample generator, independent of any transport: sample `k` is a
/// pure function of `k`, the options and the seed.
pub struct MockBalance {
    forces: ForceModel,
    alpha: f64,
    speed: f64,
    calibration: Calibration,
    rate_hz: u32,
    noise_counts: f64,
    rng: u64,
}

impl MockBalance {
    pub fn new(options: &MockBalanceOptions) -> Self {
        Self {
            forces: ForceModel::periodic(&options.locust),
            alpha: options.locust.alpha_ref,
            speed: options.locust.speed_ref,
            calibration: Calibration::new(COUNTS_PER_UNIT, Matrix6::identity()),
            rate_hz: options.sample_rate_hz.max(1),
            noise_counts: options.noise_counts,
            rng: options.seed.max(1),
        }
    }

    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    fn noise(&mut self) -> f64 {
        // xorshift64*: fast, seeded, the same stream on every machine.
        self.rng ^= self.rng >> 12;
        self.rng ^= self.rng << 25;
        self.rng ^= self.rng >> 27;
        let unit =
            (self.rng.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64;
        // Uniform on [-√3 σ, √3 σ] has RMS σ.
        (2.0 * unit - 1.0) * 3f64.sqrt() * self.noise_counts
    }

    /// The true wrench at sample `k` (sensor frame = body axes at the CoM).
    pub fn true_wrench(&self, sequence: u64) -> Wrench {
        let t = sequence as f64 / f64::from(self.rate_hz);
        let f = self.forces.forces(t, self.alpha, self.speed, 0.0);
        Wrench {
            force: Vector3::new(f.x, 0.0, f.z),
            moment: Vector3::new(0.0, f.m, 0.0),
        }
    }

    pub fn sample(&mut self, sequence: u64, device_time_us: u64) -> BalanceSample {
        let wrench = self.true_wrench(sequence);
        let ideal = self.calibration.counts_for(&wrench).unwrap_or([0; 6]);
        let mut status = SampleStatus::default();
        let mut counts = [0i32; 6];
        for channel in 0..6 {
            let raw = (f64::from(ideal[channel]) + self.noise()).round() as i64;
            if raw.abs() > FULL_SCALE {
                status = status.with_saturated(channel);
            }
            counts[channel] = raw.clamp(-FULL_SCALE - 1, FULL_SCALE) as i32;
        }
        BalanceSample {
            sequence: sequence as u32,
            device_time_us,
            counts,
            status,
        }
    }

    pub fn identity(&self) -> BalanceIdentity {
        BalanceIdentity {
            serial_number: 0x5117,
            firmware_version: [0, 1, 0],
            protocol_version: PROTOCOL_VERSION,
            sample_rate_hz: self.rate_hz,
            counts_per_unit: COUNTS_PER_UNIT.map(|v| v as f32),
            calibration: Some(std::array::from_fn(|i| {
                std::array::from_fn(|j| if i == j { 1.0 } else { 0.0 })
            })),
        }
    }
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MockReport {
    pub samples_sent: u64,
    /// Samples sent after their due time (the writer stalled), still sent.
    pub sent_late: u64,
    pub commands: u64,
}

/// Creates a pty, announces its path, then streams until the sample
/// budget is spent or the reader goes away.
pub fn serve_serial(
    options: &MockBalanceOptions,
    announce: impl FnOnce(&str),
) -> std::io::Result<MockReport> {
    let (mut master, slave) = TTYPort::pair().map_err(std::io::Error::other)?;
    let path = slave
        .name()
        .ok_or_else(|| std::io::Error::other("pty has no name"))?;
    master
        .set_timeout(Duration::from_secs(2))
        .map_err(std::io::Error::other)?;
    let mut reader = master.try_clone_native().map_err(std::io::Error::other)?;
    announce(&path);
    let (commands_tx, commands) = mpsc::channel();
    std::thread::spawn(move || {
        let mut decoder = FrameDecoder::new();
        let mut buf = [0u8; 256];
        loop {
            match reader.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => {
                    for b in &buf[..n] {
                        if let Some(Ok(Message::BalanceCommand(c))) = decoder.push(*b)
                            && commands_tx.send(c).is_err()
                        {
                            return;
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(_) => break,
            }
        }
    });
    let mut mock = MockBalance::new(options);
    let mut report = MockReport::default();
    let mut streaming = options.autostart;
    let mut rate = options.sample_rate_hz.max(1);
    let mut sequence: u64 = 0;
    let mut origin_ns = monotonic_ns();
    let mut frame = [0u8; MAX_FRAME_LEN];
    let _keep_slave_open = slave;
    loop {
        while let Ok(command) = commands.try_recv() {
            report.commands += 1;
            match command {
                BalanceCommand::StartStream if !streaming => {
                    streaming = true;
                    origin_ns = monotonic_ns() - sequence * 1_000_000_000 / u64::from(rate);
                }
                BalanceCommand::StartStream => {}
                BalanceCommand::StopStream => streaming = false,
                BalanceCommand::SetRate { hz } if hz > 0 => {
                    rate = hz;
                    mock.rate_hz = hz;
                    origin_ns = monotonic_ns() - sequence * 1_000_000_000 / u64::from(rate);
                }
                BalanceCommand::SetRate { .. } => {}
                BalanceCommand::RequestIdentity => {
                    let n = encode_frame(&Message::BalanceIdentity(mock.identity()), &mut frame)
                        .map_err(|e| std::io::Error::other(format!("{e:?}")))?;
                    master.write_all(&frame[..n])?;
                }
            }
        }
        if options.samples.is_some_and(|limit| sequence >= limit) {
            break;
        }
        if !streaming {
            std::thread::sleep(Duration::from_millis(1));
            continue;
        }
        // Sample k is taken at origin + k / rate; after a stall the backlog
        // goes out at once, as a device FIFO drains: late, never lost.
        let due_ns = origin_ns + sequence * 1_000_000_000 / u64::from(rate);
        if monotonic_ns() > due_ns + 1_000_000 {
            report.sent_late += 1;
        }
        sleep_until_ns(due_ns);
        let sample = mock.sample(sequence, due_ns / 1000);
        let n = encode_frame(&Message::BalanceSample(sample), &mut frame)
            .map_err(|e| std::io::Error::other(format!("{e:?}")))?;
        master.write_all(&frame[..n])?;
        sequence += 1;
        report.samples_sent += 1;
    }
    master.flush()?;
    // Let the reader drain the pty before its slave end closes.
    std::thread::sleep(Duration::from_millis(200));
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::load_builtin;

    fn options(seed: u64) -> MockBalanceOptions {
        MockBalanceOptions {
            sample_rate_hz: 10_000,
            samples: None,
            locust: load_builtin("G").unwrap(),
            seed,
            noise_counts: 20.0,
            autostart: true,
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_stream_and_another_seed_does_not() {
        let run = |seed| {
            let mut m = MockBalance::new(&options(seed));
            (0..5000).map(|k| m.sample(k, k * 100)).collect::<Vec<_>>()
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn counts_decode_to_the_model_forces_within_the_noise() {
        let mut m = MockBalance::new(&MockBalanceOptions {
            noise_counts: 0.0,
            ..options(1)
        });
        for k in [0u64, 123, 4567] {
            let s = m.sample(k, 0);
            let w = m.calibration().wrench(&s.counts);
            let truth = m.true_wrench(k);
            // Half a count of quantisation.
            assert!(
                (w.force - truth.force).norm() < 1e-8 && (w.moment - truth.moment).norm() < 2e-10
            );
            assert!(!s.status.any_saturated());
        }
    }
}
