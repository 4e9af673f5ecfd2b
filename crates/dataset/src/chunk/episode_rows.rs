//! One episode of the frame dataset as chunk rows: its states and actions normalized and
//! padded, its prompts looked up, and, batch by batch, the Arrow record batch of its rows
//! with each row's action window and pad mask cut out.

use std::ops::Range;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BinaryArray, BooleanArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch,
    StringArray, StructArray,
};
use arrow_schema::{DataType, Field, SchemaRef};
use bytes::Bytes;
use quovla_stats::Normalizer;

use super::error::ChunkError;
use super::normalize::{check_finite, normalize_rows};
use super::schema::{image_fields, vector_type};
use crate::error::{Error, Result};
use crate::reader::EpisodeData;
use crate::spec::{ACTION_KEY, STATE_KEY};

/// The action chunk of rows `rows` of an episode whose normalized, padded actions are
/// `norm` (`len × max_dim`): row `t` gets actions `t … t + horizon − 1`, the last action
/// repeated past the end, and the pad mask. Shared by the writer and the validator.
pub fn action_windows(
    norm: &[f32],
    max_dim: usize,
    horizon: usize,
    rows: Range<usize>,
) -> (Vec<f32>, Vec<bool>) {
    let len = norm.len() / max_dim.max(1);
    let mut actions = Vec::with_capacity(rows.len() * horizon * max_dim);
    let mut pad = Vec::with_capacity(rows.len() * horizon);
    for t in rows {
        for k in 0..horizon {
            let s = (t + k).min(len.saturating_sub(1));
            actions.extend_from_slice(&norm[s * max_dim..(s + 1) * max_dim]);
            pad.push(t + k >= len);
        }
    }
    (actions, pad)
}

/// The shape of the rows: actions per row and padded width.
#[derive(Debug, Clone, Copy)]
pub(super) struct RowShape {
    /// Actions per row.
    pub(super) horizon: usize,
    /// Width state and actions are padded to.
    pub(super) max_dim: usize,
}

/// What every row of an episode needs beyond the frame data, computed once per episode.
pub(super) struct EpisodeRows<'a> {
    episode: &'a EpisodeData,
    /// `len × max_dim` normalized, padded states.
    state: Vec<f32>,
    /// `len × max_dim` normalized, padded actions; the windows are cut per batch.
    actions: Vec<f32>,
    /// The task prompt of each frame.
    prompts: Vec<&'a str>,
    /// Encoded frames per camera (a video feature's as frame units).
    images: Vec<&'a [Bytes]>,
}

impl<'a> EpisodeRows<'a> {
    /// Checks the episode's state and action are finite, normalizes and pads them, looks up
    /// each frame's prompt in `tasks`, and finds the `cameras`. `data_dir` names the frame
    /// dataset's data in errors.
    pub(super) fn new(
        episode: &'a EpisodeData,
        normalizers: (&Normalizer, &Normalizer),
        tasks: &'a [String],
        cameras: &[String],
        max_dim: usize,
        data_dir: &Path,
    ) -> std::result::Result<EpisodeRows<'a>, ChunkError> {
        let e = episode.episode_index;
        check_finite(episode, STATE_KEY)?;
        check_finite(episode, ACTION_KEY)?;
        let missing = |k: &str| Error::format(data_dir, format!("episode {e}: no {k} column"));
        let state = episode.state().ok_or_else(|| missing(STATE_KEY))?;
        let action = episode.action().ok_or_else(|| missing(ACTION_KEY))?;
        let bad_dim =
            |k: &str, m: String| Error::format(data_dir, format!("episode {e}: {k}: {m}"));
        let (state_norm, action_norm) = normalizers;
        let state = normalize_rows(state_norm, &state.values, max_dim)
            .map_err(|m| bad_dim(STATE_KEY, m))?;
        let actions = normalize_rows(action_norm, &action.values, max_dim)
            .map_err(|m| bad_dim(ACTION_KEY, m))?;
        let prompts: Vec<&str> = episode
            .task_index
            .iter()
            .enumerate()
            .map(|(f, &t)| {
                usize::try_from(t)
                    .ok()
                    .and_then(|i| tasks.get(i))
                    .map(String::as_str)
                    .ok_or(ChunkError::Task {
                        episode: e,
                        frame: f,
                        task_index: t,
                        tasks: tasks.len(),
                    })
            })
            .collect::<std::result::Result<_, _>>()?;
        let images: Vec<&[Bytes]> = cameras
            .iter()
            .map(|k| {
                episode
                    .images(k)
                    .map(|i| i.frames.as_slice())
                    .ok_or_else(|| missing(k))
            })
            .collect::<Result<_>>()?;
        Ok(EpisodeRows {
            episode,
            state,
            actions,
            prompts,
            images,
        })
    }

    /// The record batch of rows `r` of the episode, in `schema`'s column order. `root` names
    /// the chunk dataset in errors.
    pub(super) fn batch(
        &self,
        r: Range<usize>,
        shape: RowShape,
        schema: &SchemaRef,
        root: &Path,
    ) -> Result<RecordBatch> {
        let ep = self.episode;
        let RowShape { horizon, max_dim } = shape;
        let (actions, pad) = action_windows(&self.actions, max_dim, horizon, r.clone());
        let arrow_err = |err| Error::arrow(root, err);
        let mut cols: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from(vec![ep.episode_index as i64; r.len()])),
            Arc::new(Int64Array::from(ep.frame_index[r.clone()].to_vec())),
            Arc::new(Int64Array::from(ep.index[r.clone()].to_vec())),
            Arc::new(Int64Array::from(ep.task_index[r.clone()].to_vec())),
            Arc::new(Float32Array::from(ep.timestamps[r.clone()].to_vec())),
            Arc::new(StringArray::from_iter_values(
                self.prompts[r.clone()].iter(),
            )),
            Arc::new(
                float_vectors(
                    self.state[r.start * max_dim..r.end * max_dim].to_vec(),
                    max_dim,
                )
                .map_err(arrow_err)?,
            ),
        ];
        let inner = float_vectors(actions, max_dim).map_err(arrow_err)?;
        cols.push(Arc::new(
            FixedSizeListArray::try_new(
                Arc::new(Field::new("item", vector_type(max_dim), false)),
                horizon as i32,
                Arc::new(inner),
                None,
            )
            .map_err(arrow_err)?,
        ));
        cols.push(Arc::new(
            FixedSizeListArray::try_new(
                Arc::new(Field::new("item", DataType::Boolean, false)),
                horizon as i32,
                Arc::new(BooleanArray::from(pad)),
                None,
            )
            .map_err(arrow_err)?,
        ));
        for frames in &self.images {
            let frames = &frames[r.clone()];
            let st = StructArray::try_new(
                image_fields(),
                vec![
                    Arc::new(BinaryArray::from_iter_values(
                        frames.iter().map(|b| b.as_ref()),
                    )),
                    Arc::new(StringArray::from(image_paths(r.clone(), frames))),
                ],
                None,
            )
            .map_err(arrow_err)?;
            cols.push(Arc::new(st));
        }
        RecordBatch::try_new(schema.clone(), cols).map_err(arrow_err)
    }
}

/// `frame-NNNNNN.jpg`, `.png` or `.qvf` (a video frame unit) per frame, by the magic bytes, as
/// the frame dataset names them.
fn image_paths(rows: Range<usize>, frames: &[Bytes]) -> Vec<String> {
    rows.zip(frames)
        .map(|(t, b)| {
            let ext = if b.starts_with(&[0xFF, 0xD8]) {
                "jpg"
            } else if quovla_video::is_frame_unit(b) {
                "qvf"
            } else {
                "png"
            };
            format!("frame-{t:06}.{ext}")
        })
        .collect()
}

/// `values.len() / dim` rows of `dim` float32 values, as a fixed-size list array.
fn float_vectors(
    values: Vec<f32>,
    dim: usize,
) -> std::result::Result<FixedSizeListArray, arrow_schema::ArrowError> {
    FixedSizeListArray::try_new(
        Arc::new(Field::new("item", DataType::Float32, false)),
        dim as i32,
        Arc::new(Float32Array::from(values)),
        None,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_repeat_the_last_action() {
        // 3 frames of 1-d actions padded to 2, horizon 4.
        let norm = [1.0, 0.0, 2.0, 0.0, 3.0, 0.0];
        let (a, p) = action_windows(&norm, 2, 4, 1..3);
        assert_eq!(
            a,
            vec![2.0, 0.0, 3.0, 0.0, 3.0, 0.0, 3.0, 0.0, 3.0, 0.0, 3.0, 0.0, 3.0, 0.0, 3.0, 0.0]
        );
        assert_eq!(p, vec![false, false, true, true, false, true, true, true]);
    }
}
