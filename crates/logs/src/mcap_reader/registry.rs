//! Schema and channel records: what has been seen so far, and each channel with its schema
//! resolved (a channel naming a schema no record defines is damage).

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use crate::{Channel, LogError, SchemaText};

/// The schema and channel records seen so far; channels get their schema resolved here.
#[derive(Clone, Default)]
pub(super) struct Registry {
    pub(super) schemas: HashMap<u16, Arc<SchemaText>>,
    pub(super) channels: HashMap<u16, Arc<Channel>>,
}

impl Registry {
    pub(super) fn add_schema(&mut self, id: u16, name: String, encoding: String, data: &[u8]) {
        self.schemas.insert(
            id,
            Arc::new(SchemaText {
                name,
                encoding,
                text: String::from_utf8_lossy(data).into_owned(),
            }),
        );
    }

    pub(super) fn add_channel(
        &mut self,
        path: &Path,
        offset: u64,
        record: mcap::records::Channel,
    ) -> Result<(), LogError> {
        let schema = if record.schema_id == 0 {
            None
        } else {
            Some(
                self.schemas
                    .get(&record.schema_id)
                    .cloned()
                    .ok_or_else(|| LogError::McapStructure {
                        path: path.to_path_buf(),
                        offset,
                        message: format!(
                            "channel {} ({}) refers to schema {}, which no schema record defines",
                            record.id, record.topic, record.schema_id
                        ),
                    })?,
            )
        };
        let channel = Channel {
            id: u64::from(record.id),
            message_type: schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
            topic: record.topic,
            message_encoding: record.message_encoding,
            schema,
            metadata: record.metadata,
        };
        self.channels.insert(record.id, Arc::new(channel));
        Ok(())
    }
}
