//! The contiguous f32 buffers the kernels read and write: the slice behind a storage or a
//! tensor, zeroed outputs, and the row-by-row drivers the elementwise and per-row kernels
//! share (parallel over blocks of rows once a tensor is large enough to pay for it).

use candle_core::{CpuStorage, Layout, Result, Shape, Storage, Tensor};
use rayon::prelude::*;

/// Elements per parallel task: small tensors stay on one thread (the pool's wake-up costs
/// more than the work).
pub(super) const PAR_ELEMENTS: usize = 1 << 14;

/// `n` zeros, written in parallel when `n` is large: the kernels' outputs are allocated on
/// the calling thread, and zeroing them there leaves the other cores idle (bench/README.md).
pub(super) fn zeroed(n: usize) -> Vec<f32> {
    if n < PAR_ELEMENTS {
        return vec![0f32; n];
    }
    let mut v = Vec::with_capacity(n);
    v.par_extend(rayon::iter::repeat_n(0f32, n));
    v
}

/// The contiguous f32 slice a layout describes, or an error naming the op; every kernel's
/// inputs come through here, so it is also where [`super::composed_only`] stops a kernel that
/// should not have run.
pub(super) fn slice<'a>(storage: &'a CpuStorage, layout: &Layout, op: &str) -> Result<&'a [f32]> {
    super::refuse_inside_composed_only(op)?;
    let data = storage.as_slice::<f32>()?;
    match layout.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("{op}: input is not contiguous"),
    }
}

/// Runs `f(row_in, row_out)` over rows of `width`, in parallel when the tensor is large.
pub(super) fn rows_map(
    input: &[f32],
    width: usize,
    f: impl Fn(&[f32], &mut [f32]) + Sync,
) -> Vec<f32> {
    let mut out = zeroed(input.len());
    if width == 0 {
        return out;
    }
    if input.len() >= PAR_ELEMENTS {
        let rows_per_task = (PAR_ELEMENTS / width).max(1);
        out.par_chunks_mut(rows_per_task * width)
            .zip(input.par_chunks(rows_per_task * width))
            .for_each(|(o, i)| {
                for (o, i) in o.chunks_mut(width).zip(i.chunks(width)) {
                    f(i, o);
                }
            });
    } else {
        for (o, i) in out.chunks_mut(width).zip(input.chunks(width)) {
            f(i, o);
        }
    }
    out
}

/// Like [`rows_map`] over two inputs of the same shape.
fn rows_map2(
    a: &[f32],
    b: &[f32],
    width: usize,
    f: impl Fn(&[f32], &[f32], &mut [f32]) + Sync,
) -> Vec<f32> {
    let mut out = zeroed(a.len());
    if width == 0 {
        return out;
    }
    if a.len() >= PAR_ELEMENTS {
        let rows_per_task = (PAR_ELEMENTS / width).max(1);
        let n = rows_per_task * width;
        out.par_chunks_mut(n)
            .zip(a.par_chunks(n).zip(b.par_chunks(n)))
            .for_each(|(o, (a, b))| {
                for ((o, a), b) in o
                    .chunks_mut(width)
                    .zip(a.chunks(width))
                    .zip(b.chunks(width))
                {
                    f(a, b, o);
                }
            });
    } else {
        for ((o, a), b) in out
            .chunks_mut(width)
            .zip(a.chunks(width))
            .zip(b.chunks(width))
        {
            f(a, b, o);
        }
    }
    out
}

/// The last dimension of a layout (1 for a scalar).
pub(super) fn last_dim(layout: &Layout) -> usize {
    layout.dims().last().copied().unwrap_or(1)
}

/// A unary row kernel: forward `fwd(x_row, y_row)`, backward through `Grad`.
pub(super) fn unary_fwd(
    storage: &CpuStorage,
    layout: &Layout,
    op: &'static str,
    width: usize,
    f: impl Fn(&[f32], &mut [f32]) + Sync,
) -> Result<(CpuStorage, Shape)> {
    let x = slice(storage, layout, op)?;
    Ok((
        CpuStorage::F32(rows_map(x, width, f)),
        layout.shape().clone(),
    ))
}

/// A binary row kernel (used by the backward passes: `(saved, grad) → grad of input`).
pub(super) fn binary_fwd(
    s1: &CpuStorage,
    l1: &Layout,
    s2: &CpuStorage,
    l2: &Layout,
    op: &'static str,
    width: usize,
    f: impl Fn(&[f32], &[f32], &mut [f32]) + Sync,
) -> Result<(CpuStorage, Shape)> {
    if l1.shape() != l2.shape() {
        candle_core::bail!("{op}: shapes {:?} and {:?} differ", l1.shape(), l2.shape());
    }
    let a = slice(s1, l1, op)?;
    let b = slice(s2, l2, op)?;
    Ok((
        CpuStorage::F32(rows_map2(a, b, width, f)),
        l1.shape().clone(),
    ))
}

/// Runs `f` on the contiguous f32 data of `t` (a backward pass receives tensors, not
/// storages).
pub(super) fn with_data<R>(t: &Tensor, op: &str, f: impl FnOnce(&[f32]) -> Result<R>) -> Result<R> {
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(cpu) => f(slice(cpu, layout, op)?),
        _ => candle_core::bail!("{op}: not on the CPU"),
    }
}
