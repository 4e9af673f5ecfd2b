//! What the logs hold, merged over all of them: each topic's type, counts, rate and largest
//! gap (as `quovla inspect` reports them), and a sample taken from its first message.

use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;

use quovla_logs::{Decoder, OpenOptions, Value};

use crate::InitError;

/// Messages read per log while looking for each topic's first message; a topic that has none
/// by then is described without a sample.
const SAMPLE_SCAN_LIMIT: usize = 200_000;

/// Numeric arrays longer than this are not offered as state or action dimensions (images,
/// covariances, point clouds).
pub const MAX_ARRAY_DIMS: usize = 32;

/// One topic over every log that has it.
#[derive(Debug, Clone)]
pub struct TopicInfo {
    /// The topic.
    pub name: String,
    /// Its message type as the log spells it (`sensor_msgs/msg/Image`, `sensor_msgs/Image`).
    pub message_type: String,
    /// Logs that have it.
    pub logs: usize,
    /// Messages over all logs.
    pub count: u64,
    /// The lowest of the logs' mean rates (Hz), where a log has two messages or more.
    pub rate_hz: Option<f64>,
    /// The largest gap between two messages in any log, seconds.
    pub max_gap_s: Option<f64>,
    /// What its first message says.
    pub sample: Sample,
}

/// A topic's first message, as far as drafting needs it.
#[derive(Debug, Clone, PartialEq)]
pub enum Sample {
    /// No message was read (none in the first log's scan, or it did not decode).
    None(String),
    /// `sensor_msgs/Image` or `CompressedImage` that decodes.
    Image {
        /// Pixels.
        width: u32,
        /// Pixels.
        height: u32,
        /// `rgb8`, `bgr8`, … or the compressed format (`jpeg`, `png`).
        encoding: String,
        /// A `CompressedImage`.
        compressed: bool,
    },
    /// An image message whose first image does not decode.
    BadImage(String),
    /// `sensor_msgs/JointState`.
    Joints {
        /// `name`.
        names: Vec<String>,
        /// Lengths of `position`, `velocity`, `effort`.
        lengths: [usize; 3],
    },
    /// A string field `data` (a `std_msgs/String`).
    Text(String),
    /// Numeric fields: float leaves and float arrays (`path`, `Some(len)` for arrays), and the
    /// integer or bool leaves left out.
    Numeric {
        /// Float scalars (`None`) and arrays (`Some(len)`), in message order.
        floats: Vec<(String, Option<usize>)>,
        /// Integer and bool fields (paths), not offered by default.
        others: Vec<String>,
    },
}

/// Every log's topics, merged.
#[derive(Debug, Clone)]
pub struct Survey {
    /// The logs, as given.
    pub logs: Vec<PathBuf>,
    /// Topics by name.
    pub topics: BTreeMap<String, TopicInfo>,
    /// Metadata keys (MCAP metadata, ROS2 `custom_data`) present in every log, with the first
    /// log's value.
    pub metadata: BTreeMap<String, String>,
}

impl Survey {
    /// Topics present in every log.
    pub fn common(&self) -> impl Iterator<Item = &TopicInfo> {
        self.topics.values().filter(|t| t.logs == self.logs.len())
    }
}

/// Reads every log's summary and, from the first log that has each topic, its first message.
pub fn survey(logs: &[PathBuf], msg_path: &[PathBuf]) -> Result<Survey, InitError> {
    if logs.is_empty() {
        return Err(InitError::NoLogs);
    }
    let options = OpenOptions {
        msg_path: msg_path.to_vec(),
        ..Default::default()
    };
    let mut topics: BTreeMap<String, TopicInfo> = BTreeMap::new();
    let mut metadata: Option<BTreeMap<String, String>> = None;
    for path in logs {
        let log = quovla_logs::open_with(path, &options)?;
        let summary = quovla_logs::summarize(&log)?;
        if let Some(error) = &summary.error {
            return Err(InitError::Damaged {
                path: path.clone(),
                problem: error.clone(),
            });
        }
        let mut keys = BTreeMap::new();
        for record in &summary.details.metadata {
            for (k, v) in &record.entries {
                keys.entry(k.clone()).or_insert_with(|| v.clone());
            }
        }
        metadata = Some(match metadata {
            None => keys,
            Some(seen) => seen
                .into_iter()
                .filter(|(k, _)| keys.contains_key(k))
                .collect(),
        });
        let mut unsampled = HashSet::new();
        for t in &summary.topics {
            let gap = t.max_gap_ns.map(|g| g as f64 * 1e-9);
            let entry = topics.entry(t.name.clone()).or_insert_with(|| TopicInfo {
                name: t.name.clone(),
                message_type: t.message_type.clone(),
                logs: 0,
                count: 0,
                rate_hz: None,
                max_gap_s: None,
                sample: Sample::None("no message read".into()),
            });
            if short_type(&entry.message_type) != short_type(&t.message_type) {
                return Err(InitError::TypeDiffers {
                    path: path.clone(),
                    topic: t.name.clone(),
                    here: t.message_type.clone(),
                    before: entry.message_type.clone(),
                });
            }
            entry.logs += 1;
            entry.count += t.count;
            entry.rate_hz = min_opt(entry.rate_hz, t.frequency_hz);
            entry.max_gap_s = max_opt(entry.max_gap_s, gap);
            if matches!(entry.sample, Sample::None(_)) && t.count > 0 {
                unsampled.insert(t.name.clone());
            }
        }
        if !unsampled.is_empty() {
            for (topic, sample) in first_samples(&log, &unsampled, msg_path)? {
                if let Some(entry) = topics.get_mut(&topic) {
                    entry.sample = sample;
                }
            }
        }
    }
    Ok(Survey {
        logs: logs.to_vec(),
        topics,
        metadata: metadata.unwrap_or_default(),
    })
}

fn min_opt(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

fn max_opt(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, b) => a.or(b),
    }
}

/// The first message of each of `wanted` in `log`, as samples.
fn first_samples(
    log: &quovla_logs::Log,
    wanted: &HashSet<String>,
    msg_path: &[PathBuf],
) -> Result<Vec<(String, Sample)>, InitError> {
    let mut decoder = Decoder::with_msg_path(msg_path.to_vec());
    let mut found = Vec::new();
    let mut left = wanted.clone();
    let stream = log.messages_on(Some(wanted))?;
    for message in stream.take(SAMPLE_SCAN_LIMIT) {
        let message = message?;
        let topic = &message.channel.topic;
        if !left.remove(topic) {
            continue;
        }
        let sample = match decoder.decode(&message) {
            Ok(value) => sample_of(&message.channel.message_type, &value),
            Err(e) => Sample::None(format!("the first message does not decode: {e}")),
        };
        found.push((topic.clone(), sample));
        if left.is_empty() {
            break;
        }
    }
    Ok(found)
}

/// The short type name: `sensor_msgs/msg/Image` and `sensor_msgs/Image` both give
/// `sensor_msgs/Image`.
pub fn short_type(message_type: &str) -> String {
    message_type.replacen("/msg/", "/", 1)
}

fn sample_of(message_type: &str, value: &Value<'_>) -> Sample {
    match short_type(message_type).as_str() {
        "sensor_msgs/Image" | "sensor_msgs/CompressedImage" => image_sample(value),
        "sensor_msgs/JointState" => {
            let names = match value.field("name") {
                Some(Value::Array(items)) => items
                    .iter()
                    .filter_map(|v| match v {
                        Value::String(s) => Some(s.to_string()),
                        _ => None,
                    })
                    .collect(),
                _ => Vec::new(),
            };
            let len = |f: &str| value.field(f).map_or(0, array_len);
            Sample::Joints {
                names,
                lengths: [len("position"), len("velocity"), len("effort")],
            }
        }
        _ => match value.field("data") {
            Some(Value::String(s)) if value_field_count(value) == 1 => Sample::Text(s.to_string()),
            _ => {
                let (mut floats, mut others) = (Vec::new(), Vec::new());
                numeric_leaves(value, "", &mut floats, &mut others);
                Sample::Numeric { floats, others }
            }
        },
    }
}

fn value_field_count(value: &Value<'_>) -> usize {
    match value {
        Value::Message(m) => m.len(),
        _ => 0,
    }
}

fn array_len(value: &Value<'_>) -> usize {
    match value {
        Value::F64Array(v) => v.len(),
        Value::F32Array(v) => v.len(),
        Value::Array(v) => v.len(),
        _ => 0,
    }
}

fn image_sample(value: &Value<'_>) -> Sample {
    let u32_of = |name: &str| match value.field(name) {
        Some(Value::U32(v)) => Some(*v),
        _ => None,
    };
    let Some(Value::Bytes(data)) = value.field("data") else {
        return Sample::BadImage("no `data` bytes".into());
    };
    let size = u32_of("width").zip(u32_of("height"));
    let compressed = size.is_none();
    let text = match value.field(if compressed { "format" } else { "encoding" }) {
        Some(Value::String(s)) => s.to_string(),
        _ => String::new(),
    };
    let input = match size {
        Some((width, height)) => quovla_image::ImageInput::Raw {
            width,
            height,
            encoding: &text,
            step: u32_of("step").unwrap_or(0),
            big_endian: matches!(value.field("is_bigendian"), Some(Value::U8(1))),
            data,
        },
        None => quovla_image::ImageInput::Compressed {
            format: &text,
            data,
        },
    };
    match quovla_image::decode_rgb(&input) {
        Ok(rgb) => Sample::Image {
            width: rgb.width(),
            height: rgb.height(),
            encoding: text.clone(),
            compressed,
        },
        Err(e) => Sample::BadImage(e.to_string()),
    }
}

/// Float leaves (scalars and short arrays) of a message, skipping headers and stamps.
fn numeric_leaves(
    value: &Value<'_>,
    prefix: &str,
    floats: &mut Vec<(String, Option<usize>)>,
    others: &mut Vec<String>,
) {
    let Value::Message(message) = value else {
        return;
    };
    for (name, field) in message.fields() {
        if matches!(
            name,
            "header" | "stamp" | "seq" | "frame_id" | "child_frame_id"
        ) || name.contains("covariance")
        {
            continue;
        }
        let path = if prefix.is_empty() {
            name.to_string()
        } else {
            format!("{prefix}.{name}")
        };
        match field {
            Value::F32(_) | Value::F64(_) => floats.push((path, None)),
            Value::F32Array(v) if (1..=MAX_ARRAY_DIMS).contains(&v.len()) => {
                floats.push((path, Some(v.len())))
            }
            Value::F64Array(v) if (1..=MAX_ARRAY_DIMS).contains(&v.len()) => {
                floats.push((path, Some(v.len())))
            }
            Value::Bool(_)
            | Value::I8(_)
            | Value::U8(_)
            | Value::I16(_)
            | Value::U16(_)
            | Value::I32(_)
            | Value::U32(_)
            | Value::I64(_)
            | Value::U64(_) => others.push(path),
            Value::Message(_) => numeric_leaves(field, &path, floats, others),
            _ => {}
        }
    }
}
