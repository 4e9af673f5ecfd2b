//! The loaders over a small chunk dataset (6 episodes, two cameras) built once per test
//! binary: epoch coverage, resuming, validation order, camera selection.
#![allow(clippy::unwrap_used)]
use std::collections::BTreeSet;

use bytes::Bytes;
use candle_core::{Device, Tensor};
use quovla_dataset::{
    build_chunks, CameraFeature, ChunkDataset, ChunkOptions, DatasetSpec, DatasetWriter, Episode,
    ImageFormat, Split, VectorFeature, WriteOptions,
};

use super::*;
use crate::config::AugmentConfig;

const LENGTHS: [usize; 6] = [5, 7, 4, 6, 8, 3];

/// A uniform PNG whose colour encodes (episode, frame).
fn png(w: u32, h: u32, e: usize, f: usize) -> Bytes {
    use quovla_image::PngCompression;
    use quovla_image::{encode, OutputFormat};
    let img = quovla_image::RgbImage::from_pixel(w, h, quovla_image::Rgb(color(e, f)));
    Bytes::from(encode(&img, OutputFormat::Png(PngCompression::Fast)).unwrap())
}

fn color(e: usize, f: usize) -> [u8; 3] {
    [(e * 40) as u8, (f * 20) as u8, 100]
}

/// A chunk dataset of 6 episodes (33 rows), 2-d state and action, cameras `main` (8×6) and
/// `wrist` (6×6), horizon 4, max_dim 4, one validation episode. Built once per test binary.
fn dataset() -> &'static ChunkDataset {
    static DS: std::sync::OnceLock<ChunkDataset> = std::sync::OnceLock::new();
    DS.get_or_init(|| {
        let root = std::env::temp_dir().join(format!("quovla-loader-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let spec = DatasetSpec {
            fps: 10,
            robot_type: None,
            state: Some(VectorFeature::state(["s0", "s1"])),
            action: Some(VectorFeature::action(["a0", "a1"])),
            extra: vec![],
            cameras: vec![
                CameraFeature::rgb("main", 6, 8, ImageFormat::Png),
                CameraFeature::rgb("wrist", 6, 6, ImageFormat::Png),
            ],
        };
        let frames = root.join("frames");
        let mut w = DatasetWriter::create(&frames, spec, WriteOptions::default()).unwrap();
        for (e, &n) in LENGTHS.iter().enumerate() {
            w.write_episode(&Episode {
                task: format!("task {}", e % 2),
                timestamps: (0..n).map(|i| i as f32 / 10.0).collect(),
                state: (0..n).flat_map(|i| [e as f32, i as f32]).collect(),
                action: (0..n).flat_map(|i| [i as f32 * 0.5, -(e as f32)]).collect(),
                images: vec![
                    (0..n).map(|i| png(8, 6, e, i)).collect(),
                    (0..n).map(|i| png(6, 6, e, i)).collect(),
                ],
                ..Default::default()
            })
            .unwrap();
        }
        w.finish().unwrap();
        let chunks = root.join("chunks");
        build_chunks(
            &frames,
            &chunks,
            &ChunkOptions {
                horizon: 4,
                max_dim: 4,
                val_fraction: 0.2,
                ..ChunkOptions::default()
            },
        )
        .unwrap();
        ChunkDataset::open(&chunks).unwrap()
    })
}

fn options(batch: usize, augment: bool) -> LoaderOptions {
    let ds = dataset();
    LoaderOptions {
        batch_size: batch,
        seed: 7,
        cameras: ds.info().cameras.clone(),
        image_size: 16,
        augment: augment.then(AugmentConfig::default),
        shuffle_buffer: 10,
        prefetch: 2,
    }
}

fn rows_of(split: Split) -> Vec<(i64, i64)> {
    let ds = dataset();
    ds.info()
        .split
        .episodes(split)
        .iter()
        .flat_map(|&e| (0..LENGTHS[e as usize] as i64).map(move |f| (e as i64, f)))
        .collect()
}

/// Pixels of a `[B, 3, 16, 16]` batch.
struct Px(Vec<f32>);

impl Px {
    fn at(&self, b: usize, c: usize, y: usize, x: usize) -> f32 {
        self.0[((b * 3 + c) * 16 + y) * 16 + x]
    }
}

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
        .iter()
        .map(|x| x.to_bits())
        .collect()
}

fn same(a: &Batch, b: &Batch) -> bool {
    a.episode_index == b.episode_index
        && a.frame_index == b.frame_index
        && a.prompts == b.prompts
        && bits(&a.state) == bits(&b.state)
        && bits(&a.actions) == bits(&b.actions)
        && bits(&a.action_is_pad) == bits(&b.action_is_pad)
        && a.images
            .iter()
            .zip(&b.images)
            .all(|(x, y)| bits(x) == bits(y))
}

#[test]
fn training_batches_cover_each_epoch_once() {
    let ds = dataset();
    let train = rows_of(Split::Train);
    let b = 4;
    let mut loader =
        TrainLoader::new(ds, options(b, false), LoaderState::default(), &Device::Cpu).unwrap();
    let bpe = loader.batches_per_epoch();
    assert_eq!(bpe as usize, train.len() / b);
    assert_eq!(loader.shape().state_dim, 2);
    assert_eq!(loader.shape().action_dim, 2);
    assert_eq!((loader.shape().horizon, loader.shape().max_dim), (4, 4));
    let mut epochs = Vec::new();
    for _ in 0..2 {
        let mut seen = Vec::new();
        for _ in 0..bpe {
            let batch = loader.next_batch().unwrap();
            assert_eq!(batch.len(), b);
            assert_eq!(batch.state.dims(), &[b, 4]);
            assert_eq!(batch.actions.dims(), &[b, 4, 4]);
            assert_eq!(batch.action_is_pad.dims(), &[b, 4]);
            assert_eq!(batch.images.len(), 2);
            assert_eq!(batch.images[0].dims(), &[b, 3, 16, 16]);
            let state = batch.state.to_vec2::<f32>().unwrap();
            let pad = batch.action_is_pad.to_vec2::<f32>().unwrap();
            let main = Px(batch.images[0]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap());
            let wrist = Px(batch.images[1]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap());
            for i in 0..b {
                let (e, f) = (batch.episode_index[i], batch.frame_index[i]);
                assert_eq!(batch.prompts[i], format!("task {}", e % 2));
                // Padding after the two real dims.
                assert_eq!(&state[i][2..], &[0.0, 0.0]);
                let len = LENGTHS[e as usize] as i64;
                let want: Vec<f32> = (0..4)
                    .map(|k| if f + k >= len { 1.0 } else { 0.0 })
                    .collect();
                assert_eq!(pad[i], want, "episode {e} frame {f}");
                // Uniform colours survive resize_with_pad in the middle; the main camera
                // (8×6 → 16×12) is padded black at the top.
                let c = color(e as usize, f as usize);
                for (ch, &cv) in c.iter().enumerate() {
                    let v = f32::from(cv) / 255.0 * 2.0 - 1.0;
                    assert!((main.at(i, ch, 8, 8) - v).abs() < 1e-6);
                    assert!((wrist.at(i, ch, 8, 8) - v).abs() < 1e-6);
                    assert_eq!(main.at(i, ch, 0, 8), -1.0);
                }
                assert!(batch.image_masks.iter().all(|m| m[i]));
                seen.push((e, f));
            }
        }
        assert_eq!(loader.state().cursor, 0);
        let unique: BTreeSet<_> = seen.iter().copied().collect();
        assert_eq!(unique.len(), seen.len(), "no row twice in an epoch");
        assert!(unique.iter().all(|r| train.contains(r)));
        epochs.push(seen);
    }
    assert_eq!(loader.state().epoch, 2);
    assert_ne!(epochs[0], epochs[1], "epochs are shuffled differently");
}

#[test]
fn resumed_loader_continues_with_the_next_batch() {
    let ds = dataset();
    let b = 3;
    let mut a =
        TrainLoader::new(ds, options(b, true), LoaderState::default(), &Device::Cpu).unwrap();
    let bpe = a.batches_per_epoch();
    let total = bpe as usize + 3; // across an epoch boundary
    let mut straight = Vec::new();
    let mut state_at = LoaderState::default();
    for i in 0..total {
        if i == 4 {
            state_at = a.state();
        }
        straight.push(a.next_batch().unwrap());
    }
    assert_eq!(
        state_at,
        LoaderState {
            epoch: 0,
            cursor: 4
        }
    );
    drop(a);
    let mut opts = options(b, true);
    opts.prefetch = 1;
    let mut r = TrainLoader::new(ds, opts, state_at, &Device::Cpu).unwrap();
    for (i, want) in straight.iter().enumerate().skip(4) {
        let got = r.next_batch().unwrap();
        assert!(same(&got, want), "batch {i}");
    }
    // Augmentation changed the images (the un-augmented loader gives other pixels).
    let mut plain =
        TrainLoader::new(ds, options(b, false), LoaderState::default(), &Device::Cpu).unwrap();
    let p = plain.next_batch().unwrap();
    assert_eq!(p.episode_index, straight[0].episode_index);
    assert_ne!(bits(&p.images[0]), bits(&straight[0].images[0]));
    // A cursor past the epoch is refused.
    let e = TrainLoader::new(
        ds,
        options(b, false),
        LoaderState {
            epoch: 0,
            cursor: bpe,
        },
        &Device::Cpu,
    )
    .unwrap_err();
    assert!(e.to_string().contains("cursor"), "{e}");
}

#[test]
fn validation_keeps_order_and_the_last_partial_batch() {
    let ds = dataset();
    let val = rows_of(Split::Validation);
    assert!(!val.is_empty());
    let b = 2;
    let loader = ValidationLoader::new(ds, &options(b, true), None, &Device::Cpu).unwrap();
    assert_eq!(loader.num_batches(), val.len().div_ceil(b));
    let mut seen = Vec::new();
    let mut sizes = Vec::new();
    for batch in loader {
        let batch = batch.unwrap();
        sizes.push(batch.len());
        let main = Px(batch.images[0]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap());
        for i in 0..batch.len() {
            let c = color(
                batch.episode_index[i] as usize,
                batch.frame_index[i] as usize,
            );
            assert!((main.at(i, 0, 8, 8) - (f32::from(c[0]) / 255.0 * 2.0 - 1.0)).abs() < 1e-6);
            seen.push((batch.episode_index[i], batch.frame_index[i]));
        }
    }
    assert_eq!(seen, val);
    assert_eq!(
        *sizes.last().unwrap(),
        if val.len().is_multiple_of(b) {
            b
        } else {
            val.len() % b
        }
    );
    let limited = ValidationLoader::new(ds, &options(b, false), Some(1), &Device::Cpu).unwrap();
    assert_eq!(limited.count(), 1);
}

#[test]
fn camera_selection_and_errors() {
    let ds = dataset();
    let info = ds.info();
    let cams = resolve_cameras(Some(&["wrist".to_string()]), info).unwrap();
    assert_eq!(cams, vec!["observation.images.wrist".to_string()]);
    let all = resolve_cameras(None, info).unwrap();
    assert_eq!(all.len(), 2);
    let e = resolve_cameras(Some(&["main".to_string(), "top".to_string()]), info)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("cameras[1]") && e.contains("top") && e.contains("main, wrist"),
        "{e}"
    );
    let mut o = options(64, false);
    o.cameras = cams;
    let e = TrainLoader::new(ds, o, LoaderState::default(), &Device::Cpu).unwrap_err();
    assert!(e.to_string().contains("fewer than batch_size 64"), "{e}");
}
