//! What the binary's integration tests share: running `quovla` and finding the repository.
// Each test module uses a part of it.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs the `quovla` binary built for these tests.
pub fn quovla(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_quovla"))
        .args(args)
        .output()
        .expect("run quovla")
}

/// The repository root (fixtures/ lives there).
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}
