//! Opens arbitrary bytes as a ROS1 bag and drains the message iterator.
//! Besides "no panic, no hang", it checks the reader's promises: messages
//! come out in time order and never outnumber what the index declares.

#![no_main]

use std::io::Cursor;

use libfuzzer_sys::fuzz_target;
use quovla_rosbag1::{Bag, Limits};

fuzz_target!(|data: &[u8]| {
    // Smaller chunk limits than the defaults, so a declared 4 GiB chunk
    // (or a bz2 bomb) cannot exhaust the fuzzer's memory limit; the code
    // paths are the same.
    let limits = Limits {
        max_chunk_size: 16 << 20,
        max_prealloc: 1 << 20,
        ..Limits::default()
    };
    let Ok(mut bag) = Bag::open_with_limits(Cursor::new(data), limits) else {
        return;
    };
    let declared = bag.message_count();
    let _ = (bag.start_ns(), bag.end_ns(), bag.connections().len());
    let mut yielded = 0u64;
    let mut last = 0u64;
    for message in bag.messages() {
        let Ok(message) = message else { break };
        assert!(message.time_ns >= last, "messages out of time order");
        last = message.time_ns;
        yielded += 1;
    }
    assert!(yielded <= declared, "more messages than the index declares");
    let _ = bag.load_chunk_headers();
});
