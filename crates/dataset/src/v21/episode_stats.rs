//! One episode's stats as `meta/episodes_stats.jsonl` holds them (LeRobot 0.3.x's
//! `compute_episode_stats`): `min`, `max`, `mean`, `std`, `count` of every feature in
//! info.json order, computed from the episode's rows. The export writes them and `validate`
//! recomputes them with this same function.

use serde_json::{json, Value};

use super::meta::{FiveStats, Ordered};

use crate::error::{Error, Result};
use crate::reader::{Dataset, EpisodeData, EpisodeMeta, VideoFiles};
use crate::stats::{self, FeatureStats, ImageStats};

/// The five stats of every feature of `ep` in info.json order. Vectors and `timestamp` are
/// exact (float64 over the float32 values); the integer columns exact, `min`/`max` kept
/// integers as numpy keeps them; cameras over LeRobot's sample of frames (`sample_indices`,
/// downsampled as `auto_downsample_height_width`), per channel in `[0, 1]`, shaped
/// `(3, 1, 1)`, `count` the frames sampled. Features LeRobot skips (`string`) or that quovla
/// does not read (other dtypes) have no entry.
pub(crate) fn episode_stats(
    ds: &Dataset,
    ep: &EpisodeData,
    meta: &EpisodeMeta,
    videos: &mut VideoFiles,
) -> Result<Ordered<FiveStats>> {
    let n = ep.len();
    let mut out = Ordered(Vec::new());
    let bad = |message: String| Error::Episode {
        episode: ep.episode_index,
        message,
    };
    for (key, f) in ds.info().features.iter() {
        let entry = match (key, f.dtype.as_str()) {
            (_, "video") => {
                let loc = meta
                    .videos
                    .iter()
                    .find(|v| v.key == key)
                    .ok_or_else(|| bad(format!("{key}: no video location")))?;
                let picks = stats::sample_indices(n);
                let times: Vec<f64> = picks
                    .iter()
                    .map(|&i| loc.from_timestamp + f64::from(ep.timestamps[i]))
                    .collect();
                let file = videos.open(loc)?;
                let (w, h) = (file.track().width as usize, file.track().height as usize);
                let frames = file.frames_at(&times, quovla_video::DEFAULT_TOLERANCE_S)?;
                let mut s = ImageStats::default();
                for rgb in &frames {
                    s.add_frame(rgb, w, h);
                }
                image_json(&s)
            }
            (_, "image") => {
                let Some(cam) = ep.images(key) else {
                    continue;
                };
                let mut s = ImageStats::default();
                for i in stats::sample_indices(cam.frames.len()) {
                    let (rgb, w, h) =
                        stats::decode_rgb(&cam.frames[i]).map_err(|message| Error::Image {
                            episode: ep.episode_index,
                            camera: key.to_string(),
                            frame: i,
                            message,
                        })?;
                    s.add_frame(&rgb, w, h);
                }
                image_json(&s)
            }
            ("timestamp", _) => float_json(&ep.timestamps, 1).map_err(bad)?,
            ("frame_index", _) => Some(int_json(&ep.frame_index)),
            ("index", _) => Some(int_json(&ep.index)),
            ("task_index", _) => Some(int_json(&ep.task_index)),
            ("episode_index", _) => Some(int_json(&vec![ep.episode_index as i64; n])),
            (_, "float32" | "float64") => match ep.vector(key) {
                Some(v) => float_json(&v.values, v.dim).map_err(|e| bad(format!("{key}: {e}")))?,
                None => None,
            },
            _ => None,
        };
        if let Some(entry) = entry {
            out.0.push((key.to_string(), entry));
        }
    }
    Ok(out)
}

fn five(s: &FeatureStats, wrap: impl Fn(f64) -> Value) -> FiveStats {
    let list = |v: &[f64]| Value::Array(v.iter().map(|x| wrap(*x)).collect());
    FiveStats {
        min: list(&s.min),
        max: list(&s.max),
        mean: list(&s.mean),
        std: list(&s.std),
        count: json!([s.count]),
    }
}

fn number(x: f64) -> Value {
    serde_json::Number::from_f64(x)
        .map(Value::Number)
        .unwrap_or(Value::Null)
}

fn image_json(s: &ImageStats) -> Option<FiveStats> {
    s.finish().map(|s| five(&s, |x| json!([[number(x)]])))
}

fn float_json(values: &[f32], dim: usize) -> std::result::Result<Option<FiveStats>, String> {
    if values.is_empty() {
        return Ok(None);
    }
    Ok(Some(five(&stats::float_stats(values, dim)?, number)))
}

/// numpy's `min`/`max` (integers), `mean`, population `std` of an integer column.
fn int_json(values: &[i64]) -> FiveStats {
    let n = values.len().max(1) as f64;
    let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = values
        .iter()
        .map(|&v| (v as f64 - mean).powi(2))
        .sum::<f64>()
        / n;
    FiveStats {
        min: json!([values.iter().min().copied().unwrap_or(0)]),
        max: json!([values.iter().max().copied().unwrap_or(0)]),
        mean: json!([number(mean)]),
        std: json!([number(var.sqrt())]),
        count: json!([values.len()]),
    }
}
