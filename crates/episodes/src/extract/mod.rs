//! The driver: one pass over a log's messages in log-time order, cutting episodes, feeding
//! stream buffers, deciding frames as soon as their streams are complete, and handing the
//! images of decided frames to rayon in batches. Memory is bounded by one episode's output
//! (encoded images, state and action rows) plus a batch of raw images and the reorder window.
//!
//! This module is the public entry (open, extract, stream); the pass itself is a [`run::Run`]:
//! [`routes`] says what each topic feeds and checks the log's topics and types against the
//! config, [`segment`] cuts episodes, [`ingest`] buffers each message's values, [`task`] follows
//! the prompt, [`decide`] samples the streams at each frame time, [`images`] processes the
//! decided frames' images in batches, and [`finish`] turns a closed episode into an [`Episode`]
//! and its [`SyncReport`].

use std::collections::HashSet;
use std::path::Path;
use std::sync::Arc;

use quovla_logs::{Log, OpenOptions};

use crate::config::ConvertConfig;
use crate::episode::{Episode, EpisodeOutcome, LogExtraction, SyncReport};
use crate::error::EpisodeError;

mod decide;
mod finish;
mod images;
mod ingest;
mod routes;
mod run;
mod segment;
mod task;

use run::Run;

/// How to read logs.
#[derive(Debug, Clone, Default)]
pub struct ExtractOptions {
    /// Options for opening logs; its `msg_path` also serves the decoder (bags without
    /// embedded definitions).
    pub open: OpenOptions,
    /// The rayon pool the image batches run on; `None`: the current one (the global pool when
    /// the extraction runs outside any pool). An extraction that blocks in its sink (a bounded
    /// channel to a writer) should run on a plain thread with this set, never as a task of the
    /// pool itself: a pool worker blocked in a sink could hold up other tasks it has stolen.
    pub pool: Option<Arc<rayon::ThreadPool>>,
}

/// Opens a log and returns its kept episodes, each with its sync report. Skipped episodes and
/// logs (under `skip` policies) are left out; [`extract_log`] returns them too.
pub fn extract_episodes(
    log_path: &Path,
    config: &ConvertConfig,
    options: &ExtractOptions,
) -> Result<Vec<(Episode, SyncReport)>, EpisodeError> {
    let log = open(log_path, options)?;
    Ok(extract_log(&log, config, options)?.episodes)
}

/// Opens a log with the options' open settings.
pub fn open(log_path: &Path, options: &ExtractOptions) -> Result<Log, EpisodeError> {
    quovla_logs::open_with(log_path, &options.open).map_err(|source| EpisodeError::Log {
        path: log_path.to_path_buf(),
        cause: Box::new(source),
    })
}

/// Extracts every episode of an opened log, kept and skipped.
pub fn extract_log(
    log: &Log,
    config: &ConvertConfig,
    options: &ExtractOptions,
) -> Result<LogExtraction, EpisodeError> {
    let mut out = LogExtraction {
        source: log.path().to_path_buf(),
        episodes: Vec::new(),
        skipped: Vec::new(),
        skipped_log: None,
    };
    let mut sink = |o: EpisodeOutcome| {
        match o {
            EpisodeOutcome::Kept(e, r) => out.episodes.push((e, r)),
            EpisodeOutcome::Skipped(r) => out.skipped.push(r),
        }
        Ok(())
    };
    let skipped_log = stream_episodes(log, config, options, &mut sink)?;
    out.skipped_log = skipped_log;
    Ok(out)
}

/// The streaming form: each episode is handed to `sink` as soon as it is complete, so memory
/// holds one episode at a time. Returns `Some(reason)` when the whole log was skipped
/// (`on_error.missing_topic = "skip"`). An error from `sink` stops the extraction.
pub fn stream_episodes(
    log: &Log,
    config: &ConvertConfig,
    options: &ExtractOptions,
    sink: &mut dyn FnMut(EpisodeOutcome) -> Result<(), EpisodeError>,
) -> Result<Option<String>, EpisodeError> {
    let mut run = Run::new(log, config, options)?;
    if let Some(reason) = run.skipped_log.take() {
        return Ok(Some(reason));
    }
    let topics: HashSet<String> = run.routes.keys().cloned().collect();
    let stream = log
        .messages_on(Some(&topics))
        .map_err(|source| EpisodeError::Log {
            path: run.path.clone(),
            cause: Box::new(source),
        })?;
    // Reading (chunk decompression) runs on its own thread, a bounded number of messages
    // ahead, so it overlaps with decoding, sync and the image batches. A plain thread, not a
    // rayon task: this function may itself run on a rayon worker (logs converted in parallel),
    // and blocking on a channel fed by another rayon task could starve the pool.
    std::thread::scope(|scope| {
        let (tx, rx) = std::sync::mpsc::sync_channel(READ_AHEAD);
        scope.spawn(move || {
            for item in stream {
                let failed = item.is_err();
                // The receiver is gone when extraction stopped early: stop reading.
                if tx.send(item).is_err() || failed {
                    break;
                }
            }
        });
        let read = || -> Result<(), EpisodeError> {
            for item in rx {
                let msg = item.map_err(|source| EpisodeError::Log {
                    path: run.path.clone(),
                    cause: Box::new(source),
                })?;
                run.message(&msg, sink)?;
            }
            run.close_segment(sink)
        };
        // A failure in an image batch still in flight was queued before this error: report it
        // first, as if the batch had run in place.
        read().map_err(|e| run.drain_batches().err().unwrap_or(e))
    })?;
    Ok(None)
}

/// Messages read ahead of the sync. Each may keep its decompressed chunk alive, so this bounds
/// the memory of the read-ahead (a few chunks).
const READ_AHEAD: usize = 128;

/// An invariant of the extraction broke: reported as an error rather than a panic (DESIGN §2),
/// and as what it is, a quovla bug, never as damage in the log.
fn internal_error(path: &Path, what: &'static str) -> EpisodeError {
    EpisodeError::Internal {
        path: path.to_path_buf(),
        what,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_internal_error_says_it_is_a_quovla_bug_not_log_damage() {
        let err = internal_error(Path::new("run.mcap"), "a kept frame without its state");
        assert!(matches!(err, EpisodeError::Internal { .. }));
        let message = err.to_string();
        assert!(message.starts_with("run.mcap: "), "{message}");
        assert!(
            message.contains("a kept frame without its state"),
            "{message}"
        );
        assert!(message.contains("quovla bug"), "{message}");
        assert!(message.contains("report"), "{message}");
        assert!(!message.to_lowercase().contains("bag"), "{message}");
    }
}
