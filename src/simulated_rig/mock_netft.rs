//! The simulated rig behind a simulated ATI Net F/T: the balance speaks
//! RDT over UDP (`tether mock-balance --netft 127.0.0.1:PORT`), the
//! platform stays on its own pty as with `--serial`. The same locust,
//! payload physics and faults as the serial mock: each sample goes
//! through the same stream faults (drops, corruption, duplicates,
//! reordering, a stall) on its serial frame, and what survives becomes
//! RDT records, so a lost frame is a lost record, a stall holds the
//! records back and sends them at once, and the sensor faults arrive as
//! the RDT status word's bits.
//!
//! Like a box, it streams to whoever sent the last start request, from
//! `rdt_sequence` 1, and `ft_sequence` counts from an arbitrary power-up
//! value (default: close below the u32 wrap, which a run then crosses).
//! Unlike a box, the simulated rig advances only while it streams.

use std::net::{SocketAddr, UdpSocket};
use std::sync::mpsc;
use std::time::Duration;

use firmware_proto::Message;
use firmware_proto::serial::FrameDecoder;
use serialport::SerialPort;

use super::{
    MockBalanceOptions, MockOutcome, MockReport, PlatformInputs, TruthWriter, idle_platform, pty,
    send, send_or_drop, spawn_reader,
};
use crate::balance::{RDT_RECORD_LEN, RdtCommand, RdtRecord, RdtRequest, rdt_status_word};
use crate::clock::{monotonic_ns, sleep_until_ns};
use crate::simulated_rig::rig::SimulatedRig;

/// What the simulated box sends as its six values.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum NetftOutput {
    /// Calibrated F/T: the wrench the transducer's matrix gives, in
    /// counts at these counts per N and per N m.
    Ft {
        counts_per_n: f64,
        counts_per_n_m: f64,
    },
    /// The six gauges, as the simulated sensor's converter reads them.
    Gauges,
}

#[derive(Clone, Debug)]
pub struct NetftOptions {
    /// Where the box listens (loopback).
    pub address: SocketAddr,
    pub output: NetftOutput,
    /// The box's "RDT output buffer": records per datagram.
    pub records_per_datagram: u32,
    /// `ft_sequence` of the first sample.
    pub ft_origin: u32,
    /// `ft_sequence` steps per sample (internal rate / output rate).
    pub ft_per_sample: u32,
}

impl NetftOptions {
    pub fn on(address: SocketAddr) -> Self {
        Self {
            address,
            output: NetftOutput::Ft {
                counts_per_n: 1e6,
                counts_per_n_m: 1e9,
            },
            records_per_datagram: 1,
            ft_origin: u32::MAX - 20_000,
            ft_per_sample: 1,
        }
    }
}

/// Requests the box answered, and those it could not read.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct NetftReport {
    pub requests: u64,
    pub bad_requests: u64,
    pub datagrams_sent: u64,
    pub records_sent: u64,
}

fn values(rig: &SimulatedRig, output: NetftOutput, counts: &[i32; 6]) -> [i32; 6] {
    match output {
        NetftOutput::Gauges => *counts,
        NetftOutput::Ft {
            counts_per_n,
            counts_per_n_m,
        } => {
            let wrench = rig.sensor().calibration().raw_wrench(counts);
            std::array::from_fn(|i| {
                let per = if i < 3 { counts_per_n } else { counts_per_n_m };
                (wrench[i] * per)
                    .round()
                    .clamp(f64::from(i32::MIN), f64::from(i32::MAX)) as i32
            })
        }
    }
}

/// Serves the simulated rig as a Net F/T on `netft.address` and its
/// platform on a pty; announces `("netft", address)` and `("platform",
/// path)`, then streams free-running until the sample budget is spent.
pub fn serve_netft(
    options: &MockBalanceOptions,
    netft: &NetftOptions,
    mut announce: impl FnMut(&str, &str),
) -> std::io::Result<(MockOutcome, NetftReport)> {
    if !netft.address.ip().is_loopback() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!(
                "the simulated Net F/T serves loopback only, not {}",
                netft.address
            ),
        ));
    }
    let socket = UdpSocket::bind(netft.address)?;
    socket.set_nonblocking(true)?;
    let (mut platform, platform_slave, platform_path) = pty()?;
    platform
        .set_timeout(Duration::ZERO)
        .map_err(std::io::Error::other)?;
    let (platform_tx, platform_rx) = mpsc::channel();
    spawn_reader(
        platform.try_clone_native().map_err(std::io::Error::other)?,
        platform_tx,
    )?;
    announce("netft", &socket.local_addr()?.to_string());
    announce("platform", &platform_path);
    let _keep_platform_open = platform_slave;
    let realtime = crate::rt::enter_realtime(super::MOCK_SAMPLE_PRIORITY, None);
    eprintln!("mock sample loop: {realtime}");

    let mut rig = SimulatedRig::new(&options.locust, options.rig.clone());
    let mut truth = TruthWriter::create(&options.truth)?;
    let mut report = MockReport::default();
    let mut box_report = NetftReport::default();
    let period_ns = (1e9 * rig.sample_interval()) as u64;
    let mut next_due_ns = monotonic_ns();
    rig.set_device_clock_origin_us(next_due_ns / 1000);
    let mut inputs = PlatformInputs::new(
        &options.rig,
        options.platform_latch(),
        options.platform_enabled_at_start,
    );
    let mut idle_report_ns = 0;
    let mut client: Option<SocketAddr> = None;
    let mut streaming = false;
    // Records left in a request for a count (None: until stopped).
    let mut remaining: Option<u32> = None;
    let mut rdt_sequence: u32 = 0;
    let mut frames = Vec::new();
    let mut decoder = FrameDecoder::new();
    let mut pending: Vec<[u8; RDT_RECORD_LEN]> = Vec::new();
    let mut datagram = Vec::new();
    let per_datagram = netft.records_per_datagram.max(1) as usize;
    let mut request = [0u8; 64];
    let mut idle = super::IdleLimit::new(options.idle_exit_ns);
    let mut k: u64 = 0;
    loop {
        while let Ok(m) = platform_rx.try_recv() {
            inputs.apply(&m, &mut report);
        }
        loop {
            let (n, from) = match socket.recv_from(&mut request) {
                Ok(got) => got,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == std::io::ErrorKind::ConnectionRefused => continue,
                Err(e) => return Err(e),
            };
            let Some(r) = RdtRequest::decode(&request[..n]) else {
                box_report.bad_requests += 1;
                continue;
            };
            box_report.requests += 1;
            report.commands += 1;
            match r.command {
                RdtCommand::StartRealTime | RdtCommand::StartBuffered => {
                    client = Some(from);
                    rdt_sequence = 0;
                    remaining = (r.sample_count > 0).then_some(r.sample_count);
                    if !streaming {
                        streaming = true;
                        next_due_ns = monotonic_ns();
                        if k == 0 {
                            rig.set_device_clock_origin_us(next_due_ns / 1000);
                        }
                    }
                }
                RdtCommand::Stop => streaming = false,
                RdtCommand::Other(_) => {}
            }
        }
        if options.samples.is_some_and(|limit| k >= limit) {
            break;
        }
        let Some(to) = client.filter(|_| streaming) else {
            if idle.expired(monotonic_ns()) {
                break;
            }
            idle_platform(&mut inputs, &mut rig, &mut idle_report_ns, &mut |m| {
                send_or_drop(&mut platform, m)
            })?;
            std::thread::sleep(Duration::from_millis(1));
            continue;
        };
        idle.reset();
        if monotonic_ns() > next_due_ns + 1_000_000 {
            report.sent_late += 1;
        }
        sleep_until_ns(next_due_ns);
        next_due_ns += period_ns;
        while let Ok(m) = platform_rx.try_recv() {
            inputs.apply(&m, &mut report);
        }
        inputs.take_lifecycle(
            &rig.platform_feedback(),
            rig.faults().platform_faults(k).drive_fault,
        );
        inputs.tick(
            k,
            rig.faults().platform_faults(k).setpoints_held,
            rig.sample_interval(),
            &mut report,
        );
        let (sample, _truth) = rig.step(inputs.pose, inputs.tunnel);
        truth.write(&sample)?;
        report.samples_made += 1;
        // The serial mock's stream faults on this sample's frame; what
        // decodes out of it (none, it, a duplicate, a held one) goes out.
        frames.clear();
        rig.emit(&sample, &mut frames);
        for &byte in &frames {
            if let Some(Ok(Message::BalanceSample(s))) = decoder.push(byte) {
                rdt_sequence = rdt_sequence.wrapping_add(1);
                pending.push(
                    RdtRecord {
                        rdt_sequence,
                        ft_sequence: netft
                            .ft_origin
                            .wrapping_add(s.sequence.wrapping_mul(netft.ft_per_sample)),
                        status: rdt_status_word(s.status),
                        counts: values(&rig, netft.output, &s.counts),
                    }
                    .encode(),
                );
            }
        }
        if !rig.faults().stalled(k) {
            while pending.len() >= per_datagram {
                datagram.clear();
                for record in pending.drain(..per_datagram) {
                    datagram.extend_from_slice(&record);
                }
                match socket.send_to(&datagram, to) {
                    Ok(_) => {}
                    // A host gone (ICMP unreachable) or a full queue: lost.
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::ConnectionRefused | std::io::ErrorKind::WouldBlock
                        ) => {}
                    Err(e) => return Err(e),
                }
                box_report.datagrams_sent += 1;
                box_report.records_sent += per_datagram as u64;
            }
        }
        if let Some(left) = &mut remaining {
            *left -= 1;
            if *left == 0 {
                streaming = false;
            }
        }
        for reply in inputs.replies.drain(..) {
            match send(&mut platform, &reply) {
                Err(e) if e.kind() != std::io::ErrorKind::TimedOut => return Err(e),
                _ => {}
            }
        }
        let mut platform_send = |m: &Message| match send(&mut platform, m) {
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                report.platform_frames_dropped += 1;
                Ok(())
            }
            other => other,
        };
        if k.is_multiple_of(10) {
            platform_send(&Message::PlatformFeedback(rig.platform_feedback()))?;
        }
        if k.is_multiple_of(u64::from(rig.config().sample_rate_hz / 100).max(1))
            && let Some(heartbeat) = inputs.heartbeat(&mut rig)
        {
            platform_send(&Message::PlatformHeartbeat(heartbeat))?;
        }
        k += 1;
    }
    truth.finish()?;
    Ok((
        MockOutcome {
            report,
            injected: rig.faults().log.clone(),
            drive: None,
        },
        box_report,
    ))
}
