//! The report of a frame dataset: overview, episode lengths, per-dim histograms of every
//! float vector feature against meta/stats.json, the conversion's sync report, and a grid
//! of sample frames per camera.

use std::collections::BTreeMap;
use std::path::Path;

use quovla_dataset::{Dataset, ReadOptions, SyncReportFile, VideoFrames, SYNC_REPORT_PATH};
use quovla_stats::LeRobotFeatureStats;
use serde_json::Value;

use crate::dims::{self, DimsView, Histograms, Stored, Summary};
use crate::error::{ReportError, Result};
use crate::frames::{self, Pick};
use crate::model::{num, percent, Block, Cell, Missing, Report, Section, Subject, Table};
use crate::plot::{self, Series};

/// Builds the report of the frame dataset at `root`.
pub(crate) fn report(root: &Path) -> Result<Report> {
    let ds = Dataset::open(root).map_err(ReportError::Dataset)?;
    let mut flags = Vec::new();
    let mut sections = vec![overview(&ds)];
    sections.push(episodes(&ds)?);

    let vectors = scan_vectors(&ds)?;
    // State first, then the action, then any other vector: the order a reader looks for.
    let rank = |k: &str| match k {
        quovla_dataset::STATE_KEY => 0,
        quovla_dataset::ACTION_KEY => 1,
        _ => 2,
    };
    let mut ordered: Vec<_> = vectors.iter().collect();
    ordered.sort_by_key(|(k, _)| (rank(k), k.as_str()));
    for (key, (summary, hists, stored)) in ordered {
        let names = ds
            .info()
            .features
            .get(key)
            .and_then(|f| f.name_list())
            .unwrap_or_default();
        let id = section_id(key);
        let stored_ok = stored.as_ref().ok();
        let mut s = dims::section(
            &DimsView {
                id: &id,
                title: key.clone(),
                key,
                names: &names,
                stored: stored_ok,
                marked: stored_ok.map(|s| (s.q01.clone(), s.q99.clone())),
                marked_words: "q01 and q99 from meta/stats.json, the range openpi's quantile \
                               normalization maps to [−1, 1]",
                known_degenerate: &[],
                unit: "frames",
                intro: "Min, max and the histograms are the data's own; mean, std, q01 and \
                        q99 are meta/stats.json's (without it, mean and std are the data's)."
                    .into(),
            },
            summary,
            hists,
            &mut flags,
        )?;
        if let Err(reason) = stored {
            s.blocks.insert(
                1,
                Block::Missing(Missing {
                    what: format!("meta/stats.json for {key}"),
                    reason: reason.clone(),
                }),
            );
            flags.push(format!("{key}: no usable stored statistics ({reason})"));
        }
        sections.push(s);
    }
    sections.push(sync(root, &mut flags)?);
    sections.push(frames::section(
        &ds_pick(&ds),
        "frames",
        "Sample frames",
        &mut flags,
        |episode| read_cameras(&ds, episode),
    )?);
    Ok(Report {
        subject: Subject::FrameDataset,
        source: root.to_path_buf(),
        flags,
        sections,
    })
}

/// `observation.state` → `observation-state` (an HTML id and a file stem).
pub(crate) fn section_id(key: &str) -> String {
    key.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect()
}

fn overview(ds: &Dataset) -> Section {
    let info = ds.info();
    let mut s = Section::new("overview", "Overview");
    let mut t = Table::new(["what", "value"]);
    let mut row = |k: &str, v: String| t.rows.push(vec![Cell::plain(k), Cell::plain(v)]);
    row("layout", format!("LeRobot {}", info.codebase_version));
    row("robot type", info.robot_type.clone().unwrap_or("–".into()));
    row("fps", info.fps.to_string());
    row("episodes", ds.episodes().len().to_string());
    row("frames", info.total_frames.to_string());
    row(
        "duration",
        format!(
            "{} s",
            num(info.total_frames as f64 / f64::from(info.fps.max(1)))
        ),
    );
    row("tasks", ds.tasks().len().to_string());
    for (key, f) in info.features.iter() {
        if quovla_dataset::layout::DEFAULT_FEATURE_KEYS.contains(&key) {
            continue;
        }
        if f.is_camera() {
            let shape: Vec<String> = f.shape.iter().map(u64::to_string).collect();
            row(
                &format!("camera {key}"),
                format!("{} {}", f.dtype, shape.join("×")),
            );
        } else if (f.dtype == "float32" || f.dtype == "float64") && f.shape.len() == 1 {
            row(
                &format!("vector {key}"),
                format!("{} × {}", f.dtype, f.shape[0]),
            );
        }
    }
    s.blocks.push(Block::Table(t));
    let mut tasks = Table::new(["task_index", "task", "episodes"]);
    let mut per_task: BTreeMap<&str, usize> = BTreeMap::new();
    for e in ds.episodes() {
        for t in &e.tasks {
            *per_task.entry(t.as_str()).or_default() += 1;
        }
    }
    for (i, task) in ds.tasks().iter().enumerate() {
        tasks.rows.push(vec![
            Cell::plain(i.to_string()),
            Cell::plain(task.clone()),
            Cell::plain(
                per_task
                    .get(task.as_str())
                    .copied()
                    .unwrap_or(0)
                    .to_string(),
            ),
        ]);
    }
    s.blocks.push(Block::Table(tasks));
    s
}

fn episodes(ds: &Dataset) -> Result<Section> {
    let mut s = Section::new("episodes", "Episode lengths");
    let eps = ds.episodes();
    if eps.is_empty() {
        s.blocks.push(Block::Missing(Missing {
            what: "episodes".into(),
            reason: "the dataset has none".into(),
        }));
        return Ok(s);
    }
    let mut lengths: Vec<u64> = eps.iter().map(|e| e.length).collect();
    let labels: Vec<String> = eps.iter().map(|e| e.episode_index.to_string()).collect();
    let values: Vec<f64> = lengths.iter().map(|&l| l as f64).collect();
    lengths.sort_unstable();
    let fps = f64::from(ds.info().fps.max(1));
    let mut t = Table::new(["", "frames", "seconds"]);
    for (k, v) in [
        ("shortest", lengths[0]),
        ("median", lengths[lengths.len() / 2]),
        ("longest", lengths[lengths.len() - 1]),
    ] {
        t.rows.push(vec![
            Cell::plain(k),
            Cell::plain(v.to_string()),
            Cell::plain(num(v as f64 / fps)),
        ]);
    }
    s.blocks.push(Block::Table(t));
    s.blocks.push(Block::Figure(plot::bars(
        "episode_lengths",
        "Frames per episode (x: episode_index).",
        "frames",
        &labels,
        &values,
    )?));
    Ok(s)
}

type VectorScan = (Summary, Histograms, std::result::Result<Stored, String>);

/// Both passes over every float vector feature (images not read).
fn scan_vectors(ds: &Dataset) -> Result<BTreeMap<String, VectorScan>> {
    let options = ReadOptions {
        images: false,
        videos: VideoFrames::Skip,
    };
    let mut summaries: BTreeMap<String, Summary> = BTreeMap::new();
    for ep in ds.read_episodes(options) {
        let ep = ep.map_err(ReportError::Dataset)?;
        for v in &ep.vectors {
            let s = summaries
                .entry(v.key.clone())
                .or_insert_with(|| Summary::new(v.dim));
            if s.dim() != v.dim {
                continue;
            }
            for row in v.values.chunks_exact(v.dim.max(1)) {
                s.add(row);
            }
        }
    }
    let mut out = BTreeMap::new();
    for (key, summary) in summaries {
        let stored = stored_stats(ds, &key, summary.dim());
        let range = stored.as_ref().ok().map(|s| (s.q01.clone(), s.q99.clone()));
        out.insert(
            key,
            (summary.clone(), Histograms::new(&summary, range), stored),
        );
    }
    for ep in ds.read_episodes(options) {
        let ep = ep.map_err(ReportError::Dataset)?;
        for v in &ep.vectors {
            if let Some((s, h, _)) = out.get_mut(&v.key) {
                if s.dim() == v.dim {
                    for row in v.values.chunks_exact(v.dim.max(1)) {
                        h.add(row);
                    }
                }
            }
        }
    }
    Ok(out)
}

/// The stored stats of `key`, or why there are none usable.
fn stored_stats(ds: &Dataset, key: &str, dim: usize) -> std::result::Result<Stored, String> {
    let all = ds
        .stats()
        .ok_or("the dataset has no meta/stats.json (`quovla stats` writes it)")?;
    let entry = all
        .get(key)
        .ok_or_else(|| format!("meta/stats.json has no entry {key:?}"))?;
    let s: LeRobotFeatureStats = serde_json::from_value(entry.clone())
        .map_err(|e| format!("meta/stats.json's entry {key:?} does not parse: {e}"))?;
    let (Some(q01), Some(q99)) = (s.q01, s.q99) else {
        return Err(format!(
            "meta/stats.json's entry {key:?} has no q01/q99 (written before LeRobot had quantiles)"
        ));
    };
    for (name, v) in [
        ("mean", &s.mean),
        ("std", &s.std),
        ("q01", &q01),
        ("q99", &q99),
    ] {
        if v.len() != dim {
            return Err(format!(
                "meta/stats.json's {key:?} {name} has {} values, the data {dim} dims",
                v.len()
            ));
        }
    }
    Ok(Stored {
        mean: s.mean,
        std: s.std,
        q01,
        q99,
    })
}

fn ds_pick(ds: &Dataset) -> Pick {
    let cameras: Vec<String> = ds
        .info()
        .features
        .iter()
        .filter(|(_, f)| f.is_camera())
        .map(|(k, _)| k.to_string())
        .collect();
    Pick {
        cameras,
        episodes: frames::spread(ds.episodes().iter().map(|e| e.episode_index).collect()),
    }
}

/// One episode's camera frames, decoded to RGB.
fn read_cameras(ds: &Dataset, episode: u64) -> Result<frames::EpisodeFrames> {
    let ep = ds
        .read_episode(episode, ReadOptions::default())
        .map_err(ReportError::Dataset)?;
    let mut cams = BTreeMap::new();
    for img in ep.images {
        let frames: Vec<frames::Frame> = img
            .frames
            .iter()
            .map(|bytes| match img.rgb_size {
                Some((w, h)) => frames::Frame::Rgb {
                    rgb: bytes.to_vec(),
                    width: w,
                    height: h,
                },
                None => frames::Frame::Encoded(bytes.to_vec()),
            })
            .collect();
        cams.insert(img.key, frames);
    }
    Ok(frames::EpisodeFrames {
        frame_index: ep.frame_index,
        cameras: cams,
    })
}

fn u(v: &Value, key: &str) -> u64 {
    v.get(key).and_then(Value::as_u64).unwrap_or(0)
}

fn text(v: &Value, key: &str) -> String {
    match v.get(key) {
        Some(Value::String(s)) => s.clone(),
        Some(Value::Null) | None => "–".into(),
        Some(other) => other.to_string(),
    }
}

fn ms(ns: u64) -> String {
    num(ns as f64 / 1e6)
}

/// The conversion's sync report: per episode, drops by reason, stream ages, skipped logs.
fn sync(root: &Path, flags: &mut Vec<String>) -> Result<Section> {
    let mut s = Section::new("sync", "Sync report");
    let report = match SyncReportFile::read(root) {
        Ok(r) => r,
        Err(e) => {
            s.blocks.push(Block::Missing(Missing {
                what: SYNC_REPORT_PATH.into(),
                reason: e.to_string(),
            }));
            flags.push(format!("{SYNC_REPORT_PATH} is unreadable: {e}"));
            return Ok(s);
        }
    };
    if report.episodes.is_empty() && report.skipped.is_empty() {
        s.blocks.push(Block::Missing(Missing {
            what: SYNC_REPORT_PATH.into(),
            reason: "the dataset has no sync report (not written by quovla convert)".into(),
        }));
        return Ok(s);
    }
    let mut t = Table::new([
        "episode_index",
        "source",
        "task",
        "frames kept",
        "considered",
        "dropped",
        "holes",
        "leading",
        "trailing",
    ]);
    let mut by_reason: BTreeMap<String, u64> = BTreeMap::new();
    let (mut kept, mut dropped, mut holes) = (0u64, 0u64, 0u64);
    for e in &report.episodes {
        let d = u(e, "frames_dropped");
        let h = u(e, "holes");
        kept += u(e, "frames_kept");
        dropped += d;
        holes += h;
        if let Some(Value::Object(m)) = e.get("dropped") {
            for (reason, n) in m {
                *by_reason.entry(reason.clone()).or_default() += n.as_u64().unwrap_or(0);
            }
        }
        let mark = |n: u64| {
            if n > 0 {
                Cell::flagged(n.to_string())
            } else {
                Cell::plain(n.to_string())
            }
        };
        t.rows.push(vec![
            Cell::plain(text(e, "episode_index")),
            Cell::plain(text(e, "source")),
            Cell::plain(text(e, "task")),
            Cell::plain(u(e, "frames_kept").to_string()),
            Cell::plain(u(e, "frames_considered").to_string()),
            mark(d),
            mark(h),
            Cell::plain(u(e, "leading").to_string()),
            Cell::plain(u(e, "trailing").to_string()),
        ]);
    }
    s.blocks.push(Block::Text(format!(
        "{} episodes kept with {kept} frames; {dropped} frames dropped ({}), {holes} holes \
         (places where kept frames are not consecutive).",
        report.episodes.len(),
        percent(dropped as f64, (kept + dropped) as f64)
    )));
    if dropped > 0 {
        flags.push(format!(
            "sync: {dropped} frames dropped ({}), {holes} holes",
            by_reason
                .iter()
                .map(|(r, n)| format!("{r} {n}"))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    s.blocks.push(Block::Table(t));

    let mut reasons = Table::new(["drop reason", "frames"]);
    for (r, n) in &by_reason {
        reasons
            .rows
            .push(vec![Cell::plain(r.clone()), Cell::plain(n.to_string())]);
    }
    if by_reason.is_empty() {
        s.blocks
            .push(Block::Text("No frame was dropped, for any reason.".into()));
    } else {
        s.blocks.push(Block::Table(reasons));
        let labels: Vec<String> = by_reason.keys().cloned().collect();
        let values: Vec<f64> = by_reason.values().map(|&n| n as f64).collect();
        s.blocks.push(Block::Figure(plot::bars(
            "sync_drops",
            "Dropped frames by reason, all episodes.",
            "frames",
            &labels,
            &values,
        )?));
    }

    streams(&mut s, &report, flags)?;

    if !report.skipped.is_empty() {
        let mut sk = Table::new(["source", "episode", "why"]);
        for e in &report.skipped {
            let why = e
                .get("skipped")
                .or_else(|| e.get("reason"))
                .map_or("–".into(), |v| {
                    v.as_str().map_or(v.to_string(), str::to_owned)
                });
            sk.rows.push(vec![
                Cell::plain(text(e, "source")),
                Cell::plain(text(e, "episode")),
                Cell::flagged(why),
            ]);
        }
        flags.push(format!(
            "sync: {} episodes or logs skipped",
            report.skipped.len()
        ));
        s.blocks.push(Block::Text("Skipped:".into()));
        s.blocks.push(Block::Table(sk));
    }
    Ok(s)
}

#[derive(Default)]
struct StreamAcc {
    topic: String,
    bound_ns: u64,
    messages: u64,
    max_used_ns: u64,
    mean_weighted: f64,
    frames: u64,
    stale: u64,
    late: u64,
    bad: u64,
    per_episode: Vec<(f64, f64)>,
}

/// Stream ages: a table per stream and the largest age used per episode.
fn streams(s: &mut Section, report: &SyncReportFile, flags: &mut Vec<String>) -> Result<()> {
    let mut acc: BTreeMap<String, StreamAcc> = BTreeMap::new();
    let mut order: Vec<String> = Vec::new();
    for (i, e) in report.episodes.iter().enumerate() {
        let x = e
            .get("episode_index")
            .and_then(Value::as_f64)
            .unwrap_or(i as f64);
        let kept = u(e, "frames_kept");
        let Some(Value::Array(list)) = e.get("streams") else {
            continue;
        };
        for st in list {
            let name = text(st, "name");
            if !acc.contains_key(&name) {
                order.push(name.clone());
            }
            let a = acc.entry(name).or_default();
            a.topic = text(st, "topic");
            a.bound_ns = a.bound_ns.max(u(st, "max_age_ns"));
            a.messages += u(st, "messages");
            a.stale += u(st, "stale_frames");
            a.late += u(st, "late_messages");
            if let Some(Value::Object(m)) = st.get("bad_messages") {
                a.bad += m.values().filter_map(Value::as_u64).sum::<u64>();
            }
            if let Some(max) = st.get("max_age_used_ns").and_then(Value::as_u64) {
                a.max_used_ns = a.max_used_ns.max(max);
                a.per_episode.push((x, max as f64 / 1e6));
            }
            if let Some(mean) = st.get("mean_age_used_ns").and_then(Value::as_u64) {
                a.mean_weighted += mean as f64 * kept as f64;
                a.frames += kept;
            }
        }
    }
    if acc.is_empty() {
        return Ok(());
    }
    let mut t = Table::new([
        "stream",
        "topic",
        "messages",
        "mean age used (ms)",
        "max age used (ms)",
        "bound max_age (ms)",
        "stale frames",
        "late messages",
        "bad messages",
    ]);
    let mut series = Vec::new();
    for name in &order {
        let Some(a) = acc.get(name) else { continue };
        let near = a.bound_ns > 0 && a.max_used_ns as f64 > 0.9 * a.bound_ns as f64;
        if near {
            flags.push(format!(
                "sync: stream {name} used a message {} ms old, within 10 % of its bound {} ms",
                ms(a.max_used_ns),
                ms(a.bound_ns)
            ));
        }
        let flag_n = |n: u64| {
            if n > 0 {
                Cell::flagged(n.to_string())
            } else {
                Cell::plain(n.to_string())
            }
        };
        t.rows.push(vec![
            Cell::plain(name.clone()),
            Cell::plain(a.topic.clone()),
            Cell::plain(a.messages.to_string()),
            Cell::plain(if a.frames > 0 {
                num(a.mean_weighted / a.frames as f64 / 1e6)
            } else {
                "–".into()
            }),
            if near {
                Cell::flagged(ms(a.max_used_ns))
            } else {
                Cell::plain(ms(a.max_used_ns))
            },
            Cell::plain(ms(a.bound_ns)),
            flag_n(a.stale),
            flag_n(a.late),
            flag_n(a.bad),
        ]);
        series.push(Series {
            name: name.clone(),
            points: a.per_episode.clone(),
            dots: true,
        });
    }
    s.blocks.push(Block::Text(
        "Stream ages: how old the message each kept frame used was (its stream's bound is \
         max_age)."
            .into(),
    ));
    s.blocks.push(Block::Table(t));
    s.blocks.push(Block::Figure(plot::lines(
        "sync_ages",
        "Largest age of a used message per episode and stream (ms).",
        ("episode_index", "max age used (ms)"),
        &series,
    )?));
    Ok(())
}
