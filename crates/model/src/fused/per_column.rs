//! A bias added to, or a gain multiplying, every row, and the column sums that are their
//! gradients, summed over fixed row blocks so the bits do not depend on the thread count.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::rows::{last_dim, rows_map, slice, PAR_ELEMENTS};

/// `y = x + b` for `x [.., C]` and `b [C]`. candle's `broadcast_add` backward reduces the
/// gradient to `b`'s shape with a strided single-threaded sum over every leading dim
/// (bench/README.md); here the bias gradient is a column sum over row blocks.
struct AddBias;

/// `y[r, c] = f(x[r, c], v[c])` for `x [.., C]` and a per-column vector `v [C]` (a bias, a
/// gain: `vector` names it in the error for a `v` of another shape).
fn per_column_fwd(
    op: &str,
    vector: &str,
    (xs, xl): (&CpuStorage, &Layout),
    (vs, vl): (&CpuStorage, &Layout),
    f: impl Fn(f32, f32) -> f32 + Sync,
) -> Result<(CpuStorage, Shape)> {
    let x = slice(xs, xl, op)?;
    let v = slice(vs, vl, op)?;
    let c = last_dim(xl);
    if vl.dims() != [c] {
        candle_core::bail!("{op}: {vector} {:?} for rows of {c}", vl.dims());
    }
    Ok((
        CpuStorage::F32(rows_map(x, c, |x, y| {
            for ((y, &x), &v) in y.iter_mut().zip(x).zip(v) {
                *y = f(x, v);
            }
        })),
        xl.shape().clone(),
    ))
}

/// Column sums of `g [rows, C]` into `[C]`.
pub(super) struct ColumnSum;

/// Rows per block of [`ColumnSum`]: fixed, so the partial sums (and their order) do not
/// depend on the thread count and the result is the same bits on every run.
const COLUMN_SUM_ROWS: usize = 64;

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "quovla-add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        per_column_fwd(self.name(), "bias", (s1, l1), (s2, l2), |x, b| x + b)
    }

    fn bwd(
        &self,
        _x: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let db = grad.contiguous()?.apply_op1_no_bwd(&ColumnSum)?;
        Ok((Some(grad.clone()), Some(db)))
    }
}

impl CustomOp1 for ColumnSum {
    fn name(&self) -> &'static str {
        "quovla-column-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = slice(s, l, self.name())?;
        let c = last_dim(l);
        Ok((CpuStorage::F32(column_sums(g, c)), Shape::from(c)))
    }
}

/// Column sums of `g`, rows of `c`, over fixed blocks of [`COLUMN_SUM_ROWS`] rows (in
/// parallel when large) added in order: the same bits whatever the thread count.
pub(super) fn column_sums(g: &[f32], c: usize) -> Vec<f32> {
    column_sums_weighted(g, None, c)
}

/// [`column_sums`] of `g ⊙ w` when `w` (the same shape) is given.
fn column_sums_weighted(g: &[f32], w: Option<&[f32]>, c: usize) -> Vec<f32> {
    if c == 0 {
        return Vec::new();
    }
    let block = COLUMN_SUM_ROWS * c;
    let add_rows = |(i, rows): (usize, &[f32])| {
        let mut acc = vec![0f32; c];
        match w {
            Some(w) => {
                let w = &w[i * block..][..rows.len()];
                for (row, wrow) in rows.chunks(c).zip(w.chunks(c)) {
                    for ((a, &v), &u) in acc.iter_mut().zip(row).zip(wrow) {
                        *a += v * u;
                    }
                }
            }
            None => {
                for row in rows.chunks(c) {
                    for (a, &v) in acc.iter_mut().zip(row) {
                        *a += v;
                    }
                }
            }
        }
        acc
    };
    let partials: Vec<Vec<f32>> = if g.len() >= PAR_ELEMENTS {
        g.par_chunks(block).enumerate().map(add_rows).collect()
    } else {
        g.chunks(block).enumerate().map(add_rows).collect()
    };
    let mut sum = vec![0f32; c];
    for p in &partials {
        for (s, &v) in sum.iter_mut().zip(p) {
            *s += v;
        }
    }
    sum
}

/// `y = x ⊙ g` for `x [.., C]` and `g [C]` (a normalization's gain). As with the bias,
/// candle's `broadcast_mul` backward reduced the gain's gradient with a strided
/// single-threaded sum; here it is a blocked column sum of `dy ⊙ x`.
pub(super) struct ScaleColumns;

/// `Σ_rows a ⊙ b` over rows of `C`: the gain's gradient.
pub(super) struct ColumnDot;

impl CustomOp2 for ScaleColumns {
    fn name(&self) -> &'static str {
        "quovla-scale-columns"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        per_column_fwd(self.name(), "gain", (s1, l1), (s2, l2), |x, g| x * g)
    }

    fn bwd(
        &self,
        x: &Tensor,
        g: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let dx = grad.apply_op2_no_bwd(g, &ScaleColumns)?;
        let dg = grad.apply_op2_no_bwd(x, &ColumnDot)?;
        Ok((Some(dx), Some(dg)))
    }
}

impl CustomOp2 for ColumnDot {
    fn name(&self) -> &'static str {
        "quovla-column-dot"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            candle_core::bail!("column-dot: shapes {:?} and {:?}", l1.dims(), l2.dims());
        }
        let a = slice(s1, l1, self.name())?;
        let b = slice(s2, l2, self.name())?;
        let c = last_dim(l1);
        Ok((
            CpuStorage::F32(column_sums_weighted(a, Some(b), c)),
            Shape::from(c),
        ))
    }
}

/// `x ⊙ g` with `g [C]` multiplying every row of `x [.., C]`, fused (f32 on the CPU).
pub fn scale_columns(x: &Tensor, g: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&g.contiguous()?, ScaleColumns)
}

/// `x + b` with `b [C]` added to every row of `x [.., C]`, fused (f32 on the CPU).
pub fn add_bias(x: &Tensor, b: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op2(&b.contiguous()?, AddBias)
}
