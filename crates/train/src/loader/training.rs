//! [`TrainLoader`]: the training split, block-shuffled per epoch, augmented, endless, with a
//! background thread preparing batches ahead; resumable from a [`LoaderState`].

use std::path::Path;
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

use candle_core::Device;
use quovla_dataset::{ChunkDataset, Split};

use super::batch::{Batch, DataShape, HostBatch};
use super::cache::{last_uses, Cache};
use super::options::{LoaderOptions, LoaderState};
use super::order::epoch_order;
use super::source::{guarded, Source};
use crate::error::{Error, Result};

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
