//! Recovery: a finished copy of a log that was never finished.
//!
//! A killed run leaves its last part without a summary or footer, and its
//! last chunk open with a placeholder length: readers that need the
//! summary (the PyPI reader's `iter_decoded_messages`, `@mcap/core`'s
//! indexed reader) read nothing from it. Recovery reads every intact
//! chunk of every part (past damaged ones, which it reports) and writes
//! their messages, metadata and attachments to a new file through the
//! log writer's own MCAP setup, so the copy has statistics, chunk and
//! message indexes and a footer. It never writes over an existing file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::reader::{DamagedChunk, LogReadError, read_log};
use super::writer::{LogWriteError, close, create_new_mcap};
use super::{LogHeader, LogOptions, topics};

#[derive(Debug, thiserror::Error)]
pub enum RecoverError {
    #[error(transparent)]
    Read(#[from] LogReadError),
    #[error("{path} exists: recovery never writes over a file (name another with --out)")]
    Exists { path: PathBuf },
    #[error(transparent)]
    Write(#[from] LogWriteError),
    #[error(
        "{path}: its schemas are not this build's tether.proto (a log of another version): recover it with that version"
    )]
    ForeignSchema { path: PathBuf },
}

/// What a recovery read and wrote.
#[derive(Clone, Debug, Default)]
pub struct RecoverReport {
    pub output: PathBuf,
    /// Messages written, and of them the balance samples.
    pub messages: u64,
    pub samples: u64,
    /// The first and last sample written.
    pub sample_range: Option<(u64, u64)>,
    /// Whether the input was finished already (the copy is then whole).
    pub input_was_finished: bool,
    /// Bytes of the input after its last complete record: lost.
    pub trailing_bytes: u64,
    /// Chunks that could not be read, and the samples lost with them.
    pub damaged: Vec<DamagedChunk>,
    /// Every problem and warning the read found, one line each.
    pub problems: Vec<String>,
    pub bytes: u64,
}

/// The name `tether recover LOG` gives the copy: `run.mcap` →
/// `run-recovered.mcap`, beside it.
pub fn recovered_path(input: &Path) -> PathBuf {
    let stem = input
        .file_stem()
        .map_or_else(|| "log".to_string(), |s| s.to_string_lossy().into_owned());
    input.with_file_name(format!("{stem}-recovered.mcap"))
}

/// Writes a finished copy of the log at `input` (from its first part) to
/// `output`, which must not exist.
pub fn recover(input: &Path, output: &Path) -> Result<RecoverReport, RecoverError> {
    if output.exists() {
        return Err(RecoverError::Exists {
            path: output.to_owned(),
        });
    }
    let log = read_log(input)?.salvaging();
    let meta_u64 = |record: &str, key: &str| log.meta(record, key).and_then(|v| v.parse().ok());
    let mut metadata: Vec<(String, BTreeMap<String, String>)> = log
        .metadata
        .iter()
        .map(|(name, pairs)| (name.clone(), pairs.clone()))
        .collect();
    // A copy of a recovered file names the first input, not the copy.
    metadata.retain(|(name, _)| name != "recovered");
    let header = LogHeader {
        sample_rate_hz: meta_u64("run", "sample_rate_hz").unwrap_or(0) as u32,
        start_unix_ns: meta_u64("tether", "start_unix_ns").unwrap_or(0),
        metadata,
        attachments: log
            .attachments
            .iter()
            .map(|a| (a.name.clone(), a.media_type.clone(), a.data.clone()))
            .collect(),
    };
    let write_error = |e: mcap::McapError| RecoverError::from(LogWriteError::write(output, &e));
    let mut out = create_new_mcap(output, &header, &LogOptions::default()).map_err(|e| {
        if output.exists() {
            RecoverError::Exists {
                path: output.to_owned(),
            }
        } else {
            RecoverError::Write(e)
        }
    })?;
    let mut report = RecoverReport {
        output: output.to_owned(),
        input_was_finished: log.is_complete(),
        trailing_bytes: log.truncation.as_ref().map_or(0, |t| t.trailing_bytes),
        ..RecoverReport::default()
    };
    let raw_topic = topics::ALL.iter().position(|t| *t == topics::RAW);
    let written = log.for_each_message(|m| -> Result<(), RecoverError> {
        out.put_raw(m.topic, m.sequence, m.log_time, m.publish_time, m.data)
            .map_err(write_error)?;
        report.messages += 1;
        if Some(m.topic) == raw_topic
            && let Ok(raw) = <super::schema::RawSample as prost::Message>::decode(m.data)
        {
            report.samples += 1;
            report.sample_range = Some(
                report
                    .sample_range
                    .map_or((raw.sample, raw.sample), |(first, _)| (first, raw.sample)),
            );
        }
        Ok(())
    });
    let salvage = log.salvage();
    report.damaged = salvage.damaged.clone();
    report.problems = log.problems();
    report.problems.extend(log.warnings());
    let finish = written.and_then(|()| {
        if salvage.foreign_schemas > 0 {
            return Err(RecoverError::ForeignSchema {
                path: input.to_owned(),
            });
        }
        let lost: Vec<String> = salvage.damaged.iter().map(ToString::to_string).collect();
        out.metadata(
            "recovered",
            [
                ("from".to_string(), input.display().to_string()),
                (
                    "input_finished".to_string(),
                    report.input_was_finished.to_string(),
                ),
                (
                    "trailing_bytes_lost".to_string(),
                    report.trailing_bytes.to_string(),
                ),
                ("damaged_chunks".to_string(), lost.len().to_string()),
                ("damage".to_string(), lost.join("\n")),
            ]
            .into(),
        )
        .map_err(write_error)
    });
    let closed = close(out.into_part(), output).map_err(RecoverError::Write);
    if let Err(e) = finish.and(closed) {
        // A partial copy is no recovery: it goes, the input stays.
        let _ = std::fs::remove_file(output);
        return Err(e);
    }
    report.bytes = std::fs::metadata(output).map_or(0, |m| m.len());
    Ok(report)
}
