//! `quovla convert` and `quovla merge` end to end on the bundled fixtures: the dataset is
//! complete and deterministic (thread count, shards + merge give the same bytes), existing
//! datasets are never clobbered without `--overwrite`, and bad configs or logs fail with an
//! error that names the key, file or topic, leaving nothing at the target.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Output;

use quovla_testkit::TempDir;

use crate::common::{quovla, repo};

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// Every file under `root` with its bytes, by relative path.
fn tree(root: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, dir: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                walk(root, &path, out);
            } else {
                let rel = path.strip_prefix(root).unwrap().display().to_string();
                out.insert(rel, std::fs::read(&path).unwrap());
            }
        }
    }
    let mut out = BTreeMap::new();
    walk(root, root, &mut out);
    out
}

/// A command that must have succeeded: its stderr otherwise.
fn assert_ok(o: &Output) {
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `merged` holds exactly the files of `want`, byte for byte.
fn assert_same_tree(merged: &Path, want: &BTreeMap<String, Vec<u8>>, what: &str) {
    let got = tree(merged);
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    for (path, bytes) in want {
        assert!(
            got[path] == *bytes,
            "{what}: merged {path} differs from the single conversion"
        );
    }
}

fn convert(output: &Path, extra: &[&str]) -> Output {
    let config = s(&repo().join("fixtures/convert.toml"));
    let fixtures = s(&repo().join("fixtures"));
    let out = s(output);
    let mut args = vec!["convert", "--config", &config, "--output", &out, "--quiet"];
    args.extend_from_slice(extra);
    args.push(&fixtures);
    quovla(&args)
}

/// fixtures/convert.toml with both cameras stored as video: `codec` for the main camera (the
/// wrist camera keeps the default, H.264).
fn video_config(dir: &Path, codec: &str) -> PathBuf {
    let text = std::fs::read_to_string(repo().join("fixtures/convert.toml")).unwrap();
    let text = text
        .replace(
            "format = \"png\"",
            &format!("format = \"video\"\ncodec = \"{codec}\""),
        )
        .replace("format = \"jpeg\"\nquality = 90", "format = \"video\"");
    assert_eq!(text.matches("format = \"video\"").count(), 2, "{text}");
    let path = dir.join(format!("video-{codec}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn video_conversions_are_deterministic_and_shards_merge_to_the_same_bytes() {
    let scratch = TempDir::new("convert-video");
    let dir = scratch.path();
    let fixtures = s(&repo().join("fixtures"));
    for codec in ["h264", "av1"] {
        let config = s(&video_config(dir, codec));
        let run = |out: &Path, extra: &[&str]| {
            let out = s(out);
            let mut args = vec!["convert", "--config", &config, "--output", &out, "--quiet"];
            args.extend_from_slice(extra);
            args.push(&fixtures);
            assert_ok(&quovla(&args));
        };
        let single = dir.join(format!("single-{codec}"));
        run(&single, &[]);
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(single.join("meta/info.json")).unwrap()).unwrap();
        let main = &info["features"]["observation.images.main"];
        assert_eq!(main["dtype"], "video");
        assert_eq!(main["info"]["video.codec"], codec);
        let o = quovla(&["validate", &s(&single), "--deep", "--json"]);
        let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(
            (o.status.code(), &report["errors"]),
            (Some(0), &serde_json::json!(0)),
            "{report}"
        );
        let want = tree(&single);
        assert!(want.keys().any(|k| k.ends_with(".mp4")));
        let one_thread = dir.join(format!("one-thread-{codec}"));
        run(&one_thread, &["--jobs", "1"]);
        assert!(
            tree(&one_thread) == want,
            "{codec}: thread count changed the output"
        );
        let shards: Vec<PathBuf> = (1..=2)
            .map(|k| dir.join(format!("{codec}-shard-{k}")))
            .collect();
        for (k, shard) in shards.iter().enumerate() {
            run(shard, &["--shard", &format!("{}/2", k + 1)]);
        }
        let merged = dir.join(format!("merged-{codec}"));
        let (a, b, m) = (s(&shards[0]), s(&shards[1]), s(&merged));
        assert_ok(&quovla(&["merge", &a, &b, "--output", &m, "--quiet"]));
        assert_same_tree(&merged, &want, codec);
    }
}

#[test]
fn converts_all_fixtures_deterministically_and_shards_merge_to_the_same_bytes() {
    let scratch = TempDir::new("convert-det");
    let dir = scratch.path();
    let single = dir.join("single");
    let o = convert(&single, &[]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(single.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["total_episodes"], 20);
    assert_eq!(info["total_tasks"], 5);
    assert_eq!(info["fps"], 10);
    assert_eq!(info["features"]["observation.state"]["names"][6], "gripper");
    assert_eq!(
        info["features"]["observation.images.main"]["dtype"],
        "image"
    );
    let report: serde_json::Value = serde_json::from_slice(
        &std::fs::read(single.join("meta/quovla/sync_report.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(report["episodes"].as_array().unwrap().len(), 20);
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(single.join("meta/stats.json")).unwrap()).unwrap();
    assert_eq!(stats["action"]["q01"].as_array().unwrap().len(), 7);

    // CI gates on this: the fixtures' output validates clean, deeply.
    let o = quovla(&["validate", &s(&single), "--deep", "--json"]);
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(o.status.code(), Some(0), "{report}");
    assert_eq!(report["errors"], 0, "{report}");
    assert_eq!(report["warnings"], 0, "{report}");
    assert!(single.join("meta/norm_stats.json").is_file());

    let one_thread = dir.join("one-thread");
    assert_eq!(
        convert(&one_thread, &["--jobs", "1"]).status.code(),
        Some(0)
    );
    let want = tree(&single);
    assert_eq!(tree(&one_thread), want, "thread count changed the output");

    let shards: Vec<PathBuf> = (1..=3).map(|k| dir.join(format!("shard-{k}"))).collect();
    for (k, shard) in shards.iter().enumerate() {
        let spec = format!("{}/3", k + 1);
        assert_ok(&convert(shard, &["--shard", &spec]));
    }
    let merged = dir.join("merged");
    let mut args = vec!["merge".to_string()];
    args.extend(shards.iter().map(|p| s(p)));
    args.extend(["--output".to_string(), s(&merged), "--quiet".to_string()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    assert_ok(&quovla(&args));
    assert_same_tree(&merged, &want, "image cameras");
}

#[test]
fn an_existing_dataset_is_kept_unless_overwrite() {
    let scratch = TempDir::new("convert-overwrite");
    let dir = scratch.path();
    let target = dir.join("ds");
    std::fs::create_dir_all(&target).unwrap();
    std::fs::write(target.join("precious.txt"), b"keep me").unwrap();
    let o = convert(&target, &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("overwrite"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert_eq!(
        std::fs::read(target.join("precious.txt")).unwrap(),
        b"keep me"
    );
    let o = convert(&target, &["--overwrite"]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!target.join("precious.txt").exists());
    assert!(target.join("meta/info.json").is_file());
    // Nothing but the dataset is left beside it (no temporary folders).
    let names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["ds"]);
}

#[test]
fn bad_configs_and_missing_topics_fail_cleanly_leaving_nothing() {
    let scratch = TempDir::new("convert-bad");
    let dir = scratch.path();
    let base = std::fs::read_to_string(repo().join("fixtures/convert.toml")).unwrap();
    let cases = [
        (
            "unknown key",
            base.replace("fps = 10", "fps = 10\nfrobnicate = true"),
            "frobnicate",
        ),
        (
            "wrong type",
            base.replace("fps = 10", "fps = \"ten\""),
            "fps",
        ),
        (
            "missing topic",
            base.replace("/arm/command", "/arm/nope"),
            "/arm/nope",
        ),
        (
            "bad field path",
            base.replace("joint_targets[0:6]", "joint_tragets[0:6]"),
            "joint_tragets",
        ),
    ];
    for (what, text, needle) in cases {
        let config = dir.join("c.toml");
        std::fs::write(&config, &text).unwrap();
        let target = dir.join("out");
        let o = quovla(&[
            "convert",
            "--config",
            &s(&config),
            "--output",
            &s(&target),
            "--quiet",
            &s(&repo().join("fixtures/ros1/episode_000.bag")),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(1), "{what}: {err}");
        assert!(err.contains(needle), "{what}: {err}");
        assert!(!err.contains("panicked"), "{what}: {err}");
        assert!(!target.exists(), "{what}: something was left at the target");
        let leftovers: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(leftovers.len(), 1, "{what}: {leftovers:?}");
    }
    // A damaged log names the file.
    let bytes = std::fs::read(repo().join("fixtures/mcap/episode_000.mcap")).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let target = dir.join("out");
    let o = quovla(&[
        "convert",
        "--config",
        &s(&repo().join("fixtures/convert.toml")),
        "--output",
        &s(&target),
        "--quiet",
        &s(&cut),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("cut.mcap"));
    assert!(!target.exists());
}

#[test]
fn a_chunk_section_builds_the_chunk_dataset_too() {
    let scratch = TempDir::new("convert-chunk");
    let dir = scratch.path();
    let base = std::fs::read_to_string(repo().join("fixtures/convert.toml")).unwrap();
    let config = dir.join("c.toml");
    std::fs::write(
        &config,
        format!("{base}\n[chunk]\nhorizon = 10\nmax_dim = 8\n"),
    )
    .unwrap();
    let target = dir.join("ds");
    let o = quovla(&[
        "convert",
        "--config",
        &s(&config),
        "--output",
        &s(&target),
        "--quiet",
        &s(&repo().join("fixtures/mcap")),
    ]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let chunks = dir.join("ds-chunks");
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(chunks.join("meta/chunk_info.json")).unwrap())
            .unwrap();
    assert_eq!(info["horizon"], 10);
    assert_eq!(info["max_dim"], 8);
    let o = quovla(&["validate", &s(&chunks), "--deep"]);
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
}

#[test]
fn validate_chunk_and_stats_exit_codes() {
    let scratch = TempDir::new("convert-codes");
    let dir = scratch.path();
    let ds = dir.join("ds");
    assert_eq!(
        quovla(&[
            "convert",
            "--config",
            &s(&repo().join("fixtures/convert.toml")),
            "--output",
            &s(&ds),
            "--quiet",
            &s(&repo().join("fixtures/ros1")),
        ])
        .status
        .code(),
        Some(0)
    );
    // Usage errors: 2.
    assert_eq!(quovla(&["validate"]).status.code(), Some(2));
    assert_eq!(
        quovla(&[
            "chunk",
            &s(&ds),
            "--output",
            &s(&dir.join("c")),
            "--horizon",
            "0"
        ])
        .status
        .code(),
        Some(2)
    );
    // Not a dataset: 1.
    assert_eq!(quovla(&["validate", &s(dir)]).status.code(), Some(1));
    // Action dim 7 does not fit max_dim 4: a clear error, nothing written.
    let o = quovla(&[
        "chunk",
        &s(&ds),
        "--output",
        &s(&dir.join("c")),
        "--max-dim",
        "4",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("max-dim"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!dir.join("c").exists());
    // stats rewrites nothing on our exact stats, and writes norm_stats.json.
    let before = std::fs::read(ds.join("meta/stats.json")).unwrap();
    assert_eq!(quovla(&["stats", &s(&ds)]).status.code(), Some(0));
    assert_eq!(std::fs::read(ds.join("meta/stats.json")).unwrap(), before);
    let norm: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ds.join("meta/norm_stats.json")).unwrap()).unwrap();
    assert_eq!(
        norm["norm_stats"]["actions"]["q99"]
            .as_array()
            .unwrap()
            .len(),
        7
    );
    // Tampered stats: validate finds it and exits 1.
    let mut stats: serde_json::Value = serde_json::from_slice(&before).unwrap();
    stats["action"]["q99"][0] = serde_json::json!(123.0);
    std::fs::write(
        ds.join("meta/stats.json"),
        serde_json::to_vec(&stats).unwrap(),
    )
    .unwrap();
    let o = quovla(&["validate", &s(&ds), "--json"]);
    assert_eq!(o.status.code(), Some(1));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(report["findings"]
        .as_array()
        .unwrap()
        .iter()
        .any(|f| f["severity"] == "error" && f["feature"] == "action"));
}

#[test]
fn cameras_without_resize_keep_the_first_frames_size() {
    let scratch = TempDir::new("convert-nosize");
    let text = std::fs::read_to_string(repo().join("fixtures/convert.toml")).unwrap();
    let text = text.replace("resize = { width = 64, height = 64 }\n", "");
    assert!(!text.contains("resize"), "{text}");
    let config = scratch.write("nosize.toml", &text);
    let out = scratch.join("ds");
    let fixtures = s(&repo().join("fixtures"));
    assert_ok(&quovla(&[
        "convert",
        "--config",
        &s(&config),
        "--output",
        &s(&out),
        "--quiet",
        &fixtures,
    ]));
    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
    let shape = |key: &str| info["features"][key]["shape"].clone();
    // /camera/image_raw is rgb8 80×60, /camera/wrist/compressed JPEG 64×64 (fixtures/README.md).
    assert_eq!(
        shape("observation.images.main"),
        serde_json::json!([60, 80, 3])
    );
    assert_eq!(
        shape("observation.images.wrist"),
        serde_json::json!([64, 64, 3])
    );
    assert_ok(&quovla(&["validate", &s(&out), "--deep"]));
}

#[test]
fn a_killed_runs_temporary_folder_is_removed_by_the_next_run() {
    let scratch = TempDir::new("convert-stale");
    let out = scratch.join("ds");
    // A process that is gone: its pid is free once it has been waited for.
    let mut child = std::process::Command::new("true").spawn().unwrap();
    let dead = child.id();
    child.wait().unwrap();
    let stale = scratch.join(format!(".ds.tmp-{dead}"));
    std::fs::create_dir_all(stale.join("data/chunk-000")).unwrap();
    std::fs::write(stale.join("data/chunk-000/file-000.parquet"), b"partial").unwrap();
    let chunk_stale = scratch.join(format!(".ds-chunks.tmp-{dead}-2"));
    std::fs::create_dir_all(&chunk_stale).unwrap();
    let o = convert(&out, &[]);
    assert_ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!stale.exists() && err.contains(&s(&stale)), "{err}");
    assert!(err.contains("which is gone"), "{err}");
    // `quovla chunk` cleans beside its own target.
    assert!(chunk_stale.exists());
    let o = quovla(&[
        "chunk",
        &s(&out),
        "--output",
        &s(&scratch.join("ds-chunks")),
    ]);
    assert_ok(&o);
    assert!(
        !chunk_stale.exists(),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
