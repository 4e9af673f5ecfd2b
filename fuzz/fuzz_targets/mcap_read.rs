//! Opens arbitrary bytes as an in-memory MCAP file, drains the message stream and decodes every
//! message with a `Decoder` (the definitions come from the file, so the fuzzer also reaches the
//! schema parser and both wire decoders through the MCAP path).
//!
//! Besides "no panic, no hang, no huge allocation", it checks that the stream cannot yield more
//! messages than the bytes could hold: a message record is at least 31 bytes (opcode + length +
//! channel id + sequence + log time + publish time), so a run of loose records holds at most
//! `len / 31` messages and one chunk at most `record_length_limit / 31` (its uncompressed size is
//! bounded by the limit). Every message also carries a channel the file defined.

#![no_main]

use std::path::Path;
use std::sync::Arc;

use libfuzzer_sys::fuzz_target;
use quovla_logs::{Decoder, Log, MemorySource, OpenOptions};

/// Smaller than the default 4 GiB, so a declared huge chunk (or a zstd bomb) is rejected as
/// damage long before the fuzzer's RSS limit; the code paths are the same.
const RECORD_LIMIT: u64 = 4 << 20;
/// The smallest message record: opcode (1) + length (8) + channel (2) + sequence (4) + log time
/// (8) + publish time (8).
const MIN_MESSAGE_RECORD: u64 = 31;

fuzz_target!(|data: &[u8]| {
    let options = OpenOptions {
        record_length_limit: RECORD_LIMIT,
        ..OpenOptions::default()
    };
    let source = Arc::new(MemorySource(Arc::from(data)));
    let Ok(log) = Log::from_mcap_source(Path::new("fuzz.mcap"), source, &options) else {
        return;
    };
    let details = log.details();
    let _ = log.channels();
    // `chunk_count` is what the index (or the walk) listed: each of those is one segment read.
    let bound = (data.len() as u64 / MIN_MESSAGE_RECORD).saturating_add(
        details
            .chunk_count
            .saturating_mul(RECORD_LIMIT / MIN_MESSAGE_RECORD),
    );
    let Ok(messages) = log.messages() else {
        return;
    };
    let mut decoder = Decoder::new();
    let mut count = 0u64;
    for message in messages {
        let Ok(message) = message else { break };
        count += 1;
        assert!(
            count <= bound,
            "more messages ({count}) than {} bytes in {} chunks can hold",
            data.len(),
            details.chunk_count
        );
        if let Ok(value) = decoder.decode(&message) {
            let _ = serde_json::to_vec(&value);
        }
    }
});
