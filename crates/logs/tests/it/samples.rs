//! Every log in `../shared/samples/` read by quovla must match what independent readers
//! (Python `mcap`, `rosbags`, `sqlite3`) report in `expected.json`: topics, types, counts, first
//! and last log times exactly; files listed with an error must fail, not succeed silently.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::collections::BTreeMap;
use std::path::PathBuf;

/// The shared samples folder (with `expected.json`), or `None` with a note (a failure under
/// CI).
fn samples_dir() -> Option<PathBuf> {
    quovla_testkit::samples()
}

/// ROS1 bags name types `pkg/Type`; the Python readers report `pkg/msg/Type`.
fn normalize_type(t: &str) -> String {
    match t.split_once('/') {
        Some((pkg, rest)) if !rest.contains('/') => format!("{pkg}/msg/{rest}"),
        _ => t.to_string(),
    }
}

#[test]
fn every_sample_matches_independent_readers() {
    let Some(dir) = samples_dir() else { return };
    let expected: BTreeMap<String, serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    let mut failures = Vec::new();
    let mut checked = 0;
    for (name, want) in &expected {
        let path = dir.join(name);
        let result = quovla_logs::open(&path).and_then(|log| quovla_logs::summarize(&log));
        checked += 1;
        if let Some(error) = want.get("error") {
            match result {
                Err(_) => {}
                Ok(summary) if summary.error.is_some() => {}
                Ok(summary) => failures.push(format!(
                    "{name}: expected an error like {error}, but read {} messages cleanly",
                    summary.message_count
                )),
            }
            continue;
        }
        let summary = match result {
            Ok(s) => s,
            Err(e) => {
                failures.push(format!("{name}: {e}"));
                continue;
            }
        };
        if let Some(e) = &summary.error {
            failures.push(format!("{name}: damaged read: {e}"));
        }
        let want_topics = want["topics"].as_object().unwrap();
        let got: BTreeMap<&str, &quovla_logs::TopicSummary> = summary
            .topics
            .iter()
            .map(|t| (t.name.as_str(), t))
            .collect();
        // Python `mcap` lists only channels with messages; we also list declared topics
        // without any (as `ros2 bag info` does), which must then have a count of 0.
        for (topic, t) in &got {
            if !want_topics.contains_key(*topic) && t.count != 0 {
                failures.push(format!(
                    "{name}: unexpected topic {topic} with {} messages",
                    t.count
                ));
            }
        }
        for (topic, w) in want_topics {
            let Some(t) = got.get(topic.as_str()) else {
                failures.push(format!("{name}: topic {topic} missing"));
                continue;
            };
            let check = |what: &str, ok: bool, got: String, want: &serde_json::Value| {
                if ok {
                    None
                } else {
                    Some(format!("{name} {topic}: {what} is {got}, expected {want}"))
                }
            };
            failures.extend(
                [
                    check(
                        "count",
                        w["count"].as_u64() == Some(t.count),
                        t.count.to_string(),
                        &w["count"],
                    ),
                    check(
                        "first_ns",
                        w["first_ns"].as_u64() == t.first_ns,
                        format!("{:?}", t.first_ns),
                        &w["first_ns"],
                    ),
                    check(
                        "last_ns",
                        w["last_ns"].as_u64() == t.last_ns,
                        format!("{:?}", t.last_ns),
                        &w["last_ns"],
                    ),
                    check(
                        "type",
                        w["type"].as_str().map(normalize_type)
                            == Some(normalize_type(&t.message_type)),
                        t.message_type.clone(),
                        &w["type"],
                    ),
                ]
                .into_iter()
                .flatten(),
            );
        }
    }
    assert!(checked >= 15, "expected.json lists {checked} logs");
    assert!(
        failures.is_empty(),
        "{} mismatches:\n{}",
        failures.len(),
        failures.join("\n")
    );
}

#[test]
fn messages_come_out_in_log_time_order() {
    let Some(dir) = samples_dir() else { return };
    for name in [
        "rosbag.js/example-unsorted-chunks.bag",
        "rosbag.js/example-lz4.bag",
        "mcap-crate/compressed.mcap",
        "rosbags-rs/test_bag_mcap",
        "rosbag2/rosbag2_py/test/resources/sqlite3/talker",
    ] {
        let log = quovla_logs::open(&dir.join(name)).unwrap();
        let mut last = 0;
        let mut n = 0;
        for m in log.messages().unwrap() {
            let m = m.unwrap();
            assert!(
                m.log_time_ns >= last,
                "{name}: time went back at message {n}"
            );
            last = m.log_time_ns;
            n += 1;
        }
        assert!(n > 0, "{name}: no messages");
    }
}

#[test]
fn wal_mode_db3_is_opened_without_writing_beside_it() {
    let Some(dir) = samples_dir() else { return };
    let source = dir.join("rosbag2/rosbag2_py/test/resources/sqlite3/talker");
    let tmp = quovla_testkit::TempDir::new("logs-wal");
    let temp = tmp.path();
    for f in ["metadata.yaml", "talker.db3"] {
        std::fs::copy(source.join(f), temp.join(f)).unwrap();
    }
    let log = quovla_logs::open(temp).unwrap();
    let summary = quovla_logs::summarize(&log).unwrap();
    assert_eq!(summary.message_count, 20);
    drop(log);
    let mut names: Vec<String> = std::fs::read_dir(temp)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["metadata.yaml", "talker.db3"],
        "sqlite wrote files beside the bag"
    );
}
