//! Reading a run log, whole or cut short, from one file or the parts a
//! long run split it into.
//!
//! The top-level records are walked by hand (opcode, length, body), so a
//! file a killed process left behind reads up to its last complete record
//! and the reader can say at which byte it ends and how much follows.
//! Chunks are decompressed into one reused buffer and their messages
//! handed out as borrowed slices: replay decodes millions of messages, and
//! the mcap crate's iterators copy each one.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use mcap::records::Record;

use super::topics;

#[derive(Debug, thiserror::Error)]
pub enum LogReadError {
    #[error("cannot read {path}: {cause}")]
    Read {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("{path}: not an MCAP file (bad magic at byte 0)")]
    NotMcap { path: PathBuf },
    #[error("{path}: bad record at byte {offset}: {problem}")]
    Corrupt {
        path: PathBuf,
        offset: u64,
        problem: String,
    },
    #[error("{path} is part {part} of a split log: read it from its first part, {first}")]
    NotFirstPart {
        path: PathBuf,
        part: String,
        first: String,
    },
    #[error("{path}: message {index} on {topic} at byte {offset}: {problem}")]
    Decode {
        path: PathBuf,
        topic: String,
        index: u64,
        offset: u64,
        problem: String,
    },
}

/// Where a log cut short ends.
#[derive(Clone, Debug, PartialEq)]
pub struct Truncation {
    /// The file that is cut: the log's last part read.
    pub path: PathBuf,
    /// Bytes up to the end of the last complete record.
    pub complete_bytes: u64,
    /// Bytes after it: a partial record, lost.
    pub trailing_bytes: u64,
    /// The part before named `path` as its continuation, and it was not
    /// read: why ("is missing", "cannot be read: …", "is not part 3 of
    /// this log"). The run was killed or the disk filled as it split the
    /// log, or the file is gone or another's.
    pub unread: Option<String>,
}

impl std::fmt::Display for Truncation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if let Some(why) = &self.unread {
            write!(
                f,
                "the log continues in {}, which {why}",
                self.path.display()
            )
        } else {
            write!(
                f,
                "{}: complete records end at byte {}; {} trailing bytes (a partial chunk) are lost",
                self.path.display(),
                self.complete_bytes,
                self.trailing_bytes
            )
        }
    }
}

#[derive(Clone, Debug)]
pub struct Attachment {
    pub name: String,
    pub media_type: String,
    pub data: Vec<u8>,
}

/// A log's header records and the index of its chunks; messages are read
/// on demand with [`LogContents::for_each_message`].
pub struct LogContents {
    /// The first part's path: the log's name.
    pub path: PathBuf,
    parts: Vec<LogPart>,
    /// Every part's metadata records (a later part's record of a name
    /// replaces an earlier one's); the parts' own links are left out.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    pub attachments: Vec<Attachment>,
    /// `Some` when the last part does not end in a complete MCAP footer,
    /// or a part's continuation is missing.
    pub truncation: Option<Truncation>,
    /// All parts together.
    pub bytes: u64,
}

/// One file of a log.
struct LogPart {
    path: PathBuf,
    data: Vec<u8>,
    /// Byte ranges of the chunk records, in file order.
    chunks: Vec<(usize, usize)>,
}

/// The metadata records that link a split log's parts: every part after
/// the first names the first (`first`) and its own number (`part`), and a
/// part finished at a split names the next (`next`). Each part is a whole
/// MCAP file that other tools open alone.
pub const LOG_PART_RECORD: &str = "log_part";
pub const LOG_NEXT_RECORD: &str = "log_next";

const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// The largest chunk we accept: the writer makes 4 MiB ones.
const MAX_CHUNK_BYTES: usize = 1 << 30;
const OP_CHUNK: u8 = 0x06;
const OP_CHANNEL: u8 = 0x04;
const OP_MESSAGE: u8 = 0x05;
const OP_FOOTER: u8 = 0x02;
const OP_ATTACHMENT: u8 = 0x09;
const OP_METADATA: u8 = 0x0C;

/// One message as stored: which of our topics (an index into
/// [`topics::ALL`]), its log time and its protobuf bytes.
pub struct RawMessage<'a> {
    pub topic: usize,
    pub log_time: u64,
    pub data: &'a [u8],
    /// The part and the offset in it of the chunk holding it, for error
    /// messages.
    pub part: usize,
    pub chunk_offset: u64,
}

/// Reads a log's header, metadata and attachments, and indexes its chunks,
/// following a split log from its first part to its last.
pub fn read_log(path: &Path) -> Result<LogContents, LogReadError> {
    let mut contents = LogContents {
        path: path.to_owned(),
        parts: Vec::new(),
        metadata: BTreeMap::new(),
        attachments: Vec::new(),
        truncation: None,
        bytes: 0,
    };
    let first_name = path.file_name().map(|n| n.to_string_lossy().into_owned());
    let mut next: Option<(PathBuf, Option<String>)> = Some((path.to_owned(), None));
    while let Some((part_path, run)) = next.take() {
        let unread = |why: String| Truncation {
            path: part_path.clone(),
            complete_bytes: 0,
            trailing_bytes: 0,
            unread: Some(why),
        };
        // What the parts before it read stays read, whatever this one is.
        let (part, mut metadata, attachments, truncation) = match read_part(&part_path) {
            Ok(read) => read,
            Err(e) if contents.parts.is_empty() => return Err(e),
            Err(LogReadError::Read { cause, .. })
                if cause.kind() == std::io::ErrorKind::NotFound =>
            {
                contents.truncation = Some(unread("is missing".into()));
                break;
            }
            Err(e) => {
                contents.truncation = Some(unread(format!("cannot be read: {e}")));
                break;
            }
        };
        let link = metadata.remove(LOG_PART_RECORD).unwrap_or_default();
        let next_link = metadata.remove(LOG_NEXT_RECORD).unwrap_or_default();
        if contents.parts.is_empty() {
            if let Some(first) = link.get("first") {
                return Err(LogReadError::NotFirstPart {
                    path: part_path,
                    part: link.get("part").cloned().unwrap_or_default(),
                    first: first.clone(),
                });
            }
        } else {
            let number = (contents.parts.len() + 1).to_string();
            if link.get("first") != first_name.as_ref()
                || link.get("part") != Some(&number)
                || link.get("run") != run.as_ref()
            {
                contents.truncation = Some(unread(format!(
                    "is not part {number} of this log (another run's file?)"
                )));
                break;
            }
        }
        contents.bytes += part.data.len() as u64;
        contents.metadata.extend(metadata);
        contents.attachments.extend(attachments);
        contents.parts.push(part);
        if truncation.is_some() {
            contents.truncation = truncation;
            break;
        }
        if let Some(name) = next_link.get("next") {
            let plain = Path::new(name)
                .file_name()
                .is_some_and(|f| f == std::ffi::OsStr::new(name));
            let seen = contents
                .parts
                .iter()
                .any(|p| p.path.file_name() == Some(name.as_ref()));
            if !plain || seen {
                return Err(LogReadError::Corrupt {
                    path: part_path,
                    offset: 0,
                    problem: format!(
                        "its {LOG_NEXT_RECORD}.next, {name:?}, is not a new file beside it"
                    ),
                });
            }
            next = Some((
                part_path.with_file_name(name),
                next_link.get("run").cloned(),
            ));
        }
    }
    Ok(contents)
}

type PartRead = (
    LogPart,
    BTreeMap<String, BTreeMap<String, String>>,
    Vec<Attachment>,
    Option<Truncation>,
);

/// One file: its chunks' places, its metadata and attachments, and where
/// it is cut, if it is.
fn read_part(path: &Path) -> Result<PartRead, LogReadError> {
    let data = std::fs::read(path).map_err(|cause| LogReadError::Read {
        path: path.to_owned(),
        cause,
    })?;
    let corrupt = |offset: usize, problem: String| LogReadError::Corrupt {
        path: path.to_owned(),
        offset: offset as u64,
        problem,
    };
    if data.len() < MAGIC.len() || &data[..MAGIC.len()] != MAGIC {
        return Err(LogReadError::NotMcap {
            path: path.to_owned(),
        });
    }
    let mut metadata = BTreeMap::new();
    let mut attachments = Vec::new();
    let mut chunks = Vec::new();
    let mut offset = MAGIC.len();
    let mut finished = false;
    while offset < data.len() {
        let Some((opcode, body_range)) = frame(&data, offset) else {
            break;
        };
        let end = body_range.1;
        match opcode {
            OP_CHUNK => chunks.push((offset, end)),
            OP_FOOTER => {
                finished =
                    data.len() >= end + MAGIC.len() && &data[end..end + MAGIC.len()] == MAGIC;
                offset = end;
                break;
            }
            OP_METADATA | OP_ATTACHMENT => {
                match mcap::read::parse_record(opcode, &data[body_range.0..end]) {
                    Ok(Record::Metadata(m)) => {
                        metadata.insert(m.name, m.metadata);
                    }
                    Ok(Record::Attachment { header, data, .. }) => attachments.push(Attachment {
                        name: header.name,
                        media_type: header.media_type,
                        data: data.into_owned(),
                    }),
                    Ok(_) => {}
                    Err(e) => return Err(corrupt(offset, e.to_string())),
                }
            }
            // Indexes, statistics, schemas and channels outside chunks:
            // what we need of them is read from inside the chunks.
            _ => {}
        }
        offset = end;
    }
    let truncation = (!finished).then(|| Truncation {
        path: path.to_owned(),
        complete_bytes: offset as u64,
        trailing_bytes: (data.len() - offset) as u64,
        unread: None,
    });
    let part = LogPart {
        path: path.to_owned(),
        data,
        chunks,
    };
    Ok((part, metadata, attachments, truncation))
}

/// The record at `offset`: its opcode and body byte range, or `None` if
/// the file ends inside it.
fn frame(data: &[u8], offset: usize) -> Option<(u8, (usize, usize))> {
    let opcode = *data.get(offset)?;
    let length = u64::from_le_bytes(data.get(offset + 1..offset + 9)?.try_into().ok()?);
    let start = offset + 9;
    let end = start.checked_add(usize::try_from(length).ok()?)?;
    (end <= data.len()).then_some((opcode, (start, end)))
}

impl LogContents {
    pub fn is_complete(&self) -> bool {
        self.truncation.is_none()
    }

    /// A metadata value, if the log has it.
    pub fn meta(&self, record: &str, key: &str) -> Option<&str> {
        self.metadata.get(record)?.get(key).map(String::as_str)
    }

    pub fn attachment(&self, name: &str) -> Option<&Attachment> {
        self.attachments.iter().find(|a| a.name == name)
    }

    /// Calls `visit` with every message on our topics, in file order.
    /// Messages on channels of other topics are skipped. `visit` may stop
    /// the walk by returning an error.
    ///
    /// Chunks are decompressed on a second thread, one chunk ahead of the
    /// walk: on two cores, replay's decoding and re-running overlap with
    /// zstd instead of waiting for it.
    pub fn for_each_message<E: From<LogReadError>>(
        &self,
        mut visit: impl FnMut(RawMessage<'_>) -> Result<(), E>,
    ) -> Result<(), E> {
        let (full_tx, full_rx) =
            std::sync::mpsc::sync_channel::<Result<(usize, u64, Vec<u8>), LogReadError>>(2);
        let (empty_tx, empty_rx) = std::sync::mpsc::channel::<Vec<u8>>();
        std::thread::scope(|scope| {
            scope.spawn(move || {
                let mut decompressor = zstd::bulk::Decompressor::new().ok();
                for (index, part) in self.parts.iter().enumerate() {
                    for &(start, end) in &part.chunks {
                        let mut buffer = empty_rx.try_recv().unwrap_or_default();
                        let chunk =
                            part.decompress_chunk(start, end, &mut buffer, decompressor.as_mut());
                        let failed = chunk.is_err();
                        if full_tx
                            .send(chunk.map(|()| (index, start as u64, buffer)))
                            .is_err()
                            || failed
                        {
                            return;
                        }
                    }
                }
            });
            // Channel id → topic index, per part; channels are declared
            // inside chunks.
            let mut channels: Vec<Option<usize>> = Vec::new();
            let mut channels_of = 0;
            for chunk in full_rx {
                let (part, start, records) = chunk?;
                if part != channels_of {
                    channels.clear();
                    channels_of = part;
                }
                let walked =
                    self.parts[part].walk_chunk((part, start), &records, &mut channels, &mut visit);
                // The buffer goes back for the next chunk; if the walk
                // stopped, dropping the receiver stops the decompressor.
                let _ = empty_tx.send(records);
                walked?;
            }
            Ok(())
        })
    }

    /// The files the log is in, first to last.
    pub fn part_paths(&self) -> impl Iterator<Item = &Path> {
        self.parts.iter().map(|p| p.path.as_path())
    }

    /// Decodes every message of one topic.
    pub fn decode_all<M: prost::Message + Default>(
        &self,
        topic: (&str, &str),
    ) -> Result<Vec<M>, LogReadError> {
        let wanted = topics::ALL
            .iter()
            .position(|t| *t == topic)
            .expect("a topic of ours");
        let mut out = Vec::new();
        self.for_each_message(|m| {
            if m.topic == wanted {
                out.push(self.decode::<M>(&m, out.len() as u64)?);
            }
            Ok::<(), LogReadError>(())
        })?;
        Ok(out)
    }

    /// Decodes one message, naming it on failure.
    pub fn decode<M: prost::Message + Default>(
        &self,
        message: &RawMessage<'_>,
        index: u64,
    ) -> Result<M, LogReadError> {
        M::decode(message.data).map_err(|e| LogReadError::Decode {
            path: self
                .parts
                .get(message.part)
                .map_or_else(|| self.path.clone(), |p| p.path.clone()),
            topic: topics::ALL[message.topic].0.to_string(),
            index,
            offset: message.chunk_offset,
            problem: e.to_string(),
        })
    }
}

impl LogPart {
    /// The records of the chunk at `start..end`, decompressed into `buffer`.
    fn decompress_chunk(
        &self,
        start: usize,
        end: usize,
        buffer: &mut Vec<u8>,
        decompressor: Option<&mut zstd::bulk::Decompressor<'static>>,
    ) -> Result<(), LogReadError> {
        let corrupt = |problem: String| LogReadError::Corrupt {
            path: self.path.clone(),
            offset: start as u64,
            problem,
        };
        let Some((_, (body_start, _))) = frame(&self.data, start) else {
            return Err(corrupt("a chunk runs past the end of the file".into()));
        };
        let (header, compressed) =
            match mcap::read::parse_record(OP_CHUNK, &self.data[body_start..end]) {
                Ok(Record::Chunk { header, data }) => (header, data),
                Ok(_) => unreachable!("the opcode was a chunk's"),
                Err(e) => return Err(corrupt(e.to_string())),
            };
        // A damaged header must not make us allocate without bound: zstd
        // expands by at most ~2^17 over its input, and our chunks are small.
        let size = usize::try_from(header.uncompressed_size)
            .ok()
            .filter(|&size| {
                size <= MAX_CHUNK_BYTES && size <= compressed.len().saturating_mul(1 << 17)
            })
            .ok_or_else(|| {
                corrupt(format!(
                    "chunk header claims {} uncompressed bytes",
                    header.uncompressed_size
                ))
            })?;
        buffer.clear();
        match header.compression.as_str() {
            "" => buffer.extend_from_slice(&compressed),
            "zstd" => {
                buffer.reserve(size);
                let written = match decompressor {
                    Some(d) => d.decompress_to_buffer(&compressed[..], buffer),
                    None => zstd::bulk::decompress_to_buffer(&compressed[..], buffer),
                }
                .map_err(|e| corrupt(format!("zstd: {e}")))?;
                if written != size {
                    return Err(corrupt(format!(
                        "zstd gave {written} bytes, the chunk header says {size}"
                    )));
                }
            }
            other => return Err(corrupt(format!("unsupported compression {other:?}"))),
        }
        // The writer stores the CRC-32 of the uncompressed records (0:
        // none): a flipped bit inside a chunk is an error, not a value.
        if header.uncompressed_crc != 0 {
            let crc = crc32fast::hash(buffer);
            if crc != header.uncompressed_crc {
                return Err(corrupt(format!(
                    "chunk CRC-32 {crc:#010x} against {:#010x} in its header",
                    header.uncompressed_crc
                )));
            }
        }
        Ok(())
    }

    /// Hands `visit` the messages of one decompressed chunk, part `part`'s
    /// at `start`.
    fn walk_chunk<E: From<LogReadError>>(
        &self,
        (part, start): (usize, u64),
        records: &[u8],
        channels: &mut Vec<Option<usize>>,
        visit: &mut impl FnMut(RawMessage<'_>) -> Result<(), E>,
    ) -> Result<(), E> {
        let corrupt = |problem: &str| LogReadError::Corrupt {
            path: self.path.clone(),
            offset: start,
            problem: problem.to_string(),
        };
        let mut at = 0;
        while at < records.len() {
            let Some((opcode, (body_start, body_end))) = frame(records, at) else {
                return Err(corrupt("a record runs past its chunk").into());
            };
            let body = &records[body_start..body_end];
            match opcode {
                OP_MESSAGE => {
                    if body.len() < 22 {
                        return Err(corrupt("short message record").into());
                    }
                    let channel = u16::from_le_bytes([body[0], body[1]]);
                    let log_time = u64::from_le_bytes(body[6..14].try_into().expect("8 bytes"));
                    if let Some(Some(topic)) = channels.get(usize::from(channel)) {
                        visit(RawMessage {
                            topic: *topic,
                            log_time,
                            data: &body[22..],
                            part,
                            chunk_offset: start,
                        })?;
                    }
                }
                OP_CHANNEL => match mcap::read::parse_record(opcode, body) {
                    Ok(Record::Channel(c)) => {
                        let topic = topics::ALL.iter().position(|(t, _)| *t == c.topic);
                        let id = usize::from(c.id);
                        if channels.len() <= id {
                            channels.resize(id + 1, None);
                        }
                        channels[id] = topic;
                    }
                    Ok(_) => {}
                    Err(e) => return Err(corrupt(&e.to_string()).into()),
                },
                _ => {}
            }
            at = body_end;
        }
        Ok(())
    }
}
