//! The export against the reader and the validator: a round trip through the v2.1 view, and
//! damaged v2.1 datasets giving findings, never a panic.

use std::path::Path;

use super::*;
use crate::reader::{Dataset, ReadOptions};
use crate::spec::{CameraFeature, DatasetSpec, Episode, ImageFormat, VectorFeature, WriteOptions};
use crate::validate::{validate, Check, ValidateOptions};
use crate::writer::DatasetWriter;

fn spec() -> DatasetSpec {
    DatasetSpec {
        fps: 10,
        robot_type: Some("arm".into()),
        state: Some(VectorFeature::state(["x", "y"])),
        action: Some(VectorFeature::action(["x", "y"])),
        extra: vec![],
        cameras: vec![
            CameraFeature {
                key: "observation.images.main".into(),
                height: 4,
                width: 6,
                channels: 3,
                image_format: ImageFormat::Png,
                video: None,
            },
            CameraFeature::video("side", 16, 16, Default::default()),
        ],
    }
}

fn episode(i: usize) -> Episode {
    let frames = 3 + i;
    let png = |f: usize| {
        let img = quovla_image::RgbImage::from_pixel(
            6,
            4,
            quovla_image::Rgb([(i * 40 + f * 7) as u8, 9, 200]),
        );
        bytes::Bytes::from(
            quovla_image::encode(&img, quovla_image::OutputFormat::Png(Default::default()))
                .expect("png"),
        )
    };
    Episode {
        task: format!("task {}", i % 2),
        timestamps: (0..frames).map(|f| f as f32 / 10.0).collect(),
        state: (0..frames * 2).map(|v| (v + i) as f32 * 0.5).collect(),
        action: (0..frames * 2).map(|v| (v * i) as f32 - 1.0).collect(),
        extra: vec![],
        images: vec![
            (0..frames).map(png).collect(),
            (0..frames)
                .map(|f| bytes::Bytes::from(vec![(i * 30 + f * 11) as u8; 16 * 16 * 3]))
                .collect(),
        ],
        videos: vec![],
        metadata: Default::default(),
    }
}

/// A v3.0 dataset of `n` episodes at `root`.
fn write_v30(root: &Path, n: usize) {
    let mut w = DatasetWriter::create(root, spec(), WriteOptions::default()).expect("writer");
    for i in 0..n {
        w.write_episode(&episode(i)).expect("episode");
    }
    w.finish().expect("finish");
}

fn exported(dir: &quovla_testkit::TempDir, n: usize, chunks_size: u32) -> std::path::PathBuf {
    write_v30(&dir.join("v30"), n);
    let options = ExportOptions {
        chunks_size,
        ..ExportOptions::default()
    };
    export_v21(&dir.join("v30"), &dir.join("v21"), &options).expect("export");
    dir.join("v21")
}

#[test]
fn export_reads_back_row_for_row_and_validates_clean() {
    let dir = quovla_testkit::TempDir::new("v21-roundtrip");
    let v21 = exported(&dir, 5, 2);
    let meta = MetaV21::read(&v21).expect("meta");
    assert_eq!((meta.info.total_chunks, meta.info.total_videos), (3, 5));
    assert!(v21.join("data/chunk-002/episode_000004.parquet").is_file());
    assert!(v21
        .join("videos/chunk-001/observation.images.side/episode_000003.mp4")
        .is_file());
    let view = meta.view(&v21).expect("view");
    let source = Dataset::open(&dir.join("v30")).expect("v30");
    let a: Vec<_> = source.read_episodes(ReadOptions::default()).collect();
    let b: Vec<_> = view.read_episodes(ReadOptions::default()).collect();
    assert_eq!(a.len(), b.len());
    for (a, b) in a.into_iter().zip(b) {
        let (a, b) = (a.expect("v30 episode"), b.expect("v21 episode"));
        assert_eq!(a.index, b.index);
        assert_eq!(a.timestamps, b.timestamps);
        assert_eq!(a.vectors, b.vectors);
        // PNG bytes copied; video frames decoded from the copied samples.
        assert_eq!(a.images, b.images);
    }
    let report = validate(&v21, &ValidateOptions::default());
    assert!(report.findings.is_empty(), "{:?}", report.findings);
    // Same input, same bytes; an existing output needs overwrite.
    let err = export_v21(&dir.join("v30"), &v21, &ExportOptions::default()).expect_err("exists");
    assert!(err.to_string().contains("exists"), "{err}");
}

#[test]
fn damaged_v21_datasets_give_findings() {
    let dir = quovla_testkit::TempDir::new("v21-damage");
    let v21 = exported(&dir, 4, 1000);
    let errors = |root: &Path, check: Check, needle: &str| {
        let r = validate(root, &ValidateOptions::default());
        assert!(!r.is_ok(), "no error for {needle}");
        assert!(
            r.of_check(check).any(|f| f.message.contains(needle)),
            "no {check:?} finding with {needle:?}: {:?}",
            r.findings
        );
    };
    let data = v21.join("data/chunk-000");
    std::fs::remove_file(data.join("episode_000001.parquet")).expect("rm");
    errors(&v21, Check::Layout, "episode_000001.parquet");
    let f = data.join("episode_000002.parquet");
    let bytes = std::fs::read(&f).expect("read");
    std::fs::write(&f, &bytes[..bytes.len() / 2]).expect("truncate");
    errors(&v21, Check::Layout, "episode_000002.parquet");

    let dir = quovla_testkit::TempDir::new("v21-damage-meta");
    let v21 = exported(&dir, 3, 1000);
    let eps = v21.join(EPISODES_PATH);
    let text = std::fs::read_to_string(&eps).expect("episodes");
    std::fs::write(&eps, text.replacen("\"length\": 4", "\"length\": 9", 1)).expect("write");
    errors(&v21, Check::Totals, "total_frames");
    std::fs::write(&eps, &text[..text.len() - 7]).expect("cut");
    errors(&v21, Check::Layout, "episodes.jsonl");
    std::fs::write(
        &eps,
        text.replacen("\"episode_index\": 1", "\"episode_index\": 7", 1),
    )
    .expect("write");
    errors(&v21, Check::Episodes, "episode_index 7");
    std::fs::write(&eps, &text).expect("restore");
    let stats = v21.join(EPISODES_STATS_PATH);
    let s = std::fs::read_to_string(&stats).expect("stats");
    let line = s.lines().next().expect("line");
    std::fs::write(
        &stats,
        s.replacen(line, &line.replacen("\"min\": [", "\"min\": [5", 1), 1),
    )
    .expect("write");
    errors(&v21, Check::Stats, "episodes_stats");
}

#[test]
fn versions_parse_with_a_clear_error() {
    assert_eq!("2.1".parse::<LeRobotVersion>(), Ok(LeRobotVersion::V21));
    assert_eq!("v3.0".parse::<LeRobotVersion>(), Ok(LeRobotVersion::V30));
    let err = "2.0".parse::<LeRobotVersion>().expect_err("2.0");
    assert!(err.contains("2.1") && err.contains("3.0"), "{err}");
}
