//! The `stats`, `norm_stats` and `degenerate` checks of a frame dataset: the stats' second
//! pass over the data files, then `meta/stats.json` and `meta/norm_stats.json` against the
//! recomputed stats (exactly for ours, within tolerances for LeRobot's).

use std::collections::BTreeSet;

use crate::layout;
use crate::reader::{self, Dataset};
use crate::restats::{self, StatsAccumulator};
use crate::spec::{ACTION_KEY, STATE_KEY};

use super::frame::{file_ids, FramePlan};
use super::{At, Check, Findings, Severity};

/// For datasets not written by quovla: `min`, `max`, `mean`, `std` of stored stats may differ
/// from the exact ones by this much relative to `max(1, |exact|)` (float32 vs float64 sums,
/// LeRobot's weighted merge of per-episode moments).
pub const FOREIGN_MOMENT_TOLERANCE: f64 = 1e-6;
/// For datasets not written by quovla: stored quantiles (LeRobot's per-episode histogram
/// estimates, averaged) may differ from the exact ones by this share of the dimension's
/// range before a warning.
pub const FOREIGN_QUANTILE_TOLERANCE: f64 = 0.01;

/// Decides whether a numeric difference `(stored, expected)` of a stat (name, dimension) is
/// acceptable.
type Tolerance<'a> = &'a dyn Fn(&str, usize, (f64, f64)) -> bool;

/// The stats' second pass (the quantiles): the columns the accumulator asks for again.
pub(super) fn stats_pass2(ds: &Dataset, plan: &FramePlan, acc: &mut StatsAccumulator) {
    let info = ds.info();
    let mut cols: Vec<(String, usize)> = plan
        .vectors
        .iter()
        .zip(&plan.vector_acc)
        .filter_map(|((k, _), a)| a.filter(|a| acc.wants_pass2(*a)).map(|a| (k.clone(), a)))
        .collect();
    let ts = acc.wants_pass2(plan.timestamp);
    if ts {
        cols.push(("timestamp".into(), plan.timestamp));
    }
    if cols.is_empty() {
        return;
    }
    let names: BTreeSet<String> = cols.iter().map(|c| c.0.clone()).collect();
    for id in file_ids(ds) {
        let path = layout::join(ds.root(), &layout::format_path(&info.data_path, id.0, id.1));
        let keep = |n: &str| names.contains(n);
        let Ok(mut r) = reader::open_parquet(&path, Some(&keep)) else {
            continue;
        };
        while let Ok(Some(b)) = reader::next_batch(&path, &mut r) {
            for (k, a) in &cols {
                let Ok(c) = reader::column(&path, &b, k) else {
                    continue;
                };
                let v = if k == "timestamp" {
                    reader::floats(&path, k, c.as_ref()).ok()
                } else {
                    reader::vectors(&path, k, c.as_ref()).ok().map(|x| x.1)
                };
                if let Some(v) = v {
                    acc.add_floats_pass2(*a, &v);
                }
            }
        }
    }
}

/// Compares `meta/stats.json` (and `meta/norm_stats.json`) with the recomputed stats.
pub(super) fn compare_stats(
    ds: &Dataset,
    computed: restats::DatasetStats,
    ours: bool,
    f: &mut Findings,
) {
    for (key, why) in &computed.failed {
        f.info(
            Check::Stats,
            At::feature(key),
            format!("stats of {key} were not compared: {why}"),
        );
    }
    warn_degenerate_dims(ds, &computed, f);
    let Some(stored) = ds.stats() else {
        f.warn(
            Check::Stats,
            At::DATASET,
            "no meta/stats.json (`quovla stats` writes it)".into(),
        );
        return;
    };
    let Some(stored) = stored.as_object() else {
        f.error(
            Check::Stats,
            At::DATASET,
            "meta/stats.json is not an object".into(),
        );
        return;
    };
    compare_stats_json(ds, &computed, stored, ours, f);
    compare_norm_stats(ds, &computed, f);
}

/// State and action dimensions that quantile normalization maps to 0.
fn warn_degenerate_dims(ds: &Dataset, computed: &restats::DatasetStats, f: &mut Findings) {
    for key in [STATE_KEY, ACTION_KEY] {
        if let Some(s) = computed.get(key) {
            for d in restats::degenerate_dims(s) {
                let names = ds.info().features.get(key).and_then(|x| x.name_list());
                let name = names
                    .and_then(|n| n.get(d).cloned())
                    .map(|n| format!(" ({n})"))
                    .unwrap_or_default();
                f.warn(
                    Check::Degenerate,
                    At::feature(key),
                    format!(
                        "dimension {d}{name} has q99 − q01 = {} < 1e-6: quantile normalization maps it to 0",
                        s.quantiles[4][d] - s.quantiles[0][d],
                    ),
                );
            }
        }
    }
}

/// Every feature's entry of `meta/stats.json` against its recomputed stats, and entries
/// that are no feature.
fn compare_stats_json(
    ds: &Dataset,
    computed: &restats::DatasetStats,
    stored: &serde_json::Map<String, serde_json::Value>,
    ours: bool,
    f: &mut Findings,
) {
    let origin = if ours {
        ""
    } else {
        " (dataset not written by quovla)"
    };
    for (key, image, s) in &computed.features {
        let Some(entry) = stored.get(key) else {
            let sev = if ours {
                Severity::Error
            } else {
                Severity::Warning
            };
            f.add(
                sev,
                Check::Stats,
                At::feature(key),
                format!("meta/stats.json has no entry for {key}{origin}"),
            );
            continue;
        };
        let want = s.to_json(*image);
        if ours {
            if let Some(m) = first_difference(entry, &want, |_, _, _| false) {
                f.error(
                    Check::Stats,
                    At::feature(key),
                    format!("meta/stats.json differs from the recomputed stats: {m}"),
                );
            }
            continue;
        }
        // Foreign: moments and counts within a tight tolerance, quantiles within 1 % of
        // the range (LeRobot estimates them), images only as warnings (LeRobot's image
        // std wraps around in uint8).
        let range = |d: usize| {
            (s.max.get(d).copied().unwrap_or(0.0) - s.min.get(d).copied().unwrap_or(0.0)).abs()
        };
        // LeRobot before 0.4 and its v2.1 → v3.0 converter write no quantiles: a warning, as
        // openpi's quantile normalization (and `chunk --stats stored`) needs them.
        let missing_quantiles: Vec<&str> = want
            .as_object()
            .into_iter()
            .flat_map(|w| w.keys())
            .filter(|k| k.starts_with('q') && entry.get(k.as_str()).is_none())
            .map(String::as_str)
            .collect();
        let mut want_present = want.clone();
        if let Some(w) = want_present.as_object_mut() {
            w.retain(|k, _| !missing_quantiles.contains(&k.as_str()));
        }
        if !missing_quantiles.is_empty() {
            f.warn(
                Check::Stats,
                At::feature(key),
                format!(
                    "meta/stats.json has no {} for {key}{origin} (LeRobot before 0.4 and its v2.1 converter write none); `quovla stats` computes them, quantile normalization needs them",
                    missing_quantiles.join("/")
                ),
            );
        }
        let moments = first_difference(entry, &want_present, |stat, _, (a, b)| {
            stat.starts_with('q') || (a - b).abs() <= FOREIGN_MOMENT_TOLERANCE * b.abs().max(1.0)
        });
        let quantiles = first_difference(entry, &want_present, |stat, d, (a, b)| {
            !stat.starts_with('q')
                || (a - b).abs() <= FOREIGN_QUANTILE_TOLERANCE * range(d).max(1e-12)
        });
        if let Some(m) = moments {
            let sev = if *image {
                Severity::Warning
            } else {
                Severity::Error
            };
            f.add(
                sev,
                Check::Stats,
                At::feature(key),
                format!("meta/stats.json differs from the recomputed stats beyond {FOREIGN_MOMENT_TOLERANCE:e} (relative){origin}: {m}"),
            );
        }
        if let Some(m) = quantiles {
            f.warn(
                Check::Stats,
                At::feature(key),
                format!(
                    "stored quantiles differ from the exact ones by more than {}% of the range{origin}: {m}; `quovla stats` recomputes them exactly",
                    FOREIGN_QUANTILE_TOLERANCE * 100.0,
                ),
            );
        }
    }
    for key in stored.keys() {
        if computed.get(key).is_none() && !computed.failed.iter().any(|(k, _)| k == key) {
            let feat = ds.info().features.get(key);
            if feat.is_none() {
                f.warn(
                    Check::Stats,
                    At::feature(key),
                    format!("meta/stats.json has an entry for {key:?}, which is not a feature"),
                );
            }
        }
    }
}

/// `meta/norm_stats.json`, when there is one, byte for byte against the recomputed one.
fn compare_norm_stats(ds: &Dataset, computed: &restats::DatasetStats, f: &mut Findings) {
    let norm_path = layout::join(ds.root(), restats::NORM_STATS_PATH);
    match std::fs::read(&norm_path) {
        Err(_) => f.info(
            Check::NormStats,
            At::DATASET,
            format!("no {} (`quovla stats` writes it)", restats::NORM_STATS_PATH),
        ),
        Ok(bytes) => match computed.norm_stats() {
            Some(want)
                if computed
                    .failed
                    .iter()
                    .all(|(k, _)| k != STATE_KEY && k != ACTION_KEY) =>
            {
                let want_bytes = restats::norm_stats_json(&want);
                if bytes != want_bytes {
                    let got: Result<serde_json::Value, _> = serde_json::from_slice(&bytes);
                    let m = match got {
                        Err(e) => format!("invalid JSON: {e}"),
                        Ok(v) => {
                            let w = serde_json::to_value(&want).unwrap_or_default();
                            first_difference(&v, &w, |_, _, _| false)
                                .unwrap_or_else(|| "same numbers, different bytes".into())
                        }
                    };
                    f.error(
                        Check::NormStats,
                        At::DATASET,
                        format!(
                            "{} differs from the recomputed stats: {m}",
                            restats::NORM_STATS_PATH
                        ),
                    );
                }
            }
            _ => {}
        },
    }
}

/// The first difference between a stored JSON value and the expected one, as
/// `path: stored vs expected`; `tolerate(stat, dim, (stored, expected))` forgives a
/// numeric difference.
pub(super) fn first_difference(
    got: &serde_json::Value,
    want: &serde_json::Value,
    tolerate: impl Fn(&str, usize, (f64, f64)) -> bool,
) -> Option<String> {
    fn walk(
        path: &str,
        stat: &str,
        dim: usize,
        got: &serde_json::Value,
        want: &serde_json::Value,
        tolerate: Tolerance<'_>,
    ) -> Option<String> {
        use serde_json::Value::*;
        match (got, want) {
            (Object(g), Object(w)) => {
                for (k, wv) in w {
                    let p = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    let s = if stat.is_empty() { k.as_str() } else { stat };
                    match g.get(k) {
                        None => return Some(format!("{p} is missing")),
                        Some(gv) => {
                            if let Some(m) = walk(&p, s, dim, gv, wv, tolerate) {
                                return Some(m);
                            }
                        }
                    }
                }
                None
            }
            (Array(g), Array(w)) => {
                if g.len() != w.len() {
                    return Some(format!(
                        "{path} has {} values, expected {}",
                        g.len(),
                        w.len()
                    ));
                }
                for (i, (gv, wv)) in g.iter().zip(w).enumerate() {
                    let d = if matches!(gv, Array(_)) {
                        i
                    } else {
                        i.max(dim)
                    };
                    if let Some(m) = walk(&format!("{path}[{i}]"), stat, d, gv, wv, tolerate) {
                        return Some(m);
                    }
                }
                None
            }
            (Number(g), Number(w)) => {
                let (a, b) = (
                    g.as_f64().unwrap_or(f64::NAN),
                    w.as_f64().unwrap_or(f64::NAN),
                );
                if a == b || tolerate(stat, dim, (a, b)) {
                    None
                } else {
                    Some(format!("{path} is {g}, recomputed {w}"))
                }
            }
            (g, w) if g == w => None,
            (g, w) => Some(format!("{path} is {g}, recomputed {w}")),
        }
    }
    walk("", "", 0, got, want, &tolerate)
}
