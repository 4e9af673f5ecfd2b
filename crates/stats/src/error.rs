//! The one error type of this crate.

/// Why statistics or normalization could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatsError {
    /// Frames must have at least one value.
    #[error("frames must have at least one dimension")]
    ZeroDims,
    /// A row-major batch whose length is not a multiple of the frame width.
    #[error("batch of {len} values is not a whole number of frames of {dims} values")]
    RaggedBatch {
        /// Values in the batch.
        len: usize,
        /// Values per frame.
        dims: usize,
    },
    /// Per-dimension slices of different lengths.
    #[error("column of dimension {dim} has {len} values, the first column {expected}")]
    ColumnLength {
        /// The offending dimension.
        dim: usize,
        /// Its length.
        len: usize,
        /// The length of the first column.
        expected: usize,
    },
    /// NaN or ±Inf in the data: statistics over it would be meaningless, so the pass fails.
    #[error("non-finite value {value} in dimension {dim} at row {row} of the batch")]
    NonFinite {
        /// The dimension (0-based).
        dim: usize,
        /// The row (frame) within the batch (0-based).
        row: u64,
        /// The value (NaN, inf or -inf).
        value: f32,
    },
    /// Shapes that do not match (frame widths, merged states).
    #[error("expected {expected} dimensions, got {got}")]
    DimMismatch {
        /// The width this object was built for.
        expected: usize,
        /// The width given.
        got: usize,
    },
    /// Statistics of no frames are undefined.
    #[error("no frames: statistics of an empty dataset are undefined")]
    Empty,
    /// Pass 2 was fed a different number of frames than pass 1.
    #[error("pass 2 saw {pass2} frames, pass 1 saw {pass1}: both passes must see the same data")]
    Pass2CountMismatch {
        /// Frames in pass 1.
        pass1: u64,
        /// Frames in pass 2.
        pass2: u64,
    },
    /// Pass 2 found other values than pass 1 counted in one of the buckets it looks at.
    #[error(
        "dimension {dim}: pass 2 found {pass2} values in bucket {bucket:#06x}, pass 1 counted {pass1}: both passes must see the same data"
    )]
    Pass2Mismatch {
        /// The dimension.
        dim: usize,
        /// The histogram bucket (top 16 bits of the order-preserving key).
        bucket: u16,
        /// Values pass 1 counted there.
        pass1: u64,
        /// Values pass 2 found there.
        pass2: u64,
    },
    /// Merged states would count more than 2^64 frames.
    #[error("merged frame count overflows u64")]
    CountOverflow,
    /// Pass-2 states planned from different pass-1 results cannot be merged.
    #[error("cannot merge pass-2 states planned from different pass-1 results")]
    IncompatiblePass2,
    /// The real dimension does not fit the padded width.
    #[error("real dimension {dims} exceeds max_dim {max_dim}")]
    DimExceedsMax {
        /// The real width.
        dims: usize,
        /// The padded width.
        max_dim: usize,
    },
    /// A normalizer with different numbers of q01 and q99 values.
    #[error("normalizer has {q01} q01 values but {q99} q99 values")]
    NormalizerShape {
        /// Length of q01.
        q01: usize,
        /// Length of q99.
        q99: usize,
    },
    /// An output buffer of the wrong length.
    #[error("output buffer has {len} values, expected {expected}")]
    OutputLength {
        /// Its length.
        len: usize,
        /// The length needed.
        expected: usize,
    },
    /// Quantile normalization needs q01 and q99, which the stats file lacks.
    #[error("stats have no q01/q99: quantile normalization needs them")]
    MissingQuantiles,
    /// An encoded pass state that is not valid.
    #[error("invalid encoded stats state at byte {offset}: {reason}")]
    Decode {
        /// Byte offset where decoding failed.
        offset: usize,
        /// What was wrong.
        reason: &'static str,
    },
}
