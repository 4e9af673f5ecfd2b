//! Validation of a chunk dataset, in phases: its meta, its norm stats, its source frame
//! dataset, the split rule, then every split's rows episode by episode, then the totals.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use quovla_stats::Normalizer;

use crate::chunk::{self, ChunkDataset, ChunkInfo, Split};
use crate::layout;
use crate::reader::{Dataset, EpisodeData, ReadOptions};
use crate::sha256::sha256_hex;

use super::chunk_groups::{Group, GroupReader};
use super::chunk_meta::{check_chunk_meta, check_source_meta};
use super::chunk_rows::check_group;
use super::{At, Check, Findings, ValidateOptions};

/// The state and action normalizers of the chunk's norm stats.
type Normalizers = (Normalizer, Normalizer);

/// Reads source episodes by index, mostly sequentially.
struct SourceCursor<'a> {
    ds: &'a Dataset,
    iter: Option<crate::EpisodeReader>,
    restarted: bool,
}

impl SourceCursor<'_> {
    /// Episode `e` of the source, reading on from the last one (once around at most).
    fn get(&mut self, e: u64) -> Option<crate::Result<EpisodeData>> {
        self.restarted = false;
        loop {
            let iter = self.iter.get_or_insert_with(|| {
                self.ds.read_episodes(ReadOptions {
                    images: false,
                    ..Default::default()
                })
            });
            match iter.next() {
                Some(Ok(ep)) if ep.episode_index == e => return Some(Ok(ep)),
                Some(Ok(_)) => continue,
                Some(Err(err)) => {
                    self.iter = None;
                    return Some(Err(err));
                }
                None => {
                    self.iter = None;
                    if self.restarted {
                        return None;
                    }
                    self.restarted = true;
                }
            }
        }
    }
}

/// Every check of the chunk dataset at `root`.
pub(super) fn validate_chunk(root: &Path, options: &ValidateOptions, f: &mut Findings) {
    let cds = match ChunkDataset::open(root) {
        Ok(c) => c,
        Err(e) => {
            f.error(Check::ChunkMeta, At::DATASET, format!("{e}"));
            return;
        }
    };
    let info = cds.info().clone();
    if !check_chunk_meta(root, &info, f) {
        return;
    }
    let norm = check_norm_stats(root, &info, f);
    if let Some(norm) = &norm {
        check_norm_stats_dims(&info, norm, f);
    }
    let norm = norm.filter(|(s, a)| s.dims() == info.state.dim && a.dims() == info.actions.dim);
    let source = open_source(options, &info, f);
    check_split_rule(&info, source.as_ref(), f);
    let total_rows = check_split_rows(&cds, &info, source.as_ref(), norm.as_ref(), options, f);
    check_chunk_totals(&info, source.as_ref(), total_rows, f);
}

/// The norm stats file: its recorded checksum, and that it parses into normalizers.
fn check_norm_stats(root: &Path, info: &ChunkInfo, f: &mut Findings) -> Option<Normalizers> {
    let norm_path = layout::join(root, &info.normalization.norm_stats_path);
    match std::fs::read(&norm_path) {
        Err(e) => {
            f.error(
                Check::NormStats,
                At::DATASET,
                format!("{}: {e}", norm_path.display()),
            );
            None
        }
        Ok(bytes) => {
            let sha = sha256_hex(&bytes);
            if sha != info.normalization.norm_stats_sha256 {
                f.error(
                    Check::NormStats,
                    At::DATASET,
                    format!(
                        "{} has sha256 {sha}, chunk_info.json records {}",
                        norm_path.display(),
                        info.normalization.norm_stats_sha256
                    ),
                );
            }
            match serde_json::from_slice(&bytes)
                .map_err(|e| e.to_string())
                .and_then(|n| chunk::normalizers(&n).map_err(|e| e.to_string()))
            {
                Ok(n) => Some(n),
                Err(e) => {
                    f.error(
                        Check::NormStats,
                        At::DATASET,
                        format!("{}: {e}", norm_path.display()),
                    );
                    None
                }
            }
        }
    }
}

/// The norm stats' dimensions and degenerate dimensions against chunk_info.json's.
fn check_norm_stats_dims(info: &ChunkInfo, (sn, an): &Normalizers, f: &mut Findings) {
    for (meta, n, col) in [
        (&info.state, sn, chunk::STATE_COLUMN),
        (&info.actions, an, chunk::ACTIONS_COLUMN),
    ] {
        if n.dims() != meta.dim {
            f.error(
                Check::NormStats,
                At::feature(col),
                format!(
                    "norm stats have {} dimensions, chunk_info.json says {}",
                    n.dims(),
                    meta.dim
                ),
            );
            continue;
        }
        let deg: Vec<usize> = (0..n.dims())
            .filter(|&d| quovla_stats::is_degenerate(n.q01[d], n.q99[d]))
            .collect();
        if deg != meta.degenerate_dims {
            f.error(
                Check::NormStats,
                At::feature(col),
                format!(
                    "degenerate dims are {deg:?} by the norm stats, chunk_info.json lists {:?}",
                    meta.degenerate_dims
                ),
            );
        }
        for d in deg {
            let name = meta
                .names
                .get(d)
                .map(|n| format!(" ({n})"))
                .unwrap_or_default();
            f.warn(
                Check::Degenerate,
                At::feature(col),
                format!("dimension {d}{name} has q99 − q01 < 1e-6: normalized to 0"),
            );
        }
    }
}

/// The source frame dataset (`--source`, or the path chunk_info.json records) and its
/// meta; without it the rows are checked against each other only.
fn open_source(options: &ValidateOptions, info: &ChunkInfo, f: &mut Findings) -> Option<Dataset> {
    let source_path = options
        .source
        .clone()
        .unwrap_or_else(|| PathBuf::from(&info.source.path));
    if !layout::join(&source_path, layout::INFO_PATH).is_file() {
        f.warn(
            Check::Source,
            At::DATASET,
            format!(
                "source frame dataset {} not found: rows are checked against each other only, not against the source frames",
                source_path.display()
            ),
        );
        None
    } else {
        match Dataset::open(&source_path) {
            Err(e) => {
                f.warn(
                    Check::Source,
                    At::DATASET,
                    format!(
                        "source frame dataset unreadable ({e}): rows are checked against each other only"
                    ),
                );
                None
            }
            Ok(ds) => {
                check_source_meta(&ds, info, f);
                Some(ds)
            }
        }
    }
}

/// The split follows the documented rule, over the source's episodes (or, without the
/// source, over the episodes the split lists).
fn check_split_rule(info: &ChunkInfo, source: Option<&Dataset>, f: &mut Findings) {
    let all_eps: BTreeSet<u64> = match source {
        Some(ds) => ds.episodes().iter().map(|e| e.episode_index).collect(),
        None => info
            .split
            .train
            .iter()
            .chain(&info.split.validation)
            .copied()
            .collect(),
    };
    let (t, v) = chunk::split_episodes(
        &all_eps.iter().copied().collect::<Vec<_>>(),
        info.split.val_fraction,
        info.split.seed,
    );
    let set = |x: &[u64]| x.iter().copied().collect::<BTreeSet<u64>>();
    if set(&t) != set(&info.split.train) || set(&v) != set(&info.split.validation) {
        f.error(
            Check::Split,
            At::DATASET,
            format!(
                "the split does not follow {} with seed {} and val_fraction {}: expected validation episodes {:?}, chunk_info.json lists {:?}",
                chunk::SPLIT_METHOD,
                info.split.seed,
                info.split.val_fraction,
                v,
                info.split.validation
            ),
        );
    }
}

/// Every split's rows, episode by episode: each in its split's list, in order, and checked
/// (against its source episode when there is one). Returns the rows read.
fn check_split_rows(
    cds: &ChunkDataset,
    info: &ChunkInfo,
    source: Option<&Dataset>,
    norm: Option<&Normalizers>,
    options: &ValidateOptions,
    f: &mut Findings,
) -> u64 {
    let mut cursor = source.map(|ds| SourceCursor {
        ds,
        iter: None,
        restarted: false,
    });
    let mut total_rows = 0u64;
    for split in Split::ALL {
        let list = info.split.episodes(split);
        let mut groups = GroupReader::new(cds.read_rows(split, true), info.horizon, info.max_dim);
        // The split's episodes before `next` have had their rows.
        let mut next = 0;
        loop {
            let g = match groups.next_group() {
                None => break,
                Some(Err(e)) => {
                    f.error(Check::Layout, At::DATASET, format!("{e}"));
                    break;
                }
                Some(Ok(g)) => g,
            };
            total_rows += g.rows.len() as u64;
            if !match_split_list(list, &mut next, split, &g, f) {
                continue;
            }
            let src = source_episode(cursor.as_mut(), g.episode, f);
            check_group(info, &g, src.as_ref(), norm, options, f);
        }
        for missing in &list[next..] {
            f.error(
                Check::Split,
                At::episode(*missing),
                format!(
                    "episode {missing} of the {} split has no rows",
                    split.name()
                ),
            );
        }
    }
    total_rows
}

/// Matches the group with the split's episode list (rows are in list order) from `next`
/// on: the episodes skipped have no rows. False when the group's episode is not expected.
fn match_split_list(
    list: &[u64],
    next: &mut usize,
    split: Split,
    g: &Group,
    f: &mut Findings,
) -> bool {
    match list[*next..].iter().position(|&e| e == g.episode) {
        Some(k) => {
            for missing in &list[*next..*next + k] {
                f.error(
                    Check::Split,
                    At::episode(*missing),
                    format!(
                        "episode {missing} of the {} split has no rows (or they are out of order)",
                        split.name()
                    ),
                );
            }
            *next += k + 1;
            true
        }
        None => {
            f.error(
                Check::Split,
                At::episode(g.episode).on("episode_index"),
                format!(
                    "{}: rows of episode {} (from row {}) are not expected here in the {} split",
                    g.rows.file.display(),
                    g.episode,
                    g.rows.first_row,
                    split.name()
                ),
            );
            false
        }
    }
}

/// Episode `episode` of the source, when there is a source; its absence is a finding.
fn source_episode(
    cursor: Option<&mut SourceCursor<'_>>,
    episode: u64,
    f: &mut Findings,
) -> Option<EpisodeData> {
    match cursor.map(|c| c.get(episode)) {
        None => None,
        Some(None) => {
            f.error(
                Check::Source,
                At::episode(episode),
                "the source dataset has no such episode".into(),
            );
            None
        }
        Some(Some(Err(e))) => {
            f.error(
                Check::Source,
                At::episode(episode),
                format!("source episode unreadable: {e}"),
            );
            None
        }
        Some(Some(Ok(ep))) => Some(ep),
    }
}

/// The rows read against chunk_info.json's total_rows and the source's frames.
fn check_chunk_totals(
    info: &ChunkInfo,
    source: Option<&Dataset>,
    total_rows: u64,
    f: &mut Findings,
) {
    if total_rows != info.total_rows {
        f.error(
            Check::Totals,
            At::DATASET,
            format!(
                "the data files hold {total_rows} rows, chunk_info.json total_rows is {}",
                info.total_rows
            ),
        );
    }
    if let Some(ds) = source {
        if ds.info().total_frames != total_rows {
            f.error(
                Check::Source,
                At::DATASET,
                format!(
                    "the chunk dataset has {total_rows} rows, the source {} frames",
                    ds.info().total_frames
                ),
            );
        }
    }
}
