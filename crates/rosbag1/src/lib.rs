//! Reader for ROS1 bag files, format version 2.0 (`#ROSBAG V2.0`).
//!
//! This crate exists so quovla can list and replay recordings made with ROS1
//! `rosbag record` without ROS installed: it reads the connections (topic,
//! message type, md5sum, message definition, publisher, latching), the chunk
//! index and message counts, and yields the raw serialized messages in
//! log-time order. Decoding the message bytes is left to other crates.
//!
//! ```no_run
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let mut bag = quovla_rosbag1::Bag::open(std::fs::File::open("run.bag")?)?;
//! println!("{} messages ({})", bag.message_count(), bag.open_mode());
//! for message in bag.messages() {
//!     let message = message?;
//!     println!("{} {} {} bytes", message.time_ns, message.connection, message.data.len());
//! }
//! # Ok(())
//! # }
//! ```
//!
//! # Format
//!
//! After the magic line, a bag is a sequence of records: `header_len: u32`,
//! the header (fields `field_len: u32` + `name=value`, one of them `op`),
//! `data_len: u32`, the data. All integers are little-endian; times are
//! `u32` seconds + `u32` nanoseconds, returned here as `u64` nanoseconds.
//! The bag header record (op 0x03) points at the index section at the end of
//! the file, which holds the connection records (0x07) and one chunk info
//! record (0x06) per chunk. Chunks (0x05) hold, possibly compressed,
//! connection and message data records (0x02); each chunk is followed by
//! index data records (0x04) listing its messages' times.
//!
//! # Damaged bags
//!
//! A bag whose recorder was killed has `index_pos` 0 and no index section;
//! a copied bag may be cut anywhere. Then [`Bag::open`] scans the records
//! from the start instead ([`OpenMode`] says which way the bag was opened)
//! and stops at the first damage, which [`Bag::damage`] reports and the
//! message iterator yields after the messages that could be read. Input is
//! never trusted: every length is checked against what is left of the file
//! and against [`Limits`] before anything is allocated for it, so hostile
//! files give errors, not panics, hangs or huge allocations.
//!
//! # Cost
//!
//! Opening an indexed bag reads the bag header and the index section (one
//! read). Opening by scan walks the top-level records without reading chunk
//! data, except for chunks without index data records and chunks that
//! introduce connections the walk has not seen (in a bag never indexed,
//! connection records live only inside chunks): those are decompressed once
//! at open, and again when their messages are read. Reading messages reads
//! each chunk's data with one read and decompresses it into one buffer; the
//! messages are slices of that buffer.

mod chunk;
mod error;
mod messages;
mod record;
mod source;

use std::collections::BTreeMap;
use std::fmt;
use std::io::{Read, Seek};

pub use chunk::Compression;
pub use error::{At, Error, Op};
pub use messages::{Messages, RawMessage};

use chunk::{parse_chunk, ChunkHeader};
use record::{le_time, le_u32, Base, Fields, Header, Record, Records};
use source::{FileRecord, Source};

/// The magic line every v2.0 bag starts with.
const MAGIC: &[u8] = b"#ROSBAG V2.0\n";
/// What every ROS bag, whatever its version, starts with.
const MAGIC_PREFIX: &[u8] = b"#ROSBAG V";
/// Bytes one entry of an index data record takes: time (8) + offset (4).
const INDEX_ENTRY_LEN: u64 = 12;

/// Bounds on what the reader accepts, so hostile or damaged files cannot make
/// it allocate unbounded memory. Lengths are additionally always checked
/// against the bytes actually left in the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Limits {
    /// Longest record header (the `name=value` fields), in bytes. Default
    /// 1 MiB; headers written by ROS are a few dozen bytes (the connection
    /// header with the message definition is record *data*, not header).
    pub max_header_len: u32,
    /// Longest data of a record outside a chunk (connection, index data,
    /// chunk info records), in bytes. Default 256 MiB: an index data record
    /// takes 12 bytes per message, so this allows 22 million messages in one
    /// chunk on one connection.
    pub max_record_data: u64,
    /// Largest chunk, compressed or uncompressed, in bytes. Default
    /// 4 GiB - 1, the most the `u32` `size` field can declare. Lower it to
    /// bound the memory a single chunk may take.
    pub max_chunk_size: u64,
    /// Largest index section, read in one piece at open. Default 1 GiB.
    pub max_index_section: u64,
    /// Most bytes reserved up front for a chunk's decompressed data: the
    /// declared size is only a hint until the data proves that large.
    /// Default 64 MiB.
    pub max_prealloc: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_header_len: 1 << 20,
            max_record_data: 256 << 20,
            max_chunk_size: u64::from(u32::MAX),
            max_index_section: 1 << 30,
            max_prealloc: 64 << 20,
        }
    }
}

/// One connection: a publisher on a topic. One topic can have several
/// connections (several publishers, or a publisher that reconnected).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Connection {
    /// Connection id, which message data records refer to.
    pub id: u32,
    /// The topic the messages were recorded on.
    pub topic: String,
    /// The message type as written, e.g. `sensor_msgs/JointState`.
    pub message_type: String,
    /// MD5 sum of the message definition.
    pub md5sum: String,
    /// Full message definition text (empty if the bag lacks it).
    pub message_definition: String,
    /// The publishing node, if recorded.
    pub callerid: Option<String>,
    /// Whether the publisher latched (`latching=1`): its last message is
    /// resent to late subscribers, so it may be older than the recording.
    pub latching: bool,
}

impl Connection {
    /// Parses a connection record: `conn` and `topic` in the record header,
    /// the connection header fields in the data.
    fn parse(header: &Header<'_>, data: &[u8], data_at: At) -> Result<Self, Error> {
        let id = header.fields.u32("conn")?;
        let topic = header.fields.string("topic")?;
        let fields = Fields::parse(data, data_at, Some(Op::CONNECTION))?;
        Ok(Connection {
            id,
            topic,
            message_type: fields.string("type")?,
            md5sum: fields.string("md5sum")?,
            message_definition: fields.opt_string("message_definition")?.unwrap_or_default(),
            callerid: fields.opt_string("callerid")?,
            latching: fields.get("latching") == Some(b"1"),
        })
    }
}

/// What the reader knows about one chunk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChunkInfo {
    /// File offset of the chunk record.
    pub position: u64,
    /// Earliest message time in the chunk, in ns.
    pub start_ns: u64,
    /// Latest message time in the chunk, in ns.
    pub end_ns: u64,
    /// Messages per connection id, sorted by id; connections without
    /// messages in this chunk are left out.
    pub message_counts: Vec<(u32, u64)>,
    /// The chunk's compression, once its header has been read (for an
    /// indexed bag: after [`Bag::load_chunk_headers`], or once the chunk
    /// has been read by the message iterator).
    pub compression: Option<Compression>,
    /// Bytes of (compressed) chunk data in the file, when known.
    pub compressed_size: Option<u64>,
    /// Declared uncompressed size, when known.
    pub uncompressed_size: Option<u64>,
}

impl ChunkInfo {
    /// Messages in the chunk, all connections together.
    pub fn message_count(&self) -> u64 {
        self.message_counts.iter().map(|(_, n)| n).sum()
    }

    fn set_header(&mut self, header: &ChunkHeader) {
        self.compression = Some(header.compression);
        self.compressed_size = Some(header.data_len);
        self.uncompressed_size = Some(header.size);
    }
}

/// How [`Bag::open`] found the bag's connections and chunks.
#[derive(Debug, Clone)]
#[non_exhaustive]
pub enum OpenMode {
    /// From the index section the bag header points to.
    Indexed,
    /// The bag header's `index_pos` is 0: the bag was never closed and
    /// indexed (e.g. the recorder was killed), so its records were scanned.
    NotIndexed,
    /// The index section was unusable for this reason, so the records were
    /// scanned instead.
    IndexDamaged(Error),
}

impl fmt::Display for OpenMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            OpenMode::Indexed => f.write_str("indexed"),
            OpenMode::NotIndexed => f.write_str("not indexed (index_pos is 0); records scanned"),
            OpenMode::IndexDamaged(e) => write!(f, "index unusable ({e}); records scanned"),
        }
    }
}

/// The fields of the bag header record that matter.
struct BagHeader {
    index_pos: u64,
    conn_count: u32,
    chunk_count: u32,
    /// Offset of the record after the bag header.
    first_record: u64,
}

/// An open ROS1 v2.0 bag.
pub struct Bag<R> {
    src: Source<R>,
    limits: Limits,
    mode: OpenMode,
    damage: Option<Error>,
    /// Sorted by id, ids unique.
    connections: Vec<Connection>,
    /// Sorted by position, positions unique.
    chunks: Vec<ChunkInfo>,
    /// Messages per connection id, over all chunks.
    counts: BTreeMap<u32, u64>,
}

impl<R: Read + Seek> Bag<R> {
    /// Opens a bag with the default [`Limits`].
    pub fn open(reader: R) -> Result<Self, Error> {
        Self::open_with_limits(reader, Limits::default())
    }

    /// Opens a bag: checks the magic, reads the bag header, then the index
    /// section, or scans the records when there is no usable index.
    ///
    /// Fails only when the file is not a v2.0 bag or its bag header is
    /// unreadable; later damage is reported by [`Bag::damage`] and by the
    /// message iterator, after the messages before it.
    pub fn open_with_limits(reader: R, limits: Limits) -> Result<Self, Error> {
        let mut src = Source::new(reader)?;
        check_magic(&mut src)?;
        let bag_header = read_bag_header(&mut src, &limits)?;
        let (mode, connections, chunks, damage) = match read_index(&mut src, &limits, &bag_header) {
            Ok(Some((connections, chunks))) => (OpenMode::Indexed, connections, chunks, None),
            found => {
                let mode = match found {
                    Err(e) => OpenMode::IndexDamaged(e),
                    Ok(_) => OpenMode::NotIndexed,
                };
                let (connections, chunks, mut damage) = scan(&mut src, &limits, &bag_header);
                if damage.is_none() && bag_header.index_pos > src.len {
                    // The scan ended cleanly at a record boundary, but the
                    // header proves the file went on: report the cut, so a
                    // partial read is never mistaken for a complete one.
                    damage = Some(Error::Truncated {
                        at: At::File(src.len),
                        record: None,
                        what: "data before the index section (index_pos lies past the end of the file)",
                        needed: bag_header.index_pos - src.len,
                        available: 0,
                    });
                }
                (mode, connections, chunks, damage)
            }
        };
        let mut counts = BTreeMap::new();
        for chunk in &chunks {
            for &(id, n) in &chunk.message_counts {
                let total = counts.entry(id).or_insert(0u64);
                *total = total.saturating_add(n);
            }
        }
        Ok(Bag {
            src,
            limits,
            mode,
            damage,
            connections,
            chunks,
            counts,
        })
    }

    /// Reads the header of every chunk whose compression and sizes are not
    /// known yet (an indexed bag's chunk info records do not say): one small
    /// read per chunk, so [`ChunkInfo::compression`] and the sizes can be
    /// shown. Stops at the first chunk header that cannot be read.
    pub fn load_chunk_headers(&mut self) -> Result<(), Error> {
        for chunk in &mut self.chunks {
            if chunk.compression.is_none() {
                let header = ChunkHeader::read(&mut self.src, chunk.position, &self.limits)?;
                chunk.set_header(&header);
            }
        }
        Ok(())
    }

    /// Reads the chunk `index` of [`Bag::chunks`] and checks it against the
    /// index: its message counts, times and connections.
    fn load_chunk(
        &mut self,
        index: usize,
        wanted: impl Fn(u32) -> bool,
    ) -> Result<(bytes::Bytes, Vec<chunk::Entry>), Error> {
        let Some(info) = self.chunks.get_mut(index) else {
            return Ok((bytes::Bytes::new(), Vec::new()));
        };
        let header = ChunkHeader::read(&mut self.src, info.position, &self.limits)?;
        info.set_header(&header);
        let data = header.load(&mut self.src, &self.limits)?;
        let connections = &self.connections;
        let parsed = parse_chunk(
            &data,
            info.position,
            &self.limits,
            |id| find_connection(connections, id).is_some(),
            wanted,
            false,
        )?;
        let at = At::File(info.position);
        if let Some(detail) = count_mismatch(&info.message_counts, &parsed.counts) {
            return Err(Error::IndexMismatch { at, detail });
        }
        if let Some((lo, hi)) = parsed.time_range {
            if lo < info.start_ns || hi > info.end_ns {
                return Err(Error::IndexMismatch {
                    at,
                    detail: format!(
                        "its messages span {lo}..={hi} ns, outside the indexed {}..={} ns",
                        info.start_ns, info.end_ns
                    ),
                });
            }
        }
        let mut entries = parsed.entries;
        // Stable, so messages with equal times stay in file order.
        entries.sort_by_key(|e| e.time_ns);
        Ok((data, entries))
    }

    /// All messages in log-time order (equal times in file order).
    ///
    /// Chunks are read only when the merge reaches their start time, so
    /// memory is bounded by the chunks that overlap in time, not by the bag.
    /// Damage ends the iteration with one `Err`, after every message that
    /// precedes it in time order.
    pub fn messages(&mut self) -> Messages<'_, R> {
        Messages::new(self, None)
    }

    /// Like [`Bag::messages`], but the iterator owns the bag, so it can be stored or boxed.
    /// `wanted` selects connection ids (all when `None`), as in [`Bag::messages_filtered`].
    pub fn into_messages(
        self,
        wanted: Option<std::collections::HashSet<u32>>,
    ) -> Messages<'static, R> {
        Messages::owned(self, wanted)
    }

    /// The messages of the connections `keep` accepts, in log-time order.
    /// Chunks that, by the index, hold none of them are not read at all.
    ///
    /// ```no_run
    /// # fn f(bag: &mut quovla_rosbag1::Bag<std::fs::File>) {
    /// let tf = bag.messages_filtered(|c| c.topic == "/tf").count();
    /// # }
    /// ```
    pub fn messages_filtered(&mut self, keep: impl FnMut(&Connection) -> bool) -> Messages<'_, R> {
        let wanted = self
            .connections
            .iter()
            .filter(keep_ref(keep))
            .map(|c| c.id)
            .collect();
        Messages::new(self, Some(wanted))
    }
}

/// Adapts an `FnMut(&Connection)` to `Iterator::filter`'s `&&Connection`.
fn keep_ref(mut keep: impl FnMut(&Connection) -> bool) -> impl FnMut(&&Connection) -> bool {
    move |c| keep(c)
}

impl<R> fmt::Debug for Bag<R> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Bag")
            .field("file_len", &self.src.len)
            .field("mode", &self.mode)
            .field("damage", &self.damage)
            .field("connections", &self.connections.len())
            .field("chunks", &self.chunks.len())
            .field("messages", &self.message_count())
            .finish_non_exhaustive()
    }
}

impl<R> Bag<R> {
    /// Whether the connections and chunks came from the bag's index section
    /// (`false`: the records were scanned, see [`Bag::open_mode`]).
    pub fn is_indexed(&self) -> bool {
        matches!(self.mode, OpenMode::Indexed)
    }

    /// How the bag was opened.
    pub fn open_mode(&self) -> &OpenMode {
        &self.mode
    }

    /// For a scanned bag, the damage where the scan stopped: the chunks and
    /// connections listed are those before it. The message iterator yields
    /// this error after the last message.
    pub fn damage(&self) -> Option<&Error> {
        self.damage.as_ref()
    }

    /// The connections, sorted by id.
    pub fn connections(&self) -> &[Connection] {
        &self.connections
    }

    /// The connection with this id.
    pub fn connection(&self, id: u32) -> Option<&Connection> {
        find_connection(&self.connections, id)
    }

    /// The chunks, in file order.
    pub fn chunks(&self) -> &[ChunkInfo] {
        &self.chunks
    }

    /// Messages in the bag according to the index (or the scan). Reading
    /// the messages checks each chunk against this and fails on a mismatch,
    /// so the iterator never yields messages beyond what the index lists.
    pub fn message_count(&self) -> u64 {
        self.counts.values().sum()
    }

    /// Messages on one connection, according to the index.
    pub fn message_count_for(&self, connection: u32) -> u64 {
        self.counts.get(&connection).copied().unwrap_or(0)
    }

    /// Time of the earliest message, in ns since the epoch; `None` if the
    /// bag has no messages.
    pub fn start_ns(&self) -> Option<u64> {
        self.chunks.iter().map(|c| c.start_ns).min()
    }

    /// Time of the latest message, in ns since the epoch.
    pub fn end_ns(&self) -> Option<u64> {
        self.chunks.iter().map(|c| c.end_ns).max()
    }

    /// File length in bytes, as measured at open.
    pub fn file_len(&self) -> u64 {
        self.src.len
    }

    /// The limits the bag was opened with.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Gives the reader back.
    pub fn into_inner(self) -> R {
        self.src.inner
    }
}

fn find_connection(connections: &[Connection], id: u32) -> Option<&Connection> {
    connections
        .binary_search_by_key(&id, |c| c.id)
        .ok()
        .and_then(|i| connections.get(i))
}

/// Describes the first difference between the indexed and the actual
/// per-connection counts (both sorted by id, without zeros).
fn count_mismatch(indexed: &[(u32, u64)], actual: &[(u32, u64)]) -> Option<String> {
    let mut all: BTreeMap<u32, (u64, u64)> = BTreeMap::new();
    for &(id, n) in indexed {
        let e = all.entry(id).or_default();
        e.0 = e.0.saturating_add(n);
    }
    for &(id, n) in actual {
        let e = all.entry(id).or_default();
        e.1 = e.1.saturating_add(n);
    }
    all.into_iter()
        .find(|(_, (a, b))| a != b)
        .map(|(id, (a, b))| {
            format!("the index lists {a} messages on connection {id}, the chunk holds {b}")
        })
}

fn check_magic<R: Read + Seek>(src: &mut Source<R>) -> Result<(), Error> {
    // Enough for the magic and a version like "#ROSBAG V1.2\n" or longer.
    let head = src.read_vec(0, src.len.min(32), None, "the magic line")?;
    if head.starts_with(MAGIC) {
        return Ok(());
    }
    if let Some(rest) = head.strip_prefix(MAGIC_PREFIX) {
        if let Some(newline) = rest.iter().position(|&b| b == b'\n') {
            let version = String::from_utf8_lossy(&rest[..newline]).into_owned();
            return Err(Error::UnsupportedVersion { version });
        }
    }
    if MAGIC.starts_with(&head) || head.starts_with(MAGIC_PREFIX) {
        // Cut inside the magic line.
        return Err(Error::Truncated {
            at: At::File(0),
            record: None,
            what: "the magic line `#ROSBAG V2.0`",
            needed: MAGIC.len() as u64,
            available: src.len,
        });
    }
    Err(Error::NotABag)
}

fn read_bag_header<R: Read + Seek>(
    src: &mut Source<R>,
    limits: &Limits,
) -> Result<BagHeader, Error> {
    let pos = MAGIC.len() as u64;
    let record = src.read_record(pos, limits)?;
    let header = record.header()?;
    if header.op != Op::BAG_HEADER {
        return Err(Error::malformed(
            At::File(pos),
            Some(header.op),
            format!("a bag header record ({}) after the magic", Op::BAG_HEADER),
        ));
    }
    Ok(BagHeader {
        index_pos: header.fields.u64("index_pos")?,
        conn_count: header.fields.u32("conn_count")?,
        chunk_count: header.fields.u32("chunk_count")?,
        first_record: record.end(),
    })
}

type Index = (Vec<Connection>, Vec<ChunkInfo>);

/// Reads the index section. `Ok(None)`: the bag has none (`index_pos` 0).
/// `Err`: the index is unusable and the caller scans instead; anything
/// inconsistent counts, as a scan can still read a bag whose index lies.
fn read_index<R: Read + Seek>(
    src: &mut Source<R>,
    limits: &Limits,
    bag: &BagHeader,
) -> Result<Option<Index>, Error> {
    if bag.index_pos == 0 {
        return Ok(None);
    }
    let header_at = At::File(MAGIC.len() as u64);
    let bad_header = |expected: String| Error::malformed(header_at, Some(Op::BAG_HEADER), expected);
    if bag.index_pos < bag.first_record || bag.index_pos > src.len {
        return Err(bad_header(format!(
            "index_pos between {} and the file length {}, found {}",
            bag.first_record, src.len, bag.index_pos
        )));
    }
    let section_len = src.len - bag.index_pos;
    if section_len > limits.max_index_section {
        return Err(Error::LimitExceeded {
            at: At::File(bag.index_pos),
            record: None,
            what: "index section",
            len: section_len,
            limit: limits.max_index_section,
        });
    }
    let buf = src.read_vec(bag.index_pos, section_len, None, "index section")?;
    let base = Base::File(bag.index_pos);
    let mut connections = Vec::new();
    let mut chunks = Vec::new();
    for record in Records::new(&buf, base, limits) {
        let record = record?;
        match record.header.op {
            Op::CONNECTION => connections.push(Connection::parse(
                &record.header,
                record.data,
                base.at(record.data_start),
            )?),
            Op::CHUNK_INFO => {
                chunks.push((parse_chunk_info(&record, base)?, record.header.fields.at))
            }
            other => {
                return Err(Error::malformed(
                    record.header.fields.at,
                    Some(other),
                    "only connection and chunk info records in the index section",
                ))
            }
        }
    }
    if connections.len() as u64 != u64::from(bag.conn_count) {
        return Err(bad_header(format!(
            "conn_count {} to match the index section's {} connection records",
            bag.conn_count,
            connections.len()
        )));
    }
    if chunks.len() as u64 != u64::from(bag.chunk_count) {
        return Err(bad_header(format!(
            "chunk_count {} to match the index section's {} chunk info records",
            bag.chunk_count,
            chunks.len()
        )));
    }
    connections.sort_by_key(|c| c.id);
    if let Some(pair) = connections.windows(2).find(|w| w[0].id == w[1].id) {
        return Err(Error::malformed(
            At::File(bag.index_pos),
            Some(Op::CONNECTION),
            format!("unique connection ids, found {} twice", pair[0].id),
        ));
    }
    // Each chunk info comes with its record's offset, for errors.
    chunks.sort_by_key(|(c, _)| c.position);
    for (i, (chunk, at)) in chunks.iter().enumerate() {
        let bad_chunk_info =
            |expected: String| Error::malformed(*at, Some(Op::CHUNK_INFO), expected);
        // The chunk and the index data records that follow it lie between
        // this chunk and the next (or the index section). Those records
        // take 12 bytes per message, which bounds how many messages the
        // index can claim without a single chunk being read.
        let end = chunks.get(i + 1).map_or(bag.index_pos, |(c, _)| c.position);
        if chunk.position < bag.first_record || chunk.position >= end {
            return Err(bad_chunk_info(format!(
                "chunk_pos {} between {} and {}, in increasing order without duplicates",
                chunk.position, bag.first_record, end
            )));
        }
        let claimed = chunk.message_count();
        if claimed.saturating_mul(INDEX_ENTRY_LEN) > end - chunk.position {
            return Err(bad_chunk_info(format!(
                "at most {} messages in the {} bytes of the chunk at {}, found {claimed}",
                (end - chunk.position) / INDEX_ENTRY_LEN,
                end - chunk.position,
                chunk.position
            )));
        }
        if let Some(&(id, _)) = chunk
            .message_counts
            .iter()
            .find(|(id, _)| find_connection(&connections, *id).is_none())
        {
            return Err(bad_chunk_info(format!(
                "a connection record for connection {id}, counted in the chunk at {}",
                chunk.position
            )));
        }
    }
    Ok(Some((
        connections,
        chunks.into_iter().map(|(c, _)| c).collect(),
    )))
}

fn parse_chunk_info(record: &Record<'_>, base: Base) -> Result<ChunkInfo, Error> {
    let fields = &record.header.fields;
    let ver = fields.u32("ver")?;
    if ver != 1 {
        return Err(Error::malformed(
            fields.at,
            Some(Op::CHUNK_INFO),
            format!("chunk info version 1, found {ver}"),
        ));
    }
    let position = fields.u64("chunk_pos")?;
    let start_ns = fields.time("start_time")?;
    let end_ns = fields.time("end_time")?;
    let count = fields.u32("count")?;
    let data = record.data;
    if data.len() as u64 != u64::from(count) * 8 {
        return Err(Error::malformed(
            base.at(record.data_start),
            Some(Op::CHUNK_INFO),
            format!(
                "{count} (conn, count) pairs, {} bytes, found {} bytes",
                u64::from(count) * 8,
                data.len()
            ),
        ));
    }
    if start_ns > end_ns {
        return Err(Error::malformed(
            fields.at,
            Some(Op::CHUNK_INFO),
            format!("start_time {start_ns} ns <= end_time {end_ns} ns"),
        ));
    }
    let mut counts: BTreeMap<u32, u64> = BTreeMap::new();
    for pair in data.chunks_exact(8) {
        let (Some(id), Some(n)) = (le_u32(pair, 0), le_u32(pair, 4)) else {
            continue;
        };
        if n > 0 {
            let total = counts.entry(id).or_default();
            *total = total.saturating_add(u64::from(n));
        }
    }
    Ok(ChunkInfo {
        position,
        start_ns,
        end_ns,
        message_counts: counts.into_iter().collect(),
        compression: None,
        compressed_size: None,
        uncompressed_size: None,
    })
}

/// A chunk found by the scan, with what its index data records say.
struct ScannedChunk {
    header: ChunkHeader,
    /// Messages per connection, from the index data records.
    counts: BTreeMap<u32, u64>,
    /// Time range of those messages.
    time_range: Option<(u64, u64)>,
    /// How many index data records followed the chunk.
    index_records: u32,
    /// Whether one of them was not understood (or cut short).
    index_bad: bool,
}

type ScanResult = (Vec<Connection>, Vec<ChunkInfo>, Option<Error>);

/// Scans the records from `pos` on, for a bag without a usable index.
///
/// First the top-level records are walked without decompressing anything:
/// chunk headers, the index data records after each chunk (which give its
/// counts and time range), and any connection records. Then each chunk whose
/// index data is missing or names a connection not seen yet is decompressed
/// to learn its times and the connection records inside it; in file order,
/// so only the chunks that introduce connections are decompressed when index
/// data is there. Stops at the first damage and returns it.
fn scan<R: Read + Seek>(src: &mut Source<R>, limits: &Limits, bag: &BagHeader) -> ScanResult {
    let mut found: Vec<ScannedChunk> = Vec::new();
    let mut connections: BTreeMap<u32, Connection> = BTreeMap::new();
    let mut damage = None;
    let mut pos = bag.first_record;
    // Whether the walk met the index section where the bag header says it
    // starts. Damage past that point lies in the index section, which holds
    // no messages: it is why the bag is scanned, not a loss of messages.
    let mut reached_index = false;
    while pos < src.len {
        reached_index |= bag.index_pos != 0 && pos == bag.index_pos;
        match scan_record(src, limits, pos, &mut found, &mut connections) {
            Ok(next) => pos = next,
            Err(_) if reached_index => break,
            Err(e) => {
                // The last chunk's index data may be cut short: count its
                // messages from the chunk itself.
                if let Some(last) = found.last_mut() {
                    last.index_bad = true;
                }
                damage = Some(e);
                break;
            }
        }
    }
    let mut chunks = Vec::with_capacity(found.len());
    for chunk in found {
        let mut info = ChunkInfo {
            position: chunk.header.pos,
            start_ns: 0,
            end_ns: 0,
            message_counts: Vec::new(),
            compression: None,
            compressed_size: None,
            uncompressed_size: None,
        };
        info.set_header(&chunk.header);
        let from_index = chunk.index_records > 0
            && !chunk.index_bad
            && chunk.counts.keys().all(|id| connections.contains_key(id))
            && chunk.time_range.is_some();
        if let (true, Some((lo, hi))) = (from_index, chunk.time_range) {
            info.start_ns = lo;
            info.end_ns = hi;
            info.message_counts = chunk.counts.into_iter().filter(|(_, n)| *n > 0).collect();
            chunks.push(info);
            continue;
        }
        let parsed = chunk.header.load(src, limits).and_then(|data| {
            parse_chunk(&data, chunk.header.pos, limits, |_| true, |_| false, true)
        });
        match parsed {
            Ok(parsed) => {
                for c in parsed.connections {
                    connections.entry(c.id).or_insert(c);
                }
                // A chunk without messages has nothing to yield.
                if let Some((lo, hi)) = parsed.time_range {
                    info.start_ns = lo;
                    info.end_ns = hi;
                    info.message_counts = parsed.counts;
                    chunks.push(info);
                }
            }
            Err(e) => {
                // This damage lies before any found by the walk.
                damage = Some(e);
                break;
            }
        }
    }
    (connections.into_values().collect(), chunks, damage)
}

/// Handles one top-level record for [`scan`]; returns the next offset.
fn scan_record<R: Read + Seek>(
    src: &mut Source<R>,
    limits: &Limits,
    pos: u64,
    found: &mut Vec<ScannedChunk>,
    connections: &mut BTreeMap<u32, Connection>,
) -> Result<u64, Error> {
    let record = src.read_record(pos, limits)?;
    match record.op {
        Op::CHUNK => found.push(ScannedChunk {
            header: ChunkHeader::from_record(&record, limits)?,
            counts: BTreeMap::new(),
            time_range: None,
            index_records: 0,
            index_bad: false,
        }),
        Op::INDEX_DATA => {
            // Index data before any chunk belongs to nothing.
            if let Some(chunk) = found.last_mut() {
                chunk.index_records = chunk.index_records.saturating_add(1);
                match read_index_data(src, &record, limits)? {
                    Some((id, count, range)) => {
                        let total = chunk.counts.entry(id).or_default();
                        *total = total.saturating_add(count);
                        if let Some((lo, hi)) = range {
                            chunk.time_range = Some(match chunk.time_range {
                                None => (lo, hi),
                                Some((a, b)) => (a.min(lo), b.max(hi)),
                            });
                        }
                    }
                    None => chunk.index_bad = true,
                }
            }
        }
        Op::CONNECTION => {
            let data = src.read_data(&record, limits)?;
            let connection =
                Connection::parse(&record.header()?, &data, At::File(record.data_pos))?;
            connections.entry(connection.id).or_insert(connection);
        }
        // Chunk info records and anything unknown: not needed for a scan.
        _ => {}
    }
    Ok(record.end())
}

/// An index data record: connection, message count and time range.
/// `Ok(None)` when its version or shape is not understood, so the chunk's
/// own contents must be read instead.
type IndexData = Option<(u32, u64, Option<(u64, u64)>)>;

fn read_index_data<R: Read + Seek>(
    src: &mut Source<R>,
    record: &FileRecord,
    limits: &Limits,
) -> Result<IndexData, Error> {
    let header = record.header()?;
    let fields = &header.fields;
    let (Ok(1), Ok(id), Ok(count)) = (fields.u32("ver"), fields.u32("conn"), fields.u32("count"))
    else {
        return Ok(None);
    };
    if u64::from(count) * INDEX_ENTRY_LEN != record.data_len {
        return Ok(None);
    }
    let data = src.read_data(record, limits)?;
    let mut range: Option<(u64, u64)> = None;
    for entry in data.chunks_exact(INDEX_ENTRY_LEN as usize) {
        let Some(t) = le_time(entry, 0) else { continue };
        range = Some(match range {
            None => (t, t),
            Some((lo, hi)) => (lo.min(t), hi.max(t)),
        });
    }
    Ok(Some((id, u64::from(count), range)))
}
