//! ROS2 bags: a folder with `metadata.yaml` (versions 1–9) and one or more storage files
//! (sqlite3 `.db3` or `.mcap`, split as `_0`, `_1`, …), optionally zstd-compressed per file or
//! per message. Split files are merged into one log-time ordered stream.

use std::cmp::Reverse;
use std::collections::{BTreeMap, BinaryHeap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

use serde::Deserialize;

use crate::error::io_error;
use crate::mcap_reader::McapLog;
use crate::{
    Channel, FileSource, LogDetails, LogError, LogFormat, Message, MessageStream, MetadataInfo,
    OpenOptions, SchemaText,
};

#[derive(Debug, Deserialize)]
struct MetadataFile {
    rosbag2_bagfile_information: BagInfo,
}

#[derive(Debug, Deserialize)]
struct BagInfo {
    version: Option<u32>,
    storage_identifier: Option<String>,
    #[serde(default)]
    relative_file_paths: Vec<String>,
    #[serde(default)]
    topics_with_message_count: Vec<TopicWithCount>,
    compression_format: Option<String>,
    compression_mode: Option<String>,
    ros_distro: Option<String>,
    custom_data: Option<BTreeMap<String, String>>,
}

#[derive(Debug, Deserialize)]
struct TopicWithCount {
    topic_metadata: TopicMetadata,
}

#[derive(Debug, Deserialize)]
struct TopicMetadata {
    name: String,
    #[serde(rename = "type")]
    message_type: String,
    serialization_format: Option<String>,
}

/// The newest `metadata.yaml` version whose layout we know.
const NEWEST_METADATA_VERSION: u32 = 9;

/// Whether `path` is a storage file listed by the `metadata.yaml` next to it.
pub(crate) fn is_storage_file_of_bag(path: &Path) -> bool {
    let Some(folder) = path.parent() else {
        return false;
    };
    let Ok(text) = std::fs::read_to_string(folder.join("metadata.yaml")) else {
        return false;
    };
    let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
        return false;
    };
    serde_yaml::from_str::<MetadataFile>(&text).is_ok_and(|m| {
        m.rosbag2_bagfile_information
            .relative_file_paths
            .iter()
            .any(|p| Path::new(p).file_name().and_then(|n| n.to_str()) == Some(name))
    })
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Compression {
    None,
    /// Each message payload is a zstd frame.
    PerMessage,
    /// Each storage file is a zstd stream (`x.db3.zstd`), decompressed to a temporary file.
    PerFile,
}

/// A decompressed copy of a per-file compressed storage file, removed when the bag is dropped.
struct TempFile(PathBuf);

impl Drop for TempFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

enum Storage {
    Sqlite {
        path: PathBuf,
        /// topic id in this file → the bag's channel
        topics: HashMap<i64, Arc<Channel>>,
        start_ns: u64,
    },
    Mcap {
        log: Box<McapLog>,
        start_ns: u64,
    },
}

impl Storage {
    fn start_ns(&self) -> u64 {
        match self {
            Storage::Sqlite { start_ns, .. } | Storage::Mcap { start_ns, .. } => *start_ns,
        }
    }
}

/// An opened ROS2 bag (or a single `.db3` file).
pub(crate) struct Ros2Bag {
    metadata_path: Option<PathBuf>,
    format: LogFormat,
    storage: Vec<Storage>,
    /// The bag's channels, one per topic, by topic name.
    channels: BTreeMap<String, Arc<Channel>>,
    compression: Compression,
    details: LogDetails,
    _temp_files: Vec<TempFile>,
}

impl Ros2Bag {
    pub(crate) fn open_folder(folder: &Path, options: &OpenOptions) -> Result<Self, LogError> {
        let metadata_path = folder.join("metadata.yaml");
        if !metadata_path.is_file() {
            return Err(LogError::UnknownFormat {
                path: folder.to_path_buf(),
                reason: "a folder without metadata.yaml".into(),
            });
        }
        let info = read_metadata(&metadata_path)?;
        let bag_error = |message: String| LogError::Bag {
            path: metadata_path.clone(),
            message,
        };
        if let Some(version) = info.version {
            if version == 0 || version > NEWEST_METADATA_VERSION {
                return Err(bag_error(format!(
                    "metadata version {version} is not one of the versions 1–{NEWEST_METADATA_VERSION} this reader knows"
                )));
            }
        }
        if info.relative_file_paths.is_empty() {
            return Err(bag_error(
                "relative_file_paths lists no storage files".into(),
            ));
        }
        let compression = compression_of(&info).map_err(bag_error)?;
        let mut files = Vec::new();
        for relative in &info.relative_file_paths {
            let candidate = folder.join(relative);
            // Old bags list files without their extension.
            let path = [
                candidate.clone(),
                candidate.with_extension("db3"),
                candidate.with_extension("mcap"),
            ]
            .into_iter()
            .find(|p| p.is_file())
            .ok_or_else(|| {
                bag_error(format!(
                    "storage file {relative} listed in metadata.yaml does not exist"
                ))
            })?;
            files.push(path);
        }
        let mut bag = Ros2Bag {
            metadata_path: Some(metadata_path.clone()),
            format: LogFormat::Ros2Sqlite3,
            storage: Vec::new(),
            channels: BTreeMap::new(),
            compression,
            details: LogDetails {
                files: files.clone(),
                profile: info.ros_distro.clone(),
                ..LogDetails::default()
            },
            _temp_files: Vec::new(),
        };
        if let Some(custom) = &info.custom_data {
            bag.details.metadata.push(MetadataInfo {
                name: "custom_data".into(),
                entries: custom.clone(),
            });
        }
        // Topics named by metadata.yaml come first, so topics without messages are listed too.
        let declared: Vec<(String, String, String)> = info
            .topics_with_message_count
            .iter()
            .map(|t| {
                (
                    t.topic_metadata.name.clone(),
                    t.topic_metadata.message_type.clone(),
                    t.topic_metadata
                        .serialization_format
                        .clone()
                        .unwrap_or_else(|| "cdr".into()),
                )
            })
            .collect();
        let mut is_mcap = info.storage_identifier.as_deref() == Some("mcap");
        for path in files {
            let readable = if compression == Compression::PerFile {
                let temp = decompress_to_temp(&path)?;
                let p = temp.0.clone();
                bag._temp_files.push(temp);
                p
            } else {
                path.clone()
            };
            let storage = bag.open_storage(&path, &readable, options)?;
            if matches!(storage, Storage::Mcap { .. }) {
                is_mcap = true;
            }
            bag.storage.push(storage);
        }
        for (name, message_type, encoding) in declared {
            bag.channel_for(&name, &message_type, &encoding, None);
        }
        bag.format = if is_mcap {
            LogFormat::Ros2Mcap
        } else {
            LogFormat::Ros2Sqlite3
        };
        bag.finish_details();
        Ok(bag)
    }

    pub(crate) fn open_db3(path: &Path, options: &OpenOptions) -> Result<Self, LogError> {
        // A .db3 file opened on its own still honours per-message compression recorded in the
        // metadata.yaml beside it.
        let sibling = path.parent().map(|p| p.join("metadata.yaml"));
        let compression = match sibling.filter(|p| p.is_file()) {
            Some(meta) => {
                compression_of(&read_metadata(&meta)?).map_err(|message| LogError::Bag {
                    path: meta.clone(),
                    message,
                })?
            }
            None => Compression::None,
        };
        let mut bag = Ros2Bag {
            metadata_path: None,
            format: LogFormat::Ros2Sqlite3,
            storage: Vec::new(),
            channels: BTreeMap::new(),
            compression: if compression == Compression::PerFile {
                Compression::None
            } else {
                compression
            },
            details: LogDetails {
                files: vec![path.to_path_buf()],
                ..LogDetails::default()
            },
            _temp_files: Vec::new(),
        };
        let storage = bag.open_storage(path, path, options)?;
        bag.storage.push(storage);
        bag.finish_details();
        Ok(bag)
    }

    fn finish_details(&mut self) {
        self.details.indexed = true;
        self.details.compression.insert(
            match self.compression {
                Compression::None => "none".to_string(),
                Compression::PerMessage => "zstd (per message)".to_string(),
                Compression::PerFile => "zstd (per file)".to_string(),
            },
            self.storage.len() as u64,
        );
        for storage in &self.storage {
            if let Storage::Mcap { log, .. } = storage {
                let d = log.details();
                self.details.chunk_count += d.chunk_count;
                for (k, v) in d.compression {
                    if self.compression == Compression::None {
                        *self
                            .details
                            .compression
                            .entry(format!("mcap chunks: {k}"))
                            .or_default() += v;
                    }
                }
                self.details.indexed &= d.indexed;
                if self.details.index_problem.is_none() {
                    self.details.index_problem = d.index_problem;
                }
                self.details.attachments.extend(d.attachments);
                self.details.metadata.extend(d.metadata);
            }
        }
    }

    /// The bag-wide channel of a topic, created on first sight.
    fn channel_for(
        &mut self,
        topic: &str,
        message_type: &str,
        encoding: &str,
        schema: Option<Arc<SchemaText>>,
    ) -> Arc<Channel> {
        if let Some(existing) = self.channels.get_mut(topic) {
            if existing.schema.is_none() && schema.is_some() {
                let mut upgraded = (**existing).clone();
                upgraded.schema = schema;
                *existing = Arc::new(upgraded);
            }
            return existing.clone();
        }
        let channel = Arc::new(Channel {
            id: self.channels.len() as u64 + 1,
            topic: topic.to_string(),
            message_type: message_type.to_string(),
            message_encoding: encoding.to_string(),
            schema,
            metadata: BTreeMap::new(),
        });
        self.channels.insert(topic.to_string(), channel.clone());
        channel
    }

    fn open_storage(
        &mut self,
        listed: &Path,
        readable: &Path,
        options: &OpenOptions,
    ) -> Result<Storage, LogError> {
        let source = FileSource::open(readable).map_err(io_error(listed))?;
        let mut magic = [0u8; 16];
        if crate::ByteSource::len(&source) >= 16 {
            crate::ByteSource::read_exact_at(&source, &mut magic, 0).map_err(io_error(listed))?;
        }
        if magic.starts_with(crate::mcap_reader::MAGIC) {
            let log = McapLog::open(listed, Arc::new(source), options)?;
            let start_ns = log.earliest_start_ns();
            for channel in log.channels() {
                self.channel_for(
                    &channel.topic,
                    &channel.message_type,
                    &channel.message_encoding,
                    channel.schema.clone(),
                );
            }
            return Ok(Storage::Mcap {
                log: Box::new(log),
                start_ns,
            });
        }
        if !magic.starts_with(b"SQLite format 3\0") {
            return Err(LogError::UnknownFormat {
                path: listed.to_path_buf(),
                reason: "a storage file that is neither SQLite nor MCAP".into(),
            });
        }
        let sql_error = |source| LogError::Sqlite {
            path: listed.to_path_buf(),
            cause: source,
        };
        let conn = open_sqlite(readable).map_err(sql_error)?;
        if self.details.profile.is_none() {
            if let Ok(distro) = conn.query_row("SELECT ros_distro FROM schema", [], |r| {
                r.get::<_, String>(0)
            }) {
                self.details.profile = Some(distro);
            }
        }
        let definitions = read_definitions(&conn).map_err(sql_error)?;
        let mut topics = HashMap::new();
        {
            let mut stmt = conn
                .prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id")
                .map_err(sql_error)?;
            let rows = stmt
                .query_map([], |r| {
                    Ok((
                        r.get::<_, i64>(0)?,
                        r.get::<_, String>(1)?,
                        r.get::<_, String>(2)?,
                        r.get::<_, String>(3)?,
                    ))
                })
                .map_err(sql_error)?;
            for row in rows {
                let (id, name, message_type, encoding) = row.map_err(sql_error)?;
                let schema = definitions.get(&message_type).cloned();
                let channel = self.channel_for(&name, &message_type, &encoding, schema);
                topics.insert(id, channel);
            }
        }
        let start_ns: Option<i64> = conn
            .query_row("SELECT MIN(timestamp) FROM messages", [], |r| r.get(0))
            .map_err(sql_error)?;
        Ok(Storage::Sqlite {
            path: readable.to_path_buf(),
            topics,
            start_ns: start_ns.map_or(0, |t| u64::try_from(t).unwrap_or(0)),
        })
    }

    pub(crate) fn format(&self) -> LogFormat {
        self.format
    }

    pub(crate) fn channels(&self) -> Vec<Arc<Channel>> {
        let mut channels: Vec<_> = self.channels.values().cloned().collect();
        channels.sort_by_key(|c| c.id);
        channels
    }

    pub(crate) fn details(&self) -> LogDetails {
        self.details.clone()
    }

    pub(crate) fn messages(
        &self,
        topics: Option<&HashSet<String>>,
    ) -> Result<MessageStream<'_>, LogError> {
        let mut order: Vec<usize> = (0..self.storage.len()).collect();
        order.sort_by_key(|&i| (self.storage[i].start_ns(), i));
        let merge = FileMerge {
            bag: self,
            order,
            next_file: 0,
            streams: Vec::new(),
            heap: BinaryHeap::new(),
            topics: topics.cloned(),
            pending: None,
            failed: false,
        };
        Ok(Box::new(merge))
    }

    fn open_stream<'a>(
        &'a self,
        index: usize,
        topics: Option<&HashSet<String>>,
    ) -> Result<MessageStream<'a>, LogError> {
        let compression = self.compression;
        let stream: MessageStream<'a> = match &self.storage[index] {
            Storage::Sqlite {
                path,
                topics: topic_map,
                ..
            } => Box::new(sqlite_stream(path.clone(), topic_map.clone(), topics)?),
            Storage::Mcap { log, .. } => {
                let channels = self.channels.clone();
                Box::new(log.messages(topics)?.map(move |m| {
                    m.map(|mut m| {
                        if let Some(c) = channels.get(&m.channel.topic) {
                            m.channel = c.clone();
                        }
                        m
                    })
                }))
            }
        };
        if compression != Compression::PerMessage {
            return Ok(stream);
        }
        let path = self
            .metadata_path
            .clone()
            .unwrap_or_else(|| self.details.files[0].clone());
        Ok(Box::new(stream.map(move |m| {
            let mut m = m?;
            let decompressed =
                zstd::stream::decode_all(&m.data[..]).map_err(|e| LogError::Decompress {
                    path: path.clone(),
                    what: format!("message on {} at {} ns", m.channel.topic, m.log_time_ns),
                    message: e.to_string(),
                })?;
            m.data = decompressed.into();
            Ok(m)
        })))
    }
}

fn read_metadata(path: &Path) -> Result<BagInfo, LogError> {
    let text = std::fs::read_to_string(path).map_err(io_error(path))?;
    serde_yaml::from_str::<MetadataFile>(&text)
        .map(|m| m.rosbag2_bagfile_information)
        .map_err(|e| LogError::Bag {
            path: path.to_path_buf(),
            message: format!("not a rosbag2 metadata.yaml: {e}"),
        })
}

fn compression_of(info: &BagInfo) -> Result<Compression, String> {
    let format = info.compression_format.as_deref().unwrap_or("");
    let mode = info
        .compression_mode
        .as_deref()
        .unwrap_or("")
        .to_ascii_uppercase();
    match (format, mode.as_str()) {
        ("", _) | (_, "" | "NONE") => Ok(Compression::None),
        ("zstd", "MESSAGE") => Ok(Compression::PerMessage),
        ("zstd", "FILE") => Ok(Compression::PerFile),
        (format, mode) => Err(format!("compression {format:?} in mode {mode:?} is not supported (zstd per file or per message is)")),
    }
}

fn decompress_to_temp(path: &Path) -> Result<TempFile, LogError> {
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = path
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("storage");
    let temp =
        TempFile(std::env::temp_dir().join(format!("quovla-{}-{n}-{name}", std::process::id())));
    let input = std::fs::File::open(path).map_err(io_error(path))?;
    let mut output = std::fs::File::create(&temp.0).map_err(io_error(&temp.0))?;
    zstd::stream::copy_decode(std::io::BufReader::new(input), &mut output).map_err(|e| {
        LogError::Decompress {
            path: path.to_path_buf(),
            what: "zstd-compressed storage file".into(),
            message: e.to_string(),
        }
    })?;
    Ok(temp)
}

/// Opens a `.db3` read-only and immutable: SQLite then neither takes locks nor writes `-shm`
/// or `-wal` files beside a WAL-mode database (the bag folder may be read-only, or in use).
fn open_sqlite(path: &Path) -> rusqlite::Result<rusqlite::Connection> {
    use rusqlite::OpenFlags;
    let mut uri = String::from("file:");
    for byte in path.to_string_lossy().bytes() {
        match byte {
            b'a'..=b'z' | b'A'..=b'Z' | b'0'..=b'9' | b'/' | b'-' | b'_' | b'.' | b'~' => {
                uri.push(byte as char)
            }
            other => uri.push_str(&format!("%{other:02X}")),
        }
    }
    uri.push_str("?immutable=1");
    rusqlite::Connection::open_with_flags(
        uri,
        OpenFlags::SQLITE_OPEN_READ_ONLY
            | OpenFlags::SQLITE_OPEN_URI
            | OpenFlags::SQLITE_OPEN_NO_MUTEX,
    )
}

/// The `message_definitions` table of Iron and later; absent in Foxy–Humble bags.
fn read_definitions(
    conn: &rusqlite::Connection,
) -> rusqlite::Result<HashMap<String, Arc<SchemaText>>> {
    let mut definitions = HashMap::new();
    let exists: bool = conn.query_row(
        "SELECT EXISTS(SELECT 1 FROM sqlite_master WHERE type = 'table' AND name = 'message_definitions')",
        [],
        |r| r.get(0),
    )?;
    if !exists {
        return Ok(definitions);
    }
    let mut stmt = conn.prepare(
        "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions",
    )?;
    let rows = stmt.query_map([], |r| {
        Ok((
            r.get::<_, String>(0)?,
            r.get::<_, String>(1)?,
            r.get::<_, String>(2)?,
        ))
    })?;
    for row in rows {
        let (name, encoding, text) = row?;
        // rosbag2 writes encoding "unknown" when it had no definition; an empty text with a
        // real encoding is a real empty message (std_msgs/msg/Empty).
        if encoding.is_empty() || encoding == "unknown" {
            continue;
        }
        definitions.insert(
            name.clone(),
            Arc::new(SchemaText {
                name,
                encoding,
                text,
            }),
        );
    }
    Ok(definitions)
}

/// Messages of one `.db3` in timestamp order, read by a thread that owns the connection and
/// hands rows over a bounded channel (so memory stays bounded and SQLite runs ahead).
fn sqlite_stream(
    path: PathBuf,
    topics: HashMap<i64, Arc<Channel>>,
    wanted: Option<&HashSet<String>>,
) -> Result<impl Iterator<Item = Result<Message, LogError>> + Send, LogError> {
    let ids: Option<Vec<i64>> = wanted.map(|w| {
        topics
            .iter()
            .filter(|(_, c)| w.contains(&c.topic))
            .map(|(id, _)| *id)
            .collect()
    });
    // Batches, not single messages, cross the channel: a send per message costs more than
    // SQLite's own work per row.
    let (sender, receiver) = sync_channel::<Result<Vec<Message>, LogError>>(4);
    let thread_path = path.clone();
    std::thread::Builder::new()
        .name("quovla-sqlite".into())
        .spawn(move || {
            let sql_error = |source| LogError::Sqlite {
                path: thread_path.clone(),
                cause: source,
            };
            // Messages read but not yet sent; on an error they go out before it.
            let mut batch: Vec<Message> = Vec::with_capacity(BATCH_MESSAGES);
            let run =
                |batch: &mut Vec<Message>| -> Result<(), LogError> {
                    let conn = open_sqlite(&thread_path).map_err(sql_error)?;
                    // Reading through a memory map saves a copy per page; the file is
                    // immutable for us, so this is safe.
                    let _ = conn.execute_batch("PRAGMA mmap_size = 1073741824;");
                    let mut batch_bytes = 0usize;
                    let mut sql = String::from("SELECT topic_id, timestamp, data FROM messages");
                    if let Some(ids) = &ids {
                        let list: Vec<String> = ids.iter().map(|i| i.to_string()).collect();
                        sql.push_str(&format!(" WHERE topic_id IN ({})", list.join(",")));
                    }
                    sql.push_str(" ORDER BY timestamp, id");
                    let mut stmt = conn.prepare(&sql).map_err(sql_error)?;
                    let mut rows = stmt.query([]).map_err(sql_error)?;
                    while let Some(row) = rows.next().map_err(sql_error)? {
                        let topic_id: i64 = row.get(0).map_err(sql_error)?;
                        let timestamp: i64 = row.get(1).map_err(sql_error)?;
                        let channel = topics.get(&topic_id).cloned().ok_or_else(|| {
                            LogError::UnknownChannel {
                                path: thread_path.clone(),
                                channel: topic_id as u64,
                                location: format!("timestamp {timestamp}"),
                            }
                        })?;
                        let time = u64::try_from(timestamp).map_err(|_| LogError::Bag {
                            path: thread_path.clone(),
                            message: format!(
                                "message on {} has a negative timestamp {timestamp}",
                                channel.topic
                            ),
                        })?;
                        let data = match row.get_ref(2).map_err(sql_error)? {
                            rusqlite::types::ValueRef::Blob(b) => bytes::Bytes::copy_from_slice(b),
                            rusqlite::types::ValueRef::Text(t) => bytes::Bytes::copy_from_slice(t),
                            _ => bytes::Bytes::new(),
                        };
                        let message = Message {
                            channel,
                            log_time_ns: time,
                            publish_time_ns: time,
                            data,
                        };
                        batch_bytes += message.data.len();
                        batch.push(message);
                        if batch.len() >= BATCH_MESSAGES || batch_bytes >= BATCH_BYTES {
                            let full = std::mem::replace(batch, Vec::with_capacity(BATCH_MESSAGES));
                            batch_bytes = 0;
                            if sender.send(Ok(full)).is_err() {
                                return Ok(()); // the reader stopped listening
                            }
                        }
                    }
                    Ok(())
                };
            let result = run(&mut batch);
            if !batch.is_empty() && sender.send(Ok(batch)).is_err() {
                return;
            }
            if let Err(e) = result {
                let _ = sender.send(Err(e));
            }
        })
        .map_err(io_error(&path))?;
    Ok(ReceiverIter {
        receiver,
        current: Vec::new().into_iter(),
    })
}

/// Messages per batch handed from the SQLite thread, and the bytes at which a batch is sent
/// early (image topics), bounding what is in flight to a few batches.
const BATCH_MESSAGES: usize = 512;
const BATCH_BYTES: usize = 16 << 20;

struct ReceiverIter {
    receiver: Receiver<Result<Vec<Message>, LogError>>,
    current: std::vec::IntoIter<Message>,
}

impl Iterator for ReceiverIter {
    type Item = Result<Message, LogError>;
    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(message) = self.current.next() {
                return Some(Ok(message));
            }
            match self.receiver.recv().ok()? {
                Ok(batch) => self.current = batch.into_iter(),
                Err(e) => return Some(Err(e)),
            }
        }
    }
}

/// Merges the time-ordered streams of split files; a file is opened only once the output has
/// reached its start time.
struct FileMerge<'a> {
    bag: &'a Ros2Bag,
    order: Vec<usize>,
    next_file: usize,
    streams: Vec<(MessageStream<'a>, Option<Message>)>,
    heap: BinaryHeap<Reverse<(u64, usize)>>,
    topics: Option<HashSet<String>>,
    pending: Option<LogError>,
    failed: bool,
}

impl FileMerge<'_> {
    fn advance(&mut self, slot: usize) -> Result<(), LogError> {
        let (stream, head) = &mut self.streams[slot];
        *head = stream.next().transpose()?;
        if let Some(m) = head {
            self.heap.push(Reverse((m.log_time_ns, slot)));
        }
        Ok(())
    }
}

impl Iterator for FileMerge<'_> {
    type Item = Result<Message, LogError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        if let Some(e) = self.pending.take() {
            self.failed = true;
            return Some(Err(e));
        }
        while self.next_file < self.order.len() {
            let index = self.order[self.next_file];
            let due = match self.heap.peek() {
                None => true,
                Some(Reverse((t, _))) => self.bag.storage[index].start_ns() <= *t,
            };
            if !due {
                break;
            }
            self.next_file += 1;
            let opened = self.bag.open_stream(index, self.topics.as_ref());
            let result = opened.and_then(|stream| {
                self.streams.push((stream, None));
                self.advance(self.streams.len() - 1)
            });
            if let Err(e) = result {
                self.failed = true;
                return Some(Err(e));
            }
        }
        let Reverse((_, slot)) = self.heap.pop()?;
        let message = self.streams[slot].1.take()?;
        if let Err(e) = self.advance(slot) {
            // Deliver this message now and the damage after it.
            self.pending = Some(e);
        }
        Some(Ok(message))
    }
}
