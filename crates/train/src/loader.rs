//! Batches from a chunk dataset (docs/chunk-dataset.md) for training and validation.
//!
//! **Order.** An index of every row — (data file, row group, row) — is built once from the
//! Parquet footers. Each training epoch's order is a pure function of (seed, epoch) and that
//! index, a *block shuffle*: the row groups (one per episode) are put in a random order, taken
//! in that order into windows of at least `shuffle_buffer` rows, and the rows of each window
//! are shuffled. So every row appears once per epoch, a batch mixes rows of several episodes,
//! and only the row groups of one or two windows are in memory at a time (their encoded
//! images included; decoded images exist only for the batch being built). A row group is
//! dropped as soon as the batch holding its last row of the epoch is built. The last partial
//! batch of an epoch is dropped; epochs follow one another forever.
//!
//! **Resuming.** [`LoaderState`] (`epoch`, `cursor` = batches already taken in that epoch) is
//! all the position there is: the order is recomputed from it, and augmentation draws from an
//! [`Rng`] derived from (seed, epoch, position in the epoch, camera), not from a running
//! stream, so a resumed loader yields exactly the batches an uninterrupted one would, and
//! images decoded in parallel get the same draws whatever the thread schedule.
//!
//! **Images** (openpi's `preprocess_observation`, following its PyTorch port
//! `preprocessing_pytorch.py`, with per-image draws as its JAX version's `vmap`): decode
//! PNG/JPEG, `resize_with_pad` to the model's square side, to `[0, 1]`; when training,
//! cameras other than wrist cameras get a random crop of `⌊crop_scale·side⌋` per side resized
//! back bilinearly and a rotation by an angle from `±rotate_deg` about the centre (bilinear,
//! black outside); every camera gets brightness `x·f`, contrast `(x − mean)·f + mean` (mean over
//! the image) and saturation `gray + (x − gray)·f` (gray: the mean of the channels), each `f`
//! uniform in `1 ± amount`, then clamping to `[0, 1]`. Finally `x·2 − 1`, channels first. A
//! row without an image for a camera (a null cell) gets a black image (−1) and mask `false`.
//!
//! A background thread prepares up to `prefetch` batches ahead of [`TrainLoader::next_batch`].

use std::collections::HashMap;
use std::fs::File;
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use candle_core::{Device, Tensor};
use parquet::arrow::arrow_reader::{
    ArrowReaderMetadata, ArrowReaderOptions, ParquetRecordBatchReaderBuilder,
};
use parquet::arrow::ProjectionMask;
use quovla_dataset::chunk::{ACTIONS_COLUMN, PAD_COLUMN, PROMPT_COLUMN, STATE_COLUMN};
use quovla_dataset::{ChunkDataset, ChunkInfo, Split};
use quovla_model::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::{short_camera_name, AugmentConfig, TrainConfig};
use crate::error::{CandleExt, Error, Result};

/// Where a training loader stands: the next batch is batch `cursor` of epoch `epoch`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct LoaderState {
    /// Epochs completed.
    pub epoch: u64,
    /// Batches already taken in this epoch.
    pub cursor: u64,
}

/// How a loader reads (see [`LoaderOptions::from_config`]).
#[derive(Debug, Clone, PartialEq)]
pub struct LoaderOptions {
    /// Samples per batch.
    pub batch_size: usize,
    /// Seed of the order and the augmentation.
    pub seed: u64,
    /// Camera columns (`observation.images.<name>`), in image-slot order.
    pub cameras: Vec<String>,
    /// Square side images are resized (with padding) to.
    pub image_size: u32,
    /// Training augmentation; `None`: none. Validation never augments.
    pub augment: Option<AugmentConfig>,
    /// Rows shuffled together (see the module doc).
    pub shuffle_buffer: usize,
    /// Batches prepared ahead.
    pub prefetch: usize,
}

impl LoaderOptions {
    /// The options of a train config for a chunk dataset (cameras resolved against it).
    pub fn from_config(config: &TrainConfig, info: &ChunkInfo) -> Result<LoaderOptions> {
        Ok(LoaderOptions {
            batch_size: config.batch_size,
            seed: config.seed,
            cameras: resolve_cameras(config.cameras.as_deref(), info)?,
            image_size: config.image_size(),
            augment: config.augment.enabled.then(|| config.augment.clone()),
            shuffle_buffer: config.loader.shuffle_buffer,
            prefetch: config.loader.prefetch,
        })
    }
}

/// The camera columns for the config's `cameras` (short names or column names; `None`: all
/// of the dataset's, in its order). An unknown camera is an error naming `cameras[i]`.
pub fn resolve_cameras(requested: Option<&[String]>, info: &ChunkInfo) -> Result<Vec<String>> {
    let Some(requested) = requested else {
        return Ok(info.cameras.clone());
    };
    requested
        .iter()
        .enumerate()
        .map(|(i, r)| {
            info.cameras
                .iter()
                .find(|c| c.as_str() == r || short_camera_name(c) == short_camera_name(r))
                .cloned()
                .ok_or_else(|| {
                    let have: Vec<&str> =
                        info.cameras.iter().map(|c| short_camera_name(c)).collect();
                    Error::Options(format!(
                        "cameras[{i}]: {r:?} is not a camera of the chunk dataset (it has: {})",
                        if have.is_empty() {
                            "none".to_string()
                        } else {
                            have.join(", ")
                        }
                    ))
                })
        })
        .collect()
}

/// Shapes of the batches a loader yields.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataShape {
    /// Actions per sample (H).
    pub horizon: usize,
    /// Padded width of state and actions (D).
    pub max_dim: usize,
    /// Real (unpadded) state dimensions: the first `state_dim` of `max_dim`.
    pub state_dim: usize,
    /// Real action dimensions.
    pub action_dim: usize,
    /// Camera columns, in image-slot order.
    pub cameras: Vec<String>,
    /// Square image side.
    pub image_size: u32,
}

/// One batch, as the model takes it.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Per camera (slot order): `[B, 3, H, W]` float32 in `[-1, 1]`.
    pub images: Vec<Tensor>,
    /// Per camera, per sample: whether the image is present.
    pub image_masks: Vec<Vec<bool>>,
    /// `[B, max_dim]` float32, normalized, zero-padded.
    pub state: Tensor,
    /// `[B, horizon, max_dim]` float32, normalized, zero-padded.
    pub actions: Tensor,
    /// `[B, horizon]` float32, 1.0 where the step is past the episode end.
    pub action_is_pad: Tensor,
    /// Task prompts.
    pub prompts: Vec<String>,
    /// `episode_index` per sample.
    pub episode_index: Vec<i64>,
    /// `frame_index` per sample.
    pub frame_index: Vec<i64>,
}

impl Batch {
    /// Samples in the batch.
    pub fn len(&self) -> usize {
        self.prompts.len()
    }

    /// True for an empty batch (never yielded).
    pub fn is_empty(&self) -> bool {
        self.prompts.is_empty()
    }
}

// --- The index and row-group reads ------------------------------------------------------------

/// One row group of one data file.
#[derive(Debug, Clone)]
struct Group {
    file: usize,
    row_group: usize,
    rows: usize,
}

/// A row: index into the groups, row within the group.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct RowRef {
    group: u32,
    row: u32,
}

/// The decoded non-image columns and the encoded images of one row group.
#[derive(Debug)]
struct GroupData {
    path: PathBuf,
    episode: Vec<i64>,
    frame: Vec<i64>,
    prompt: Vec<String>,
    state: Vec<f32>,
    actions: Vec<f32>,
    pad: Vec<bool>,
    /// Per camera, per row.
    images: Vec<Vec<Option<Vec<u8>>>>,
}

/// Everything a loader reads from: the files' footers, the row index, the shapes.
#[derive(Debug)]
struct Source {
    files: Vec<(PathBuf, ArrowReaderMetadata)>,
    groups: Vec<Group>,
    shape: DataShape,
}

/// Runs a Parquet/Arrow call that may panic on a damaged file, as an error naming the file.
fn guarded<T>(path: &Path, f: impl FnOnce() -> Result<T>) -> Result<T> {
    match std::panic::catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => {
            let what = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "a panic".into());
            Err(Error::format(path, format!("unreadable Parquet ({what})")))
        }
    }
}

impl Source {
    fn open(
        dataset: &ChunkDataset,
        split: Split,
        cameras: &[String],
        image_size: u32,
    ) -> Result<Source> {
        let info = dataset.info();
        for c in cameras {
            if !info.cameras.contains(c) {
                return Err(Error::Options(format!(
                    "camera {c:?} is not a camera column of {}",
                    dataset.root().display()
                )));
            }
        }
        if image_size == 0 {
            return Err(Error::Options("image_size must be at least 1".into()));
        }
        let mut files = Vec::new();
        let mut groups = Vec::new();
        for path in dataset.files(split) {
            let meta = guarded(&path, || {
                let f = File::open(&path).map_err(|e| Error::io(&path, e))?;
                ArrowReaderMetadata::load(&f, ArrowReaderOptions::new())
                    .map_err(|e| Error::format(&path, e.to_string()))
            })?;
            for (i, rg) in meta.metadata().row_groups().iter().enumerate() {
                let rows = usize::try_from(rg.num_rows()).unwrap_or(0);
                if rows > 0 {
                    groups.push(Group {
                        file: files.len(),
                        row_group: i,
                        rows,
                    });
                }
            }
            files.push((path, meta));
        }
        if groups.len() > u32::MAX as usize || groups.iter().any(|g| g.rows > u32::MAX as usize) {
            return Err(Error::Options(
                "too many row groups or rows for the index".into(),
            ));
        }
        Ok(Source {
            files,
            groups,
            shape: DataShape {
                horizon: info.horizon,
                max_dim: info.max_dim,
                state_dim: info.state.dim,
                action_dim: info.actions.dim,
                cameras: cameras.to_vec(),
                image_size,
            },
        })
    }

    fn total_rows(&self) -> usize {
        self.groups.iter().map(|g| g.rows).sum()
    }

    fn load_group(&self, g: usize) -> Result<GroupData> {
        let group = &self.groups[g];
        let (path, meta) = &self.files[group.file];
        guarded(path, || {
            let f = File::open(path).map_err(|e| Error::io(path, e))?;
            let builder = ParquetRecordBatchReaderBuilder::new_with_metadata(f, meta.clone());
            let mut names: Vec<&str> = vec![
                "episode_index",
                "frame_index",
                PROMPT_COLUMN,
                STATE_COLUMN,
                ACTIONS_COLUMN,
                PAD_COLUMN,
            ];
            names.extend(self.shape.cameras.iter().map(String::as_str));
            let schema = builder.schema().clone();
            let mut roots = Vec::with_capacity(names.len());
            for n in &names {
                let i = schema.index_of(n).map_err(|_| {
                    Error::format(path, format!("no column {n:?} (not a chunk data file?)"))
                })?;
                roots.push(i);
            }
            let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
            let reader = builder
                .with_row_groups(vec![group.row_group])
                .with_projection(mask)
                .with_batch_size(group.rows.max(1))
                .build()
                .map_err(|e| Error::format(path, e.to_string()))?;
            let (h, d) = (self.shape.horizon, self.shape.max_dim);
            let mut out = GroupData {
                path: path.clone(),
                episode: Vec::with_capacity(group.rows),
                frame: Vec::with_capacity(group.rows),
                prompt: Vec::with_capacity(group.rows),
                state: Vec::with_capacity(group.rows * d),
                actions: Vec::with_capacity(group.rows * h * d),
                pad: Vec::with_capacity(group.rows * h),
                images: vec![Vec::with_capacity(group.rows); self.shape.cameras.len()],
            };
            for batch in reader {
                let b: RecordBatch = batch.map_err(|e| Error::format(path, e.to_string()))?;
                let col = |n: &str| -> Result<ArrayRef> {
                    b.column_by_name(n)
                        .cloned()
                        .ok_or_else(|| Error::format(path, format!("no column {n:?}")))
                };
                out.episode
                    .extend(ints(path, "episode_index", &col("episode_index")?)?);
                out.frame
                    .extend(ints(path, "frame_index", &col("frame_index")?)?);
                out.prompt
                    .extend(strings(path, PROMPT_COLUMN, &col(PROMPT_COLUMN)?)?);
                out.state
                    .extend(fixed_floats(path, STATE_COLUMN, &col(STATE_COLUMN)?, &[d])?);
                out.actions.extend(fixed_floats(
                    path,
                    ACTIONS_COLUMN,
                    &col(ACTIONS_COLUMN)?,
                    &[h, d],
                )?);
                out.pad
                    .extend(fixed_bools(path, PAD_COLUMN, &col(PAD_COLUMN)?, h)?);
                for (c, name) in self.shape.cameras.iter().enumerate() {
                    out.images[c].extend(images(path, name, &col(name)?)?);
                }
            }
            if out.episode.len() != group.rows {
                return Err(Error::format(
                    path,
                    format!(
                        "row group {} yielded {} rows, its footer says {}",
                        group.row_group,
                        out.episode.len(),
                        group.rows
                    ),
                ));
            }
            Ok(out)
        })
    }

    /// Builds the host-side batch of `refs` from loaded groups.
    fn assemble(
        &self,
        cache: &HashMap<u32, Arc<GroupData>>,
        refs: &[RowRef],
        augment: Option<(&AugmentConfig, u64, u64, u64)>,
    ) -> Result<HostBatch> {
        let s = &self.shape;
        let (h, d) = (s.horizon, s.max_dim);
        let n = refs.len();
        let rows: Vec<(&GroupData, usize)> = refs
            .iter()
            .map(|r| {
                cache
                    .get(&r.group)
                    .map(|g| (g.as_ref(), r.row as usize))
                    .ok_or_else(|| Error::Options(format!("row group {} not loaded", r.group)))
            })
            .collect::<Result<_>>()?;
        let mut hb = HostBatch {
            images: Vec::new(),
            masks: Vec::new(),
            state: Vec::with_capacity(n * d),
            actions: Vec::with_capacity(n * h * d),
            pad: Vec::with_capacity(n * h),
            prompts: Vec::with_capacity(n),
            episode: Vec::with_capacity(n),
            frame: Vec::with_capacity(n),
        };
        for &(g, r) in &rows {
            hb.state.extend_from_slice(&g.state[r * d..(r + 1) * d]);
            hb.actions
                .extend_from_slice(&g.actions[r * h * d..(r + 1) * h * d]);
            hb.pad.extend(
                g.pad[r * h..(r + 1) * h]
                    .iter()
                    .map(|&p| if p { 1.0 } else { 0.0 }),
            );
            hb.prompts.push(g.prompt[r].clone());
            hb.episode.push(g.episode[r]);
            hb.frame.push(g.frame[r]);
        }
        let side = s.image_size as usize;
        let per = 3 * side * side;
        let ncam = s.cameras.len();
        let jobs: Vec<Result<Option<Vec<f32>>>> = (0..n * ncam)
            .into_par_iter()
            .map(|job| {
                let (b, c) = (job / ncam, job % ncam);
                let (g, r) = rows[b];
                let Some(bytes) = g.images[c][r].as_deref() else {
                    return Ok(None);
                };
                let aug = augment.map(|(cfg, seed, epoch, first)| {
                    let rng = Rng::derive(
                        seed,
                        &format!("quovla-train.augment.{epoch}.{}.{c}", first + b as u64),
                    );
                    (cfg, cfg.is_wrist(&s.cameras[c]), rng)
                });
                process_image(bytes, s.image_size, aug)
                    .map(Some)
                    .map_err(|message| Error::Row {
                        path: g.path.clone(),
                        episode: g.episode[r],
                        frame: g.frame[r],
                        message: format!("{}: {message}", s.cameras[c]),
                    })
            })
            .collect();
        hb.images = vec![Vec::with_capacity(n * per); ncam];
        hb.masks = vec![Vec::with_capacity(n); ncam];
        for (job, img) in jobs.into_iter().enumerate() {
            let c = job % ncam;
            match img? {
                Some(px) => {
                    hb.images[c].extend_from_slice(&px);
                    hb.masks[c].push(true);
                }
                None => {
                    let len = hb.images[c].len();
                    hb.images[c].resize(len + per, -1.0);
                    hb.masks[c].push(false);
                }
            }
        }
        Ok(hb)
    }
}

/// A batch before it becomes tensors.
#[derive(Debug)]
struct HostBatch {
    images: Vec<Vec<f32>>,
    masks: Vec<Vec<bool>>,
    state: Vec<f32>,
    actions: Vec<f32>,
    pad: Vec<f32>,
    prompts: Vec<String>,
    episode: Vec<i64>,
    frame: Vec<i64>,
}

impl HostBatch {
    fn into_batch(self, shape: &DataShape, device: &Device) -> Result<Batch> {
        let n = self.prompts.len();
        let side = shape.image_size as usize;
        let (h, d) = (shape.horizon, shape.max_dim);
        let images = self
            .images
            .into_iter()
            .zip(&shape.cameras)
            .map(|(px, c)| {
                Tensor::from_vec(px, (n, 3, side, side), device).ctx(|| format!("images of {c}"))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Batch {
            images,
            image_masks: self.masks,
            state: Tensor::from_vec(self.state, (n, d), device).ctx(|| "state".into())?,
            actions: Tensor::from_vec(self.actions, (n, h, d), device).ctx(|| "actions".into())?,
            action_is_pad: Tensor::from_vec(self.pad, (n, h), device)
                .ctx(|| "action_is_pad".into())?,
            prompts: self.prompts,
            episode_index: self.episode,
            frame_index: self.frame,
        })
    }
}

/// Loaded row groups, dropped after their last use.
#[derive(Debug, Default)]
struct Cache {
    groups: HashMap<u32, Arc<GroupData>>,
}

impl Cache {
    /// Loads (in parallel) the groups `refs` need that are not held yet.
    fn fill(&mut self, source: &Source, refs: &[RowRef]) -> Result<()> {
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
    fn evict(&mut self, last_use: &[usize], position: usize) {
        self.groups.retain(|g, _| last_use[*g as usize] >= position);
    }
}

/// Position (in `order`) of the last row of each group.
fn last_uses(order: &[RowRef], groups: usize) -> Vec<usize> {
    let mut last = vec![0usize; groups];
    for (i, r) in order.iter().enumerate() {
        last[r.group as usize] = i;
    }
    last
}

/// The block-shuffled order of one epoch (see the module doc).
fn epoch_order(groups: &[Group], seed: u64, epoch: u64, shuffle_buffer: usize) -> Vec<RowRef> {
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
fn sequential_order(groups: &[Group]) -> Vec<RowRef> {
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

// --- Training loader ---------------------------------------------------------------------------

/// The training loader: shuffled, augmented, endless, with a prefetch thread.
pub struct TrainLoader {
    shape: DataShape,
    device: Device,
    state: LoaderState,
    batches_per_epoch: u64,
    rx: Option<Receiver<Result<HostBatch>>>,
    worker: Option<std::thread::JoinHandle<()>>,
    failed: bool,
}

impl std::fmt::Debug for TrainLoader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrainLoader")
            .field("shape", &self.shape)
            .field("state", &self.state)
            .field("batches_per_epoch", &self.batches_per_epoch)
            .finish()
    }
}

impl TrainLoader {
    /// A loader over the training split that starts at `state` (default: the beginning) and
    /// builds its tensors on `device`. Fails when the split has fewer rows than a batch.
    pub fn new(
        dataset: &ChunkDataset,
        options: LoaderOptions,
        state: LoaderState,
        device: &Device,
    ) -> Result<TrainLoader> {
        if options.batch_size == 0 || options.shuffle_buffer == 0 || options.prefetch == 0 {
            return Err(Error::Options(
                "batch_size, shuffle_buffer and prefetch must be at least 1".into(),
            ));
        }
        let source = Arc::new(Source::open(
            dataset,
            Split::Train,
            &options.cameras,
            options.image_size,
        )?);
        let total = source.total_rows();
        let bpe = (total / options.batch_size) as u64;
        if bpe == 0 {
            return Err(Error::Options(format!(
                "the training split of {} has {total} rows, fewer than batch_size {}",
                dataset.root().display(),
                options.batch_size
            )));
        }
        if state.cursor >= bpe {
            return Err(Error::Options(format!(
                "loader cursor {} is past the {bpe} batches of an epoch (a different dataset or batch size?)",
                state.cursor
            )));
        }
        let shape = source.shape.clone();
        let (tx, rx) = sync_channel(options.prefetch);
        let worker = std::thread::Builder::new()
            .name("quovla-loader".into())
            .spawn(move || {
                let b = options.batch_size;
                let mut st = state;
                loop {
                    let order = epoch_order(
                        &source.groups,
                        options.seed,
                        st.epoch,
                        options.shuffle_buffer,
                    );
                    let last = last_uses(&order, source.groups.len());
                    let mut cache = Cache::default();
                    while st.cursor < bpe {
                        let start = st.cursor as usize * b;
                        let refs = &order[start..start + b];
                        let r = guarded(Path::new("<loader>"), || {
                            cache.fill(&source, refs)?;
                            let aug = options
                                .augment
                                .as_ref()
                                .map(|a| (a, options.seed, st.epoch, start as u64));
                            source.assemble(&cache.groups, refs, aug)
                        });
                        cache.evict(&last, start + b);
                        let stop = r.is_err();
                        if tx.send(r).is_err() || stop {
                            return;
                        }
                        st.cursor += 1;
                    }
                    st = LoaderState {
                        epoch: st.epoch + 1,
                        cursor: 0,
                    };
                }
            })
            .map_err(|e| Error::io("<loader thread>", e))?;
        Ok(TrainLoader {
            shape,
            device: device.clone(),
            state,
            batches_per_epoch: bpe,
            rx: Some(rx),
            worker: Some(worker),
            failed: false,
        })
    }

    /// The next batch. After an error every later call fails too.
    pub fn next_batch(&mut self) -> Result<Batch> {
        if self.failed {
            return Err(Error::Options("the loader failed before".into()));
        }
        let got = self.rx.as_ref().map(|rx| rx.recv());
        let host = match got {
            Some(Ok(Ok(h))) => h,
            Some(Ok(Err(e))) => {
                self.failed = true;
                return Err(e);
            }
            _ => {
                self.failed = true;
                return Err(Error::Options("the loader thread stopped".into()));
            }
        };
        let batch = host.into_batch(&self.shape, &self.device)?;
        self.state.cursor += 1;
        if self.state.cursor == self.batches_per_epoch {
            self.state = LoaderState {
                epoch: self.state.epoch + 1,
                cursor: 0,
            };
        }
        Ok(batch)
    }

    /// The position of the next batch (what a checkpoint saves).
    pub fn state(&self) -> LoaderState {
        self.state
    }

    /// Full batches per epoch (the last partial one is dropped).
    pub fn batches_per_epoch(&self) -> u64 {
        self.batches_per_epoch
    }

    /// Shapes of the batches, real state and action dims included.
    pub fn shape(&self) -> &DataShape {
        &self.shape
    }
}

impl Drop for TrainLoader {
    fn drop(&mut self) {
        // Dropping the receiver makes the worker's next send fail, so it returns.
        self.rx = None;
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

// --- Validation loader -------------------------------------------------------------------------

/// The validation split in file order, without augmentation; the last partial batch is kept.
/// An iterator of batches.
#[derive(Debug)]
pub struct ValidationLoader {
    source: Source,
    device: Device,
    batch_size: usize,
    order: Vec<RowRef>,
    last: Vec<usize>,
    cache: Cache,
    next: usize,
    batches: usize,
    taken: usize,
}

impl ValidationLoader {
    /// At most `max_batches` batches (`None`: the whole split) of `options.batch_size` rows.
    /// `options.augment`, `shuffle_buffer` and `prefetch` are not used.
    pub fn new(
        dataset: &ChunkDataset,
        options: &LoaderOptions,
        max_batches: Option<usize>,
        device: &Device,
    ) -> Result<ValidationLoader> {
        if options.batch_size == 0 {
            return Err(Error::Options("batch_size must be at least 1".into()));
        }
        let source = Source::open(
            dataset,
            Split::Validation,
            &options.cameras,
            options.image_size,
        )?;
        let order = sequential_order(&source.groups);
        let last = last_uses(&order, source.groups.len());
        let all = order.len().div_ceil(options.batch_size);
        Ok(ValidationLoader {
            source,
            device: device.clone(),
            batch_size: options.batch_size,
            order,
            last,
            cache: Cache::default(),
            next: 0,
            batches: max_batches.map_or(all, |m| m.min(all)),
            taken: 0,
        })
    }

    /// Batches this loader yields in all.
    pub fn num_batches(&self) -> usize {
        self.batches
    }

    /// Shapes of the batches.
    pub fn shape(&self) -> &DataShape {
        &self.source.shape
    }

    fn step(&mut self) -> Result<Batch> {
        let end = (self.next + self.batch_size).min(self.order.len());
        let refs = &self.order[self.next..end];
        let source = &self.source;
        let cache = &mut self.cache;
        let host = guarded(Path::new("<validation loader>"), || {
            cache.fill(source, refs)?;
            source.assemble(&cache.groups, refs, None)
        })?;
        self.cache.evict(&self.last, end);
        self.next = end;
        host.into_batch(&self.source.shape, &self.device)
    }
}

impl Iterator for ValidationLoader {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Result<Batch>> {
        if self.taken >= self.batches {
            return None;
        }
        self.taken += 1;
        let r = self.step();
        if r.is_err() {
            self.taken = self.batches;
        }
        Some(r)
    }
}

// --- Column decoding ---------------------------------------------------------------------------

fn ints(path: &Path, name: &str, a: &ArrayRef) -> Result<Vec<i64>> {
    if a.null_count() > 0 {
        return Err(Error::format(path, format!("column {name:?} has nulls")));
    }
    match a.data_type() {
        DataType::Int64 => Ok(a.as_primitive::<Int64Type>().values().to_vec()),
        DataType::Int32 => Ok(a
            .as_primitive::<Int32Type>()
            .values()
            .iter()
            .map(|&v| i64::from(v))
            .collect()),
        t => Err(Error::format(
            path,
            format!("column {name:?} is {t}, expected int64"),
        )),
    }
}

fn strings(path: &Path, name: &str, a: &ArrayRef) -> Result<Vec<String>> {
    if a.null_count() > 0 {
        return Err(Error::format(path, format!("column {name:?} has nulls")));
    }
    let own = |it: &mut dyn Iterator<Item = Option<&str>>| -> Vec<String> {
        it.map(|s| s.unwrap_or_default().to_owned()).collect()
    };
    match a.data_type() {
        DataType::Utf8 => Ok(own(&mut a.as_string::<i32>().iter())),
        DataType::LargeUtf8 => Ok(own(&mut a.as_string::<i64>().iter())),
        DataType::Utf8View => Ok(own(&mut a.as_string_view().iter())),
        t => Err(Error::format(
            path,
            format!("column {name:?} is {t}, expected strings"),
        )),
    }
}

/// The flattened child values of nested fixed-size lists of `shape`.
fn flatten_fixed(path: &Path, name: &str, a: &ArrayRef, shape: &[usize]) -> Result<ArrayRef> {
    let bad = |what: String| Error::format(path, format!("column {name:?}: {what}"));
    let mut arr = a.clone();
    for &n in shape {
        if arr.null_count() > 0 {
            return Err(bad("has nulls".into()));
        }
        match arr.data_type() {
            DataType::FixedSizeList(_, m) if *m as usize == n => {
                let l = arr.as_fixed_size_list();
                arr = l.values().slice(l.offset() * n, l.len() * n);
            }
            t => return Err(bad(format!("is {t}, expected a fixed-size list of {n}"))),
        }
    }
    if arr.null_count() > 0 {
        return Err(bad("has null values".into()));
    }
    Ok(arr)
}

fn fixed_floats(path: &Path, name: &str, a: &ArrayRef, shape: &[usize]) -> Result<Vec<f32>> {
    let v = flatten_fixed(path, name, a, shape)?;
    match v.data_type() {
        DataType::Float32 => Ok(v
            .as_primitive::<arrow_array::types::Float32Type>()
            .values()
            .to_vec()),
        t => Err(Error::format(
            path,
            format!("column {name:?} holds {t}, expected float32"),
        )),
    }
}

fn fixed_bools(path: &Path, name: &str, a: &ArrayRef, n: usize) -> Result<Vec<bool>> {
    let v = flatten_fixed(path, name, a, &[n])?;
    match v.data_type() {
        DataType::Boolean => Ok(v.as_boolean().values().iter().collect()),
        t => Err(Error::format(
            path,
            format!("column {name:?} holds {t}, expected booleans"),
        )),
    }
}

/// An image column: `struct{bytes, path}` (or bare binary); a null cell is `None`.
fn images(path: &Path, name: &str, a: &ArrayRef) -> Result<Vec<Option<Vec<u8>>>> {
    let (bytes, outer): (ArrayRef, Option<&ArrayRef>) = match a.data_type() {
        DataType::Struct(_) => {
            let s = a.as_struct();
            let b = s.column_by_name("bytes").ok_or_else(|| {
                Error::format(path, format!("column {name:?} has no \"bytes\" field"))
            })?;
            (b.clone(), Some(a))
        }
        _ => (a.clone(), None),
    };
    let null = |i: usize| outer.is_some_and(|o| o.is_null(i)) || bytes.is_null(i);
    macro_rules! collect {
        ($arr:expr) => {{
            let arr = $arr;
            (0..arr.len())
                .map(|i| (!null(i) && !arr.value(i).is_empty()).then(|| arr.value(i).to_vec()))
                .collect()
        }};
    }
    Ok(match bytes.data_type() {
        DataType::Binary => collect!(bytes.as_binary::<i32>()),
        DataType::LargeBinary => collect!(bytes.as_binary::<i64>()),
        DataType::BinaryView => collect!(bytes.as_binary_view()),
        t => {
            return Err(Error::format(
                path,
                format!("column {name:?}: image bytes are {t}, expected binary"),
            ))
        }
    })
}

// --- Image processing --------------------------------------------------------------------------

/// An HWC float image.
#[derive(Debug, Clone, PartialEq)]
struct Image {
    w: usize,
    h: usize,
    px: Vec<f32>,
}

impl Image {
    fn at(&self, x: usize, y: usize, c: usize) -> f32 {
        self.px[(y * self.w + x) * 3 + c]
    }
}

/// What the model sees of an encoded (PNG/JPEG) camera frame at inference: decoded,
/// `resize_with_pad` to `side`, CHW values in `[-1, 1]` (no augmentation).
pub fn preprocess_image(bytes: &[u8], side: u32) -> std::result::Result<Vec<f32>, String> {
    process_image(bytes, side, None)
}

/// As [`preprocess_image`] for pixels already decoded (a policy server's arrays).
pub fn preprocess_rgb(rgb: &image::RgbImage, side: u32) -> std::result::Result<Vec<f32>, String> {
    process_rgb(rgb, side, None)
}

/// Decode, resize with padding, augment, scale: CHW values in `[-1, 1]`.
fn process_image(
    bytes: &[u8],
    side: u32,
    augment: Option<(&AugmentConfig, bool, Rng)>,
) -> std::result::Result<Vec<f32>, String> {
    use quovla_episodes::image::{decode_rgb, ImageInput};
    let rgb = decode_rgb(&ImageInput::Compressed {
        format: "",
        data: bytes,
    })
    .map_err(|e| e.to_string())?;
    process_rgb(&rgb, side, augment)
}

/// Resize with padding, augment, scale: CHW values in `[-1, 1]`.
fn process_rgb(
    rgb: &image::RgbImage,
    side: u32,
    augment: Option<(&AugmentConfig, bool, Rng)>,
) -> std::result::Result<Vec<f32>, String> {
    let rgb =
        quovla_episodes::image::resize_with_pad(rgb, side, side).map_err(|e| e.to_string())?;
    let mut img = Image {
        w: side as usize,
        h: side as usize,
        px: rgb.as_raw().iter().map(|&v| f32::from(v) / 255.0).collect(),
    };
    if let Some((cfg, wrist, mut rng)) = augment {
        img = augment_image(img, cfg, wrist, &mut rng);
    }
    Ok(to_chw_signed(&img))
}

fn to_chw_signed(img: &Image) -> Vec<f32> {
    let n = img.w * img.h;
    let mut out = vec![0f32; 3 * n];
    for (i, p) in img.px.chunks_exact(3).enumerate() {
        for c in 0..3 {
            out[c * n + i] = p[c] * 2.0 - 1.0;
        }
    }
    out
}

/// openpi's training augmentation on a `[0, 1]` HWC image (see the module doc). Draws, in
/// order: crop top, crop left, angle (all three only for non-wrist cameras), then the
/// brightness, contrast and saturation factors.
fn augment_image(mut img: Image, cfg: &AugmentConfig, wrist: bool, rng: &mut Rng) -> Image {
    if !wrist {
        let ch = ((img.h as f64 * cfg.crop_scale) as usize).max(1);
        let cw = ((img.w as f64 * cfg.crop_scale) as usize).max(1);
        let top = rng.below((img.h - ch) as u64 + 1) as usize;
        let left = rng.below((img.w - cw) as u64 + 1) as usize;
        let angle = rng.uniform_range(-cfg.rotate_deg, cfg.rotate_deg);
        if (ch, cw) != (img.h, img.w) {
            img = crop_resize(&img, top, left, ch, cw);
        }
        if angle != 0.0 {
            img = rotate(&img, angle);
        }
    }
    let brightness = rng.uniform_range(1.0 - cfg.brightness, 1.0 + cfg.brightness) as f32;
    let contrast = rng.uniform_range(1.0 - cfg.contrast, 1.0 + cfg.contrast) as f32;
    let saturation = rng.uniform_range(1.0 - cfg.saturation, 1.0 + cfg.saturation) as f32;
    color_jitter(&mut img, brightness, contrast, saturation);
    img
}

/// Crops `ch × cw` at (`top`, `left`) and resizes back to the image's size, bilinearly with
/// half-pixel centres (`interpolate(mode="bilinear", align_corners=False)`).
fn crop_resize(img: &Image, top: usize, left: usize, ch: usize, cw: usize) -> Image {
    let (w, h) = (img.w, img.h);
    let mut px = vec![0f32; w * h * 3];
    let src = |dst: usize, out: usize, inp: usize| -> (usize, usize, f32) {
        let s = ((dst as f64 + 0.5) * inp as f64 / out as f64 - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(inp - 1);
        let i1 = (i0 + 1).min(inp - 1);
        (i0, i1, (s - i0 as f64) as f32)
    };
    for y in 0..h {
        let (y0, y1, fy) = src(y, h, ch);
        for x in 0..w {
            let (x0, x1, fx) = src(x, w, cw);
            for c in 0..3 {
                let a = img.at(left + x0, top + y0, c);
                let b = img.at(left + x1, top + y0, c);
                let d = img.at(left + x0, top + y1, c);
                let e = img.at(left + x1, top + y1, c);
                let top_row = a + (b - a) * fx;
                let bottom = d + (e - d) * fx;
                px[(y * w + x) * 3 + c] = top_row + (bottom - top_row) * fy;
            }
        }
    }
    Image { w, h, px }
}

/// Rotates by `deg` degrees (counter-clockwise on screen for positive angles) about the centre:
/// each output pixel samples the input bilinearly at its rotated position; outside is black.
fn rotate(img: &Image, deg: f64) -> Image {
    let (w, h) = (img.w, img.h);
    let (sin, cos) = deg.to_radians().sin_cos();
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    let mut px = vec![0f32; w * h * 3];
    let get = |x: i64, y: i64, c: usize| -> f32 {
        if x < 0 || y < 0 || x >= w as i64 || y >= h as i64 {
            0.0
        } else {
            img.at(x as usize, y as usize, c)
        }
    };
    for y in 0..h {
        for x in 0..w {
            let (dx, dy) = (x as f64 - cx, y as f64 - cy);
            // Inverse rotation: where this output pixel comes from (y grows downwards).
            let sx = cx + dx * cos - dy * sin;
            let sy = cy + dx * sin + dy * cos;
            let (x0, y0) = (sx.floor(), sy.floor());
            let (fx, fy) = ((sx - x0) as f32, (sy - y0) as f32);
            let (x0, y0) = (x0 as i64, y0 as i64);
            for c in 0..3 {
                let a = get(x0, y0, c);
                let b = get(x0 + 1, y0, c);
                let d = get(x0, y0 + 1, c);
                let e = get(x0 + 1, y0 + 1, c);
                let t = a + (b - a) * fx;
                let u = d + (e - d) * fx;
                px[(y * w + x) * 3 + c] = t + (u - t) * fy;
            }
        }
    }
    Image { w, h, px }
}

/// Brightness, contrast, saturation, clamp (in that order).
fn color_jitter(img: &mut Image, brightness: f32, contrast: f32, saturation: f32) {
    img.px.iter_mut().for_each(|v| *v *= brightness);
    let mean =
        (img.px.iter().map(|&v| f64::from(v)).sum::<f64>() / img.px.len().max(1) as f64) as f32;
    img.px
        .iter_mut()
        .for_each(|v| *v = (*v - mean) * contrast + mean);
    for p in img.px.chunks_exact_mut(3) {
        let gray = (p[0] + p[1] + p[2]) / 3.0;
        for v in p.iter_mut() {
            *v = (gray + (*v - gray) * saturation).clamp(0.0, 1.0);
        }
    }
}

#[cfg(test)]
mod tests;
