//! The report of a chunk dataset: overview, the train/validation split, the padding of the
//! action windows, the norm stats, and per-dim histograms of the normalized state and
//! actions (real dims, action steps inside the episode only).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use quovla_dataset::{ChunkDataset, Split};

use crate::dims::{self, DimsView, Histograms, Summary};
use crate::error::{ReportError, Result};
use crate::model::{num, percent, Block, Cell, Missing, Report, Section, Subject, Table};
use crate::plot::{self, Series};

/// Largest horizon and max_dim a report accepts (openpi's are 50 and 32).
const MAX_HORIZON: usize = 100_000;
const MAX_DIM: usize = 100_000;

/// What one pass over a split gathers.
#[derive(Debug, Default)]
struct SplitScan {
    rows: u64,
    episodes: BTreeSet<i64>,
    steps: u64,
    padded: u64,
    rows_with_pad: u64,
    /// Per horizon step: rows where it is padding.
    padded_at: Vec<u64>,
}

/// Builds the report of the chunk dataset at `root`.
pub(crate) fn report(root: &Path) -> Result<Report> {
    let ds = ChunkDataset::open(root).map_err(ReportError::Dataset)?;
    let info = ds.info().clone();
    // The counters below are sized by these: refuse what no chunk dataset holds rather than
    // allocate what a damaged chunk_info.json says.
    if !(1..=MAX_HORIZON).contains(&info.horizon) || !(1..=MAX_DIM).contains(&info.max_dim) {
        return Err(ReportError::Dataset(quovla_dataset::Error::Spec(format!(
            "{}: horizon {} and max_dim {} must be within 1..={MAX_HORIZON} and 1..={MAX_DIM}",
            root.join("meta/chunk_info.json").display(),
            info.horizon,
            info.max_dim
        ))));
    }
    let (sd, ad, max_dim, horizon) = (
        info.state.dim.min(info.max_dim),
        info.actions.dim.min(info.max_dim),
        info.max_dim,
        info.horizon,
    );
    let mut flags = Vec::new();

    // Pass 1: split sizes, padding, and the range of every real dim.
    let mut scans = [SplitScan::default(), SplitScan::default()];
    let mut state = Summary::new(sd);
    let mut actions = Summary::new(ad);
    for (i, split) in [Split::Train, Split::Validation].into_iter().enumerate() {
        let sc = &mut scans[i];
        sc.padded_at = vec![0; horizon];
        for rows in ds.read_rows(split, false) {
            let rows = rows.map_err(ReportError::Dataset)?;
            for r in 0..rows.len() {
                sc.rows += 1;
                sc.episodes.insert(rows.episode_index[r]);
                if let Some(s) = rows.state.get(r * max_dim..r * max_dim + sd) {
                    state.add(s);
                }
                let pads = rows.action_is_pad.get(r * horizon..(r + 1) * horizon);
                let mut any = false;
                for t in 0..horizon {
                    sc.steps += 1;
                    let pad = pads.and_then(|p| p.get(t)).copied().unwrap_or(false);
                    if pad {
                        sc.padded += 1;
                        sc.padded_at[t] += 1;
                        any = true;
                        continue;
                    }
                    let at = (r * horizon + t) * max_dim;
                    if let Some(a) = rows.actions.get(at..at + ad) {
                        actions.add(a);
                    }
                }
                sc.rows_with_pad += u64::from(any);
            }
        }
    }
    // Pass 2: the bins. Quantile-normalized values land in [−1, 1] between q01 and q99.
    let quantile = info.normalization.method == "quantile";
    let marked = |d: usize| quantile.then(|| (vec![-1.0; d], vec![1.0; d]));
    let mut state_h = Histograms::new(&state, marked(sd));
    let mut actions_h = Histograms::new(&actions, marked(ad));
    for split in [Split::Train, Split::Validation] {
        for rows in ds.read_rows(split, false) {
            let rows = rows.map_err(ReportError::Dataset)?;
            for r in 0..rows.len() {
                if let Some(s) = rows.state.get(r * max_dim..r * max_dim + sd) {
                    state_h.add(s);
                }
                for t in 0..horizon {
                    let pad = rows.action_is_pad.get(r * horizon + t).copied();
                    if pad != Some(false) {
                        continue;
                    }
                    let at = (r * horizon + t) * max_dim;
                    if let Some(a) = rows.actions.get(at..at + ad) {
                        actions_h.add(a);
                    }
                }
            }
        }
    }

    let pick = crate::frames::Pick {
        cameras: info.cameras.clone(),
        episodes: crate::frames::spread({
            let mut all: Vec<u64> = info.split.train.clone();
            all.extend(&info.split.validation);
            all.sort_unstable();
            all
        }),
    };
    let mut sample = sample_frames(&ds, &pick)?;
    let mut sections = vec![overview(&ds)];
    sections.push(split_section(&ds, &scans, &mut flags)?);
    sections.push(pad_section(horizon, &scans, &mut flags)?);
    sections.push(norm_section(&ds, &mut flags));
    let words = if quantile {
        "−1 and 1, where quantile normalization puts the source's q01 and q99"
    } else {
        "none (not quantile-normalized)"
    };
    let intro = format!(
        "Normalized values ({} normalization), read back from the chunk data: the real dims \
         only, not the zero padding up to max_dim {max_dim}. Mean and std are the normalized \
         data's; meta/norm_stats.json is in the next section.",
        info.normalization.method
    );
    sections.push(dims::section(
        &DimsView {
            id: "state",
            title: format!("state (normalized {})", info.state.source_key),
            key: "state",
            names: &info.state.names,
            stored: None,
            marked: marked(sd),
            marked_words: words,
            known_degenerate: &info.state.degenerate_dims,
            unit: "rows",
            intro: intro.clone(),
        },
        &state,
        &state_h,
        &mut flags,
    )?);
    sections.push(dims::section(
        &DimsView {
            id: "actions",
            title: format!("actions (normalized {})", info.actions.source_key),
            key: "actions",
            names: &info.actions.names,
            stored: None,
            marked: marked(ad),
            marked_words: words,
            known_degenerate: &info.actions.degenerate_dims,
            unit: "action steps inside their episode",
            intro,
        },
        &actions,
        &actions_h,
        &mut flags,
    )?);
    sections.push(crate::frames::section(
        &pick,
        "frames",
        "Sample frames",
        &mut flags,
        |e| {
            sample.remove(&e).ok_or_else(|| {
                ReportError::Dataset(quovla_dataset::Error::Spec(format!(
                    "episode {e} has no rows"
                )))
            })
        },
    )?);
    Ok(Report {
        subject: Subject::ChunkDataset,
        source: root.to_path_buf(),
        flags,
        sections,
    })
}

/// The camera frames of the picked episodes, in one pass over each split with images (the rows
/// of other episodes are dropped as they are read).
fn sample_frames(
    ds: &ChunkDataset,
    pick: &crate::frames::Pick,
) -> Result<BTreeMap<u64, crate::frames::EpisodeFrames>> {
    let mut out: BTreeMap<u64, crate::frames::EpisodeFrames> = BTreeMap::new();
    if pick.cameras.is_empty() {
        return Ok(out);
    }
    for split in [Split::Train, Split::Validation] {
        if !pick
            .episodes
            .iter()
            .any(|e| ds.info().split.episodes(split).contains(e))
        {
            continue;
        }
        for rows in ds.read_rows(split, true) {
            let rows = rows.map_err(ReportError::Dataset)?;
            for r in 0..rows.len() {
                let Ok(e) = u64::try_from(rows.episode_index[r]) else {
                    continue;
                };
                if !pick.episodes.contains(&e) {
                    continue;
                }
                let ep = out.entry(e).or_default();
                ep.frame_index
                    .push(rows.frame_index.get(r).copied().unwrap_or(0));
                for (cam, frames) in pick.cameras.iter().zip(&rows.images) {
                    if let Some(bytes) = frames.get(r) {
                        ep.cameras
                            .entry(cam.clone())
                            .or_default()
                            .push(crate::frames::Frame::Encoded(bytes.to_vec()));
                    }
                }
            }
        }
    }
    Ok(out)
}

fn overview(ds: &ChunkDataset) -> Section {
    let info = ds.info();
    let mut s = Section::new("overview", "Overview");
    let mut t = Table::new(["what", "value"]);
    let mut row = |k: &str, v: String| t.rows.push(vec![Cell::plain(k), Cell::plain(v)]);
    row(
        "format",
        format!("{} v{}", info.format, info.format_version),
    );
    row("fps", info.fps.to_string());
    row("horizon", format!("{} action steps", info.horizon));
    row("max_dim", info.max_dim.to_string());
    row(
        "state",
        format!(
            "{} dims from {} ({})",
            info.state.dim,
            info.state.source_key,
            info.state.names.join(", ")
        ),
    );
    row(
        "actions",
        format!(
            "{} dims from {} ({})",
            info.actions.dim,
            info.actions.source_key,
            info.actions.names.join(", ")
        ),
    );
    row("cameras", info.cameras.join(", "));
    row("tasks", info.tasks.len().to_string());
    row("rows", info.total_rows.to_string());
    row("episodes", info.total_episodes.to_string());
    row(
        "normalization",
        format!(
            "{} (clip {}, stats {})",
            info.normalization.method, info.normalization.clip, info.normalization.stats_origin
        ),
    );
    row(
        "source",
        format!(
            "{} ({} episodes, {} frames)",
            info.source.path, info.source.total_episodes, info.source.total_frames
        ),
    );
    s.blocks.push(Block::Table(t));
    s
}

fn split_section(
    ds: &ChunkDataset,
    scans: &[SplitScan; 2],
    flags: &mut Vec<String>,
) -> Result<Section> {
    let info = ds.info();
    let mut s = Section::new("split", "Split");
    s.blocks.push(Block::Text(format!(
        "Episodes split by {} (seed {}, validation fraction asked {}).",
        info.split.method,
        info.split.seed,
        num(info.split.val_fraction)
    )));
    let total_rows: u64 = scans.iter().map(|s| s.rows).sum();
    let total_eps: usize = scans.iter().map(|s| s.episodes.len()).sum();
    let mut t = Table::new([
        "split",
        "episodes",
        "episodes listed",
        "rows",
        "fraction of rows",
        "fraction of episodes",
    ]);
    for (i, split) in [Split::Train, Split::Validation].into_iter().enumerate() {
        let sc = &scans[i];
        let listed = info.split.episodes(split).len();
        let name = if i == 0 { "train" } else { "validation" };
        let mismatch = listed != sc.episodes.len();
        if mismatch {
            flags.push(format!(
                "split {name}: chunk_info.json lists {listed} episodes, the data holds {}",
                sc.episodes.len()
            ));
        }
        let empty = sc.rows == 0;
        if empty {
            flags.push(format!("split {name} has no rows"));
        }
        t.rows.push(vec![
            Cell::plain(name),
            Cell::plain(sc.episodes.len().to_string()),
            if mismatch {
                Cell::flagged(listed.to_string())
            } else {
                Cell::plain(listed.to_string())
            },
            if empty {
                Cell::flagged("0")
            } else {
                Cell::plain(sc.rows.to_string())
            },
            Cell::plain(percent(sc.rows as f64, total_rows as f64)),
            Cell::plain(percent(sc.episodes.len() as f64, total_eps as f64)),
        ]);
    }
    s.blocks.push(Block::Table(t));
    let episodes = |v: &[u64]| v.iter().map(u64::to_string).collect::<Vec<_>>().join(", ");
    s.blocks.push(Block::Text(format!(
        "Validation episodes: {}.",
        episodes(info.split.episodes(Split::Validation))
    )));
    s.blocks.push(Block::Figure(plot::bars(
        "split_rows",
        "Rows per split.",
        "rows",
        &["train".to_string(), "validation".to_string()],
        &[scans[0].rows as f64, scans[1].rows as f64],
    )?));
    Ok(s)
}

fn pad_section(horizon: usize, scans: &[SplitScan; 2], flags: &mut Vec<String>) -> Result<Section> {
    let mut s = Section::new("padding", "Padding");
    s.blocks.push(Block::Text(format!(
        "Each row holds the next {horizon} actions; steps past the episode's end are padding \
         (action_is_pad), left out of the loss."
    )));
    let mut t = Table::new([
        "split",
        "rows",
        "action steps",
        "padded steps",
        "rows with padding",
    ]);
    let mut series = Vec::new();
    for (i, sc) in scans.iter().enumerate() {
        let name = if i == 0 { "train" } else { "validation" };
        let frac = if sc.steps > 0 {
            sc.padded as f64 / sc.steps as f64
        } else {
            0.0
        };
        // Half the steps padded means episodes about as long as the horizon: the model learns
        // the tail of every window from few rows.
        let heavy = frac > 0.5;
        if heavy {
            flags.push(format!(
                "{name}: {} of action steps are padding (episodes barely longer than the \
                 horizon {horizon}, or shorter)",
                percent(sc.padded as f64, sc.steps as f64)
            ));
        }
        let pad_cell = percent(sc.padded as f64, sc.steps as f64);
        t.rows.push(vec![
            Cell::plain(name),
            Cell::plain(sc.rows.to_string()),
            Cell::plain(sc.steps.to_string()),
            if heavy {
                Cell::flagged(pad_cell)
            } else {
                Cell::plain(pad_cell)
            },
            Cell::plain(percent(sc.rows_with_pad as f64, sc.rows as f64)),
        ]);
        if sc.rows > 0 {
            series.push(Series {
                name: name.into(),
                points: sc
                    .padded_at
                    .iter()
                    .enumerate()
                    .map(|(k, &n)| (k as f64, n as f64 / sc.rows as f64))
                    .collect(),
                dots: false,
            });
        }
    }
    s.blocks.push(Block::Table(t));
    if series.is_empty() {
        s.blocks.push(Block::Missing(Missing {
            what: "padding per step".into(),
            reason: "the dataset has no rows".into(),
        }));
    } else {
        s.blocks.push(Block::Figure(plot::lines(
            "padding_per_step",
            "Fraction of rows whose action step k is padding.",
            ("action step k", "padded fraction"),
            &series,
        )?));
    }
    Ok(s)
}

fn norm_section(ds: &ChunkDataset, flags: &mut Vec<String>) -> Section {
    let info = ds.info();
    let mut s = Section::new("norm-stats", "Norm stats");
    let file = match ds.norm_stats() {
        Ok(f) => f,
        Err(e) => {
            s.blocks.push(Block::Missing(Missing {
                what: info.normalization.norm_stats_path.clone(),
                reason: e.to_string(),
            }));
            flags.push(format!(
                "{} is unreadable: {e}",
                info.normalization.norm_stats_path
            ));
            return s;
        }
    };
    s.blocks.push(Block::Text(format!(
        "openpi's {} (what training normalizes with, and serving un-normalizes with), in the \
         source's units.",
        info.normalization.norm_stats_path
    )));
    for (key, names) in [
        ("state", &info.state.names),
        ("actions", &info.actions.names),
    ] {
        let Some(st) = file.norm_stats.get(key) else {
            s.blocks.push(Block::Missing(Missing {
                what: format!("{key} in {}", info.normalization.norm_stats_path),
                reason: "no such entry".into(),
            }));
            flags.push(format!("norm stats: no {key} entry"));
            continue;
        };
        let mut t = Table::new(["feature", "dim", "name", "mean", "std", "q01", "q99"]);
        let get = |v: &Option<Vec<f64>>, d: usize| {
            v.as_ref()
                .and_then(|v| v.get(d))
                .map_or("–".to_string(), |x| num(*x))
        };
        for d in 0..st.mean.len() {
            t.rows.push(vec![
                Cell::plain(key),
                Cell::plain(d.to_string()),
                Cell::plain(names.get(d).cloned().unwrap_or_default()),
                Cell::plain(num(st.mean[d])),
                Cell::plain(st.std.get(d).map_or("–".into(), |x| num(*x))),
                Cell::plain(get(&st.q01, d)),
                Cell::plain(get(&st.q99, d)),
            ]);
        }
        s.blocks.push(Block::Table(t));
    }
    s
}
