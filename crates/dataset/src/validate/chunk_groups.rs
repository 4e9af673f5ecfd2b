//! A chunk split's rows grouped into episodes: the row reader yields batches that may
//! hold several episodes or a part of one; the checks want one episode's rows at a time.

use crate::chunk::{self, ChunkRows};

/// All rows of one episode of a chunk split.
pub(super) struct Group {
    /// Its `episode_index` (of its first row).
    pub(super) episode: u64,
    /// Its rows, in file order.
    pub(super) rows: ChunkRows,
}

/// Groups a split's row batches into episodes (consecutive equal `episode_index`).
pub(super) struct GroupReader {
    inner: chunk::ChunkRowReader,
    pending: Option<ChunkRows>,
    buffered: Option<ChunkRows>,
    horizon: usize,
    max_dim: usize,
    failed: bool,
}

/// Rows `r` of a batch whose rows have `h` action steps of `d` values.
fn slice_rows(src: &ChunkRows, r: std::ops::Range<usize>, h: usize, d: usize) -> ChunkRows {
    ChunkRows {
        file: src.file.clone(),
        first_row: src.first_row + r.start as u64,
        episode_index: src.episode_index[r.clone()].to_vec(),
        frame_index: src.frame_index[r.clone()].to_vec(),
        index: src.index[r.clone()].to_vec(),
        task_index: src.task_index[r.clone()].to_vec(),
        timestamp: src.timestamp[r.clone()].to_vec(),
        prompt: src.prompt[r.clone()].to_vec(),
        state: src.state[r.start * d..r.end * d].to_vec(),
        actions: src.actions[r.start * h * d..r.end * h * d].to_vec(),
        action_is_pad: src.action_is_pad[r.start * h..r.end * h].to_vec(),
        images: src.images.iter().map(|c| c[r.clone()].to_vec()).collect(),
    }
}

/// Appends `src`'s rows to `dst`.
fn append_rows(dst: &mut ChunkRows, src: ChunkRows) {
    dst.episode_index.extend(src.episode_index);
    dst.frame_index.extend(src.frame_index);
    dst.index.extend(src.index);
    dst.task_index.extend(src.task_index);
    dst.timestamp.extend(src.timestamp);
    dst.prompt.extend(src.prompt);
    dst.state.extend(src.state);
    dst.actions.extend(src.actions);
    dst.action_is_pad.extend(src.action_is_pad);
    for (d, s) in dst.images.iter_mut().zip(src.images) {
        d.extend(s);
    }
}

impl GroupReader {
    /// Groups the rows `inner` reads, of a dataset with `horizon` steps of `max_dim` values.
    pub(super) fn new(inner: chunk::ChunkRowReader, horizon: usize, max_dim: usize) -> Self {
        GroupReader {
            inner,
            pending: None,
            buffered: None,
            horizon,
            max_dim,
            failed: false,
        }
    }

    /// The next episode's rows; `None` after the last one or after an error.
    pub(super) fn next_group(&mut self) -> Option<crate::Result<Group>> {
        if self.failed {
            return None;
        }
        loop {
            let batch = match self.buffered.take() {
                Some(b) => b,
                None => match self.inner.next() {
                    Some(Ok(b)) => b,
                    Some(Err(e)) => {
                        self.failed = true;
                        return Some(Err(e));
                    }
                    None => {
                        return self.pending.take().map(|rows| {
                            Ok(Group {
                                episode: rows.episode_index.first().copied().unwrap_or(0) as u64,
                                rows,
                            })
                        })
                    }
                },
            };
            if batch.is_empty() {
                continue;
            }
            let e = batch.episode_index[0];
            let same = self
                .pending
                .as_ref()
                .is_none_or(|p| p.episode_index.first() == Some(&e) && p.file == batch.file);
            if !same {
                self.buffered = Some(batch);
                let rows = self.pending.take()?;
                return Some(Ok(Group {
                    episode: rows.episode_index[0] as u64,
                    rows,
                }));
            }
            let n = batch.len();
            let end = batch
                .episode_index
                .iter()
                .position(|&x| x != e)
                .unwrap_or(n);
            let (head, tail) = if end == n {
                (batch, None)
            } else {
                let h = slice_rows(&batch, 0..end, self.horizon, self.max_dim);
                let t = slice_rows(&batch, end..n, self.horizon, self.max_dim);
                (h, Some(t))
            };
            match self.pending.as_mut() {
                Some(p) => append_rows(p, head),
                None => self.pending = Some(head),
            }
            if let Some(t) = tail {
                self.buffered = Some(t);
                let rows = self.pending.take()?;
                return Some(Ok(Group {
                    episode: rows.episode_index[0] as u64,
                    rows,
                }));
            }
        }
    }
}
