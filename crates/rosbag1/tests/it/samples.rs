//! Reads the rosbag.js sample bags (written by ROS1 `rosbag`) and checks
//! every topic's message count, first and last time against
//! `shared/samples/expected.json`, written by an independent reader.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use quovla_rosbag1::{Bag, Compression, Error, OpenMode, RawMessage};

const SAMPLES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/samples/");

const FILES: [&str; 5] = [
    "example.bag",
    "example-bz2.bag",
    "example-lz4.bag",
    "example-unsorted-chunks.bag",
    "no-messages.bag",
];

/// The sample folder, or `None` (with a note) where this checkout has none; under CI a
/// missing folder fails (quovla_testkit::prerequisite).
fn samples() -> Option<PathBuf> {
    quovla_testkit::sample("rosbag.js")
}

fn read(dir: &Path, name: &str) -> Vec<u8> {
    std::fs::read(dir.join(name)).expect("sample bag is readable")
}

/// Per topic: count, first time, last time, type as the expected file
/// writes it.
type Expected = BTreeMap<String, (u64, u64, u64, String)>;

fn expected(name: &str) -> Expected {
    let text =
        std::fs::read_to_string(Path::new(SAMPLES).join("expected.json")).expect("expected.json");
    let json: serde_json::Value = serde_json::from_str(&text).expect("expected.json is JSON");
    let topics = json[format!("rosbag.js/{name}")]["topics"]
        .as_object()
        .expect("topics for the bag")
        .clone();
    topics
        .into_iter()
        .map(|(topic, v)| {
            let n = |k: &str| v[k].as_u64().expect("a number");
            let ty = v["type"].as_str().expect("a type").to_owned();
            (topic, (n("count"), n("first_ns"), n("last_ns"), ty))
        })
        .collect()
}

/// Drains the iterator; panics on an error.
fn all_messages<R: std::io::Read + std::io::Seek>(bag: &mut Bag<R>) -> Vec<RawMessage> {
    bag.messages()
        .collect::<Result<Vec<_>, Error>>()
        .expect("the sample bag reads without error")
}

/// What the bag's messages say per topic, in the shape of [`Expected`].
fn observed<R>(bag: &Bag<R>, messages: &[RawMessage]) -> Expected {
    let mut out = Expected::new();
    for m in messages {
        let c = bag.connection(m.connection).expect("known connection");
        // The Python reader writes `pkg/msg/Type`; the bag says `pkg/Type`.
        let (pkg, name) = c.message_type.split_once('/').expect("pkg/Type");
        let ty = format!("{pkg}/msg/{name}");
        let e = out
            .entry(c.topic.clone())
            .or_insert((0, u64::MAX, 0, ty.clone()));
        assert_eq!(e.3, ty, "one type per topic");
        e.0 += 1;
        e.1 = e.1.min(m.time_ns);
        e.2 = e.2.max(m.time_ns);
    }
    out
}

fn assert_time_ordered(messages: &[RawMessage]) {
    for w in messages.windows(2) {
        assert!(
            w[0].time_ns <= w[1].time_ns,
            "out of order: {} then {}",
            w[0].time_ns,
            w[1].time_ns
        );
    }
}

/// A copy of the bag with the bag header's `index_pos` set to 0, as in a
/// bag whose recorder was killed: the reader has to scan.
fn unindexed(bytes: &[u8]) -> Vec<u8> {
    let mut out = bytes.to_vec();
    let key = b"index_pos=";
    let at = out
        .windows(key.len())
        .position(|w| w == key)
        .expect("index_pos field")
        + key.len();
    out[at..at + 8].fill(0);
    out
}

#[test]
fn sample_bags_match_expected_counts_and_times() {
    let Some(dir) = samples() else { return };
    for name in FILES {
        let bytes = read(&dir, name);
        let mut bag = Bag::open(Cursor::new(bytes.clone())).expect("opens");
        assert!(bag.is_indexed(), "{name}: {}", bag.open_mode());
        assert!(bag.damage().is_none());
        let messages = all_messages(&mut bag);
        assert_time_ordered(&messages);
        let want = expected(name);
        assert_eq!(observed(&bag, &messages), want, "{name}");

        // The index's counts and time range agree with the messages.
        assert_eq!(bag.message_count(), messages.len() as u64, "{name}");
        for c in bag.connections() {
            let n = messages.iter().filter(|m| m.connection == c.id).count() as u64;
            assert_eq!(bag.message_count_for(c.id), n, "{name} conn {}", c.id);
        }
        assert_eq!(bag.start_ns(), messages.first().map(|m| m.time_ns));
        assert_eq!(bag.end_ns(), messages.last().map(|m| m.time_ns));

        // Scanning (no index) finds the same connections and messages.
        let mut scanned = Bag::open(Cursor::new(unindexed(&bytes))).expect("opens unindexed");
        assert!(matches!(scanned.open_mode(), OpenMode::NotIndexed));
        assert!(scanned.damage().is_none());
        assert_eq!(scanned.connections(), bag.connections(), "{name}");
        assert_eq!(scanned.message_count(), bag.message_count(), "{name}");
        assert_eq!(all_messages(&mut scanned), messages, "{name} scanned");
    }
}

#[test]
fn sample_bag_details() {
    let Some(dir) = samples() else { return };
    for (name, compression) in [
        ("example.bag", Compression::None),
        ("example-bz2.bag", Compression::Bz2),
        ("example-lz4.bag", Compression::Lz4),
    ] {
        let mut bag = Bag::open(Cursor::new(read(&dir, name))).expect("opens");
        // example.bag has three publishers on /rosout and two on /tf; the
        // compressed copies were re-recorded with one each.
        let rosouts = bag
            .connections()
            .iter()
            .filter(|c| c.topic == "/rosout")
            .count();
        let expect = if compression == Compression::None {
            (12, 3)
        } else {
            (9, 1)
        };
        assert_eq!((bag.connections().len(), rosouts), expect, "{name}");
        assert!(bag.chunks().iter().all(|c| c.compression.is_none()));
        bag.load_chunk_headers().expect("chunk headers");
        assert!(bag
            .chunks()
            .iter()
            .all(|c| c.compression == Some(compression) && c.uncompressed_size.is_some()));
        let rosout = bag
            .connections()
            .iter()
            .find(|c| c.topic == "/rosout")
            .expect("/rosout");
        assert_eq!(rosout.message_type, "rosgraph_msgs/Log");
        assert_eq!(rosout.md5sum.len(), 32);
        assert!(rosout.message_definition.contains("byte DEBUG"));
        if compression == Compression::None {
            assert_eq!(
                rosout.callerid.as_deref(),
                Some("/record_1396293886837508126")
            );
        }
        let tf_static = bag
            .connections()
            .iter()
            .find(|c| c.topic == "/tf_static")
            .expect("/tf_static");
        // Only the uncompressed copy records `latching` (and `callerid`).
        assert_eq!(tf_static.latching, compression == Compression::None);
        let pose_latched = bag
            .connections()
            .iter()
            .any(|c| c.topic == "/turtle1/pose" && c.latching);
        assert!(!pose_latched);

        // Topic selection: only the wanted connection, same count as the index.
        let pose: Vec<u32> = bag
            .connections()
            .iter()
            .filter(|c| c.topic == "/turtle1/pose")
            .map(|c| c.id)
            .collect();
        let n = bag
            .messages_filtered(|c| c.topic == "/turtle1/pose")
            .map(|m| {
                let m = m.expect("reads");
                assert!(pose.contains(&m.connection));
            })
            .count();
        assert_eq!(n, 1344, "{name}");
    }
}

#[test]
fn unsorted_chunks_come_out_in_time_order() {
    let Some(dir) = samples() else { return };
    let mut bag = Bag::open(Cursor::new(read(&dir, "example-unsorted-chunks.bag"))).expect("opens");
    let starts: Vec<u64> = bag.chunks().iter().map(|c| c.start_ns).collect();
    assert_eq!(starts, [2_000_000_000, 3_000_000_000, 1_000_000_000]);
    let times: Vec<u64> = all_messages(&mut bag).iter().map(|m| m.time_ns).collect();
    assert_eq!(times, [1_000_000_000, 2_000_000_000, 3_000_000_000]);
}

/// Every message a damaged copy yields must be one of the original's.
fn assert_honest_partial(original: &[RawMessage], bytes: Vec<u8>, what: &str) {
    let Ok(mut bag) = Bag::open(Cursor::new(bytes)) else {
        return;
    };
    let mut remaining: BTreeMap<(u64, u32, bytes::Bytes), usize> = BTreeMap::new();
    for m in original {
        *remaining
            .entry((m.time_ns, m.connection, m.data.clone()))
            .or_default() += 1;
    }
    let mut last = 0;
    let mut ok = 0;
    let mut failed = false;
    for m in bag.messages() {
        match m {
            Ok(m) => {
                assert!(!failed, "{what}: a message after an error");
                assert!(m.time_ns >= last, "{what}: out of order");
                last = m.time_ns;
                let n = remaining
                    .get_mut(&(m.time_ns, m.connection, m.data.clone()))
                    .unwrap_or_else(|| panic!("{what}: a message the bag does not hold"));
                assert!(*n > 0, "{what}: a message yielded twice");
                *n -= 1;
                ok += 1;
            }
            Err(_) => failed = true,
        }
    }
    assert!(
        ok == original.len() || failed,
        "{what}: {ok} of {} messages and no error",
        original.len()
    );
}

#[test]
fn truncated_sample_bags_read_honestly() {
    let Some(dir) = samples() else { return };
    for name in ["example.bag", "example-lz4.bag"] {
        let bytes = read(&dir, name);
        let original = all_messages(&mut Bag::open(Cursor::new(bytes.clone())).expect("opens"));
        let len = bytes.len();
        for i in 0..24 {
            let cut = len * i / 24 + i * 7;
            assert_honest_partial(
                &original,
                bytes[..cut.min(len)].to_vec(),
                &format!("{name} cut at {cut}"),
            );
        }
    }
}
