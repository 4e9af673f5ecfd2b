//! `quovla init`: the drafted config runs as is (init, then convert, then validate) on every
//! fixture format and on the shared samples that hold something to convert; on the fixtures it
//! picks the same frames and numbers as the committed fixtures/convert.toml; logs with nothing
//! to convert and damaged logs fail with a clear error.
#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::Output;

use quovla_dataset::{Dataset, ReadOptions};
use quovla_testkit::TempDir;

use crate::common::{quovla, repo};

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn assert_ok(what: &str, o: &Output) {
    assert!(
        o.status.success(),
        "{what}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// init, then convert with the draft, then validate --deep; returns the dataset folder.
fn init_convert_validate(scratch: &TempDir, tag: &str, logs: &[&Path]) -> std::path::PathBuf {
    let config = scratch.join(format!("{tag}.toml"));
    let out = scratch.join(tag);
    let mut args = vec!["init".to_string()];
    args.extend(logs.iter().map(|p| s(p)));
    args.extend(["--output".into(), s(&config)]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    assert_ok(&format!("init {tag}"), &quovla(&args));
    let mut args = vec![
        "convert".to_string(),
        "--config".into(),
        s(&config),
        "--output".into(),
        s(&out),
        "--quiet".into(),
    ];
    args.extend(logs.iter().map(|p| s(p)));
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    assert_ok(
        &format!(
            "convert {tag} with\n{}",
            std::fs::read_to_string(&config).unwrap()
        ),
        &quovla(&args),
    );
    let o = quovla(&["validate", &s(&out), "--deep"]);
    assert_ok(
        &format!("validate {tag}: {}", String::from_utf8_lossy(&o.stdout)),
        &o,
    );
    out
}

#[test]
fn drafts_run_as_is_on_every_fixture_format_and_the_shared_samples() {
    let scratch = TempDir::new("init-runs");
    let fixtures = repo().join("fixtures");
    for format in ["mcap", "ros1", "ros2"] {
        init_convert_validate(&scratch, format, &[&fixtures.join(format)]);
    }
    let Some(samples) = quovla_testkit::samples() else {
        return;
    };
    for rel in [
        "rosbag.js/example.bag",
        "rosbag.js/example-bz2.bag",
        "rosbag.js/example-lz4.bag",
        "rosbags-rs/test_bag_mcap",
        "rosbags-rs/test_bag_sqlite3",
    ] {
        let tag = rel.replace(['/', '.'], "_");
        init_convert_validate(&scratch, &tag, &[&samples.join(rel)]);
    }
    // Logs without a robot state: a clear "nothing to convert", exit 1, no file written.
    for rel in [
        "rosbag.js/example-unsorted-chunks.bag",
        "mcap-crate/compressed.mcap",
        "rosbag2/rosbag2_py/test/resources/mcap/talker/talker.mcap",
    ] {
        let config = scratch.join("nothing.toml");
        let o = quovla(&["init", &s(&samples.join(rel)), "--output", &s(&config)]);
        assert_eq!(o.status.code(), Some(1), "{rel}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("nothing to convert"), "{rel}: {err}");
        assert!(!config.exists());
    }
}

/// Per episode: task, timestamps, state and action values.
type Frames = Vec<(String, Vec<f32>, Vec<f32>, Vec<f32>)>;

fn frames(root: &Path) -> Frames {
    let ds = Dataset::open(root).unwrap();
    let tasks = ds.tasks().to_vec();
    ds.read_episodes(ReadOptions {
        images: false,
        ..Default::default()
    })
    .map(|e| {
        let e = e.unwrap();
        (
            tasks[e.task_index[0] as usize].clone(),
            e.timestamps.clone(),
            e.state().unwrap().values.clone(),
            e.vector("action").unwrap().values.clone(),
        )
    })
    .collect()
}

#[test]
fn the_fixtures_draft_converts_the_same_frames_as_the_committed_config() {
    let scratch = TempDir::new("init-same");
    let fixtures = repo().join("fixtures");
    let drafted = init_convert_validate(&scratch, "all", &[&fixtures]);
    let committed = scratch.join("committed");
    assert_ok(
        "convert with fixtures/convert.toml",
        &quovla(&[
            "convert",
            "--config",
            &s(&fixtures.join("convert.toml")),
            "--output",
            &s(&committed),
            "--quiet",
            &s(&fixtures),
        ]),
    );
    // The same episodes, tasks, frame times, state and action values; what differs is the
    // documented defaults: 224×224 images (the fixtures' config says 64×64), the camera and
    // action dimension names.
    let (a, b) = (frames(&drafted), frames(&committed));
    assert_eq!(a.len(), b.len());
    assert!(a == b, "the drafted config picks other frames or values");
    let info = |root: &Path| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(root.join("meta/info.json")).unwrap()).unwrap()
    };
    let (da, db) = (info(&drafted), info(&committed));
    assert_eq!(
        da["features"]["observation.state"]["names"],
        db["features"]["observation.state"]["names"]
    );
    assert_eq!(
        da["features"]["observation.images.wrist"]["shape"],
        serde_json::json!([224, 224, 3])
    );
    assert_eq!(
        da["features"]["observation.images.camera"]["shape"],
        serde_json::json!([224, 224, 3])
    );
}

#[test]
fn init_refuses_damaged_logs_and_keeps_an_existing_config() {
    let scratch = TempDir::new("init-bad");
    let log = std::fs::read(repo().join("fixtures/mcap/episode_000.mcap")).unwrap();
    for cut in [0, 8, log.len() / 3] {
        let path = scratch.write(format!("cut-{cut}.mcap"), &log[..cut]);
        let o = quovla(&["init", &s(&path)]);
        assert_eq!(o.status.code(), Some(1), "cut at {cut}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("cut-") && !err.contains("panicked"), "{err}");
    }
    // Without its footer the file is read linearly: every message is still there.
    let path = scratch.write("no-footer.mcap", &log[..log.len() - 20]);
    assert_ok(
        "init of a log without its footer",
        &quovla(&["init", &s(&path)]),
    );
    let existing = scratch.write("convert.toml", "# mine\n");
    let fixture = s(&repo().join("fixtures/mcap/episode_000.mcap"));
    let o = quovla(&["init", &fixture, "--output", &s(&existing)]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--overwrite"));
    assert_eq!(std::fs::read_to_string(&existing).unwrap(), "# mine\n");
    assert_ok(
        "init --overwrite",
        &quovla(&["init", &fixture, "--output", &s(&existing), "--overwrite"]),
    );
    assert!(std::fs::read_to_string(&existing)
        .unwrap()
        .contains("[[cameras]]"));
    let o = quovla(&["init", &fixture, "--resize", "224"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--resize"));
}
