//! The bus-load budget of a CSP cycle on classic CAN: the worst-case bits
//! of every frame a cycle puts on the bus, against the cycle time.
//!
//! Frame bits with worst-case stuffing come from
//! [`firmware_proto::can::classic_frame_bits`] (8 data bytes: 135 bits;
//! unstuffed 111), the same arithmetic as the balance's CAN budget.

use std::fmt;

use firmware_proto::can::classic_frame_bits;

/// Unstuffed bits of a classic base frame: 47 + 8 per data byte.
pub const fn classic_frame_bits_unstuffed(len: usize) -> u32 {
    47 + 8 * len as u32
}

/// What one CSP cycle sends and receives.
#[derive(Clone, Debug, PartialEq)]
pub struct BusPlan {
    pub bit_rate: u32,
    pub cycle_s: f64,
    pub axes: u32,
    /// Data bytes of each PDO one axis exchanges a cycle (RPDOs and TPDOs).
    pub pdo_bytes_per_axis: Vec<usize>,
    /// 0 for a SYNC without counter, 1 with.
    pub sync_bytes: usize,
    /// Heartbeat producer period of each drive, s; 0 for none.
    pub heartbeat_s: f64,
    /// The largest share of the bus a config may take.
    pub max_load: f64,
}

/// The arithmetic of a plan, for the acceptance and for the error text.
#[derive(Clone, Debug, PartialEq)]
pub struct BusLoad {
    pub sync_bits: u32,
    pub bits_per_axis: u32,
    pub heartbeat_bits_per_cycle: f64,
    pub bits_per_cycle: f64,
    pub bits_available: f64,
    pub load: f64,
    /// The most axes the same plan carries under `max_load`.
    pub max_axes: u32,
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum BudgetError {
    #[error("a PDO of {0} bytes does not fit a classic CAN frame")]
    PdoTooLong(usize),
    #[error("the bit rate and cycle time must be positive, the load limit in (0, 1]")]
    Invalid,
    #[error("the CANopen bus is over-subscribed: {0}")]
    Overloaded(String),
}

impl BusPlan {
    pub fn load(&self) -> Result<BusLoad, BudgetError> {
        if self.bit_rate == 0
            || !(self.cycle_s.is_finite() && self.cycle_s > 0.0)
            || !(self.max_load > 0.0 && self.max_load <= 1.0)
            || !(self.heartbeat_s.is_finite() && self.heartbeat_s >= 0.0)
        {
            return Err(BudgetError::Invalid);
        }
        if let Some(&n) = self.pdo_bytes_per_axis.iter().find(|&&n| n > 8) {
            return Err(BudgetError::PdoTooLong(n));
        }
        let sync_bits = classic_frame_bits(self.sync_bytes.min(1));
        let bits_per_axis: u32 = self
            .pdo_bytes_per_axis
            .iter()
            .map(|&n| classic_frame_bits(n))
            .sum();
        let heartbeat_per_node = if self.heartbeat_s > 0.0 {
            f64::from(classic_frame_bits(1)) * self.cycle_s / self.heartbeat_s
        } else {
            0.0
        };
        let bits_available = f64::from(self.bit_rate) * self.cycle_s;
        let per_axis = f64::from(bits_per_axis) + heartbeat_per_node;
        let fixed = f64::from(sync_bits);
        let bits_per_cycle = fixed + f64::from(self.axes) * per_axis;
        let room = self.max_load * bits_available - fixed;
        let max_axes = if room > 0.0 && per_axis > 0.0 {
            (room / per_axis).floor() as u32
        } else {
            0
        };
        Ok(BusLoad {
            sync_bits,
            bits_per_axis,
            heartbeat_bits_per_cycle: heartbeat_per_node * f64::from(self.axes),
            bits_per_cycle,
            bits_available,
            load: bits_per_cycle / bits_available,
            max_axes,
        })
    }

    /// The load, or an error that shows the arithmetic when it exceeds
    /// `max_load`.
    pub fn check(&self) -> Result<BusLoad, BudgetError> {
        let load = self.load()?;
        if load.load > self.max_load {
            return Err(BudgetError::Overloaded(self.explain(&load)));
        }
        Ok(load)
    }

    pub fn explain(&self, l: &BusLoad) -> String {
        let frames: Vec<String> = self
            .pdo_bytes_per_axis
            .iter()
            .map(|&n| format!("{} ({n} B)", classic_frame_bits(n)))
            .collect();
        format!(
            "{} axes x [{}] = {} bits + SYNC {} bits + heartbeats {:.1} bits = {:.1} bits per {:.0} us cycle \
             (worst-case stuffing) of {:.0} bits at {} bit/s: {:.1}% of the bus, limit {:.0}%; \
             at most {} axes fit",
            self.axes,
            frames.join(" + "),
            l.bits_per_axis * self.axes,
            l.sync_bits,
            l.heartbeat_bits_per_cycle,
            l.bits_per_cycle,
            self.cycle_s * 1e6,
            l.bits_available,
            self.bit_rate,
            l.load * 100.0,
            self.max_load * 100.0,
            l.max_axes
        )
    }
}

impl fmt::Display for BusLoad {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{:.1} of {:.0} bits a cycle, {:.1}% of the bus",
            self.bits_per_cycle,
            self.bits_available,
            self.load * 100.0
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(axes: u32, pdos: &[usize]) -> BusPlan {
        BusPlan {
            bit_rate: 1_000_000,
            cycle_s: 1e-3,
            axes,
            pdo_bytes_per_axis: pdos.to_vec(),
            sync_bytes: 0,
            heartbeat_s: 0.0,
            max_load: 1.0,
        }
    }

    // The reference: a standard 8-byte frame is about 111-135 bits
    // (ISO 11898-1: 47 + 64 bits unstuffed, plus one stuff bit per 4 of the
    // 98 stuffable bits), so at 1 Mbit/s and 1 kHz 3-4 axes fill the bus.
    #[test]
    fn the_reference_arithmetic() {
        assert_eq!(classic_frame_bits_unstuffed(8), 111);
        assert_eq!(classic_frame_bits(8), 135);
        assert_eq!(classic_frame_bits(0), 55); // SYNC: 34 + 8 + 13
        // An RPDO and a TPDO of 8 bytes an axis: 270 bits. 3 axes: 55 +
        // 810 = 865 bits of 1000; 4 axes 1135: over.
        let l = plan(3, &[8, 8]).check().unwrap();
        assert_eq!(l.bits_per_cycle, 865.0);
        assert!((l.load - 0.865).abs() < 1e-12);
        assert_eq!(l.max_axes, 3);
        let e = plan(4, &[8, 8]).check().unwrap_err().to_string();
        assert!(
            e.contains("4 axes x [135 (8 B) + 135 (8 B)] = 1080 bits + SYNC 55 bits"),
            "{e}"
        );
        assert!(e.contains("= 1135.0 bits per 1000 us cycle"), "{e}");
        assert!(
            e.contains("113.5% of the bus, limit 100%; at most 3 axes fit"),
            "{e}"
        );
        // Unstuffed, the same 4 axes would be 4 x 222 + 47 = 935 bits: the
        // lower end of the range is what makes "3-4".
        assert_eq!(
            4 * 2 * classic_frame_bits_unstuffed(8) + classic_frame_bits_unstuffed(0),
            935
        );
    }

    #[test]
    fn this_drivers_mapping_and_a_stated_limit() {
        // RPDO1 cw + 0x607A (6 B), TPDO1 sw + 0x6064 (6 B), TPDO2 0x60F4
        // (4 B): 115 + 115 + 95 = 325 bits an axis.
        let mut p = plan(1, &[6, 6, 4]);
        p.sync_bytes = 1;
        p.heartbeat_s = 0.1;
        p.max_load = 0.5;
        let l = p.check().unwrap();
        assert_eq!(l.bits_per_axis, 325);
        assert_eq!(l.sync_bits, 65); // 34 + 8 + 10 stuff + 13
        // The drive's heartbeat of 65 bits every 100 cycles.
        assert!((l.heartbeat_bits_per_cycle - 0.65).abs() < 1e-9);
        assert!((l.bits_per_cycle - (65.0 + 325.0 + 0.65)).abs() < 1e-9);
        assert_eq!(l.max_axes, 1);
        p.axes = 2;
        let e = p.check().unwrap_err().to_string();
        // 65 + 2 x 325 + 2 x 0.65 = 716.3 bits.
        assert!(
            e.contains("heartbeats 1.3 bits = 716.3 bits per 1000 us cycle"),
            "{e}"
        );
        assert!(
            e.contains("71.6% of the bus, limit 50%; at most 1 axes fit"),
            "{e}"
        );
        assert!(matches!(
            plan(1, &[9]).check(),
            Err(BudgetError::PdoTooLong(9))
        ));
        let mut bad = plan(1, &[8]);
        bad.cycle_s = 0.0;
        assert_eq!(bad.check(), Err(BudgetError::Invalid));
    }
}
