//! [`ValidationLoader`]: the validation split in file order, without augmentation, the last
//! partial batch kept; an iterator of batches.

use std::path::Path;

use candle_core::Device;
use quovla_dataset::{ChunkDataset, Split};

use super::batch::{Batch, DataShape};
use super::cache::{last_uses, Cache};
use super::options::LoaderOptions;
use super::order::sequential_order;
use super::source::{guarded, RowRef, Source};
use crate::error::{Error, Result};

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
