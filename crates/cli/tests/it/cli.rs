//! The `quovla` binary as users and scripts see it: exit codes (0 ok, 1 bad input, 2 usage),
//! the JSON contracts of DESIGN §2, topic filters, and `--msg-path` for bags without
//! definitions.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::process::Output;

use quovla_testkit::TempDir;

use crate::common::{quovla, repo};

fn fixture(rel: &str) -> String {
    repo().join("fixtures").join(rel).display().to_string()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn usage_errors_exit_2_and_help_exits_0() {
    assert_eq!(quovla(&[]).status.code(), Some(2));
    assert_eq!(quovla(&["inspect"]).status.code(), Some(2));
    assert_eq!(quovla(&["inspect", "x", "--bogus"]).status.code(), Some(2));
    assert_eq!(quovla(&["frobnicate"]).status.code(), Some(2));
    for args in [&["--help"][..], &["inspect", "--help"], &["cat", "--help"]] {
        let o = quovla(args);
        assert_eq!(o.status.code(), Some(0), "{args:?}");
        assert!(stdout(&o).contains("Usage"), "{args:?}");
    }
}

#[test]
fn bad_input_exits_1_naming_the_file() {
    let scratch = TempDir::new("cli-bad");
    let dir = scratch.path();
    let junk = dir.join("junk.mcap");
    std::fs::write(&junk, b"this is not a log at all").unwrap();
    let missing = dir.join("missing.bag");
    for path in [&junk, &missing] {
        for cmd in ["inspect", "cat"] {
            let o = quovla(&[cmd, &path.display().to_string()]);
            assert_eq!(o.status.code(), Some(1), "{cmd} {}", path.display());
            let err = stderr(&o);
            assert!(err.contains(&path.display().to_string()), "{err}");
            assert!(!err.contains("panicked"), "{err}");
        }
    }
    // A library error that prints its source and exposes it as `source()` too: said once.
    let missing_config = dir.join("missing.toml");
    let o = quovla(&[
        "convert",
        "--config",
        &missing_config.display().to_string(),
        "--output",
        &dir.join("out").display().to_string(),
        &dir.display().to_string(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(err.contains("missing.toml"), "{err}");
    let os_error = "(os error 2)";
    assert_eq!(err.matches(os_error).count(), 1, "{err}");
    // Truncated MCAP: partial counts on stdout, the damage on stderr, exit 1.
    let bytes = std::fs::read(fixture("mcap/episode_000.mcap")).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let o = quovla(&["inspect", "--json", &cut.display().to_string()]);
    assert_eq!(o.status.code(), Some(1));
    let doc: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert!(doc["message_count"].as_u64().unwrap() < 384);
    assert!(stderr(&o).contains("damaged"), "{}", stderr(&o));
}

#[test]
fn inspect_json_has_the_contract_fields_for_every_format() {
    for (rel, format, count) in [
        ("mcap/episode_000.mcap", "mcap", 384),
        ("ros2/episode_000", "ros2-sqlite3", 561),
        ("ros2/episode_000/episode_000.db3", "ros2-sqlite3", 561),
        ("ros1/episode_000.bag", "ros1", 381),
    ] {
        let o = quovla(&["inspect", &fixture(rel), "--json"]);
        assert_eq!(o.status.code(), Some(0), "{rel}: {}", stderr(&o));
        let doc: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        let keys: Vec<&str> = doc
            .as_object()
            .unwrap()
            .keys()
            .map(|k| k.as_str())
            .collect();
        let mut want = vec![
            "end_ns",
            "format",
            "message_count",
            "path",
            "start_ns",
            "topics",
        ];
        want.sort();
        let mut keys_sorted = keys.clone();
        keys_sorted.sort();
        assert_eq!(keys_sorted, want, "{rel}");
        assert_eq!(doc["format"], format, "{rel}");
        assert_eq!(doc["message_count"], count, "{rel}");
        let topics = doc["topics"].as_array().unwrap();
        assert_eq!(topics.len(), 5, "{rel}");
        let sum: u64 = topics.iter().map(|t| t["count"].as_u64().unwrap()).sum();
        assert_eq!(sum, count, "{rel}");
        for t in topics {
            for key in [
                "name",
                "type",
                "encoding",
                "count",
                "first_ns",
                "last_ns",
                "frequency_hz",
            ] {
                assert!(t.get(key).is_some(), "{rel}: topic lacks {key}");
            }
            assert!(t["first_ns"].as_u64() >= doc["start_ns"].as_u64());
            assert!(t["last_ns"].as_u64() <= doc["end_ns"].as_u64());
        }
        let joints = topics
            .iter()
            .find(|t| t["name"] == "/joint_states")
            .unwrap();
        let hz = joints["frequency_hz"].as_f64().unwrap();
        assert!((45.0..=105.0).contains(&hz), "{rel}: joint rate {hz}");
        let human = quovla(&["inspect", &fixture(rel)]);
        assert_eq!(human.status.code(), Some(0));
        assert!(stdout(&human).contains("/camera/wrist/compressed"));
    }
}

#[test]
fn cat_filters_topics_and_prints_one_object_per_line_in_time_order() {
    let o = quovla(&[
        "cat",
        &fixture("ros1/episode_001.bag"),
        "--topic",
        "/task",
        "--topic",
        "/arm/command",
        "--json",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let lines: Vec<serde_json::Value> = stdout(&o)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 81);
    let mut last = 0;
    for l in &lines {
        let t = l["log_time_ns"].as_u64().unwrap();
        assert!(t >= last);
        last = t;
        assert!(l["topic"] == "/task" || l["topic"] == "/arm/command");
    }
    assert_eq!(lines[0]["topic"], "/task");
    assert_eq!(lines[0]["type"], "std_msgs/String");
    assert!(
        lines[0]["message"]["data"]
            .as_str()
            .unwrap()
            .contains("gripper")
            || lines[0]["message"]["data"]
                .as_str()
                .unwrap()
                .contains("block")
    );
    let command = &lines[1]["message"];
    assert_eq!(lines[1]["type"], "quovla_msgs/ArmCommand");
    assert_eq!(command["joint_targets"].as_array().unwrap().len(), 6);
    assert!(command["header"]["stamp"]["sec"].as_u64().is_some());
    // The human form prints the same messages, one per line.
    let human = quovla(&["cat", &fixture("ros1/episode_001.bag"), "--topic", "/task"]);
    assert_eq!(stdout(&human).lines().count(), 1);
}

#[test]
fn images_come_out_as_base64_bytes() {
    let o = quovla(&[
        "cat",
        &fixture("mcap/episode_002.mcap"),
        "--topic",
        "/camera/image_raw",
        "--json",
    ]);
    let first: serde_json::Value =
        serde_json::from_str(stdout(&o).lines().next().unwrap()).unwrap();
    let image = &first["message"];
    assert_eq!(image["encoding"], "rgb8");
    let b64 = image["data"]["base64"].as_str().unwrap();
    assert_eq!(b64.len(), (80 * 60 * 3usize).div_ceil(3) * 4);
}

/// A ROS2 bag without `message_definitions` (as Foxy/Galactic write them) needs `--msg-path`.
#[test]
fn bags_without_definitions_need_msg_path() {
    let scratch = TempDir::new("cli-foxy");
    let dir = scratch.path();
    let bag = dir.join("bag");
    std::fs::create_dir_all(&bag).unwrap();
    let src = repo().join("fixtures/ros2/episode_000");
    std::fs::copy(src.join("metadata.yaml"), bag.join("metadata.yaml")).unwrap();
    std::fs::copy(src.join("episode_000.db3"), bag.join("episode_000.db3")).unwrap();
    let conn = rusqlite::Connection::open(bag.join("episode_000.db3")).unwrap();
    conn.execute_batch("DROP TABLE message_definitions;")
        .unwrap();
    drop(conn);
    let bag_arg = bag.display().to_string();

    let o = quovla(&["cat", &bag_arg, "--topic", "/arm/command", "--json"]);
    assert_eq!(o.status.code(), Some(1));
    let err = stderr(&o);
    assert!(
        err.contains("quovla_msgs/msg/ArmCommand") && err.contains("--msg-path"),
        "{err}"
    );

    // A msg folder with the custom type and the standard ones it uses.
    let msgs = dir.join("msgs");
    for (pkg, name, text) in [
        (
            "std_msgs",
            "Header",
            "builtin_interfaces/Time stamp\nstring frame_id\n",
        ),
        ("builtin_interfaces", "Time", "int32 sec\nuint32 nanosec\n"),
    ] {
        let d = msgs.join(pkg).join("msg");
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join(format!("{name}.msg")), text).unwrap();
    }
    let msg_dir = msgs.display().to_string();
    let fixtures_msg = repo().join("fixtures/msg").display().to_string();
    let o = quovla(&[
        "cat",
        &bag_arg,
        "--topic",
        "/arm/command",
        "--json",
        "--msg-path",
        &fixtures_msg,
        "--msg-path",
        &msg_dir,
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let first: serde_json::Value =
        serde_json::from_str(stdout(&o).lines().next().unwrap()).unwrap();
    assert!(first["message"]["header"]["stamp"]["nanosec"]
        .as_u64()
        .is_some());
    assert_eq!(
        first["message"]["joint_targets"].as_array().unwrap().len(),
        6
    );
    // Same values as with the embedded definitions.
    let embedded = quovla(&[
        "cat",
        &fixture("ros2/episode_000"),
        "--topic",
        "/arm/command",
        "--json",
    ]);
    assert_eq!(stdout(&embedded), stdout(&o));
}
