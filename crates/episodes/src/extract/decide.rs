//! Frame times and what each stream gives at them: the sync start (every stream has a
//! message), the grid or reference frame times that can be decided (every stream complete up
//! to them), and each stream sampled as of that time, fresh, stale or unusable.

use std::sync::Arc;

use super::images::Job;
use super::ingest::Val;
use super::run::Run;
use super::segment::Segment;
use crate::config::{ActionPlan, Plan, StreamKind};
use crate::error::EpisodeError;
use crate::image::ImageMsg;
use crate::sync::{lerp, Pick};

/// What one frame time got from one stream.
#[derive(Debug, Clone, Copy)]
pub(super) enum Age {
    /// A usable message this old, ns.
    Fresh(u64),
    /// Its latest message is older than `max_age` (its age), or there is none yet.
    Stale(Option<u64>),
    /// Its message there is unusable.
    Bad,
}

/// Why a frame time is not a kept frame; the `usize` is the stream that caused it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum DropReason {
    /// The stream's message is older than its `max_age`.
    Stale(usize),
    /// The stream's message is unusable (the kind: `length_change`, `non_finite`).
    Bad(&'static str, usize),
    /// The camera image could not be decoded or converted.
    CorruptImage(usize),
    /// The camera image has another size than the camera's first.
    ImageSize(usize),
    /// A derived action needs the next frame's state, which is not complete.
    NoNextState,
    /// A derived action at the last frame has no next state.
    LastFrame,
}

impl DropReason {
    /// The name in the report's `dropped` counts.
    pub(super) fn name(self) -> &'static str {
        match self {
            DropReason::Stale(_) => "stale",
            DropReason::Bad(kind, _) => kind,
            DropReason::CorruptImage(_) => "corrupt_image",
            DropReason::ImageSize(_) => "length_change",
            DropReason::NoNextState => "no_next_state",
            DropReason::LastFrame => "last_frame",
        }
    }

    /// The stream that caused the drop, if one did.
    pub(super) fn stream(self) -> Option<usize> {
        match self {
            DropReason::Stale(s)
            | DropReason::Bad(_, s)
            | DropReason::CorruptImage(s)
            | DropReason::ImageSize(s) => Some(s),
            DropReason::NoNextState | DropReason::LastFrame => None,
        }
    }
}

/// A frame time and what its streams gave.
#[derive(Debug)]
pub(super) struct Candidate {
    /// The frame time.
    pub(super) t: u64,
    /// Grid index (timestamps are `k / fps`); reference frames use their time.
    pub(super) k: u64,
    /// Why it is not a kept frame, if it is not.
    pub(super) drop: Option<DropReason>,
    /// `observation.state`, when every state part gave a value.
    pub(super) state: Option<Vec<f32>>,
    /// `action`, from its parts here, or derived when the episode is finished.
    pub(super) action: Option<Vec<f32>>,
    /// Per camera, the encoded image once its batch has run.
    pub(super) images: Vec<Option<Vec<u8>>>,
    /// Per stream, what it gave.
    pub(super) ages: Vec<Age>,
}

impl Run<'_> {
    /// Decides every frame whose streams are complete.
    pub(super) fn advance(&mut self, end: bool) -> Result<(), EpisodeError> {
        let now = self.now;
        let plan = self.plan;
        let max_window = self.max_window;
        let Some(seg) = self.segment.as_mut() else {
            return Ok(());
        };
        if seg.start.is_none() {
            let all = seg.streams.iter().all(|s| !s.is_empty());
            if all {
                let cand = seg
                    .streams
                    .iter()
                    .filter_map(|s| s.first_t)
                    .max()
                    .unwrap_or(0);
                if seg
                    .streams
                    .iter()
                    .all(|s| s.complete_until(now, end) >= cand)
                {
                    seg.start = Some(cand);
                }
            }
            if seg.start.is_none() {
                if !end {
                    // Waiting for a stream that has not started: keep only what a frame at or
                    // after the waited-for stream's first message could use.
                    let bound = now.saturating_sub(max_window).saturating_sub(1);
                    for s in &mut seg.streams {
                        s.drop_before(bound);
                    }
                    if let Some(r) = seg.reference.as_mut() {
                        while r.pop_front_if(|s| s.t < bound).is_some() {
                            seg.before_start += 1;
                        }
                    }
                }
                return Ok(());
            }
        }
        let start = seg.start.unwrap_or(0);
        let last_any = seg
            .streams
            .iter()
            .filter_map(|s| s.last_t)
            .max()
            .unwrap_or(0);
        loop {
            let (t, k) = match seg.reference.as_mut() {
                None => {
                    let k = seg.next_k;
                    let offset = (u128::from(k) * 1_000_000_000 + u128::from(plan.fps) / 2)
                        / u128::from(plan.fps);
                    let t = start.saturating_add(u64::try_from(offset).unwrap_or(u64::MAX));
                    if end && t > last_any {
                        break;
                    }
                    (t, k)
                }
                Some(r) => {
                    let c = r.complete_until(now, end);
                    let Some(t) = r.front_t() else { break };
                    if t > c {
                        break;
                    }
                    if t < start || seg.last_ref_t.is_some_and(|l| t <= l) {
                        r.pop_front_if(|_| true);
                        if t < start {
                            seg.before_start += 1;
                        }
                        continue;
                    }
                    (t, t)
                }
            };
            if !seg
                .streams
                .iter()
                .all(|s| s.decidable(t, s.complete_until(now, end)))
            {
                break;
            }
            if let Some(r) = seg.reference.as_mut() {
                r.pop_front_if(|_| true);
                r.seal(t);
                seg.last_ref_t = Some(t);
            } else {
                seg.next_k += 1;
            }
            decide(seg, plan, t, k);
            for s in &mut seg.streams {
                s.seal(t);
            }
        }
        if seg.job_frames >= plan.batch_frames || (end && !seg.jobs.is_empty()) {
            self.run_jobs()?;
        }
        Ok(())
    }
}

/// Samples every stream at `t` and records the frame time (images are queued, not yet
/// processed).
fn decide(seg: &mut Segment, plan: &Plan, t: u64, k: u64) {
    let ci = seg.candidates.len();
    let n = plan.streams.len();
    let mut ages = Vec::with_capacity(n);
    let mut drop = None;
    let mut values: Vec<Option<Vec<f64>>> = vec![None; n];
    let mut picked_images: Vec<(usize, usize, u64, Arc<ImageMsg>)> = Vec::new();
    for (i, s) in plan.streams.iter().enumerate() {
        let age = match seg.streams[i].pick(t) {
            Pick::Stale { age } => {
                drop.get_or_insert(DropReason::Stale(i));
                Age::Stale(age)
            }
            Pick::One { s: sample, age } => match (&sample.v, &s.kind) {
                (Val::Num(v), _) => {
                    values[i] = Some(v.to_vec());
                    Age::Fresh(age)
                }
                (Val::Bad(kind), _) => {
                    drop.get_or_insert(DropReason::Bad(kind, i));
                    Age::Bad
                }
                (Val::Img(img), StreamKind::Camera(cam)) => {
                    picked_images.push((*cam, i, sample.log_t, img.clone()));
                    Age::Fresh(age)
                }
                (Val::Img(_), StreamKind::Vector(_)) => Age::Bad,
            },
            Pick::Two { a, b, w, age } => match (&a.v, &b.v) {
                (Val::Num(x), Val::Num(y)) => {
                    values[i] = Some(lerp(x, y, w));
                    Age::Fresh(age)
                }
                (Val::Bad(kind), _) | (_, Val::Bad(kind)) => {
                    drop.get_or_insert(DropReason::Bad(kind, i));
                    Age::Bad
                }
                _ => Age::Bad,
            },
        };
        ages.push(age);
    }
    let concat = |parts: &[usize]| -> Option<Vec<f32>> {
        let mut out = Vec::new();
        for &p in parts {
            out.extend(values[p].as_ref()?.iter().map(|&x| x as f32));
        }
        Some(out)
    };
    let state = concat(&plan.state_parts);
    let action = match &plan.action {
        ActionPlan::Parts(p) => concat(p),
        ActionPlan::Derive(_) => None,
    };
    let complete = drop.is_none();
    if complete {
        seg.job_frames += 1;
        for (cam, stream, log_t, img) in picked_images {
            // Copy the picked image out of its chunk once; later frames picking the same
            // message share the copy.
            let detached = match seg.detached.get(&stream) {
                Some((orig, d)) if Arc::ptr_eq(orig, &img) => d.clone(),
                _ => {
                    let d = Arc::new(img.detach());
                    // The original is held too, so its address cannot be reused by a later
                    // message while the comparison above may still see it.
                    seg.detached.insert(stream, (img, d.clone()));
                    d
                }
            };
            seg.jobs.push(Job {
                cand: ci,
                cam,
                stream,
                log_t,
                img: detached,
            });
        }
    }
    seg.candidates.push(Candidate {
        t,
        k,
        drop,
        state,
        action,
        images: vec![None; plan.cameras.len()],
        ages,
    });
}
