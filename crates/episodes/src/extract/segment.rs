//! Episodes in the making ([`Segment`]): where a log is cut (markers, gaps, or one episode per
//! log), a new segment's empty buffers, and closing one: its last frames decided, its images
//! processed, the episode handed to the sink.

use std::collections::{BTreeMap, HashMap};
use std::sync::Arc;

use quovla_logs::Message;
use quovla_rosmsg::Value;

use super::decide::Candidate;
use super::images::Job;
use super::ingest::Val;
use super::routes::Routes;
use super::run::Run;
use crate::config::{MarkerWhen, TimeSource};
use crate::episode::EpisodeOutcome;
use crate::error::EpisodeError;
use crate::image::ImageMsg;
use crate::sync::StreamBuf;

/// One episode in the making.
pub(super) struct Segment {
    /// Episode index in the log.
    pub(super) index: usize,
    /// Log time of its first message.
    pub(super) start_ns: u64,
    /// Log time of its latest message.
    pub(super) end_ns: u64,
    /// Per stream of the plan, the buffered messages.
    pub(super) streams: Vec<StreamBuf<Val>>,
    /// The reference topic's message times (`sync.reference`).
    pub(super) reference: Option<StreamBuf<()>>,
    /// The first frame time: when every stream has a message (`None` until then).
    pub(super) start: Option<u64>,
    /// The next grid index.
    pub(super) next_k: u64,
    /// The latest reference time made a frame.
    pub(super) last_ref_t: Option<u64>,
    /// Reference messages before `start`.
    pub(super) before_start: usize,
    /// Every frame time decided, complete or dropped.
    pub(super) candidates: Vec<Candidate>,
    /// Per stream, unusable messages by kind.
    pub(super) bad: Vec<BTreeMap<String, u64>>,
    /// Per stream, messages later than frames already made.
    pub(super) late: Vec<u64>,
    /// The latest task message before the segment (a latched prompt published once).
    pub(super) carried_task: Option<(u64, String)>,
    /// The segment's own task messages, consecutive repeats collapsed.
    pub(super) tasks: Vec<(u64, String)>,
    /// Per camera stream: the last buffered image picked and its detached copy.
    pub(super) detached: HashMap<usize, (Arc<ImageMsg>, Arc<ImageMsg>)>,
    /// Images of complete frames waiting for the next batch.
    pub(super) jobs: Vec<Job>,
    /// Complete frames whose images are in `jobs`.
    pub(super) job_frames: usize,
}

impl Run<'_> {
    /// A segment starting at `start_ns`, with the next episode index.
    fn new_segment(&mut self, start_ns: u64) -> Segment {
        let plan = self.plan;
        let index = self.next_index;
        self.next_index += 1;
        Segment {
            index,
            start_ns,
            end_ns: start_ns,
            streams: plan
                .streams
                .iter()
                .map(|s| {
                    let window = match s.time {
                        TimeSource::Log => 0,
                        TimeSource::Header => plan.reorder_window_ns,
                    };
                    StreamBuf::new(window, s.max_age_ns, s.interpolate)
                })
                .collect(),
            reference: plan.reference.as_ref().map(|(_, time)| {
                let window = match time {
                    TimeSource::Log => 0,
                    TimeSource::Header => plan.reorder_window_ns,
                };
                StreamBuf::new(window, u64::MAX, false)
            }),
            start: None,
            next_k: 0,
            last_ref_t: None,
            before_start: 0,
            candidates: Vec::new(),
            bad: vec![BTreeMap::new(); plan.streams.len()],
            late: vec![0; plan.streams.len()],
            carried_task: self.task_state.clone(),
            tasks: Vec::new(),
            detached: HashMap::new(),
            jobs: Vec::new(),
            job_frames: 0,
        }
    }

    /// Closes the segment and starts a new one where a marker message or a gap says so, and
    /// starts the first one at the first message when the log is not cut by markers.
    pub(super) fn cut(
        &mut self,
        routes: &Routes,
        msg: &Message,
        value: &Value<'_>,
        sink: &mut dyn FnMut(EpisodeOutcome) -> Result<(), EpisodeError>,
    ) -> Result<(), EpisodeError> {
        let log_t = msg.log_time_ns;
        if routes.marker {
            let key = match &self.spec.episodes.marker_field {
                Some(f) => value
                    .path(f)
                    .map(|v| serde_json::to_vec(v.as_ref()).unwrap_or_default())
                    .unwrap_or_default(),
                None => msg.data.to_vec(),
            };
            let cut = match self.spec.episodes.marker_when {
                MarkerWhen::Every => true,
                MarkerWhen::Change => self.last_marker.as_ref() != Some(&key),
            };
            self.last_marker = Some(key);
            if cut {
                self.close_segment(sink)?;
                self.segment = Some(self.new_segment(log_t));
                self.last_gap_t = None;
            }
        }
        if routes.gap {
            if let (Some(last), Some(gap)) = (self.last_gap_t, self.plan.max_gap_ns) {
                if log_t - last > gap && self.segment.is_some() {
                    self.close_segment(sink)?;
                    self.segment = Some(self.new_segment(log_t));
                }
            }
            self.last_gap_t = Some(log_t);
        }
        if self.segment.is_none() && self.spec.episodes.marker.is_none() {
            self.segment = Some(self.new_segment(log_t));
        }
        Ok(())
    }

    /// Finishes the current episode and hands it to the sink.
    pub(super) fn close_segment(
        &mut self,
        sink: &mut dyn FnMut(EpisodeOutcome) -> Result<(), EpisodeError>,
    ) -> Result<(), EpisodeError> {
        if self.segment.is_none() {
            return Ok(());
        }
        self.advance(true)?;
        self.run_jobs()?;
        self.drain_batches()?;
        let Some(seg) = self.segment.take() else {
            return Ok(());
        };
        let outcome = self.finish(seg)?;
        sink(outcome)
    }
}
