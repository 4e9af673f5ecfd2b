//! Log-time ordering of messages that arrive in time-ranged batches (MCAP chunks, split bag
//! files): a k-way merge that loads a batch only once the output has reached its start time, so
//! memory is bounded by the batches that overlap in time, not by the log.

use std::cmp::Reverse;
use std::collections::{BinaryHeap, VecDeque};

/// Something with a log time; ties keep their arrival order.
pub(crate) trait Timed {
    fn time_ns(&self) -> u64;
}

/// A batch of items whose times all lie in `[start_ns, ..]`, loaded on demand.
pub(crate) trait BatchSource<T, E> {
    /// Number of batches.
    fn batch_count(&self) -> usize;
    /// Earliest time of batch `i`, as declared by the log (used to decide when to load it).
    fn batch_start(&self, i: usize) -> u64;
    /// Loads batch `i`; items may come in any order.
    fn load(&mut self, i: usize) -> Result<Vec<T>, E>;
}

/// Yields the items of every batch in non-decreasing time order, ties broken by batch order and
/// then position inside the batch. Batches must be given sorted by declared start time.
pub(crate) struct TimeMerge<T, E, S: BatchSource<T, E>> {
    source: S,
    next_batch: usize,
    open: Vec<VecDeque<T>>,
    // (time, batch order, slot in `open`)
    heap: BinaryHeap<Reverse<(u64, usize, usize)>>,
    failed: bool,
    _marker: std::marker::PhantomData<E>,
}

impl<T: Timed, E, S: BatchSource<T, E>> TimeMerge<T, E, S> {
    pub(crate) fn new(source: S) -> Self {
        Self {
            source,
            next_batch: 0,
            open: Vec::new(),
            heap: BinaryHeap::new(),
            failed: false,
            _marker: std::marker::PhantomData,
        }
    }

    #[cfg(test)]
    pub(crate) fn source(&self) -> &S {
        &self.source
    }

    fn load_next(&mut self) -> Result<(), E> {
        let batch = self.next_batch;
        self.next_batch += 1;
        let mut items = self.source.load(batch)?;
        // Stable: equal times keep their order inside the batch.
        items.sort_by_key(|item| item.time_ns());
        if items.is_empty() {
            return Ok(());
        }
        let slot = match self.open.iter().position(|q| q.is_empty()) {
            Some(slot) => {
                self.open[slot] = items.into();
                slot
            }
            None => {
                self.open.push(items.into());
                self.open.len() - 1
            }
        };
        if let Some(first) = self.open[slot].front() {
            self.heap.push(Reverse((first.time_ns(), batch, slot)));
        }
        Ok(())
    }
}

impl<T: Timed, E, S: BatchSource<T, E>> Iterator for TimeMerge<T, E, S> {
    type Item = Result<T, E>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        // Load every batch that could hold an item at or before the current earliest one.
        while self.next_batch < self.source.batch_count() {
            let due = match self.heap.peek() {
                None => true,
                Some(Reverse((time, _, _))) => self.source.batch_start(self.next_batch) <= *time,
            };
            if !due {
                break;
            }
            if let Err(e) = self.load_next() {
                self.failed = true;
                return Some(Err(e));
            }
        }
        let Reverse((_, batch, slot)) = self.heap.pop()?;
        let queue = &mut self.open[slot];
        let item = queue.pop_front()?;
        if let Some(next) = queue.front() {
            self.heap.push(Reverse((next.time_ns(), batch, slot)));
        }
        Some(Ok(item))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    impl Timed for (u64, u32) {
        fn time_ns(&self) -> u64 {
            self.0
        }
    }

    struct Batches(Vec<(u64, Vec<(u64, u32)>)>, usize);

    impl BatchSource<(u64, u32), ()> for Batches {
        fn batch_count(&self) -> usize {
            self.0.len()
        }
        fn batch_start(&self, i: usize) -> u64 {
            self.0[i].0
        }
        fn load(&mut self, i: usize) -> Result<Vec<(u64, u32)>, ()> {
            self.1 += 1;
            Ok(self.0[i].1.clone())
        }
    }

    #[test]
    fn merges_overlapping_and_unsorted_batches_stably() {
        let batches = Batches(
            vec![
                (1, vec![(5, 0), (1, 1), (3, 2)]),
                (2, vec![(2, 3), (5, 4)]),
                (10, vec![(10, 5)]),
                (10, vec![]),
                (11, vec![(12, 6), (11, 7)]),
            ],
            0,
        );
        let out: Vec<_> = TimeMerge::new(batches)
            .map(|r| r.unwrap_or((0, 99)))
            .collect();
        assert_eq!(
            out,
            vec![
                (1, 1),
                (2, 3),
                (3, 2),
                (5, 0),
                (5, 4),
                (10, 5),
                (11, 7),
                (12, 6)
            ]
        );
    }

    #[test]
    fn loads_lazily() {
        let batches = Batches(vec![(1, vec![(1, 0)]), (100, vec![(100, 1)])], 0);
        let mut merge = TimeMerge::new(batches);
        assert_eq!(merge.next(), Some(Ok((1, 0))));
        assert_eq!(
            merge.source().1,
            1,
            "second batch must not be loaded before it is due"
        );
        assert_eq!(merge.next(), Some(Ok((100, 1))));
        assert_eq!(merge.next(), None);
    }
}
