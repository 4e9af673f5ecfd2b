//! The reader on a dataset written by LeRobot 0.4.4 itself
//! (`tests/fixtures/make_lerobot_fixture.py`): pandas-indexed tasks (`__index_level_0__`,
//! large strings), `element`-named lists, a `fingerprint` in the huggingface metadata,
//! LeRobot's stats columns.

use std::path::PathBuf;

use quovla_dataset::*;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot_v30_images")
}

#[test]
fn reads_a_dataset_written_by_lerobot() {
    let ds = Dataset::open(&fixture()).expect("open");
    assert_eq!(ds.info().fps, 10);
    assert_eq!(ds.info().total_frames, 7);
    assert_eq!(ds.tasks(), ["task 0", "task 1"]);
    let eps = ds.episodes();
    assert_eq!(eps.len(), 2);
    assert_eq!((eps[1].dataset_from_index, eps[1].dataset_to_index), (3, 7));
    assert_eq!(eps[1].tasks, vec!["task 1".to_string()]);
    assert!(eps[0].metadata.is_none());
    let read: Vec<EpisodeData> = ds
        .read_episodes(ReadOptions::default())
        .collect::<Result<_>>()
        .expect("read");
    assert_eq!(
        read.iter().map(EpisodeData::len).collect::<Vec<_>>(),
        vec![3, 4]
    );
    for (e, ep) in read.iter().enumerate() {
        assert_eq!(ep.task_index, vec![e as i64; ep.len()]);
        let state = ep.state().expect("state");
        let action = ep.action().expect("action");
        assert_eq!(state.dim, 7);
        for f in 0..ep.len() {
            let want: Vec<f32> = (0..7)
                .map(|d| (10 * e + f) as f32 + d as f32 / 8.0)
                .collect();
            assert_eq!(state.row(f), Some(&want[..]));
            let want: Vec<f32> = want.iter().map(|v| v + 0.5).collect();
            assert_eq!(action.row(f), Some(&want[..]));
            assert!((ep.timestamps[f] - f as f32 / 10.0).abs() < 1e-6);
        }
        let cam = ep.images("observation.images.front").expect("camera");
        for (f, png) in cam.frames.iter().enumerate() {
            let (rgb, w, h) = stats::decode_rgb(png).expect("decode");
            assert_eq!((w, h), (8, 6));
            // pixel (y=2, x=3) = (10e + f + 3, 80, 255 - 90)
            let p = (2 * 8 + 3) * 3;
            assert_eq!(&rgb[p..p + 3], &[(10 * e + f + 3) as u8, 80, 165]);
        }
    }
    let stats = ds.stats().expect("stats");
    assert_eq!(stats["observation.state"]["count"], serde_json::json!([7]));
}
