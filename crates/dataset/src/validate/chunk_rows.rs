//! The checks of one chunk-dataset episode's rows: ids, timestamps, finite values,
//! padding, the pad mask and the images; the action windows against the source frames, or
//! against each other without the source.

use quovla_stats::Normalizer;

use crate::chunk::{self, ChunkInfo, ChunkRows};
use crate::reader::EpisodeData;
use crate::stats;

use super::chunk_groups::Group;
use super::images::{check_image_structure, decode_image};
use super::row_checks::{check_timestamp, first_non_finite};
use super::{At, Check, Findings, ValidateOptions};

/// Whether two float slices are equal bit for bit (NaN equals the same NaN, -0 is not 0).
fn bits_eq(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Every check of one episode's rows.
pub(super) fn check_group(
    info: &ChunkInfo,
    g: &Group,
    src: Option<&EpisodeData>,
    norm: Option<&(Normalizer, Normalizer)>,
    options: &ValidateOptions,
    f: &mut Findings,
) {
    let rows = &g.rows;
    let mut prev: Option<f32> = None;
    for t in 0..rows.len() {
        let at = At::frame(g.episode, t as u64);
        check_row_ids(info, rows, t, at, f);
        check_timestamp(f, info.fps, g.episode, t as u64, rows.timestamp[t], prev);
        prev = Some(rows.timestamp[t]);
        check_row_state(info, rows, t, at, f);
        check_row_actions(info, rows, t, at, f);
        check_row_pad_mask(info, rows, t, at, f);
    }
    match (src, norm) {
        (Some(src), Some((sn, an))) => compare_with_source(info, g, src, sn, an, f),
        _ => check_windows_internally(info, g, f),
    }
    check_images(info, g, options, f);
}

/// `frame_index` and `index` contiguous within the episode; `task_index` and the prompt
/// one of chunk_info.json's tasks.
fn check_row_ids(info: &ChunkInfo, rows: &ChunkRows, t: usize, at: At<'_>, f: &mut Findings) {
    if rows.frame_index[t] != t as i64 {
        f.error(
            Check::Ids,
            at.on("frame_index"),
            format!("frame_index is {}, expected {t}", rows.frame_index[t]),
        );
    }
    if rows.index[t] != rows.index[0] + t as i64 {
        f.error(
            Check::Ids,
            at.on("index"),
            format!(
                "index is {}, expected {} (contiguous within the episode)",
                rows.index[t],
                rows.index[0] + t as i64
            ),
        );
    }
    let ti = rows.task_index[t];
    match usize::try_from(ti).ok().and_then(|i| info.tasks.get(i)) {
        None => f.error(
            Check::Ids,
            at.on("task_index"),
            format!("task_index {ti} is not in chunk_info.json's tasks"),
        ),
        Some(p) if *p != rows.prompt[t] => f.error(
            Check::Ids,
            at.on(chunk::PROMPT_COLUMN),
            format!("prompt {:?} is not task {ti} ({p:?})", rows.prompt[t]),
        ),
        Some(_) => {}
    }
}

/// The state is finite, and 0 in its padded and degenerate dimensions.
fn check_row_state(info: &ChunkInfo, rows: &ChunkRows, t: usize, at: At<'_>, f: &mut Findings) {
    let (d, sd) = (info.max_dim, info.state.dim);
    let state = &rows.state[t * d..(t + 1) * d];
    let at = at.on(chunk::STATE_COLUMN);
    if let Some(i) = first_non_finite(state) {
        f.error(
            Check::NonFinite,
            at,
            format!("dimension {i} is {}", state[i]),
        );
    } else if let Some(i) = (sd..d).find(|&i| state[i] != 0.0) {
        f.error(
            Check::Padding,
            at,
            format!("padded dimension {i} is {}, expected 0", state[i]),
        );
    } else if let Some(&i) = info
        .state
        .degenerate_dims
        .iter()
        .find(|&&i| state[i] != 0.0)
    {
        f.error(
            Check::Padding,
            at,
            format!("degenerate dimension {i} is {}, expected 0", state[i]),
        );
    }
}

/// Every action step is finite, and 0 in its padded and degenerate dimensions; the first
/// bad step of the row is reported.
fn check_row_actions(info: &ChunkInfo, rows: &ChunkRows, t: usize, at: At<'_>, f: &mut Findings) {
    let (h, d, ad) = (info.horizon, info.max_dim, info.actions.dim);
    let at = at.on(chunk::ACTIONS_COLUMN);
    for k in 0..h {
        let a = &rows.actions[(t * h + k) * d..(t * h + k + 1) * d];
        if let Some(i) = first_non_finite(a) {
            f.error(
                Check::NonFinite,
                at,
                format!("step {k} dimension {i} is {}", a[i]),
            );
            break;
        }
        if let Some(i) = (ad..d).find(|&i| a[i] != 0.0) {
            f.error(
                Check::Padding,
                at,
                format!("step {k}: padded dimension {i} is {}, expected 0", a[i]),
            );
            break;
        }
        if let Some(&i) = info.actions.degenerate_dims.iter().find(|&&i| a[i] != 0.0) {
            f.error(
                Check::Padding,
                at,
                format!("step {k}: degenerate dimension {i} is {}, expected 0", a[i]),
            );
            break;
        }
    }
}

/// `action_is_pad` is true exactly for the steps past the episode's last frame.
fn check_row_pad_mask(info: &ChunkInfo, rows: &ChunkRows, t: usize, at: At<'_>, f: &mut Findings) {
    let (h, n) = (info.horizon, rows.len());
    let pad = &rows.action_is_pad[t * h..(t + 1) * h];
    if let Some(k) = (0..h).find(|&k| pad[k] != (t + k >= n)) {
        f.error(
            Check::PadMask,
            at.on(chunk::PAD_COLUMN),
            format!(
                "step {k} is {}, expected {} (episode has {n} frames)",
                pad[k],
                t + k >= n
            ),
        );
    }
}

/// Images: structure of every frame; full decode of the sample (or all with --deep).
fn check_images(info: &ChunkInfo, g: &Group, options: &ValidateOptions, f: &mut Findings) {
    let rows = &g.rows;
    let samples = stats::sample_indices(rows.len());
    for (ci, key) in info.cameras.iter().enumerate() {
        let shape = info
            .features
            .get(key)
            .map(|x| x.shape.clone())
            .unwrap_or_default();
        let Some(frames) = rows.images.get(ci) else {
            continue;
        };
        for (t, bytes) in frames.iter().enumerate() {
            let at = At::frame(g.episode, t as u64).on(key);
            if let Err(m) = check_image_structure(bytes, &shape) {
                f.error(Check::Images, at, m);
            } else if options.deep || samples.binary_search(&t).is_ok() {
                if let Err(m) = decode_image(bytes, &shape) {
                    f.error(Check::Images, at, format!("does not decode: {m}"));
                }
            }
        }
    }
}

/// With the source: ids, timestamps and tasks equal the source frames', state and action
/// windows bit-equal to the source's normalized with the chunk's norm stats.
fn compare_with_source(
    info: &ChunkInfo,
    g: &Group,
    src: &EpisodeData,
    sn: &Normalizer,
    an: &Normalizer,
    f: &mut Findings,
) {
    let (h, d) = (info.horizon, info.max_dim);
    let rows = &g.rows;
    let n = rows.len();
    let e = g.episode;
    if src.len() != n {
        f.error(
            Check::Source,
            At::episode(e),
            format!("the episode has {n} rows, the source {} frames", src.len()),
        );
        return;
    }
    let norm = |nz: &Normalizer, key: &str| -> Option<Vec<f32>> {
        let v = src.vector(key)?;
        let mut out = vec![0.0f32; n * d];
        nz.normalize_rows_into(&v.values, &mut out, d).ok()?;
        Some(out)
    };
    let (Some(state), Some(action)) = (
        norm(sn, &info.state.source_key),
        norm(an, &info.actions.source_key),
    ) else {
        f.error(
            Check::Source,
            At::episode(e),
            "the source episode's state/action cannot be normalized with the chunk's norm stats"
                .into(),
        );
        return;
    };
    let (want_actions, _) = chunk::action_windows(&action, d, h, 0..n);
    for t in 0..n {
        if rows.index[t] != src.index[t] {
            f.error(
                Check::Source,
                At::frame(e, t as u64).on("index"),
                format!(
                    "index is {}, the source frame's {}",
                    rows.index[t], src.index[t]
                ),
            );
        }
        if rows.timestamp[t].to_bits() != src.timestamps[t].to_bits() {
            f.error(
                Check::Source,
                At::frame(e, t as u64).on("timestamp"),
                format!(
                    "timestamp is {}, the source frame's {}",
                    rows.timestamp[t], src.timestamps[t]
                ),
            );
        }
        if rows.task_index[t] != src.task_index[t] {
            f.error(
                Check::Source,
                At::frame(e, t as u64).on("task_index"),
                format!(
                    "task_index is {}, the source frame's {}",
                    rows.task_index[t], src.task_index[t]
                ),
            );
        }
        let s = &rows.state[t * d..(t + 1) * d];
        if !bits_eq(s, &state[t * d..(t + 1) * d]) {
            let i = (0..d)
                .find(|&i| s[i].to_bits() != state[t * d + i].to_bits())
                .unwrap_or(0);
            f.error(
                Check::State,
                At::frame(e, t as u64).on(chunk::STATE_COLUMN),
                format!(
                    "dimension {i} is {}, the normalized source state is {}",
                    s[i],
                    state[t * d + i]
                ),
            );
        }
        let a = &rows.actions[t * h * d..(t + 1) * h * d];
        let w = &want_actions[t * h * d..(t + 1) * h * d];
        if !bits_eq(a, w) {
            let i = (0..h * d)
                .find(|&i| a[i].to_bits() != w[i].to_bits())
                .unwrap_or(0);
            let (k, dim) = (i / d, i % d);
            f.error(
                Check::Actions,
                At::frame(e, t as u64).on(chunk::ACTIONS_COLUMN),
                format!(
                    "step {k} dimension {dim} is {}, expected {} (normalized action of source frame {})",
                    a[i],
                    w[i],
                    (t + k).min(n - 1),
                ),
            );
        }
    }
}

/// Without the source: every cell `(t, k)` claims a value for source frame
/// `s = min(t + k, n − 1)`, and all claims must equal row `s`'s step 0. When most claims
/// disagree with row `s` itself, row `s` is blamed rather than its neighbours.
fn check_windows_internally(info: &ChunkInfo, g: &Group, f: &mut Findings) {
    let (h, d, ad) = (info.horizon, info.max_dim, info.actions.dim);
    let rows = &g.rows;
    let n = rows.len();
    if n == 0 {
        return;
    }
    let e = g.episode;
    let cell = |t: usize, k: usize| &rows.actions[(t * h + k) * d..(t * h + k) * d + ad];
    let frame_of = |t: usize, k: usize| (t + k).min(n - 1);
    let mut claims = vec![0u32; n];
    let mut wrong = vec![0u32; n];
    for t in 0..n {
        for k in 1..h {
            let s = frame_of(t, k);
            claims[s] += 1;
            if !bits_eq(cell(t, k), cell(s, 0)) {
                wrong[s] += 1;
            }
        }
    }
    let blamed: Vec<bool> = (0..n)
        .map(|s| claims[s] >= 2 && wrong[s] * 2 > claims[s])
        .collect();
    for (s, &b) in blamed.iter().enumerate() {
        if b {
            f.error(
                Check::Actions,
                At::frame(e, s as u64).on(chunk::ACTIONS_COLUMN),
                format!(
                    "step 0 disagrees with {} of the {} other windows that hold this frame's action",
                    wrong[s],
                    claims[s],
                ),
            );
        }
    }
    for t in 0..n {
        for k in 1..h {
            let s = frame_of(t, k);
            if !blamed[s] && !bits_eq(cell(t, k), cell(s, 0)) {
                f.error(
                    Check::Actions,
                    At::frame(e, t as u64).on(chunk::ACTIONS_COLUMN),
                    format!(
                        "step {k} differs from frame {s}'s own action (step 0 of its row){}",
                        if t + k >= n {
                            ", which padding repeats"
                        } else {
                            ""
                        }
                    ),
                );
                break;
            }
        }
    }
}
