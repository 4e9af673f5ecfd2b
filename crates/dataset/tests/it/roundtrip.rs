//! Writer and reader: layout, read-back, determinism, atomicity, file rolling, bad input.

use crate::common::*;
use quovla_dataset::*;

#[test]
fn layout_has_exactly_the_lerobot_files() {
    let tmp = TempDir::new("layout");
    let target = tmp.path().join("ds");
    let summary = write_small(&target, WriteOptions::default());
    assert_eq!(summary.total_episodes, 3);
    assert_eq!(summary.total_frames, 12);
    assert_eq!(summary.total_tasks, 2);
    assert_eq!(summary.data_files, vec!["data/chunk-000/file-000.parquet"]);
    assert_eq!(
        list_files(&target),
        vec![
            "data/chunk-000/file-000.parquet",
            "meta/episodes/chunk-000/file-000.parquet",
            "meta/info.json",
            "meta/norm_stats.json",
            "meta/stats.json",
            "meta/tasks.parquet",
        ]
    );
    // Nothing but the dataset is left beside it.
    assert_eq!(entries(tmp.path()), vec!["ds"]);
    // The writer's norm stats are the ones `quovla stats` recomputes from the data.
    let norm = std::fs::read(target.join("meta/norm_stats.json")).expect("norm stats");
    restats(&target).expect("restats");
    assert_eq!(
        std::fs::read(target.join("meta/norm_stats.json")).expect("norm stats"),
        norm
    );

    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(target.join("meta/info.json")).expect("info"))
            .expect("json");
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["robot_type"], "panda");
    assert_eq!(info["fps"], 10);
    assert_eq!(info["total_episodes"], 3);
    assert_eq!(info["total_frames"], 12);
    assert_eq!(info["total_tasks"], 2);
    assert_eq!(info["chunks_size"], 1000);
    assert_eq!(info["data_files_size_in_mb"], 100);
    assert_eq!(info["video_files_size_in_mb"], 200);
    assert_eq!(info["splits"], serde_json::json!({"train": "0:3"}));
    assert_eq!(
        info["data_path"],
        "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    );
    assert!(info["video_path"].is_null());
    let f = &info["features"];
    assert_eq!(f["observation.state"]["dtype"], "float32");
    assert_eq!(f["observation.state"]["shape"], serde_json::json!([7]));
    assert_eq!(f["observation.state"]["names"][6], "joint_6");
    assert_eq!(f["action"]["names"][0], "cmd_0");
    assert_eq!(f[CAM]["dtype"], "image");
    assert_eq!(f[CAM]["shape"], serde_json::json!([6, 8, 3]));
    assert_eq!(
        f[CAM]["names"],
        serde_json::json!(["height", "width", "channels"])
    );
    for (k, dtype) in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ] {
        assert_eq!(f[k]["dtype"], dtype, "{k}");
        assert_eq!(f[k]["shape"], serde_json::json!([1]), "{k}");
        assert!(f[k]["names"].is_null(), "{k}");
    }
    // Key order of features is column order: user features, then LeRobot's defaults.
    let text = std::fs::read_to_string(target.join("meta/info.json")).expect("info");
    let pos = |k: &str| text.find(&format!("\"{k}\": {{")).expect(k);
    assert!(pos("observation.state") < pos("action"));
    assert!(pos("action") < pos(CAM));
    assert!(pos(CAM) < pos("timestamp"));
    assert!(pos("index") < pos("task_index"));

    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(target.join("meta/stats.json")).expect("stats"))
            .expect("json");
    for k in [
        "observation.state",
        "action",
        CAM,
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ] {
        for s in [
            "min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99",
        ] {
            assert!(stats[k][s].is_array(), "{k}/{s}");
        }
    }
    assert_eq!(stats["observation.state"]["count"], serde_json::json!([12]));
    assert_eq!(
        stats["observation.state"]["mean"].as_array().map(Vec::len),
        Some(7)
    );
    // frame_index over 0..5, 0..3, 0..4
    assert_eq!(stats["frame_index"]["max"], serde_json::json!([4.0]));
    assert_eq!(stats["index"]["max"], serde_json::json!([11.0]));
    // state dim 0: 0..4, 100..102, 200..203 -> min 0, max 203
    assert_eq!(stats["observation.state"]["min"][0], 0.0);
    assert_eq!(stats["observation.state"]["max"][0], 203.0);
    // Image stats: shape (3,1,1), in [0,1], count = frames sampled (all 12 here).
    let m = &stats[CAM]["mean"];
    assert_eq!(m.as_array().map(Vec::len), Some(3));
    assert!(m[0][0][0]
        .as_f64()
        .is_some_and(|v| (0.0..=1.0).contains(&v)));
    assert_eq!(stats[CAM]["count"], serde_json::json!([12]));
}

#[test]
fn read_back_equals_written() {
    let tmp = TempDir::new("readback");
    let target = tmp.path().join("ds");
    write_small(&target, WriteOptions::default());
    let ds = Dataset::open(&target).expect("open");
    assert_eq!(ds.tasks(), ["pick up the red block", "open the drawer"]);
    assert_eq!(
        ds.info().features.get("action").map(|f| f.shape.clone()),
        Some(vec![7])
    );
    let eps = ds.episodes();
    assert_eq!(eps.len(), 3);
    assert_eq!(
        eps.iter()
            .map(|e| (e.dataset_from_index, e.dataset_to_index))
            .collect::<Vec<_>>(),
        vec![(0, 5), (5, 8), (8, 12)]
    );
    assert_eq!(eps[1].tasks, vec!["open the drawer".to_string()]);
    assert_eq!(
        eps[2]
            .metadata
            .as_ref()
            .and_then(|m| m.get("source"))
            .and_then(|v| v.as_str()),
        Some("log-2.mcap")
    );
    let written = episodes();
    let read: Vec<EpisodeData> = ds
        .read_episodes(ReadOptions::default())
        .collect::<Result<_>>()
        .expect("read");
    assert_eq!(read.len(), 3);
    let mut global = 0i64;
    for (i, (w, r)) in written.iter().zip(&read).enumerate() {
        assert_eq!(r.episode_index, i as u64);
        assert_eq!(r.timestamps, w.timestamps);
        assert_eq!(r.frame_index, (0..w.len() as i64).collect::<Vec<_>>());
        assert_eq!(
            r.index,
            (global..global + w.len() as i64).collect::<Vec<_>>()
        );
        global += w.len() as i64;
        let task = ds.tasks().iter().position(|t| *t == w.task).expect("task") as i64;
        assert_eq!(r.task_index, vec![task; w.len()]);
        let st = r.state().expect("state");
        assert_eq!((st.dim, &st.values), (7, &w.state));
        let ac = r.action().expect("action");
        assert_eq!((ac.dim, &ac.values), (7, &w.action));
        assert_eq!(r.images(CAM).map(|c| &c.frames), Some(&w.images[0]));
    }
    // Random access and the image-free read.
    let one = ds
        .read_episode(
            1,
            ReadOptions {
                images: false,
                ..Default::default()
            },
        )
        .expect("episode 1");
    assert!(one.images.is_empty());
    assert_eq!(
        one.state().map(|s| s.values.clone()),
        Some(written[1].state.clone())
    );
    assert!(ds.stats().is_some());
}

#[test]
fn same_input_gives_identical_bytes() {
    let tmp = TempDir::new("determinism");
    let a = tmp.path().join("a");
    let b = tmp.path().join("b");
    write_small(&a, WriteOptions::default());
    write_small(&b, WriteOptions::default());
    let files = list_files(&a);
    assert_eq!(files, list_files(&b));
    for f in files {
        let x = std::fs::read(a.join(&f)).expect("a");
        let y = std::fs::read(b.join(&f)).expect("b");
        assert!(x == y, "{f} differs");
    }
}

#[test]
fn drop_without_finish_leaves_nothing() {
    let tmp = TempDir::new("drop");
    let target = tmp.path().join("ds");
    {
        let mut w =
            DatasetWriter::create(&target, spec(), WriteOptions::default()).expect("create");
        w.write_episode(&episode(0, 3, "t")).expect("write");
        let name = w
            .temp_dir()
            .file_name()
            .map(|n| n.to_string_lossy().into_owned());
        let name = name.expect("temp name");
        assert!(name.starts_with(".ds.tmp-"), "{name}");
        assert!(w.temp_dir().parent() == Some(tmp.path()));
        assert!(w
            .temp_dir()
            .join("data/chunk-000/file-000.parquet")
            .exists());
        assert!(!target.exists());
    }
    assert!(!target.exists());
    assert!(entries(tmp.path()).is_empty(), "{:?}", entries(tmp.path()));
}

#[test]
fn existing_target_is_refused_and_left_untouched() {
    let tmp = TempDir::new("exists");
    let target = tmp.path().join("ds");
    std::fs::create_dir_all(&target).expect("mkdir");
    std::fs::write(target.join("keep.txt"), b"mine").expect("write");
    let err = DatasetWriter::create(&target, spec(), WriteOptions::default()).expect_err("exists");
    assert!(matches!(err, Error::TargetExists(_)), "{err}");
    assert_eq!(list_files(&target), vec!["keep.txt"]);
    assert_eq!(entries(tmp.path()), vec!["ds"]);

    // Appearing while the writer runs: finish refuses, the temp folder goes away.
    let late = tmp.path().join("late");
    let mut w = DatasetWriter::create(&late, spec(), WriteOptions::default()).expect("create");
    w.write_episode(&episode(0, 2, "t")).expect("write");
    std::fs::create_dir_all(&late).expect("mkdir");
    std::fs::write(late.join("keep.txt"), b"mine").expect("write");
    let err = w.finish().expect_err("late target");
    assert!(matches!(err, Error::TargetExists(_)), "{err}");
    assert_eq!(list_files(&late), vec!["keep.txt"]);
    assert_eq!(entries(tmp.path()), vec!["ds", "late"]);
}

#[test]
fn overwrite_replaces_the_old_dataset() {
    let tmp = TempDir::new("overwrite");
    let target = tmp.path().join("ds");
    std::fs::create_dir_all(target.join("meta")).expect("mkdir");
    std::fs::write(target.join("old.txt"), b"old").expect("write");
    let summary = write_small(
        &target,
        WriteOptions {
            overwrite: true,
            ..Default::default()
        },
    );
    assert_eq!(summary.total_episodes, 3);
    assert!(!target.join("old.txt").exists());
    assert!(target.join("meta/info.json").exists());
    assert_eq!(entries(tmp.path()), vec!["ds"]);
    Dataset::open(&target).expect("open");
}

#[test]
fn data_files_roll_at_the_size_limit_and_chunks_fill() {
    let tmp = TempDir::new("roll");
    let target = tmp.path().join("ds");
    let options = WriteOptions {
        // ~100 bytes: every episode after the first in a file overflows it.
        data_files_size_in_mb: 0.0001,
        chunks_size: 2,
        ..Default::default()
    };
    let summary = write_small(&target, options);
    assert_eq!(
        summary.data_files,
        vec![
            "data/chunk-000/file-000.parquet",
            "data/chunk-000/file-001.parquet",
            "data/chunk-001/file-000.parquet",
        ]
    );
    let ds = Dataset::open(&target).expect("open");
    let idx: Vec<(u64, u64)> = ds
        .episodes()
        .iter()
        .map(|e| (e.data_chunk_index, e.data_file_index))
        .collect();
    assert_eq!(idx, vec![(0, 0), (0, 1), (1, 0)]);
    assert_eq!(ds.info().chunks_size, 2);
    assert_eq!(ds.info().data_files_size_in_mb, 0.0001);
    let read: Vec<EpisodeData> = ds
        .read_episodes(ReadOptions::default())
        .collect::<Result<_>>()
        .expect("read");
    let written = episodes();
    assert_eq!(read.len(), 3);
    for (w, r) in written.iter().zip(&read) {
        assert_eq!(r.state().map(|s| &s.values), Some(&w.state));
    }
    assert_eq!(read[2].index, vec![8, 9, 10, 11]);

    // A roomy limit keeps everything in one file.
    let one = tmp.path().join("one");
    let s = write_small(&one, WriteOptions::default());
    assert_eq!(s.data_files.len(), 1);
}

#[test]
fn bad_episodes_are_rejected_and_the_writer_stays_usable() {
    let tmp = TempDir::new("badep");
    let target = tmp.path().join("ds");
    let mut w = DatasetWriter::create(&target, spec(), WriteOptions::default()).expect("create");
    let good = episode(0, 3, "t");

    let mut e = good.clone();
    e.state.pop();
    assert!(matches!(w.write_episode(&e), Err(Error::Episode { .. })));
    let mut e = good.clone();
    e.action[4] = f32::NAN;
    let err = w.write_episode(&e).expect_err("nan");
    assert!(
        err.to_string().contains("action frame 0 dimension 4"),
        "{err}"
    );
    let mut e = good.clone();
    e.timestamps[0] = 0.5;
    assert!(matches!(w.write_episode(&e), Err(Error::Episode { .. })));
    let mut e = good.clone();
    e.timestamps[2] = 0.1;
    assert!(matches!(w.write_episode(&e), Err(Error::Episode { .. })));
    let mut e = good.clone();
    e.images[0][1] = png(1, 4, 4);
    let err = w.write_episode(&e).expect_err("size");
    assert!(matches!(err, Error::Image { frame: 1, .. }), "{err}");
    let mut e = good.clone();
    e.images[0][2] = bytes::Bytes::from_static(b"not an image");
    assert!(matches!(
        w.write_episode(&e),
        Err(Error::Image { frame: 2, .. })
    ));
    let e = Episode {
        task: "t".into(),
        ..Default::default()
    };
    assert!(matches!(w.write_episode(&e), Err(Error::Episode { .. })));

    assert_eq!(w.write_episode(&good).expect("good"), 0);
    assert_eq!(w.write_episode(&good).expect("good"), 1);
    let s = w.finish().expect("finish");
    assert_eq!(s.total_frames, 6);
}

#[test]
fn bad_specs_are_rejected() {
    let tmp = TempDir::new("badspec");
    let target = tmp.path().join("ds");
    let mut s = spec();
    s.cameras[0].key = "front".into();
    assert!(matches!(
        DatasetWriter::create(&target, s, WriteOptions::default()),
        Err(Error::Spec(_))
    ));
    let mut s = spec();
    s.extra.push(VectorFeature::new("timestamp", ["x"]));
    assert!(DatasetWriter::create(&target, s, WriteOptions::default()).is_err());
    let mut s = spec();
    s.extra.push(VectorFeature::new("a/b", ["x"]));
    assert!(DatasetWriter::create(&target, s, WriteOptions::default()).is_err());
    assert!(entries(tmp.path()).is_empty());
}

#[test]
fn scalar_and_extra_vectors_round_trip() {
    let tmp = TempDir::new("extra");
    let target = tmp.path().join("ds");
    let spec = DatasetSpec {
        fps: 5,
        robot_type: None,
        state: Some(VectorFeature::state(["gripper"])),
        action: None,
        extra: vec![VectorFeature::new(
            "observation.environment_state",
            ["a", "b", "c"],
        )],
        cameras: vec![],
    };
    let mut w = DatasetWriter::create(&target, spec, WriteOptions::default()).expect("create");
    let ep = Episode {
        task: "t".into(),
        timestamps: vec![0.0, 0.2],
        state: vec![1.0, 2.0],
        extra: vec![vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]],
        ..Default::default()
    };
    w.write_episode(&ep).expect("write");
    w.finish().expect("finish");
    let ds = Dataset::open(&target).expect("open");
    assert!(ds.info().robot_type.is_none());
    let r = ds.read_episode(0, ReadOptions::default()).expect("episode");
    assert_eq!(
        r.state().map(|s| (s.dim, s.values.clone())),
        Some((1, vec![1.0, 2.0]))
    );
    let env = r.vector("observation.environment_state").expect("env");
    assert_eq!(env.dim, 3);
    assert_eq!(env.row(1), Some(&[4.0f32, 5.0, 6.0][..]));
}

/// Truncated, garbage and missing files give an error naming the file, never a panic.
#[test]
fn damaged_datasets_error_with_the_file_name() {
    let tmp = TempDir::new("damage");
    let good = tmp.path().join("good");
    write_small(&good, WriteOptions::default());
    let files = [
        "meta/info.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
        "meta/stats.json",
    ];
    for (fi, rel) in files.iter().enumerate() {
        let original = std::fs::read(good.join(rel)).expect("read");
        let len = original.len();
        // The JSON files end in a newline, which can go without harm.
        let last = if original.ends_with(b"\n") {
            len - 2
        } else {
            len - 1
        };
        let cuts = [0, 1, 4, 8, len / 3, len / 2, len - 9, len - 8, last];
        for (ci, cut) in cuts.into_iter().enumerate() {
            let damaged = tmp.path().join(format!("d{fi}-{ci}"));
            copy_dir(&good, &damaged);
            let mut bytes = original.clone();
            bytes.truncate(cut);
            std::fs::write(damaged.join(rel), &bytes).expect("write");
            let err = open_and_read_all(&damaged).expect_err(&format!("{rel} cut at {cut}"));
            let msg = err.to_string();
            let name = std::path::Path::new(rel)
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("");
            assert!(msg.contains(name), "{rel} cut at {cut}: {msg}");
            std::fs::remove_dir_all(&damaged).expect("cleanup");
        }
        // Flipped bytes in the middle: an error or (for bytes the decoder never checks) a
        // clean read — but no panic.
        for step in [7usize, 31, 97] {
            let damaged = tmp.path().join(format!("f{fi}-{step}"));
            copy_dir(&good, &damaged);
            let mut bytes = original.clone();
            for i in (len / 4..len * 3 / 4).step_by(step) {
                bytes[i] ^= 0x5A;
            }
            std::fs::write(damaged.join(rel), &bytes).expect("write");
            if let Err(e) = open_and_read_all(&damaged) {
                assert!(!e.to_string().is_empty());
            }
            std::fs::remove_dir_all(&damaged).expect("cleanup");
        }
    }
    let missing = tmp.path().join("missing");
    copy_dir(&good, &missing);
    std::fs::remove_file(missing.join("data/chunk-000/file-000.parquet")).expect("rm");
    let err = open_and_read_all(&missing).expect_err("missing data");
    assert!(err.to_string().contains("file-000.parquet"), "{err}");

    let wrong = tmp.path().join("wrong");
    copy_dir(&good, &wrong);
    let info = std::fs::read_to_string(wrong.join("meta/info.json")).expect("info");
    std::fs::write(wrong.join("meta/info.json"), info.replace("v3.0", "v2.1")).expect("write");
    let err = open_and_read_all(&wrong).expect_err("v2.1");
    assert!(err.to_string().contains("info.json"), "{err}");
}

fn open_and_read_all(root: &std::path::Path) -> Result<usize> {
    let ds = Dataset::open(root)?;
    let mut frames = 0;
    for ep in ds.read_episodes(ReadOptions::default()) {
        frames += ep?.len();
    }
    if frames != 12 {
        return Err(Error::Spec(format!("read {frames} frames")));
    }
    Ok(frames)
}

/// A killed process runs no destructor: all it leaves is the `.tmp-*` folder beside the
/// target, never anything at the target.
#[test]
fn a_killed_writer_leaves_only_its_temp_folder() {
    let tmp = TempDir::new("killed");
    let target = tmp.path().join("ds");
    let mut w = DatasetWriter::create(&target, spec(), WriteOptions::default()).expect("create");
    w.write_episode(&episode(0, 3, "t")).expect("write");
    std::mem::forget(w);
    assert!(!target.exists());
    let left = entries(tmp.path());
    assert_eq!(left.len(), 1, "{left:?}");
    assert!(left[0].starts_with(".ds.tmp-"), "{left:?}");
    // A rerun is not disturbed by it and gives the same bytes as a clean run.
    write_small(&target, WriteOptions::default());
    let clean = tmp.path().join("clean");
    write_small(&clean, WriteOptions::default());
    for f in list_files(&clean) {
        assert_eq!(
            std::fs::read(target.join(&f)).expect("a"),
            std::fs::read(clean.join(&f)).expect("b"),
            "{f}"
        );
    }
}
