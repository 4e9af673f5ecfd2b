//! [`build_chunks`]: a frame dataset becomes a chunk dataset, phase by phase — check the
//! options, plan from the source (features, norm stats, cameras, split), write the rows of
//! every episode into the split's data files, check every episode was written, write
//! `chunk_info.json`, publish the staged folder.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use quovla_stats::Normalizer;

use super::data_files::SplitWriter;
use super::episode_rows::{EpisodeRows, RowShape};
use super::error::ChunkError;
use super::meta::{
    ChunkInfo, DataFiles, NormalizationMeta, SourceMeta, SplitMeta, VectorMeta, CHUNK_FORMAT,
    CHUNK_FORMAT_VERSION, CHUNK_INFO_PATH, CHUNK_NORM_STATS_PATH,
};
use super::normalize::{norm_stats, normalizers};
use super::options::ChunkOptions;
use super::schema::{chunk_features, chunk_properties, chunk_schema};
use super::split::{split_episodes, Split, SPLIT_METHOD};
use crate::error::{Error, Result};
use crate::layout::{self, FeatureInfo};
use crate::reader::{Dataset, ReadOptions};
use crate::restats;
use crate::sha256::sha256_hex;
use crate::spec::{ACTION_KEY, STATE_KEY};

/// Rows are built and handed to Parquet in batches of about this many action bytes.
const BATCH_ACTION_BYTES: usize = 8 << 20;

/// What [`build_chunks`] produced.
#[derive(Debug, Clone, PartialEq)]
pub struct ChunkSummary {
    /// The chunk dataset folder.
    pub root: PathBuf,
    /// Rows written (= source frames).
    pub rows: u64,
    /// Episodes of the training split, in row order.
    pub train_episodes: Vec<u64>,
    /// Episodes of the validation split, in row order.
    pub validation_episodes: Vec<u64>,
    /// Real state / action dims.
    pub state_dim: usize,
    /// Real action dims.
    pub action_dim: usize,
    /// Degenerate state dimensions (normalized to 0).
    pub degenerate_state_dims: Vec<usize>,
    /// Degenerate action dimensions (normalized to 0).
    pub degenerate_action_dims: Vec<usize>,
    /// SHA-256 of `meta/norm_stats.json`.
    pub norm_stats_sha256: String,
    /// Data files, relative to the root, train first.
    pub data_files: Vec<String>,
    /// Bytes of all data files.
    pub data_bytes: u64,
}

/// Builds the chunk dataset of the frame dataset at `source` in `target`.
pub fn build_chunks(
    source: &Path,
    target: &Path,
    options: &ChunkOptions,
) -> std::result::Result<ChunkSummary, ChunkError> {
    let o = options;
    o.check()?;
    // Refuse an existing target before any work (checked again when the folder is made).
    if target.symlink_metadata().is_ok() && !o.overwrite {
        return Err(Error::TargetExists(target.to_path_buf()).into());
    }
    let ds = Dataset::open(source)?;
    let plan = Plan::new(&ds, o)?;

    let staged = quovla_atomic::StagedDir::create(target, o.overwrite).map_err(Error::from)?;
    let root = staged.path().to_path_buf();
    quovla_atomic::write_synced(
        &layout::join(&root, CHUNK_NORM_STATS_PATH),
        &plan.norm_bytes,
    )
    .map_err(Error::from)?;
    let written = write_rows(&ds, &plan, &root, o)?;
    check_every_episode_written(&ds, &plan, &written)?;
    let info = chunk_info(&ds, source, &plan, &written, o)?;
    quovla_atomic::write_synced(
        &layout::join(&root, CHUNK_INFO_PATH),
        &layout::to_pretty_json(&info),
    )
    .map_err(Error::from)?;
    let all_files: Vec<String> = written
        .files
        .train
        .iter()
        .chain(&written.files.validation)
        .cloned()
        .collect();
    let data_bytes = bytes_of(&root, &all_files)?;
    staged.publish(o.overwrite).map_err(Error::from)?;
    let [train_order, val_order] = written.order;
    Ok(ChunkSummary {
        root: target.to_path_buf(),
        rows: written.rows,
        train_episodes: train_order,
        validation_episodes: val_order,
        state_dim: plan.state.0,
        action_dim: plan.action.0,
        degenerate_state_dims: info.state.degenerate_dims,
        degenerate_action_dims: info.actions.degenerate_dims,
        norm_stats_sha256: plan.norm_sha256,
        data_files: all_files,
        data_bytes,
    })
}

/// Everything decided from the source before a row is written.
struct Plan {
    /// `observation.state`: real dimension and names.
    state: (usize, Vec<String>),
    /// `action`: real dimension and names.
    action: (usize, Vec<String>),
    /// SHA-256 of the source's `meta/info.json`.
    info_sha256: String,
    /// SHA-256 of the source's `meta/stats.json`, if it has one.
    stats_sha256: Option<String>,
    /// `meta/norm_stats.json` as written.
    norm_bytes: Vec<u8>,
    /// Its SHA-256.
    norm_sha256: String,
    /// The state normalizer.
    state_norm: Normalizer,
    /// The action normalizer.
    action_norm: Normalizer,
    /// Camera columns copied (none without images), with their source features.
    cameras: Vec<(String, FeatureInfo)>,
    /// Their keys.
    camera_keys: Vec<String>,
    /// The episodes table's episodes.
    episodes: Vec<u64>,
    /// Episodes of the training split.
    train_count: usize,
    /// The validation episodes.
    validation: BTreeSet<u64>,
}

impl Plan {
    fn new(ds: &Dataset, o: &ChunkOptions) -> std::result::Result<Plan, ChunkError> {
        let state = vector_feature(ds, STATE_KEY)?;
        let action = vector_feature(ds, ACTION_KEY)?;
        for (feature, dim) in [(STATE_KEY, state.0), (ACTION_KEY, action.0)] {
            if dim > o.max_dim {
                return Err(ChunkError::DimExceedsMax {
                    feature: feature.into(),
                    dim,
                    max_dim: o.max_dim,
                });
            }
        }
        let info_path = layout::join(ds.root(), layout::INFO_PATH);
        let info_bytes = std::fs::read(&info_path).map_err(|e| Error::io(&info_path, e))?;
        let stats_path = layout::join(ds.root(), layout::STATS_PATH);
        let stats_sha256 = std::fs::read(&stats_path).ok().map(|b| sha256_hex(&b));
        let norm = norm_stats(ds, o.stats, (state.0, action.0))?;
        let norm_bytes = restats::norm_stats_json(&norm);
        let norm_sha256 = sha256_hex(&norm_bytes);
        let (state_norm, action_norm) = normalizers(&norm)?;
        let cameras: Vec<(String, FeatureInfo)> = if o.images {
            ds.info()
                .features
                .iter()
                // Video features are stored as frame units (compressed, each decodable alone).
                .filter(|(_, f)| f.is_camera())
                .map(|(k, f)| (k.to_string(), f.clone()))
                .collect()
        } else {
            vec![]
        };
        let camera_keys = cameras.iter().map(|(k, _)| k.clone()).collect();
        let episodes: Vec<u64> = ds.episodes().iter().map(|e| e.episode_index).collect();
        let (train, validation) = split_episodes(&episodes, o.val_fraction, o.seed);
        Ok(Plan {
            state,
            action,
            info_sha256: sha256_hex(&info_bytes),
            stats_sha256,
            norm_bytes,
            norm_sha256,
            state_norm,
            action_norm,
            cameras,
            camera_keys,
            episodes,
            train_count: train.len(),
            validation: validation.into_iter().collect(),
        })
    }
}

/// A float vector feature of the frame dataset: its dimension and names.
fn vector_feature(
    ds: &Dataset,
    key: &str,
) -> std::result::Result<(usize, Vec<String>), ChunkError> {
    let f = ds
        .info()
        .features
        .get(key)
        .filter(|f| matches!(f.dtype.as_str(), "float32" | "float64") && f.shape.len() == 1)
        .ok_or_else(|| ChunkError::MissingFeature(key.to_string()))?;
    let dim = f.shape[0] as usize;
    if dim == 0 {
        return Err(ChunkError::MissingFeature(key.to_string()));
    }
    let names = f
        .name_list()
        .filter(|n| n.len() == dim)
        .unwrap_or_else(|| (0..dim).map(|i| format!("{key}.{i}")).collect());
    Ok((dim, names))
}

/// What [`write_rows`] wrote.
struct WrittenRows {
    /// Episodes per split (train, validation), in row order.
    order: [Vec<u64>; 2],
    /// Data files per split.
    files: DataFiles,
    /// Rows in all.
    rows: u64,
}

/// Writes the rows of every episode, in the source's file order, into its split's data
/// files under `root`: one row group per episode, as in the frame dataset.
fn write_rows(
    ds: &Dataset,
    plan: &Plan,
    root: &Path,
    o: &ChunkOptions,
) -> std::result::Result<WrittenRows, ChunkError> {
    let schema = chunk_schema(o.horizon, o.max_dim, &plan.camera_keys);
    let props = chunk_properties(&plan.camera_keys)?;
    let shape = RowShape {
        horizon: o.horizon,
        max_dim: o.max_dim,
    };
    let mut writers = [
        SplitWriter::new(Split::Train),
        SplitWriter::new(Split::Validation),
    ];
    let mut order: [Vec<u64>; 2] = [Vec::new(), Vec::new()];
    let data_dir = layout::join(ds.root(), layout::DATA_DIR);
    let batch_rows = (BATCH_ACTION_BYTES / (o.horizon * o.max_dim * 4)).max(1);
    let mut rows = 0u64;
    for ep in ds.read_episodes(ReadOptions {
        images: !plan.camera_keys.is_empty(),
        videos: crate::reader::VideoFrames::Units,
    }) {
        let ep = ep?;
        let n = ep.len();
        let episode_rows = EpisodeRows::new(
            &ep,
            (&plan.state_norm, &plan.action_norm),
            ds.tasks(),
            &plan.camera_keys,
            o.max_dim,
            &data_dir,
        )?;
        let s = usize::from(plan.validation.contains(&ep.episode_index));
        order[s].push(ep.episode_index);
        let w = &mut writers[s];
        let file = w.file_for(root, n as u64, o.data_files_size_in_mb, &schema, &props)?;
        let mut start = 0;
        while start < n {
            let end = (start + batch_rows).min(n);
            let batch = episode_rows.batch(start..end, shape, &schema, root)?;
            file.write(&batch).map_err(|e| Error::parquet(root, e))?;
            start = end;
        }
        // One row group per episode, as in the frame dataset.
        file.flush().map_err(|err| Error::parquet(w.path(), err))?;
        w.rows_done(n as u64);
        rows += n as u64;
    }
    for w in &mut writers {
        w.close()?;
    }
    let [train, validation] = &writers;
    Ok(WrittenRows {
        order,
        files: DataFiles {
            train: train.files().to_vec(),
            validation: validation.files().to_vec(),
        },
        rows,
    })
}

/// Episodes the reader yielded are exactly the table's (it checks lengths); a table episode
/// never read means its data file lacks it.
fn check_every_episode_written(
    ds: &Dataset,
    plan: &Plan,
    written: &WrittenRows,
) -> std::result::Result<(), ChunkError> {
    let seen: BTreeSet<u64> = written.order.iter().flatten().copied().collect();
    if let Some(e) = plan.episodes.iter().find(|e| !seen.contains(e)) {
        return Err(Error::format(
            layout::join(ds.root(), layout::DATA_DIR),
            format!("episode {e} of the episodes table has no rows"),
        )
        .into());
    }
    debug_assert_eq!(written.order[0].len(), plan.train_count);
    Ok(())
}

/// Dimensions with `q99 − q01 < 1e-6`, which normalize to 0.
fn degenerate_dims(n: &Normalizer) -> Vec<usize> {
    (0..n.dims())
        .filter(|&d| quovla_stats::is_degenerate(n.q01[d], n.q99[d]))
        .collect()
}

/// `meta/chunk_info.json` of the rows written.
fn chunk_info(
    ds: &Dataset,
    source: &Path,
    plan: &Plan,
    written: &WrittenRows,
    o: &ChunkOptions,
) -> std::result::Result<ChunkInfo, ChunkError> {
    let abs_source = std::path::absolute(source).map_err(|e| Error::io(source, e))?;
    let [train_order, val_order] = &written.order;
    Ok(ChunkInfo {
        format: CHUNK_FORMAT.into(),
        format_version: CHUNK_FORMAT_VERSION,
        fps: ds.info().fps,
        robot_type: ds.info().robot_type.clone(),
        horizon: o.horizon,
        max_dim: o.max_dim,
        total_episodes: plan.episodes.len() as u64,
        total_rows: written.rows,
        state: VectorMeta {
            source_key: STATE_KEY.into(),
            dim: plan.state.0,
            names: plan.state.1.clone(),
            degenerate_dims: degenerate_dims(&plan.state_norm),
        },
        actions: VectorMeta {
            source_key: ACTION_KEY.into(),
            dim: plan.action.0,
            names: plan.action.1.clone(),
            degenerate_dims: degenerate_dims(&plan.action_norm),
        },
        cameras: plan.camera_keys.clone(),
        tasks: ds.tasks().to_vec(),
        normalization: NormalizationMeta {
            method: "quantile".into(),
            clip: false,
            norm_stats_path: CHUNK_NORM_STATS_PATH.into(),
            norm_stats_sha256: plan.norm_sha256.clone(),
            stats_origin: o.stats.name().into(),
        },
        split: SplitMeta {
            method: SPLIT_METHOD.into(),
            seed: o.seed,
            val_fraction: o.val_fraction,
            train: train_order.clone(),
            validation: val_order.clone(),
        },
        source: SourceMeta {
            path: abs_source.to_string_lossy().into_owned(),
            info_sha256: plan.info_sha256.clone(),
            stats_sha256: plan.stats_sha256.clone(),
            total_episodes: ds.info().total_episodes,
            total_frames: ds.info().total_frames,
        },
        data_files_size_in_mb: o.data_files_size_in_mb,
        data_files: written.files.clone(),
        features: chunk_features(o.horizon, o.max_dim, &plan.cameras),
    })
}

/// Bytes of the files `files` (relative to `root`) together.
fn bytes_of(root: &Path, files: &[String]) -> Result<u64> {
    let mut bytes = 0;
    for f in files {
        let p = layout::join(root, f);
        bytes += std::fs::metadata(&p).map_err(|e| Error::io(&p, e))?.len();
    }
    Ok(bytes)
}
