//! `tether mock-cia402`: the simulated CiA 402 drive as its own process
//! on SocketCAN, so the master's real CAN path runs against it.

use std::io::Write;
use std::time::Duration;

use anyhow::{Context, Result, anyhow, bail};

use crate::canopen::bus::SocketCanBus;
use crate::canopen::cia301::{AbortCode, Address, NodeId};
use crate::cli::MockCia402Args;
use crate::simulated_rig::cia402_drive::{
    DriveConfig, DriveFault, ServeLimits, SimDrive, parse_u32, report_line, serve,
};

pub fn run(args: MockCia402Args) -> Result<()> {
    let node = NodeId::new(args.node).ok_or_else(|| anyhow!("--node must be 1..=127"))?;
    if !(args.servo_hz.is_finite() && args.servo_hz > 0.0) {
        bail!("--servo-hz must be positive");
    }
    if !(args.damping.is_finite() && args.damping > 0.0) {
        bail!("--damping must be positive");
    }
    let mut config = DriveConfig::new(node);
    config.servo_hz = args.servo_hz;
    config.damping = args.damping;
    config.initial_counts = args.initial_counts;
    for f in &args.fault {
        config
            .faults
            .push(DriveFault::parse(f).map_err(|e| anyhow!("--fault: {e}"))?);
    }
    for r in &args.refuse_map {
        let index = parse_u32(r).map_err(|e| anyhow!("--refuse-map: {e}"))?;
        config
            .refuse_mapping
            .push(u16::try_from(index).map_err(|_| anyhow!("--refuse-map: {r} beyond 16 bits"))?);
    }
    for a in &args.abort_write {
        let parts: Vec<&str> = a.split(':').collect();
        let [index, sub, code] = parts[..] else {
            bail!("--abort-write: {a:?}: expected INDEX:SUB:CODE");
        };
        let num = |t: &str| parse_u32(t).map_err(|e| anyhow!("--abort-write: {e}"));
        let index = u16::try_from(num(index)?).map_err(|_| anyhow!("--abort-write: index"))?;
        let sub = u8::try_from(num(sub)?).map_err(|_| anyhow!("--abort-write: sub-index"))?;
        config
            .abort_writes
            .push((Address::new(index, sub), AbortCode(num(code)?)));
    }
    let secs = |s: f64, what: &str| {
        if s.is_finite() && s > 0.0 {
            Ok(Duration::from_secs_f64(s))
        } else {
            Err(anyhow!("{what} must be positive"))
        }
    };
    let limits = ServeLimits {
        duration: args.duration.map(|d| secs(d, "--duration")).transpose()?,
        idle_exit: Some(secs(args.idle_exit, "--idle-exit")?),
    };
    let mut bus = SocketCanBus::open(&args.can).with_context(|| format!("open {}", args.can))?;
    let mut out = std::io::stdout();
    let _ = writeln!(out, "cia402 drive: node {} on {}", node.get(), args.can);
    let _ = out.flush();
    let mut drive = SimDrive::new(config);
    let c = serve(&mut bus, &mut drive, limits).context("simulated drive")?;
    let _ = writeln!(out, "{}", report_line(&c, drive.state()));
    Ok(())
}
