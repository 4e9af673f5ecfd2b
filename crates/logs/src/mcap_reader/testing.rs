//! Test helpers shared by the reader's unit tests: open in-memory MCAP bytes and drain the
//! message stream, and the minimized fuzz inputs more than one part is tested with.

#![allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test

use std::path::Path;
use std::sync::Arc;

use super::McapLog;
use crate::{LogError, MemorySource, OpenOptions};

/// Opens `bytes` as an in-memory MCAP and returns it with the error its message stream ends
/// with (if any) and the number of messages before it.
pub(super) fn open(bytes: &[u8]) -> (McapLog, u64, Option<LogError>) {
    let source = Arc::new(MemorySource(bytes.to_vec().into()));
    let log = McapLog::open(Path::new("mem.mcap"), source, &OpenOptions::default()).unwrap();
    let mut count = 0;
    let mut error = None;
    for message in log.messages(None).unwrap() {
        match message {
            Ok(_) => count += 1,
            Err(e) => error = Some(e),
        }
    }
    (log, count, error)
}

/// fuzz/ mcap_read, minimized: magic, an empty header record, then a channel record (at byte
/// 25) of 10 bytes whose topic declares 0xC000_0000 bytes; data end; magic. The mcap parser
/// reserved the declared 3 GiB before finding that only 2 bytes follow.
pub(super) const HUGE_TOPIC: &[u8] = b"\x89MCAP0\r\n\
    \x01\x08\0\0\0\0\0\0\0\0\0\0\0\0\0\0\0\
    \x04\x0a\0\0\0\0\0\0\0\x01\0\0\0\0\0\0\xc0/t\
    \x0f\x04\0\0\0\0\0\0\0\0\0\0\0\
    \x89MCAP0\r\n";
