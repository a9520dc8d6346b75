//! Where the stages stand and which stage is which: the words the
//! controller's commands, the platform drivers and the simulated rig all
//! use. Here, below all three, so that none of them imports another for
//! them.

use serde::Deserialize;

/// Stage positions: pitch (rad), surge and heave (m).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PlatformPose {
    pub pitch: f64,
    pub surge: f64,
    pub heave: f64,
}

impl PlatformPose {
    /// The pose a setpoint carries over the wire (pitch, surge, heave in
    /// f32).
    pub fn from_setpoint(position: [f32; 3]) -> Self {
        Self {
            pitch: f64::from(position[0]),
            surge: f64::from(position[1]),
            heave: f64::from(position[2]),
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlatformAxis {
    Pitch,
    Surge,
    Heave,
}

impl PlatformAxis {
    /// Its place in a pose array (pitch, surge, heave), as on the wire.
    pub fn index(self) -> usize {
        match self {
            Self::Pitch => 0,
            Self::Surge => 1,
            Self::Heave => 2,
        }
    }
}
