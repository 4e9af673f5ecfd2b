//! Normalization of the rows (DESIGN §5, openpi's arithmetic): the norm stats of
//! `observation.state` and `action` (the frame dataset's stored stats, or recomputed exactly),
//! their normalizers, and the refusal of NaN/±inf that would poison normalized rows.

use std::collections::BTreeMap;

use quovla_stats::{LeRobotFeatureStats, Normalizer, OpenpiNormStats, OpenpiNormStatsFile};

use super::error::ChunkError;
use super::options::StatsSource;
use crate::error::{Error, Result};
use crate::layout;
use crate::reader::{Dataset, EpisodeData};
use crate::restats::{self, StatsKind};
use crate::spec::{ACTION_KEY, STATE_KEY};

/// The norm stats of `observation.state` and `action`, as openpi's `norm_stats.json`.
pub(super) fn norm_stats(
    ds: &Dataset,
    source: StatsSource,
    dims: (usize, usize),
) -> std::result::Result<OpenpiNormStatsFile, ChunkError> {
    let path = layout::join(ds.root(), layout::STATS_PATH);
    let keys = [(STATE_KEY, dims.0), (ACTION_KEY, dims.1)];
    let entries: Vec<OpenpiNormStats> = match source {
        StatsSource::Stored => {
            let stats = ds.stats().ok_or_else(|| ChunkError::Stats {
                path: path.clone(),
                feature: STATE_KEY.into(),
                message: "the dataset has no meta/stats.json".into(),
            })?;
            let mut out = Vec::new();
            for (key, dim) in keys {
                let bad = |message: String| ChunkError::Stats {
                    path: path.clone(),
                    feature: key.into(),
                    message,
                };
                let v = stats
                    .get(key)
                    .ok_or_else(|| bad("no entry".into()))?
                    .clone();
                let s: LeRobotFeatureStats =
                    serde_json::from_value(v).map_err(|e| bad(e.to_string()))?;
                let (Some(q01), Some(q99)) = (s.q01, s.q99) else {
                    return Err(bad("no q01/q99".into()));
                };
                for (name, v) in [
                    ("mean", &s.mean),
                    ("std", &s.std),
                    ("q01", &q01),
                    ("q99", &q99),
                ] {
                    if v.len() != dim {
                        return Err(bad(format!(
                            "{name} has {} values, the feature {dim} dimensions",
                            v.len()
                        )));
                    }
                    if v.iter().any(|x| !x.is_finite()) {
                        return Err(bad(format!("{name} is not finite")));
                    }
                }
                out.push(OpenpiNormStats {
                    mean: s.mean,
                    std: s.std,
                    q01: Some(q01),
                    q99: Some(q99),
                });
            }
            out
        }
        StatsSource::Recompute => {
            let features: Vec<(String, StatsKind, usize)> = keys
                .iter()
                .map(|(k, d)| (k.to_string(), StatsKind::Float, *d))
                .collect();
            let stats = restats::compute_stats_of(ds, &features)?;
            let file = restats::norm_stats_from(stats.get(STATE_KEY), stats.get(ACTION_KEY));
            let mut file = file.ok_or_else(|| ChunkError::Stats {
                path: path.clone(),
                feature: STATE_KEY.into(),
                message: "no frames".into(),
            })?;
            let take = |file: &mut OpenpiNormStatsFile, k: &str, key: &str| {
                file.norm_stats.remove(k).ok_or_else(|| ChunkError::Stats {
                    path: path.clone(),
                    feature: key.into(),
                    message: "no frames".into(),
                })
            };
            vec![
                take(&mut file, "state", STATE_KEY)?,
                take(&mut file, "actions", ACTION_KEY)?,
            ]
        }
    };
    let mut it = entries.into_iter();
    let mut norm_stats = BTreeMap::new();
    if let (Some(s), Some(a)) = (it.next(), it.next()) {
        norm_stats.insert("state".to_string(), s);
        norm_stats.insert("actions".to_string(), a);
    }
    Ok(OpenpiNormStatsFile { norm_stats })
}

fn normalizer(file: &OpenpiNormStatsFile, key: &str) -> Result<Normalizer> {
    file.norm_stats
        .get(key)
        .ok_or_else(|| Error::Spec(format!("norm stats have no {key:?}")))?
        .normalizer(false)
        .map_err(|e| Error::Spec(format!("norm stats of {key}: {e}")))
}

/// The state and action normalizers of a `norm_stats.json`.
pub fn normalizers(file: &OpenpiNormStatsFile) -> Result<(Normalizer, Normalizer)> {
    Ok((normalizer(file, "state")?, normalizer(file, "actions")?))
}

/// `n × dim` frames → `n × max_dim` normalized, zero-padded rows.
pub(super) fn normalize_rows(
    n: &Normalizer,
    values: &[f32],
    max_dim: usize,
) -> std::result::Result<Vec<f32>, String> {
    let mut out = vec![0.0f32; values.len() / n.dims().max(1) * max_dim];
    n.normalize_rows_into(values, &mut out, max_dim)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// Checks every state/action value of an episode is finite.
pub(super) fn check_finite(ep: &EpisodeData, key: &str) -> std::result::Result<(), ChunkError> {
    if let Some(v) = ep.vector(key) {
        if let Some(i) = v.values.iter().position(|x| !x.is_finite()) {
            return Err(ChunkError::NonFinite {
                episode: ep.episode_index,
                feature: key.into(),
                frame: i / v.dim.max(1),
                value: v.values[i],
            });
        }
    }
    Ok(())
}
