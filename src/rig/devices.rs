//! Opens the devices a real rig's config names, behind the loop's two
//! traits, so the loop drives a serial balance and a CiA 402 drive with
//! the same code as the mock.

use anyhow::{Context, Result};

use super::{BalanceDevice, PlatformDevice};
use crate::balance::{BalanceSource, CanBalance, RdtBalance, RdtSocketOptions, SerialBalance};
use crate::canopen::bus::SocketCanBus;
use crate::platform::cia402::Cia402Platform;
use crate::platform::{CanPlatform, Platform, SerialPlatform};

/// Opens the balance; what its driver found as it opened it (a Net F/T's
/// receive buffer) is returned for the caller to show, never printed
/// here, so that `tether check --json` keeps stdout for its JSON.
pub fn open_balance(
    device: &BalanceDevice,
    rate: u32,
) -> Result<(Box<dyn BalanceSource + Send>, Vec<String>)> {
    let mut notes = Vec::new();
    let balance: Box<dyn BalanceSource + Send> = match device {
        BalanceDevice::Serial { path, baud } => Box::new(SerialBalance::open(path, *baud)?),
        BalanceDevice::Can {
            interface,
            layout,
            timing,
            max_bus_load,
        } => Box::new(CanBalance::open(
            interface,
            *layout,
            *timing,
            rate,
            *max_bus_load,
        )?),
        BalanceDevice::Netft {
            address,
            ft_sequence_per_sample,
            receive_buffer_bytes,
        } => {
            let balance = RdtBalance::open(
                *address,
                rate,
                *ft_sequence_per_sample,
                RdtSocketOptions {
                    receive_buffer_bytes: *receive_buffer_bytes,
                },
            )?;
            // What a stall may queue: the kernel's grant, not the ask.
            let granted = balance.granted_receive_buffer();
            notes.push(format!(
                "Net F/T at {address}: UDP receive buffer {granted} bytes granted by the kernel \
                 ({receive_buffer_bytes} asked{})",
                if granted < *receive_buffer_bytes {
                    "; raise net.core.rmem_max, or run with CAP_NET_ADMIN, for more"
                } else {
                    ""
                }
            ));
            Box::new(balance)
        }
    };
    Ok((balance, notes))
}

/// Opens the platform; a CiA 402 drive is brought up and enabled here,
/// before the loop starts, and its start-up notes are returned for the log.
pub fn open_platform(device: &PlatformDevice) -> Result<(Box<dyn Platform + Send>, Vec<String>)> {
    Ok(match device {
        PlatformDevice::Serial { path, baud } => {
            (Box::new(SerialPlatform::open(path, *baud)?), Vec::new())
        }
        PlatformDevice::Can { interface } => (Box::new(CanPlatform::open(interface)?), Vec::new()),
        PlatformDevice::Cia402 { interface, config } => {
            let bus = SocketCanBus::open(interface)
                .with_context(|| format!("cannot open CAN interface {interface}"))?;
            let drive =
                Cia402Platform::start(bus, interface, config.clone()).with_context(|| {
                    format!("CiA 402 drive (node {}) on {interface}", config.node.get())
                })?;
            let notes = drive.notes.clone();
            (Box::new(drive), notes)
        }
    })
}
