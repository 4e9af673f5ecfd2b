//! Build beside, sync, rename into place.
//!
//! Every output quovla writes (a frame or chunk dataset, a stats file, a checkpoint, a
//! tensor file) is built under a temporary name beside its target, on the same filesystem,
//! every file synced, and then renamed into place. A reader sees the old output or the new
//! one, never a half-written one; a failure or a panic removes the temporary; a killed
//! process leaves at most a `.<name>.tmp-<pid>[-<n>]` entry beside the target, which is safe
//! to delete.
//!
//! - [`StagedDir`]: a folder built beside its target and published with one rename (an
//!   existing target is moved aside first and deleted after, put back if the rename fails).
//! - [`replace_file`]: one file written beside its target and renamed over it.
//! - [`write_synced`], [`sync_file`], [`sync_dir`]: the durability steps in between.
//! - [`clean_stale`], [`clean_stale_in`]: the next run's clean-up after a killed one.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Why an output could not be staged or published.
#[derive(Debug, thiserror::Error)]
pub enum AtomicError {
    /// The target exists and replacing it was not allowed; it is left untouched.
    #[error("{}: already exists", .0.display())]
    TargetExists(PathBuf),
    /// The target path has no file name (`/`, `..`).
    #[error("{}: target has no file name", .0.display())]
    NoFileName(PathBuf),
    /// A file-system operation failed on `path`.
    #[error("{}", path.display())]
    Io {
        /// The file or folder the operation was on.
        path: PathBuf,
        /// What the operating system said.
        #[source]
        source: std::io::Error,
    },
}

impl AtomicError {
    fn io(path: &Path, source: std::io::Error) -> AtomicError {
        AtomicError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}

/// Numbers the temporaries of one process, so two outputs with the same name (in tests,
/// threads) never share one.
static STAGING_SEQ: AtomicU64 = AtomicU64::new(0);

/// The folder `target` lives in (`.` for a bare name).
fn parent_of(target: &Path) -> PathBuf {
    match target.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

fn file_name_of(target: &Path) -> Result<String, AtomicError> {
    target
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .ok_or_else(|| AtomicError::NoFileName(target.to_path_buf()))
}

/// A folder being built beside its target; [`publish`](Self::publish) renames it into place,
/// dropping it unpublished removes it.
#[derive(Debug)]
pub struct StagedDir {
    target: PathBuf,
    tmp: PathBuf,
    published: bool,
}

impl StagedDir {
    /// Creates `.<name>.tmp-<pid>` (or `…-<n>` if taken) beside `target`, creating the parent
    /// folders. Fails with [`AtomicError::TargetExists`] if `target` exists and `overwrite`
    /// is off (checked again at [`publish`](Self::publish)).
    pub fn create(target: &Path, overwrite: bool) -> Result<StagedDir, AtomicError> {
        let name = file_name_of(target)?;
        if target.symlink_metadata().is_ok() && !overwrite {
            return Err(AtomicError::TargetExists(target.to_path_buf()));
        }
        let parent = parent_of(target);
        std::fs::create_dir_all(&parent).map_err(|e| AtomicError::io(&parent, e))?;
        let pid = std::process::id();
        loop {
            let seq = STAGING_SEQ.fetch_add(1, Ordering::Relaxed);
            let tmp_name = if seq == 0 {
                format!(".{name}.tmp-{pid}")
            } else {
                format!(".{name}.tmp-{pid}-{seq}")
            };
            let tmp = parent.join(tmp_name);
            match std::fs::create_dir(&tmp) {
                Ok(()) => {
                    return Ok(StagedDir {
                        target: target.to_path_buf(),
                        tmp,
                        published: false,
                    })
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
                Err(e) => return Err(AtomicError::io(&tmp, e)),
            }
        }
    }

    /// The temporary folder to build in.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Where the folder will appear.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Syncs the folder and renames it to the target. An existing target is refused unless
    /// `overwrite`; with it, the old target is renamed aside, the new one renamed into place
    /// (the old one put back if that fails), then the old one deleted: at every moment the
    /// target is the old or the new complete output (or, between the two renames, absent with
    /// the old one beside it).
    pub fn publish(mut self, overwrite: bool) -> Result<PathBuf, AtomicError> {
        sync_dir(&self.tmp);
        if self.target.symlink_metadata().is_err() {
            std::fs::rename(&self.tmp, &self.target)
                .map_err(|e| AtomicError::io(&self.target, e))?;
            self.published = true;
            sync_dir(&parent_of(&self.target));
            return Ok(self.target.clone());
        }
        if !overwrite {
            return Err(AtomicError::TargetExists(self.target.clone()));
        }
        let mut aside = self.tmp.clone().into_os_string();
        aside.push(".old");
        let aside = PathBuf::from(aside);
        std::fs::rename(&self.target, &aside).map_err(|e| AtomicError::io(&self.target, e))?;
        if let Err(e) = std::fs::rename(&self.tmp, &self.target) {
            // Put the old output back rather than leave the target missing.
            let _ = std::fs::rename(&aside, &self.target);
            return Err(AtomicError::io(&self.target, e));
        }
        self.published = true;
        let removed = if aside.is_dir() {
            std::fs::remove_dir_all(&aside)
        } else {
            std::fs::remove_file(&aside)
        };
        removed.map_err(|e| AtomicError::io(&aside, e))?;
        sync_dir(&parent_of(&self.target));
        Ok(self.target.clone())
    }
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        if !self.published {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

/// Replaces the file at `path`: `write` fills a temporary file beside it, which is synced and
/// renamed over `path`. On any failure the temporary is removed and `path` is untouched.
pub fn replace_file(
    path: &Path,
    write: impl FnOnce(&Path) -> std::io::Result<()>,
) -> Result<(), AtomicError> {
    let dir = parent_of(path);
    let name = file_name_of(path)?;
    let pid = std::process::id();
    let seq = STAGING_SEQ.fetch_add(1, Ordering::Relaxed);
    let tmp = dir.join(format!(".{name}.tmp-{pid}-{seq}"));
    if let Err(e) = write(&tmp).and_then(|()| File::open(&tmp)?.sync_all()) {
        let _ = std::fs::remove_file(&tmp);
        return Err(AtomicError::io(&tmp, e));
    }
    if let Err(e) = std::fs::rename(&tmp, path) {
        let _ = std::fs::remove_file(&tmp);
        return Err(AtomicError::io(path, e));
    }
    sync_dir(&dir);
    Ok(())
}

/// [`replace_file`] with the new contents in memory.
pub fn replace_file_bytes(path: &Path, bytes: &[u8]) -> Result<(), AtomicError> {
    replace_file(path, |tmp| std::fs::write(tmp, bytes))
}

/// Writes `bytes` to a new file at `path` (creating its folders) and syncs it; for files
/// inside a [`StagedDir`].
pub fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), AtomicError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| AtomicError::io(dir, e))?;
    }
    let mut f = File::create(path).map_err(|e| AtomicError::io(path, e))?;
    f.write_all(bytes).map_err(|e| AtomicError::io(path, e))?;
    f.sync_all().map_err(|e| AtomicError::io(path, e))
}

/// Syncs a file something else wrote (a Parquet or safetensors writer).
pub fn sync_file(path: &Path) -> Result<(), AtomicError> {
    File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| AtomicError::io(path, e))
}

/// Best effort: makes a folder's entries durable (not every filesystem lets a folder be
/// synced).
pub fn sync_dir(dir: &Path) {
    if let Ok(f) = File::open(dir) {
        let _ = f.sync_all();
    }
}

/// What [`clean_stale`] did with an entry a killed process left beside a target.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StaleTemp {
    /// A temporary of a process that is gone, deleted.
    Removed {
        /// The deleted entry.
        path: PathBuf,
        /// The process that made it.
        pid: u32,
    },
    /// The previous output, moved aside by a process killed between [`StagedDir::publish`]'s
    /// two renames, put back at its (missing) target.
    Restored {
        /// Where it was.
        from: PathBuf,
        /// Where it is again.
        target: PathBuf,
        /// The process that moved it.
        pid: u32,
    },
}

impl std::fmt::Display for StaleTemp {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StaleTemp::Removed { path, pid } => write!(
                f,
                "removed {}, left by process {pid}, which is gone",
                path.display()
            ),
            StaleTemp::Restored { from, target, pid } => write!(
                f,
                "put {} back at {} (process {pid} was killed while replacing it)",
                from.display(),
                target.display()
            ),
        }
    }
}

/// A temporary's name taken apart: `.<target>.tmp-<pid>[-<n>][.old]`.
struct TempName<'a> {
    target: &'a str,
    pid: u32,
    moved_aside: bool,
}

fn parse_temp_name(name: &str) -> Option<TempName<'_>> {
    let rest = name.strip_prefix('.')?;
    let at = rest.rfind(".tmp-")?;
    let (target, tail) = (&rest[..at], &rest[at + ".tmp-".len()..]);
    let (tail, moved_aside) = match tail.strip_suffix(".old") {
        Some(t) => (t, true),
        None => (tail, false),
    };
    let (pid, seq) = match tail.split_once('-') {
        Some((pid, seq)) => (pid, Some(seq)),
        None => (tail, None),
    };
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if target.is_empty() || !digits(pid) || !seq.is_none_or(digits) {
        return None;
    }
    Some(TempName {
        target,
        pid: pid.parse().ok()?,
        moved_aside,
    })
}

/// Whether process `pid` may still be running. Only Linux is asked (`/proc`); elsewhere every
/// process counts as running, so nothing is ever deleted there.
fn process_may_run(pid: u32) -> bool {
    if pid == std::process::id() {
        return true;
    }
    if cfg!(target_os = "linux") {
        Path::new("/proc").join(pid.to_string()).exists()
    } else {
        true
    }
}

/// Cleans up what killed processes left beside `target`: each `.<name>.tmp-<pid>[-<n>]` entry
/// whose process is gone is deleted, and an old output moved aside (`….old`) is put back when
/// the target is missing (deleted when it is not). Returns what was done, for the caller to
/// say so.
pub fn clean_stale(target: &Path) -> Result<Vec<StaleTemp>, AtomicError> {
    let name = file_name_of(target)?;
    clean_stale_matching(&parent_of(target), Some(&name))
}

/// [`clean_stale`] for every target inside `dir` (a run's checkpoints, whose names change
/// step by step). A missing `dir` has nothing to clean.
pub fn clean_stale_in(dir: &Path) -> Result<Vec<StaleTemp>, AtomicError> {
    clean_stale_matching(dir, None)
}

fn clean_stale_matching(dir: &Path, only: Option<&str>) -> Result<Vec<StaleTemp>, AtomicError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(AtomicError::io(dir, e)),
    };
    let mut names: Vec<String> = entries
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().into_string().ok())
        .collect();
    // Moved-aside outputs first: one is put back before its sibling temporary goes.
    names.sort_by_key(|n| (!n.ends_with(".old"), n.clone()));
    let mut done = Vec::new();
    for name in &names {
        let Some(temp) = parse_temp_name(name) else {
            continue;
        };
        if only.is_some_and(|t| t != temp.target) || process_may_run(temp.pid) {
            continue;
        }
        let path = dir.join(name);
        let target = dir.join(temp.target);
        if temp.moved_aside && target.symlink_metadata().is_err() {
            std::fs::rename(&path, &target).map_err(|e| AtomicError::io(&path, e))?;
            done.push(StaleTemp::Restored {
                from: path,
                target,
                pid: temp.pid,
            });
            continue;
        }
        let removed = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
        removed.map_err(|e| AtomicError::io(&path, e))?;
        done.push(StaleTemp::Removed {
            path,
            pid: temp.pid,
        });
    }
    Ok(done)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("quovla-atomic-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch folder");
        dir
    }

    fn entries(dir: &Path) -> Vec<String> {
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .expect("read_dir")
            .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        names
    }

    #[test]
    fn a_published_folder_replaces_the_old_one_and_leaves_nothing_beside_it() {
        let root = scratch("publish");
        let target = root.join("out");
        std::fs::create_dir(&target).expect("old");
        std::fs::write(target.join("old.txt"), b"old").expect("old file");
        assert!(matches!(
            StagedDir::create(&target, false),
            Err(AtomicError::TargetExists(_))
        ));
        let staged = StagedDir::create(&target, true).expect("staged");
        write_synced(&staged.path().join("sub/new.txt"), b"new").expect("write");
        assert_eq!(
            entries(&target),
            ["old.txt"],
            "the target is untouched while staging"
        );
        staged.publish(true).expect("publish");
        assert_eq!(entries(&root), ["out"]);
        assert_eq!(entries(&target), ["sub"]);
        assert_eq!(
            std::fs::read(target.join("sub/new.txt")).expect("read"),
            b"new"
        );
    }

    #[test]
    fn publishing_over_a_target_that_appeared_meanwhile_needs_overwrite() {
        let root = scratch("race");
        let target = root.join("out");
        let staged = StagedDir::create(&target, false).expect("staged");
        std::fs::create_dir(&target).expect("someone else's");
        assert!(matches!(
            staged.publish(false),
            Err(AtomicError::TargetExists(_))
        ));
        assert_eq!(
            entries(&root),
            ["out"],
            "the dropped staging folder is removed"
        );
    }

    #[test]
    fn a_dropped_staging_folder_is_removed() {
        let root = scratch("drop");
        let staged = StagedDir::create(&root.join("out"), false).expect("staged");
        std::fs::write(staged.path().join("x"), b"x").expect("write");
        drop(staged);
        assert!(entries(&root).is_empty());
        assert!(matches!(
            StagedDir::create(Path::new("/"), true),
            Err(AtomicError::NoFileName(_))
        ));
    }

    #[test]
    fn a_failed_replacement_keeps_the_old_file() {
        let root = scratch("replace");
        let path = root.join("stats.json");
        replace_file_bytes(&path, b"one").expect("first");
        let failed = replace_file(&path, |tmp| {
            std::fs::write(tmp, b"half")?;
            Err(std::io::Error::other("disk full"))
        });
        assert!(matches!(failed, Err(AtomicError::Io { .. })));
        assert_eq!(std::fs::read(&path).expect("read"), b"one");
        replace_file_bytes(&path, b"two").expect("second");
        assert_eq!(std::fs::read(&path).expect("read"), b"two");
        assert_eq!(entries(&root), ["stats.json"]);
    }

    /// The pid of a process that has exited.
    fn dead_pid() -> u32 {
        let mut child = std::process::Command::new("true")
            .spawn()
            .expect("spawn true");
        let pid = child.id();
        child.wait().expect("wait");
        pid
    }

    #[test]
    fn stale_temporaries_of_dead_processes_are_removed_and_live_ones_kept() {
        let dir = scratch("stale");
        let dead = dead_pid();
        let me = std::process::id();
        let target = dir.join("ds");
        std::fs::create_dir_all(&target).expect("target");
        for name in [
            format!(".ds.tmp-{dead}"),
            format!(".ds.tmp-{dead}-3"),
            format!(".ds.tmp-{me}"),
            format!(".other.tmp-{dead}"),
            format!(".ds.tmp-x{dead}"),
        ] {
            std::fs::create_dir_all(dir.join(&name).join("data")).expect("temp");
        }
        std::fs::write(dir.join(format!(".ds.tmp-{dead}-9.old")), b"old").expect("aside");
        let done = clean_stale(&target).expect("clean");
        assert_eq!(done.len(), 3, "{done:?}");
        assert!(done
            .iter()
            .all(|d| matches!(d, StaleTemp::Removed { pid, .. } if *pid == dead)));
        assert!(done[0].to_string().contains("which is gone"));
        let mut kept = vec![
            format!(".ds.tmp-x{dead}"),
            format!(".ds.tmp-{me}"),
            format!(".other.tmp-{dead}"),
            "ds".to_string(),
        ];
        kept.sort();
        assert_eq!(entries(&dir), kept);
        // The whole folder: the other target's temporary goes too.
        let done = clean_stale_in(&dir).expect("clean dir");
        assert_eq!(done.len(), 1, "{done:?}");
        assert!(clean_stale_in(&dir.join("missing"))
            .expect("missing")
            .is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn an_old_output_moved_aside_by_a_killed_publish_is_put_back() {
        let dir = scratch("restore");
        let dead = dead_pid();
        let aside = dir.join(format!(".ds.tmp-{dead}.old"));
        std::fs::create_dir_all(aside.join("meta")).expect("aside");
        std::fs::create_dir_all(dir.join(format!(".ds.tmp-{dead}"))).expect("new");
        let done = clean_stale(&dir.join("ds")).expect("clean");
        assert_eq!(done.len(), 2, "{done:?}");
        assert!(
            matches!(&done[0], StaleTemp::Restored { target, .. } if *target == dir.join("ds"))
        );
        assert!(dir.join("ds/meta").is_dir());
        assert_eq!(entries(&dir), vec!["ds".to_string()]);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
