#!/usr/bin/env python3
"""QuoVLA's `tiny` preset in PyTorch: a CPU training-step benchmark and a cross-check.

The model, the parameter names and shapes (`ModelConfig::param_specs()`, openpi's keys) and the
objective follow crates/model (DESIGN §6, §7, §11) op for op:

* SigLIP: patch embedding (conv = the Rust reshape + matmul), learned position embedding,
  pre-LN encoder layers (LayerNorm eps 1e-6, MHA with biases, GELU-tanh MLP), post LayerNorm,
  linear projector.
* Gemma prefix: text embeddings × √d, bidirectional attention over real tokens (additive −1e9 on
  padding / missing-camera keys), RoPE half-split at positions cumsum(valid) − 1, GQA, RMSNorm
  x·(1+w), GeGLU (GELU-tanh); each layer's input x_ℓ and keys/values kept (π0.5's KV cache).
* Quotient block (the `per_layer` route, DESIGN §15): post-LN layer, MHA with biases and no
  RoPE, per-token symmetric quantizer Q_b (round half away from zero, like Rust's f32::round),
  gated STE Q_b(H_att) + (g·H_att − sg(g·H_att)), g = g_min + (1 − g_min)·σ(α), GELU-tanh MLP;
  applied (one set of weights) to each x_ℓ, then VLM layer ℓ's own norm and k/v projections.
* Action expert: adaRMS ([scale, shift, gate] = Dense(cond)); layer ℓ attends to the prefix
  keys/values of VLM layer ℓ (raw route) or of the quantized x_ℓ (quantized route); action
  tokens at n_valid + t, time MLP swish(W2 swish(W1 posemb(τ))) with periods 4e-3…4.
* Objective: L_q over real action dims; the raw route v_r = G(x_τ, τ | H) on the graph with its
  own L_r and, detached, the hinge's reference; N(v) with sqrt(var + 1e-12) + 1e-6, C(v) with
  first and second differences, L = L_q + L_r + λ_tc·mean([C(N(v_q)) − C(N(v_r))]_+).

Usage:
  python bench/torch_tiny.py [--iters N] [--warmup W] [--batch 8] [--json PATH]
  python bench/torch_tiny.py --check WEIGHTS.safetensors INPUTS.safetensors
      (files from `cargo run --release -p quovla-model --example dump_batch -- DIR`)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F

VT = "paligemma_with_expert.paligemma.model.vision_tower.vision_model"
LM = "paligemma_with_expert.paligemma.model.language_model"
EX = "paligemma_with_expert.gemma_expert.model"
MASKED = -1e9
BYTE_PAD, BYTE_BOS = 256, 257


# --------------------------------------------------------------------------- config


@dataclass
class Vision:
    image_size: int = 64
    patch_size: int = 8
    width: int = 128
    layers: int = 2
    heads: int = 4
    mlp: int = 256

    @property
    def tokens(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclass
class Gemma:
    width: int
    layers: int
    heads: int
    kv_heads: int
    head_dim: int
    mlp: int


@dataclass
class Quotient:
    enabled: bool = True
    layers: int = 1
    heads: int = 8
    mlp: int = 1024
    bits: int = 8
    gated: bool = True
    g_min: float = 0.1
    alpha_init: float = 0.0


@dataclass
class Objective:
    dual_branch: bool = True
    lambda_tc: float = 0.3
    lambda1: float = 1.0
    lambda2: float = 1.0
    # The hinge's derivative where C(N(v_q)) = C(N(v_r)) exactly: 0 (torch.relu, and JAX) or 1
    # (candle's relu backward uses `x >= 0`). Same forward value either way.
    hinge_grad_at_zero: float = 0.0


@dataclass
class Config:
    """`ModelConfig::tiny()`."""

    vision: Vision = field(default_factory=Vision)
    vlm: Gemma = field(default_factory=lambda: Gemma(256, 2, 4, 1, 64, 768))
    vocab: int = 259
    expert: Gemma = field(default_factory=lambda: Gemma(128, 2, 4, 1, 64, 512))
    quotient: Quotient = field(default_factory=Quotient)
    horizon: int = 50
    action_dim: int = 32
    max_token_len: int = 64
    rms_eps: float = 1e-6
    ln_eps: float = 1e-6
    rope_theta: float = 10_000.0


def param_specs(c: Config) -> list[tuple[str, tuple[int, ...], tuple]]:
    """`ModelConfig::param_specs()`: (name, shape, init) sorted by name."""
    s: list[tuple[str, tuple[int, ...], tuple]] = []

    def add(name, shape, init):
        s.append((name, tuple(shape), init))

    def linear(p, fan_in, fan_out, bias):
        add(f"{p}.weight", (fan_out, fan_in), ("normal", 1.0 / math.sqrt(fan_in)))
        if bias:
            add(f"{p}.bias", (fan_out,), ("zeros",))

    def layer_norm(p, w):
        add(f"{p}.weight", (w,), ("ones",))
        add(f"{p}.bias", (w,), ("zeros",))

    def zero_init(name):
        for i, (n, shape, _) in enumerate(s):
            if n == name:
                s[i] = (n, shape, ("zeros",))

    def gemma_layer(p, g: Gemma, cond):
        q, kv = g.heads * g.head_dim, g.kv_heads * g.head_dim
        linear(f"{p}.self_attn.q_proj", g.width, q, False)
        linear(f"{p}.self_attn.k_proj", g.width, kv, False)
        linear(f"{p}.self_attn.v_proj", g.width, kv, False)
        linear(f"{p}.self_attn.o_proj", q, g.width, False)
        linear(f"{p}.mlp.gate_proj", g.width, g.mlp, False)
        linear(f"{p}.mlp.up_proj", g.width, g.mlp, False)
        linear(f"{p}.mlp.down_proj", g.mlp, g.width, False)
        for norm in ("input_layernorm", "post_attention_layernorm"):
            if cond is not None:
                add(f"{p}.{norm}.dense.weight", (3 * g.width, cond), ("zeros",))
                add(f"{p}.{norm}.dense.bias", (3 * g.width,), ("zeros",))
            else:
                add(f"{p}.{norm}.weight", (g.width,), ("zeros",))

    v = c.vision
    add(f"{VT}.embeddings.patch_embedding.weight", (v.width, 3, v.patch_size, v.patch_size), ("normal", 0.02))
    add(f"{VT}.embeddings.patch_embedding.bias", (v.width,), ("zeros",))
    add(f"{VT}.embeddings.position_embedding.weight", (v.tokens, v.width), ("normal", 0.02))
    for i in range(v.layers):
        p = f"{VT}.encoder.layers.{i}"
        for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
            linear(f"{p}.self_attn.{proj}", v.width, v.width, True)
        layer_norm(f"{p}.layer_norm1", v.width)
        layer_norm(f"{p}.layer_norm2", v.width)
        linear(f"{p}.mlp.fc1", v.width, v.mlp, True)
        linear(f"{p}.mlp.fc2", v.mlp, v.width, True)
    layer_norm(f"{VT}.post_layernorm", v.width)
    linear("paligemma_with_expert.paligemma.model.multi_modal_projector.linear", v.width, c.vlm.width, True)
    add("paligemma_with_expert.paligemma.lm_head.weight", (c.vocab, c.vlm.width), ("normal", 0.02))
    for i in range(c.vlm.layers):
        gemma_layer(f"{LM}.layers.{i}", c.vlm, None)
    add(f"{LM}.norm.weight", (c.vlm.width,), ("zeros",))
    e = c.expert
    for i in range(e.layers):
        gemma_layer(f"{EX}.layers.{i}", e, e.width)
    add(f"{EX}.norm.dense.weight", (3 * e.width, e.width), ("zeros",))
    add(f"{EX}.norm.dense.bias", (3 * e.width,), ("zeros",))
    linear("action_in_proj", c.action_dim, e.width, True)
    linear("action_out_proj", e.width, c.action_dim, True)
    linear("time_mlp_in", e.width, e.width, True)
    linear("time_mlp_out", e.width, e.width, True)
    q = c.quotient
    if q.enabled:
        d = c.vlm.width
        for l in range(q.layers):
            p = f"quovla.quotient.layers.{l}"
            for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
                linear(f"{p}.attn.{proj}", d, d, True)
            layer_norm(f"{p}.ln_attn", d)
            linear(f"{p}.mlp.fc1", d, q.mlp, True)
            linear(f"{p}.mlp.fc2", q.mlp, d, True)
            layer_norm(f"{p}.ln_mlp", d)
            zero_init(f"{p}.attn.out_proj.weight")
            zero_init(f"{p}.mlp.fc2.weight")
        if q.gated:
            add("quovla.quotient.alpha", (1,), ("constant", q.alpha_init))
    s.sort(key=lambda t: t[0])
    return s


def init_params(c: Config, seed: int = 0) -> dict[str, torch.Tensor]:
    """Fresh parameters with the same init *scheme* as Rust (not the same numbers)."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for name, shape, init in param_specs(c):
        if init[0] == "normal":
            t = torch.randn(shape, generator=g) * init[1]
        elif init[0] == "zeros":
            t = torch.zeros(shape)
        elif init[0] == "ones":
            t = torch.ones(shape)
        else:
            t = torch.full(shape, float(init[1]))
        out[name] = t.requires_grad_(True)
    return out


# --------------------------------------------------------------------------- ops (ops.rs)


def linear(x, p, name, bias=True):
    return F.linear(x, p[f"{name}.weight"], p[f"{name}.bias"] if bias else None)


def softmax_last(x):
    # ops::softmax_last: a detached max, exp, sum.
    e = (x - x.amax(-1, keepdim=True).detach()).exp()
    return e / e.sum(-1, keepdim=True)


def rms_normalize(x, eps):
    return x / (x.square().mean(-1, keepdim=True) + eps).sqrt()


def gemma_rms_norm(x, w, eps):
    return rms_normalize(x, eps) * (w + 1.0)


def layer_norm(x, w, b, eps):
    mean = x.mean(-1, keepdim=True)
    c = x - mean
    var = c.square().mean(-1, keepdim=True)
    return c / (var + eps).sqrt() * w + b


def gelu_tanh(x):
    return F.gelu(x, approximate="tanh")


def rope_tables(positions: torch.Tensor, head_dim: int, theta: float):
    """positions [B, L] int64 → cos, sin [B, 1, L, head_dim] (half-split, f64 then f32)."""
    half = head_dim // 2
    inv = 1.0 / theta ** (2.0 * torch.arange(half, dtype=torch.float64) / head_dim)
    a = positions.to(torch.float64)[..., None] * inv  # [B, L, half]
    a = torch.cat([a, a], -1)[:, None]
    return a.cos().float(), a.sin().float()


def apply_rope(x, cos, sin):
    half = x.shape[-1] // 2
    x1, x2 = x[..., :half], x[..., half:]
    return x * cos + torch.cat([-x2, x1], -1) * sin


def split_heads(x, heads):
    b, l, w = x.shape
    return x.reshape(b, l, heads, w // heads).transpose(1, 2)


def attention(q, k, v, mask=None):
    """ops::attention: q [B,Hq,Lq,hd], k/v [B,Hkv,Lk,hd], mask additive [B,1,Lq|1,Lk]."""
    b, hq, lq, hd = q.shape
    hkv, lk = k.shape[1], k.shape[2]
    group = hq // hkv
    qg = q.reshape(b, hkv, group * lq, hd)
    logits = (qg @ k.transpose(-1, -2)) * (1.0 / math.sqrt(hd))
    if mask is not None:
        logits = (logits.reshape(b, hkv, group, lq, lk) + mask[:, None]).reshape(b, hkv, group * lq, lk)
    out = softmax_last(logits) @ v
    return out.reshape(b, hq, lq, hd).transpose(1, 2).reshape(b, lq, hq * hd)


def posemb_sincos(tau: torch.Tensor, dim: int, min_period: float, max_period: float):
    half = dim // 2
    frac = torch.arange(half, dtype=torch.float64) / max(half - 1, 1)
    period = min_period * (max_period / min_period) ** frac
    x = tau.to(torch.float64)[:, None] * (2.0 * math.pi) / period
    return torch.cat([x.sin(), x.cos()], -1).float()


def round_half_away(x):
    """f32::round (half away from zero); torch.round rounds half to even."""
    t = torch.trunc(x)
    return torch.where((x - t).abs() >= 0.5, t + torch.sign(x), t)


# --------------------------------------------------------------------------- model (model.rs)


class QuoVla:
    def __init__(self, c: Config, params: dict[str, torch.Tensor]):
        self.c = c
        self.p = params

    def embed_images(self, images):  # [N, 3, S, S] → [N, tokens, d]
        v, p, eps = self.c.vision, self.p, self.c.ln_eps
        x = F.conv2d(images, p[f"{VT}.embeddings.patch_embedding.weight"],
                     p[f"{VT}.embeddings.patch_embedding.bias"], stride=v.patch_size)
        x = x.flatten(2).transpose(1, 2) + p[f"{VT}.embeddings.position_embedding.weight"]
        for i in range(v.layers):
            l = f"{VT}.encoder.layers.{i}"
            h = layer_norm(x, p[f"{l}.layer_norm1.weight"], p[f"{l}.layer_norm1.bias"], eps)
            q = split_heads(linear(h, p, f"{l}.self_attn.q_proj"), v.heads)
            k = split_heads(linear(h, p, f"{l}.self_attn.k_proj"), v.heads)
            vv = split_heads(linear(h, p, f"{l}.self_attn.v_proj"), v.heads)
            x = x + linear(attention(q, k, vv), p, f"{l}.self_attn.out_proj")
            h = layer_norm(x, p[f"{l}.layer_norm2.weight"], p[f"{l}.layer_norm2.bias"], eps)
            x = x + linear(gelu_tanh(linear(h, p, f"{l}.mlp.fc1")), p, f"{l}.mlp.fc2")
        x = layer_norm(x, p[f"{VT}.post_layernorm.weight"], p[f"{VT}.post_layernorm.bias"], eps)
        return linear(x, p, "paligemma_with_expert.paligemma.model.multi_modal_projector.linear")

    def prefix(self, images, image_masks, token_ids, token_mask):
        """images [C, B, 3, S, S], image_masks [C, B] bool, token_ids/mask [B, L] → H [B, M, d],
        each layer's input and keys/values, valid [B, M] bool, positions [B, M] int64."""
        c, p = self.c, self.p
        cams, b = images.shape[0], images.shape[1]
        n = c.vision.tokens
        emb = self.embed_images(images.reshape(cams * b, *images.shape[2:]))
        parts = [emb[i * b:(i + 1) * b] for i in range(cams)]
        valid = [image_masks[i][:, None].expand(b, n) for i in range(cams)]
        table = p["paligemma_with_expert.paligemma.lm_head.weight"]
        parts.append(table[token_ids] * math.sqrt(c.vlm.width))
        valid.append(token_mask)
        x = torch.cat(parts, 1)
        valid = torch.cat(valid, 1)
        positions = (valid.long().cumsum(1) - 1).clamp(min=0)
        g = c.vlm
        cos, sin = rope_tables(positions, g.head_dim, c.rope_theta)
        mask = self.key_mask(valid, 0)
        inputs, kv = [], []
        for i in range(g.layers):
            inputs.append(x)
            x, k, v = self.vlm_layer(x, f"{LM}.layers.{i}", g, cos, sin, mask)
            kv.append((k, v))
        hidden = gemma_rms_norm(x, p[f"{LM}.norm.weight"], c.rms_eps)
        return {"hidden": hidden, "inputs": inputs, "kv": kv, "valid": valid, "positions": positions,
                "cos": cos, "sin": sin}

    @staticmethod
    def key_mask(valid, extra):
        b = valid.shape[0]
        ok = torch.cat([valid, torch.ones(b, extra, dtype=torch.bool)], 1) if extra else valid
        return torch.where(ok, 0.0, MASKED).to(torch.float32)[:, None, None, :]

    def vlm_kv(self, x, l, g, cos, sin):
        p = self.p
        h = gemma_rms_norm(x, p[f"{l}.input_layernorm.weight"], self.c.rms_eps)
        k = apply_rope(split_heads(linear(h, p, f"{l}.self_attn.k_proj", False), g.kv_heads), cos, sin)
        v = split_heads(linear(h, p, f"{l}.self_attn.v_proj", False), g.kv_heads)
        return h, k, v

    def vlm_layer(self, x, l, g, cos, sin, mask):
        p, eps = self.p, self.c.rms_eps
        h, k, v = self.vlm_kv(x, l, g, cos, sin)
        q = apply_rope(split_heads(linear(h, p, f"{l}.self_attn.q_proj", False), g.heads), cos, sin)
        x = x + linear(attention(q, k, v, mask), p, f"{l}.self_attn.o_proj", False)
        h = gemma_rms_norm(x, p[f"{l}.post_attention_layernorm.weight"], eps)
        return x + self.geglu(h, l), k, v

    def geglu(self, h, l):
        p = self.p
        gate = gelu_tanh(linear(h, p, f"{l}.mlp.gate_proj", False))
        up = linear(h, p, f"{l}.mlp.up_proj", False)
        return linear(gate * up, p, f"{l}.mlp.down_proj", False)

    # ---- quotient block (quotient.rs)

    def gate(self):
        q = self.c.quotient
        if not q.gated:
            return torch.ones(1)
        return torch.sigmoid(self.p["quovla.quotient.alpha"]) * (1.0 - q.g_min) + q.g_min

    @staticmethod
    def quantize(z, bits):
        z = z.detach()
        q_max = float((1 << (bits - 1)) - 1)
        amax = z.abs().amax(-1, keepdim=True)
        scale = amax * (1.0 / q_max)  # candle's `tensor / f64` is an affine multiply
        divisor = torch.where(amax > 0, scale, torch.ones_like(scale))
        return round_half_away(z / divisor).clamp(-q_max, q_max) * scale

    def quotient(self, hidden, valid):
        q, p, eps = self.c.quotient, self.p, self.c.ln_eps
        mask = self.key_mask(valid, 0)
        vcol = valid.float()[..., None]
        g = self.gate()
        x = hidden
        err = 0.0
        for l in range(q.layers):
            pre = f"quovla.quotient.layers.{l}"
            qh = split_heads(linear(x, p, f"{pre}.attn.q_proj"), q.heads)
            kh = split_heads(linear(x, p, f"{pre}.attn.k_proj"), q.heads)
            vh = split_heads(linear(x, p, f"{pre}.attn.v_proj"), q.heads)
            a = linear(attention(qh, kh, vh, mask), p, f"{pre}.attn.out_proj")
            h_att = layer_norm(x + a, p[f"{pre}.ln_attn.weight"], p[f"{pre}.ln_attn.bias"], eps)
            quantized = self.quantize(h_att, q.bits)
            gh = h_att * g
            h_hat = quantized + (gh - gh.detach())
            with torch.no_grad():
                hv = h_att * vcol
                den = hv.square().sum()
                err += float(((quantized * vcol - hv).square().sum() / den).sqrt()) if den > 0 else 0.0
            m = linear(gelu_tanh(linear(h_hat, p, f"{pre}.mlp.fc1")), p, f"{pre}.mlp.fc2")
            x = layer_norm(h_hat + m, p[f"{pre}.ln_mlp.weight"], p[f"{pre}.ln_mlp.bias"], eps)
        return x, err / max(q.layers, 1)

    # ---- action expert

    def context(self, kv, valid):
        t = self.c.horizon
        n = valid.long().sum(1, keepdim=True)
        action_positions = n + torch.arange(t)[None]
        return kv, self.key_mask(valid, t), action_positions

    def quantized_kv(self, pre):
        """The per_layer route: the block over each x_ℓ, then VLM layer ℓ's own k/v."""
        if not self.c.quotient.enabled:
            return pre["kv"], 0.0
        kv, err = [], 0.0
        for i, x in enumerate(pre["inputs"]):
            x_tilde, e = self.quotient(x, pre["valid"])
            err += e
            _, k, v = self.vlm_kv(x_tilde, f"{LM}.layers.{i}", self.c.vlm, pre["cos"], pre["sin"])
            kv.append((k, v))
        return kv, err / max(len(kv), 1)

    def time_cond(self, tau):
        pe = posemb_sincos(tau, self.c.expert.width, 4e-3, 4.0)
        h = F.silu(linear(pe, self.p, "time_mlp_in"))
        return F.silu(linear(h, self.p, "time_mlp_out"))

    def ada_rms(self, x, cond, name):
        w = self.c.expert.width
        m = linear(cond, self.p, f"{name}.dense")[:, None]
        scale, shift, gate = m[..., :w], m[..., w:2 * w], m[..., 2 * w:]
        return rms_normalize(x, self.c.rms_eps) * (scale + 1.0) + shift, gate

    def velocity(self, ctx, x_t, tau):
        e, p = self.c.expert, self.p
        kv, mask, action_positions = ctx
        cond = self.time_cond(tau)
        x = linear(x_t, p, "action_in_proj")
        cos, sin = rope_tables(action_positions, e.head_dim, self.c.rope_theta)
        for i, (pk, pv) in enumerate(kv):
            l = f"{EX}.layers.{i}"
            h, gate = self.ada_rms(x, cond, f"{l}.input_layernorm")
            q = apply_rope(split_heads(linear(h, p, f"{l}.self_attn.q_proj", False), e.heads), cos, sin)
            k = apply_rope(split_heads(linear(h, p, f"{l}.self_attn.k_proj", False), e.kv_heads), cos, sin)
            v = split_heads(linear(h, p, f"{l}.self_attn.v_proj", False), e.kv_heads)
            a = attention(q, torch.cat([pk, k], 2), torch.cat([pv, v], 2), mask)
            x = x + linear(a, p, f"{l}.self_attn.o_proj", False) * gate
            h, gate = self.ada_rms(x, cond, f"{l}.post_attention_layernorm")
            x = x + self.geglu(h, l) * gate
        y, _ = self.ada_rms(x, cond, f"{EX}.norm")
        return linear(y, p, "action_out_proj")

    # ---- objective (objective.rs)

    def loss(self, batch, obj: Objective):
        a, noise, tau = batch["actions"], batch["noise"], batch["tau"]
        raw_branch = self.c.quotient.enabled and obj.dual_branch
        t3 = tau[:, None, None]
        x_t = noise * t3 + a * (1.0 - t3)
        u = noise - a
        pre = self.prefix(batch["images"], batch["image_masks"], batch["token_ids"], batch["token_mask"])
        valid = pre["valid"]
        kv_q, qerr = self.quantized_kv(pre)
        v_q = self.velocity(self.context(kv_q, valid), x_t, tau)
        v_r = v_r_graph = None
        if raw_branch:
            # The raw route (π0.5): on the graph for L_r, detached for the hinge.
            v_r_graph = self.velocity(self.context(pre["kv"], valid), x_t, tau)
            v_r = v_r_graph.detach()
        real = batch["real_action_dims"]
        out = objective(v_q[..., :real], None if v_r is None else v_r[..., :real], u[..., :real],
                        replace(obj, dual_branch=raw_branch))
        if v_r_graph is not None:
            l_r = (v_r_graph[..., :real] - u[..., :real]).square().mean()
            out["l_r"] = l_r
            out["loss"] = out["loss"] + l_r
        hidden = pre["hidden"]
        out["quant_error"] = qerr
        out["gate"] = float(self.gate().detach().reshape(())) if self.c.quotient.enabled else 1.0
        out["hidden"], out["v_q"], out["v_r"] = hidden, v_q, v_r
        return out


def standardize(v):
    c = v - v.mean(1, keepdim=True)
    std = (c.square().mean(1, keepdim=True) + 1e-12).sqrt()
    return c / (std + 1e-6)


def temporal_complexity(v, l1, l2):
    _, t, d = v.shape
    first = v[:, 1:] - v[:, :-1]
    second = first[:, 1:] - first[:, :-1]
    return first.square().sum((1, 2)) * (l1 / ((t - 1) * d)) + second.square().sum((1, 2)) * (l2 / ((t - 2) * d))


def objective(v_q, v_r, u, obj: Objective):
    l_q = (v_q - u).square().mean()
    cq = temporal_complexity(standardize(v_q), obj.lambda1, obj.lambda2)
    out = {"l_q": l_q, "c_q": cq.mean(), "l_tc": torch.zeros(()), "l_r": torch.zeros(()), "c_r": None}
    loss = l_q
    if v_r is not None and obj.dual_branch:
        assert not v_r.requires_grad
        cr = temporal_complexity(standardize(v_r), obj.lambda1, obj.lambda2)
        diff = cq - cr
        if obj.hinge_grad_at_zero:
            hinge = diff * (diff >= 0).to(diff.dtype)  # candle: relu'(0) = 1
        else:
            hinge = diff.relu()
        l_tc = hinge.mean()
        out.update(c_r=cr.mean(), l_tc=l_tc, hinge_active=(cq > cr).float().mean(),
                   c_q_per_sample=cq.detach(), c_r_per_sample=cr.detach())
        loss = l_q + l_tc * obj.lambda_tc
    out["loss"] = loss
    return out


# --------------------------------------------------------------------------- batch


def bench_batch(c: Config, b: int, seed: int = 1):
    """The shapes of benches/model.rs: two cameras, byte prompts, 7 real action dims."""
    g = torch.Generator().manual_seed(seed)
    s = c.vision.image_size
    images = (torch.randn(2, b, 3, s, s, generator=g) * 0.5).clamp(-1, 1)
    ids = torch.full((b, c.max_token_len), BYTE_PAD, dtype=torch.long)
    mask = torch.zeros(b, c.max_token_len, dtype=torch.bool)
    for i in range(b):
        toks = [BYTE_BOS] + list(f"move to the red block {i}\n".encode())
        toks = toks[: c.max_token_len]
        ids[i, : len(toks)] = torch.tensor(toks)
        mask[i, : len(toks)] = True
    actions = torch.randn(b, c.horizon, c.action_dim, generator=g) * 0.5
    noise = torch.randn(b, c.horizon, c.action_dim, generator=g)
    tau = torch.rand(b, generator=g).pow(1 / 1.5) * 0.999 + 0.001
    return {"images": images, "image_masks": torch.ones(2, b, dtype=torch.bool), "token_ids": ids,
            "token_mask": mask, "actions": actions, "noise": noise, "tau": tau, "real_action_dims": 7}


# --------------------------------------------------------------------------- benchmark

VARIANTS = [
    # (name as in benches/model.rs, quotient, dual branch)
    ("quovla (quotient + raw branch)", True, True),
    ("quotient, no raw branch", True, False),
    ("plain pi05 forward (no quotient, no raw branch)", False, False),
]


def median_ms(f, iters, warmup):
    for _ in range(warmup):
        f()
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        f()
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


def bench_variant(quotient: bool, dual: bool, b: int, iters: int, warmup: int):
    c = Config()
    c.quotient.enabled = quotient
    params = init_params(c, 0)
    model = QuoVla(c, params)
    batch = bench_batch(c, b)
    obj = Objective(dual_branch=dual)
    plist = list(params.values())
    opt = torch.optim.AdamW(plist, lr=2.5e-5, betas=(0.9, 0.95), weight_decay=0.01)

    def forward():
        return model.loss(batch, obj)["loss"]

    def fwd_bwd():
        opt.zero_grad(set_to_none=True)
        forward().backward()

    def optimizer():  # the trainer's optimizer: global-norm clip 1.0, then AdamW
        torch.nn.utils.clip_grad_norm_(plist, 1.0)
        opt.step()

    def step_adamw():
        fwd_bwd()
        optimizer()

    def step_sgd():  # what benches/model.rs's "step" does: p -= 1e-6·g
        fwd_bwd()
        with torch.no_grad():
            for p in plist:
                if p.grad is not None:
                    p.sub_(p.grad, alpha=1e-6)

    # Forward: the loss with the autograd graph recorded (as candle's forward records it).
    fwd = median_ms(forward, iters, warmup)
    # Backward alone: a fresh forward before each timed backward.
    for _ in range(warmup):
        fwd_bwd()
    bts = []
    for _ in range(iters):
        opt.zero_grad(set_to_none=True)
        loss = forward()
        t0 = time.perf_counter()
        loss.backward()
        bts.append((time.perf_counter() - t0) * 1e3)
    bwd = statistics.median(bts)
    # Optimizer alone: clip + AdamW on the gradients left by the last backward.
    opt_ms = median_ms(optimizer, iters, warmup)
    adamw_only = median_ms(opt.step, iters, warmup)
    step = median_ms(step_adamw, iters, warmup)
    sgd = median_ms(step_sgd, iters, warmup)
    return {"forward_ms": fwd, "backward_ms": bwd, "optimizer_ms": opt_ms, "adamw_only_ms": adamw_only, "step_ms": step,
            "step_sgd_ms": sgd, "samples_per_s": b * 1e3 / step,
            "params": sum(p.numel() for p in plist)}


def run_bench(args):
    threads = os.cpu_count() or 1
    torch.set_num_threads(threads)
    print(f"torch {torch.__version__}, tiny preset, batch {args.batch}, CPU ({threads} threads), "
          f"median of {args.iters} after {args.warmup} warm-up", flush=True)
    results = {"torch_version": torch.__version__, "threads": threads, "batch": args.batch,
               "iters": args.iters, "warmup": args.warmup, "variants": {}}
    for name, quotient, dual in VARIANTS:
        r = bench_variant(quotient, dual, args.batch, args.iters, args.warmup)
        results["variants"][name] = r
        print(f"{name:<50} forward {r['forward_ms']:8.1f} ms  backward {r['backward_ms']:8.1f} ms  "
              f"clip+adamw {r['optimizer_ms']:6.1f} ms  step {r['step_ms']:8.1f} ms  "
              f"(sgd step {r['step_sgd_ms']:8.1f} ms; {r['samples_per_s']:.1f} samples/s)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return results


# --------------------------------------------------------------------------- cross-check


def run_check(weights_path, inputs_path, rust_json=None):
    from safetensors.torch import load_file

    torch.set_num_threads(os.cpu_count() or 1)
    c = Config()
    w = load_file(weights_path)
    names = {n for n, _, _ in param_specs(c)}
    missing, extra = names - set(w), set(w) - names
    if missing or extra:
        sys.exit(f"parameter names differ: missing {sorted(missing)[:5]}, extra {sorted(extra)[:5]}")
    for n, shape, _ in param_specs(c):
        if tuple(w[n].shape) != shape:
            sys.exit(f"{n}: shape {tuple(w[n].shape)} in the file, {shape} in param_specs")
    params = {n: t.float().requires_grad_(True) for n, t in w.items()}
    t = load_file(inputs_path)
    batch = {
        "images": t["images"].float(),
        "image_masks": t["image_masks"].bool(),
        "token_ids": t["token_ids"].long(),
        "token_mask": t["token_mask"].bool(),
        "actions": t["actions"].float(),
        "noise": t["noise"].float(),
        "tau": t["tau"].float(),
        "real_action_dims": int(t["real_action_dims"][0]),
    }
    model = QuoVla(c, params)
    out = model.loss(batch, Objective())
    out["loss"].backward()
    got = {k: float(out[k].detach()) for k in ("l_q", "l_tc", "l_r", "loss", "c_q", "c_r")}
    got.update(gate=out["gate"], quant_error=out["quant_error"])
    print("torch " + "  ".join(f"{k} {v:.7f}" for k, v in got.items()))
    report = {"torch": got, "tensors": {}, "grads": {}}

    def rel(a, b):
        a, b = a.double(), b.double()
        return float((a - b).norm() / b.norm().clamp_min(1e-30))

    for key, mine in (("ref.hidden", out["hidden"]), ("ref.v_q", out["v_q"]), ("ref.v_r", out["v_r"])):
        if key in t and mine is not None:
            r = rel(mine.detach(), t[key].float())
            report["tensors"][key] = r
            print(f"  {key:<12} relative L2 difference {r:.2e}")
    diff = (out["c_q_per_sample"] - out["c_r_per_sample"]) if out.get("c_r_per_sample") is not None else None
    if diff is not None:
        ties = int((diff == 0).sum())
        report["hinge_ties"] = ties
        print(f"  samples with C(N(v_q)) == C(N(v_r)) exactly (hinge at its kink): {ties} of {diff.numel()}")

    def compare_grads(label):
        grads, no_grad, zero_both = {}, [], []
        for n, p in params.items():
            key = f"grad.{n}"
            if key not in t:
                continue
            if p.grad is None:
                no_grad.append(n)
                continue
            if t[key].abs().max() == 0 and p.grad.abs().max() == 0:
                zero_both.append(n)
                grads[n] = 0.0
                continue
            grads[n] = rel(p.grad, t[key].float())
        if not grads:
            return grads
        worst = max(grads.items(), key=lambda kv: kv[1])
        print(f"  gradients [{label}] of {len(grads)} parameters ({len(zero_both)} exactly zero on both sides): "
              f"worst relative L2 difference {worst[1]:.2e} ({worst[0]})")
        for n, r in sorted(grads.items(), key=lambda kv: -kv[1])[:5]:
            if r > 1e-3:
                print(f"    {r:.2e}  {n}")
        if no_grad:
            print(f"  no torch gradient for: {no_grad}")
        return grads

    report["grads"] = compare_grads("torch hinge, relu'(0) = 0")
    if report["grads"] and diff is not None:
        # The same batch with candle's subgradient of the hinge at 0.
        for p in params.values():
            p.grad = None
        model.loss(batch, Objective(hinge_grad_at_zero=1.0))["loss"].backward()
        report["grads_candle_hinge"] = compare_grads("candle's hinge, relu'(0) = 1")
    if rust_json and os.path.exists(rust_json):
        with open(rust_json) as f:
            rust = json.load(f)
        report["rust"] = rust
        ok = True
        for k in ("l_q", "l_tc", "l_r", "loss", "c_q", "c_r", "gate", "quant_error"):
            if rust.get(k) is None:
                continue
            d = abs(got[k] - rust[k]) / max(abs(rust[k]), 1e-12)
            ok &= d <= 1e-4
            print(f"  {k:<12} rust {rust[k]:.7f}  torch {got[k]:.7f}  relative difference {d:.1e}")
        report["agree_1e-4"] = ok
        print("AGREE (≤ 1e-4 relative)" if ok else "DISAGREE (> 1e-4 relative)")
    return report


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument("--check", nargs=2, metavar=("WEIGHTS", "INPUTS"),
                    help="recompute the objective on a batch dumped by the Rust dump_batch example")
    ap.add_argument("--rust-json", help="with --check: rust_loss.json to compare against "
                    "(default: beside INPUTS)")
    args = ap.parse_args()
    if args.check:
        rust_json = args.rust_json or os.path.join(os.path.dirname(args.check[1]), "rust_loss.json")
        report = run_check(*args.check, rust_json)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(report, f, indent=2)
        return
    run_bench(args)


if __name__ == "__main__":
    main()
