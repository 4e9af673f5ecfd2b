//! What `quovla validate` reports: a [`Finding`] per problem, with its [`Severity`], its
//! check and where it is ([`At`]), and the collector that folds the findings about frames.

use std::collections::HashMap;

use serde::Serialize;

use super::Check;

/// How bad a finding is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Severity {
    /// The dataset is broken: `validate` exits 1.
    Error,
    /// Suspicious but usable (a degenerate dimension, a missing source).
    Warning,
    /// For the record (what was not checked, and why).
    Info,
}

impl Severity {
    /// `error`, `warning`, `info`.
    pub fn as_str(self) -> &'static str {
        match self {
            Severity::Error => "error",
            Severity::Warning => "warning",
            Severity::Info => "info",
        }
    }
}

/// One problem (or note).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Finding {
    /// How bad.
    pub severity: Severity,
    /// Which check (serialized as its name: `ids`, `timestamps`, `stats`, ...; see
    /// docs/chunk-dataset.md).
    pub check: Check,
    /// The feature (column), if the finding is about one.
    pub feature: Option<String>,
    /// The episode index, if the finding is about one.
    pub episode: Option<u64>,
    /// The frame within the episode (`frame_index`), if the finding is about one.
    pub frame: Option<u64>,
    /// What is wrong, with the expected and the found value.
    pub message: String,
}

/// Where a finding is: the dataset as a whole, a feature, an episode or one frame of an
/// episode, each optionally narrowed to a feature with [`At::on`].
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct At<'a> {
    feature: Option<&'a str>,
    episode: Option<u64>,
    frame: Option<u64>,
}

impl<'a> At<'a> {
    /// The dataset as a whole (or a file of it).
    pub(super) const DATASET: At<'static> = At {
        feature: None,
        episode: None,
        frame: None,
    };

    /// A feature (column), in no particular episode.
    pub(super) fn feature(key: &'a str) -> Self {
        At::DATASET.on(key)
    }

    /// An episode.
    pub(super) fn episode(episode: u64) -> Self {
        At {
            episode: Some(episode),
            ..At::DATASET
        }
    }

    /// One frame (`frame_index`) of an episode; such findings are folded per episode.
    pub(super) fn frame(episode: u64, frame: u64) -> Self {
        At {
            episode: Some(episode),
            frame: Some(frame),
            ..At::DATASET
        }
    }

    /// The same place, about the feature `key`.
    pub(super) fn on(self, key: &'a str) -> Self {
        At {
            feature: Some(key),
            ..self
        }
    }
}

/// (severity, check, feature, episode): findings about frames fold on it.
type FoldKey = (Severity, Check, Option<String>, u64);

/// Collects findings; findings about a frame are folded per (severity, check, feature,
/// episode): the first frame is kept and the others counted.
#[derive(Default)]
pub(super) struct Findings {
    list: Vec<Finding>,
    folded: HashMap<FoldKey, (usize, u64)>,
}

impl Findings {
    /// Records a finding of any severity.
    pub(super) fn add(&mut self, severity: Severity, check: Check, at: At<'_>, message: String) {
        if let (Some(e), Some(_)) = (at.episode, at.frame) {
            let key = (severity, check, at.feature.map(str::to_owned), e);
            if let Some((_, more)) = self.folded.get_mut(&key) {
                *more += 1;
                return;
            }
            self.folded.insert(key, (self.list.len(), 0));
        }
        self.list.push(Finding {
            severity,
            check,
            feature: at.feature.map(str::to_owned),
            episode: at.episode,
            frame: at.frame,
            message,
        });
    }

    /// Records an error: the dataset is broken.
    pub(super) fn error(&mut self, check: Check, at: At<'_>, message: String) {
        self.add(Severity::Error, check, at, message);
    }

    /// Records a warning: suspicious but usable.
    pub(super) fn warn(&mut self, check: Check, at: At<'_>, message: String) {
        self.add(Severity::Warning, check, at, message);
    }

    /// Records a note: what was not checked, and why.
    pub(super) fn info(&mut self, check: Check, at: At<'_>, message: String) {
        self.add(Severity::Info, check, at, message);
    }

    /// The findings in the order found, each folded one saying how many frames it stands for.
    pub(super) fn finish(mut self) -> Vec<Finding> {
        for (idx, more) in self.folded.values() {
            if *more > 0 {
                let f = &mut self.list[*idx];
                f.message.push_str(&format!(
                    " (and {more} more frame{} of this episode)",
                    if *more == 1 { "" } else { "s" }
                ));
            }
        }
        self.list
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn findings_about_frames_fold_per_episode() {
        let mut f = Findings::default();
        for t in 0..3 {
            f.error(Check::Ids, At::frame(4, t).on("index"), format!("bad {t}"));
        }
        f.error(
            Check::Ids,
            At::frame(5, 0).on("index"),
            "other episode".into(),
        );
        f.error(Check::Ids, At::episode(4).on("index"), "not a frame".into());
        f.error(Check::Ids, At::episode(4).on("index"), "not a frame".into());
        let list = f.finish();
        assert_eq!(list.len(), 4);
        assert_eq!(list[0].message, "bad 0 (and 2 more frames of this episode)");
        assert_eq!((list[0].episode, list[0].frame), (Some(4), Some(0)));
        assert_eq!(list[1].message, "other episode");
        assert_eq!((list[2].episode, list[2].frame), (Some(4), None));
    }
}
