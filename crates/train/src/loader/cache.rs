//! The row groups a loader holds: loaded in parallel when a batch needs them, dropped as
//! soon as the batch holding their last row of the epoch is built, so memory stays at the
//! groups of one or two shuffle windows.

use std::collections::HashMap;
use std::sync::Arc;

use rayon::prelude::*;

use super::source::{GroupData, RowRef, Source};
use crate::error::Result;

/// Loaded row groups, dropped after their last use.
#[derive(Debug, Default)]
pub(super) struct Cache {
    /// Loaded groups by index into [`Source::groups`].
    pub(super) groups: HashMap<u32, Arc<GroupData>>,
}

impl Cache {
    /// Loads (in parallel) the groups `refs` need that are not held yet.
    pub(super) fn fill(&mut self, source: &Source, refs: &[RowRef]) -> Result<()> {
        let mut need: Vec<u32> = refs
            .iter()
            .map(|r| r.group)
            .filter(|g| !self.groups.contains_key(g))
            .collect();
        need.sort_unstable();
        need.dedup();
        let loaded: Vec<Result<(u32, GroupData)>> = need
            .par_iter()
            .map(|&g| source.load_group(g as usize).map(|d| (g, d)))
            .collect();
        for l in loaded {
            let (g, d) = l?;
            self.groups.insert(g, Arc::new(d));
        }
        Ok(())
    }

    /// Drops groups whose last row in the order lies before `position`.
    pub(super) fn evict(&mut self, last_use: &[usize], position: usize) {
        self.groups.retain(|g, _| last_use[*g as usize] >= position);
    }
}

/// Position (in `order`) of the last row of each group.
pub(super) fn last_uses(order: &[RowRef], groups: usize) -> Vec<usize> {
    let mut last = vec![0usize; groups];
    for (i, r) in order.iter().enumerate() {
        last[r.group as usize] = i;
    }
    last
}
