//! `quovla cat`: every message of a log, decoded, in log-time order.

use std::collections::HashSet;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use serde::Serialize;

use crate::timefmt;

#[derive(Serialize)]
struct Line<'a, M: Serialize> {
    topic: &'a str,
    #[serde(rename = "type")]
    message_type: &'a str,
    log_time_ns: u64,
    message: M,
}

/// A payload we cannot decode as ROS (an unknown encoding) is shown as its bytes.
#[derive(Serialize)]
struct RawBytes {
    base64: String,
}

/// Byte arrays longer than this are summarized in the human output (images are megabytes).
const HUMAN_BYTES_SHOWN: usize = 64;

pub fn run(
    path: &Path,
    topics: &[String],
    json: bool,
    msg_path: &[PathBuf],
) -> anyhow::Result<ExitCode> {
    let options = quovla_logs::OpenOptions {
        msg_path: msg_path.to_vec(),
        ..Default::default()
    };
    let log = quovla_logs::open_with(path, &options)?;
    let wanted: Option<HashSet<String>> =
        (!topics.is_empty()).then(|| topics.iter().cloned().collect());
    if let Some(wanted) = &wanted {
        let known: HashSet<String> = log.channels().iter().map(|c| c.topic.clone()).collect();
        // MCAP files may define channels inside chunks, so only warn.
        for topic in wanted.difference(&known) {
            eprintln!(
                "warning: {}: no topic {topic} is declared in the log",
                path.display()
            );
        }
    }
    let mut decoder = quovla_logs::Decoder::with_msg_path(msg_path.to_vec());
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::with_capacity(1 << 16, stdout.lock());
    for message in log.messages_on(wanted.as_ref())? {
        let message = message?;
        let channel = &message.channel;
        let line_head = |out: &mut dyn Write| -> std::io::Result<()> {
            write!(
                out,
                "{} {} [{}] ",
                timefmt::seconds(message.log_time_ns),
                channel.topic,
                channel.message_type
            )
        };
        match channel.message_encoding.as_str() {
            "ros1" | "cdr" => {
                let value = decoder.decode(&message)?;
                if json {
                    write_line(&mut out, &message, &value)?;
                } else {
                    let mut tree = serde_json::to_value(&value).context("converting to JSON")?;
                    summarize_bytes(&mut tree);
                    line_head(&mut out)?;
                    serde_json::to_writer(&mut out, &tree)?;
                    writeln!(out)?;
                }
            }
            "json" => {
                let tree: serde_json::Value =
                    serde_json::from_slice(&message.data).with_context(|| {
                        format!(
                            "topic {}: message at {} ns is not valid JSON",
                            channel.topic, message.log_time_ns
                        )
                    })?;
                if json {
                    write_line(&mut out, &message, &tree)?;
                } else {
                    line_head(&mut out)?;
                    serde_json::to_writer(&mut out, &tree)?;
                    writeln!(out)?;
                }
            }
            other => {
                if json {
                    use base64::Engine;
                    let raw = RawBytes {
                        base64: base64::engine::general_purpose::STANDARD.encode(&message.data),
                    };
                    write_line(&mut out, &message, &raw)?;
                } else {
                    line_head(&mut out)?;
                    writeln!(
                        out,
                        "<{} bytes of {other:?}-encoded data>",
                        message.data.len()
                    )?;
                }
            }
        }
    }
    out.flush()?;
    Ok(ExitCode::SUCCESS)
}

fn write_line(
    out: &mut impl Write,
    message: &quovla_logs::Message,
    body: &impl Serialize,
) -> anyhow::Result<()> {
    let line = Line {
        topic: &message.channel.topic,
        message_type: &message.channel.message_type,
        log_time_ns: message.log_time_ns,
        message: body,
    };
    serde_json::to_writer(&mut *out, &line)?;
    out.write_all(b"\n")?;
    Ok(())
}

/// Replaces long `{"base64": …}` byte arrays by a note of their size.
fn summarize_bytes(value: &mut serde_json::Value) {
    match value {
        serde_json::Value::Object(map) => {
            if map.len() == 1 {
                if let Some(serde_json::Value::String(b64)) = map.get("base64") {
                    if b64.len() > HUMAN_BYTES_SHOWN {
                        *value =
                            serde_json::Value::String(format!("<{} bytes>", b64.len() / 4 * 3));
                        return;
                    }
                }
            }
            map.values_mut().for_each(summarize_bytes);
        }
        serde_json::Value::Array(items) => items.iter_mut().for_each(summarize_bytes),
        _ => {}
    }
}
