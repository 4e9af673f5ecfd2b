//! The train/validation split: which episodes are held out, as a pure function of the
//! episode indices, the share and the seed (`split` in `chunk_info.json`).

use std::collections::BTreeSet;

/// Default share of episodes held out for validation.
pub const DEFAULT_VAL_FRACTION: f64 = 0.1;
/// `split.method` of `chunk_info.json`: see [`split_episodes`].
pub const SPLIT_METHOD: &str = "splitmix64-rank";

/// The two splits, in the order their files are listed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Split {
    /// Training episodes.
    Train,
    /// Held-out episodes.
    Validation,
}

impl Split {
    /// Both splits.
    pub const ALL: [Split; 2] = [Split::Train, Split::Validation];

    /// `train` / `validation`: the folder under `data/` and the key in `chunk_info.json`.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Validation => "validation",
        }
    }
}

/// SplitMix64's finalizer: a fixed, well-mixed 64-bit hash that any language repeats in
/// three lines (std's `DefaultHasher` may change between Rust releases).
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// An episode's split score: `splitmix64(splitmix64(seed) ^ episode_index)`.
pub fn split_score(seed: u64, episode: u64) -> u64 {
    splitmix64(splitmix64(seed) ^ episode)
}

/// Episodes held out for validation: the `k` episodes with the smallest
/// `(split_score(seed, e), e)`, where `k = round(val_fraction · n)` (half away from zero),
/// raised to 1 when `val_fraction > 0` and `n ≥ 2`, and capped at `n − 1` so training keeps
/// an episode. Returns `(train, validation)`, each in the order of `episodes`.
///
/// Ranking instead of a threshold on the score makes the size exact (a threshold gives 0
/// or 3 of 10 episodes by chance), and depends only on the episode indices and the seed.
pub fn split_episodes(episodes: &[u64], val_fraction: f64, seed: u64) -> (Vec<u64>, Vec<u64>) {
    let n = episodes.len();
    let mut k = if val_fraction > 0.0 && val_fraction.is_finite() {
        ((val_fraction * n as f64).round() as usize).max(1)
    } else {
        0
    };
    if n < 2 {
        k = 0;
    }
    k = k.min(n.saturating_sub(1));
    let mut ranked: Vec<(u64, u64)> = episodes
        .iter()
        .map(|&e| (split_score(seed, e), e))
        .collect();
    ranked.sort_unstable();
    let val: BTreeSet<u64> = ranked.iter().take(k).map(|&(_, e)| e).collect();
    let (v, t): (Vec<u64>, Vec<u64>) = episodes.iter().partition(|e| val.contains(e));
    (t, v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_sizes_and_determinism() {
        let eps: Vec<u64> = (0..20).collect();
        let (t, v) = split_episodes(&eps, 0.1, 0);
        assert_eq!((t.len(), v.len()), (18, 2));
        assert_eq!(split_episodes(&eps, 0.1, 0), (t.clone(), v.clone()));
        assert_ne!(split_episodes(&eps, 0.1, 1).1, v);
        // At least one validation episode from 2 episodes on, never all of them.
        assert_eq!(split_episodes(&[0, 1], 0.1, 0).1.len(), 1);
        assert_eq!(split_episodes(&[0, 1], 0.9, 0).1.len(), 1);
        assert_eq!(split_episodes(&[5], 0.5, 0), (vec![5], vec![]));
        assert_eq!(split_episodes(&eps, 0.0, 0).1.len(), 0);
        // The documented formula, spelled out.
        let mut ranked: Vec<(u64, u64)> = eps.iter().map(|&e| (split_score(0, e), e)).collect();
        ranked.sort();
        let mut want: Vec<u64> = ranked[..2].iter().map(|r| r.1).collect();
        want.sort();
        assert_eq!(v, want);
    }

    #[test]
    fn splitmix_reference_values() {
        // SplitMix64 from state 0: the generator's first outputs are splitmix64(0),
        // splitmix64(0x9E3779B97F4A7C15), ... (Vigna's reference implementation).
        assert_eq!(splitmix64(0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(splitmix64(0x9E37_79B9_7F4A_7C15), 0x6E78_9E6A_A1B9_65F4);
    }
}
