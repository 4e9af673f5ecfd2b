//! The spec checked and compiled into a [`Plan`], one phase per part of the config, in the
//! order errors are reported: fps, sync, task, cameras, state, action, episodes, images. A
//! phase's error is the offending key (a dotted path with indexes) and what is wrong.

use std::collections::HashSet;

use super::parts::{check_unique_names, compile_part};
use super::plan::{ActionPlan, CameraPlan, Plan, StreamKind, StreamPlan, TaskFile};
use super::spec::{
    CameraFormat, ConfigSpec, Derive, EpisodesSpec, ImagesSpec, MarkerWhen, SizeSpec, SyncSpec,
    TaskSpec, TimeSource, VideoCodecSpec, VideoOptions,
};
use crate::image::OutputFormat;
use crate::time::secs_to_ns;

/// A key of the config and what is wrong with its value.
pub(super) type Invalid = (String, String);

/// The [`Invalid`] of `key`.
pub(super) fn invalid(key: impl Into<String>, message: impl Into<String>) -> Invalid {
    (key.into(), message.into())
}

/// Seconds bounded to (0, a day] (or [0, a day] when zero is allowed).
pub(super) fn check_secs(key: &str, v: f64, zero_ok: bool) -> Result<u64, Invalid> {
    let ok = v.is_finite() && v <= 86_400.0 && if zero_ok { v >= 0.0 } else { v > 0.0 };
    if !ok {
        return Err(invalid(
            key,
            format!(
                "{v} is not a duration in seconds: expected {} and at most 86400",
                if zero_ok { "≥ 0" } else { "> 0" }
            ),
        ));
    }
    Ok(secs_to_ns(v))
}

/// A topic name must not be blank.
pub(super) fn check_topic(key: &str, topic: &str) -> Result<(), Invalid> {
    if topic.trim().is_empty() {
        return Err(invalid(key, "a topic name must not be empty"));
    }
    Ok(())
}

/// The JPEG quality when a camera gives none.
const DEFAULT_JPEG_QUALITY: u8 = 90;

/// `[sync]` compiled.
struct SyncPlan {
    /// `sync.max_age`, the default of every stream.
    default_age_ns: u64,
    /// `sync.reorder_window`.
    reorder_window_ns: u64,
    /// The reference topic and its time source.
    reference: Option<(String, TimeSource)>,
}

/// Checks the whole spec and compiles it.
pub(super) fn compile(spec: &ConfigSpec) -> Result<Plan, Invalid> {
    if spec.fps == 0 || spec.fps > 1000 {
        return Err(invalid(
            "fps",
            format!("{} frames per second: expected 1 to 1000", spec.fps),
        ));
    }
    let sync = compile_sync(&spec.sync)?;
    let task_files = compile_task(&spec.task)?;
    // Stream indexes follow this order: cameras, then state parts, then action parts.
    let mut streams = Vec::new();
    let cameras = compile_cameras(spec, sync.default_age_ns, &mut streams)?;
    let (state_parts, state_names) = compile_state(spec, sync.default_age_ns, &mut streams)?;
    let (action, action_names) =
        compile_action(spec, sync.default_age_ns, &state_names, &mut streams)?;
    let max_gap_ns = compile_episodes(&spec.episodes)?;
    let batch_frames = check_images(&spec.images)?;
    Ok(Plan {
        fps: spec.fps,
        streams,
        cameras,
        state_parts,
        action,
        state_names,
        action_names,
        reference: sync.reference,
        reorder_window_ns: sync.reorder_window_ns,
        task_files,
        max_gap_ns,
        batch_frames,
    })
}

/// `[sync]`: the default `max_age`, the reorder window, the reference topic.
fn compile_sync(sync: &SyncSpec) -> Result<SyncPlan, Invalid> {
    let default_age_ns = check_secs("sync.max_age", sync.max_age, false)?;
    let reorder_window_ns = check_secs("sync.reorder_window", sync.reorder_window, true)?;
    let reference = match &sync.reference {
        Some(t) => {
            check_topic("sync.reference", t)?;
            Some((t.clone(), sync.reference_time.unwrap_or(sync.time)))
        }
        None => {
            if sync.reference_time.is_some() {
                return Err(invalid(
                    "sync.reference_time",
                    "only meaningful with `sync.reference`",
                ));
            }
            None
        }
    };
    Ok(SyncPlan {
        default_age_ns,
        reorder_window_ns,
        reference,
    })
}

/// `[task]`: at least one source, each usable; the file globs compiled.
fn compile_task(t: &TaskSpec) -> Result<Vec<TaskFile>, Invalid> {
    if t.topic.is_none() && t.metadata_key.is_none() && t.files.is_empty() && t.text.is_none() {
        return Err(invalid(
            "task",
            "no task source: give at least one of `topic`, `metadata_key`, `files` or `text`",
        ));
    }
    if let Some(topic) = &t.topic {
        check_topic("task.topic", topic)?;
    }
    crate::select::check_path_syntax(&t.field).map_err(|m| invalid("task.field", m))?;
    if t.metadata_record.is_some() && t.metadata_key.is_none() {
        return Err(invalid(
            "task.metadata_record",
            "only meaningful with `task.metadata_key`",
        ));
    }
    if matches!(&t.text, Some(s) if s.trim().is_empty()) {
        return Err(invalid("task.text", "the task text must not be empty"));
    }
    let mut task_files = Vec::new();
    for (i, f) in t.files.iter().enumerate() {
        let pattern = glob::Pattern::new(&f.glob)
            .map_err(|e| invalid(format!("task.files[{i}].glob"), format!("not a glob: {e}")))?;
        if f.text.trim().is_empty() {
            return Err(invalid(
                format!("task.files[{i}].text"),
                "the task text must not be empty",
            ));
        }
        task_files.push(TaskFile {
            pattern,
            whole_path: f.glob.contains('/'),
            text: f.text.clone(),
        });
    }
    Ok(task_files)
}

/// `[[cameras]]`: each camera's output, and its stream pushed onto `streams`.
fn compile_cameras(
    spec: &ConfigSpec,
    default_age: u64,
    streams: &mut Vec<StreamPlan>,
) -> Result<Vec<CameraPlan>, Invalid> {
    let mut cameras = Vec::new();
    for (i, c) in spec.cameras.iter().enumerate() {
        let key = |k: &str| format!("cameras[{i}].{k}");
        if c.name.is_empty()
            || !c
                .name
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
        {
            return Err(invalid(
                key("name"),
                format!(
                    "`{}` is not a camera name: expected letters, digits, `_` or `-` (it becomes \
                     the feature `observation.images.<name>`)",
                    c.name
                ),
            ));
        }
        if spec.cameras[..i].iter().any(|o| o.name == c.name) {
            return Err(invalid(
                key("name"),
                format!("camera `{}` is defined twice", c.name),
            ));
        }
        check_topic(&key("topic"), &c.topic)?;
        let resize = match c.resize {
            Some(SizeSpec { width, height }) => {
                for (k, v) in [("resize.width", width), ("resize.height", height)] {
                    if v == 0 || v > 8192 {
                        return Err(invalid(key(k), format!("{v} pixels: expected 1 to 8192")));
                    }
                }
                Some((width, height))
            }
            None => None,
        };
        let video_only = |field: &str, set: bool| -> Result<(), Invalid> {
            if set && c.format != CameraFormat::Video {
                return Err(invalid(
                    key(field),
                    format!("`{field}` applies to `format = \"video\"` only"),
                ));
            }
            Ok(())
        };
        video_only("codec", c.codec.is_some())?;
        video_only("crf", c.crf.is_some())?;
        video_only("gop", c.gop.is_some())?;
        let mut video = None;
        let output = match c.format {
            CameraFormat::Png => {
                if c.quality.is_some() {
                    return Err(invalid(
                        key("quality"),
                        "`quality` applies to `format = \"jpeg\"` only (PNG is lossless; see \
                         `png_compression`)",
                    ));
                }
                OutputFormat::Png(c.png_compression.unwrap_or_default())
            }
            CameraFormat::Jpeg => {
                if c.png_compression.is_some() {
                    return Err(invalid(
                        key("png_compression"),
                        "`png_compression` applies to `format = \"png\"` only",
                    ));
                }
                let q = c.quality.unwrap_or(DEFAULT_JPEG_QUALITY);
                if !(1..=100).contains(&q) {
                    return Err(invalid(key("quality"), format!("{q}: expected 1 to 100")));
                }
                OutputFormat::Jpeg(q)
            }
            CameraFormat::Video => {
                if c.quality.is_some() || c.png_compression.is_some() {
                    return Err(invalid(
                        key("format"),
                        "`quality` and `png_compression` do not apply to `format = \"video\"` \
                         (see `crf`)",
                    ));
                }
                match resize {
                    Some((w, h)) if w.is_multiple_of(2) && h.is_multiple_of(2) => {}
                    Some((w, h)) => {
                        return Err(invalid(
                            key("resize"),
                            format!("{w}×{h}: video (4:2:0) needs an even width and height"),
                        ))
                    }
                    // The first frame's size, checked to be even when it is known.
                    None => {}
                }
                let codec = c.codec.unwrap_or_default();
                let (default_crf, max_crf) = match codec {
                    VideoCodecSpec::Av1 => (30, 63),
                    VideoCodecSpec::H264 => (23, 51),
                };
                let crf = c.crf.unwrap_or(default_crf);
                if crf > max_crf {
                    return Err(invalid(
                        key("crf"),
                        format!("{crf}: expected 0 to {max_crf}"),
                    ));
                }
                let gop = c.gop.unwrap_or(2);
                if !(1..=1000).contains(&gop) {
                    return Err(invalid(key("gop"), format!("{gop}: expected 1 to 1000")));
                }
                video = Some(VideoOptions { codec, crf, gop });
                OutputFormat::Raw
            }
        };
        let max_age_ns = match c.max_age {
            Some(a) => check_secs(&key("max_age"), a, false)?,
            None => default_age,
        };
        streams.push(StreamPlan {
            role: format!("camera {}", c.name),
            topic: c.topic.clone(),
            time: c.time.unwrap_or(spec.sync.time),
            max_age_ns,
            interpolate: false,
            kind: StreamKind::Camera(i),
            names: Vec::new(),
        });
        cameras.push(CameraPlan {
            name: c.name.clone(),
            key: format!("observation.images.{}", c.name),
            topic: c.topic.clone(),
            resize,
            output,
            video,
        });
    }
    Ok(cameras)
}

/// `[state]`: its parts' stream indexes (pushed onto `streams`) and its dimension names.
fn compile_state(
    spec: &ConfigSpec,
    default_age: u64,
    streams: &mut Vec<StreamPlan>,
) -> Result<(Vec<usize>, Vec<String>), Invalid> {
    if spec.state.parts.is_empty() {
        return Err(invalid(
            "state.parts",
            "the state needs at least one part ([[state.parts]] with a topic and fields or joints)",
        ));
    }
    let mut state_parts = Vec::new();
    let mut state_names = Vec::new();
    for (i, p) in spec.state.parts.iter().enumerate() {
        let (plan, names) = compile_part(p, &format!("state.parts[{i}]"), spec, default_age)?;
        state_parts.push(streams.len());
        state_names.extend(names);
        streams.push(plan);
    }
    check_unique_names("state", &state_names, &spec.state.parts, "state.parts")?;
    Ok((state_parts, state_names))
}

/// `[action]`: derived from the state (its names from `state_names`), or from parts whose
/// streams are pushed onto `streams`; and its dimension names.
fn compile_action(
    spec: &ConfigSpec,
    default_age: u64,
    state_names: &[String],
    streams: &mut Vec<StreamPlan>,
) -> Result<(ActionPlan, Vec<String>), Invalid> {
    let a = &spec.action;
    let (action, action_names) = match (a.derive, a.parts.is_empty()) {
        (Some(_), false) => {
            return Err(invalid(
                "action.derive",
                "give either `derive` or `[[action.parts]]`, not both",
            ))
        }
        (None, true) => {
            return Err(invalid(
                "action",
                "no action: give `derive = \"next\"` or `\"delta\"`, or [[action.parts]] from a \
                 command topic",
            ))
        }
        (Some(d), true) => {
            let names = match &a.names {
                Some(n) => {
                    if n.len() != state_names.len() {
                        return Err(invalid(
                            "action.names",
                            format!(
                                "{} names for a derived action of {} dimensions (the state's)",
                                n.len(),
                                state_names.len()
                            ),
                        ));
                    }
                    n.clone()
                }
                None => match d {
                    Derive::Next => state_names.to_vec(),
                    Derive::Delta => state_names.iter().map(|n| format!("{n}.delta")).collect(),
                },
            };
            (ActionPlan::Derive(d), names)
        }
        (None, false) => {
            if a.names.is_some() {
                return Err(invalid(
                    "action.names",
                    "with [[action.parts]], name the dimensions in each part's `names`",
                ));
            }
            let mut idx = Vec::new();
            let mut names = Vec::new();
            for (i, p) in a.parts.iter().enumerate() {
                let (plan, n) = compile_part(p, &format!("action.parts[{i}]"), spec, default_age)?;
                idx.push(streams.len());
                names.extend(n);
                streams.push(plan);
            }
            (ActionPlan::Parts(idx), names)
        }
    };
    if matches!(action, ActionPlan::Derive(_)) {
        let mut seen = HashSet::new();
        if let Some(dup) = action_names.iter().find(|n| !seen.insert(*n)) {
            return Err(invalid(
                "action.names",
                format!("the name `{dup}` is used twice"),
            ));
        }
    } else {
        check_unique_names("action", &action_names, &a.parts, "action.parts")?;
    }
    Ok((action, action_names))
}

/// `[episodes]`: the marker keys only with a marker, the gap keys only with a gap; the gap in
/// ns.
fn compile_episodes(e: &EpisodesSpec) -> Result<Option<u64>, Invalid> {
    if let Some(m) = &e.marker {
        check_topic("episodes.marker", m)?;
    } else {
        if e.marker_when != MarkerWhen::Every {
            return Err(invalid(
                "episodes.marker_when",
                "only meaningful with `episodes.marker`",
            ));
        }
        if e.marker_field.is_some() {
            return Err(invalid(
                "episodes.marker_field",
                "only meaningful with `episodes.marker`",
            ));
        }
    }
    if let Some(f) = &e.marker_field {
        if e.marker_when != MarkerWhen::Change {
            return Err(invalid(
                "episodes.marker_field",
                "only meaningful with `marker_when = \"change\"`",
            ));
        }
        crate::select::check_path_syntax(f).map_err(|m| invalid("episodes.marker_field", m))?;
    }
    let max_gap_ns = match e.max_gap {
        Some(g) => Some(check_secs("episodes.max_gap", g, false)?),
        None => {
            if e.gap_topics.is_some() {
                return Err(invalid(
                    "episodes.gap_topics",
                    "only meaningful with `episodes.max_gap`",
                ));
            }
            None
        }
    };
    if let Some(topics) = &e.gap_topics {
        if topics.is_empty() {
            return Err(invalid(
                "episodes.gap_topics",
                "an empty list: omit the key to use every topic the config reads",
            ));
        }
        for (i, t) in topics.iter().enumerate() {
            check_topic(&format!("episodes.gap_topics[{i}]"), t)?;
        }
    }
    if e.min_frames == 0 {
        return Err(invalid("episodes.min_frames", "0: expected at least 1"));
    }
    Ok(max_gap_ns)
}

/// `[images]`: the batch size.
fn check_images(images: &ImagesSpec) -> Result<usize, Invalid> {
    if images.batch_frames == 0 || images.batch_frames > 4096 {
        return Err(invalid(
            "images.batch_frames",
            format!("{}: expected 1 to 4096", images.batch_frames),
        ));
    }
    Ok(images.batch_frames)
}
