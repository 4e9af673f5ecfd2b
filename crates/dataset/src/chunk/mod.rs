//! The chunk dataset: one training example per frame, with the normalized, zero-padded
//! state and the next `horizon` actions already cut out, so a trainer reads a row and has
//! everything openpi's data pipeline would otherwise compute (docs/chunk-dataset.md).
//!
//! ```text
//! DIR/
//!   meta/chunk_info.json               horizon, max_dim, dims and names, norm stats checksum,
//!                                      source dataset, split, column features
//!   meta/norm_stats.json               the openpi norm stats the rows were normalized with
//!   data/train/file-NNN.parquet        rows of the training episodes
//!   data/validation/file-NNN.parquet   rows of the validation episodes
//! ```
//!
//! [`build_chunks`] writes it from any frame dataset [`Dataset::open`](crate::Dataset::open)
//! reads (ours, or LeRobot v3.0 with Parquet-stored features), atomically (a temporary folder
//! beside the target, renamed into place) and deterministically (reruns give byte-identical
//! files). [`ChunkDataset`] reads it back.
//!
//! Size: a row's `actions` repeats the actions of the next `horizon − 1` rows, so the naive
//! layout stores every action `horizon` times. The files are written PLAIN (no dictionary)
//! and zstd-compressed with pages as large as an episode, so each window is, to zstd, the
//! previous window shifted by one action: it costs about one new action plus a match, and
//! the chunk dataset stays within 2× the frame dataset's state + action bytes (the bound the
//! `chunk_size` test asserts; docs/chunk-dataset.md).
//!
//! Where things are: `options` and `error` (what [`build_chunks`] takes and how it fails),
//! `split` (which episodes are held out), `meta` (`chunk_info.json`), `schema` (the columns
//! and the Parquet settings), `normalize` (the norm stats and the normalizers),
//! `episode_rows` (one episode's rows as record batches), `data_files` (the rolling data
//! files of a split), `build` ([`build_chunks`], phase by phase) and `read`
//! ([`ChunkDataset`], [`ChunkRows`]).

mod build;
mod data_files;
mod episode_rows;
mod error;
mod meta;
mod normalize;
mod options;
mod read;
mod schema;
mod split;

pub use build::{build_chunks, ChunkSummary};
pub use episode_rows::action_windows;
pub use error::ChunkError;
pub use meta::{
    ChunkInfo, DataFiles, NormalizationMeta, SourceMeta, SplitMeta, VectorMeta, CHUNK_FORMAT,
    CHUNK_FORMAT_VERSION, CHUNK_INFO_PATH, CHUNK_NORM_STATS_PATH,
};
pub use normalize::normalizers;
pub use options::{ChunkOptions, StatsSource, DEFAULT_HORIZON};
pub use read::{parquet_column_bytes, ChunkDataset, ChunkRowReader, ChunkRows};
pub use schema::{
    chunk_schema, ACTIONS_COLUMN, ID_COLUMNS, PAD_COLUMN, PROMPT_COLUMN, STATE_COLUMN,
};
pub use split::{
    split_episodes, split_score, splitmix64, Split, DEFAULT_VAL_FRACTION, SPLIT_METHOD,
};
