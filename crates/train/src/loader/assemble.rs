//! A batch from loaded row groups: the vectors copied row by row, and every (sample, camera)
//! image decoded, resized and (when training) augmented in parallel, each with its own
//! [`Rng`] derived from its position, so the thread schedule changes nothing.

use std::collections::HashMap;
use std::sync::Arc;

use quovla_model::Rng;
use rayon::prelude::*;

use super::batch::HostBatch;
use super::images::process_image;
use super::source::{GroupData, RowRef, Source};
use crate::config::AugmentConfig;
use crate::error::{Error, Result};

impl Source {
    /// Builds the host-side batch of `refs` from loaded groups.
    pub(super) fn assemble(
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
