//! Activation checkpointing per transformer layer — the vision tower's, the VLM's, and the
//! `per_layer` quotient route's block at each VLM layer: a layer's forward keeps only its
//! inputs and outputs, and the backward pass runs the layer again to get its gradients.
//!
//! candle has no recompute hook and every op keeps its inputs alive, so the graph itself
//! cannot drop a layer's intermediates. Instead each checkpointed layer runs on leaf copies
//! of its inputs (`Var`s), and its outputs become new leaves: the step's graph then ends at
//! every layer boundary, and a layer's intermediates are freed as soon as it returns. The
//! [`Tape`] records, in order, each layer (what it was and its input and output leaves) and
//! each *bridge* (an on-graph tensor that entered a layer as a leaf copy).
//!
//! After the loss's own backward pass has filled the gradients of the leaves it reaches,
//! [`Tape::backward`] walks the tape from the end: a layer is run again on its input leaves
//! and `Σ_j sum(y_j · g_j)` (its outputs against their gradients, detached) is differentiated,
//! which gives its parameters' gradients and its inputs' (the previous layer's outputs');
//! a bridge differentiates `sum(x · g)` back into the graph it came from. Every gradient is
//! added into the step's store, so a parameter or leaf reached by several passes gets their
//! sum. A layer's recomputation is the same computation on the same values, so its outputs
//! and gradients are the first pass's; sums over several passes can differ from one pass's
//! in the order of their additions (the model's `execution` test states the bound).

use std::collections::HashSet;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, TensorId, Var};

use crate::error::Result;

/// A layer the tape can run again.
#[derive(Debug, Clone)]
pub(crate) enum Layer {
    /// SigLIP encoder layer `i`: `x → x`.
    Vision(usize),
    /// Gemma decoder layer `index` of the VLM, under its RoPE tables and attention mask:
    /// `x → (x, keys, values)`.
    Vlm {
        index: usize,
        cos: Tensor,
        sin: Tensor,
        mask: Tensor,
    },
    /// The `per_layer` quotient route at VLM layer `index`: `x → (keys, values, error)`.
    Quotient { index: usize, under: QuotientLayer },
}

/// What every layer of the `per_layer` quotient route runs under.
#[derive(Debug, Clone)]
pub(crate) struct QuotientLayer {
    /// The expert's RoPE tables at the prefix's positions.
    pub cos: Tensor,
    pub sin: Tensor,
    /// The prefix's key mask and valid-token column.
    pub mask: Tensor,
    pub valid: Tensor,
    /// The VLM's norms and projections enter as constants.
    pub frozen: bool,
}

#[derive(Debug, Clone)]
enum Entry {
    Layer {
        layer: Layer,
        inputs: Vec<Tensor>,
        outputs: Vec<Tensor>,
    },
    Bridge {
        on_graph: Tensor,
        leaf: Tensor,
    },
}

/// What a step's checkpointed layers recorded (see the module docs).
#[derive(Debug, Clone, Default)]
pub struct Tape {
    entries: Vec<Entry>,
}

/// How a stack of layers treats its activations.
pub(crate) enum LayerGraph<'t> {
    /// On the graph, every intermediate kept for the backward pass.
    Kept,
    /// Off the graph: no gradient is wanted, each layer's outputs are detached.
    Dropped,
    /// Checkpointed on this tape.
    Recomputed(&'t mut Tape),
}

impl LayerGraph<'_> {
    /// Runs `layer` on `inputs` by `run` (the layer's forward) as this graph wants it.
    pub(crate) fn run(
        &mut self,
        layer: Layer,
        inputs: &[Tensor],
        run: impl Fn(&Layer, &[Tensor]) -> Result<Vec<Tensor>>,
    ) -> Result<Vec<Tensor>> {
        match self {
            LayerGraph::Kept => run(&layer, inputs),
            LayerGraph::Dropped => Ok(run(&layer, inputs)?.iter().map(Tensor::detach).collect()),
            LayerGraph::Recomputed(tape) => {
                let inputs = inputs
                    .iter()
                    .map(|x| tape.leaf_for(x))
                    .collect::<Result<Vec<_>>>()?;
                let outputs = run(&layer, &inputs)?
                    .iter()
                    .map(leaf)
                    .collect::<Result<Vec<_>>>()?;
                tape.entries.push(Entry::Layer {
                    layer,
                    inputs,
                    outputs: outputs.clone(),
                });
                Ok(outputs)
            }
        }
    }
}

/// A leaf holding `x`'s values (a copy: candle's leaves own their storage).
fn leaf(x: &Tensor) -> Result<Tensor> {
    Ok(Var::from_tensor(&x.detach())?.into_inner())
}

impl Tape {
    /// Whether nothing was recorded.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// What a layer reads for `x`: a leaf as is (an earlier layer's output), a constant as
    /// is, an on-graph tensor through a new bridge.
    fn leaf_for(&mut self, x: &Tensor) -> Result<Tensor> {
        if x.is_variable() || !x.track_op() {
            return Ok(x.clone());
        }
        let copy = leaf(x)?;
        self.entries.push(Entry::Bridge {
            on_graph: x.clone(),
            leaf: copy.clone(),
        });
        Ok(copy)
    }

    /// The ids of every leaf the tape made.
    fn leaf_ids(&self) -> HashSet<TensorId> {
        let mut ids = HashSet::new();
        for entry in &self.entries {
            match entry {
                Entry::Layer {
                    inputs, outputs, ..
                } => ids.extend(inputs.iter().chain(outputs).map(Tensor::id)),
                Entry::Bridge { leaf, .. } => {
                    ids.insert(leaf.id());
                }
            }
        }
        ids
    }

    /// Completes `grads` (the loss's backward pass, which stopped at the tape's leaves) with
    /// the gradients through the recorded layers, `run` running a layer again; `params` are
    /// the parameters whose gradients are kept. The tape's own leaves leave `grads` as they
    /// are used.
    pub(crate) fn backward(
        self,
        grads: &mut GradStore,
        params: &[Var],
        run: impl Fn(&Layer, &[Tensor]) -> Result<Vec<Tensor>>,
    ) -> Result<()> {
        let mut wanted = self.leaf_ids();
        wanted.extend(params.iter().map(|p| p.as_tensor().id()));
        for entry in self.entries.into_iter().rev() {
            let (outputs, grads_out) = match entry {
                Entry::Layer {
                    layer,
                    inputs,
                    outputs,
                } => {
                    let grads_out: Vec<Option<Tensor>> =
                        outputs.iter().map(|y| grads.remove(y)).collect();
                    if grads_out.iter().all(Option::is_none) {
                        continue;
                    }
                    (run(&layer, &inputs)?, grads_out)
                }
                Entry::Bridge { on_graph, leaf } => (vec![on_graph], vec![grads.remove(&leaf)]),
            };
            let mut surrogate: Option<Tensor> = None;
            for (y, g) in outputs.iter().zip(&grads_out) {
                let Some(g) = g else { continue };
                let term = (y * g.detach())?.sum_all()?;
                surrogate = Some(match surrogate {
                    Some(s) => (s + term)?,
                    None => term,
                });
            }
            let Some(surrogate) = surrogate else { continue };
            let found = surrogate.backward()?;
            for id in found.get_ids().copied().collect::<Vec<_>>() {
                if !wanted.contains(&id) {
                    continue;
                }
                let Some(g) = found.get_id(id) else { continue };
                let sum = match grads.get_id(id) {
                    Some(before) => (before + g)?.detach(),
                    None => g.clone(),
                };
                grads.insert_id(id, sum);
            }
        }
        Ok(())
    }
}
