//! Damaged and hostile input: truncation at every record boundary and at random offsets,
//! flipped bytes, lengths pointing past the end, huge lengths, empty files, garbage with the
//! right extension, broken bag folders. Each must give a clear error or an honest partial read:
//! no panic, no hang, and never more messages than the intact file holds.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::path::{Path, PathBuf};
use std::sync::Arc;

use quovla_logs::{Log, MemorySource, OpenOptions};
use quovla_testkit::TempDir;

/// The shared samples folder, or `None` with a note (a failure under CI).
fn samples() -> Option<PathBuf> {
    quovla_testkit::samples()
}

/// xorshift64*: deterministic, no dependency.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
}

/// Messages read before the first error, and whether an error came.
fn read_all_mcap(bytes: &[u8]) -> (u64, bool) {
    let source = Arc::new(MemorySource(bytes.to_vec().into()));
    let log = match Log::from_mcap_source(Path::new("mem.mcap"), source, &OpenOptions::default()) {
        Ok(log) => log,
        Err(e) => {
            assert!(!e.to_string().is_empty());
            return (0, true);
        }
    };
    let mut count = 0;
    let stream = match log.messages() {
        Ok(s) => s,
        Err(_) => return (0, true),
    };
    for m in stream {
        match m {
            Ok(_) => count += 1,
            Err(e) => {
                let text = e.to_string();
                assert!(
                    text.contains("mem.mcap"),
                    "error does not name the file: {text}"
                );
                return (count, true);
            }
        }
    }
    (count, false)
}

/// Offsets where records start (after the magic), by walking opcode + length prefixes.
fn record_boundaries(bytes: &[u8]) -> Vec<usize> {
    let mut out = vec![8];
    let mut pos = 8;
    while pos + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[pos + 1..pos + 9].try_into().unwrap()) as usize;
        pos += 9 + len;
        if pos > bytes.len() {
            break;
        }
        out.push(pos);
    }
    out
}

#[test]
fn mcap_truncated_anywhere_reads_honestly() {
    let Some(dir) = samples() else { return };
    for name in ["mcap-crate/compressed.mcap", "mcap-crate/uncompressed.mcap"] {
        let bytes = std::fs::read(dir.join(name)).unwrap();
        let (full, error) = read_all_mcap(&bytes);
        assert!(
            !error && full == 826,
            "{name}: intact file reads {full} messages"
        );
        let mut cuts = record_boundaries(&bytes);
        // A cut inside the summary section loses no message: all must still be read.
        let data_end = *cuts.iter().find(|&&b| bytes[b] == 0x0f).unwrap();
        let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
        for _ in 0..60 {
            cuts.push(rng.below(bytes.len() as u64) as usize);
        }
        for cut in cuts {
            if cut >= bytes.len() {
                continue;
            }
            let (count, error) = read_all_mcap(&bytes[..cut]);
            assert!(
                count <= full,
                "{name} cut at {cut}: {count} > {full} messages"
            );
            if cut > data_end {
                assert_eq!(count, full, "{name} cut at {cut}, in the summary section");
            } else {
                assert!(
                    error,
                    "{name} cut at {cut}: read {count} messages and reported no damage"
                );
            }
        }
    }
}

#[test]
fn mcap_flipped_bytes_never_invent_messages() {
    let Some(dir) = samples() else { return };
    for name in ["mcap-crate/compressed.mcap", "mcap-crate/uncompressed.mcap"] {
        let bytes = std::fs::read(dir.join(name)).unwrap();
        let (full, _) = read_all_mcap(&bytes);
        let mut rng = Rng(42);
        for _ in 0..300 {
            let mut damaged = bytes.clone();
            let at = rng.below(bytes.len() as u64) as usize;
            damaged[at] ^= 1 << rng.below(8);
            let (count, _) = read_all_mcap(&damaged);
            assert!(count <= full, "{name} flip at {at}: {count} > {full}");
        }
    }
}

#[test]
fn mcap_hostile_lengths_are_refused_without_allocating() {
    let Some(dir) = samples() else { return };
    let bytes = std::fs::read(dir.join("mcap-crate/compressed.mcap")).unwrap();
    let boundaries = record_boundaries(&bytes);
    for &at in boundaries.iter().take(40) {
        for huge in [u64::MAX, u64::MAX / 2, 1 << 40, (bytes.len() - at) as u64] {
            let mut damaged = bytes.clone();
            if at + 9 > damaged.len() {
                continue;
            }
            damaged[at + 1..at + 9].copy_from_slice(&huge.to_le_bytes());
            let (count, _) = read_all_mcap(&damaged);
            assert!(count <= 826);
        }
    }
}

#[test]
fn mcap_without_summary_or_with_broken_summary_still_reads() {
    let Some(dir) = samples() else { return };
    let bytes = std::fs::read(dir.join("mcap-crate/compressed.mcap")).unwrap();
    // Break the footer's summary offset: the walk must take over and read everything.
    let footer = bytes.len() - 8 - 29;
    let mut broken = bytes.clone();
    broken[footer + 9..footer + 17].copy_from_slice(&(bytes.len() as u64 * 3).to_le_bytes());
    let log = Log::from_mcap_source(
        Path::new("broken.mcap"),
        Arc::new(MemorySource(broken.into())),
        &OpenOptions::default(),
    )
    .unwrap();
    assert!(!log.details().indexed);
    let n = log.messages().unwrap().filter(|m| m.is_ok()).count();
    assert_eq!(n, 826);
}

fn open_and_read(path: &Path) -> Result<u64, String> {
    let log = quovla_logs::open(path).map_err(|e| e.to_string())?;
    let summary = quovla_logs::summarize(&log).map_err(|e| e.to_string())?;
    match summary.error {
        Some(e) => Err(e),
        None => Ok(summary.message_count),
    }
}

#[test]
fn empty_and_garbage_files_are_clear_errors() {
    let tmp = TempDir::new("damage-garbage");
    let dir = tmp.path();
    let mut rng = Rng(7);
    let garbage: Vec<u8> = (0..4096).map(|_| rng.next() as u8).collect();
    for ext in ["mcap", "bag", "db3"] {
        let empty = dir.join(format!("empty.{ext}"));
        std::fs::write(&empty, b"").unwrap();
        let e = open_and_read(&empty).unwrap_err();
        assert!(e.contains("empty"), "{e}");
        let junk = dir.join(format!("junk.{ext}"));
        std::fs::write(&junk, &garbage).unwrap();
        let e = open_and_read(&junk).unwrap_err();
        assert!(e.contains("junk"), "{e}");
    }
    // Right magic, then garbage.
    for magic in [
        &b"\x89MCAP0\r\n"[..],
        b"#ROSBAG V2.0\n",
        b"SQLite format 3\0",
    ] {
        let mut bytes = magic.to_vec();
        bytes.extend_from_slice(&garbage);
        let path = dir.join("magic-then-junk");
        std::fs::write(&path, &bytes).unwrap();
        assert!(open_and_read(&path).is_err());
    }
}

#[test]
fn broken_bag_folders_are_clear_errors() {
    let Some(samples) = samples() else { return };
    let source = samples.join("rosbag2/rosbag2_tests/resources/sqlite3/cdr_test");
    let tmp = TempDir::new("damage-folders");
    let dir = tmp.path();
    let bag = dir.join("bag");
    std::fs::create_dir_all(&bag).unwrap();
    std::fs::copy(source.join("cdr_test_0.db3"), bag.join("cdr_test_0.db3")).unwrap();
    let good = std::fs::read_to_string(source.join("metadata.yaml")).unwrap();

    let e = open_and_read(&bag).unwrap_err();
    assert!(e.contains("metadata.yaml"), "{e}");

    let cases: Vec<(&str, String)> = vec![
        ("not yaml", "{{{{ : [".to_string()),
        ("not rosbag2", "hello: world\n".to_string()),
        ("future version", good.replace("version: 7", "version: 99")),
        ("missing file", good.replace("cdr_test_0.db3", "nope.db3")),
        (
            "bad compression",
            good.replace("compression_format: \"\"", "compression_format: \"lzma\"")
                .replace("compression_mode: \"\"", "compression_mode: \"FILE\""),
        ),
        ("", String::new()),
    ];
    for (what, text) in cases {
        std::fs::write(bag.join("metadata.yaml"), &text).unwrap();
        let result = open_and_read(&bag);
        if what == "future version" && !good.contains("version: 7") {
            continue;
        }
        let e = result.expect_err(what);
        assert!(
            e.contains("metadata.yaml") || e.contains("nope.db3"),
            "{what}: {e}"
        );
    }

    // A truncated .db3: SQLite's error, named, no panic.
    std::fs::write(bag.join("metadata.yaml"), &good).unwrap();
    let db = std::fs::read(source.join("cdr_test_0.db3")).unwrap();
    for cut in [100, 1024, db.len() / 2, db.len() - 1] {
        std::fs::write(bag.join("cdr_test_0.db3"), &db[..cut]).unwrap();
        if let Ok(n) = open_and_read(&bag) {
            assert!(n <= 7, "cut at {cut}: {n} messages");
        }
    }
}

/// Split bags (`_0`, `_1`, …) read as one stream, topics unified across files, in time order
/// whatever the order of `relative_file_paths`.
#[test]
fn split_bags_merge_into_one_stream() {
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/ros2");
    let tmp = TempDir::new("damage-split");
    let dir = tmp.path();
    let bag = dir.join("split");
    std::fs::create_dir_all(&bag).unwrap();
    // Episode 1 is later than episode 0; list it first to check ordering does not trust it.
    std::fs::copy(
        fixtures.join("episode_001/episode_001.db3"),
        bag.join("split_0.db3"),
    )
    .unwrap();
    std::fs::copy(
        fixtures.join("episode_000/episode_000.db3"),
        bag.join("split_1.db3"),
    )
    .unwrap();
    let meta = std::fs::read_to_string(fixtures.join("episode_000/metadata.yaml")).unwrap();
    let meta = meta.replace("- episode_000.db3", "- split_0.db3\n  - split_1.db3");
    assert!(
        meta.contains("split_1.db3"),
        "fixture metadata layout changed:\n{meta}"
    );
    std::fs::write(bag.join("metadata.yaml"), meta).unwrap();
    let log = quovla_logs::open(&bag).unwrap();
    assert_eq!(log.details().files.len(), 2);
    let summary = quovla_logs::summarize(&log).unwrap();
    assert_eq!(summary.message_count, 2 * 561);
    assert_eq!(summary.topics.len(), 5);
    let mut last = 0;
    for m in log.messages().unwrap() {
        let m = m.unwrap();
        assert!(m.log_time_ns >= last);
        last = m.log_time_ns;
    }
}
