//! The matrix products under the linear, gated-GELU and attention ops: a bounds-checked
//! strided view of a matrix and the one call into the `gemm` crate (candle's own).

use candle_core::Result;
use gemm::Parallelism;

use super::rows::zeroed;

/// A read-only strided view of a `rows × cols` f32 matrix: element `(i, j)` is
/// `data[i·row_stride + j·col_stride]`.
#[derive(Clone, Copy)]
pub(super) struct Mat<'a> {
    pub(super) data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> Mat<'a> {
    /// A row-major `rows × cols` matrix at the start of `data`.
    pub(super) fn rows(data: &'a [f32], rows: usize, cols: usize) -> Result<Self> {
        Mat {
            data,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
        .checked()
    }

    /// The transpose (a view: the strides swap).
    pub(super) fn t(self) -> Self {
        Mat {
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }

    fn checked(self) -> Result<Self> {
        let inside = match last_index(self.rows, self.cols, self.row_stride, self.col_stride) {
            Ok(Some(last)) => last < self.data.len(),
            Ok(None) => true,
            Err(()) => false,
        };
        if !inside {
            candle_core::bail!(
                "matrix view {}×{} (strides {}, {}) past a slice of {}",
                self.rows,
                self.cols,
                self.row_stride,
                self.col_stride,
                self.data.len()
            );
        }
        Ok(self)
    }
}

/// The largest index a strided view touches: `None` when it is empty, an error when it does
/// not fit in `usize`.
fn last_index(
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
) -> std::result::Result<Option<usize>, ()> {
    if rows == 0 || cols == 0 {
        return Ok(None);
    }
    let along_rows = (rows - 1).checked_mul(row_stride).ok_or(())?;
    let along_cols = (cols - 1).checked_mul(col_stride).ok_or(())?;
    along_rows.checked_add(along_cols).map(Some).ok_or(())
}

/// `dst ← scale · a · b`, or `dst ← dst + scale · a · b` with `accumulate`, for a row-major
/// `dst` of `a.rows × b.cols`. Every index gemm touches is checked against the slices first.
// The workspace denies unsafe code; gemm's entry point takes raw pointers and strides, and
// this is the one place that calls it.
#[allow(unsafe_code)]
pub(super) fn matmul(
    dst: &mut [f32],
    accumulate: bool,
    a: Mat<'_>,
    b: Mat<'_>,
    scale: f32,
    parallelism: Parallelism,
) -> Result<()> {
    let (m, k, n) = (a.rows, a.cols, b.cols);
    if b.rows != k {
        candle_core::bail!("matmul: {m}×{k} by {}×{n}", b.rows);
    }
    if m.checked_mul(n) != Some(dst.len()) {
        candle_core::bail!("matmul: destination of {} for {m}×{n}", dst.len());
    }
    let (a, b) = (a.checked()?, b.checked()?);
    // gemm takes isize strides. A dimension of length 1 never moves along its stride, so any
    // stride (even one past isize) is replaced by 1 there rather than cast.
    let stride = |len: usize, stride: usize| -> Result<isize> {
        if len <= 1 {
            return Ok(1);
        }
        isize::try_from(stride)
            .map_err(|_| candle_core::Error::Msg(format!("matmul: stride {stride} past isize")))
    };
    let (a_rs, a_cs) = (stride(a.rows, a.row_stride)?, stride(a.cols, a.col_stride)?);
    let (b_rs, b_cs) = (stride(b.rows, b.row_stride)?, stride(b.cols, b.col_stride)?);
    let dst_rs = isize::try_from(n)
        .map_err(|_| candle_core::Error::Msg(format!("matmul: {n} columns past isize")))?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    if k == 0 {
        if !accumulate {
            dst.fill(0.0);
        }
        return Ok(());
    }
    // SAFETY: `a` and `b` were checked to stay inside their slices for every (i, j) of their
    // shapes, and `dst` is exactly `m × n`, row-major (distinct elements never alias); gemm
    // reads `a` (m×k), `b` (k×n) and writes only `dst`, and the `&mut` borrow excludes any
    // other access meanwhile. The strides were converted to isize without wrapping.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            dst_rs,
            accumulate,
            a.data.as_ptr(),
            a_cs,
            a_rs,
            b.data.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            scale,
            false,
            false,
            false,
            parallelism,
        );
    }
    Ok(())
}

/// All of rayon's threads for one large product (gemm itself falls back to one thread on
/// small ones).
pub(super) const ALL_THREADS: Parallelism = Parallelism::Rayon(0);

/// `scale · a · b` into a fresh row-major buffer, on all threads.
pub(super) fn product(a: Mat<'_>, b: Mat<'_>, scale: f32) -> Result<Vec<f32>> {
    let mut dst = zeroed(a.rows * b.cols);
    matmul(&mut dst, false, a, b, scale, ALL_THREADS)?;
    Ok(dst)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn views_past_their_slice_and_mismatched_products_are_refused() {
        let data = [1f32, 2.0, 3.0, 4.0, 5.0, 6.0];
        assert!(Mat::rows(&data, 2, 3).is_ok());
        assert!(Mat::rows(&data, 3, 3).is_err(), "needs 9 elements");
        assert!(
            Mat::rows(&data, 0, 100).is_ok(),
            "an empty view touches nothing"
        );
        let huge = Mat {
            data: &data,
            rows: 2,
            cols: 2,
            row_stride: usize::MAX,
            col_stride: 1,
        };
        assert!(
            huge.checked().is_err(),
            "an index past usize is refused, not wrapped"
        );
        let a = Mat::rows(&data, 2, 3).unwrap();
        let mut dst = vec![0f32; 4];
        assert!(
            matmul(&mut dst, false, a, a, 1.0, Parallelism::None).is_err(),
            "2×3 by 2×3"
        );
        let mut short = vec![0f32; 3];
        assert!(matmul(&mut short, false, a, a.t(), 1.0, Parallelism::None).is_err());
        // And a product that fits: [[1,2,3],[4,5,6]]·[[1,2,3],[4,5,6]]ᵀ = [[14,32],[32,77]].
        matmul(&mut dst, false, a, a.t(), 1.0, Parallelism::None).unwrap();
        assert_eq!(dst, [14.0, 32.0, 32.0, 77.0]);
        // Accumulating with a scale: dst + 0.5·(a·aᵀ).
        matmul(&mut dst, true, a, a.t(), 0.5, Parallelism::None).unwrap();
        assert_eq!(dst, [21.0, 48.0, 48.0, 115.5]);
    }
}
