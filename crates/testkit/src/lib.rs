//! The shared test scaffolding of the quovla workspace: what the integration tests (and a few
//! unit-test modules) would otherwise each carry a copy of.
//!
//! - [`prerequisite`]: the one rule for a test whose prerequisite is missing (the shared
//!   sample logs, the Python venv with numpy or pyarrow): under CI (the environment variable
//!   `CI` set, to any value) it fails, saying what is missing and how to get it; elsewhere it
//!   skips with a note. [`samples`], [`sample`] and [`venv_python`] are the probes built on it.
//! - [`TempDir`]: a fresh scratch folder, unique per process and call, removed on drop.
//! - [`schema`]: a checker for the subset of JSON Schema that `schemas/*.json` use.
//!
//! A dev-dependency only (`quovla-testkit = { path = "../testkit" }` under
//! `[dev-dependencies]`), never a normal dependency of a crate.

use std::fmt::Display;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};

pub mod schema;

/// The repository root (the workspace folder holding `Cargo.toml`, `schemas/`, `.venv`).
pub fn repo() -> PathBuf {
    let kit = Path::new(env!("CARGO_MANIFEST_DIR"));
    // <repo>/crates/testkit
    kit.ancestors().nth(2).unwrap_or(kit).to_path_buf()
}

/// Whether the tests run under CI: the environment variable `CI` is set (any value).
pub fn in_ci() -> bool {
    std::env::var_os("CI").is_some()
}

/// The rule for a missing prerequisite: `found` is passed through when it is `Some`. When it
/// is `None`, under CI ([`in_ci`]) this panics with "`what` is missing: `how`"; elsewhere it
/// prints that as a note on stderr and returns `None`, so the test returns early (skips).
///
/// ```no_run
/// # fn probe() -> Option<std::path::PathBuf> { None }
/// let Some(py) = quovla_testkit::prerequisite(".venv with pyarrow", "make venv", probe()) else {
///     return;
/// };
/// ```
#[track_caller]
pub fn prerequisite<T>(what: impl Display, how: impl Display, found: Option<T>) -> Option<T> {
    if found.is_some() {
        return found;
    }
    if in_ci() {
        panic!("CI is set and a test prerequisite is missing: {what} (get it: {how})");
    }
    eprintln!("note: skipping: {what} is missing (get it: {how}; under CI this fails)");
    None
}

/// The shared sample logs written by other tools (`../shared/samples` beside the repository,
/// with its `expected.json`), or `None` under the [`prerequisite`] rule.
#[track_caller]
pub fn samples() -> Option<PathBuf> {
    sample("")
}

/// `rel` inside the shared sample logs (a file or a folder, e.g. `"rosbag.js"`), or `None`
/// under the [`prerequisite`] rule when it (or the samples folder) is absent.
#[track_caller]
pub fn sample(rel: &str) -> Option<PathBuf> {
    let repo = repo();
    let dir = repo.parent().unwrap_or(&repo).join("shared/samples");
    let path = if rel.is_empty() {
        dir.clone()
    } else {
        dir.join(rel)
    };
    let present = dir.join("expected.json").is_file() && path.exists();
    prerequisite(
        format!("the shared sample logs at {}", path.display()),
        format!(
            "put the shared samples folder (its SOURCES.md lists each file's origin) at {}",
            dir.display()
        ),
        present.then_some(path),
    )
}

/// The repository venv's python (`<repo>/.venv/bin/python`, or `QUOVLA_TEST_PYTHON` where
/// that is set: `make rust-test` sets it to its `$(VENV)`) when it can import every module in
/// `modules` (e.g. `["pyarrow"]`), else `None` under the [`prerequisite`] rule.
#[track_caller]
pub fn venv_python(modules: &[&str]) -> Option<PathBuf> {
    let py = std::env::var_os("QUOVLA_TEST_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".venv/bin/python"));
    let imports = if modules.is_empty() {
        "pass".to_string()
    } else {
        format!("import {}", modules.join(", "))
    };
    let ok = Command::new(&py)
        .args(["-c", &imports])
        .output()
        .is_ok_and(|o| o.status.success());
    prerequisite(
        format!("{} able to `{imports}`", py.display()),
        "`make venv` (python3.11 -m venv .venv && .venv/bin/pip install -r tests/requirements.txt)",
        ok.then_some(py),
    )
}

/// A fresh empty folder under the system temp dir, unique per process and per call, removed
/// (with everything in it) on drop.
#[derive(Debug)]
pub struct TempDir(PathBuf);

impl TempDir {
    /// Creates `<temp>/quovla-<tag>-<pid>-<n>` (emptied first, should a stale one exist).
    pub fn new(tag: &str) -> TempDir {
        static N: AtomicUsize = AtomicUsize::new(0);
        let n = N.fetch_add(1, Ordering::Relaxed);
        let p = std::env::temp_dir().join(format!("quovla-{tag}-{}-{n}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p)
            .unwrap_or_else(|e| panic!("create temp dir {}: {e}", p.display()));
        TempDir(p)
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.0
    }

    /// `rel` inside the folder.
    pub fn join(&self, rel: impl AsRef<Path>) -> PathBuf {
        self.0.join(rel)
    }

    /// Writes `text` to `rel` inside the folder, creating parent folders; returns the path.
    pub fn write(&self, rel: impl AsRef<Path>, text: impl AsRef<[u8]>) -> PathBuf {
        let p = self.0.join(rel);
        if let Some(parent) = p.parent() {
            std::fs::create_dir_all(parent)
                .unwrap_or_else(|e| panic!("create {}: {e}", parent.display()));
        }
        std::fs::write(&p, text).unwrap_or_else(|e| panic!("write {}: {e}", p.display()));
        p
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temp_dirs_are_unique_and_removed_on_drop() {
        let a = TempDir::new("testkit");
        let b = TempDir::new("testkit");
        assert_ne!(a.path(), b.path());
        let f = a.write("x/y.txt", "hi");
        assert_eq!(std::fs::read_to_string(&f).ok().as_deref(), Some("hi"));
        let p = a.path().to_path_buf();
        drop(a);
        assert!(!p.exists());
        assert!(b.path().is_dir());
    }

    #[test]
    fn a_present_prerequisite_passes_through() {
        assert_eq!(prerequisite("x", "y", Some(3)), Some(3));
    }

    #[test]
    fn a_missing_prerequisite_skips_outside_ci_and_fails_under_it() {
        let missing = std::panic::catch_unwind(|| prerequisite::<()>("x", "y", None));
        if in_ci() {
            let e = missing.expect_err("fails under CI");
            let msg = e.downcast_ref::<String>().cloned().unwrap_or_default();
            assert!(msg.contains("x") && msg.contains("get it: y"), "{msg}");
        } else {
            assert_eq!(missing.ok(), Some(None));
        }
    }
}
