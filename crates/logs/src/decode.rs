//! Decoding payloads from the definitions the log embeds (or from `.msg` files on a
//! `--msg-path` for bags that embed none), with one compiled schema per channel.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use quovla_rosmsg::{Dialect, MsgPath, Schema, Value, WireEncoding};

use crate::{Channel, LogError, Message};

/// A compiled schema, or why it could not be compiled (kept so the error repeats cheaply).
type Compiled = Result<Arc<Schema>, Arc<LogError>>;

/// Compiles each channel's definition once and decodes its messages.
#[derive(Default)]
pub struct Decoder {
    msg_path: Option<MsgPath>,
    /// By channel id (unique inside a log), checked against the type so that a decoder reused
    /// across logs cannot apply a stale schema.
    schemas: HashMap<u64, (String, Compiled)>,
    /// The last channel seen and its schema: consecutive messages mostly share a channel, and
    /// an `Arc` identity check is cheaper than hashing.
    last: Option<(Arc<Channel>, Arc<Schema>)>,
}

impl Decoder {
    /// A decoder that uses only the definitions embedded in the log.
    pub fn new() -> Self {
        Self::default()
    }

    /// A decoder that falls back to `.msg` files under `dirs` for types the log does not define.
    pub fn with_msg_path(dirs: Vec<PathBuf>) -> Self {
        Self {
            msg_path: (!dirs.is_empty()).then(|| MsgPath::new(dirs)),
            schemas: HashMap::new(),
            last: None,
        }
    }

    /// The compiled schema of `channel` (cached; a failure is cached and repeated too).
    pub fn schema(&mut self, channel: &Channel) -> Result<Arc<Schema>, LogError> {
        if let Some((_, cached)) = self
            .schemas
            .get(&channel.id)
            .filter(|(message_type, _)| *message_type == channel.message_type)
        {
            return cached.clone().map_err(|e| rewrap(&e));
        }
        let compiled = compile(channel, self.msg_path.as_ref())
            .map(Arc::new)
            .map_err(Arc::new);
        self.schemas
            .insert(channel.id, (channel.message_type.clone(), compiled.clone()));
        compiled.map_err(|e| rewrap(&e))
    }

    fn schema_of(&mut self, channel: &Arc<Channel>) -> Result<Arc<Schema>, LogError> {
        if let Some((last_channel, schema)) = &self.last {
            if Arc::ptr_eq(last_channel, channel) {
                return Ok(schema.clone());
            }
        }
        let schema = self.schema(channel)?;
        self.last = Some((channel.clone(), schema.clone()));
        Ok(schema)
    }

    /// Decodes `message` into a value tree borrowing from its payload.
    pub fn decode<'a>(&mut self, message: &'a Message) -> Result<Value<'a>, LogError> {
        let channel = &message.channel;
        let encoding =
            WireEncoding::from_message_encoding(&channel.message_encoding).map_err(|source| {
                LogError::Decode {
                    topic: channel.topic.clone(),
                    message_type: channel.message_type.clone(),
                    log_time_ns: message.log_time_ns,
                    cause: source,
                }
            })?;
        let schema = self.schema_of(channel)?;
        schema
            .decode(&message.data, encoding)
            .map_err(|source| LogError::Decode {
                topic: channel.topic.clone(),
                message_type: channel.message_type.clone(),
                log_time_ns: message.log_time_ns,
                cause: source,
            })
    }
}

/// Cached errors are shared; each caller gets its own copy of the message.
fn rewrap(e: &Arc<LogError>) -> LogError {
    match e.as_ref() {
        LogError::Definition {
            topic,
            message_type,
            cause: source,
        } => LogError::Definition {
            topic: topic.clone(),
            message_type: message_type.clone(),
            cause: source.clone(),
        },
        LogError::MissingDefinition {
            topic,
            message_type,
        } => LogError::MissingDefinition {
            topic: topic.clone(),
            message_type: message_type.clone(),
        },
        other => LogError::Bag {
            path: PathBuf::new(),
            message: other.to_string(),
        },
    }
}

fn compile(channel: &Channel, msg_path: Option<&MsgPath>) -> Result<Schema, LogError> {
    let definition_error = |source| LogError::Definition {
        topic: channel.topic.clone(),
        message_type: channel.message_type.clone(),
        cause: Arc::new(source),
    };
    let dialect_of_wire = if channel.message_encoding == "ros1" {
        Dialect::Ros1
    } else {
        Dialect::Ros2
    };
    match &channel.schema {
        Some(schema) if !schema.encoding.is_empty() => {
            let dialect = Dialect::from_encoding(&schema.encoding).map_err(definition_error)?;
            match msg_path {
                // Definitions in the log come first; the msg path fills in what they lack.
                Some(path) => {
                    Schema::parse_with(&channel.message_type, &schema.text, dialect, &|t| {
                        path.lookup(t)
                    })
                }
                None => Schema::parse(&channel.message_type, &schema.text, dialect),
            }
            .map_err(definition_error)
        }
        _ => match msg_path {
            Some(path) => Schema::parse_with(&channel.message_type, "", dialect_of_wire, &|t| {
                path.lookup(t)
            })
            .map_err(definition_error),
            None => Err(LogError::MissingDefinition {
                topic: channel.topic.clone(),
                message_type: channel.message_type.clone(),
            }),
        },
    }
}
