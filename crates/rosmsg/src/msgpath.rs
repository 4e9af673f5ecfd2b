//! Finding `.msg` files on disk, for logs that carry no definitions (`--msg-path`).

use std::collections::{HashMap, VecDeque};
use std::ffi::OsStr;
use std::fs;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use crate::parse::normalize_type_name;

/// How far below a search directory a package directory may be found.
pub const MAX_SEARCH_DEPTH: usize = 6;

/// Bound on directories visited per search directory, so pointing at `/` stays finite.
const MAX_VISITED: usize = 50_000;

/// A list of directories holding ROS packages' `.msg` files.
///
/// [`MsgPath::lookup`] finds `pkg/Type` as `DIR/pkg/msg/Type.msg`, `DIR/pkg/Type.msg`, or
/// `DIR/**/pkg/msg/Type.msg` with the package directory at most [`MAX_SEARCH_DEPTH`]
/// levels below `DIR` (e.g. a colcon workspace's `install/` or a ROS `share/`). The first
/// directory that has the type wins. The recursive search indexes each directory once, on
/// first need.
///
/// ```no_run
/// # use quovla_rosmsg::{Dialect, MsgPath, Schema};
/// let msg_path = MsgPath::new(["/opt/ros/humble/share"]);
/// let schema = Schema::parse_with("sensor_msgs/msg/JointState", "", Dialect::Ros2, &|t| {
///     msg_path.lookup(t)
/// });
/// ```
#[derive(Debug, Clone, Default)]
pub struct MsgPath {
    dirs: Vec<PathBuf>,
    /// Per directory: package directory name -> directories of that name that have `msg/`.
    index: OnceLock<Vec<HashMap<String, Vec<PathBuf>>>>,
}

impl MsgPath {
    /// A search path of these directories, searched in order.
    pub fn new<I, P>(dirs: I) -> MsgPath
    where
        I: IntoIterator<Item = P>,
        P: Into<PathBuf>,
    {
        MsgPath {
            dirs: dirs.into_iter().map(Into::into).collect(),
            index: OnceLock::new(),
        }
    }

    /// A search path from a `PATH`-style list (`a:b` on Unix, `a;b` on Windows).
    pub fn from_search_path(list: &OsStr) -> MsgPath {
        MsgPath::new(std::env::split_paths(list))
    }

    /// The directories, in search order.
    pub fn dirs(&self) -> &[PathBuf] {
        &self.dirs
    }

    /// The `.msg` file for `pkg/Type` (or `pkg/msg/Type`), if any directory has it.
    pub fn find(&self, type_name: &str) -> Option<PathBuf> {
        let normalized = normalize_type_name(type_name)?;
        // Only `pkg/Type`: the name becomes path components, so nothing else may pass.
        let (pkg, ty) = normalized.split_once('/')?;
        if ty.contains('/') {
            return None;
        }
        let file = format!("{ty}.msg");
        for (i, dir) in self.dirs.iter().enumerate() {
            for candidate in [
                dir.join(pkg).join("msg").join(&file),
                dir.join(pkg).join(&file),
            ] {
                if candidate.is_file() {
                    return Some(candidate);
                }
            }
            let index = self
                .index
                .get_or_init(|| self.dirs.iter().map(|d| index_dir(d)).collect());
            if let Some(pkg_dirs) = index.get(i).and_then(|m| m.get(pkg)) {
                for pkg_dir in pkg_dirs {
                    let candidate = pkg_dir.join("msg").join(&file);
                    if candidate.is_file() {
                        return Some(candidate);
                    }
                }
            }
        }
        None
    }

    /// The text of the `.msg` file for `pkg/Type`: the resolver for
    /// [`Schema::parse_with`](crate::Schema::parse_with). Invalid UTF-8 is replaced.
    pub fn lookup(&self, type_name: &str) -> Option<String> {
        let path = self.find(type_name)?;
        let bytes = fs::read(path).ok()?;
        Some(String::from_utf8_lossy(&bytes).into_owned())
    }
}

/// Breadth-first walk (so shallower packages come first), noting every directory that has
/// a `msg/` subdirectory. Hidden directories are skipped; unreadable ones are ignored.
fn index_dir(root: &Path) -> HashMap<String, Vec<PathBuf>> {
    let mut found: HashMap<String, Vec<PathBuf>> = HashMap::new();
    let mut queue = VecDeque::from([(root.to_path_buf(), 0usize)]);
    let mut visited = 0usize;
    while let Some((dir, depth)) = queue.pop_front() {
        visited += 1;
        if visited > MAX_VISITED {
            break;
        }
        let Ok(entries) = fs::read_dir(&dir) else {
            continue;
        };
        let mut children: Vec<PathBuf> = entries
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| p.is_dir())
            .filter(|p| {
                p.file_name()
                    .and_then(OsStr::to_str)
                    .is_some_and(|n| !n.starts_with('.'))
            })
            .collect();
        children.sort();
        for child in children {
            if depth + 1 > MAX_SEARCH_DEPTH {
                break;
            }
            if let Some(name) = child.file_name().and_then(OsStr::to_str) {
                if child.join("msg").is_dir() {
                    found
                        .entry(name.to_owned())
                        .or_default()
                        .push(child.clone());
                }
            }
            if depth + 1 < MAX_SEARCH_DEPTH {
                queue.push_back((child, depth + 1));
            }
        }
    }
    found
}
