//! Batches as both passes see them: row-major frames or one slice per dimension.

use crate::key::non_finite;
use crate::StatsError;

/// Rows per block: both passes walk a batch block by block, all dimensions of a block
/// before the next, so a row-major block (4096 rows × 32 dims × 4 B = 512 KiB) stays in
/// cache while each dimension's histogram is updated. Also at most the exact-sum flush
/// interval.
pub(crate) const BLOCK_ROWS: usize = 4096;

/// One batch of frames.
#[derive(Clone, Copy)]
pub(crate) enum Batch<'a> {
    /// `rows × dims` values, row-major.
    Rows { data: &'a [f32], dims: usize },
    /// One equally long slice per dimension.
    Columns(&'a [&'a [f32]]),
}

impl<'a> Batch<'a> {
    /// Checks the shape against `dims` and refuses NaN/±Inf, naming the first bad value in
    /// row-major order (row within the batch, then dimension).
    pub(crate) fn validated(self, dims: usize) -> Result<(Batch<'a>, usize), StatsError> {
        match self {
            Batch::Rows { data, dims: d } => {
                if d != dims {
                    return Err(StatsError::DimMismatch {
                        expected: dims,
                        got: d,
                    });
                }
                if !data.len().is_multiple_of(dims) {
                    return Err(StatsError::RaggedBatch {
                        len: data.len(),
                        dims,
                    });
                }
                if let Some(i) = data.iter().position(|v| non_finite(v.to_bits())) {
                    return Err(StatsError::NonFinite {
                        dim: i % dims,
                        row: (i / dims) as u64,
                        value: data[i],
                    });
                }
                Ok((self, data.len() / dims))
            }
            Batch::Columns(cols) => {
                if cols.len() != dims {
                    return Err(StatsError::DimMismatch {
                        expected: dims,
                        got: cols.len(),
                    });
                }
                let rows = cols.first().map_or(0, |c| c.len());
                if let Some((dim, c)) = cols.iter().enumerate().find(|(_, c)| c.len() != rows) {
                    return Err(StatsError::ColumnLength {
                        dim,
                        len: c.len(),
                        expected: rows,
                    });
                }
                // The first bad value in row-major order: smallest row, then smallest dim.
                let mut first: Option<(usize, usize)> = None;
                for (dim, c) in cols.iter().enumerate() {
                    let limit = first.map_or(rows, |(row, _)| row);
                    if let Some(row) = c[..limit].iter().position(|v| non_finite(v.to_bits())) {
                        first = Some((row, dim));
                    }
                }
                if let Some((row, dim)) = first {
                    return Err(StatsError::NonFinite {
                        dim,
                        row: row as u64,
                        value: cols[dim][row],
                    });
                }
                Ok((self, rows))
            }
        }
    }

    /// The values of dimension `dim` in rows `start..start + len`, as a strided walk:
    /// `(slice, offset of the first value, stride)`.
    #[inline]
    pub(crate) fn column(&self, dim: usize, start: usize) -> (&'a [f32], usize, usize) {
        match *self {
            Batch::Rows { data, dims } => (data, start * dims + dim, dims),
            Batch::Columns(cols) => (cols[dim], start, 1),
        }
    }

    /// Feeds the batch's `rows` rows to one state per dimension, `BLOCK_ROWS` rows at a time
    /// (so a dimension's block stays in cache while its state is updated): `update(state,
    /// slice, offset, stride, len)`, as [`Batch::column`] describes the strided walk.
    pub(crate) fn feed<S>(
        &self,
        rows: usize,
        per_dim: &mut [S],
        mut update: impl FnMut(&mut S, &'a [f32], usize, usize, usize),
    ) {
        let mut start = 0;
        while start < rows {
            let len = BLOCK_ROWS.min(rows - start);
            for (dim, state) in per_dim.iter_mut().enumerate() {
                let (data, offset, stride) = self.column(dim, start);
                update(state, data, offset, stride, len);
            }
            start += len;
        }
    }
}

/// Calls `f(bits)` for the `len` values of one dimension starting at `offset`, `stride`
/// apart.
#[inline(always)]
pub(crate) fn for_each_bits(
    data: &[f32],
    offset: usize,
    stride: usize,
    len: usize,
    mut f: impl FnMut(u32),
) {
    if len == 0 {
        return;
    }
    if stride == 1 {
        for v in &data[offset..offset + len] {
            f(v.to_bits());
        }
    } else {
        let end = offset + (len - 1) * stride + 1;
        for v in data[offset..end].iter().step_by(stride) {
            f(v.to_bits());
        }
    }
}
