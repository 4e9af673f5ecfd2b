//! Which logs a conversion reads: the inputs expanded to logs in one sorted order, and the
//! contiguous block of them that one shard converts.

use std::path::{Path, PathBuf};

use crate::ConvertError;

/// Folders are searched this deep for logs (a symlink loop cannot recurse forever).
const MAX_DEPTH: usize = 16;

/// The inputs' logs, sorted by path so every process (and every shard) sees the same order.
/// A folder with `metadata.yaml` is a ROS2 bag; other folders are searched recursively for
/// `.mcap`, `.bag` and ROS2 bag folders.
pub fn expand_inputs(inputs: &[PathBuf]) -> Result<Vec<PathBuf>, ConvertError> {
    let mut out = Vec::new();
    for input in inputs {
        let meta = std::fs::metadata(input).map_err(|source| ConvertError::Input {
            path: input.clone(),
            what: "no such log or folder",
            source,
        })?;
        if meta.is_dir() {
            walk(input, &mut out, 0)?;
        } else {
            out.push(input.clone());
        }
    }
    out.sort();
    out.dedup();
    if out.is_empty() {
        return Err(ConvertError::NoLogs);
    }
    Ok(out)
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>, depth: usize) -> Result<(), ConvertError> {
    if dir.join("metadata.yaml").is_file() {
        out.push(dir.to_path_buf());
        return Ok(());
    }
    if depth > MAX_DEPTH {
        return Ok(());
    }
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|source| ConvertError::Input {
            path: dir.to_path_buf(),
            what: "reading",
            source,
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            walk(&path, out, depth + 1)?;
        } else if matches!(
            path.extension().and_then(|e| e.to_str()),
            Some("mcap" | "bag")
        ) {
            out.push(path);
        }
    }
    Ok(())
}

/// Part K of N of the sorted inputs (1-based K), converted by one process and joined later
/// by [`quovla_dataset::merge`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// This part, 1 ≤ k ≤ n.
    pub k: usize,
    /// The number of parts.
    pub n: usize,
}

impl std::str::FromStr for Shard {
    type Err = ConvertError;

    /// Parses `K/N`.
    fn from_str(text: &str) -> Result<Shard, ConvertError> {
        let bad = |problem| ConvertError::Shard {
            text: text.to_string(),
            problem,
        };
        let (k, n) = text.split_once('/').ok_or(bad("expected K/N, e.g. 1/4"))?;
        let k: usize = k.trim().parse().map_err(|_| bad("K is not a number"))?;
        let n: usize = n.trim().parse().map_err(|_| bad("N is not a number"))?;
        if n == 0 || k == 0 || k > n {
            return Err(bad("need 1 ≤ K ≤ N"));
        }
        Ok(Shard { k, n })
    }
}

impl Shard {
    /// This shard's logs: a contiguous block, so concatenating the shards in order gives the
    /// single-process order.
    pub fn of<'a>(&self, logs: &'a [PathBuf]) -> &'a [PathBuf] {
        let len = logs.len();
        &logs[(self.k - 1) * len / self.n..self.k * len / self.n]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_the_inputs_in_order() {
        let logs: Vec<PathBuf> = (0..7).map(|i| PathBuf::from(format!("{i}"))).collect();
        for n in 1..=9 {
            let joined: Vec<PathBuf> = (1..=n)
                .flat_map(|k| Shard { k, n }.of(&logs).to_vec())
                .collect();
            assert_eq!(joined, logs, "n = {n}");
        }
        assert!("0/2".parse::<Shard>().is_err());
        assert!("3/2".parse::<Shard>().is_err());
        assert!("x".parse::<Shard>().is_err());
        assert_eq!("2/4".parse::<Shard>().ok(), Some(Shard { k: 2, n: 4 }));
    }

    #[test]
    fn a_missing_input_or_an_empty_folder_is_refused() {
        let dir =
            std::env::temp_dir().join(format!("quovla-convert-inputs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("sub")).expect("folder");
        std::fs::write(dir.join("sub/notes.txt"), b"not a log").expect("file");
        assert!(matches!(
            expand_inputs(std::slice::from_ref(&dir)),
            Err(ConvertError::NoLogs)
        ));
        std::fs::write(dir.join("sub/b.mcap"), b"").expect("log");
        std::fs::write(dir.join("a.bag"), b"").expect("log");
        assert_eq!(
            expand_inputs(&[dir.clone(), dir.join("a.bag")]).expect("logs"),
            [dir.join("a.bag"), dir.join("sub/b.mcap")]
        );
        assert!(matches!(
            expand_inputs(&[dir.join("missing")]),
            Err(ConvertError::Input { .. })
        ));
        std::fs::remove_dir_all(&dir).expect("cleanup");
    }
}
