"""The only part of the π0.5 reference that is ours: what LeRobot 0.4.4's PI05 expects of
the patched `transformers` (openpi's `transformers_replace` for 4.53.2, not on PyPI),
added to stock transformers 4.57 at import time.

LeRobot's `modeling_pi05` (its code, unchanged) builds `PaliGemmaForConditionalGeneration`
and `GemmaForCausalLM` and calls, besides stock pieces:

- `GemmaRMSNorm(dim, eps, cond_dim)` whose forward takes `cond` and returns `(y, gate)`:
  without a condition `y = x·rsqrt(mean(x²) + eps)·(1 + weight)`, gate `None`; with one
  (the action expert, `config.use_adarms`), no `weight` parameter but a `dense` Linear
  `cond_dim → 3·dim`, `[scale, shift, gate] = chunk(dense(cond), 3)` and
  `y = x·rsqrt(mean(x²) + eps)·(1 + scale) + shift` (the variance in float32);
- `modeling_gemma._gated_residual(x, y, gate)` = `x + y·gate` (`x + y` without a gate);
- `GemmaModel.forward(..., adarms_cond=...)`: the decoder layers with gated residuals and
  the final norm conditioned the same way, and **no** `×√hidden` on `inputs_embeds`
  (LeRobot scales the text embeddings itself and leaves image tokens unscaled, as openpi's
  JAX model does);
- `GemmaAttention` with a KV cache: `use_cache=True` appends to the cache (the prefix pass),
  `use_cache=False` attends to `cache[layer] ++ new` without storing it (each denoising
  step reads the prefix cache unchanged);
- `PaliGemmaModel.get_image_features` without stock's division by `√hidden`;
- `transformers.models.siglip.check.check_whether_transformers_replace_is_installed_correctly`.

SigLIP's own changes in `transformers_replace` are dtype casts only (no effect in float32).
Everything else — the PI05 model, its masks, positions, time embedding, flow matching and
sampler, Hugging Face's SigLIP, rotary embedding, attention and MLP — is theirs.
"""

from __future__ import annotations

import sys
import types

import torch
from torch import nn
from transformers.modeling_outputs import BaseModelOutputWithPast
from transformers.models.gemma import modeling_gemma
from transformers.models.paligemma import modeling_paligemma

_installed = False


class AdaptiveGemmaRMSNorm(nn.Module):
    """Gemma's RMSNorm, optionally modulated by a condition (adaRMS)."""

    def __init__(self, dim: int, eps: float = 1e-6, cond_dim: int | None = None):
        super().__init__()
        self.eps = eps
        self.dim = dim
        self.cond_dim = cond_dim
        if cond_dim is None:
            self.weight = nn.Parameter(torch.zeros(dim))
            self.dense = None
        else:
            self.dense = nn.Linear(cond_dim, 3 * dim, bias=True)
            nn.init.zeros_(self.dense.weight)

    def _normalize(self, x: torch.Tensor) -> torch.Tensor:
        variance = x.float().square().mean(dim=-1, keepdim=True)
        return x * torch.rsqrt(variance + self.eps)

    def forward(self, x, cond=None):
        dtype = x.dtype
        normed = self._normalize(x)
        if cond is None or self.dense is None:
            return (normed * (1.0 + self.weight.float())).to(dtype), None
        if cond.shape[-1] != self.cond_dim:
            raise ValueError(f"condition has {cond.shape[-1]} features, expected {self.cond_dim}")
        modulation = self.dense(cond)
        if x.dim() == 3:
            modulation = modulation[:, None, :]
        scale, shift, gate = modulation.chunk(3, dim=-1)
        y = normed * (1.0 + scale.float()) + shift.float()
        return y.to(dtype), gate.to(dtype)


def gated_residual(x, y, gate):
    if x is None:
        return y
    if y is None:
        return x
    return x + y if gate is None else x + y * gate


def _cached(past, layer_idx):
    layer = past.layers[layer_idx] if hasattr(past, "layers") else None
    if layer is not None:
        return layer.keys, layer.values
    return past[layer_idx]


def attention_forward(self, hidden_states, position_embeddings, attention_mask, past_key_values=None,
                      cache_position=None, use_cache=False, **kwargs):
    shape = (*hidden_states.shape[:-1], -1, self.head_dim)
    q = self.q_proj(hidden_states).view(shape).transpose(1, 2)
    k = self.k_proj(hidden_states).view(shape).transpose(1, 2)
    v = self.v_proj(hidden_states).view(shape).transpose(1, 2)
    cos, sin = position_embeddings
    q, k = modeling_gemma.apply_rotary_pos_emb(q, k, cos, sin)
    if past_key_values is not None:
        if use_cache:
            k, v = past_key_values.update(k, v, self.layer_idx, {"sin": sin, "cos": cos,
                                                                 "cache_position": cache_position})
        else:
            ck, cv = _cached(past_key_values, self.layer_idx)
            k = torch.cat([ck, k], dim=2)
            v = torch.cat([cv, v], dim=2)
    out, weights = modeling_gemma.eager_attention_forward(
        self, q, k, v, attention_mask, dropout=0.0, scaling=self.scaling)
    out = out.reshape(*hidden_states.shape[:-1], -1).contiguous()
    return self.o_proj(out), weights


def decoder_layer_forward(self, hidden_states, attention_mask=None, position_ids=None, past_key_values=None,
                          use_cache=False, cache_position=None, position_embeddings=None, adarms_cond=None,
                          **kwargs):
    residual = hidden_states
    h, gate = self.input_layernorm(hidden_states, adarms_cond)
    h, _ = self.self_attn(hidden_states=h, position_embeddings=position_embeddings, attention_mask=attention_mask,
                          past_key_values=past_key_values, cache_position=cache_position, use_cache=use_cache)
    hidden_states = gated_residual(residual, h, gate)
    residual = hidden_states
    h, gate = self.post_attention_layernorm(hidden_states, adarms_cond)
    return gated_residual(residual, self.mlp(h), gate)


def gemma_model_forward(self, input_ids=None, attention_mask=None, position_ids=None, past_key_values=None,
                        inputs_embeds=None, use_cache=None, cache_position=None, adarms_cond=None, **kwargs):
    if inputs_embeds is None:
        inputs_embeds = self.embed_tokens(input_ids)
    if use_cache and past_key_values is None:
        past_key_values = modeling_gemma.DynamicCache(config=self.config)
    if position_ids is None:
        seen = past_key_values.get_seq_length() if past_key_values is not None else 0
        position_ids = torch.arange(seen, seen + inputs_embeds.shape[1], device=inputs_embeds.device)[None]
    if cache_position is None:
        cache_position = position_ids[0]
    hidden = inputs_embeds
    position_embeddings = self.rotary_emb(hidden, position_ids)
    # The 4D additive mask LeRobot builds is used as given (stock's create_causal_mask does
    # the same with a 4D mask).
    for layer in self.layers[: self.config.num_hidden_layers]:
        hidden = layer(hidden, attention_mask=attention_mask, position_ids=position_ids,
                       past_key_values=past_key_values, use_cache=bool(use_cache), cache_position=cache_position,
                       position_embeddings=position_embeddings, adarms_cond=adarms_cond)
    hidden, _ = self.norm(hidden, adarms_cond)
    return BaseModelOutputWithPast(last_hidden_state=hidden,
                                   past_key_values=past_key_values if use_cache else None)


def image_features(self, pixel_values):
    return self.multi_modal_projector(self.vision_tower(pixel_values).last_hidden_state)


def install() -> None:
    """Patches transformers in place (idempotent). Call before building LeRobot's PI05."""
    global _installed
    if _installed:
        return
    modeling_gemma.GemmaRMSNorm = AdaptiveGemmaRMSNorm
    modeling_gemma._gated_residual = gated_residual
    modeling_gemma.GemmaAttention.forward = attention_forward
    modeling_gemma.GemmaDecoderLayer.forward = decoder_layer_forward
    modeling_gemma.GemmaModel.forward = gemma_model_forward
    modeling_paligemma.PaliGemmaModel.get_image_features = image_features

    _orig_layer_init = modeling_gemma.GemmaDecoderLayer.__init__

    def layer_init(self, config, layer_idx):
        _orig_layer_init(self, config, layer_idx)
        cond = config.adarms_cond_dim if getattr(config, "use_adarms", False) else None
        self.input_layernorm = AdaptiveGemmaRMSNorm(config.hidden_size, config.rms_norm_eps, cond)
        self.post_attention_layernorm = AdaptiveGemmaRMSNorm(config.hidden_size, config.rms_norm_eps, cond)

    _orig_model_init = modeling_gemma.GemmaModel.__init__

    def model_init(self, config):
        _orig_model_init(self, config)
        cond = config.adarms_cond_dim if getattr(config, "use_adarms", False) else None
        self.norm = AdaptiveGemmaRMSNorm(config.hidden_size, config.rms_norm_eps, cond)

    real_init_weights = modeling_gemma.GemmaPreTrainedModel._init_weights

    def init_weights(self, module):
        # Stock zeroes every "RMSNorm"'s weight; the conditioned one has none.
        if isinstance(module, AdaptiveGemmaRMSNorm):
            if module.dense is None:
                module.weight.data.zero_()
            else:
                module.dense.weight.data.zero_()
            return
        real_init_weights(self, module)

    modeling_gemma.GemmaPreTrainedModel._init_weights = init_weights
    modeling_gemma.GemmaDecoderLayer.__init__ = layer_init
    modeling_gemma.GemmaModel.__init__ = model_init

    check = types.ModuleType("transformers.models.siglip.check")
    check.check_whether_transformers_replace_is_installed_correctly = lambda: True
    sys.modules["transformers.models.siglip.check"] = check
    import transformers.models.siglip as siglip_pkg

    siglip_pkg.check = check
    _installed = True
