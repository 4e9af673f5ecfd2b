//! The `quovla` binary's integration tests, one test binary: `cli` (exit codes, JSON
//! contracts, topic filters), `convert` (convert, merge, chunk end to end), `forward`, `init`
//! (drafted configs run as is), `report` and `train` (train, resume, sample, serve); `common`
//! runs the binary and finds the repository.

mod common;

mod cli;
mod convert;
mod forward;
mod init;
mod report;
mod train;
