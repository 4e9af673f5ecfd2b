//! Crate tests, in one test binary (builds are scarce): definitions, hand-built payloads in
//! both encodings, real ROS definitions and recorded payloads, the sample logs, hostile
//! input, and an ignored throughput measurement.

mod bench;
mod decode_tests;
mod hostile;
mod parse_tests;
mod real;
mod samples;
mod util;
mod vectors;
