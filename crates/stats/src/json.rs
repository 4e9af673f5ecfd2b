//! The statistics files LeRobot and openpi read, as serde types.
//!
//! LeRobot v3.0 `meta/stats.json` maps each feature name to the dictionary its
//! `compute_stats.get_feature_stats` builds: `min`, `max`, `mean`, `std` (lists, one entry
//! per dimension), `count` (a one-element list: the number of frames), then the quantiles
//! `q01`, `q10`, `q50`, `q90`, `q99` (keys `f"q{int(q * 100):02d}"` of its
//! `DEFAULT_QUANTILES`). openpi's `norm_stats.json` is
//! `{"norm_stats": {"state": {"mean", "std", "q01", "q99"}, "actions": {...}}}`.
//! Only vector (and scalar, one-dimension) features are covered; image features'
//! `(3, 1, 1)`-shaped entries are not.
//!
//! Maps are `BTreeMap`s so the files are written in one order every run (byte-identical
//! reruns, DESIGN §8); f64 values are written by serde_json in their shortest round-trip
//! form, so reading a file back gives the same bits.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

use crate::{Normalizer, StatsError};

/// One feature's entry in LeRobot's `meta/stats.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LeRobotFeatureStats {
    /// Smallest value per dimension.
    pub min: Vec<f64>,
    /// Largest value per dimension.
    pub max: Vec<f64>,
    /// Mean per dimension.
    pub mean: Vec<f64>,
    /// Population standard deviation per dimension.
    pub std: Vec<f64>,
    /// `[number of frames]`.
    pub count: Vec<u64>,
    /// 1 % quantile per dimension (absent in datasets written before LeRobot had quantiles).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q01: Option<Vec<f64>>,
    /// 10 % quantile per dimension.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q10: Option<Vec<f64>>,
    /// Median per dimension.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q50: Option<Vec<f64>>,
    /// 90 % quantile per dimension.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q90: Option<Vec<f64>>,
    /// 99 % quantile per dimension.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q99: Option<Vec<f64>>,
}

/// LeRobot's whole `meta/stats.json`: feature name → stats.
pub type LeRobotStatsFile = BTreeMap<String, LeRobotFeatureStats>;

impl LeRobotFeatureStats {
    /// The quantile normalizer of this feature; needs `q01` and `q99`.
    pub fn normalizer(&self, clip: bool) -> Result<Normalizer, StatsError> {
        quantile_normalizer(self.q01.as_deref(), self.q99.as_deref(), clip)
    }
}

/// One feature's entry in openpi's `norm_stats.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OpenpiNormStats {
    /// Mean per dimension.
    pub mean: Vec<f64>,
    /// Standard deviation per dimension.
    pub std: Vec<f64>,
    /// 1 % quantile per dimension (optional in openpi).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q01: Option<Vec<f64>>,
    /// 99 % quantile per dimension (optional in openpi).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub q99: Option<Vec<f64>>,
}

impl OpenpiNormStats {
    /// The quantile normalizer of this feature; needs `q01` and `q99`.
    pub fn normalizer(&self, clip: bool) -> Result<Normalizer, StatsError> {
        quantile_normalizer(self.q01.as_deref(), self.q99.as_deref(), clip)
    }
}

/// openpi's whole `norm_stats.json`: `{"norm_stats": {"state": …, "actions": …}}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OpenpiNormStatsFile {
    /// Feature (`state`, `actions`) → stats.
    pub norm_stats: BTreeMap<String, OpenpiNormStats>,
}

fn quantile_normalizer(
    q01: Option<&[f64]>,
    q99: Option<&[f64]>,
    clip: bool,
) -> Result<Normalizer, StatsError> {
    let (Some(q01), Some(q99)) = (q01, q99) else {
        return Err(StatsError::MissingQuantiles);
    };
    let n = Normalizer {
        q01: q01.to_vec(),
        q99: q99.to_vec(),
        clip,
    };
    if n.q01.len() != n.q99.len() {
        return Err(StatsError::NormalizerShape {
            q01: n.q01.len(),
            q99: n.q99.len(),
        });
    }
    Ok(n)
}
