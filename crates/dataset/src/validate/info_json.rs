//! The `info` checks of a frame dataset's `meta/info.json`: first as JSON (keys, types,
//! the features' shapes), before the typed parse can refuse it; then the parsed features.

use crate::layout::{self, Info};

use super::{At, Check, Findings};

/// info.json as JSON, before the typed parse: every key LeRobot needs, of the right type.
pub(super) fn check_info_json(v: &serde_json::Value, f: &mut Findings) {
    let Some(o) = v.as_object() else {
        f.error(
            Check::Info,
            At::DATASET,
            "info.json is not a JSON object".into(),
        );
        return;
    };
    let mut need = |key: &str, ok: &dyn Fn(&serde_json::Value) -> bool, what: &str| match o.get(key)
    {
        None => f.error(
            Check::Info,
            At::DATASET,
            format!("info.json has no {key:?}"),
        ),
        Some(x) if !ok(x) => f.error(
            Check::Info,
            At::DATASET,
            format!("info.json {key:?} is {x}, expected {what}"),
        ),
        Some(_) => {}
    };
    let uint = |x: &serde_json::Value| x.as_u64().is_some();
    need(
        "codebase_version",
        &|x| x.as_str().is_some_and(|s| s.starts_with("v3.")),
        "a \"v3.x\" string",
    );
    need(
        "fps",
        &|x| x.as_u64().is_some_and(|n| n >= 1),
        "an integer ≥ 1",
    );
    need("total_episodes", &uint, "an integer ≥ 0");
    need("total_frames", &uint, "an integer ≥ 0");
    need("total_tasks", &uint, "an integer ≥ 0");
    need("data_path", &|x| x.is_string(), "a string");
    need("features", &|x| x.is_object(), "an object");
    let opt = |key: &str, ok: &dyn Fn(&serde_json::Value) -> bool, what: &str, f: &mut Findings| {
        if let Some(x) = o.get(key) {
            if !ok(x) {
                f.error(
                    Check::Info,
                    At::DATASET,
                    format!("info.json {key:?} is {x}, expected {what}"),
                );
            }
        }
    };
    opt(
        "chunks_size",
        &|x| x.as_u64().is_some_and(|n| n >= 1),
        "an integer ≥ 1",
        f,
    );
    opt(
        "robot_type",
        &|x| x.is_null() || x.is_string(),
        "a string or null",
        f,
    );
    opt(
        "video_path",
        &|x| x.is_null() || x.is_string(),
        "a string or null",
        f,
    );
    opt(
        "splits",
        &|x| {
            x.as_object()
                .is_some_and(|m| m.values().all(|s| s.is_string()))
        },
        "an object of strings",
        f,
    );
    opt(
        "data_files_size_in_mb",
        &|x| x.as_f64().is_some_and(|n| n > 0.0),
        "a positive number",
        f,
    );
    if let Some(serde_json::Value::Object(features)) = o.get("features") {
        for (key, feat) in features {
            let bad = |m: String, f: &mut Findings| f.error(Check::Info, At::feature(key), m);
            let Some(fo) = feat.as_object() else {
                bad(format!("feature {key:?} is not an object"), f);
                continue;
            };
            if !fo.get("dtype").is_some_and(|d| d.is_string()) {
                bad(format!("feature {key:?} has no string \"dtype\""), f);
            }
            match fo.get("shape").and_then(|s| s.as_array()) {
                Some(s) if !s.is_empty() && s.iter().all(|d| d.as_u64().is_some()) => {}
                _ => bad(
                    format!("feature {key:?}: \"shape\" must be a non-empty list of integers"),
                    f,
                ),
            }
            if let Some(n) = fo.get("names") {
                if !(n.is_null() || n.is_array() || n.is_object()) {
                    bad(
                        format!("feature {key:?}: \"names\" must be null, a list or an object"),
                        f,
                    );
                }
            }
        }
    }
}

/// Feature-level checks of a parsed `info.json`.
pub(super) fn check_features(info: &Info, f: &mut Findings) {
    for (key, dtype) in [
        ("timestamp", "float32"),
        ("frame_index", "int64"),
        ("episode_index", "int64"),
        ("index", "int64"),
        ("task_index", "int64"),
    ] {
        match info.features.get(key) {
            None => f.error(
                Check::Info,
                At::feature(key),
                format!("info.json features lack {key:?} (LeRobot's default features)"),
            ),
            Some(x) if x.dtype != dtype && !(key == "timestamp" && x.dtype == "float64") => f
                .error(
                    Check::Info,
                    At::feature(key),
                    format!("{key} has dtype {:?}, expected {dtype:?}", x.dtype),
                ),
            Some(_) => {}
        }
    }
    for (key, feat) in info.features.iter() {
        if key.contains('/') {
            f.error(
                Check::Info,
                At::feature(key),
                format!("feature key {key:?} contains '/' (LeRobot refuses it)"),
            );
        }
        match feat.dtype.as_str() {
            "float32" | "float64"
                if feat.shape.len() == 1 && !layout::DEFAULT_FEATURE_KEYS.contains(&key) =>
            {
                if let Some(names) = feat.name_list() {
                    if names.len() as u64 != feat.shape[0] {
                        f.warn(
                            Check::Info,
                            At::feature(key),
                            format!("{} names for {} dimensions", names.len(), feat.shape[0]),
                        );
                    }
                }
            }
            "image" if feat.shape.len() != 3 => {
                f.error(
                    Check::Info,
                    At::feature(key),
                    format!(
                        "image shape {:?} is not [height, width, channels]",
                        feat.shape
                    ),
                );
            }
            "video" => {
                let codec = feat
                    .extra
                    .get("info")
                    .and_then(|i| i.get("video.codec"))
                    .and_then(|c| c.as_str());
                if feat.shape.len() != 3 {
                    f.error(
                        Check::Info,
                        At::feature(key),
                        format!(
                            "video shape {:?} is not [height, width, channels]",
                            feat.shape
                        ),
                    );
                }
                match codec {
                    Some(c) if quovla_video::VideoCodec::from_name(c).is_some() => {}
                    Some(c) => f.warn(
                        Check::Info,
                        At::feature(key),
                        format!("video codec {c:?}: quovla decodes av1 and h264"),
                    ),
                    None => {}
                }
            }
            _ => {}
        }
    }
    if let Some(s) = info.splits.get("train") {
        let want = format!("0:{}", info.total_episodes);
        if *s != want {
            f.warn(
                Check::Info,
                At::DATASET,
                format!("splits.train is {s:?}, expected {want:?}"),
            );
        }
    }
}
