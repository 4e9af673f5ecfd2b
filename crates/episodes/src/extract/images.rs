//! The images of decided frames: decoded, resized and encoded in parallel batches on the rayon
//! pool while the sync reads on, each message processed once however many frames use it, and
//! the results put into their frames in order (size changes and corrupt images per policy).

use std::collections::HashMap;
use std::sync::Arc;

use rayon::prelude::*;

use super::decide::DropReason;
use super::internal_error;
use super::run::Run;
use crate::config::Policy;
use crate::error::EpisodeError;
use crate::image::{process_image, EncodedImage, ImageError, ImageMsg, OutputFormat};

/// One image to process: the message, its camera's resize and output format.
type ImageWork = (Arc<ImageMsg>, Option<(u32, u32)>, OutputFormat);

/// Processes a batch's images on the current pool, in parallel.
fn process_all(work: &[ImageWork]) -> Vec<Result<EncodedImage, ImageError>> {
    work.par_iter()
        .map(|(img, resize, output)| process_image(&img.input(), *resize, *output))
        .collect()
}

/// Image batches handed to the pool and not yet applied, beyond the newest one: one more
/// batch queued keeps the pool busy while the sync reads the next.
const BATCHES_IN_FLIGHT: usize = 2;

/// What a batch sends back: its results, or the panic it ended with.
type BatchResults = std::thread::Result<Vec<Result<EncodedImage, ImageError>>>;

/// A batch of image jobs running on the pool.
pub(super) struct Batch {
    /// Its jobs, in frame order.
    jobs: Vec<Job>,
    /// Per job, its index in the batch's unique images.
    which: Vec<usize>,
    /// Where the pool sends the results of the unique images.
    results: std::sync::mpsc::Receiver<BatchResults>,
}

/// One image of one complete frame.
pub(super) struct Job {
    /// The frame (index into the segment's candidates).
    pub(super) cand: usize,
    /// The camera (index into the plan's cameras).
    pub(super) cam: usize,
    /// The camera's stream (index into the plan's streams).
    pub(super) stream: usize,
    /// The image message's log time, for errors.
    pub(super) log_t: u64,
    /// The image, detached from its chunk.
    pub(super) img: Arc<ImageMsg>,
}

impl Run<'_> {
    /// Decodes, resizes and encodes the queued images in parallel. Outside the pool's own
    /// threads the batch is handed to the pool and the sync goes on reading while it runs (at
    /// most [`BATCHES_IN_FLIGHT`] batches, their results applied in order); on a pool thread it
    /// runs in place.
    pub(super) fn run_jobs(&mut self) -> Result<(), EpisodeError> {
        let plan = self.plan;
        let Some(seg) = self.segment.as_mut() else {
            return Ok(());
        };
        let jobs = std::mem::take(&mut seg.jobs);
        seg.job_frames = 0;
        if jobs.is_empty() {
            return Ok(());
        }
        // A slow camera gives consecutive frames the same message: encode it once.
        let mut unique: Vec<ImageWork> = Vec::new();
        let mut seen: HashMap<(usize, usize), usize> = HashMap::new();
        let mut which = Vec::with_capacity(jobs.len());
        for j in &jobs {
            let key = (j.cam, Arc::as_ptr(&j.img) as usize);
            let u = *seen.entry(key).or_insert_with(|| {
                let c = &plan.cameras[j.cam];
                unique.push((j.img.clone(), c.resize, c.output));
                unique.len() - 1
            });
            which.push(u);
        }
        let in_place = match &self.pool {
            Some(pool) => pool.current_thread_index().is_some(),
            None => rayon::current_thread_index().is_some(),
        };
        if in_place {
            let results = process_all(&unique);
            return self.apply_batch(&jobs, &which, &results);
        }
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let work = move || {
            let results =
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| process_all(&unique)));
            // The receiver is gone when the extraction failed meanwhile.
            let _ = tx.send(results);
        };
        match &self.pool {
            Some(pool) => pool.spawn(work),
            None => rayon::spawn(work),
        }
        self.in_flight.push_back(Batch {
            jobs,
            which,
            results: rx,
        });
        while self.in_flight.len() > BATCHES_IN_FLIGHT {
            self.collect_batch()?;
        }
        Ok(())
    }

    /// Waits for the oldest batch in flight and applies its results.
    fn collect_batch(&mut self) -> Result<(), EpisodeError> {
        let Some(batch) = self.in_flight.pop_front() else {
            return Ok(());
        };
        let results = match batch.results.recv() {
            Ok(Ok(results)) => results,
            // The batch panicked: as if it had run in place.
            Ok(Err(panic)) => std::panic::resume_unwind(panic),
            Err(_) => {
                return Err(internal_error(
                    &self.path,
                    "an image batch ended without its results",
                ))
            }
        };
        self.apply_batch(&batch.jobs, &batch.which, &results)
    }

    /// Waits for every batch in flight.
    pub(super) fn drain_batches(&mut self) -> Result<(), EpisodeError> {
        while !self.in_flight.is_empty() {
            self.collect_batch()?;
        }
        Ok(())
    }

    /// Puts a batch's images into their candidates (in job order, so the first size seen and
    /// the first failure do not depend on timing).
    fn apply_batch(
        &mut self,
        jobs: &[Job],
        which: &[usize],
        results: &[Result<EncodedImage, ImageError>],
    ) -> Result<(), EpisodeError> {
        let plan = self.plan;
        let Some(seg) = self.segment.as_mut() else {
            return Err(internal_error(
                &self.path,
                "image results without an episode",
            ));
        };
        for (j, &u) in jobs.iter().zip(which) {
            let cand = &mut seg.candidates[j.cand];
            match &results[u] {
                Ok(enc) => {
                    let size = (enc.width, enc.height);
                    match self.camera_sizes[j.cam] {
                        None => self.camera_sizes[j.cam] = Some(size),
                        Some(prev) if prev != size => match self.policies.length_change {
                            Policy::Error => {
                                return Err(EpisodeError::LengthChange {
                                    path: self.path.clone(),
                                    topic: plan.streams[j.stream].topic.clone(),
                                    log_time_ns: j.log_t,
                                    detail: format!(
                                        "camera {}: image size changed from {}×{} to {}×{}; \
                                             set `resize` to give every frame one size",
                                        plan.cameras[j.cam].name, prev.0, prev.1, size.0, size.1
                                    ),
                                })
                            }
                            Policy::Skip => {
                                cand.drop.get_or_insert(DropReason::ImageSize(j.stream));
                                continue;
                            }
                        },
                        Some(_) => {}
                    }
                    cand.images[j.cam] = Some(enc.bytes.clone());
                }
                Err(e) => match self.policies.corrupt_image {
                    Policy::Error => {
                        return Err(EpisodeError::CorruptImage {
                            path: self.path.clone(),
                            topic: plan.streams[j.stream].topic.clone(),
                            log_time_ns: j.log_t,
                            cause: e.clone(),
                        })
                    }
                    Policy::Skip => {
                        cand.drop.get_or_insert(DropReason::CorruptImage(j.stream));
                    }
                },
            }
        }
        Ok(())
    }
}
