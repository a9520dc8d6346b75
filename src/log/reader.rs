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
    /// Metadata records, attachments and other top-level records that are
    /// damaged: a checksum that does not match, a record that does not
    /// parse. Found by [`read_log`]; the records are left out.
    pub damaged_records: Vec<DamagedRecord>,
    /// Bytes after a part's closing magic: (part, offset, count).
    pub after_footer: Vec<(PathBuf, u64, u64)>,
    /// What the last walk of the chunks found, when reading past damage
    /// ([`LogContents::salvaging`]).
    salvage: std::sync::Mutex<Salvage>,
    /// Damaged chunks are skipped and reported instead of ending the walk.
    salvaging: bool,
}

/// A top-level record that is damaged.
#[derive(Clone, Debug, PartialEq)]
pub struct DamagedRecord {
    pub path: PathBuf,
    pub offset: u64,
    /// What it is (`metadata run`, `attachment plan.toml`) and what is wrong.
    pub problem: String,
}

impl std::fmt::Display for DamagedRecord {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: record at byte {}: {}",
            self.path.display(),
            self.offset,
            self.problem
        )
    }
}

/// What a walk of a log's chunks found wrong, read past instead of
/// stopping at.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Salvage {
    pub damaged: Vec<DamagedChunk>,
    pub out_of_order: Vec<ChunkOutOfOrder>,
    /// Chunks of balance samples that stand out of time order in their
    /// file and were read in time order (their headers' last message
    /// times): (part, offset). Chunks of other topics may stand anywhere,
    /// as MCAP allows and the writer does.
    pub reordered: Vec<(PathBuf, u64)>,
    /// Messages on channel ids that no intact record declares: skipped.
    pub undeclared_messages: u64,
    /// Schemas in the chunks unlike this build's `tether.proto`: the log
    /// is another version's.
    pub foreign_schemas: u64,
}

/// A chunk that could not be read: its samples are lost.
#[derive(Clone, Debug, PartialEq)]
pub struct DamagedChunk {
    pub path: PathBuf,
    pub offset: u64,
    pub problem: String,
    /// The balance samples lost with it (and with any damaged chunks
    /// next to it): from the one after the last sample read before to
    /// the one before the first read after, `None` for the end when no
    /// sample follows; `None` altogether when no sample precedes or
    /// follows.
    pub lost: Option<(u64, Option<u64>)>,
}

impl std::fmt::Display for DamagedChunk {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: DAMAGED CHUNK at byte {} ({}); ",
            self.path.display(),
            self.offset,
            self.problem
        )?;
        match self.lost {
            Some((first, Some(last))) if last >= first => {
                write!(f, "samples {first}..={last} lost ({})", last - first + 1)
            }
            Some((_, Some(_))) => write!(f, "it held no sample"),
            Some((first, None)) => write!(f, "samples from {first} on lost"),
            None => write!(f, "its samples are unknown"),
        }
    }
}

/// A chunk whose samples come before those of the chunk read before it.
#[derive(Clone, Debug, PartialEq)]
pub struct ChunkOutOfOrder {
    pub path: PathBuf,
    pub offset: u64,
    pub first_sample: u64,
    pub last_sample: u64,
    /// The last sample read before it.
    pub after: u64,
}

impl std::fmt::Display for ChunkOutOfOrder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}: CHUNK OUT OF ORDER at byte {}: samples {}..={} come after sample {}",
            self.path.display(),
            self.offset,
            self.first_sample,
            self.last_sample,
            self.after
        )
    }
}

impl Salvage {
    pub fn is_clean(&self) -> bool {
        self.damaged.is_empty() && self.out_of_order.is_empty() && self.undeclared_messages == 0
    }
}

/// One file of a log.
struct LogPart {
    path: PathBuf,
    data: Vec<u8>,
    /// Byte ranges of the chunk records, in time order (their headers'
    /// last message times; file order for equal times).
    chunks: Vec<(usize, usize)>,
    /// Channel id → topic index from the channel records outside chunks
    /// (a finished file's summary): what a chunk whose own declarations
    /// are lost is read with.
    summary_channels: Vec<Option<usize>>,
}

/// A metadata value's key holding the CRC-32 of the record's other pairs
/// (see [`metadata_crc`]): MCAP gives metadata no CRC of its own.
pub const METADATA_CRC_KEY: &str = "_crc32";

/// The CRC-32 of a metadata record's name and pairs, the checksum key
/// left out, each string followed by a NUL, as 8 hex digits.
pub fn metadata_crc(name: &str, pairs: &BTreeMap<String, String>) -> String {
    let mut hasher = crc32fast::Hasher::new();
    hasher.update(name.as_bytes());
    hasher.update(&[0]);
    for (key, value) in pairs.iter().filter(|(k, _)| *k != METADATA_CRC_KEY) {
        hasher.update(key.as_bytes());
        hasher.update(&[0]);
        hasher.update(value.as_bytes());
        hasher.update(&[0]);
    }
    format!("{:08x}", hasher.finalize())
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
const OP_SCHEMA: u8 = 0x03;
const OP_ATTACHMENT: u8 = 0x09;
const OP_METADATA: u8 = 0x0C;

/// One message as stored: which of our topics (an index into
/// [`topics::ALL`]), its log time and its protobuf bytes.
pub struct RawMessage<'a> {
    pub topic: usize,
    pub log_time: u64,
    pub publish_time: u64,
    pub sequence: u32,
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
        damaged_records: Vec::new(),
        after_footer: Vec::new(),
        salvage: std::sync::Mutex::new(Salvage::default()),
        salvaging: false,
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
        let (part, mut metadata, attachments, truncation, report) = match read_part(&part_path) {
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
        contents.damaged_records.extend(report.damaged);
        contents.after_footer.extend(report.after_footer);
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
    PartReport,
);

/// What is wrong in a part outside its chunks.
#[derive(Default)]
struct PartReport {
    damaged: Vec<DamagedRecord>,
    after_footer: Option<(PathBuf, u64, u64)>,
}

/// One file: its chunks' places, its metadata and attachments, and where
/// it is cut, if it is.
fn read_part(path: &Path) -> Result<PartRead, LogReadError> {
    let data = std::fs::read(path).map_err(|cause| LogReadError::Read {
        path: path.to_owned(),
        cause,
    })?;
    if data.len() < MAGIC.len() || &data[..MAGIC.len()] != MAGIC {
        return Err(LogReadError::NotMcap {
            path: path.to_owned(),
        });
    }
    let mut metadata = BTreeMap::new();
    let mut attachments = Vec::new();
    // (last message time, offset, end) of each chunk: the last, as a
    // chunk's first can be a second old (a window's loop statistics).
    let mut chunks: Vec<(u64, usize, usize)> = Vec::new();
    let mut summary_channels: Vec<Option<usize>> = Vec::new();
    let mut report = PartReport::default();
    let mut damaged = |offset: usize, problem: String| {
        report.damaged.push(DamagedRecord {
            path: path.to_owned(),
            offset: offset as u64,
            problem,
        })
    };
    let mut offset = MAGIC.len();
    let mut finished = false;
    let mut checksummed = false;
    let mut unchecked: Vec<(usize, String)> = Vec::new();
    while offset < data.len() {
        let Some((opcode, body_range)) = frame(&data, offset) else {
            break;
        };
        let end = body_range.1;
        let body = &data[body_range.0..end];
        match opcode {
            OP_CHUNK => {
                // A chunk whose header does not parse keeps its place (the
                // time before it) and is reported when it is read.
                let time = match mcap::read::parse_record(opcode, body) {
                    Ok(Record::Chunk { header, .. }) => header.message_end_time,
                    _ => chunks.last().map_or(0, |c| c.0),
                };
                chunks.push((time, offset, end));
            }
            OP_FOOTER => {
                finished =
                    data.len() >= end + MAGIC.len() && &data[end..end + MAGIC.len()] == MAGIC;
                if finished && data.len() > end + MAGIC.len() {
                    let after = end + MAGIC.len();
                    report.after_footer =
                        Some((path.to_owned(), after as u64, (data.len() - after) as u64));
                }
                offset = end;
                break;
            }
            OP_METADATA => match mcap::read::parse_record(opcode, body) {
                Ok(Record::Metadata(mut m)) => match m.metadata.remove(METADATA_CRC_KEY) {
                    Some(stored) => {
                        checksummed = true;
                        let crc = metadata_crc(&m.name, &m.metadata);
                        if crc == stored {
                            metadata.insert(m.name, m.metadata);
                        } else {
                            damaged(
                                offset,
                                format!(
                                    "metadata {:?}: checksum {crc} against {stored:?} stored with it; left out",
                                    m.name
                                ),
                            );
                        }
                    }
                    None => {
                        unchecked.push((offset, m.name.clone()));
                        metadata.insert(m.name, m.metadata);
                    }
                },
                Ok(_) => {}
                Err(e) => damaged(
                    offset,
                    format!("metadata that does not parse ({e}); left out"),
                ),
            },
            // The mcap crate checks an attachment's own CRC-32 as it
            // parses it.
            OP_ATTACHMENT => match mcap::read::parse_record(opcode, body) {
                Ok(Record::Attachment { header, data, .. }) => attachments.push(Attachment {
                    name: header.name,
                    media_type: header.media_type,
                    data: data.into_owned(),
                }),
                Ok(_) => {}
                Err(e) => damaged(
                    offset,
                    format!("an attachment that does not read ({e}); left out"),
                ),
            },
            OP_CHANNEL => {
                if let Ok(Record::Channel(c)) = mcap::read::parse_record(opcode, body) {
                    declare(&mut summary_channels, &c);
                }
            }
            // Indexes, statistics and schemas outside chunks: what we
            // need of them is read from inside the chunks.
            _ => {}
        }
        offset = end;
    }
    // In a file whose metadata carries checksums, one without is damaged
    // (a flipped bit in the key's name).
    if checksummed {
        for (at, name) in unchecked {
            metadata.remove(&name);
            damaged(
                at,
                format!("metadata {name:?} has no checksum, unlike the rest; left out"),
            );
        }
    }
    let truncation = (!finished).then(|| Truncation {
        path: path.to_owned(),
        complete_bytes: offset as u64,
        trailing_bytes: (data.len() - offset) as u64,
        unread: None,
    });
    chunks.sort_by_key(|&(time, start, _)| (time, start));
    let part = LogPart {
        path: path.to_owned(),
        data,
        chunks: chunks
            .into_iter()
            .map(|(_, start, end)| (start, end))
            .collect(),
        summary_channels,
    };
    Ok((part, metadata, attachments, truncation, report))
}

/// A declared channel of a topic not ours.
const OTHER_TOPIC: usize = usize::MAX;

/// Records a channel's topic (an index into [`topics::ALL`], or
/// [`OTHER_TOPIC`]) under its id; `None` is an id never declared.
fn declare(channels: &mut Vec<Option<usize>>, channel: &mcap::records::Channel) {
    let topic = topics::ALL
        .iter()
        .position(|(t, _)| *t == channel.topic)
        .or(Some(OTHER_TOPIC));
    let id = usize::from(channel.id);
    if channels.len() <= id {
        channels.resize(id + 1, None);
    }
    channels[id] = topic;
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

    /// Reads past damaged chunks instead of stopping at the first: each
    /// is reported, with the samples lost, in [`LogContents::salvage`].
    /// A caller that salvages must report what it finds.
    pub fn salvaging(mut self) -> Self {
        self.salvaging = true;
        self
    }

    /// What the last walk of the chunks found: damaged chunks (only when
    /// [`salvaging`](Self::salvaging); otherwise the walk stops with an
    /// error at the first), chunks out of order, undeclared channels.
    pub fn salvage(&self) -> Salvage {
        self.salvage.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Calls `visit` with every message on our topics, in time order of
    /// chunks (file order when a file is whole). Messages on channels of
    /// other topics are skipped. `visit` may stop the walk by returning
    /// an error.
    ///
    /// Chunks are decompressed on a second thread, one chunk ahead of the
    /// walk, so that a visit's work overlaps with decompression.
    pub fn for_each_message<E: From<LogReadError>>(
        &self,
        mut visit: impl FnMut(RawMessage<'_>) -> Result<(), E>,
    ) -> Result<(), E> {
        let (found, walked) = std::thread::scope(|scope| {
            let (chunks, empties) = self.decompress_ahead(scope);
            let mut walk = ChunkWalk::new(self);
            for (part, start, chunk) in chunks {
                match walk.chunk(part, start, chunk, &mut visit) {
                    // The buffer goes back for the next chunk; if the walk
                    // stopped, dropping the receiver stops the decompressor.
                    Ok(buffer) => {
                        if let Some(buffer) = buffer {
                            let _ = empties.send(buffer);
                        }
                    }
                    Err(e) => return (walk.stopped(), Err(e)),
                }
            }
            (walk.finish(), Ok(()))
        });
        self.keep_salvage(found);
        walked
    }

    /// Calls `visit` with what `decode` makes of each message on our
    /// topics (`None`: nothing), in the order of
    /// [`for_each_message`](Self::for_each_message); `decode` gets the
    /// message and its number on its topic.
    ///
    /// A pipeline over three threads: one decompresses chunks, one walks
    /// them and decodes their messages a chunk ahead, and the caller's
    /// thread only visits. Replay re-runs the loop on that thread, so on
    /// two cores the loop is what bounds it.
    pub fn for_each_decoded<T: Send, E: From<LogReadError>>(
        &self,
        mut decode: impl FnMut(&RawMessage<'_>, u64) -> Result<Option<T>, LogReadError> + Send,
        mut visit: impl FnMut(T) -> Result<(), E>,
    ) -> Result<(), E> {
        type Batch<T> = Result<Vec<T>, LogReadError>;
        let (found, walked) = std::thread::scope(|scope| {
            let (chunks, empties) = self.decompress_ahead(scope);
            let (batch_tx, batch_rx) = std::sync::mpsc::sync_channel::<Batch<T>>(2);
            let (spent_tx, spent_rx) = std::sync::mpsc::channel::<Vec<T>>();
            let walker = scope.spawn(move || {
                let mut walk = ChunkWalk::new(self);
                let mut counts = [0u64; topics::ALL.len()];
                for (part, start, chunk) in chunks {
                    let mut batch = spent_rx.try_recv().unwrap_or_default();
                    let walked = walk.chunk(part, start, chunk, &mut |m: RawMessage<'_>| {
                        let n = counts[m.topic];
                        counts[m.topic] += 1;
                        if let Some(item) = decode(&m, n)? {
                            batch.push(item);
                        }
                        Ok::<(), LogReadError>(())
                    });
                    let (failed, sent) = match walked {
                        Ok(buffer) => {
                            if let Some(buffer) = buffer {
                                let _ = empties.send(buffer);
                            }
                            (false, batch_tx.send(Ok(batch)))
                        }
                        Err(e) => (true, batch_tx.send(Err(e))),
                    };
                    if failed || sent.is_err() {
                        return walk.stopped();
                    }
                }
                walk.finish()
            });
            let visited = (|| {
                for batch in &batch_rx {
                    let mut batch = batch.map_err(E::from)?;
                    for item in batch.drain(..) {
                        visit(item)?;
                    }
                    let _ = spent_tx.send(batch);
                }
                Ok(())
            })();
            // Stops the walker if the visit did.
            drop(batch_rx);
            let found = walker
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
            (found, visited)
        });
        self.keep_salvage(found);
        walked
    }

    /// Starts the thread that decompresses chunks one ahead of their walk:
    /// the decompressed chunks, and where to hand back their buffers.
    fn decompress_ahead<'scope>(
        &'scope self,
        scope: &'scope std::thread::Scope<'scope, '_>,
    ) -> (
        std::sync::mpsc::Receiver<Decompressed>,
        std::sync::mpsc::Sender<Vec<u8>>,
    ) {
        let (full_tx, full_rx) = std::sync::mpsc::sync_channel::<Decompressed>(2);
        let (empty_tx, empty_rx) = std::sync::mpsc::channel::<Vec<u8>>();
        let salvaging = self.salvaging;
        scope.spawn(move || {
            let mut decompressor = zstd::bulk::Decompressor::new().ok();
            for (index, part) in self.parts.iter().enumerate() {
                for &(start, end) in &part.chunks {
                    let mut buffer = empty_rx.try_recv().unwrap_or_default();
                    let chunk =
                        part.decompress_chunk(start, end, &mut buffer, decompressor.as_mut());
                    let failed = chunk.is_err();
                    if full_tx
                        .send((index, start as u64, chunk.map(|()| buffer)))
                        .is_err()
                        || (failed && !salvaging)
                    {
                        return;
                    }
                }
            }
        });
        (full_rx, empty_tx)
    }

    /// Keeps what a walk found for [`salvage`](Self::salvage).
    fn keep_salvage(&self, found: Salvage) {
        if let Ok(mut salvage) = self.salvage.lock() {
            *salvage = found;
        }
    }

    /// Every problem found so far, one line each: damaged records (found
    /// on reading), and damaged or misordered chunks (found by the last
    /// walk). Empty when there is none. A truncation and bytes after the
    /// footer are warnings, listed by [`LogContents::warnings`].
    pub fn problems(&self) -> Vec<String> {
        let salvage = self.salvage();
        let mut lines: Vec<String> = self
            .damaged_records
            .iter()
            .map(|d| format!("DAMAGED RECORD {d}"))
            .collect();
        lines.extend(salvage.damaged.iter().map(ToString::to_string));
        lines.extend(salvage.out_of_order.iter().map(ToString::to_string));
        if salvage.undeclared_messages > 0 {
            lines.push(format!(
                "{}: {} messages on channels whose declarations are damaged or missing were skipped",
                self.path.display(),
                salvage.undeclared_messages
            ));
        }
        lines
    }

    /// What the reader tolerated and the user should know: a cut file,
    /// bytes after a footer, chunks stored out of time order (read in
    /// time order).
    pub fn warnings(&self) -> Vec<String> {
        let mut lines = Vec::new();
        if let Some(t) = &self.truncation {
            lines.push(format!("TRUNCATED: {t}"));
        }
        for (path, offset, bytes) in &self.after_footer {
            lines.push(format!(
                "{}: {bytes} bytes after the footer, from byte {offset}, are not part of the MCAP file",
                path.display()
            ));
        }
        for (path, offset) in self.salvage().reordered {
            lines.push(format!(
                "{}: the chunk at byte {offset} is stored out of time order; read in time order",
                path.display()
            ));
        }
        lines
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
        M::decode(message.data).map_err(|e| self.decode_error(message, index, &e))
    }

    /// [`decode`](Self::decode) for the messages replay reads each sample,
    /// in one pass over their fields (with prost's results and errors).
    pub fn decode_flat<M: super::fast_decode::FlatMessage>(
        &self,
        message: &RawMessage<'_>,
        index: u64,
    ) -> Result<M, LogReadError> {
        super::fast_decode::decode(message.data).map_err(|e| self.decode_error(message, index, &e))
    }

    fn decode_error(
        &self,
        message: &RawMessage<'_>,
        index: u64,
        e: &prost::DecodeError,
    ) -> LogReadError {
        LogReadError::Decode {
            path: self
                .parts
                .get(message.part)
                .map_or_else(|| self.path.clone(), |p| p.path.clone()),
            topic: topics::ALL[message.topic].0.to_string(),
            index,
            offset: message.chunk_offset,
            problem: e.to_string(),
        }
    }
}

/// A chunk as the decompressing thread hands it on: its part, its offset
/// in that part, and its records.
type Decompressed = (usize, u64, Result<Vec<u8>, LogReadError>);

/// The walk over a log's decompressed chunks, in the order they are read:
/// hands out their messages and keeps what a salvage reports.
struct ChunkWalk<'a> {
    log: &'a LogContents,
    raw_topic: Option<usize>,
    // Channel id → topic index, per part; channels are declared inside
    // chunks (and in a finished file's summary).
    channels: Vec<Option<usize>>,
    channels_of: usize,
    // The last sample read, and the damaged chunks since it.
    last_sample: Option<u64>,
    pending: Vec<usize>,
    // Where each part's chunks of balance samples stand in its file, in
    // the time order they are read in.
    sample_chunk_ends: Vec<u64>,
    found: Salvage,
}

/// The sample number of a raw sample's bytes: field 1 read directly when
/// it comes first, as prost writes it, or the whole message decoded.
fn sample_number(data: &[u8]) -> Option<u64> {
    match data.split_first() {
        Some((0x08, mut rest)) => prost::encoding::decode_varint(&mut rest).ok(),
        _ => <super::schema::RawSample as prost::Message>::decode(data)
            .ok()
            .map(|raw| raw.sample),
    }
}

impl<'a> ChunkWalk<'a> {
    fn new(log: &'a LogContents) -> Self {
        Self {
            log,
            raw_topic: topics::ALL.iter().position(|t| *t == topics::RAW),
            channels: Vec::new(),
            channels_of: usize::MAX,
            last_sample: None,
            pending: Vec::new(),
            sample_chunk_ends: vec![0; log.parts.len()],
            found: Salvage::default(),
        }
    }

    /// Visits one chunk's messages; gives its buffer back when it had one.
    fn chunk<E: From<LogReadError>>(
        &mut self,
        part: usize,
        start: u64,
        chunk: Result<Vec<u8>, LogReadError>,
        visit: &mut impl FnMut(RawMessage<'_>) -> Result<(), E>,
    ) -> Result<Option<Vec<u8>>, E> {
        let log = self.log;
        if part != self.channels_of {
            self.channels.clone_from(&log.parts[part].summary_channels);
            self.channels_of = part;
        }
        let records = match chunk.and_then(|records| {
            log.parts[part]
                .check_chunk(start, &records)
                .map(|()| records)
        }) {
            Ok(records) => records,
            Err(e) if log.salvaging => {
                let problem = match e {
                    LogReadError::Corrupt { problem, .. } => problem,
                    other => other.to_string(),
                };
                self.pending.push(self.found.damaged.len());
                self.found.damaged.push(DamagedChunk {
                    path: log.parts[part].path.clone(),
                    offset: start,
                    problem,
                    lost: None,
                });
                return Ok(None);
            }
            Err(e) => return Err(E::from(e)),
        };
        let mut samples: Option<(u64, u64)> = None;
        let raw_topic = self.raw_topic;
        let walked = log.parts[part].walk_chunk(
            (part, start),
            &records,
            &mut self.channels,
            (
                &mut self.found.undeclared_messages,
                &mut self.found.foreign_schemas,
            ),
            &mut |m: RawMessage<'_>| {
                if Some(m.topic) == raw_topic
                    && let Some(sample) = sample_number(m.data)
                {
                    samples = Some(samples.map_or((sample, sample), |(first, _)| (first, sample)));
                }
                visit(m)
            },
        );
        // What the chunk's samples say is kept even when the visit stopped
        // the walk in it.
        if let Some((first, last)) = samples {
            self.samples_seen(part, start, first, last);
        }
        walked.map(|()| Some(records))
    }

    fn samples_seen(&mut self, part: usize, start: u64, first: u64, last: u64) {
        let path = &self.log.parts[part].path;
        // The writer interleaves chunks of other topics (a window's loop
        // statistics) in its own order; the samples' chunks it writes in
        // time order, so one found earlier in the file than one read
        // before it was moved there.
        if start < self.sample_chunk_ends[part] {
            self.found.reordered.push((path.clone(), start));
        }
        self.sample_chunk_ends[part] = self.sample_chunk_ends[part].max(start);
        let after = self.last_sample.map_or(0, |l| l + 1);
        for &i in &self.pending {
            self.found.damaged[i].lost = Some((after, Some(first.saturating_sub(1))));
        }
        self.pending.clear();
        if let Some(previous) = self.last_sample
            && first <= previous
        {
            self.found.out_of_order.push(ChunkOutOfOrder {
                path: path.clone(),
                offset: start,
                first_sample: first,
                last_sample: last,
                after: previous,
            });
        }
        self.last_sample = Some(self.last_sample.map_or(last, |l| l.max(last)));
    }

    /// What a walk stopped before the last chunk found: damaged chunks
    /// after its last sample keep no range of samples lost.
    fn stopped(self) -> Salvage {
        self.found
    }

    /// What the walk found, once every chunk was read.
    fn finish(mut self) -> Salvage {
        for &i in &self.pending {
            self.found.damaged[i].lost = self.last_sample.map(|l| (l + 1, None));
        }
        self.found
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
            "lz4" => {
                buffer.reserve(size);
                // The chunk's CRC-32, checked below, covers what the
                // frame's own checksum would; without one, liblz4 checks it.
                let written = if header.uncompressed_crc != 0 {
                    super::lz4_frame::decode_unchecked(&compressed, buffer, size)
                        .map(|()| buffer.len())
                        .map_err(|e| corrupt(e.to_string()))?
                } else {
                    lz4::Decoder::new(&compressed[..])
                        .and_then(|decoder| {
                            // One byte past the header's size, to find a
                            // chunk that holds more than it claims.
                            std::io::Read::read_to_end(
                                &mut std::io::Read::take(decoder, size as u64 + 1),
                                buffer,
                            )
                        })
                        .map_err(|e| corrupt(format!("lz4: {e}")))?
                };
                if written != size {
                    return Err(corrupt(format!(
                        "lz4 gave {written} bytes, the chunk header says {size}"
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

    /// Checks that one decompressed chunk's records are whole, before any
    /// of its messages is handed out.
    fn check_chunk(&self, start: u64, records: &[u8]) -> Result<(), LogReadError> {
        let mut at = 0;
        while at < records.len() {
            let Some((opcode, (body_start, body_end))) = frame(records, at) else {
                return Err(LogReadError::Corrupt {
                    path: self.path.clone(),
                    offset: start,
                    problem: "a record runs past its chunk".into(),
                });
            };
            if opcode == OP_MESSAGE && body_end - body_start < 22 {
                return Err(LogReadError::Corrupt {
                    path: self.path.clone(),
                    offset: start,
                    problem: "short message record".into(),
                });
            }
            at = body_end;
        }
        Ok(())
    }

    /// Hands `visit` the messages of one decompressed chunk, part `part`'s
    /// at `start`, checked by [`LogPart::check_chunk`]; counts messages on
    /// undeclared channels in `undeclared`.
    fn walk_chunk<E: From<LogReadError>>(
        &self,
        (part, start): (usize, u64),
        records: &[u8],
        channels: &mut Vec<Option<usize>>,
        (undeclared, foreign_schemas): (&mut u64, &mut u64),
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
                    let sequence = u32::from_le_bytes(body[2..6].try_into().expect("4 bytes"));
                    let log_time = u64::from_le_bytes(body[6..14].try_into().expect("8 bytes"));
                    let publish_time =
                        u64::from_le_bytes(body[14..22].try_into().expect("8 bytes"));
                    match channels.get(usize::from(channel)).copied().flatten() {
                        Some(OTHER_TOPIC) => {}
                        Some(topic) => visit(RawMessage {
                            topic,
                            log_time,
                            publish_time,
                            sequence,
                            data: &body[22..],
                            part,
                            chunk_offset: start,
                        })?,
                        None => *undeclared += 1,
                    }
                }
                OP_CHANNEL => match mcap::read::parse_record(opcode, body) {
                    Ok(Record::Channel(c)) => declare(channels, &c),
                    Ok(_) => {}
                    Err(e) => return Err(corrupt(&e.to_string()).into()),
                },
                OP_SCHEMA => {
                    if let Ok(Record::Schema { data, .. }) = mcap::read::parse_record(opcode, body)
                        && *data != *super::FILE_DESCRIPTOR_SET
                    {
                        *foreign_schemas += 1;
                    }
                }
                _ => {}
            }
            at = body_end;
        }
        Ok(())
    }
}
