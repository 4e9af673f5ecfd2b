//! Splitting `[B, L, H·hd]` into heads `[B, H, L, hd]` in one pass (merging back is its
//! backward).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

use super::rows::{slice, zeroed, PAR_ELEMENTS};

/// `[B, L, H·hd] → [B, H, L, hd]` (with `heads` H) in one pass, and its inverse. Composed,
/// the split is a reshape, a transpose and a copy: three graph nodes, each with its own
/// zeroed gradient and addition in candle's backward.
struct Heads {
    heads: usize,
    /// `true`: split `[B, L, H·hd]` into `[B, H, L, hd]`; `false`: merge back.
    split: bool,
}

impl CustomOp1 for Heads {
    fn name(&self) -> &'static str {
        if self.split {
            "quovla-split-heads"
        } else {
            "quovla-merge-heads"
        }
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        let h = self.heads;
        let (len, hd, out_shape) = if self.split {
            let (b, len, w) = l.shape().dims3()?;
            if h == 0 || w % h != 0 {
                candle_core::bail!("split-heads: width {w} into {h} heads");
            }
            (len, w / h, Shape::from((b, h, len, w / h)))
        } else {
            let (b, hh, len, hd) = l.shape().dims4()?;
            if hh != h {
                candle_core::bail!("merge-heads: {hh} heads, expected {h}");
            }
            (len, hd, Shape::from((b, len, h * hd)))
        };
        let mut y = zeroed(x.len());
        if !y.is_empty() {
            // One task per batch entry; inside it, the head-major and token-major blocks.
            let block = len * h * hd;
            let per_entry = |(xb, yb): (&[f32], &mut [f32])| {
                for t in 0..len {
                    for head in 0..h {
                        let token_major = (t * h + head) * hd;
                        let head_major = (head * len + t) * hd;
                        let (src, dst) = if self.split {
                            (token_major, head_major)
                        } else {
                            (head_major, token_major)
                        };
                        yb[dst..dst + hd].copy_from_slice(&xb[src..src + hd]);
                    }
                }
            };
            if x.len() >= PAR_ELEMENTS {
                x.par_chunks(block)
                    .zip(y.par_chunks_mut(block))
                    .for_each(per_entry);
            } else {
                x.chunks(block).zip(y.chunks_mut(block)).for_each(per_entry);
            }
        }
        Ok((CpuStorage::F32(y), out_shape))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let inverse = Heads {
            heads: self.heads,
            split: !self.split,
        };
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&inverse)?))
    }
}

/// Splits `x [B, L, H·hd]` into heads `[B, H, L, hd]`, fused (f32 on the CPU).
pub fn split_heads(x: &Tensor, heads: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Heads { heads, split: true })
}
