//! The chunk dataset: values, windows and padding, edge cases, meta, determinism,
//! atomicity, and a LeRobot-written source.

#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use std::path::PathBuf;

use crate::common::*;
use crate::support::*;
use quovla_dataset::chunk::*;
use quovla_dataset::*;

fn all_rows(c: &ChunkDataset, split: Split, images: bool) -> Vec<ChunkRows> {
    c.read_rows(split, images).collect::<Result<_>>().unwrap()
}

/// Every row of both splits, keyed by (episode, frame): (state, actions, pad, prompt).
type RowMap = std::collections::BTreeMap<(i64, i64), (Vec<f32>, Vec<f32>, Vec<bool>, String)>;

fn rows_by_frame(c: &ChunkDataset) -> RowMap {
    let (h, d) = (c.info().horizon, c.info().max_dim);
    let mut out = RowMap::new();
    for split in Split::ALL {
        for b in all_rows(c, split, false) {
            for r in 0..b.len() {
                out.insert(
                    (b.episode_index[r], b.frame_index[r]),
                    (
                        b.state[r * d..(r + 1) * d].to_vec(),
                        b.actions[r * h * d..(r + 1) * h * d].to_vec(),
                        b.action_is_pad[r * h..(r + 1) * h].to_vec(),
                        b.prompt[r].clone(),
                    ),
                );
            }
        }
    }
    out
}

fn norm(x: f32, q01: f64, q99: f64) -> f32 {
    quovla_stats::normalize_one(x, q01, q99, false)
}

#[test]
fn rows_hold_normalized_padded_state_and_shifted_action_windows() {
    let tmp = TempDir::new("chunk-values");
    let frames = tmp.path().join("frames");
    write_small(&frames, WriteOptions::default());
    let out = tmp.path().join("chunks");
    let opts = ChunkOptions {
        horizon: 4,
        max_dim: 10,
        ..Default::default()
    };
    let s = build_chunks(&frames, &out, &opts).unwrap();
    assert_eq!(s.rows, 12);
    assert_eq!((s.state_dim, s.action_dim), (7, 7));
    // 3 episodes, 10 %: one validation episode (at least one from 2 episodes on).
    assert_eq!(s.validation_episodes.len(), 1);
    assert_eq!(s.train_episodes.len(), 2);
    let c = ChunkDataset::open(&out).unwrap();
    let info = c.info();
    assert_eq!((info.horizon, info.max_dim, info.fps), (4, 10, 10));
    assert_eq!(info.state.names[0], "joint_0");
    assert_eq!(info.actions.names[6], "cmd_6");
    assert_eq!(info.total_rows, 12);
    assert_eq!(info.cameras, vec![CAM.to_string()]);
    let stats = Dataset::open(&frames).unwrap().stats().unwrap().clone();
    let q = |key: &str, q: &str, d: usize| stats[key][q][d].as_f64().unwrap();
    let eps = episodes();
    let rows = rows_by_frame(&c);
    assert_eq!(rows.len(), 12);
    for (e, ep) in eps.iter().enumerate() {
        let n = ep.len();
        for t in 0..n {
            let (state, actions, pad, prompt) = &rows[&(e as i64, t as i64)];
            assert_eq!(prompt, &ep.task);
            for d in 0..10 {
                let want = if d < 7 {
                    norm(
                        ep.state[t * 7 + d],
                        q(STATE_KEY, "q01", d),
                        q(STATE_KEY, "q99", d),
                    )
                } else {
                    0.0
                };
                assert_eq!(state[d].to_bits(), want.to_bits(), "state e{e} t{t} d{d}");
            }
            for k in 0..4 {
                let s = (t + k).min(n - 1);
                assert_eq!(pad[k], t + k >= n, "pad e{e} t{t} k{k}");
                for d in 0..10 {
                    let want = if d < 7 {
                        norm(
                            ep.action[s * 7 + d],
                            q(ACTION_KEY, "q01", d),
                            q(ACTION_KEY, "q99", d),
                        )
                    } else {
                        0.0
                    };
                    assert_eq!(actions[k * 10 + d].to_bits(), want.to_bits());
                }
            }
        }
    }
    // Images travel unchanged, with the frame writer's struct{bytes, path}.
    for split in Split::ALL {
        for b in all_rows(&c, split, true) {
            for r in 0..b.len() {
                let (e, t) = (b.episode_index[r] as usize, b.frame_index[r] as usize);
                assert_eq!(b.images[0][r], eps[e].images[0][t]);
            }
        }
    }
    // The norm stats used are stored, and their checksum is the file's sha256.
    let bytes = std::fs::read(out.join("meta/norm_stats.json")).unwrap();
    assert_eq!(sha256_hex(&bytes), info.normalization.norm_stats_sha256);
    assert_eq!(info.normalization.stats_origin, "stored");
    let ns = c.norm_stats().unwrap();
    assert_eq!(
        ns.norm_stats["state"].q01.as_ref().unwrap()[3],
        q(STATE_KEY, "q01", 3)
    );
    assert_eq!(
        ns.norm_stats["actions"].mean[0],
        stats[ACTION_KEY]["mean"][0].as_f64().unwrap()
    );
    // The source is recorded with the checksum of its info.json.
    let src_info = std::fs::read(frames.join("meta/info.json")).unwrap();
    assert_eq!(info.source.info_sha256, sha256_hex(&src_info));
    assert_eq!(
        PathBuf::from(&info.source.path),
        std::path::absolute(&frames).unwrap()
    );
    assert_eq!(info.source.total_frames, 12);
}

#[test]
fn short_and_single_frame_episodes_pad_with_the_last_action() {
    let tmp = TempDir::new("chunk-short");
    let frames = tmp.path().join("frames");
    let mut w = DatasetWriter::create(&frames, robot_spec(3, 10), WriteOptions::default()).unwrap();
    for (e, n) in [1usize, 2, 5, 60].into_iter().enumerate() {
        w.write_episode(&robot_episode(e, n, 3, 10, "t")).unwrap();
    }
    w.finish().unwrap();
    let out = tmp.path().join("chunks");
    build_chunks(&frames, &out, &ChunkOptions::default()).unwrap();
    let c = ChunkDataset::open(&out).unwrap();
    let rows = rows_by_frame(&c);
    let (h, d) = (50, 32);
    // Single frame: every step is the one action, steps 1.. are pads.
    let (_, a, pad, _) = &rows[&(0, 0)];
    assert!(!pad[0] && pad[1..].iter().all(|&p| p));
    for k in 1..h {
        assert_eq!(&a[k * d..(k + 1) * d], &a[..d]);
    }
    // Two frames: row 0 = [a0, a1, a1, ...], row 1 = [a1, a1, ...].
    let (_, a0, p0, _) = &rows[&(1, 0)];
    let (_, a1, p1, _) = &rows[&(1, 1)];
    assert_eq!(p0.iter().filter(|&&p| !p).count(), 2);
    assert_eq!(p1.iter().filter(|&&p| !p).count(), 1);
    assert_eq!(&a0[d..2 * d], &a1[..d]);
    assert_eq!(&a0[49 * d..], &a1[..d]);
    // 60 frames: the window of frame 20 is frames 20..70 → 40 real, 10 pads.
    let (_, a20, p20, _) = &rows[&(3, 20)];
    assert_eq!(p20.iter().filter(|&&p| !p).count(), 40);
    let (_, a59, _, _) = &rows[&(3, 59)];
    assert_eq!(&a20[39 * d..40 * d], &a59[..d]);
    assert_eq!(&a20[49 * d..], &a59[..d]);
    // Padded dims are zero.
    assert!(a20.chunks(d).all(|s| s[3..].iter().all(|&x| x == 0.0)));
}

#[test]
fn too_wide_actions_are_a_clear_error_and_leave_nothing_behind() {
    let tmp = TempDir::new("chunk-wide");
    let frames = tmp.path().join("frames");
    write_small(&frames, WriteOptions::default());
    let out = tmp.path().join("chunks");
    let err = build_chunks(
        &frames,
        &out,
        &ChunkOptions {
            max_dim: 6,
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(
        matches!(&err, ChunkError::DimExceedsMax { dim: 7, max_dim: 6, feature } if feature == STATE_KEY),
        "{err}"
    );
    assert!(err.to_string().contains("raise max_dim"), "{err}");
    assert!(!out.exists());
    assert_eq!(entries(tmp.path()), vec!["frames"]);
    for bad in [
        ChunkOptions {
            horizon: 0,
            ..Default::default()
        },
        ChunkOptions {
            val_fraction: 1.0,
            ..Default::default()
        },
        ChunkOptions {
            val_fraction: f64::NAN,
            ..Default::default()
        },
    ] {
        let err = build_chunks(&frames, &out, &bad).unwrap_err();
        assert!(matches!(err, ChunkError::Options(_)), "{err}");
    }
}

#[test]
fn reruns_are_byte_identical_and_the_target_is_replaced_atomically() {
    let tmp = TempDir::new("chunk-determinism");
    let frames = tmp.path().join("frames");
    write_small(&frames, WriteOptions::default());
    let a = tmp.path().join("a");
    let b = tmp.path().join("b");
    let opts = ChunkOptions {
        horizon: 3,
        ..Default::default()
    };
    build_chunks(&frames, &a, &opts).unwrap();
    build_chunks(&frames, &b, &opts).unwrap();
    let files = list_files(&a);
    assert_eq!(files, list_files(&b));
    assert_eq!(
        files,
        vec![
            "data/train/file-000.parquet",
            "data/validation/file-000.parquet",
            "meta/chunk_info.json",
            "meta/norm_stats.json"
        ]
    );
    for f in &files {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f}"
        );
    }
    // An existing target is refused without overwrite, and left alone.
    let err = build_chunks(&frames, &a, &opts).unwrap_err();
    assert!(
        matches!(err, ChunkError::Dataset(Error::TargetExists(_))),
        "{err}"
    );
    // With overwrite, it is replaced; no temporary folder stays behind.
    let opts2 = ChunkOptions {
        horizon: 5,
        overwrite: true,
        ..Default::default()
    };
    build_chunks(&frames, &a, &opts2).unwrap();
    assert_eq!(ChunkInfo::read(&a).unwrap().horizon, 5);
    assert_eq!(entries(tmp.path()), vec!["a", "b", "frames"]);
}

#[test]
fn split_follows_the_documented_rule() {
    let tmp = TempDir::new("chunk-split");
    let frames = tmp.path().join("frames");
    write_robot(&frames, 20, |e| 5 + e, 2);
    let out = tmp.path().join("chunks");
    let opts = ChunkOptions {
        horizon: 2,
        val_fraction: 0.2,
        seed: 7,
        ..Default::default()
    };
    let s = build_chunks(&frames, &out, &opts).unwrap();
    let info = ChunkInfo::read(&out).unwrap();
    // The 4 episodes with the smallest splitmix64(splitmix64(7) ^ e).
    let mut ranked: Vec<(u64, u64)> = (0..20).map(|e| (split_score(7, e), e)).collect();
    ranked.sort();
    let mut want: Vec<u64> = ranked[..4].iter().map(|r| r.1).collect();
    want.sort();
    assert_eq!(info.split.validation, want);
    assert_eq!(s.validation_episodes, want);
    assert_eq!(info.split.train.len(), 16);
    assert_eq!((info.split.seed, info.split.val_fraction), (7, 0.2));
    // Rows of each split are exactly its episodes, in order.
    let c = ChunkDataset::open(&out).unwrap();
    for split in Split::ALL {
        let mut seen: Vec<u64> = Vec::new();
        for b in all_rows(&c, split, false) {
            for &e in &b.episode_index {
                if seen.last() != Some(&(e as u64)) {
                    seen.push(e as u64);
                }
            }
        }
        assert_eq!(seen, info.split.episodes(split));
    }
    // No validation split: no validation file.
    let out0 = tmp.path().join("chunks0");
    let s0 = build_chunks(
        &frames,
        &out0,
        &ChunkOptions {
            val_fraction: 0.0,
            ..opts.clone()
        },
    )
    .unwrap();
    assert!(s0.validation_episodes.is_empty());
    assert_eq!(s0.data_files, vec!["data/train/file-000.parquet"]);
}

#[test]
fn degenerate_dims_normalize_to_zero_and_are_reported() {
    let tmp = TempDir::new("chunk-degenerate");
    let frames = tmp.path().join("frames");
    let mut w = DatasetWriter::create(&frames, robot_spec(3, 10), WriteOptions::default()).unwrap();
    for e in 0..3 {
        // 150 frames: the gripper (dim 2) opens and closes.
        let mut ep = robot_episode(e, 150, 3, 10, "t");
        // State dim 1 and action dim 2 are constant.
        for f in 0..150 {
            ep.state[f * 3 + 1] = 0.25;
            ep.action[f * 3 + 2] = -1.5;
        }
        w.write_episode(&ep).unwrap();
    }
    w.finish().unwrap();
    let out = tmp.path().join("chunks");
    let s = build_chunks(&frames, &out, &ChunkOptions::default()).unwrap();
    assert_eq!(s.degenerate_state_dims, vec![1]);
    assert_eq!(s.degenerate_action_dims, vec![2]);
    let info = ChunkInfo::read(&out).unwrap();
    assert_eq!(info.state.degenerate_dims, vec![1]);
    for (_, (state, actions, _, _)) in rows_by_frame(&ChunkDataset::open(&out).unwrap()) {
        assert_eq!(state[1], 0.0);
        assert!(actions.chunks(32).all(|a| a[2] == 0.0));
    }
}

#[test]
fn recomputed_stats_equal_the_writers_exact_stats() {
    let tmp = TempDir::new("chunk-recompute");
    let frames = tmp.path().join("frames");
    write_small(&frames, WriteOptions::default());
    let a = tmp.path().join("stored");
    let b = tmp.path().join("recomputed");
    build_chunks(&frames, &a, &ChunkOptions::default()).unwrap();
    build_chunks(
        &frames,
        &b,
        &ChunkOptions {
            stats: StatsSource::Recompute,
            ..Default::default()
        },
    )
    .unwrap();
    // Our stats are exact, so recomputing changes nothing but the recorded origin.
    assert_eq!(
        std::fs::read(a.join("meta/norm_stats.json")).unwrap(),
        std::fs::read(b.join("meta/norm_stats.json")).unwrap()
    );
    assert_eq!(
        std::fs::read(a.join("data/train/file-000.parquet")).unwrap(),
        std::fs::read(b.join("data/train/file-000.parquet")).unwrap()
    );
    assert_eq!(
        ChunkInfo::read(&b).unwrap().normalization.stats_origin,
        "recomputed"
    );
}

fn lerobot_fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot_v30_images")
}

#[test]
fn chunks_a_dataset_written_by_lerobot() {
    let tmp = TempDir::new("chunk-lerobot");
    let out = tmp.path().join("chunks");
    let opts = ChunkOptions {
        horizon: 5,
        max_dim: 8,
        val_fraction: 0.5,
        ..Default::default()
    };
    let s = build_chunks(&lerobot_fixture(), &out, &opts).unwrap();
    assert_eq!(s.rows, 7);
    assert_eq!(s.train_episodes.len() + s.validation_episodes.len(), 2);
    let c = ChunkDataset::open(&out).unwrap();
    assert_eq!(c.info().tasks, vec!["task 0", "task 1"]);
    assert_eq!(c.info().state.names[0], "j0");
    // LeRobot's own (estimated) quantiles are the dataset's stats: they are used as stored.
    let stats: serde_json::Value =
        serde_json::from_slice(&std::fs::read(lerobot_fixture().join("meta/stats.json")).unwrap())
            .unwrap();
    let q01 = stats["action"]["q01"][0].as_f64().unwrap();
    let q99 = stats["action"]["q99"][0].as_f64().unwrap();
    let rows = rows_by_frame(&c);
    // Episode 1 has 4 frames; action dim 0 of frame f is 10 + f + 0.5.
    let (_, a, pad, prompt) = &rows[&(1, 1)];
    assert_eq!(prompt, "task 1");
    assert_eq!(pad, &vec![false, false, false, true, true]);
    for (k, f) in [1, 2, 3, 3, 3].into_iter().enumerate() {
        assert_eq!(a[k * 8], norm(10.0 + f as f32 + 0.5, q01, q99));
    }
    // Camera frames are copied with their bytes.
    let b = all_rows(&c, Split::Train, true);
    assert!(b[0].images[0][0].starts_with(b"\x89PNG"));
}

#[test]
fn missing_stats_are_a_clear_error_unless_recomputed() {
    let tmp = TempDir::new("chunk-nostats");
    let frames = tmp.path().join("frames");
    write_small(&frames, WriteOptions::default());
    std::fs::remove_file(frames.join("meta/stats.json")).unwrap();
    let out = tmp.path().join("chunks");
    let err = build_chunks(&frames, &out, &ChunkOptions::default()).unwrap_err();
    assert!(matches!(err, ChunkError::Stats { .. }), "{err}");
    assert!(err.to_string().contains("quovla stats"), "{err}");
    build_chunks(
        &frames,
        &out,
        &ChunkOptions {
            stats: StatsSource::Recompute,
            ..Default::default()
        },
    )
    .unwrap();
}

/// Reads the chunk dataset with pyarrow and checks the column types and shapes a Python
/// trainer sees (needs `<repo>/.venv` with pyarrow, as the `pyarrow_layout` test).
#[test]
fn pyarrow_reads_the_chunk_dataset() {
    let Some(py) = quovla_testkit::venv_python(&["pyarrow"]) else {
        return;
    };
    let tmp = TempDir::new("chunk-pyarrow");
    let frames = tmp.path().join("frames");
    write_small(&frames, WriteOptions::default());
    let out = tmp.path().join("chunks");
    build_chunks(&frames, &out, &ChunkOptions::default()).unwrap();
    let script = r#"
import json, sys
import pyarrow.parquet as pq
root = sys.argv[1]
info = json.load(open(root + "/meta/chunk_info.json"))
rows = 0
for split in ("train", "validation"):
    for f in info["data_files"][split]:
        t = pq.read_table(root + "/" + f)
        rows += t.num_rows
        s = t.schema
        assert str(s.field("actions").type) == "fixed_size_list<item: fixed_size_list<item: float not null>[32] not null>[50]", s.field("actions").type
        assert str(s.field("state").type) == "fixed_size_list<item: float not null>[32]"
        assert str(s.field("action_is_pad").type) == "fixed_size_list<item: bool not null>[50]"
        assert str(s.field("observation.images.front").type) == "struct<bytes: binary, path: string>"
        hf = json.loads(s.metadata[b"huggingface"])
        assert hf["info"]["features"]["actions"]["length"] == 50
        a = t.column("actions").to_pylist()
        assert len(a[0]) == 50 and len(a[0][0]) == 32
        e = t.column("episode_index").to_pylist()
        p = t.column("action_is_pad").to_pylist()
        for i in range(t.num_rows):
            assert sum(1 for x in p[i] if not x) >= 1
        assert t.column("prompt").to_pylist()[0] in info["tasks"]
assert rows == info["total_rows"] == 12
print("ok")
"#;
    let o = std::process::Command::new(&py)
        .args(["-c", script])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}
