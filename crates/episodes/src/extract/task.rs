//! Where an episode's task prompt comes from: the task topic's messages (followed while the log
//! is read), else the log-level fallbacks (metadata, file globs, text), resolved once per log.

use quovla_rosmsg::Value;

use super::run::Run;
use super::segment::Segment;
use crate::error::EpisodeError;

impl Run<'_> {
    /// The task from the log's metadata, the file globs or the text, whichever comes first.
    pub(super) fn fallback_task(&self) -> Option<(String, &'static str)> {
        let t = &self.spec.task;
        if let Some(key) = &t.metadata_key {
            for rec in self.log.details().metadata {
                if t.metadata_record.as_ref().is_some_and(|r| *r != rec.name) {
                    continue;
                }
                if let Some(v) = rec.entries.get(key).filter(|v| !v.trim().is_empty()) {
                    return Some((v.clone(), "metadata"));
                }
            }
        }
        for f in &self.plan.task_files {
            let hit = if f.whole_path {
                f.pattern.matches_path(&self.path)
            } else {
                self.path
                    .file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| f.pattern.matches(n))
            };
            if hit {
                return Some((f.text.clone(), "files"));
            }
        }
        t.text.clone().map(|s| (s, "text"))
    }

    /// Follows a task topic message: a new prompt of the current episode, and the prompt the
    /// next episode starts with.
    pub(super) fn task_message(&mut self, log_t: u64, value: &Value<'_>) {
        if let Some(text) = value.path(&self.spec.task.field).and_then(|v| {
            v.as_str()
                .map(str::trim)
                .filter(|s| !s.is_empty())
                .map(str::to_owned)
        }) {
            if let Some(seg) = &mut self.segment {
                // A prompt republished every second is one event.
                if seg.tasks.last().is_none_or(|(_, t)| *t != text) {
                    seg.tasks.push((log_t, text.clone()));
                }
            }
            self.task_state = Some((log_t, text));
        }
    }

    /// The episode's task and where it came from: its own task message as of its first frame
    /// `t0`, else its first one (a prompt published just after the start), else the latest
    /// before the episode (a latched prompt published once), else the fallbacks. The episode's
    /// own messages come first because a marker cut and the prompt that comes with it share a
    /// log time while header-stamped frames may start a few ms earlier.
    ///
    /// `Err`: no source gave one (`on_error.missing_task` decides what that does).
    pub(super) fn episode_task(
        &self,
        seg: &Segment,
        t0: u64,
    ) -> Result<(String, &'static str), EpisodeError> {
        let from_topic = seg
            .tasks
            .iter()
            .rev()
            .find(|(t, _)| *t <= t0)
            .or(seg.tasks.first())
            .or(seg.carried_task.as_ref())
            .map(|(_, s)| s.clone());
        if let Some(s) = from_topic {
            return Ok((s, "topic"));
        }
        match &self.fallback_task {
            Some((s, src)) => Ok((s.clone(), *src)),
            None => Err(EpisodeError::NoTask {
                path: self.path.clone(),
                episode: seg.index,
                why: format!(
                    "no message on {} before or during the episode and no metadata_key, \
                     files or text fallback matched",
                    self.spec.task.topic.as_deref().unwrap_or("the task topic")
                ),
            }),
        }
    }
}

/// The other prompts published during the episode, up to its last frame `t_end`, in order.
pub(super) fn other_tasks(seg: &Segment, task: &str, t_end: u64) -> Vec<String> {
    let mut other: Vec<String> = Vec::new();
    for (t, s) in &seg.tasks {
        if *t <= t_end && *s != task && !other.contains(s) {
            other.push(s.clone());
        }
    }
    other
}
