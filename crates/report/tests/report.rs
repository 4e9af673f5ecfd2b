//! The page model of each kind of report on datasets and runs made here, what the written
//! page and PNGs hold, and damaged inputs (errors naming the file, or sections marked
//! missing; never a panic).
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use bytes::Bytes;
use quovla_dataset::{
    build_chunks, CameraFeature, ChunkOptions, DatasetSpec, DatasetWriter, Episode, ImageFormat,
    SyncReportFile, VectorFeature, WriteOptions,
};
use quovla_report::{build, detect, write, Block, Report, ReportError, Subject};
use quovla_testkit::TempDir;

const FRAMES: usize = 12;
const W: u32 = 40;
const H: u32 = 30;

fn rgb_frame(seed: usize) -> Vec<u8> {
    (0..(W * H) as usize)
        .flat_map(|p| {
            let v = ((p + seed * 37) % 251) as u8;
            [v, 255 - v, (seed * 40) as u8]
        })
        .collect()
}

fn png_frame(seed: usize) -> Bytes {
    let img = quovla_image::RgbImage::from_raw(W, H, rgb_frame(seed)).unwrap();
    let png = quovla_image::encode(
        &img,
        quovla_image::OutputFormat::Png(quovla_image::PngCompression::Fast),
    )
    .unwrap();
    Bytes::from(png)
}

/// A frame dataset of 4 episodes: a 3-dim state whose last dim (the gripper) never moves,
/// a 2-dim action, a PNG camera and an H.264 video camera, and a sync report with drops.
fn frame_dataset(dir: &Path) -> PathBuf {
    let root = dir.join("frames");
    let spec = DatasetSpec {
        fps: 10,
        robot_type: Some("test".into()),
        state: Some(VectorFeature::state(["x", "y", "gripper"])),
        action: Some(VectorFeature::action(["vx", "vy"])),
        extra: vec![],
        cameras: vec![
            CameraFeature::rgb("main", H, W, ImageFormat::Png),
            CameraFeature::video("wrist", H, W, quovla_video::EncodeSettings::default()),
        ],
    };
    let mut w = DatasetWriter::create(&root, spec, WriteOptions::default()).unwrap();
    for e in 0..4 {
        let n = FRAMES + e;
        let mut state = Vec::new();
        let mut action = Vec::new();
        for i in 0..n {
            let t = (e * 100 + i) as f32;
            state.extend([t.sin(), (t * 0.3).cos() * 2.0, 0.04]);
            action.extend([t.cos(), (t * 0.7).sin()]);
        }
        w.write_episode(&Episode {
            task: format!("task {}", e % 2),
            timestamps: (0..n).map(|i| i as f32 / 10.0).collect(),
            state,
            action,
            images: vec![
                (0..n).map(|i| png_frame(e * 50 + i)).collect(),
                (0..n).map(|i| Bytes::from(rgb_frame(e * 70 + i))).collect(),
            ],
            ..Default::default()
        })
        .unwrap();
    }
    w.finish().unwrap();
    let episodes = (0..4)
        .map(|e| {
            serde_json::json!({
                "episode_index": e,
                "source": format!("log_{e}.mcap"),
                "task": format!("task {}", e % 2),
                "frames_kept": FRAMES + e,
                "frames_considered": FRAMES + e + if e == 2 { 3 } else { 0 },
                "frames_dropped": if e == 2 { 3 } else { 0 },
                "dropped": if e == 2 { serde_json::json!({"stale": 2, "corrupt_image": 1}) } else { serde_json::json!({}) },
                "holes": if e == 2 { 1 } else { 0 },
                "leading": 0, "trailing": 1,
                "streams": [
                    {"name": "camera main", "topic": "/cam", "max_age_ns": 100_000_000u64,
                     "messages": 20, "max_age_used_ns": 40_000_000u64 + e as u64 * 1_000_000,
                     "mean_age_used_ns": 20_000_000u64, "stale_frames": if e == 2 { 2 } else { 0 },
                     "late_messages": 0, "bad_messages": {}},
                    {"name": "state.parts[0]", "topic": "/joints", "max_age_ns": 100_000_000u64,
                     "messages": 60, "max_age_used_ns": 95_000_000u64,
                     "mean_age_used_ns": 9_000_000u64, "stale_frames": 0,
                     "late_messages": 0, "bad_messages": {}}
                ]
            })
        })
        .collect();
    SyncReportFile {
        episodes,
        skipped: vec![
            serde_json::json!({"source": "log_9.mcap", "episode": 0, "skipped": "no task"}),
        ],
    }
    .write(&root)
    .unwrap();
    root
}

fn flags_text(r: &Report) -> String {
    r.flags.join("\n")
}

#[test]
fn a_frame_dataset_report_shows_dims_sync_and_frames() {
    let tmp = TempDir::new("report-frames");
    let root = frame_dataset(tmp.path());
    assert_eq!(detect(&root).unwrap(), Subject::FrameDataset);
    let r = build(&root).unwrap();
    assert_eq!(r.subject, Subject::FrameDataset);

    // Episode lengths.
    let eps = r.section("episodes").unwrap();
    let t = eps.tables().next().unwrap();
    assert_eq!(t.column("frames").unwrap(), ["12", "14", "15"]);
    assert_eq!(eps.figures().next().unwrap().name, "episode_lengths");

    // State: three dims, the gripper flagged constant and degenerate, q01/q99 from stats.json.
    let state = r.section("observation-state").unwrap();
    let t = state.tables().next().unwrap();
    assert_eq!(t.column("name").unwrap(), ["x", "y", "gripper"]);
    let flags = t.column("flags").unwrap();
    assert_eq!(flags[0], "");
    assert!(flags[2].contains("constant (0.04)"), "{flags:?}");
    assert!(flags[2].contains("q99 − q01 < 1e-6"), "{flags:?}");
    assert!(t.column("q01").unwrap()[0].starts_with('-'));
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("meta/stats.json")).unwrap()).unwrap();
    let q99 = stats["observation.state"]["q99"][1].as_f64().unwrap();
    assert_eq!(t.column("q99").unwrap()[1], quovla_report::model::num(q99));
    let hist = state.figures().next().unwrap();
    assert_eq!(hist.name, "observation-state_hist");
    assert_eq!((hist.width, hist.height), (3 * 260, 170));
    assert!(flags_text(&r).contains("observation.state dim 2 (gripper): constant"));
    assert!(!flags_text(&r).contains("observation.state dim 0"));
    // The action is not flagged; its histogram exists.
    let action = r.section("action").unwrap();
    assert!(action
        .tables()
        .next()
        .unwrap()
        .column("flags")
        .unwrap()
        .iter()
        .all(|f| f.is_empty()));

    // Sync: per-episode table, drops by reason, stream ages, the skipped log.
    let sync = r.section("sync").unwrap();
    let tables: Vec<_> = sync.tables().collect();
    assert_eq!(tables[0].column("dropped").unwrap(), ["0", "0", "3", "0"]);
    assert!(tables[0].rows[2][5].flagged);
    assert_eq!(
        tables[1].column("drop reason").unwrap(),
        ["corrupt_image", "stale"]
    );
    assert_eq!(tables[1].column("frames").unwrap(), ["1", "2"]);
    assert_eq!(
        tables[2].column("stream").unwrap(),
        ["camera main", "state.parts[0]"]
    );
    assert_eq!(tables[2].column("max age used (ms)").unwrap(), ["43", "95"]);
    let names: Vec<_> = sync.figures().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["sync_drops", "sync_ages"]);
    let all = flags_text(&r);
    assert!(all.contains("sync: 3 frames dropped"), "{all}");
    assert!(
        all.contains("state.parts[0] used a message 95 ms old"),
        "{all}"
    );
    assert!(all.contains("1 episodes or logs skipped"), "{all}");

    // Sample frames: one grid per camera, image and video alike: 3 episodes × 3 frames.
    let frames = r.section("frames").unwrap();
    let grids: Vec<_> = frames.figures().collect();
    assert_eq!(grids.len(), 2, "{:?}", frames.blocks);
    assert_eq!(grids[0].name, "frames_observation-images-main");
    assert_eq!(grids[1].name, "frames_observation-images-wrist");
    for g in &grids {
        assert_eq!(
            (g.width, g.height),
            (3 * (130 + 6) + 6, 3 * (H + 20 + 6) + 6)
        );
        let img = quovla_image::decode_encoded(&g.png).unwrap();
        assert_eq!(img.dimensions(), (g.width, g.height));
    }
    // The first thumbnail of the image camera is episode 0's frame 0, unscaled.
    let grid = quovla_image::decode_encoded(&grids[0].png).unwrap();
    let first = rgb_frame(0);
    for (x, y) in [(0u32, 0u32), (W - 1, H - 1), (7, 11)] {
        let p = grid.get_pixel(6 + x, 6 + 20 + y).0;
        let at = ((y * W + x) * 3) as usize;
        assert_eq!(&p[..], &first[at..at + 3]);
    }
    assert!(!frames.blocks.iter().any(|b| matches!(b, Block::Warning(_))));
}

#[test]
fn the_written_page_embeds_every_picture_and_writes_them_beside_it() {
    let tmp = TempDir::new("report-write");
    let root = frame_dataset(tmp.path());
    let r = build(&root).unwrap();
    let html = tmp.join("out/page.html");
    let w = write(&r, &html).unwrap();
    assert_eq!(w.files, tmp.join("out/page_files"));
    let page = std::fs::read_to_string(&html).unwrap();
    assert_eq!(
        page.matches("<img src=\"data:image/png;base64,").count(),
        w.figures
    );
    assert!(w.figures >= 7, "{}", w.figures);
    for f in r.figures() {
        assert_eq!(
            std::fs::read(w.files.join(format!("{}.png", f.name))).unwrap(),
            f.png
        );
    }
    assert!(!page.contains("<script"));
    assert!(page.contains("observation.state dim 2 (gripper): constant"));
    // Written again: replaced, and nothing is left beside.
    write(&r, &html).unwrap();
    let mut left: Vec<_> = std::fs::read_dir(tmp.join("out"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, ["page.html", "page_files"]);
    // A folder as the output is refused, naming it.
    let e = write(&r, tmp.path()).unwrap_err();
    assert!(e.to_string().contains("is a folder"), "{e}");
}

#[test]
fn damaged_stats_and_sync_reports_are_errors_or_marked_missing() {
    let tmp = TempDir::new("report-damaged");
    let root = frame_dataset(tmp.path());
    let stats_path = root.join("meta/stats.json");
    let stats = std::fs::read(&stats_path).unwrap();

    // Cut in half: the dataset cannot be opened; the error names the file.
    std::fs::write(&stats_path, &stats[..stats.len() / 2]).unwrap();
    let e = build(&root).unwrap_err();
    let msg = format!("{e}: {}", std::error::Error::source(&e).unwrap());
    assert!(matches!(e, ReportError::Dataset(_)));
    assert!(msg.contains("meta/stats.json"), "{msg}");

    // Valid JSON, but the state entry lost its quantiles and the action entry is garbage.
    let mut doc: serde_json::Value = serde_json::from_slice(&stats).unwrap();
    doc["observation.state"]
        .as_object_mut()
        .unwrap()
        .remove("q01");
    doc["action"] = serde_json::json!("garbage");
    std::fs::write(&stats_path, serde_json::to_vec(&doc).unwrap()).unwrap();
    // And the sync report is cut short.
    let sync_path = root.join("meta/quovla/sync_report.json");
    let sync = std::fs::read(&sync_path).unwrap();
    std::fs::write(&sync_path, &sync[..sync.len() / 3]).unwrap();

    let r = build(&root).unwrap();
    let state = r.section("observation-state").unwrap();
    let missing: Vec<_> = state.missing().collect();
    assert_eq!(missing.len(), 1);
    assert!(missing[0].reason.contains("no q01/q99"), "{missing:?}");
    assert_eq!(
        state.tables().next().unwrap().column("q01").unwrap(),
        ["–"; 3]
    );
    // The histograms are drawn all the same, without the range.
    assert_eq!(state.figures().count(), 1);
    let action = r.section("action").unwrap();
    assert!(action
        .missing()
        .next()
        .unwrap()
        .reason
        .contains("does not parse"));
    let sync = r.section("sync").unwrap();
    assert!(sync
        .missing()
        .next()
        .unwrap()
        .what
        .contains("sync_report.json"));
    let all = flags_text(&r);
    assert!(
        all.contains("observation.state: no usable stored statistics"),
        "{all}"
    );
    assert!(all.contains("sync_report.json is unreadable"), "{all}");
    // The page still writes.
    write(&r, &tmp.join("damaged.html")).unwrap();
}

#[test]
fn a_chunk_dataset_report_shows_split_padding_and_normalized_dims() {
    let tmp = TempDir::new("report-chunks");
    let frames = frame_dataset(tmp.path());
    let chunks = tmp.join("chunks");
    build_chunks(
        &frames,
        &chunks,
        &ChunkOptions {
            horizon: 10,
            val_fraction: 0.25,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(detect(&chunks).unwrap(), Subject::ChunkDataset);
    let r = build(&chunks).unwrap();
    let split = r.section("split").unwrap().tables().next().unwrap();
    assert_eq!(split.column("split").unwrap(), ["train", "validation"]);
    let rows: Vec<u64> = split
        .column("rows")
        .unwrap()
        .iter()
        .map(|v| v.parse().unwrap())
        .collect();
    assert_eq!(rows.iter().sum::<u64>(), (12 + 13 + 14 + 15) as u64);
    assert!(rows.iter().all(|&n| n > 0), "{rows:?}");
    // Padding: an episode of n frames has 10 steps per row, of which sum_{k} max(0, k - (n - 1 - i))...
    // counted directly here from the definition.
    let mut padded = 0u64;
    for n in [12u64, 13, 14, 15] {
        for i in 0..n {
            padded += (0..10).filter(|k| i + k >= n).count() as u64;
        }
    }
    let pad = r.section("padding").unwrap().tables().next().unwrap();
    let steps: u64 = pad
        .column("action steps")
        .unwrap()
        .iter()
        .map(|v| v.parse::<u64>().unwrap())
        .sum();
    assert_eq!(steps, 54 * 10);
    let shown: Vec<f64> = pad
        .column("padded steps")
        .unwrap()
        .iter()
        .map(|v| v.trim_end_matches(" %").parse::<f64>().unwrap())
        .collect();
    let weighted: f64 = shown
        .iter()
        .zip(&rows)
        .map(|(p, &n)| p / 100.0 * (n * 10) as f64)
        .sum();
    assert!(
        (weighted - padded as f64).abs() < 1.0,
        "{weighted} vs {padded}"
    );
    assert_eq!(
        r.section("padding").unwrap().figures().next().unwrap().name,
        "padding_per_step"
    );
    // Normalized state: the constant gripper is degenerate (listed by chunk_info.json).
    let state = r.section("state").unwrap().tables().next().unwrap();
    let flags = state.column("flags").unwrap();
    assert!(flags[2].contains("normalizes to 0"), "{flags:?}");
    assert_eq!(flags[0], "");
    // Quantile-normalized values sit in about [−1, 1]; about 2 % fall outside.
    let min: f64 = state.column("min").unwrap()[0].parse().unwrap();
    assert!((-1.2..-0.9).contains(&min), "{min}");
    assert!(r.section("norm-stats").unwrap().tables().count() == 2);
    assert!(flags_text(&r).contains("state dim 2 (gripper)"));
    // A damaged chunk_info.json asking for an absurd horizon is refused, not allocated.
    let copy = tmp.join("chunks-damaged");
    std::fs::create_dir_all(copy.join("meta")).unwrap();
    let mut info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(chunks.join("meta/chunk_info.json")).unwrap())
            .unwrap();
    info["horizon"] = serde_json::json!(1u64 << 50);
    std::fs::write(copy.join("meta/chunk_info.json"), info.to_string()).unwrap();
    let e = build(&copy).unwrap_err();
    let msg = format!("{e}: {}", std::error::Error::source(&e).unwrap());
    assert!(
        msg.contains("chunk_info.json: horizon 1125899906842624"),
        "{msg}"
    );
    // Sample frames from the chunk rows: the PNG camera and the video camera's frame units.
    let frames = r.section("frames").unwrap();
    let grids: Vec<_> = frames.figures().collect();
    assert_eq!(grids.len(), 2, "{:?}", frames.blocks);
    assert!(
        !frames.blocks.iter().any(|b| matches!(b, Block::Warning(_))),
        "{:?}",
        frames.blocks
    );
    let grid = quovla_image::decode_encoded(&grids[0].png).unwrap();
    let first = rgb_frame(0);
    let p = grid.get_pixel(6 + 7, 6 + 20 + 11).0;
    let at = ((11 * W + 7) * 3) as usize;
    assert_eq!(&p[..], &first[at..at + 3]);
}

const METRICS: &str = r#"{"step":10,"loss":3.9,"l_q":1.9,"l_tc":0.0001,"l_r":2.0,"hinge_active":0.125,"gate":0.55,"quant_error":0.0068,"lr":0.0002,"grad_norm":13.1,"samples_per_s":7.5,"truncated_prompts":0}
{"step":20,"loss":1.8,"l_q":0.9,"l_tc":0.01,"l_r":0.9,"hinge_active":0.5,"gate":0.5504,"quant_error":0.0069,"lr":0.0004,"grad_norm":8.2,"samples_per_s":10.0,"truncated_prompts":0}
{"validation":{"action_mse":0.07,"baseline_mse":0.0485,"flow_loss":0.41,"samples":78,"step":20}}
{"step":30,"loss":1.1,"l_q":0.55,"l_tc":0.015,"l_r":0.55,"hinge_active":0.25,"gate":0.5505,"quant_error":0.0068,"lr":0.0006,"grad_norm":6.8,"samples_per_s":8.4,"truncated_prompts":2}
{"validation":{"action_mse":0.039,"baseline_mse":0.0485,"flow_loss":0.35,"samples":78,"step":30}}
{"step":40,"loss":0.8"#;

#[test]
fn a_training_run_report_shows_losses_gate_hinge_and_validation() {
    let tmp = TempDir::new("report-run");
    let run = tmp.join("run");
    std::fs::create_dir_all(run.join("checkpoints/step-000030")).unwrap();
    std::fs::write(run.join("metrics.jsonl"), METRICS).unwrap();
    assert_eq!(detect(&run).unwrap(), Subject::TrainingRun);
    let r = build(&run).unwrap();
    let overview = r.section("overview").unwrap();
    let t = overview.tables().next().unwrap();
    let values = t.column("value").unwrap();
    assert!(values.contains(&"step-000030"), "{values:?}");
    assert!(
        values.contains(&"1.8 → 1.1") || values.contains(&"3.9 → 1.1"),
        "{values:?}"
    );
    // The cut last line is said, and the rest kept.
    assert!(overview
        .blocks
        .iter()
        .any(|b| matches!(b, Block::Warning(w) if w.contains("line 6: cut short"))));
    let all = flags_text(&r);
    assert!(all.contains("line 6: cut short"), "{all}");
    assert!(all.contains("2 prompts were cut"), "{all}");
    let names: Vec<_> = r.figures().map(|f| f.name.as_str()).collect();
    for want in ["loss", "gate", "hinge", "validation_mse"] {
        assert!(names.contains(&want), "{names:?}");
    }
    let v = r.section("validation").unwrap().tables().next().unwrap();
    assert_eq!(v.column("action MSE").unwrap(), ["0.07", "0.039"]);
    assert!(v.rows[0][2].flagged, "above the baseline");
    assert!(!v.rows[1][2].flagged);
    assert_eq!(v.column("MSE / baseline").unwrap()[1], "0.8041");
    // The last validation beats the baseline: no flag about it.
    assert!(!all.contains("not below the mean-action baseline"), "{all}");
}

#[test]
fn bad_arguments_and_files_are_clear_errors() {
    let tmp = TempDir::new("report-bad");
    let e = build(tmp.path()).unwrap_err();
    assert!(matches!(e, ReportError::Unrecognized(_)));
    assert!(e.to_string().contains("not a frame dataset"), "{e}");
    let file = tmp.write("x.txt", "hello");
    assert!(build(&file)
        .unwrap_err()
        .to_string()
        .contains("not a folder"));
    assert!(build(&tmp.join("nowhere")).is_err());

    // metrics.jsonl without one record.
    let run = tmp.join("run");
    std::fs::create_dir_all(&run).unwrap();
    for text in ["", "{\"step\":", "not json at all\n{also not}\n"] {
        std::fs::write(run.join("metrics.jsonl"), text).unwrap();
        let e = build(&run).unwrap_err();
        assert!(
            e.to_string().contains("metrics.jsonl: holds no step"),
            "{e}"
        );
    }
    // A run without validation passes: the section is marked missing.
    std::fs::write(run.join("metrics.jsonl"), METRICS.lines().next().unwrap()).unwrap();
    let r = build(&run).unwrap();
    assert!(r.section("validation").unwrap().missing().next().is_some());

    // A frame dataset whose info.json is cut: an error naming it.
    let root = frame_dataset(&tmp.join("ds"));
    let info = std::fs::read(root.join("meta/info.json")).unwrap();
    std::fs::write(root.join("meta/info.json"), &info[..info.len() / 2]).unwrap();
    let e = build(&root).unwrap_err();
    let msg = format!("{e}: {}", std::error::Error::source(&e).unwrap());
    assert!(msg.contains("info.json"), "{msg}");
}
