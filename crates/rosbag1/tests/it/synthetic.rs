//! Bags written by a small test-only writer: ordering across unsorted and
//! overlapping chunks of every compression, the scan fallback against the
//! index, and damaged copies (cut, flipped, lengths past the end, huge
//! lengths), which must give a clean error or an honest partial read.

use std::collections::BTreeMap;
use std::io::{Cursor, Write};

use quovla_rosbag1::{Bag, Compression, Error, Limits, OpenMode, RawMessage};

// ---------------------------------------------------------------- writer

fn field(out: &mut Vec<u8>, name: &str, value: &[u8]) {
    out.extend_from_slice(&((name.len() + 1 + value.len()) as u32).to_le_bytes());
    out.extend_from_slice(name.as_bytes());
    out.push(b'=');
    out.extend_from_slice(value);
}

fn fields(list: &[(&str, &[u8])]) -> Vec<u8> {
    let mut out = Vec::new();
    for (name, value) in list {
        field(&mut out, name, value);
    }
    out
}

fn record(out: &mut Vec<u8>, header: &[(&str, &[u8])], data: &[u8]) {
    let header = fields(header);
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(&(data.len() as u32).to_le_bytes());
    out.extend_from_slice(data);
}

fn time(ns: u64) -> [u8; 8] {
    let mut t = [0; 8];
    t[..4].copy_from_slice(&((ns / 1_000_000_000) as u32).to_le_bytes());
    t[4..].copy_from_slice(&((ns % 1_000_000_000) as u32).to_le_bytes());
    t
}

#[derive(Clone)]
struct Conn {
    id: u32,
    topic: &'static str,
    latching: bool,
    /// Written as a connection record (else messages refer to nothing).
    recorded: bool,
}

#[derive(Clone)]
struct Msg {
    conn: u32,
    ns: u64,
    data: Vec<u8>,
}

#[derive(Clone)]
struct Chunk {
    compression: &'static str,
    msgs: Vec<Msg>,
}

#[derive(Clone)]
struct Spec {
    conns: Vec<Conn>,
    chunks: Vec<Chunk>,
    /// Write the index section and point the bag header at it.
    indexed: bool,
    /// Write index data records after each chunk.
    index_data: bool,
    /// Added to the first chunk info record's first count.
    inflate_count: u32,
    /// Added to the first chunk info record's start time.
    shift_start: u64,
}

/// A written bag and the offsets of its top-level records.
struct Written {
    bytes: Vec<u8>,
    boundaries: Vec<usize>,
    chunk_positions: Vec<usize>,
    index_pos: Option<usize>,
}

fn compress(kind: &str, data: &[u8]) -> Vec<u8> {
    match kind {
        "none" => data.to_vec(),
        "bz2" => {
            let mut e = bzip2::write::BzEncoder::new(Vec::new(), bzip2::Compression::fast());
            e.write_all(data).expect("bz2");
            e.finish().expect("bz2")
        }
        "lz4" => {
            let mut e = lz4::EncoderBuilder::new().build(Vec::new()).expect("lz4");
            e.write_all(data).expect("lz4");
            let (out, result) = e.finish();
            result.expect("lz4");
            out
        }
        other => panic!("no compression {other}"),
    }
}

fn connection_data(c: &Conn) -> Vec<u8> {
    fields(&[
        ("topic", c.topic.as_bytes()),
        ("type", b"std_msgs/String"),
        ("md5sum", b"992ce8a1687cec8c8bd883ec73ca41d1"),
        ("message_definition", b"string data\n"),
        ("callerid", format!("/node{}", c.id).as_bytes()),
        ("latching", if c.latching { b"1" } else { b"0" }),
    ])
}

fn connection_record(out: &mut Vec<u8>, c: &Conn) {
    record(
        out,
        &[
            ("op", &[7]),
            ("conn", &c.id.to_le_bytes()),
            ("topic", c.topic.as_bytes()),
        ],
        &connection_data(c),
    );
}

fn write(spec: &Spec) -> Written {
    let mut out = b"#ROSBAG V2.0\n".to_vec();
    let mut boundaries = vec![out.len()];
    // Bag header, padded to 4096 bytes of header + data like rosbag does;
    // index_pos is patched at the end.
    let header = fields(&[
        ("op", &[3]),
        ("index_pos", &[0; 8]),
        (
            "conn_count",
            &(spec.conns.iter().filter(|c| c.recorded).count() as u32).to_le_bytes(),
        ),
        ("chunk_count", &(spec.chunks.len() as u32).to_le_bytes()),
    ]);
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(&header);
    let pad = 4096 - header.len();
    out.extend_from_slice(&(pad as u32).to_le_bytes());
    out.resize(out.len() + pad, b' ');

    let mut seen = Vec::new();
    let mut infos = Vec::new();
    let mut chunk_positions = Vec::new();
    for chunk in &spec.chunks {
        // Connection records go in the chunk of a connection's first message.
        let mut inner = Vec::new();
        let mut index: BTreeMap<u32, Vec<(u64, u32)>> = BTreeMap::new();
        for m in &chunk.msgs {
            if !seen.contains(&m.conn) {
                seen.push(m.conn);
                if let Some(c) = spec.conns.iter().find(|c| c.id == m.conn && c.recorded) {
                    connection_record(&mut inner, c);
                }
            }
            index
                .entry(m.conn)
                .or_default()
                .push((m.ns, inner.len() as u32));
            record(
                &mut inner,
                &[
                    ("op", &[2]),
                    ("conn", &m.conn.to_le_bytes()),
                    ("time", &time(m.ns)),
                ],
                &m.data,
            );
        }
        let pos = out.len();
        chunk_positions.push(pos);
        record(
            &mut out,
            &[
                ("op", &[5]),
                ("compression", chunk.compression.as_bytes()),
                ("size", &(inner.len() as u32).to_le_bytes()),
            ],
            &compress(chunk.compression, &inner),
        );
        boundaries.push(out.len());
        if spec.index_data {
            for (conn, entries) in &index {
                let mut data = Vec::new();
                for (ns, offset) in entries {
                    data.extend_from_slice(&time(*ns));
                    data.extend_from_slice(&offset.to_le_bytes());
                }
                record(
                    &mut out,
                    &[
                        ("op", &[4]),
                        ("ver", &1u32.to_le_bytes()),
                        ("conn", &conn.to_le_bytes()),
                        ("count", &(entries.len() as u32).to_le_bytes()),
                    ],
                    &data,
                );
                boundaries.push(out.len());
            }
        }
        let start = chunk.msgs.iter().map(|m| m.ns).min().unwrap_or(0);
        let end = chunk.msgs.iter().map(|m| m.ns).max().unwrap_or(0);
        let counts: Vec<(u32, u32)> = index.iter().map(|(c, e)| (*c, e.len() as u32)).collect();
        infos.push((pos, start, end, counts));
    }
    let mut written_index_pos = None;
    if spec.indexed {
        let index_pos = out.len() as u64;
        written_index_pos = Some(out.len());
        for c in spec.conns.iter().filter(|c| c.recorded) {
            connection_record(&mut out, c);
            boundaries.push(out.len());
        }
        for (i, (pos, start, end, counts)) in infos.iter().enumerate() {
            let mut data = Vec::new();
            for (j, (conn, n)) in counts.iter().enumerate() {
                let extra = if i == 0 && j == 0 {
                    spec.inflate_count
                } else {
                    0
                };
                data.extend_from_slice(&conn.to_le_bytes());
                data.extend_from_slice(&(n + extra).to_le_bytes());
            }
            let start = if i == 0 {
                start + spec.shift_start
            } else {
                *start
            };
            record(
                &mut out,
                &[
                    ("op", &[6]),
                    ("ver", &1u32.to_le_bytes()),
                    ("chunk_pos", &(*pos as u64).to_le_bytes()),
                    ("start_time", &time(start)),
                    ("end_time", &time((*end).max(start))),
                    ("count", &(counts.len() as u32).to_le_bytes()),
                ],
                &data,
            );
            boundaries.push(out.len());
        }
        let at = out
            .windows(10)
            .position(|w| w == b"index_pos=")
            .expect("index_pos")
            + 10;
        out[at..at + 8].copy_from_slice(&index_pos.to_le_bytes());
    }
    Written {
        bytes: out,
        boundaries,
        chunk_positions,
        index_pos: written_index_pos,
    }
}

// ---------------------------------------------------------------- helpers

/// A deterministic xorshift64 generator (no `rand` dependency).
struct XorShift(u64);

impl XorShift {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

fn conn(id: u32, topic: &'static str) -> Conn {
    Conn {
        id,
        topic,
        latching: false,
        recorded: true,
    }
}

fn msg(conn: u32, ns: u64) -> Msg {
    Msg {
        conn,
        ns,
        // Distinct payloads, so tests can tell messages apart.
        data: format!("c{conn} t{ns}").into_bytes(),
    }
}

/// Three connections (two publishers on `/a`, a latched `/b`) and four
/// chunks of every compression, out of time order and overlapping, with
/// equal times inside and across chunks.
fn rich_spec() -> Spec {
    let s = 1_000_000_000;
    Spec {
        conns: vec![
            conn(0, "/a"),
            conn(1, "/a"),
            Conn {
                latching: true,
                ..conn(2, "/b")
            },
        ],
        chunks: vec![
            Chunk {
                compression: "lz4",
                msgs: vec![msg(0, 5 * s), msg(1, 5 * s), msg(0, 7 * s), msg(2, 9 * s)],
            },
            Chunk {
                compression: "none",
                // Unsorted inside the chunk, with a tie against chunk 0.
                msgs: vec![msg(1, 3 * s), msg(0, s), msg(1, 5 * s), msg(0, 2 * s + 1)],
            },
            Chunk {
                compression: "bz2",
                msgs: vec![msg(2, 6 * s), msg(0, 6 * s), msg(1, 8 * s)],
            },
            Chunk {
                compression: "none",
                msgs: vec![msg(0, 20 * s), msg(1, 21 * s)],
            },
        ],
        indexed: true,
        index_data: true,
        inflate_count: 0,
        shift_start: 0,
    }
}

/// The messages in the order the reader must yield them: by time, ties in
/// file order (a stable sort of the file-order list).
fn expected_order(spec: &Spec) -> Vec<(u32, u64, Vec<u8>)> {
    let mut all: Vec<(u32, u64, Vec<u8>)> = spec
        .chunks
        .iter()
        .flat_map(|c| c.msgs.iter().map(|m| (m.conn, m.ns, m.data.clone())))
        .collect();
    all.sort_by_key(|m| m.1);
    all
}

fn open(bytes: &[u8]) -> Result<Bag<Cursor<Vec<u8>>>, Error> {
    Bag::open(Cursor::new(bytes.to_vec()))
}

fn as_tuples(messages: &[RawMessage]) -> Vec<(u32, u64, Vec<u8>)> {
    messages
        .iter()
        .map(|m| (m.connection, m.time_ns, m.data.to_vec()))
        .collect()
}

/// Drains the iterator: the messages before the first error, and the error.
fn drain<R: std::io::Read + std::io::Seek>(bag: &mut Bag<R>) -> (Vec<RawMessage>, Option<Error>) {
    let mut ok = Vec::new();
    let mut iter = bag.messages();
    for m in iter.by_ref() {
        match m {
            Ok(m) => ok.push(m),
            Err(e) => {
                // The iterator ends after its error.
                assert!(iter.next().is_none(), "a message after the error");
                return (ok, Some(e));
            }
        }
    }
    (ok, None)
}

/// A damaged copy must open with an error or yield, in time order, only
/// messages that were written (each once), and must say so with an error
/// when it yields fewer than all of them, unless `may_end_cleanly` (an
/// unindexed bag cut between records looks like a complete one, as when
/// a recorder is killed). Returns how many came out.
fn check_honest(
    bytes: &[u8],
    written: &[(u32, u64, Vec<u8>)],
    may_end_cleanly: bool,
    what: &str,
) -> usize {
    let Ok(mut bag) = open(bytes) else { return 0 };
    assert!(bag.message_count() <= written.len() as u64, "{what}");
    let (ok, err) = drain(&mut bag);
    let mut left: BTreeMap<(u32, u64, Vec<u8>), usize> = BTreeMap::new();
    for m in written {
        *left.entry(m.clone()).or_default() += 1;
    }
    for w in ok.windows(2) {
        assert!(w[0].time_ns <= w[1].time_ns, "{what}: out of order");
    }
    for m in as_tuples(&ok) {
        let n = left
            .get_mut(&m)
            .unwrap_or_else(|| panic!("{what}: unknown message {m:?}"));
        assert!(*n > 0, "{what}: message yielded twice");
        *n -= 1;
    }
    assert!(ok.len() <= written.len(), "{what}");
    if ok.len() < written.len() && !may_end_cleanly {
        assert!(
            err.is_some() || bag.damage().is_some(),
            "{what}: {} of {} messages without an error",
            ok.len(),
            written.len()
        );
    }
    ok.len()
}

// ---------------------------------------------------------------- tests

#[test]
fn messages_come_out_in_time_order_with_file_order_ties() {
    let spec = rich_spec();
    let w = write(&spec);
    let mut bag = open(&w.bytes).expect("opens");
    assert!(bag.is_indexed());
    assert_eq!(bag.message_count(), 13);
    assert_eq!(bag.message_count_for(0), 6);
    assert_eq!(bag.message_count_for(1), 5);
    assert_eq!(bag.message_count_for(2), 2);
    assert_eq!(bag.start_ns(), Some(1_000_000_000));
    assert_eq!(bag.end_ns(), Some(21_000_000_000));
    assert_eq!(bag.chunks().len(), 4);
    let (messages, err) = drain(&mut bag);
    assert!(err.is_none(), "{err:?}");
    assert_eq!(as_tuples(&messages), expected_order(&spec));
    // Reading filled in each chunk's compression.
    let compressions: Vec<_> = bag.chunks().iter().map(|c| c.compression).collect();
    assert_eq!(
        compressions,
        [
            Compression::Lz4,
            Compression::None,
            Compression::Bz2,
            Compression::None
        ]
        .map(Some)
    );
}

#[test]
fn data_is_a_slice_of_the_chunk_not_a_copy() {
    let w = write(&rich_spec());
    let mut bag = open(&w.bytes).expect("opens");
    let messages: Vec<RawMessage> = bag.messages().map(|m| m.expect("reads")).collect();
    // Two messages of one chunk point into one buffer.
    let a = &messages[0].data; // c0 t1s, in chunk 1
    let b = &messages[1].data; // c0 t2s+1, in chunk 1
    let distance = (b.as_ptr() as usize).abs_diff(a.as_ptr() as usize);
    assert!(distance < 200, "messages of one chunk share its buffer");
}

#[test]
fn two_connections_on_one_topic_and_latching() {
    let w = write(&rich_spec());
    let bag = open(&w.bytes).expect("opens");
    let on_a: Vec<u32> = bag
        .connections()
        .iter()
        .filter(|c| c.topic == "/a")
        .map(|c| c.id)
        .collect();
    assert_eq!(on_a, [0, 1]);
    let b = bag.connection(2).expect("conn 2");
    assert!(b.latching);
    assert_eq!(b.message_type, "std_msgs/String");
    assert_eq!(b.md5sum, "992ce8a1687cec8c8bd883ec73ca41d1");
    assert_eq!(b.message_definition, "string data\n");
    assert_eq!(b.callerid.as_deref(), Some("/node2"));
    assert!(!bag.connection(0).expect("conn 0").latching);
}

#[test]
fn scan_fallback_equals_indexed_read() {
    let spec = rich_spec();
    let mut indexed = open(&write(&spec).bytes).expect("opens");
    let (want, err) = drain(&mut indexed);
    assert!(err.is_none());
    for index_data in [true, false] {
        let unindexed = Spec {
            indexed: false,
            index_data,
            ..spec.clone()
        };
        let mut bag = open(&write(&unindexed).bytes).expect("opens");
        assert!(!bag.is_indexed());
        assert!(matches!(bag.open_mode(), OpenMode::NotIndexed));
        assert!(bag.damage().is_none());
        assert_eq!(bag.connections(), indexed.connections());
        // Without index data records the chunks lie elsewhere.
        type Summary = Vec<(u64, u64, u64, Vec<(u32, u64)>)>;
        let strip = |b: &Bag<Cursor<Vec<u8>>>| -> Summary {
            b.chunks()
                .iter()
                .map(|c| {
                    let pos = if index_data { c.position } else { 0 };
                    (pos, c.start_ns, c.end_ns, c.message_counts.clone())
                })
                .collect()
        };
        assert_eq!(strip(&bag), strip(&indexed), "index_data {index_data}");
        // A scan reads the chunk headers, so it knows the compressions.
        assert!(bag.chunks().iter().all(|c| c.compression.is_some()));
        let (got, err) = drain(&mut bag);
        assert!(err.is_none(), "{err:?}");
        assert_eq!(got, want);
    }
}

#[test]
fn damaged_index_section_falls_back_to_scan() {
    let spec = rich_spec();
    let w = write(&spec);
    let mut bytes = w.bytes.clone();
    // Garbage over the index section's first record.
    let index_start = w.index_pos.expect("indexed");
    bytes[index_start..index_start + 4].copy_from_slice(&0xFFFF_FFFFu32.to_le_bytes());
    let mut bag = open(&bytes).expect("opens");
    assert!(
        matches!(bag.open_mode(), OpenMode::IndexDamaged(_)),
        "{}",
        bag.open_mode()
    );
    assert!(bag.damage().is_none());
    let (got, err) = drain(&mut bag);
    assert!(err.is_none());
    assert_eq!(as_tuples(&got), expected_order(&spec));
}

#[test]
fn filtered_reads_skip_chunks_without_wanted_connections() {
    let spec = rich_spec();
    let mut w = write(&spec);
    // Chunk 3 holds /a only. Damage its data: a read of /b must not touch it.
    let pos = w.chunk_positions[3];
    let data_start = pos + 60;
    for b in &mut w.bytes[data_start..data_start + 20] {
        *b = 0xEE;
    }
    let mut bag = open(&w.bytes).expect("opens");
    let b: Vec<RawMessage> = bag
        .messages_filtered(|c| c.topic == "/b")
        .map(|m| m.expect("chunk 3 is not read"))
        .collect();
    assert_eq!(
        b.iter().map(|m| m.time_ns).collect::<Vec<_>>(),
        [6_000_000_000, 9_000_000_000]
    );
    assert!(b.iter().all(|m| m.connection == 2));
    // Reading /a reaches the damage, after the messages before it in time.
    let (mut n, mut failed) = (0, false);
    for m in bag.messages_filtered(|c| c.topic == "/a") {
        match m {
            Ok(m) => {
                assert!(m.time_ns < 20_000_000_000);
                n += 1;
            }
            Err(_) => failed = true,
        }
    }
    assert_eq!((n, failed), (9, true));
    // Nothing wanted: nothing read.
    assert_eq!(bag.messages_filtered(|_| false).count(), 0);
}

#[test]
fn chunks_are_read_lazily_in_time_order() {
    // The last chunk in time is damaged; every earlier message comes first.
    let s = 1_000_000_000;
    let spec = Spec {
        chunks: vec![
            Chunk {
                compression: "lz4",
                msgs: vec![msg(0, 30 * s)],
            },
            Chunk {
                compression: "none",
                msgs: vec![msg(0, s), msg(1, 2 * s)],
            },
            Chunk {
                compression: "bz2",
                msgs: vec![msg(1, 10 * s)],
            },
        ],
        ..rich_spec()
    };
    let mut w = write(&spec);
    let pos = w.chunk_positions[0];
    w.bytes[pos + 70] ^= 0x55;
    let mut bag = open(&w.bytes).expect("opens");
    let (ok, err) = drain(&mut bag);
    assert_eq!(
        ok.iter().map(|m| m.time_ns).collect::<Vec<_>>(),
        [s, 2 * s, 10 * s]
    );
    let err = err.expect("the damaged chunk fails");
    assert_eq!(err.offset(), Some(pos as u64), "{err}");
}

#[test]
fn unknown_connection_is_a_clear_error() {
    let mut spec = rich_spec();
    spec.conns.push(Conn {
        recorded: false,
        ..conn(9, "/ghost")
    });
    spec.chunks[3].msgs.push(msg(9, 22_000_000_000));
    for indexed in [true, false] {
        let w = write(&Spec {
            indexed,
            ..spec.clone()
        });
        let mut bag = open(&w.bytes).expect("opens");
        let (ok, err) = drain(&mut bag);
        assert_eq!(ok.len(), 11, "the messages before the bad chunk");
        match err {
            Some(Error::UnknownConnection { conn: 9, at }) => {
                assert_eq!(at.file_offset(), w.chunk_positions[3] as u64)
            }
            other => panic!("expected UnknownConnection, got {other:?}"),
        }
    }
}

#[test]
fn index_that_disagrees_with_the_chunk_is_an_error() {
    // One message more in the index than in the chunk.
    let w = write(&Spec {
        inflate_count: 1,
        ..rich_spec()
    });
    let mut bag = open(&w.bytes).expect("opens");
    assert_eq!(bag.message_count(), 14, "the index's claim");
    let (ok, err) = drain(&mut bag);
    assert!(ok.len() < 13);
    assert!(matches!(err, Some(Error::IndexMismatch { .. })), "{err:?}");

    // A start time after the chunk's first message.
    let w = write(&Spec {
        shift_start: 1,
        ..rich_spec()
    });
    let (_, err) = drain(&mut open(&w.bytes).expect("opens"));
    assert!(matches!(err, Some(Error::IndexMismatch { .. })), "{err:?}");

    // A count no file of this size could hold: the index is not used.
    let w = write(&Spec {
        inflate_count: 1_000_000,
        ..rich_spec()
    });
    let mut bag = open(&w.bytes).expect("opens");
    assert!(matches!(bag.open_mode(), OpenMode::IndexDamaged(_)));
    assert_eq!(bag.message_count(), 13);
    assert_eq!(drain(&mut bag).0.len(), 13);
}

#[test]
fn not_a_bag_and_other_versions() {
    for (bytes, want) in [
        (&b""[..], "truncated"),
        (b"#ROSB", "truncated"),
        (b"#ROSBAG V2.0\n", "truncated"),
        (b"GIF89a................", "not a ROS1 bag (bad magic)"),
        (
            b"#ROSBAG V1.2\n\x00\x00\x00\x00",
            "unsupported ROS bag version 1.2",
        ),
    ] {
        let err = open(bytes).expect_err("fails");
        assert!(err.to_string().contains(want), "{err}");
    }
    assert!(matches!(open(b"junk junk junk"), Err(Error::NotABag)));
    assert!(matches!(
        open(b"#ROSBAG V1.2\n"),
        Err(Error::UnsupportedVersion { version }) if version == "1.2"
    ));
}

#[test]
fn truncation_at_every_record_boundary_and_random_offsets() {
    let mut rng = XorShift(0x9E37_79B9_7F4A_7C15);
    for indexed in [true, false] {
        let spec = Spec {
            indexed,
            ..rich_spec()
        };
        let w = write(&spec);
        let written = expected_order(&spec);
        let mut cuts: Vec<usize> = w.boundaries.clone();
        cuts.extend(
            w.boundaries
                .iter()
                .flat_map(|&b| [b.saturating_sub(1), b + 1]),
        );
        cuts.extend((0..300).map(|_| rng.below(w.bytes.len())));
        let mut complete = 0;
        for cut in cuts {
            let cut = cut.min(w.bytes.len());
            let clean = !indexed && w.boundaries.contains(&cut);
            let what = format!("indexed {indexed}, cut at {cut}");
            let n = check_honest(&w.bytes[..cut], &written, clean, &what);
            if n == written.len() {
                complete += 1;
            }
        }
        assert!(complete > 0);
        // Cut inside a chunk's data: the error names that chunk's offset.
        let pos = w.chunk_positions[2];
        let mut bag = open(&w.bytes[..pos + 80]).expect("opens");
        let (ok, err) = drain(&mut bag);
        assert_eq!(ok.len(), 8, "chunks 0 and 1");
        let err = err.expect("truncation reported");
        assert!(matches!(err, Error::Truncated { .. }), "{err}");
        assert_eq!(err.offset(), Some(pos as u64), "{err}");
    }
}

#[test]
fn flipped_bytes_never_panic_or_invent_messages() {
    let mut rng = XorShift(0xD1B5_4A32_D192_ED03);
    for indexed in [true, false] {
        let spec = Spec {
            indexed,
            ..rich_spec()
        };
        let w = write(&spec);
        let written = expected_order(&spec);
        for i in 0..400 {
            let mut bytes = w.bytes.clone();
            let flips = 1 + i % 3;
            for _ in 0..flips {
                let at = rng.below(bytes.len());
                bytes[at] ^= (rng.next() % 255 + 1) as u8;
            }
            // A flip in a payload changes a message, so only check that
            // nothing panics, the order holds and no extra messages appear.
            if let Ok(mut bag) = open(&bytes) {
                let declared = bag.message_count();
                let (ok, _) = drain(&mut bag);
                assert!(ok.len() <= written.len(), "flip {i}: {} messages", ok.len());
                assert!(ok.len() as u64 <= declared, "flip {i}: over the index");
                assert!(ok.windows(2).all(|w| w[0].time_ns <= w[1].time_ns));
            }
        }
    }
}

#[test]
fn lengths_past_the_end_and_huge_lengths() {
    let spec = rich_spec();
    let w = write(&spec);
    let written = expected_order(&spec);
    let chunk = w.chunk_positions[1];
    let header_len = u32::from_le_bytes(w.bytes[chunk..chunk + 4].try_into().expect("4")) as usize;
    let data_len_at = chunk + 4 + header_len;
    let size_at = w.bytes[chunk..]
        .windows(5)
        .position(|x| x == b"size=")
        .expect("size")
        + chunk
        + 5;
    let mut cases: Vec<(String, Vec<u8>)> = Vec::new();
    for value in [
        0xFFFF_FFFFu32,
        0x7FFF_FFFF,
        (w.bytes.len() - data_len_at) as u32,
    ] {
        for (what, at) in [
            ("header_len", chunk),
            ("data_len", data_len_at),
            ("size", size_at),
        ] {
            let mut b = w.bytes.clone();
            b[at..at + 4].copy_from_slice(&value.to_le_bytes());
            cases.push((format!("{what} = {value:#x}"), b));
        }
        // The bag header's header_len, and a field length inside it.
        for at in [13, 17] {
            let mut b = w.bytes.clone();
            b[at..at + 4].copy_from_slice(&value.to_le_bytes());
            cases.push((format!("offset {at} = {value:#x}"), b));
        }
    }
    // index_pos past the end, and a chunk_pos past the end.
    let mut b = w.bytes.clone();
    let at = b
        .windows(10)
        .position(|x| x == b"index_pos=")
        .expect("index_pos")
        + 10;
    b[at..at + 8].copy_from_slice(&u64::MAX.to_le_bytes());
    cases.push(("index_pos = max".into(), b));
    let mut b = w.bytes.clone();
    let at = b
        .windows(10)
        .position(|x| x == b"chunk_pos=")
        .expect("chunk_pos")
        + 10;
    b[at..at + 8].copy_from_slice(&(u64::MAX - 3).to_le_bytes());
    cases.push(("chunk_pos = max".into(), b));
    for (what, bytes) in cases {
        check_honest(&bytes, &written, false, &what);
    }
    // The huge uncompressed size of an uncompressed chunk, precisely.
    let mut b = w.bytes.clone();
    b[size_at..size_at + 4].copy_from_slice(&0xFFFF_FFFFu32.to_le_bytes());
    let (_, err) = drain(&mut open(&b).expect("opens"));
    assert!(
        matches!(
            err,
            Some(Error::SizeMismatch {
                declared: 0xFFFF_FFFF,
                ..
            })
        ),
        "{err:?}"
    );
}

#[test]
fn limits_bound_chunk_size() {
    let w = write(&rich_spec());
    let limits = Limits {
        max_chunk_size: 64,
        ..Limits::default()
    };
    let mut bag = Bag::open_with_limits(Cursor::new(w.bytes.clone()), limits).expect("opens");
    let (_, err) = drain(&mut bag);
    assert!(matches!(err, Some(Error::LimitExceeded { .. })), "{err:?}");
}

#[test]
fn error_messages_name_offset_and_record() {
    let w = write(&rich_spec());
    let pos = w.chunk_positions[1];
    let (_, err) = drain(&mut open(&w.bytes[..pos + 100]).expect("opens"));
    let text = err.expect("error").to_string();
    assert!(text.contains(&format!("offset {pos}")), "{text}");
    assert!(text.contains("chunk record (op 0x05)"), "{text}");
}

#[test]
fn empty_bags() {
    let spec = Spec {
        chunks: Vec::new(),
        ..rich_spec()
    };
    for indexed in [true, false] {
        let w = write(&Spec {
            indexed,
            ..spec.clone()
        });
        let mut bag = open(&w.bytes).expect("opens");
        assert_eq!(bag.message_count(), 0);
        assert_eq!(bag.start_ns(), None);
        assert_eq!(bag.messages().count(), 0);
    }
    // A chunk without messages is fine too.
    let w = write(&Spec {
        chunks: vec![Chunk {
            compression: "bz2",
            msgs: Vec::new(),
        }],
        ..rich_spec()
    });
    let mut bag = open(&w.bytes).expect("opens");
    assert_eq!(bag.messages().count(), 0);
}

#[test]
fn mutated_bags_keep_the_readers_promises() {
    // The fuzz target's checks, over deletions, insertions, duplicated
    // ranges and interesting u32 values written at random offsets.
    let mut rng = XorShift(0x2545_F491_4F6C_DD1D);
    let bases = [
        write(&rich_spec()).bytes,
        write(&Spec {
            indexed: false,
            ..rich_spec()
        })
        .bytes,
    ];
    for i in 0..600 {
        let mut b = bases[i % 2].clone();
        for _ in 0..1 + rng.below(3) {
            let at = rng.below(b.len());
            let len = 1 + rng.below(64).min(b.len() - at);
            match rng.below(4) {
                0 => {
                    b.drain(at..(at + len).min(b.len()));
                }
                1 => {
                    let junk: Vec<u8> = (0..len).map(|_| rng.next() as u8).collect();
                    b.splice(at..at, junk);
                }
                2 => {
                    let copy = b[at..(at + len).min(b.len())].to_vec();
                    let to = rng.below(b.len());
                    b.splice(to..to, copy);
                }
                _ => {
                    let values = [0, 1, 4, 0x7FFF_FFFF, 0xFFFF_FFFF, 4096, 0x8000_0000];
                    let v: u32 = values[rng.below(values.len())];
                    let at = at.min(b.len().saturating_sub(4));
                    if b.len() >= 4 {
                        b[at..at + 4].copy_from_slice(&v.to_le_bytes());
                    }
                }
            }
            if b.is_empty() {
                break;
            }
        }
        let Ok(mut bag) = open(&b) else { continue };
        let declared = bag.message_count();
        let (ok, _) = drain(&mut bag);
        assert!(
            ok.len() as u64 <= declared,
            "mutation {i}: {} > {declared}",
            ok.len()
        );
        assert!(
            ok.windows(2).all(|w| w[0].time_ns <= w[1].time_ns),
            "mutation {i}"
        );
        let _ = bag.load_chunk_headers();
    }
}
