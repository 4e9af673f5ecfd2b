//! quovla-rosbag1's integration tests, one test binary: `samples` (the real sample bags
//! against an independent reader) and `synthetic` (bags from a test-only writer, damaged
//! copies).

mod samples;
mod synthetic;
