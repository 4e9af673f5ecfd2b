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

/// The fixtures converted with fixtures/convert.toml into `root/<frames>` (as `make convert`
/// does) and chunked into `root/<chunks>` (as `make chunk` does).
pub fn fixtures_chunked(root: &Path, frames: &str, chunks: &str) -> (PathBuf, PathBuf) {
    let (frames, chunks) = (root.join(frames), root.join(chunks));
    let fixtures = repo().join("fixtures");
    let show = |p: &Path| p.display().to_string();
    for args in [
        vec![
            "convert".to_string(),
            "--config".into(),
            show(&fixtures.join("convert.toml")),
            "--output".into(),
            show(&frames),
            "--quiet".into(),
            show(&fixtures),
        ],
        vec![
            "chunk".into(),
            show(&frames),
            "--output".into(),
            show(&chunks),
        ],
    ] {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let out = quovla(&args);
        assert!(
            out.status.success(),
            "quovla {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    (frames, chunks)
}
