//! The checks `quovla validate` runs, as a typed enum: every finding names one, and its
//! name is what the JSON and the text output print.

use serde::Serialize;

/// One check of `quovla validate`; [`Check::as_str`] is its name in the output.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Check {
    /// Files and folders exist and parse.
    Layout,
    /// info.json against schemas/frame-dataset-info.schema.json.
    Info,
    /// Data-file columns against the features.
    Schema,
    /// Counts in the meta files against the data.
    Totals,
    /// The episodes table: contiguous indices and ranges, files, lengths.
    Episodes,
    /// Episode tasks in the task table.
    Tasks,
    /// `episode_index`, `frame_index`, `index`, `task_index` of every row.
    Ids,
    /// Timestamps restart at 0, increase, and are 1/fps apart.
    Timestamps,
    /// NaN/±inf in float columns.
    NonFinite,
    /// stats.json against recomputed stats.
    Stats,
    /// norm_stats.json against recomputed stats / its checksum.
    NormStats,
    /// Dimensions with q99 − q01 < 1e-6.
    Degenerate,
    /// PNG/JPEG structure; sampled (or `--deep`: all) frames decode.
    Images,
    /// chunk_info.json consistency.
    ChunkMeta,
    /// The split follows the documented rule; rows per split.
    Split,
    /// Chunk rows against the source frame dataset.
    Source,
    /// Normalized state equals the source's.
    State,
    /// Action windows equal the normalized source actions shifted.
    Actions,
    /// `action_is_pad` true exactly past the episode end.
    PadMask,
    /// Padded and degenerate dimensions are 0.
    Padding,
}

impl Check {
    /// Every check, in the order docs/chunk-dataset.md lists them.
    pub const ALL: [Check; 20] = [
        Check::Layout,
        Check::Info,
        Check::Schema,
        Check::Totals,
        Check::Episodes,
        Check::Tasks,
        Check::Ids,
        Check::Timestamps,
        Check::NonFinite,
        Check::Stats,
        Check::NormStats,
        Check::Degenerate,
        Check::Images,
        Check::ChunkMeta,
        Check::Split,
        Check::Source,
        Check::State,
        Check::Actions,
        Check::PadMask,
        Check::Padding,
    ];

    /// The name in the output (`ids`, `non_finite`, ...); the same as its JSON form.
    pub fn as_str(self) -> &'static str {
        match self {
            Check::Layout => "layout",
            Check::Info => "info",
            Check::Schema => "schema",
            Check::Totals => "totals",
            Check::Episodes => "episodes",
            Check::Tasks => "tasks",
            Check::Ids => "ids",
            Check::Timestamps => "timestamps",
            Check::NonFinite => "non_finite",
            Check::Stats => "stats",
            Check::NormStats => "norm_stats",
            Check::Degenerate => "degenerate",
            Check::Images => "images",
            Check::ChunkMeta => "chunk_meta",
            Check::Split => "split",
            Check::Source => "source",
            Check::State => "state",
            Check::Actions => "actions",
            Check::PadMask => "pad_mask",
            Check::Padding => "padding",
        }
    }

    /// What the check covers, in one line (for `--help` texts and docs).
    pub fn description(self) -> &'static str {
        match self {
            Check::Layout => "files and folders exist and parse",
            Check::Info => "info.json against schemas/frame-dataset-info.schema.json",
            Check::Schema => "data-file columns against the features",
            Check::Totals => "counts in the meta files against the data",
            Check::Episodes => "the episodes table: contiguous indices and ranges, files, lengths",
            Check::Tasks => "episode tasks in the task table",
            Check::Ids => "episode_index, frame_index, index, task_index of every row",
            Check::Timestamps => "restart at 0, increase, 1/fps apart within 1e-4 s",
            Check::NonFinite => "NaN/±inf in float columns",
            Check::Stats => "stats.json against recomputed stats",
            Check::NormStats => "norm_stats.json against recomputed stats / its checksum",
            Check::Degenerate => "dimensions with q99 − q01 < 1e-6",
            Check::Images => "PNG/JPEG structure; sampled (or --deep: all) frames decode",
            Check::ChunkMeta => "chunk_info.json consistency",
            Check::Split => "the split follows the documented rule; rows per split",
            Check::Source => "chunk rows against the source frame dataset",
            Check::State => "normalized state equals the source's",
            Check::Actions => "action windows equal the normalized source actions shifted",
            Check::PadMask => "action_is_pad true exactly past the episode end",
            Check::Padding => "padded and degenerate dimensions are 0",
        }
    }
}

/// Prints [`Check::as_str`], honouring width and alignment (the text output pads it).
impl std::fmt::Display for Check {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.pad(self.as_str())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_json_name_is_the_output_name() {
        for c in Check::ALL {
            let json = serde_json::to_string(&c).expect("a unit variant serializes");
            assert_eq!(json, format!("\"{}\"", c.as_str()));
        }
    }

    #[test]
    fn display_pads_like_the_name() {
        for c in Check::ALL {
            assert_eq!(format!("{c:<11}|"), format!("{:<11}|", c.as_str()));
        }
    }

    #[test]
    fn names_are_distinct() {
        let names: std::collections::BTreeSet<_> = Check::ALL.iter().map(|c| c.as_str()).collect();
        assert_eq!(names.len(), Check::ALL.len());
    }
}
