//! `quovla validate` on clean datasets, and on datasets written then damaged: every damage
//! must be found, with the right check, feature, episode and frame.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use crate::common::*;
use crate::support::*;
use quovla_dataset::chunk::{ChunkInfo, CHUNK_INFO_PATH};
use quovla_dataset::*;

fn check(root: &Path) -> Report {
    validate(root, &ValidateOptions::default())
}

fn errors(r: &Report) -> Vec<&Finding> {
    r.findings
        .iter()
        .filter(|f| f.severity == Severity::Error)
        .collect()
}

/// The first error of `check`, asserting where it is.
#[track_caller]
fn assert_error_at(r: &Report, check: Check, feature: &str, episode: u64, frame: u64) {
    let f = r
        .findings
        .iter()
        .find(|f| f.severity == Severity::Error && f.check == check)
        .unwrap_or_else(|| panic!("no {check} error in {:#?}", r.findings));
    assert_eq!(
        (f.feature.as_deref(), f.episode, f.frame),
        (Some(feature), Some(episode), Some(frame)),
        "{f:#?}"
    );
}

fn small(tmp: &TempDir) -> PathBuf {
    let root = tmp.path().join("frames");
    write_small(&root, WriteOptions::default());
    root
}

#[test]
fn a_clean_frame_dataset_has_no_errors_or_warnings() {
    let tmp = TempDir::new("validate-clean");
    let root = small(&tmp);
    let r = check(&root);
    assert_eq!(r.kind, Some(DatasetKind::Frame));
    assert_eq!((r.errors, r.warnings), (0, 0), "{:#?}", r.findings);
    // With norm_stats.json (quovla stats) and --deep, still clean.
    restats(&root).unwrap();
    let r = validate(
        &root,
        &ValidateOptions {
            deep: true,
            ..Default::default()
        },
    );
    assert_eq!((r.errors, r.warnings), (0, 0), "{:#?}", r.findings);
    assert!(r.findings.is_empty(), "{:#?}", r.findings);
    // JSON: the documented shape.
    let j = serde_json::to_value(&r).unwrap();
    assert_eq!(j["kind"], "frame");
    assert_eq!(j["errors"], 0);
    assert_eq!(j["dataset"], root.display().to_string());
    assert!(j["findings"].as_array().unwrap().is_empty());
}

#[test]
fn a_rolled_dataset_is_clean() {
    let tmp = TempDir::new("validate-rolled");
    let root = tmp.path().join("rolled");
    write_small(
        &root,
        WriteOptions {
            data_files_size_in_mb: 0.0001,
            chunks_size: 2,
            ..Default::default()
        },
    );
    let r = check(&root);
    assert_eq!(r.errors, 0, "{:#?}", r.findings);
}

#[test]
fn lerobots_own_dataset_has_no_errors_and_warns_about_estimated_quantiles() {
    let fixture =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot_v30_images");
    let r = check(&fixture);
    assert_eq!(r.errors, 0, "{:#?}", r.findings);
    let q: Vec<&Finding> = r.of_check(Check::Stats).collect();
    assert!(
        q.iter().any(|f| f.feature.as_deref() == Some(STATE_KEY)
            && f.severity == Severity::Warning
            && f.message.contains("quantiles")),
        "{q:#?}"
    );
}

#[test]
fn stats_without_quantiles_as_lerobots_v21_converter_writes_are_a_warning() {
    let tmp = TempDir::new("validate-noquantiles");
    let root = tmp.path().join("ds");
    copy_dir(
        &PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/lerobot_v30_images"),
        &root,
    );
    edit_json(&root.join("meta/stats.json"), |v| {
        for entry in v.as_object_mut().unwrap().values_mut() {
            entry
                .as_object_mut()
                .unwrap()
                .retain(|k, _| !k.starts_with('q'));
        }
    });
    let r = check(&root);
    assert_eq!(r.errors, 0, "{:#?}", r.findings);
    assert!(
        r.of_check(Check::Stats)
            .any(|f| f.feature.as_deref() == Some(STATE_KEY)
                && f.severity == Severity::Warning
                && f.message.contains("has no q01/")
                && f.message.contains("quovla stats")),
        "{:#?}",
        r.findings
    );
}

#[test]
fn nan_in_state_is_found() {
    let tmp = TempDir::new("validate-nan");
    let root = small(&tmp);
    // Episode 1 (rows 5..8), frame 2 = row 7; dimension 3.
    rewrite_parquet(&data_files(&root)[0], |name, c, _| {
        if name == STATE_KEY {
            map_floats(c, |i, x| if i == 7 * 7 + 3 { f32::NAN } else { x })
        } else {
            c.clone()
        }
    });
    let r = check(&root);
    assert_error_at(&r, Check::NonFinite, STATE_KEY, 1, 2);
    assert!(errors(&r)[0].message.contains("dimension 3"), "{r:#?}");
    // Its stats cannot be compared, and the report says so.
    assert!(r
        .of_check(Check::Stats)
        .any(|f| f.severity == Severity::Info && f.feature.as_deref() == Some(STATE_KEY)));
    assert_eq!(r.errors, 1, "{:#?}", r.findings);
}

#[test]
fn a_gap_in_index_is_found() {
    let tmp = TempDir::new("validate-index");
    let root = small(&tmp);
    // From episode 1 frame 1 (row 6) on, index jumps by one.
    rewrite_parquet(&data_files(&root)[0], |name, c, _| {
        if name == "index" {
            map_ints(c, |i, x| if i >= 6 { x + 1 } else { x })
        } else {
            c.clone()
        }
    });
    let r = check(&root);
    assert_error_at(&r, Check::Ids, "index", 1, 1);
    let first = r.of_check(Check::Ids).next().unwrap();
    assert!(
        first.message.contains("index is 7, expected 6"),
        "{first:#?}"
    );
    // Later frames of the episode are counted, not listed; episode 2 gets its own finding.
    assert!(first.message.contains("and 1 more frame"), "{first:#?}");
    assert!(r
        .of_check(Check::Ids)
        .any(|f| f.episode == Some(2) && f.frame == Some(0)));
    // The stored index stats no longer match the data.
    assert!(r
        .of_check(Check::Stats)
        .any(|f| f.severity == Severity::Error && f.feature.as_deref() == Some("index")));
}

#[test]
fn wrong_episode_and_frame_ids_are_found() {
    let tmp = TempDir::new("validate-ids");
    let root = small(&tmp);
    rewrite_parquet(&data_files(&root)[0], |name, c, _| match name {
        "episode_index" => map_ints(c, |i, x| if i == 10 { 1 } else { x }),
        "frame_index" => map_ints(c, |i, x| if i == 3 { 7 } else { x }),
        "task_index" => map_ints(c, |i, x| if i == 11 { 5 } else { x }),
        _ => c.clone(),
    });
    let r = check(&root);
    assert_error_at(&r, Check::Ids, "frame_index", 0, 3);
    let f = |feature: &str| {
        r.of_check(Check::Ids)
            .find(|f| f.feature.as_deref() == Some(feature))
            .map(|f| (f.episode, f.frame))
    };
    assert_eq!(f("episode_index"), Some((Some(2), Some(2))));
    assert_eq!(f("task_index"), Some((Some(2), Some(3))));
}

#[test]
fn wrong_stats_are_found() {
    let tmp = TempDir::new("validate-stats");
    let root = small(&tmp);
    let stats = root.join("meta/stats.json");
    let original: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&stats).unwrap()).unwrap();
    let mean = original[ACTION_KEY]["mean"][4].as_f64().unwrap();
    edit_json(&stats, |v| {
        // One ulp off: our stats are exact, so even that is an error.
        v[ACTION_KEY]["mean"][4] = serde_json::json!(f64::from_bits(mean.to_bits() + 1));
    });
    let r = check(&root);
    assert_eq!(r.errors, 1, "{:#?}", r.findings);
    let e = errors(&r)[0];
    assert_eq!(
        (e.check.as_str(), e.feature.as_deref()),
        ("stats", Some(ACTION_KEY))
    );
    assert!(e.message.contains("mean[4]"), "{e:#?}");
}

#[test]
fn a_broken_png_is_found() {
    let tmp = TempDir::new("validate-png");
    let root = small(&tmp);
    // Episode 2 (rows 8..12), frame 1 = row 9: cut in half.
    rewrite_parquet(&data_files(&root)[0], |name, c, _| {
        if name == CAM {
            map_images(c, |i, b| {
                if i == 9 {
                    b[..b.len() / 2].to_vec()
                } else {
                    b.to_vec()
                }
            })
        } else {
            c.clone()
        }
    });
    let r = check(&root);
    assert_error_at(&r, Check::Images, CAM, 2, 1);
    assert!(r
        .of_check(Check::Stats)
        .any(|f| f.severity == Severity::Info && f.feature.as_deref() == Some(CAM)));
}

#[test]
fn an_undecodable_frame_outside_the_sample_needs_deep() {
    let tmp = TempDir::new("validate-deep");
    let root = tmp.path().join("frames");
    let mut w = DatasetWriter::create(&root, spec(), WriteOptions::default()).unwrap();
    w.write_episode(&episode(0, 200, "long")).unwrap();
    w.finish().unwrap();
    // 200 frames: LeRobot's sample decodes 100 of them; frame 1 is not among them.
    let samples = stats::sample_indices(200);
    assert_eq!(samples.len(), 100);
    let frame = (0..200)
        .find(|f| samples.binary_search(f).is_err())
        .unwrap();
    rewrite_parquet(&data_files(&root)[0], |name, c, _| {
        if name == CAM {
            map_images(c, |i, b| {
                let mut b = b.to_vec();
                if i == frame {
                    // Damage the compressed pixels, keep the structure (CRC now wrong).
                    let at = b.windows(4).position(|w| w == b"IDAT").unwrap() + 6;
                    b[at] ^= 0xFF;
                }
                b
            })
        } else {
            c.clone()
        }
    });
    let r = check(&root);
    assert_eq!(r.errors, 0, "{:#?}", r.findings);
    let deep = validate(
        &root,
        &ValidateOptions {
            deep: true,
            ..Default::default()
        },
    );
    assert_error_at(&deep, Check::Images, CAM, 0, frame as u64);
    assert!(errors(&deep)[0].message.contains("does not decode"));
}

#[test]
fn timestamps_off_the_grid_are_found() {
    let tmp = TempDir::new("validate-ts");
    let root = small(&tmp);
    // Episode 2 frame 3 = row 11 (its last frame): 0.3 → 0.35.
    rewrite_parquet(&data_files(&root)[0], |name, c, _| {
        if name == "timestamp" {
            map_floats(c, |i, x| if i == 11 { x + 0.05 } else { x })
        } else {
            c.clone()
        }
    });
    let r = check(&root);
    assert_error_at(&r, Check::Timestamps, "timestamp", 2, 3);
    assert!(errors(&r)[0].message.contains("expected 1/fps"), "{r:#?}");
    // Within the documented tolerance (1e-4 s): fine.
    let root2 = tmp.path().join("jitter");
    write_small(&root2, WriteOptions::default());
    rewrite_parquet(&data_files(&root2)[0], |name, c, _| {
        if name == "timestamp" {
            map_floats(c, |i, x| if i == 11 { x + 0.00005 } else { x })
        } else {
            c.clone()
        }
    });
    assert_eq!(check(&root2).of_check(Check::Timestamps).count(), 0);
}

#[test]
fn episode_table_damage_is_found() {
    let tmp = TempDir::new("validate-table");
    let root = small(&tmp);
    let table = root.join("meta/episodes/chunk-000/file-000.parquet");
    rewrite_parquet(&table, |name, c, _| match name {
        "dataset_from_index" => map_ints(c, |i, x| if i == 2 { x + 1 } else { x }),
        "dataset_to_index" => map_ints(c, |i, x| if i == 2 { x + 1 } else { x }),
        _ => c.clone(),
    });
    let r = check(&root);
    let e = r
        .of_check(Check::Episodes)
        .find(|f| f.feature.as_deref() == Some("dataset_from_index"))
        .unwrap();
    assert_eq!(e.episode, Some(2));
    // totals: the lengths still add up, the data does not cover the table.
    assert!(r.errors >= 2, "{:#?}", r.findings);
}

#[test]
fn degenerate_dims_are_warnings() {
    let tmp = TempDir::new("validate-degenerate");
    let root = tmp.path().join("frames");
    let mut w = DatasetWriter::create(&root, spec(), WriteOptions::default()).unwrap();
    for mut ep in episodes() {
        for f in 0..ep.len() {
            ep.action[f * ACTION_DIM + 5] = 3.0;
        }
        w.write_episode(&ep).unwrap();
    }
    w.finish().unwrap();
    let r = check(&root);
    assert_eq!(r.errors, 0, "{:#?}", r.findings);
    let d: Vec<&Finding> = r.of_check(Check::Degenerate).collect();
    assert_eq!(d.len(), 1, "{d:#?}");
    assert_eq!(d[0].severity, Severity::Warning);
    assert_eq!(d[0].feature.as_deref(), Some(ACTION_KEY));
    assert!(d[0].message.contains("dimension 5 (cmd_5)"), "{d:#?}");
}

#[test]
fn not_a_dataset_is_an_error() {
    let tmp = TempDir::new("validate-none");
    let r = check(tmp.path());
    assert_eq!(r.kind, None);
    assert_eq!(r.errors, 1);
    assert_eq!(r.findings[0].check, Check::Layout);
}

// ---------------------------------------------------------------------------------------
// Chunk datasets.

struct Chunked {
    _tmp: TempDir,
    frames: PathBuf,
    chunks: PathBuf,
}

fn chunked(horizon: usize) -> Chunked {
    let tmp = TempDir::new("validate-chunk");
    let frames = small(&tmp);
    let chunks = tmp.path().join("chunks");
    build_chunks(
        &frames,
        &chunks,
        &ChunkOptions {
            horizon,
            ..Default::default()
        },
    )
    .unwrap();
    Chunked {
        _tmp: tmp,
        frames,
        chunks,
    }
}

/// The train file and the row of (episode, frame) in it; the episode must be a training one.
fn train_row(c: &Path, episode: u64, frame: usize) -> (PathBuf, usize) {
    let info = ChunkInfo::read(c).unwrap();
    let lens = [5usize, 3, 4];
    let mut row = 0;
    for &e in &info.split.train {
        if e == episode {
            return (c.join(&info.data_files.train[0]), row + frame);
        }
        row += lens[e as usize];
    }
    panic!("episode {episode} is not a training episode");
}

fn a_train_episode(c: &Path) -> u64 {
    ChunkInfo::read(c).unwrap().split.train[1]
}

#[test]
fn a_clean_chunk_dataset_has_no_errors_or_warnings() {
    let c = chunked(4);
    let r = check(&c.chunks);
    assert_eq!(r.kind, Some(DatasetKind::Chunk));
    assert_eq!((r.errors, r.warnings), (0, 0), "{:#?}", r.findings);
    let deep = validate(
        &c.chunks,
        &ValidateOptions {
            deep: true,
            ..Default::default()
        },
    );
    assert!(deep.findings.is_empty(), "{:#?}", deep.findings);
    // Default horizon too (every window padded past these short episodes).
    let c50 = chunked(50);
    assert!(check(&c50.chunks).findings.is_empty());
}

#[test]
fn a_chunk_row_whose_actions_do_not_match_is_found() {
    let c = chunked(4);
    let e = a_train_episode(&c.chunks);
    let (file, row) = train_row(&c.chunks, e, 1);
    // Row (e, 1), step 2, dimension 3.
    rewrite_parquet(&file, |name, col, _| {
        if name == "actions" {
            map_floats(col, |i, x| {
                if i == (row * 4 + 2) * 32 + 3 {
                    x + 0.5
                } else {
                    x
                }
            })
        } else {
            col.clone()
        }
    });
    // Against the source frames.
    let r = check(&c.chunks);
    assert_error_at(&r, Check::Actions, "actions", e, 1);
    assert!(
        errors(&r)[0].message.contains("step 2 dimension 3"),
        "{r:#?}"
    );
    assert_eq!(r.errors, 1, "{:#?}", r.findings);
    // Without the source: a warning, and the windows' own consistency still finds the row.
    let moved = c.frames.with_file_name("moved");
    std::fs::rename(&c.frames, &moved).unwrap();
    let r = check(&c.chunks);
    assert!(r
        .of_check(Check::Source)
        .any(|f| f.severity == Severity::Warning));
    assert_error_at(&r, Check::Actions, "actions", e, 1);
    assert!(errors(&r)[0].message.contains("step 2"), "{r:#?}");
    // --source points at it again.
    let r = validate(
        &c.chunks,
        &ValidateOptions {
            source: Some(moved),
            ..Default::default()
        },
    );
    assert_error_at(&r, Check::Actions, "actions", e, 1);
    assert_eq!(r.warnings, 0, "{:#?}", r.findings);
}

#[test]
fn a_damaged_own_action_is_blamed_on_its_row_without_the_source() {
    let c = chunked(4);
    let e = a_train_episode(&c.chunks);
    let (file, row) = train_row(&c.chunks, e, 1);
    // Step 0 of row (e, 1): the frame's own action, repeated in rows (e, 0) step 1.
    rewrite_parquet(&file, |name, col, _| {
        if name == "actions" {
            map_floats(col, |i, x| if i == row * 4 * 32 { x - 1.0 } else { x })
        } else {
            col.clone()
        }
    });
    std::fs::remove_dir_all(&c.frames).unwrap();
    let r = check(&c.chunks);
    let a: Vec<&Finding> = r.of_check(Check::Actions).collect();
    assert!(a.iter().all(|f| f.episode == Some(e)), "{a:#?}");
    // Frame 1's action appears in rows 0 (step 1) and 1 (step 0) only: one against one, so
    // the report names the row whose window disagrees with frame 1's own step 0.
    assert_eq!(a[0].frame, Some(0), "{a:#?}");
}

#[test]
fn a_wrong_pad_mask_is_found() {
    let c = chunked(4);
    let e = a_train_episode(&c.chunks);
    let (file, row) = train_row(&c.chunks, e, 2);
    rewrite_parquet(&file, |name, col, _| {
        if name == "action_is_pad" {
            use arrow_array::cast::AsArray;
            use arrow_array::{Array, BooleanArray, FixedSizeListArray};
            let l = col.as_fixed_size_list();
            let b = l.values().as_boolean();
            let v: Vec<bool> = (0..b.len())
                .map(|i| {
                    if i == row * 4 + 1 {
                        !b.value(i)
                    } else {
                        b.value(i)
                    }
                })
                .collect();
            std::sync::Arc::new(
                FixedSizeListArray::try_new(
                    match l.data_type() {
                        arrow_schema::DataType::FixedSizeList(f, _) => f.clone(),
                        _ => unreachable!(),
                    },
                    4,
                    std::sync::Arc::new(BooleanArray::from(v)),
                    None,
                )
                .unwrap(),
            )
        } else {
            col.clone()
        }
    });
    let r = check(&c.chunks);
    assert_error_at(&r, Check::PadMask, "action_is_pad", e, 2);
}

#[test]
fn a_chunk_state_gap_and_tampered_norm_stats_are_found() {
    let c = chunked(4);
    let e = a_train_episode(&c.chunks);
    let (file, row) = train_row(&c.chunks, e, 1);
    rewrite_parquet(&file, |name, col, _| match name {
        "state" => map_floats(col, |i, x| if i == row * 32 + 20 { 1.0 } else { x }),
        "index" => map_ints(col, |i, x| if i == row { x + 3 } else { x }),
        _ => col.clone(),
    });
    let r = check(&c.chunks);
    assert_error_at(&r, Check::Padding, "state", e, 1);
    assert_error_at(&r, Check::Ids, "index", e, 1);
    // norm_stats.json no longer matches the checksum recorded in chunk_info.json.
    let ns = c.chunks.join("meta/norm_stats.json");
    let mut bytes = std::fs::read(&ns).unwrap();
    bytes.push(b'\n');
    std::fs::write(&ns, bytes).unwrap();
    let r = check(&c.chunks);
    assert!(
        r.of_check(Check::NormStats)
            .any(|f| f.severity == Severity::Error && f.message.contains("sha256")),
        "{:#?}",
        r.findings
    );
}

#[test]
fn a_split_that_breaks_the_rule_is_found() {
    let c = chunked(4);
    edit_json(&c.chunks.join(CHUNK_INFO_PATH), |v| {
        v["split"]["seed"] = serde_json::json!(12345);
    });
    let r = check(&c.chunks);
    assert!(
        r.of_check(Check::Split)
            .any(|f| f.severity == Severity::Error),
        "{:#?}",
        r.findings
    );
}

/// Damaged bytes anywhere in the files give findings, never a panic.
#[test]
fn damaged_files_never_panic() {
    let c = chunked(4);
    let targets: Vec<PathBuf> = vec![
        data_files(&c.frames)[0].clone(),
        c.frames.join("meta/episodes/chunk-000/file-000.parquet"),
        c.frames.join("meta/info.json"),
        c.frames.join("meta/stats.json"),
        c.chunks
            .join(&ChunkInfo::read(&c.chunks).unwrap().data_files.train[0]),
        c.chunks.join(CHUNK_INFO_PATH),
    ];
    for path in targets {
        let original = std::fs::read(&path).unwrap();
        let n = original.len();
        for i in 0..24 {
            let at = n * i / 24;
            // Flip a byte, or cut the file there.
            let damaged = if i % 2 == 0 {
                let mut d = original.clone();
                d[at] ^= 0x5A;
                d
            } else {
                original[..at].to_vec()
            };
            std::fs::write(&path, &damaged).unwrap();
            let root = if path.starts_with(&c.chunks) {
                &c.chunks
            } else {
                &c.frames
            };
            let r = check(root);
            if i % 2 == 1 {
                assert!(
                    r.errors > 0,
                    "{} cut at {at}: {:#?}",
                    path.display(),
                    r.findings
                );
            }
            // The chunk dataset's check reads the source too.
            let _ = check(&c.chunks);
        }
        std::fs::write(&path, &original).unwrap();
    }
    assert!(check(&c.chunks).findings.is_empty());
}
