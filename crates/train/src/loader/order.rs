//! The order rows are taken in: for training, each epoch's block shuffle, a pure function
//! of (seed, epoch) and the row index (see the module doc of `loader`); for validation, file
//! order.

use quovla_model::Rng;

use super::source::{Group, RowRef};

/// The block-shuffled order of one epoch (see the module doc).
pub(super) fn epoch_order(
    groups: &[Group],
    seed: u64,
    epoch: u64,
    shuffle_buffer: usize,
) -> Vec<RowRef> {
    let mut rng = Rng::derive(seed, &format!("quovla-train.order.{epoch}"));
    let mut perm: Vec<u32> = (0..groups.len() as u32).collect();
    rng.shuffle(&mut perm);
    let total = groups.iter().map(|g| g.rows).sum();
    let mut out = Vec::with_capacity(total);
    let mut window = Vec::new();
    for g in perm {
        window.extend((0..groups[g as usize].rows as u32).map(|row| RowRef { group: g, row }));
        if window.len() >= shuffle_buffer {
            rng.shuffle(&mut window);
            out.append(&mut window);
        }
    }
    rng.shuffle(&mut window);
    out.append(&mut window);
    out
}

/// The rows in file order (validation).
pub(super) fn sequential_order(groups: &[Group]) -> Vec<RowRef> {
    groups
        .iter()
        .enumerate()
        .flat_map(|(g, grp)| {
            (0..grp.rows as u32).map(move |row| RowRef {
                group: g as u32,
                row,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;

    use super::super::cache::last_uses;
    use super::*;

    #[test]
    fn epoch_order_is_a_deterministic_block_shuffle() {
        let groups: Vec<Group> = [5usize, 7, 4, 6]
            .iter()
            .enumerate()
            .map(|(i, &rows)| Group {
                file: 0,
                row_group: i,
                rows,
            })
            .collect();
        let all: BTreeSet<(u32, u32)> = sequential_order(&groups)
            .iter()
            .map(|r| (r.group, r.row))
            .collect();
        assert_eq!(all.len(), 22);
        for buffer in [1, 8, 100] {
            let a = epoch_order(&groups, 1, 0, buffer);
            assert_eq!(a, epoch_order(&groups, 1, 0, buffer));
            assert_ne!(a, epoch_order(&groups, 1, 1, buffer));
            assert_ne!(a, epoch_order(&groups, 2, 0, buffer));
            let got: BTreeSet<(u32, u32)> = a.iter().map(|r| (r.group, r.row)).collect();
            assert_eq!(got, all, "every row once");
            assert_eq!(a.len(), 22);
            if buffer == 1 {
                // One row group per window: each group's rows are contiguous.
                let changes = a.windows(2).filter(|w| w[0].group != w[1].group).count();
                assert_eq!(changes, groups.len() - 1);
            }
        }
        // Last uses.
        let order = epoch_order(&groups, 1, 0, 8);
        let last = last_uses(&order, 4);
        for (g, &l) in last.iter().enumerate() {
            assert_eq!(order[l].group as usize, g);
            assert!(order[l + 1..].iter().all(|r| r.group as usize != g));
        }
    }
}
