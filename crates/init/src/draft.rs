//! From a [`Survey`] to the config's text: which topic plays which part, and a comment on
//! every choice.

use std::collections::BTreeSet;
use std::fmt::Write as _;

use crate::survey::{short_type, Sample, Survey, TopicInfo};
use crate::InitError;

/// How to draft.
#[derive(Debug, Clone)]
pub struct DraftOptions {
    /// Every camera's `resize` (`None`: keep the log's size).
    pub resize: Option<(u32, u32)>,
}

impl Default for DraftOptions {
    fn default() -> Self {
        DraftOptions {
            resize: Some((224, 224)),
        }
    }
}

/// A drafted config and what it chose.
#[derive(Debug, Clone)]
pub struct Draft {
    /// The TOML text, comments included.
    pub toml: String,
    /// Frames per second.
    pub fps: u32,
    /// Camera topics.
    pub cameras: Vec<String>,
    /// State dimensions.
    pub state_dims: usize,
    /// Action dimensions.
    pub action_dims: usize,
    /// Where the task comes from, in words.
    pub task: String,
}

/// The sync's default `max_age` (docs/convert.md), seconds.
const DEFAULT_MAX_AGE_S: f64 = 0.25;

/// Words in a topic name that mark a command (the action) rather than a measurement.
const COMMAND_WORDS: &[&str] = &[
    "command", "commands", "cmd", "action", "actions", "target", "targets", "goal", "teleop",
    "control", "setpoint", "desired", "leader",
];

/// Words in a topic name that mark a robot state when there is no `JointState`.
const STATE_WORDS: &[&str] = &[
    "pose", "state", "states", "odom", "odometry", "joint", "joints", "position", "ee", "follower",
];

/// Words in a string topic's name that mark the task prompt.
const TASK_WORDS: &[&str] = &["task", "instruction", "prompt", "language", "annotation"];

fn words(topic: &str) -> Vec<String> {
    topic
        .to_ascii_lowercase()
        .split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(str::to_string)
        .collect()
}

fn has_word(topic: &str, list: &[&str]) -> bool {
    words(topic).iter().any(|w| list.contains(&w.as_str()))
}

fn is_command(topic: &TopicInfo) -> bool {
    has_word(&topic.name, COMMAND_WORDS)
}

/// A TOML basic string.
fn quoted(text: &str) -> String {
    // JSON's escapes are TOML's, except that TOML also wants DEL escaped.
    serde_json::to_string(text)
        .unwrap_or_default()
        .replace('\u{7f}', "\\u007F")
}

fn quoted_list(items: &[String]) -> String {
    let inner: Vec<String> = items.iter().map(|s| quoted(s)).collect();
    format!("[{}]", inner.join(", "))
}

fn rate(topic: &TopicInfo) -> String {
    let hz = topic
        .rate_hz
        .map_or_else(|| "rate unknown".to_string(), |r| format!("{r:.2} Hz"));
    let gap = topic
        .max_gap_s
        .map_or_else(String::new, |g| format!(", largest gap {g:.3} s"));
    format!("{hz}, {} msgs{gap}", topic.count)
}

/// `max_age` for a stream, when the default is too short: one and a half periods of a slow
/// stream, or its largest gap (a bursty command topic). A frame whose stream is stale is
/// dropped, and dropped frames leave holes in an episode's timeline.
fn stream_max_age(topic: &TopicInfo) -> Option<(f64, String)> {
    let periods = topic
        .rate_hz
        .filter(|r| *r > 0.0)
        .map(|r| (1.5 / r, format!("1.5 periods of this {r:.2} Hz stream")));
    let gap = topic
        .max_gap_s
        .map(|g| (g * 1.05, format!("its largest gap is {g:.3} s")));
    let (wanted, why) = match (periods, gap) {
        (Some(p), Some(g)) => {
            if g.0 > p.0 {
                g
            } else {
                p
            }
        }
        (p, g) => p.or(g)?,
    };
    (wanted > DEFAULT_MAX_AGE_S).then(|| ((wanted * 20.0).ceil() / 20.0, why))
}

fn max_age_line(out: &mut String, topic: &TopicInfo) {
    if let Some((age, why)) = stream_max_age(topic) {
        let _ = writeln!(
            out,
            "max_age = {age:.2}    # {why}: with the default 0.25 s frames would be dropped as stale (lower it to drop them instead)"
        );
    }
}

/// A camera's feature name from its topic: the last word that is not an image word.
fn camera_name(topic: &str, taken: &BTreeSet<String>) -> String {
    const IMAGE_WORDS: &[&str] = &[
        "image",
        "images",
        "raw",
        "compressed",
        "color",
        "rect",
        "mono",
        "rgb",
        "jpeg",
        "png",
        "image_raw",
    ];
    let ws = words(topic);
    let meaningful: Vec<&String> = ws
        .iter()
        .filter(|w| !IMAGE_WORDS.contains(&w.as_str()))
        .collect();
    let mut name = meaningful
        .last()
        .map_or_else(|| "camera".to_string(), |w| w.to_string());
    if taken.contains(&name) {
        name = meaningful
            .iter()
            .map(|w| w.as_str())
            .collect::<Vec<_>>()
            .join("_");
    }
    let mut unique = name.clone();
    let mut n = 2;
    while taken.contains(&unique) || unique.is_empty() {
        unique = format!("{name}_{n}");
        n += 1;
    }
    unique
}

/// One state or action part, rendered.
struct Part {
    topic: String,
    /// The `[[…parts]]` body lines after `topic`.
    body: Vec<String>,
    /// The default dimension names (for the collision check).
    names: Vec<String>,
    /// Prefix for explicit names on a collision.
    slug: String,
    /// Fields (for explicit names), with array lengths.
    fields: Vec<(String, Option<usize>)>,
    /// Comment after the topic.
    comment: String,
    /// Extra lines (max_age).
    extra: String,
}

impl Part {
    fn joints(topic: &TopicInfo, names: &[String], field: &str) -> Part {
        let mut extra = String::new();
        max_age_line(&mut extra, topic);
        Part {
            topic: topic.name.clone(),
            body: vec![
                format!("joints = {}", quoted_list(names)),
                format!("field = {}", quoted(field)),
            ],
            names: names
                .iter()
                .map(|n| {
                    if field == "position" {
                        n.clone()
                    } else {
                        format!("{n}.{field}")
                    }
                })
                .collect(),
            slug: String::new(),
            fields: Vec::new(),
            comment: format!(
                "{}, {} joints by name (drivers may reorder them), {}",
                short_type(&topic.message_type),
                names.len(),
                rate(topic)
            ),
            extra,
        }
    }

    fn fields(topic: &TopicInfo, floats: &[(String, Option<usize>)], others: &[String]) -> Part {
        let mut extra = String::new();
        max_age_line(&mut extra, topic);
        if !others.is_empty() {
            let _ = writeln!(
                extra,
                "# left out (integer or bool: usually modes and flags): {}",
                others.join(", ")
            );
        }
        let fields: Vec<String> = floats
            .iter()
            .map(|(path, len)| match len {
                Some(n) => format!("{path}[0:{n}]"),
                None => path.clone(),
            })
            .collect();
        let names = floats
            .iter()
            .flat_map(|(path, len)| match len {
                Some(n) => (0..*n).map(|i| format!("{path}[{i}]")).collect::<Vec<_>>(),
                None => vec![path.clone()],
            })
            .collect();
        Part {
            topic: topic.name.clone(),
            body: vec![format!("fields = {}", quoted_list(&fields))],
            names,
            slug: words(&topic.name).join("_"),
            fields: floats.to_vec(),
            comment: format!("{}, {}", short_type(&topic.message_type), rate(topic)),
            extra,
        }
    }

    fn dims(&self) -> usize {
        self.names.len()
    }
}

/// Writes `[[{table}.parts]]` blocks; names are made explicit (`<topic>.<field>`) when two
/// parts would give the same default name.
fn render_parts(out: &mut String, table: &str, parts: &[Part]) {
    let mut seen = BTreeSet::new();
    let collide = parts
        .iter()
        .flat_map(|p| &p.names)
        .any(|n| !seen.insert(n.clone()));
    for p in parts {
        let _ = writeln!(out, "\n[[{table}.parts]]");
        let _ = writeln!(out, "topic = {}    # {}", quoted(&p.topic), p.comment);
        for line in &p.body {
            let _ = writeln!(out, "{line}");
        }
        if collide && !p.fields.is_empty() {
            let names: Vec<String> = p
                .fields
                .iter()
                .flat_map(|(path, len)| match len {
                    Some(n) => (0..*n)
                        .map(|i| format!("{}.{path}[{i}]", p.slug))
                        .collect::<Vec<_>>(),
                    None => vec![format!("{}.{path}", p.slug)],
                })
                .collect();
            let _ = writeln!(out, "names = {}", quoted_list(&names));
        }
        out.push_str(&p.extra);
    }
}

/// The part a topic can play as a vector (state or action), if any.
fn vector_part(topic: &TopicInfo) -> Option<Part> {
    match &topic.sample {
        Sample::Joints { names, lengths } if !names.is_empty() => {
            let field = ["position", "velocity", "effort"]
                .iter()
                .zip(lengths)
                .find(|(_, len)| **len == names.len())
                .map(|(f, _)| *f)?;
            Some(Part::joints(topic, names, field))
        }
        Sample::Numeric { floats, others } if !floats.is_empty() => {
            Some(Part::fields(topic, floats, others))
        }
        _ => None,
    }
}

/// Drafts the config for the surveyed logs.
pub fn draft(survey: &Survey, options: &DraftOptions) -> Result<Draft, InitError> {
    let all = survey.logs.len();
    let common: Vec<&TopicInfo> = survey.common().collect();
    let partial: Vec<&TopicInfo> = survey.topics.values().filter(|t| t.logs < all).collect();
    let is_image = |t: &TopicInfo| {
        matches!(
            short_type(&t.message_type).as_str(),
            "sensor_msgs/Image" | "sensor_msgs/CompressedImage"
        )
    };

    // Cameras.
    let mut cameras = String::new();
    let mut camera_topics = Vec::new();
    let mut camera_rates = Vec::new();
    let mut taken = BTreeSet::new();
    for t in common.iter().filter(|t| is_image(t)) {
        match &t.sample {
            Sample::Image {
                width,
                height,
                encoding,
                compressed,
            } => {
                let name = camera_name(&t.name, &taken);
                taken.insert(name.clone());
                let _ = writeln!(cameras, "\n[[cameras]]");
                let _ = writeln!(cameras, "name = {}", quoted(&name));
                let _ = writeln!(
                    cameras,
                    "topic = {}    # {} {encoding} {width}×{height}, {}",
                    quoted(&t.name),
                    short_type(&t.message_type),
                    rate(t)
                );
                match options.resize {
                    Some((w, h)) => {
                        let _ = writeln!(
                            cameras,
                            "resize = {{ width = {w}, height = {h} }}    # openpi's resize_with_pad (aspect kept, black bars); omit to keep {width}×{height}"
                        );
                    }
                    None => {
                        let _ = writeln!(cameras, "# resize = {{ width = 224, height = 224 }}    # the log's {width}×{height} is kept");
                    }
                }
                if *compressed && encoding.to_ascii_lowercase().contains("jpeg") {
                    let _ = writeln!(cameras, "format = \"jpeg\"    # JPEG in, JPEG out; \"png\" (lossless) or \"video\" (MP4, ~7× smaller) also work");
                    let _ = writeln!(cameras, "quality = 95");
                } else {
                    let _ = writeln!(cameras, "format = \"png\"    # lossless; \"jpeg\" or \"video\" (MP4, much smaller) also work");
                }
                max_age_line(&mut cameras, t);
                camera_topics.push(t.name.clone());
                if let Some(r) = t.rate_hz {
                    camera_rates.push(r);
                }
            }
            Sample::BadImage(why) | Sample::None(why) => {
                let _ = writeln!(
                    cameras,
                    "\n# {} ({}): left out, its first image does not decode: {why}",
                    t.name,
                    short_type(&t.message_type)
                );
            }
            _ => {}
        }
    }

    // State: joint states that are not commands; else pose-like numeric topics.
    let candidates: Vec<&TopicInfo> = common
        .iter()
        .copied()
        .filter(|t| !is_image(t) && !matches!(t.sample, Sample::Text(_)))
        .collect();
    let mut state_parts: Vec<Part> = Vec::new();
    let mut state_comments = String::new();
    let mut joint_names = BTreeSet::new();
    for t in candidates
        .iter()
        .filter(|t| !is_command(t) && matches!(t.sample, Sample::Joints { .. }))
    {
        let Some(part) = vector_part(t) else {
            let _ = writeln!(
                state_comments,
                "# {}: left out, its first message has no position, velocity or effort per joint name",
                t.name
            );
            continue;
        };
        if part.names.iter().any(|n| joint_names.contains(n)) {
            let _ = writeln!(
                state_comments,
                "# {}: left out, its joint names repeat an earlier topic's",
                t.name
            );
            continue;
        }
        joint_names.extend(part.names.iter().cloned());
        state_parts.push(part);
    }
    if state_parts.is_empty() {
        for t in candidates
            .iter()
            .filter(|t| !is_command(t) && has_word(&t.name, STATE_WORDS))
        {
            if let Some(part) = vector_part(t) {
                state_parts.push(part);
            }
        }
    }
    if state_parts.is_empty() {
        return Err(InitError::NothingToConvert(
            "no topic in every log looks like a robot state (sensor_msgs/JointState, or a \
             numeric topic named like pose, state, odom or joint)"
                .into(),
        ));
    }

    // Action: command-like topics; else the next frame's state.
    let action_parts: Vec<Part> = candidates
        .iter()
        .filter(|t| is_command(t))
        .filter_map(|t| vector_part(t))
        .collect();

    // Task.
    let task_topic = common
        .iter()
        .find(|t| matches!(t.sample, Sample::Text(_)) && has_word(&t.name, TASK_WORDS));
    let task_key = survey
        .metadata
        .keys()
        .find(|k| has_word(k, TASK_WORDS))
        .cloned();
    let mut task = String::from("\n[task]\n");
    let task_said = match (task_topic, &task_key) {
        (Some(t), _) => {
            let example = match &t.sample {
                Sample::Text(s) => s.clone(),
                _ => String::new(),
            };
            let _ = writeln!(
                task,
                "topic = {}    # {}, {}; first: {}",
                quoted(&t.name),
                short_type(&t.message_type),
                rate(t),
                quoted(&example)
            );
            format!("topic {}", t.name)
        }
        (None, Some(key)) => {
            let _ = writeln!(
                task,
                "metadata_key = {}    # in every log's metadata; first: {}",
                quoted(key),
                quoted(survey.metadata.get(key).map_or("", String::as_str))
            );
            format!("metadata key {key}")
        }
        (None, None) => {
            let _ = writeln!(
                task,
                "# No task topic (std_msgs/String named like task/instruction/prompt) or metadata key: replace this text with the instruction the robot follows."
            );
            let _ = writeln!(task, "text = \"do the task\"");
            "a placeholder text".to_string()
        }
    };

    // fps: the slowest camera (else the slowest sampled stream), whole frames per second.
    let (fps, fps_why) = match camera_rates.iter().copied().reduce(f64::min) {
        Some(r) => (
            (r.round() as u32).clamp(1, 60),
            format!("the slowest camera runs at {r:.2} Hz"),
        ),
        None => {
            let slowest = state_parts
                .iter()
                .chain(&action_parts)
                .filter_map(|p| survey.topics.get(&p.topic).and_then(|t| t.rate_hz))
                .reduce(f64::min);
            match slowest {
                Some(r) => (
                    (r.round() as u32).clamp(1, 30),
                    format!(
                        "no camera; the slowest state/action stream runs at {r:.2} Hz (at most 30)"
                    ),
                ),
                None => (10, "no rates known; LeRobot's LIBERO fps".to_string()),
            }
        }
    };

    let mut out = String::new();
    let _ = writeln!(
        out,
        "# quovla convert config drafted by `quovla init` from {all} log{}:",
        if all == 1 { "" } else { "s" }
    );
    for log in survey.logs.iter().take(5) {
        let _ = writeln!(out, "#   {}", log.display());
    }
    if all > 5 {
        let _ = writeln!(out, "#   … and {} more", all - 5);
    }
    let _ = writeln!(
        out,
        "# Review each choice (the comments say why it was made), then:\n#   quovla convert --config THIS.toml --output DATASET LOGS...\n# Reference: docs/convert.md; schema: schemas/convert.schema.json."
    );
    let _ = writeln!(out, "\nfps = {fps}    # {fps_why}");
    let _ = writeln!(out, "\n[sync]");
    let _ = writeln!(out, "time = \"log\"    # receive time; \"header\" uses the messages' stamps (check they share a clock)");
    let _ = writeln!(
        out,
        "max_age = {DEFAULT_MAX_AGE_S}    # a frame needs every stream's latest message to be at most this old (seconds)"
    );
    out.push_str(&task);
    if camera_topics.is_empty() {
        out.push_str(
            "\n# No camera: no sensor_msgs/Image or CompressedImage topic in every log.\n",
        );
    }
    out.push_str(&cameras);
    let _ = writeln!(
        out,
        "\n# observation.state: the parts concatenated in order."
    );
    out.push_str(&state_comments);
    render_parts(&mut out, "state", &state_parts);
    let action_dims = if action_parts.is_empty() {
        let _ = writeln!(
            out,
            "\n[action]\n# No command topic (a name with command, cmd, action, target, goal, teleop…) in every log:\n# the action is the next frame's state. \"delta\" (next minus this) is the other choice.\nderive = \"next\""
        );
        state_parts.iter().map(Part::dims).sum()
    } else {
        let _ = writeln!(
            out,
            "\n# action: the command topics, concatenated in order."
        );
        render_parts(&mut out, "action", &action_parts);
        action_parts.iter().map(Part::dims).sum()
    };
    let used: BTreeSet<&str> = state_parts
        .iter()
        .chain(&action_parts)
        .map(|p| p.topic.as_str())
        .chain(camera_topics.iter().map(String::as_str))
        .chain(task_topic.map(|t| t.name.as_str()))
        .collect();
    let unused: Vec<&&TopicInfo> = common
        .iter()
        .filter(|t| !used.contains(t.name.as_str()))
        .collect();
    if !unused.is_empty() || !partial.is_empty() {
        let _ = writeln!(out, "\n# Topics not used:");
        for t in unused {
            let _ = writeln!(
                out,
                "#   {}  {}  ({})",
                t.name,
                short_type(&t.message_type),
                rate(t)
            );
        }
        for t in &partial {
            let _ = writeln!(
                out,
                "#   {}  {}  (in {} of {all} logs: a configured topic must be in every log)",
                t.name,
                short_type(&t.message_type),
                t.logs
            );
        }
    }
    let state_dims = state_parts.iter().map(Part::dims).sum();
    // The draft must be a config quovla accepts; anything else is a bug here.
    quovla_episodes::ConvertConfig::from_toml_str(&out, "the drafted config")
        .map_err(|e| InitError::Invalid(e.to_string()))?;
    Ok(Draft {
        toml: out,
        fps,
        cameras: camera_topics,
        state_dims,
        action_dims,
        task: task_said,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn topic(name: &str, rate_hz: Option<f64>, max_gap_s: Option<f64>) -> TopicInfo {
        TopicInfo {
            name: name.into(),
            message_type: "std_msgs/msg/Float64".into(),
            logs: 1,
            count: 10,
            rate_hz,
            max_gap_s,
            sample: Sample::None(String::new()),
        }
    }

    #[test]
    fn camera_names_skip_image_words_and_stay_unique() {
        let mut taken = BTreeSet::new();
        let a = camera_name("/camera/wrist/image_raw/compressed", &taken);
        assert_eq!(a, "wrist");
        taken.insert(a);
        assert_eq!(camera_name("/left/wrist/image_raw", &taken), "left_wrist");
        assert_eq!(camera_name("/image_raw", &taken), "camera");
    }

    #[test]
    fn slow_and_bursty_streams_get_a_longer_max_age() {
        assert_eq!(stream_max_age(&topic("/a", Some(50.0), Some(0.03))), None);
        let (age, why) = stream_max_age(&topic("/a", Some(2.0), Some(0.6))).unwrap_or_default();
        assert!(
            (age - 0.75).abs() < 1e-9 && why.contains("periods"),
            "{age} {why}"
        );
        let (age, why) = stream_max_age(&topic("/a", Some(21.0), Some(0.976))).unwrap_or_default();
        assert!(
            (age - 1.05).abs() < 1e-9 && why.contains("gap"),
            "{age} {why}"
        );
    }

    #[test]
    fn strings_are_quoted_for_toml() {
        assert_eq!(quoted("a\"b\\c\n\u{7f}"), "\"a\\\"b\\\\c\\n\\u007F\"");
        assert!(is_command(&topic("/arm/cmd_vel", None, None)));
        assert!(is_command(&topic("/leader/joint_states", None, None)));
        assert!(!is_command(&topic("/joint_states", None, None)));
    }
}
