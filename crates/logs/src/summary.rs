//! What `inspect` reports: per-topic counts, first and last log times and rates, computed by
//! reading every message (exact, never taken on trust from an index).

use std::collections::BTreeMap;
use std::sync::Arc;

use crate::{Channel, Log, LogDetails, LogError, LogFormat};

/// One topic of a log.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicSummary {
    /// Topic name.
    pub name: String,
    /// Message type as the log names it.
    pub message_type: String,
    /// Payload encoding (`cdr`, `ros1`, …).
    pub encoding: String,
    /// Messages read.
    pub count: u64,
    /// First log time, ns.
    pub first_ns: Option<u64>,
    /// Last log time, ns.
    pub last_ns: Option<u64>,
    /// Mean rate over the topic's span: (count − 1) / (last − first).
    pub frequency_hz: Option<f64>,
    /// Payload bytes read.
    pub bytes: u64,
    /// Largest gap between consecutive messages, ns.
    pub max_gap_ns: Option<u64>,
    /// Whether any channel of the topic is latched.
    pub latched: bool,
    /// Number of channels (ROS1 connections) publishing on it.
    pub channel_count: usize,
}

/// Everything `inspect` prints.
#[derive(Debug, Clone)]
pub struct LogSummary {
    /// The format.
    pub format: LogFormat,
    /// First log time of any message.
    pub start_ns: Option<u64>,
    /// Last log time of any message.
    pub end_ns: Option<u64>,
    /// Messages read.
    pub message_count: u64,
    /// Topics, by name.
    pub topics: Vec<TopicSummary>,
    /// Format facts.
    pub details: LogDetails,
    /// Damage met after `message_count` messages had been read; the counts cover only those.
    pub error: Option<String>,
}

#[derive(Default)]
struct Acc {
    channel_ids: Vec<u64>,
    channel: Option<Arc<Channel>>,
    count: u64,
    first: Option<u64>,
    last: Option<u64>,
    bytes: u64,
    max_gap: Option<u64>,
    latched: bool,
}

/// Reads every message of `log` (without decoding) and summarizes it. Damage does not discard
/// what was read: the summary carries the error and the counts up to it.
pub fn summarize(log: &Log) -> Result<LogSummary, LogError> {
    let mut topics: BTreeMap<String, Acc> = BTreeMap::new();
    let note = |channel: &Arc<Channel>, topics: &mut BTreeMap<String, Acc>| {
        let acc = topics.entry(channel.topic.clone()).or_default();
        if !acc.channel_ids.contains(&channel.id) {
            acc.channel_ids.push(channel.id);
            acc.latched |= channel.is_latched();
        }
        if acc.channel.is_none() {
            acc.channel = Some(channel.clone());
        }
    };
    for channel in log.channels() {
        note(&channel, &mut topics);
    }
    let mut message_count = 0u64;
    let mut start = None::<u64>;
    let mut end = None::<u64>;
    let mut error = None;
    for message in log.messages()? {
        let message = match message {
            Ok(m) => m,
            Err(e) => {
                error = Some(e.to_string());
                break;
            }
        };
        note(&message.channel, &mut topics);
        let t = message.log_time_ns;
        let Some(acc) = topics.get_mut(&message.channel.topic) else {
            continue;
        };
        if let Some(last) = acc.last {
            let gap = t.saturating_sub(last);
            acc.max_gap = Some(acc.max_gap.map_or(gap, |g| g.max(gap)));
        }
        acc.count += 1;
        acc.first = Some(acc.first.map_or(t, |f| f.min(t)));
        acc.last = Some(acc.last.map_or(t, |l| l.max(t)));
        acc.bytes += message.data.len() as u64;
        message_count += 1;
        start = Some(start.map_or(t, |s| s.min(t)));
        end = Some(end.map_or(t, |e| e.max(t)));
    }
    let topics = topics
        .into_iter()
        .map(|(name, acc)| {
            let channel = acc.channel.as_deref();
            let frequency_hz = match (acc.first, acc.last) {
                (Some(first), Some(last)) if acc.count > 1 && last > first => {
                    Some((acc.count - 1) as f64 / ((last - first) as f64 * 1e-9))
                }
                _ => None,
            };
            TopicSummary {
                name,
                message_type: channel.map(|c| c.message_type.clone()).unwrap_or_default(),
                encoding: channel
                    .map(|c| c.message_encoding.clone())
                    .unwrap_or_default(),
                count: acc.count,
                first_ns: acc.first,
                last_ns: acc.last,
                frequency_hz,
                bytes: acc.bytes,
                max_gap_ns: acc.max_gap,
                latched: acc.latched,
                channel_count: acc.channel_ids.len(),
            }
        })
        .collect();
    Ok(LogSummary {
        format: log.format(),
        start_ns: start,
        end_ns: end,
        message_count,
        topics,
        details: log.details(),
        error,
    })
}
