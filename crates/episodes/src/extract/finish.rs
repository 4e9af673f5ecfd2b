//! A closed segment becomes its outcome, in phases: the span of complete frames, the stale
//! check, derived actions, the kept frames, the sync report, the minimum-frames check, the task,
//! and the [`Episode`] itself.

use std::collections::BTreeMap;

use super::decide::{Age, DropReason};
use super::internal_error;
use super::run::Run;
use super::segment::Segment;
use super::task::other_tasks;
use crate::config::{ActionPlan, Derive, Policy};
use crate::episode::{DropRecord, Episode, EpisodeOutcome, StreamReport, SyncReport};
use crate::error::EpisodeError;

/// The report lists the first this many dropped frames; its counts cover all of them.
const DROP_RECORDS: usize = 20;

/// The first and last complete frame (indexes into the candidates). Stale frames between them
/// are drops; before the first or after the last they are the streams starting and ending at
/// different times.
#[derive(Debug, Clone, Copy)]
struct Span {
    first: usize,
    last: usize,
}

/// What the frames of the span lost, for the report.
struct DropCounts {
    /// Dropped frames by reason.
    dropped: BTreeMap<String, usize>,
    /// The first [`DROP_RECORDS`] drops.
    records: Vec<DropRecord>,
    /// Per stream, the frames at which it was stale.
    stale_frames: Vec<usize>,
}

impl Run<'_> {
    /// Turns a closed segment into a kept episode with its report, or a skipped one (its report
    /// says why), or the error its policies ask for.
    pub(super) fn finish(&self, mut seg: Segment) -> Result<EpisodeOutcome, EpisodeError> {
        let span = complete_span(&seg);
        self.check_stale(&seg, span)?;
        self.derive_actions(&mut seg, span);
        let kept = kept_frames(&seg, span);
        let mut report = self.sync_report(&seg, span, &kept);
        if let Some(err) = self.too_few_frames(&seg, &kept, &report) {
            return skip_or_fail(err, self.policies.empty_episode, report);
        }
        let (task, source) = match self.episode_task(&seg, seg.candidates[kept[0]].t) {
            Ok(found) => found,
            Err(err) => return skip_or_fail(err, self.policies.missing_task, report),
        };
        let t_end = seg.candidates[kept[kept.len() - 1]].t;
        report.other_tasks = other_tasks(&seg, &task, t_end);
        report.task = Some(task.clone());
        report.task_source = Some(source);
        report.kept = true;
        let episode = self.episode(seg, &kept, task)?;
        Ok(EpisodeOutcome::Kept(episode, report))
    }

    /// With `on_error.stale = "error"`, a stale frame inside the span is an error.
    fn check_stale(&self, seg: &Segment, span: Option<Span>) -> Result<(), EpisodeError> {
        let Some(span) = span else {
            return Ok(());
        };
        if self.policies.stale != Policy::Error {
            return Ok(());
        }
        let Some(c) = seg.candidates[span.first..=span.last]
            .iter()
            .find(|c| matches!(c.drop, Some(DropReason::Stale(_))))
        else {
            return Ok(());
        };
        let Some(DropReason::Stale(i)) = c.drop else {
            return Err(internal_error(
                &self.path,
                "a stale frame lost its stale stream",
            ));
        };
        let age_ns = match c.ages[i] {
            Age::Stale(a) => a,
            _ => None,
        };
        let plan = self.plan;
        Err(EpisodeError::Stale {
            path: self.path.clone(),
            episode: seg.index,
            stream: plan.streams[i].role.clone(),
            topic: plan.streams[i].topic.clone(),
            frame_ns: c.t,
            age_ns,
            max_age_ns: plan.streams[i].max_age_ns,
        })
    }

    /// `action.derive`: each complete frame's action from the next frame's state; a frame
    /// whose next frame is not complete (or that is the last) is dropped.
    fn derive_actions(&self, seg: &mut Segment, span: Option<Span>) {
        let (ActionPlan::Derive(d), Some(Span { first, last })) = (&self.plan.action, span) else {
            return;
        };
        for i in first..=last {
            if seg.candidates[i].drop.is_some() {
                continue;
            }
            let next = (i < last)
                .then(|| seg.candidates[i + 1].state.clone())
                .flatten();
            let c = &mut seg.candidates[i];
            match (next, &c.state) {
                (Some(nx), Some(s)) => {
                    c.action = Some(match d {
                        Derive::Next => nx,
                        Derive::Delta => nx.iter().zip(s).map(|(a, b)| a - b).collect(),
                    })
                }
                _ => {
                    c.drop = Some(if i == last {
                        DropReason::LastFrame
                    } else {
                        DropReason::NoNextState
                    })
                }
            }
        }
    }

    /// The sync report of a segment (not yet kept: the task phases fill that in).
    fn sync_report(&self, seg: &Segment, span: Option<Span>, kept: &[usize]) -> SyncReport {
        let plan = self.plan;
        let n = seg.candidates.len();
        let drops = self.drop_counts(seg, span);
        let streams = self.stream_reports(seg, kept, &drops.stale_frames);
        let holes = kept.windows(2).filter(|w| w[1] != w[0] + 1).count();
        let considered = span.map_or(0, |s| s.last - s.first + 1);
        SyncReport {
            source: self.path.clone(),
            episode: seg.index,
            kept: false,
            skipped: None,
            frame_times: if plan.reference.is_some() {
                "reference"
            } else {
                "grid"
            },
            start_ns: seg.start_ns,
            end_ns: seg.end_ns,
            sync_start_ns: seg.start,
            frames_considered: considered,
            frames_kept: kept.len(),
            frames_dropped: considered - kept.len(),
            dropped: drops.dropped,
            leading: span.map_or(n, |s| s.first),
            trailing: span.map_or(0, |s| n - 1 - s.last),
            before_start: seg.before_start,
            holes,
            task: None,
            task_source: None,
            other_tasks: Vec::new(),
            streams,
            drops: drops.records,
        }
    }

    /// The drops and stale streams of the span's frames.
    fn drop_counts(&self, seg: &Segment, span: Option<Span>) -> DropCounts {
        let plan = self.plan;
        let mut counts = DropCounts {
            dropped: BTreeMap::new(),
            records: Vec::new(),
            stale_frames: vec![0usize; plan.streams.len()],
        };
        let Some(span) = span else {
            return counts;
        };
        for c in &seg.candidates[span.first..=span.last] {
            for (i, a) in c.ages.iter().enumerate() {
                if matches!(a, Age::Stale(_)) {
                    counts.stale_frames[i] += 1;
                }
            }
            if let Some(r) = c.drop {
                *counts.dropped.entry(r.name().to_owned()).or_default() += 1;
                if counts.records.len() < DROP_RECORDS {
                    counts.records.push(DropRecord {
                        frame_ns: c.t,
                        reason: r.name(),
                        stream: r.stream().map(|s| plan.streams[s].role.clone()),
                    });
                }
            }
        }
        counts
    }

    /// Per stream: its messages, and the ages it gave the kept frames.
    fn stream_reports(
        &self,
        seg: &Segment,
        kept: &[usize],
        stale_frames: &[usize],
    ) -> Vec<StreamReport> {
        self.plan
            .streams
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let ages: Vec<u64> = kept
                    .iter()
                    .filter_map(|&k| match seg.candidates[k].ages[i] {
                        Age::Fresh(a) => Some(a),
                        _ => None,
                    })
                    .collect();
                let buf = &seg.streams[i];
                StreamReport {
                    name: s.role.clone(),
                    topic: s.topic.clone(),
                    time: s.time.as_str(),
                    max_age_ns: s.max_age_ns,
                    interpolate: s.interpolate,
                    messages: buf.messages + seg.late[i],
                    bad_messages: seg.bad[i].clone(),
                    late_messages: seg.late[i],
                    first_ns: buf.first_t,
                    last_ns: buf.last_t,
                    max_age_used_ns: ages.iter().copied().max(),
                    mean_age_used_ns: (!ages.is_empty())
                        .then(|| ages.iter().sum::<u64>() / ages.len() as u64),
                    stale_frames: stale_frames[i],
                }
            })
            .collect()
    }

    /// The empty-episode error when fewer frames were kept than `episodes.min_frames`, saying
    /// why: a stream that never had a message, or the drop counts.
    fn too_few_frames(
        &self,
        seg: &Segment,
        kept: &[usize],
        report: &SyncReport,
    ) -> Option<EpisodeError> {
        let min_frames = self.spec.episodes.min_frames;
        if kept.len() >= min_frames {
            return None;
        }
        let n = seg.candidates.len();
        let why = if seg.start.is_none() {
            let silent: Vec<&str> = self
                .plan
                .streams
                .iter()
                .zip(&seg.streams)
                .filter(|(_, b)| b.first_t.is_none())
                .map(|(p, _)| p.role.as_str())
                .collect();
            if silent.is_empty() {
                "no frame time had every stream".to_owned()
            } else {
                format!("no message from {}", silent.join(", "))
            }
        } else if report.dropped.is_empty() {
            format!("{n} frame time(s), none complete")
        } else {
            format!(
                "dropped: {}",
                report
                    .dropped
                    .iter()
                    .map(|(k, v)| format!("{k} {v}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        };
        Some(EpisodeError::EmptyEpisode {
            path: self.path.clone(),
            episode: seg.index,
            start_ns: seg.start_ns,
            end_ns: seg.end_ns,
            frames: kept.len(),
            min_frames,
            why,
        })
    }

    /// The kept frames' rows and images, moved out of the segment into an [`Episode`].
    fn episode(
        &self,
        mut seg: Segment,
        kept: &[usize],
        task: String,
    ) -> Result<Episode, EpisodeError> {
        let plan = self.plan;
        let t0 = seg.candidates[kept[0]].t;
        let k0 = seg.candidates[kept[0]].k;
        let mut ep = Episode {
            source: self.path.clone(),
            index_in_source: seg.index,
            task,
            frame_times_ns: Vec::with_capacity(kept.len()),
            timestamps: Vec::with_capacity(kept.len()),
            state: Vec::with_capacity(kept.len() * plan.state_names.len()),
            action: Vec::with_capacity(kept.len() * plan.action_names.len()),
            state_names: plan.state_names.clone(),
            action_names: plan.action_names.clone(),
            image_keys: plan.cameras.iter().map(|c| c.key.clone()).collect(),
            images: vec![Vec::with_capacity(kept.len()); plan.cameras.len()],
            image_sizes: self.camera_sizes.clone(),
            start_ns: seg.start_ns,
            end_ns: seg.end_ns,
        };
        for &i in kept {
            let c = &mut seg.candidates[i];
            ep.frame_times_ns.push(c.t);
            ep.timestamps.push(if plan.reference.is_some() {
                ((c.t - t0) as f64 * 1e-9) as f32
            } else {
                ((c.k - k0) as f64 / f64::from(plan.fps)) as f32
            });
            let (Some(s), Some(a)) = (c.state.take(), c.action.take()) else {
                return Err(internal_error(
                    &self.path,
                    "a kept frame without its state or action",
                ));
            };
            ep.state.extend(s);
            ep.action.extend(a);
            for (cam, img) in c.images.iter_mut().enumerate() {
                ep.images[cam].push(img.take().unwrap_or_default());
            }
        }
        Ok(ep)
    }
}

/// The span of the complete frames, `None` when no frame is complete.
fn complete_span(seg: &Segment) -> Option<Span> {
    let mut complete = seg
        .candidates
        .iter()
        .enumerate()
        .filter(|(_, c)| c.drop.is_none())
        .map(|(i, _)| i);
    let first = complete.next()?;
    let last = complete.next_back().unwrap_or(first);
    Some(Span { first, last })
}

/// The complete frames of the span (after derived actions dropped theirs).
fn kept_frames(seg: &Segment, span: Option<Span>) -> Vec<usize> {
    match span {
        Some(s) => (s.first..=s.last)
            .filter(|&i| seg.candidates[i].drop.is_none())
            .collect(),
        None => Vec::new(),
    }
}

/// An episode that fails a check: the error, or (under `skip`) the episode skipped with the
/// error as the reason in its report.
fn skip_or_fail(
    err: EpisodeError,
    policy: Policy,
    mut report: SyncReport,
) -> Result<EpisodeOutcome, EpisodeError> {
    match policy {
        Policy::Error => Err(err),
        Policy::Skip => {
            report.skipped = Some(err.to_string());
            Ok(EpisodeOutcome::Skipped(report))
        }
    }
}
