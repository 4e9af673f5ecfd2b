//! Shared fixtures: a small dataset spec, episodes with PNG frames, temp folders.

#![allow(dead_code)]

use std::path::Path;

use bytes::Bytes;
use quovla_dataset::*;

pub const STATE_DIM: usize = 7;
pub const ACTION_DIM: usize = 7;
pub const CAM_W: u32 = 8;
pub const CAM_H: u32 = 6;
pub const CAM: &str = "observation.images.front";

/// A fresh empty folder under the system temp dir, removed on drop.
pub use quovla_testkit::TempDir;

pub fn spec() -> DatasetSpec {
    DatasetSpec {
        fps: 10,
        robot_type: Some("panda".into()),
        state: Some(VectorFeature::state(
            (0..STATE_DIM).map(|i| format!("joint_{i}")),
        )),
        action: Some(VectorFeature::action(
            (0..ACTION_DIM).map(|i| format!("cmd_{i}")),
        )),
        extra: vec![],
        cameras: vec![CameraFeature {
            key: CAM.into(),
            height: CAM_H,
            width: CAM_W,
            channels: 3,
            image_format: ImageFormat::Png,
            video: None,
        }],
    }
}

/// An RGB PNG whose pixels depend on `seed` (so frames differ and stats are non-trivial).
pub fn png(seed: u32, width: u32, height: u32) -> Bytes {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().expect("png header");
        let data: Vec<u8> = (0..width * height)
            .flat_map(|p| {
                let v = p.wrapping_mul(7).wrapping_add(seed.wrapping_mul(13));
                [
                    (v % 256) as u8,
                    ((v / 3) % 256) as u8,
                    (255 - v % 256) as u8,
                ]
            })
            .collect();
        w.write_image_data(&data).expect("png data");
    }
    Bytes::from(out)
}

/// Episode `e` with `n` frames: values encode (episode, frame, dim) so read-back is checkable.
pub fn episode(e: usize, n: usize, task: &str) -> Episode {
    let val = |f: usize, d: usize, off: f32| e as f32 * 100.0 + f as f32 + d as f32 * 0.125 + off;
    Episode {
        task: task.into(),
        timestamps: (0..n).map(|i| i as f32 / 10.0).collect(),
        state: (0..n)
            .flat_map(|f| (0..STATE_DIM).map(move |d| val(f, d, 0.0)))
            .collect(),
        action: (0..n)
            .flat_map(|f| (0..ACTION_DIM).map(move |d| val(f, d, 0.5)))
            .collect(),
        extra: vec![],
        images: vec![(0..n)
            .map(|f| png((e * 1000 + f) as u32, CAM_W, CAM_H))
            .collect()],
        videos: vec![],
        metadata: [
            (
                "source".to_string(),
                serde_json::json!(format!("log-{e}.mcap")),
            ),
            (
                "start_ns".to_string(),
                serde_json::json!(1_700_000_000_000_000_000u64 + e as u64),
            ),
        ]
        .into_iter()
        .collect(),
    }
}

/// Three episodes (5, 3, 4 frames), two tasks.
pub fn episodes() -> Vec<Episode> {
    vec![
        episode(0, 5, "pick up the red block"),
        episode(1, 3, "open the drawer"),
        episode(2, 4, "pick up the red block"),
    ]
}

/// Writes the standard small dataset at `target`.
pub fn write_small(target: &Path, options: WriteOptions) -> DatasetSummary {
    let mut w = DatasetWriter::create(target, spec(), options).expect("create");
    for ep in episodes() {
        w.write_episode(&ep).expect("write episode");
    }
    w.finish().expect("finish")
}

/// Every file under `root`, relative, sorted.
pub fn list_files(root: &Path) -> Vec<String> {
    fn walk(base: &Path, dir: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(dir).expect("read dir") {
            let p = e.expect("dir entry").path();
            if p.is_dir() {
                walk(base, &p, out);
            } else {
                out.push(
                    p.strip_prefix(base)
                        .expect("under base")
                        .to_string_lossy()
                        .replace('\\', "/"),
                );
            }
        }
    }
    let mut out = Vec::new();
    walk(root, root, &mut out);
    out.sort();
    out
}

/// Names in `dir` (files and folders), sorted.
pub fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .expect("read dir")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

/// A copy of the dataset (or any folder) at `from`, file by file.
pub fn copy_dir(from: &Path, to: &Path) {
    for f in list_files(from) {
        let dst = to.join(&f);
        std::fs::create_dir_all(dst.parent().expect("parent")).expect("mkdir");
        std::fs::copy(from.join(&f), dst).expect("copy");
    }
}
