//! ROS1 bags, read by `quovla-rosbag1`, mapped onto the common [`Channel`]/[`Message`] types.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use quovla_rosbag1::{Bag, Limits, OpenMode};

use crate::error::io_error;
use crate::{Channel, LogDetails, LogError, Message, MessageStream, OpenOptions, SchemaText};

/// An opened ROS1 bag. Each message stream re-opens the file, so streams are independent.
pub(crate) struct Ros1Log {
    path: PathBuf,
    limits: Limits,
    channels: HashMap<u32, Arc<Channel>>,
    details: LogDetails,
}

/// md5 of the empty string: the md5sum ROS1 gives a message type with no fields.
const EMPTY_TEXT_MD5: &str = "d41d8cd98f00b204e9800998ecf8427e";

fn to_channel(c: &quovla_rosbag1::Connection) -> Channel {
    let mut metadata = BTreeMap::new();
    if let Some(callerid) = &c.callerid {
        metadata.insert("callerid".to_string(), callerid.clone());
    }
    metadata.insert(
        "latching".to_string(),
        if c.latching { "1" } else { "0" }.to_string(),
    );
    metadata.insert("md5sum".to_string(), c.md5sum.clone());
    Channel {
        id: u64::from(c.id),
        topic: c.topic.clone(),
        message_type: c.message_type.clone(),
        message_encoding: "ros1".to_string(),
        // An empty definition is a real empty message only for a type whose md5sum is that
        // of the empty text (std_msgs/Empty); otherwise the bag simply lacks the definition.
        schema: (!c.message_definition.trim().is_empty() || c.md5sum == EMPTY_TEXT_MD5).then(
            || {
                Arc::new(SchemaText {
                    name: c.message_type.clone(),
                    encoding: "ros1msg".to_string(),
                    text: c.message_definition.clone(),
                })
            },
        ),
        metadata,
    }
}

impl Ros1Log {
    fn open_bag(&self) -> Result<Bag<std::io::BufReader<std::fs::File>>, LogError> {
        open_bag(&self.path, &self.limits)
    }

    pub(crate) fn open(path: &Path, options: &OpenOptions) -> Result<Self, LogError> {
        let limits = Limits {
            max_chunk_size: options.record_length_limit,
            ..Limits::default()
        };
        let mut bag = open_bag(path, &limits)?;
        let ros1_error = |source| LogError::Ros1 {
            path: path.to_path_buf(),
            cause: source,
        };
        // Chunk headers tell the compression; reading them is one small read per chunk.
        bag.load_chunk_headers().map_err(ros1_error)?;
        let channels = bag
            .connections()
            .iter()
            .map(|c| (c.id, Arc::new(to_channel(c))))
            .collect();
        let mut compression: BTreeMap<String, u64> = BTreeMap::new();
        for chunk in bag.chunks() {
            let name = chunk
                .compression
                .map_or_else(|| "unknown".to_string(), |c| c.to_string());
            *compression.entry(name).or_default() += 1;
        }
        let (indexed, index_problem) = match bag.open_mode() {
            OpenMode::Indexed => (true, None),
            OpenMode::NotIndexed => (false, None),
            OpenMode::IndexDamaged(e) => (false, Some(e.to_string())),
            other => (false, Some(other.to_string())),
        };
        let details = LogDetails {
            files: vec![path.to_path_buf()],
            compression,
            chunk_count: bag.chunks().len() as u64,
            indexed,
            index_problem,
            ..LogDetails::default()
        };
        Ok(Ros1Log {
            path: path.to_path_buf(),
            limits,
            channels,
            details,
        })
    }

    pub(crate) fn channels(&self) -> Vec<Arc<Channel>> {
        let mut channels: Vec<_> = self.channels.values().cloned().collect();
        channels.sort_by_key(|c| c.id);
        channels
    }

    pub(crate) fn details(&self) -> LogDetails {
        self.details.clone()
    }

    pub(crate) fn messages(
        &self,
        topics: Option<&HashSet<String>>,
    ) -> Result<MessageStream<'_>, LogError> {
        let bag = self.open_bag()?;
        let wanted: Option<HashSet<u32>> = topics.map(|topics| {
            self.channels
                .iter()
                .filter(|(_, c)| topics.contains(&c.topic))
                .map(|(id, _)| *id)
                .collect()
        });
        let path = self.path.clone();
        let channels = self.channels.clone();
        let stream =
            bag.into_messages(wanted).map(move |raw| {
                let raw = raw.map_err(|source| LogError::Ros1 {
                    path: path.clone(),
                    cause: source,
                })?;
                let channel = channels.get(&raw.connection).cloned().ok_or_else(|| {
                    LogError::UnknownChannel {
                        path: path.clone(),
                        channel: u64::from(raw.connection),
                        location: format!("time {} ns", raw.time_ns),
                    }
                })?;
                Ok(Message {
                    channel,
                    log_time_ns: raw.time_ns,
                    publish_time_ns: raw.time_ns,
                    data: raw.data,
                })
            });
        Ok(Box::new(stream))
    }
}

fn open_bag(
    path: &Path,
    limits: &Limits,
) -> Result<Bag<std::io::BufReader<std::fs::File>>, LogError> {
    let file = std::fs::File::open(path).map_err(io_error(path))?;
    Bag::open_with_limits(std::io::BufReader::new(file), limits.clone()).map_err(|source| {
        LogError::Ros1 {
            path: path.to_path_buf(),
            cause: source,
        }
    })
}
