"""LeRobot 0.4.4's PI05 (its code, over `lerobot_shim`) at a reduced size, with random
weights, and the numbers quovla must reproduce for one observation, noise and τ.

The sizes are patched where LeRobot takes them: `get_gemma_config` for the two Gemma variants
(a few narrow layers; 8 query heads and 1 KV head as both real variants have — LeRobot's
joint attention hard-codes 8 heads) and the SigLIP config handed to
`PaliGemmaForConditionalGeneration` (LeRobot fixes its width to So400m's otherwise).
Everything is float32 on the CPU.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import lerobot_shim

lerobot_shim.install()

import torch  # noqa: E402
from lerobot.policies.pi05 import modeling_pi05  # noqa: E402
from lerobot.policies.pi05.configuration_pi05 import PI05Config  # noqa: E402
from safetensors.torch import save_file, save_model  # noqa: E402
from torch import nn  # noqa: E402
from transformers.models.gemma import modeling_gemma  # noqa: E402

VOCAB = 257_152
IMAGE = 56
PATCH = 14
HORIZON = 8
ACTION_DIM = 12
STEPS = 10
SIZES = {
    "vision": dict(width=32, layers=2, heads=4, mlp=64),
    # name → (width, depth, mlp, heads, kv_heads, head_dim)
    "gemma_2b": (64, 2, 128, 8, 1, 16),
    "gemma_300m": (32, 2, 64, 8, 1, 16),
}

_real_gemma_config = modeling_pi05.get_gemma_config
_real_paligemma = modeling_pi05.PaliGemmaForConditionalGeneration


def _small_gemma_config(variant: str):
    width, depth, mlp, heads, kv_heads, head_dim = SIZES[variant]
    return modeling_pi05.GemmaConfig(width=width, depth=depth, mlp_dim=mlp, num_heads=heads,
                                     num_kv_heads=kv_heads, head_dim=head_dim)


def _small_paligemma(config):
    v = SIZES["vision"]
    vc = config.vision_config
    vc.hidden_size = v["width"]
    vc.num_hidden_layers = v["layers"]
    vc.num_attention_heads = v["heads"]
    vc.intermediate_size = v["mlp"]
    vc.patch_size = PATCH
    vc.image_size = IMAGE
    vc.projection_dim = config.text_config.hidden_size
    config.projection_dim = config.text_config.hidden_size
    config.hidden_size = config.text_config.hidden_size
    return _real_paligemma(config=config)


modeling_pi05.get_gemma_config = _small_gemma_config
modeling_pi05.PaliGemmaForConditionalGeneration = _small_paligemma


def quovla_model_config() -> dict:
    """The same sizes as a quovla model config (`quovla forward --model FILE`)."""

    def gemma(variant):
        width, depth, mlp, heads, kv_heads, head_dim = SIZES[variant]
        return dict(width=width, layers=depth, heads=heads, kv_heads=kv_heads, head_dim=head_dim, mlp=mlp)

    v = SIZES["vision"]
    return {
        "preset": "pi05-reduced",
        "vision": dict(image_size=IMAGE, patch_size=PATCH, width=v["width"], layers=v["layers"],
                       heads=v["heads"], mlp=v["mlp"]),
        "vlm": gemma("gemma_2b"),
        "vocab": VOCAB,
        "expert": gemma("gemma_300m"),
        "quotient": dict(enabled=False, layers=1, heads=8, mlp=64, bits=8, ste="gated", g_min=0.1,
                         alpha_init=0.0),
        "horizon": HORIZON,
        "action_dim": ACTION_DIM,
        "max_token_len": 16,
        "rms_eps": 1e-6,
        "ln_eps": 1e-6,
        "rope_theta": 10000.0,
    }


def build(seed: int = 0) -> nn.Module:
    """LeRobot's `PI05Pytorch` at the reduced size, every parameter random."""
    config = PI05Config(chunk_size=HORIZON, n_action_steps=HORIZON, max_action_dim=ACTION_DIM,
                        max_state_dim=ACTION_DIM, image_resolution=(IMAGE, IMAGE), dtype="float32",
                        num_inference_steps=STEPS, device="cpu")
    torch.manual_seed(seed)
    model = modeling_pi05.PI05Pytorch(config).eval()
    gen = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for name, p in sorted(model.named_parameters()):
            if p.dim() >= 2:
                fan_in = math.prod(p.shape[1:])
                scale = 1.0 / math.sqrt(fan_in)
                if "embed_tokens" in name or "lm_head" in name or "position_embedding" in name:
                    scale = 1.0
                if ".dense." in name:
                    scale *= 0.5  # adaRMS scale/shift/gate of order 0.5
                p.copy_(torch.randn(p.shape, generator=gen) * scale)
            else:
                # Norm gains, biases: off their init so a swapped or ignored one shows.
                p.copy_(torch.randn(p.shape, generator=gen) * 0.2)
    return model


class _Policy(nn.Module):
    """What LeRobot's `PI05Policy.save_pretrained` writes: the model under `model.`."""

    def __init__(self, model):
        super().__init__()
        self.model = model


def write_weights(model: nn.Module, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    save_model(_Policy(model), str(folder / "model.safetensors"))


@dataclass
class Inputs:
    images: list
    image_masks: list
    tokens: torch.Tensor
    token_mask: torch.Tensor
    x_t: torch.Tensor
    tau: torch.Tensor
    noise: torch.Tensor

    def save(self, path: Path) -> None:
        save_file({
            "images": torch.stack(self.images).contiguous(),
            "image_masks": torch.stack(self.image_masks).to(torch.uint8),
            "token_ids": self.tokens.to(torch.int64),
            "token_mask": self.token_mask.to(torch.uint8),
            "x_t": self.x_t.contiguous(),
            "tau": self.tau.contiguous(),
            "noise": self.noise.contiguous(),
        }, str(path))


def make_inputs(seed: int = 7, batch: int = 2, tokens: int = 12) -> Inputs:
    """Two cameras (the second missing for sample 1), prompts of different real lengths."""
    g = torch.Generator().manual_seed(seed)
    images = [torch.rand((batch, 3, IMAGE, IMAGE), generator=g) * 2 - 1 for _ in range(2)]
    image_masks = [torch.ones(batch, dtype=torch.bool), torch.tensor([i != 1 for i in range(batch)])]
    ids = torch.randint(0, VOCAB, (batch, tokens), generator=g)
    mask = torch.ones((batch, tokens), dtype=torch.bool)
    mask[0, 9:] = False
    ids[0, 9:] = 0
    return Inputs(images=images, image_masks=image_masks, tokens=ids, token_mask=mask,
                  x_t=torch.randn((batch, HORIZON, ACTION_DIM), generator=g),
                  tau=torch.tensor([0.3, 0.85][:batch], dtype=torch.float32),
                  noise=torch.randn((batch, HORIZON, ACTION_DIM), generator=g))


@torch.no_grad()
def outputs(model, inp: Inputs) -> dict:
    """LeRobot's own numbers: the prefix, the velocity through the KV cache path
    (`denoise_step`), the velocity through the joint training path (`forward`, read off
    `action_out_proj`), and `sample_actions`."""
    embs, pad, att = model.embed_prefix(inp.images, inp.image_masks, inp.tokens, inp.token_mask)
    att_2d = modeling_pi05.make_att_2d_masks(pad, att)
    positions = torch.cumsum(pad, dim=1) - 1
    _, cache = model.paligemma_with_expert.forward(
        attention_mask=model._prepare_attention_masks_4d(att_2d), position_ids=positions,
        past_key_values=None, inputs_embeds=[embs, None], use_cache=True)
    v_cached = model.denoise_step(prefix_pad_masks=pad, past_key_values=cache, x_t=inp.x_t, timestep=inp.tau)

    # forward() builds x_t = τ·noise + (1 − τ)·actions itself: choose the actions that give
    # our x_t for the noise we pass.
    tau = inp.tau[:, None, None]
    actions = (inp.x_t - tau * inp.noise) / (1 - tau)
    captured = {}
    hook = model.action_out_proj.register_forward_hook(lambda m, i, o: captured.setdefault("v", o))
    try:
        model.forward(inp.images, inp.image_masks, inp.tokens, inp.token_mask, actions, noise=inp.noise,
                      time=inp.tau)
    finally:
        hook.remove()
    sampled = model.sample_actions(inp.images, inp.image_masks, inp.tokens, inp.token_mask,
                                   noise=inp.noise.clone(), num_steps=STEPS)
    return {
        "prefix.embeddings": embs,
        "prefix.valid": pad,
        "prefix.positions": positions,
        "v_cached": v_cached,
        "v_joint": captured["v"],
        "actions": sampled,
    }


# Mutations of the reference that a correct comparison must notice (tests/pi05/test_pi05.py).
def _flip_rope(monkeypatch):
    real = modeling_gemma.rotate_half
    monkeypatch.setattr(modeling_gemma, "rotate_half", lambda x: -real(x))


def _swap_scale_shift(monkeypatch):
    real = lerobot_shim.AdaptiveGemmaRMSNorm.forward

    def swapped(self, x, cond=None):
        if cond is None or self.dense is None:
            return real(self, x, cond)
        w, b = self.dense.weight, self.dense.bias
        d = self.dim
        perm = torch.cat([torch.arange(d, 2 * d), torch.arange(0, d), torch.arange(2 * d, 3 * d)])
        with torch.no_grad():
            saved = (w.clone(), b.clone())
            w.copy_(w[perm])
            b.copy_(b[perm])
        try:
            return real(self, x, cond)
        finally:
            with torch.no_grad():
                w.copy_(saved[0])
                b.copy_(saved[1])

    monkeypatch.setattr(lerobot_shim.AdaptiveGemmaRMSNorm, "forward", swapped)


def _reverse_euler(monkeypatch):
    real = modeling_pi05.PI05Pytorch.sample_actions

    def reversed_steps(self, *args, **kwargs):
        step = self.denoise_step
        self.denoise_step = lambda **kw: -step(**kw)
        try:
            return real(self, *args, **kwargs)
        finally:
            del self.denoise_step

    monkeypatch.setattr(modeling_pi05.PI05Pytorch, "sample_actions", reversed_steps)


MUTATIONS = {
    "rope_sign_flipped": (_flip_rope, ("v_cached", "v_joint", "actions")),
    "adarms_scale_shift_swapped": (_swap_scale_shift, ("v_cached", "v_joint", "actions")),
    "euler_step_reversed": (_reverse_euler, ("actions",)),
}


def write_case(folder: Path) -> dict:
    """Weights, inputs and quovla's model config for one comparison."""
    model = build()
    write_weights(model, folder / "weights")
    inp = make_inputs()
    inp.save(folder / "inputs.safetensors")
    (folder / "model.json").write_text(json.dumps(quovla_model_config(), indent=1))
    return {"model": model, "inputs": inp}
