//! The frame dataset's meta tables: the totals of info.json against the episodes and the
//! tasks, every row of the episodes table, and the data files it points to.

use std::collections::BTreeSet;
use std::path::PathBuf;

use crate::layout;
use crate::reader::Dataset;

use super::frame::Span;
use super::{At, Check, Findings};

/// Episodes-table checks; returns the episodes in `dataset_from_index` order.
pub(super) fn check_episode_table(ds: &Dataset, f: &mut Findings) -> Vec<Span> {
    check_meta_totals(ds, f);
    let mut spans = check_episode_rows(ds, f);
    spans.sort_by_key(|s| (s.from, s.episode));
    check_episodes_table_exists(ds, f);
    warn_unreferenced_data_files(ds, f);
    spans
}

/// info.json's total_episodes, total_frames and total_tasks against the tables.
fn check_meta_totals(ds: &Dataset, f: &mut Findings) {
    let info = ds.info();
    let eps = ds.episodes();
    let tasks = ds.tasks();
    if eps.len() as u64 != info.total_episodes {
        f.error(
            Check::Totals,
            At::DATASET,
            format!(
                "info.json total_episodes is {}, the episodes table has {}",
                info.total_episodes,
                eps.len()
            ),
        );
    }
    let frames: u64 = eps.iter().map(|e| e.length).sum();
    if frames != info.total_frames {
        f.error(
            Check::Totals,
            At::DATASET,
            format!(
                "info.json total_frames is {}, the episodes' lengths add up to {frames}",
                info.total_frames
            ),
        );
    }
    if tasks.len() as u64 != info.total_tasks {
        f.error(
            Check::Totals,
            At::DATASET,
            format!(
                "info.json total_tasks is {}, meta/tasks.parquet has {}",
                info.total_tasks,
                tasks.len()
            ),
        );
    }
}

/// Each episode: contiguous indices and row ranges, a known task, an existing data file.
/// Returns the episodes in table order.
pub(super) fn check_episode_rows(ds: &Dataset, f: &mut Findings) -> Vec<Span> {
    let info = ds.info();
    let eps = ds.episodes();
    let tasks = ds.tasks();
    let mut next_from = 0u64;
    let mut spans = Vec::with_capacity(eps.len());
    for (i, e) in eps.iter().enumerate() {
        let ep = e.episode_index;
        if e.episode_index != i as u64 {
            f.error(
                Check::Episodes,
                At::episode(ep).on("episode_index"),
                format!(
                    "episode indices are not contiguous: {} where {i} was expected",
                    e.episode_index
                ),
            );
        }
        if e.length == 0 {
            f.error(
                Check::Episodes,
                At::episode(ep),
                "episode has no frames".into(),
            );
        }
        if e.dataset_from_index != next_from {
            f.error(
                Check::Episodes,
                At::episode(ep).on("dataset_from_index"),
                format!(
                    "dataset_from_index is {}, expected {next_from} (the previous episode's dataset_to_index)",
                    e.dataset_from_index,
                ),
            );
        }
        next_from = e.dataset_to_index;
        let task = match e.tasks.first() {
            None => {
                f.warn(
                    Check::Tasks,
                    At::episode(ep).on("tasks"),
                    "episode has no task".into(),
                );
                None
            }
            Some(t) => match tasks.iter().position(|x| x == t) {
                Some(i) => Some(i as i64),
                None => {
                    f.error(
                        Check::Tasks,
                        At::episode(ep).on("tasks"),
                        format!("task {t:?} is not in meta/tasks.parquet"),
                    );
                    None
                }
            },
        };
        let path = layout::join(
            ds.root(),
            &layout::format_path(&info.data_path, e.data_chunk_index, e.data_file_index),
        );
        if !path.is_file() {
            f.error(
                Check::Layout,
                At::episode(ep),
                format!("data file {} of this episode is missing", path.display()),
            );
        }
        spans.push(Span {
            episode: e.episode_index,
            from: e.dataset_from_index,
            to: e.dataset_to_index,
            task,
            file: (e.data_chunk_index, e.data_file_index),
            seen: 0,
            samples: None,
            file_reported: false,
        });
    }
    spans
}

/// The episodes table itself exists (the reader may have found the episodes elsewhere).
fn check_episodes_table_exists(ds: &Dataset, f: &mut Findings) {
    let episodes_dir = layout::join(ds.root(), layout::EPISODES_DIR);
    let has_table = std::fs::read_dir(&episodes_dir).is_ok_and(|chunks| {
        chunks.flatten().any(|c| {
            std::fs::read_dir(c.path()).is_ok_and(|files| {
                files
                    .flatten()
                    .any(|x| x.path().extension().is_some_and(|e| e == "parquet"))
            })
        })
    });
    if !has_table {
        f.error(
            Check::Layout,
            At::DATASET,
            format!(
                "{} holds no episodes table (chunk-*/file-*.parquet)",
                episodes_dir.display()
            ),
        );
    }
}

/// Data files nobody points to are not read (LeRobot would not read them either).
pub(super) fn warn_unreferenced_data_files(ds: &Dataset, f: &mut Findings) {
    let referenced: BTreeSet<PathBuf> = ds.data_files().into_iter().collect();
    let data_dir = layout::join(ds.root(), layout::DATA_DIR);
    if let Ok(chunks) = std::fs::read_dir(&data_dir) {
        let mut found = Vec::new();
        for c in chunks.flatten() {
            if let Ok(files) = std::fs::read_dir(c.path()) {
                for x in files.flatten() {
                    let p = x.path();
                    if p.extension().is_some_and(|e| e == "parquet") && !referenced.contains(&p) {
                        found.push(p);
                    }
                }
            }
        }
        found.sort();
        for p in found {
            f.warn(
                Check::Layout,
                At::DATASET,
                format!(
                    "{} is not referenced by the episodes table (not read)",
                    p.display()
                ),
            );
        }
    }
}
