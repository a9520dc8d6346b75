//! The edge between run logs and the fit: a class-1 log's protocol
//! segments (`/events`, the `protocol.toml` attachment) cut its body-axis
//! wrench (`/body/wrench`) into recordings.
//!
//! A log with reference segments is an angle series: each angle segment
//! is paired with the reference recorded next. A log without is a speed
//! series. A segment with samples missing is an error, not a gap papered
//! over: its phase vector would be wrong. An attempt at a segment that
//! flight interrupted is void (the run recorded the segment again), and a
//! segment in which the flight detector saw the insect stop anyway (the
//! seed's locusts stopped without warning, §3; logs of runs that did not
//! wait for flight) is left out, and the report says so.

use std::path::{Path, PathBuf};

use super::series::{Kind, Recording};
use crate::control::Protocol;
use crate::log::schema as pb;
use crate::log::{LogReadError, read_log, topics};

#[derive(Debug, thiserror::Error)]
pub enum LogInputError {
    #[error(transparent)]
    Read(#[from] LogReadError),
    #[error("{}: {problem}", path.display())]
    Content { path: PathBuf, problem: String },
    #[error(transparent)]
    Protocol(#[from] crate::files::FileError),
}

/// The recordings of logs, and the segments left out (with why).
#[derive(Debug, Default)]
pub struct LogRecordings {
    pub recordings: Vec<Recording>,
    pub skipped: Vec<String>,
}

/// The recordings of one class-1 log, in the order they were made.
pub fn recordings_from_log(path: &Path) -> Result<LogRecordings, LogInputError> {
    let bad = |problem: String| LogInputError::Content {
        path: path.to_owned(),
        problem,
    };
    let log = read_log(path)?;
    let rate: f64 = log
        .meta("run", "sample_rate_hz")
        .and_then(|r| r.parse().ok())
        .filter(|r: &f64| r.is_finite() && *r > 0.0)
        .ok_or_else(|| bad("metadata run.sample_rate_hz is missing or not a rate".into()))?;
    let attachment = log.attachment("protocol.toml").ok_or_else(|| {
        bad("no protocol.toml attachment: not a class-1 log of `tether run --protocol`".into())
    })?;
    let text = String::from_utf8(attachment.data.clone())
        .map_err(|_| bad("the protocol.toml attachment is not UTF-8".into()))?;
    let protocol = Protocol::parse(&text, &path.join("protocol.toml"))?;
    let events: Vec<pb::Event> = log.decode_all(topics::EVENTS)?;
    // (segment index, first sample, one past the last)
    let mut segments: Vec<(usize, u64, u64)> = Vec::new();
    let mut open: Option<(usize, u64)> = None;
    let mut lost = Vec::new();
    for e in events
        .iter()
        .filter(|e| e.kind == pb::event::Kind::Segment as i32)
    {
        let index = usize::try_from(e.code)
            .ok()
            .filter(|&i| i < protocol.segments.len())
            .ok_or_else(|| {
                bad(format!(
                    "segment event at sample {} names segment {}, the protocol has {}",
                    e.sample,
                    e.code,
                    protocol.segments.len()
                ))
            })?;
        match crate::control::SegmentMark::word_of(&e.text) {
            Some("start") => open = Some((index, e.sample)),
            Some("end") => {
                if let Some((i, start)) = open.take()
                    && i == index
                    && e.sample > start
                {
                    segments.push((index, start, e.sample));
                }
            }
            Some("lost") => {
                open = None;
                lost.push(format!(
                    "{} segment {index} ({}): lost in the run: {}",
                    path.display(),
                    protocol.segments[index].label,
                    e.text
                ));
            }
            // An attempt flight interrupted is void; the segment's repeat
            // follows with its own start.
            _ => open = None,
        }
    }
    if segments.is_empty() {
        return Err(bad("no complete protocol segment in the log".into()));
    }
    let wrench: Vec<pb::Wrench> = log.decode_all(topics::WRENCH)?;
    let last = segments.iter().map(|s| s.2).max().unwrap_or(0);
    let span = usize::try_from(last).map_err(|_| bad("segment past the address space".into()))?;
    let mut forces = [
        vec![f64::NAN; span],
        vec![f64::NAN; span],
        vec![f64::NAN; span],
    ];
    for w in &wrench {
        if let Ok(k) = usize::try_from(w.sample)
            && k < span
        {
            forces[0][k] = w.x_n;
            forces[1][k] = w.z_n;
            forces[2][k] = w.m_n_m;
        }
    }
    // Samples the flight detector marked as not flying.
    let flight: Vec<pb::Flight> = log.decode_all(topics::FLIGHT)?;
    let mut grounded = vec![false; span];
    for f in &flight {
        if let Ok(k) = usize::try_from(f.sample)
            && k < span
        {
            grounded[k] = !f.flying;
        }
    }
    let mut skipped = lost;
    if let Some(cut) = &log.truncation {
        skipped.push(format!(
            "{}: TRUNCATED ({cut}): only the segments complete before the cut are fitted",
            path.display(),
        ));
    }
    let has_references = segments
        .iter()
        .any(|s| is_reference(&protocol.segments[s.0].label));
    let mut out: Vec<Recording> = Vec::with_capacity(segments.len());
    for &(index, start, end) in &segments {
        let segment = &protocol.segments[index];
        let (s, e) = (start as usize, end as usize);
        let missing = (s..e).filter(|&k| !forces[1][k].is_finite()).count();
        if missing > 0 {
            return Err(bad(format!(
                "segment {index} ({}): {missing} of its {} samples are missing from {}",
                segment.label,
                e - s,
                topics::WRENCH.0
            )));
        }
        let stopped = grounded[s..e].iter().filter(|g| **g).count();
        if stopped > 0 {
            skipped.push(format!(
                "{} segment {index} ({}): left out, the insect was not flying for {stopped} of its {} samples",
                path.display(),
                segment.label,
                e - s
            ));
            continue;
        }
        let kind = if is_reference(&segment.label) {
            Kind::Reference
        } else if has_references {
            Kind::Angle
        } else {
            Kind::Speed
        };
        out.push(Recording {
            label: segment.label.clone(),
            kind,
            alpha: segment.alpha,
            speed: segment.speed,
            sample_rate: rate,
            source: format!("{} segment {index} ({})", path.display(), segment.label),
            forces: [0, 1, 2].map(|c| forces[c][s..e].to_vec()),
            paired_reference: None,
        });
    }
    pair_references(&mut out, 0);
    Ok(LogRecordings {
        recordings: out,
        skipped,
    })
}

fn is_reference(label: &str) -> bool {
    label.trim().to_ascii_lowercase().starts_with("reference")
}

/// Pairs each angle recording with the reference recorded right after it
/// (before the next angle), as the seed's protocol does (§3, §4.4).
/// `offset` is the index of `recordings[0]` in the final list.
pub fn pair_references(recordings: &mut [Recording], offset: usize) {
    for i in 0..recordings.len() {
        if recordings[i].kind != Kind::Angle {
            continue;
        }
        recordings[i].paired_reference = recordings[i + 1..]
            .iter()
            .take_while(|r| r.kind != Kind::Angle)
            .position(|r| r.kind == Kind::Reference)
            .map(|p| offset + i + 1 + p);
    }
}

/// The recordings of several logs, pairs indexed into the joined list.
pub fn recordings_from_logs(paths: &[PathBuf]) -> Result<LogRecordings, LogInputError> {
    let mut all = LogRecordings::default();
    for path in paths {
        let mut one = recordings_from_log(path)?;
        let offset = all.recordings.len();
        pair_references(&mut one.recordings, offset);
        all.recordings.extend(one.recordings);
        all.skipped.extend(one.skipped);
    }
    Ok(all)
}
