//! The state of one pass over a log ([`Run`]), and what each message goes through: the log-time
//! order check, the channel check, decoding, episode cuts, the task, the stream buffers, and
//! deciding the frames that became complete.

use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;
use std::sync::Arc;

use quovla_logs::{Decoder, Log, Message};

use super::images::Batch;
use super::routes::{routes, CameraKind, Routes};
use super::segment::Segment;
use super::ExtractOptions;
use crate::config::{ConfigSpec, ConvertConfig, OnErrorSpec, Plan, Policy, TimeSource};
use crate::episode::EpisodeOutcome;
use crate::error::EpisodeError;
use crate::select::JointCache;
use crate::time::fmt_ns;

/// One pass over one log.
pub(super) struct Run<'l> {
    /// The log being read.
    pub(super) log: &'l Log,
    /// Its path, for errors and reports.
    pub(super) path: PathBuf,
    /// The compiled config.
    pub(super) plan: &'l Plan,
    /// `on_error`.
    pub(super) policies: OnErrorSpec,
    /// The config as written (task and episode settings the plan does not repeat).
    pub(super) spec: &'l ConfigSpec,
    /// Decodes payloads with the log's (or `msg_path`'s) definitions.
    pub(super) decoder: Decoder,
    /// What each topic feeds; topics not in it are not read.
    pub(super) routes: HashMap<String, Routes>,
    /// Channels already checked, with their camera kind (`None`: not a camera).
    pub(super) checked: HashMap<u64, Option<CameraKind>>,
    /// Per stream, the joint-name lookup of its selection.
    pub(super) joint_caches: Vec<JointCache>,
    /// Why the whole log is skipped (`on_error.missing_topic = "skip"`).
    pub(super) skipped_log: Option<String>,
    /// The episode being made.
    pub(super) segment: Option<Segment>,
    /// Index in the log of the next episode.
    pub(super) next_index: usize,
    /// Log time of the latest message.
    pub(super) now: u64,
    /// Log time of the latest message on a gap topic.
    pub(super) last_gap_t: Option<u64>,
    /// The latest marker message's key (`marker_when = "change"` compares with it).
    pub(super) last_marker: Option<Vec<u8>>,
    /// The latest task prompt and its log time, carried into the next episode.
    pub(super) task_state: Option<(u64, String)>,
    /// Per camera, the size of its first encoded image (every frame must have it).
    pub(super) camera_sizes: Vec<Option<(u32, u32)>>,
    /// How long frames wait for late stamps: the reorder window when a stream (or the
    /// reference) uses header stamps, else 0.
    pub(super) max_window: u64,
    /// Log-level task fallback (metadata, file glob, text), resolved once.
    pub(super) fallback_task: Option<(String, &'static str)>,
    /// Where the image batches run (`ExtractOptions::pool`).
    pub(super) pool: Option<Arc<rayon::ThreadPool>>,
    /// Image batches of the current segment still running, oldest first.
    pub(super) in_flight: VecDeque<Batch>,
}

impl<'l> Run<'l> {
    /// Sets up the pass and checks the log's topics and channels against the config.
    pub(super) fn new(
        log: &'l Log,
        config: &'l ConvertConfig,
        options: &ExtractOptions,
    ) -> Result<Run<'l>, EpisodeError> {
        let plan = &config.plan;
        let spec = config.spec();
        let path = log.path().to_path_buf();
        let routes = routes(plan, spec);

        let any_header = plan
            .streams
            .iter()
            .map(|s| s.time)
            .chain(plan.reference.iter().map(|r| r.1))
            .any(|t| t == TimeSource::Header);
        let max_window = if any_header {
            plan.reorder_window_ns
        } else {
            0
        };

        let mut run = Run {
            log,
            path,
            plan,
            policies: spec.on_error,
            spec,
            decoder: Decoder::with_msg_path(options.open.msg_path.clone()),
            routes,
            checked: HashMap::new(),
            joint_caches: plan.streams.iter().map(|_| JointCache::default()).collect(),
            skipped_log: None,
            segment: None,
            next_index: 0,
            now: 0,
            last_gap_t: None,
            last_marker: None,
            task_state: None,
            camera_sizes: vec![None; plan.cameras.len()],
            max_window,
            fallback_task: None,
            pool: options.pool.clone(),
            in_flight: VecDeque::new(),
        };
        run.fallback_task = run.fallback_task();
        run.check_topics()?;
        Ok(run)
    }

    /// Takes one message of the log: cuts, task, stream buffers, then every frame it completes.
    pub(super) fn message(
        &mut self,
        msg: &Message,
        sink: &mut dyn FnMut(EpisodeOutcome) -> Result<(), EpisodeError>,
    ) -> Result<(), EpisodeError> {
        let Some(routes) = self.routes.get(msg.channel.topic.as_str()).cloned() else {
            return Ok(());
        };
        if !self.in_log_order(msg, &routes)? {
            return Ok(());
        }
        let log_t = msg.log_time_ns;
        self.now = log_t;
        let camera = self.check_channel(&msg.channel)?;
        let value = self
            .decoder
            .decode(msg)
            .map_err(|source| EpisodeError::Decode {
                path: self.path.clone(),
                cause: Box::new(source),
            })?;

        // Cuts first, so a marker message belongs to the episode it starts.
        self.cut(&routes, msg, &value, sink)?;
        if routes.task {
            self.task_message(log_t, &value);
        }

        // Before the first marker nothing belongs to an episode.
        let Some(seg) = &mut self.segment else {
            return Ok(());
        };
        seg.end_ns = log_t;
        for &i in &routes.streams {
            self.ingest(i, msg, &value, camera)?;
        }
        if routes.reference {
            self.ingest_reference(msg, &value)?;
        }
        self.advance(false)?;
        Ok(())
    }

    /// Whether the message is not earlier than the one before it (the readers merge by log time,
    /// so an earlier one means a damaged or hand-made log): an error, or `false` and counted as
    /// late on its streams (`on_error.time_backwards = "skip"`).
    fn in_log_order(&mut self, msg: &Message, routes: &Routes) -> Result<bool, EpisodeError> {
        let log_t = msg.log_time_ns;
        if log_t >= self.now {
            return Ok(true);
        }
        let err = EpisodeError::TimeBackwards {
            path: self.path.clone(),
            topic: msg.channel.topic.clone(),
            log_time_ns: log_t,
            detail: format!(
                "log time went backwards from {} (the log is not in log-time order)",
                fmt_ns(self.now)
            ),
        };
        match self.policies.time_backwards {
            Policy::Error => Err(err),
            Policy::Skip => {
                if let Some(seg) = &mut self.segment {
                    for &i in &routes.streams {
                        seg.late[i] += 1;
                    }
                }
                Ok(false)
            }
        }
    }
}
