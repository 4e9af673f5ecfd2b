//! Video cameras through the dataset: written as MP4 (both codecs), read back decoded at each
//! row's timestamp, stats recomputed exactly, chunked as frame units that decode to the same
//! frames, validated; a damaged or missing video file is a finding naming it.

#![allow(clippy::unwrap_used)]

use bytes::Bytes;

use crate::common::*;
use quovla_dataset::*;

const W: u32 = 32;
const H: u32 = 24;

fn video_spec(codec: quovla_video::VideoCodec) -> DatasetSpec {
    let mut s = spec();
    s.cameras.push(CameraFeature::video(
        "side",
        H,
        W,
        quovla_video::EncodeSettings {
            codec,
            ..Default::default()
        },
    ));
    s
}

/// A smooth RGB8 frame that changes with `seed`.
fn rgb(seed: usize) -> Bytes {
    let mut out = Vec::with_capacity((W * H * 3) as usize);
    for y in 0..H as usize {
        for x in 0..W as usize {
            out.extend_from_slice(&[(x * 8 + seed * 5) as u8, (y * 10) as u8, (seed * 17) as u8]);
        }
    }
    Bytes::from(out)
}

fn psnr(a: &[u8], b: &[u8]) -> f64 {
    let mse = a
        .iter()
        .zip(b)
        .map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2))
        .sum::<f64>()
        / a.len() as f64;
    10.0 * (255.0f64.powi(2) / mse.max(1e-9)).log10()
}

fn write_video(root: &std::path::Path, codec: quovla_video::VideoCodec) -> Vec<Vec<Bytes>> {
    let mut w = DatasetWriter::create(root, video_spec(codec), WriteOptions::default()).unwrap();
    let mut sources = Vec::new();
    for (e, n) in [(0usize, 5usize), (1, 8), (2, 3)] {
        let mut ep = episode(e, n, "task");
        let frames: Vec<Bytes> = (0..n).map(|f| rgb(e * 10 + f)).collect();
        ep.images.push(frames.clone());
        sources.push(frames);
        w.write_episode(&ep).unwrap();
    }
    w.finish().unwrap();
    sources
}

#[test]
fn video_cameras_round_trip_restat_chunk_and_validate() {
    let tmp = TempDir::new("video-ds");
    for codec in [
        quovla_video::VideoCodec::H264,
        quovla_video::VideoCodec::Av1,
    ] {
        let root = tmp.path().join(format!("ds-{codec}"));
        let sources = write_video(&root, codec);
        let file = root.join("videos/observation.images.side/chunk-000/file-000.mp4");
        assert!(file.is_file(), "{codec}");
        let info: serde_json::Value =
            serde_json::from_slice(&std::fs::read(root.join("meta/info.json")).unwrap()).unwrap();
        let feat = &info["features"]["observation.images.side"];
        assert_eq!(feat["dtype"], "video");
        assert_eq!(feat["info"]["video.codec"], codec.name());
        assert_eq!(info["video_path"], layout::DEFAULT_VIDEO_PATH);

        // Decoded at each row's timestamp, close to what was written; episodes chain in the file.
        let ds = Dataset::open(&root).unwrap();
        let locs: Vec<_> = ds.episodes().iter().map(|e| e.videos[0].clone()).collect();
        assert_eq!((locs[0].from_timestamp, locs[1].from_timestamp), (0.0, 0.5));
        assert_eq!(locs[1].to_timestamp, locs[2].from_timestamp);
        for (ep, src) in ds.read_episodes(ReadOptions::default()).zip(&sources) {
            let ep = ep.unwrap();
            let cam = ep.images("observation.images.side").unwrap();
            assert_eq!(cam.rgb_size, Some((W, H)));
            // Tiny frames with strong colour gradients lose to 4:2:0 and the quantizer: the
            // check is a floor and that each frame is nearer its own source than the others.
            for (i, got) in cam.frames.iter().enumerate() {
                let p = psnr(got, &src[i]);
                assert!(p > 20.0, "{codec} frame {i}: PSNR {p:.1} dB");
                for (j, other) in src.iter().enumerate().filter(|(j, _)| *j != i) {
                    assert!(
                        psnr(got, other) < p,
                        "{codec}: frame {i} is nearer source {j}"
                    );
                }
            }
        }

        // Stats recomputed from the decoded frames equal what the writer stored.
        let written = std::fs::read(root.join("meta/stats.json")).unwrap();
        assert!(!restats(&root).unwrap().stats_changed, "{codec}");
        assert_eq!(
            std::fs::read(root.join("meta/stats.json")).unwrap(),
            written
        );
        let report = validate(
            &root,
            &ValidateOptions {
                deep: true,
                ..Default::default()
            },
        );
        assert!(report.is_ok(), "{codec}: {:?}", report.findings);

        // Chunked as frame units, each decoding alone to the reader's frame.
        let chunks = tmp.path().join(format!("chunks-{codec}"));
        build_chunks(
            &root,
            &chunks,
            &ChunkOptions {
                horizon: 2,
                max_dim: 10,
                val_fraction: 0.0,
                ..Default::default()
            },
        )
        .unwrap();
        let report = validate(
            &chunks,
            &ValidateOptions {
                deep: true,
                ..Default::default()
            },
        );
        assert!(report.is_ok(), "{codec}: {:?}", report.findings);
        let decoded: Vec<Bytes> = ds
            .read_episodes(ReadOptions::default())
            .flat_map(|e| {
                e.unwrap()
                    .images("observation.images.side")
                    .unwrap()
                    .frames
                    .clone()
            })
            .collect();
        let cd = ChunkDataset::open(&chunks).unwrap();
        let cam = cd
            .info()
            .cameras
            .iter()
            .position(|c| c == "observation.images.side")
            .unwrap();
        let mut units = Vec::new();
        for rows in cd.read_rows(Split::Train, true) {
            units.extend(rows.unwrap().images[cam].clone());
        }
        assert_eq!(units.len(), decoded.len());
        for (unit, want) in units.iter().zip(&decoded) {
            assert!(quovla_video::is_frame_unit(unit));
            let (got, w, h) = quovla_video::decode_frame_unit(unit).unwrap();
            assert_eq!((w, h), (W, H));
            assert_eq!(&got[..], &want[..], "{codec}");
        }
    }
}

#[test]
fn a_truncated_or_missing_video_file_is_a_finding_naming_it() {
    let tmp = TempDir::new("video-bad");
    let root = tmp.path().join("ds");
    write_video(&root, quovla_video::VideoCodec::H264);
    let file = root.join("videos/observation.images.side/chunk-000/file-000.mp4");
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() / 2]).unwrap();
    let report = validate(&root, &ValidateOptions::default());
    assert!(!report.is_ok());
    assert!(
        report
            .findings
            .iter()
            .any(|f| f.message.contains("file-000.mp4")),
        "{:?}",
        report.findings
    );
    std::fs::remove_file(&file).unwrap();
    let report = validate(&root, &ValidateOptions::default());
    assert!(report
        .findings
        .iter()
        .any(|f| f.message.contains("file-000.mp4")));
    // Reading it is an error naming the episode and the file, not a panic.
    let ds = Dataset::open(&root).unwrap();
    let err = ds
        .read_episodes(ReadOptions::default())
        .next()
        .unwrap()
        .unwrap_err();
    assert!(
        err.to_string().contains("episode 0") && err.to_string().contains("file-000.mp4"),
        "{err}"
    );
}

#[test]
fn rows_off_the_video_grid_are_findings_naming_the_timestamp() {
    let tmp = TempDir::new("video-grid");
    let root = tmp.path().join("ds");
    let mut w = DatasetWriter::create(
        &root,
        video_spec(quovla_video::VideoCodec::H264),
        WriteOptions::default(),
    )
    .unwrap();
    let mut ep = episode(0, 4, "task");
    // Frame 2 claims 0.25 s; the video (10 fps) shows its frames at 0.2 and 0.3 s.
    ep.timestamps = vec![0.0, 0.1, 0.25, 0.3];
    ep.images.push((0..4).map(rgb).collect());
    w.write_episode(&ep).unwrap();
    w.finish().unwrap();
    let report = validate(
        &root,
        &ValidateOptions {
            deep: true,
            ..Default::default()
        },
    );
    let grid: Vec<_> = report
        .findings
        .iter()
        .filter(|f| f.message.contains("0.250000") && f.message.contains("file-000.mp4"))
        .collect();
    assert!(!grid.is_empty(), "{:?}", report.findings);
    assert_eq!(grid[0].episode, Some(0));
    assert_eq!(grid[0].feature.as_deref(), Some("observation.images.side"));
}
