//! Class 2 experiments (seed §6.2): the insect moved along a trajectory
//! recorded beforehand, open loop with respect to its own forces.

use std::path::Path;

use crate::files::FileError;

/// A trajectory of the relative flow: times (s, from 0) with the flow
/// angle (rad) and speed (m/s) at each.
#[derive(Clone, Debug, PartialEq)]
pub struct FlowTrajectory {
    pub times: Vec<f64>,
    pub alpha: Vec<f64>,
    pub speed: Vec<f64>,
}

impl FlowTrajectory {
    /// Reads a CSV with a header naming `alpha_rad` and `U_m_per_s` and a
    /// time column (`time_since_release_s`, or `t_s`): what `tether sim`
    /// writes, and any recording in the same units.
    pub fn load_csv(path: &Path) -> Result<Self, FileError> {
        Self::parse_csv(&crate::files::read_text(path)?, path)
    }

    /// As [`load_csv`](Self::load_csv), from the file's text (`path` names
    /// it in errors).
    pub fn parse_csv(text: &str, path: &Path) -> Result<Self, FileError> {
        let mut lines = text.lines().enumerate();
        let invalid = |key: String, problem: String| FileError::invalid(path, key, problem);
        let (_, header) = lines
            .next()
            .ok_or_else(|| invalid("header".into(), "the file is empty".into()))?;
        let columns: Vec<&str> = header.split(',').map(str::trim).collect();
        let find = |names: &[&str]| columns.iter().position(|c| names.contains(c));
        let time = find(&["time_since_release_s", "t_s"]).ok_or_else(|| {
            invalid(
                "header".into(),
                "needs a time_since_release_s or t_s column".into(),
            )
        })?;
        let alpha = find(&["alpha_rad"])
            .ok_or_else(|| invalid("header".into(), "needs an alpha_rad column".into()))?;
        let speed = find(&["U_m_per_s"])
            .ok_or_else(|| invalid("header".into(), "needs a U_m_per_s column".into()))?;
        let mut trajectory = Self {
            times: Vec::new(),
            alpha: Vec::new(),
            speed: Vec::new(),
        };
        for (number, line) in lines {
            if line.trim().is_empty() {
                continue;
            }
            let cells: Vec<&str> = line.split(',').collect();
            let cell = |i: usize, name: &str| -> Result<f64, FileError> {
                let text = cells.get(i).map(|c| c.trim()).unwrap_or("");
                text.parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| {
                        invalid(
                            format!("line {} column {name}", number + 1),
                            format!("not a finite number: {text:?}"),
                        )
                    })
            };
            let t = cell(time, columns[time])?;
            if trajectory
                .times
                .last()
                .is_some_and(|previous| t <= *previous)
            {
                return Err(invalid(
                    format!("line {} column {}", number + 1, columns[time]),
                    "times must increase".into(),
                ));
            }
            trajectory.times.push(t);
            trajectory.alpha.push(cell(alpha, "alpha_rad")?);
            trajectory.speed.push(cell(speed, "U_m_per_s")?);
        }
        if trajectory.times.len() < 2 {
            return Err(invalid(
                "rows".into(),
                "a trajectory needs at least two rows".into(),
            ));
        }
        let t0 = trajectory.times[0];
        for t in &mut trajectory.times {
            *t -= t0;
        }
        Ok(trajectory)
    }

    pub fn duration(&self) -> f64 {
        self.times.last().copied().unwrap_or(0.0)
    }

    /// The flow at time `t`, linearly interpolated; `None` past the end.
    pub fn at(&self, t: f64) -> Option<(f64, f64)> {
        if !(0.0..=self.duration()).contains(&t) {
            return None;
        }
        let i = self
            .times
            .partition_point(|x| *x <= t)
            .clamp(1, self.times.len() - 1);
        let (t0, t1) = (self.times[i - 1], self.times[i]);
        let f = (t - t0) / (t1 - t0);
        Some((
            self.alpha[i - 1] + f * (self.alpha[i] - self.alpha[i - 1]),
            self.speed[i - 1] + f * (self.speed[i] - self.speed[i - 1]),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_and_rejects_bad_rows_by_line() {
        let dir = std::env::temp_dir().join(format!("tether-playback-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("good.csv");
        std::fs::write(&good, "t_s,alpha_rad,U_m_per_s\n1.0,0.1,3.0\n1.5,0.2,4.0\n").unwrap();
        let trajectory = FlowTrajectory::load_csv(&good).unwrap();
        let (a, u) = trajectory.at(0.25).unwrap();
        assert!((a - 0.15).abs() < 1e-12 && (u - 3.5).abs() < 1e-12);
        assert_eq!(trajectory.at(0.6), None);
        let bad = dir.join("bad.csv");
        std::fs::write(&bad, "t_s,alpha_rad,U_m_per_s\n0.0,0.1,3.0\n0.1,x,3.0\n").unwrap();
        let e = FlowTrajectory::load_csv(&bad).unwrap_err().to_string();
        assert!(
            e.contains("bad.csv") && e.contains("line 3 column alpha_rad"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
