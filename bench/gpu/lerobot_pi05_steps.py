#!/usr/bin/env python3
"""LeRobot's side of the π0.5 training-step benchmark: LeRobot 0.4.4's `PI05Policy`, built at
π0.5's real sizes (PaliGemma gemma_2b + gemma_300m action expert, SigLIP So400m/14 at 224 px)
with random weights, trained for a few steps the way `lerobot-train`'s `update_policy` does it:
`policy.forward(batch)` (LeRobot's own flow-matching loss), `loss.backward()`,
`clip_grad_norm_(…, 1.0)`, LeRobot's AdamW preset (`PI05Config.get_optimizer_preset().build`:
lr 2.5e-5, betas (0.9, 0.95), weight decay 0.01), `zero_grad()`. Prints one JSON line.

    python bench/gpu/lerobot_pi05_steps.py --device cuda --batch 32 --steps 20
    python bench/gpu/lerobot_pi05_steps.py --device cpu --small --batch 2 --steps 3 --warmup 1
    python bench/gpu/lerobot_pi05_steps.py --device meta   # full size on the meta device: counts only

What is LeRobot's and what is ours:
- The model, its dtype handling (`PI05Config.dtype`: `PaliGemmaWithExpertModel.to(bfloat16)`
  with the patch/position embeddings and every RMSNorm kept in float32; the action/time
  projections stay float32), gradient checkpointing (`PI05Config.gradient_checkpointing` →
  `PI05Pytorch.gradient_checkpointing_enable`), the loss and the optimizer preset are LeRobot's.
  Note that LeRobot keeps no float32 master copy: with `dtype=bfloat16` the bf16 parameters get
  bf16 AdamW moments (torch's AdamW allocates them like the parameter); the JSON says so.
- `tests/pi05/lerobot_shim.py` supplies what LeRobot expects of openpi's patched transformers
  4.53 (not on PyPI) on top of stock transformers 4.57. Under transformers 5.x LeRobot 0.4.4's
  PI05 breaks (5.x drops `PaliGemmaForConditionalGeneration.language_model`, and its Gemma
  embedding scales by √width itself, which LeRobot does again), so this script refuses 5.x:
  on a machine with 5.x, install bench/gpu/wheels (bench/gpu/wheels.txt) and put them first on
  PYTHONPATH.
- Two import detours, both to keep LeRobot's heavy optional parts out: `lerobot.policies` and
  `lerobot.policies.pi05` are entered without running their `__init__` (which imports every
  policy — GR00T, SmolVLA, X-VLA, … — and the π0.5 processor); and where PyAV is not installed
  (≈ 40 MB with its FFmpeg, too big to carry) a stand-in `av` module is registered, because
  `lerobot.datasets.video_utils` — reached through PreTrainedPolicy → TrainPipelineConfig →
  envs → robots → processor → LeRobotDataset — imports it at module level and evaluates
  `av.logging.WARNING` in a default argument. Training on tensors never decodes video; any
  other use of the stand-in raises ImportError.
- One addition for bfloat16: openpi's patched SigLIP casts the patch + position embeddings
  (kept float32 by LeRobot) to bfloat16 before the encoder when the encoder is bfloat16; the
  shim, written for float32, leaves that out, and stock SigLIP then fails in its first
  LayerNorm (float32 input, bfloat16 weight). `_siglip_encoder_input_cast` adds the same cast
  as a forward pre-hook on the vision encoder (a no-op in float32).
- Inputs are synthetic: 2 cameras of uniform [0, 1) pixels at the model's resolution (so
  LeRobot's `_preprocess_images` only rescales them to [-1, 1]), 200 random prompt token ids
  (all valid), random actions 50 × 32; the same batch every step (LeRobot draws a fresh noise
  and τ inside `forward`).
- `--small` uses the reduced sizes `tests/pi05/reference.py` patches in (a CPU check).

The step time is wall time from before `forward` to after `zero_grad`, with
`torch.cuda.synchronize()` on both sides on CUDA; `--warmup` steps run first, untimed, then
`--steps` timed ones (bench/gpu/run.sh's convention). The peak-memory counters are reset once
the model is built, so they cover training (weights included), not construction.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.machinery
import importlib.util
import json
import math
import platform
import sys
import time
import types
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent.parent
PI05_TESTS = REPO / "tests" / "pi05"
VOCAB = 257_152  # PaliGemma's vocabulary (LeRobot fixes it)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", choices=("cuda", "cpu", "meta"), default="cuda",
                   help="meta: build the model on the meta device, print its parameter count, no training")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--steps", type=int, default=20, help="timed training steps, after the warm-up")
    p.add_argument("--warmup", type=int, default=2, help="untimed training steps run first")
    p.add_argument("--small", action="store_true", help="tests/pi05/reference.py's reduced sizes")
    p.add_argument("--no-checkpointing", action="store_true", help="PI05Config.gradient_checkpointing = False")
    p.add_argument("--dtype", choices=("bfloat16", "float32"), default="bfloat16", help="PI05Config.dtype")
    p.add_argument("--cameras", type=int, default=2)
    p.add_argument("--horizon", type=int, default=50, help="PI05Config.chunk_size")
    p.add_argument("--action-dim", type=int, default=32, help="PI05Config.max_action_dim")
    p.add_argument("--tokens", type=int, default=200, help="prompt length (PI05Config.tokenizer_max_length)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    for name in ("batch", "steps", "cameras", "horizon", "action_dim", "tokens"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1")
    if args.warmup < 0:
        p.error("--warmup must be at least 0")
    return args


def _require_transformers_4() -> str:
    import transformers

    major = int(transformers.__version__.split(".")[0])
    if major != 4:
        raise SystemExit(
            f"transformers {transformers.__version__} at {Path(transformers.__file__).parent}: LeRobot 0.4.4's "
            "PI05 over tests/pi05/lerobot_shim.py needs transformers 4.57 (5.x removed "
            "PaliGemmaForConditionalGeneration.language_model, which LeRobot calls). Install the carried wheels: "
            "pip install --no-index --no-deps --target /tmp/site bench/gpu/wheels/*.whl and run with "
            "PYTHONPATH=/tmp/site.")
    return transformers.__version__


def _stand_in_for_av() -> bool:
    """Registers the PyAV stand-in when PyAV is not installed (see the module doc)."""
    if importlib.util.find_spec("av") is not None:
        return False

    def missing(module):
        def __getattr__(name):
            if name.startswith("__"):  # probes of module attributes (__path__, __file__, …) see a plain module
                raise AttributeError(name)
            raise ImportError(f"PyAV is not installed (the stand-in of bench/gpu/lerobot_pi05_steps.py has no "
                              f"{module}.{name}); this benchmark never decodes video")
        return __getattr__

    av = types.ModuleType("av")
    av.__spec__ = importlib.machinery.ModuleSpec("av", None)
    av.__getattr__ = missing("av")
    log = types.ModuleType("av.logging")
    log.__spec__ = importlib.machinery.ModuleSpec("av.logging", None)
    log.WARNING = 24  # libav's AV_LOG_WARNING, PyAV's av.logging.WARNING
    log.__getattr__ = missing("av.logging")
    av.logging = log
    sys.modules["av"] = av
    sys.modules["av.logging"] = log
    return True


def _enter_packages_without_init(*names: str) -> None:
    """Makes `names` importable as packages whose `__init__` is not run, so importing
    `lerobot.policies.pi05.modeling_pi05` does not import every other policy."""
    spec = importlib.util.find_spec("lerobot")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("lerobot is not installed (bench/gpu/wheels.txt has lerobot==0.4.4)")
    root = Path(next(iter(spec.submodule_search_locations)))
    for name in names:
        folder = root.joinpath(*name.split(".")[1:])
        if not (folder / "__init__.py").is_file():
            raise SystemExit(f"{folder} is not a package: is lerobot 0.4.4 installed?")
        module = types.ModuleType(name)
        module.__spec__ = importlib.machinery.ModuleSpec(name, None, is_package=True)
        module.__spec__.submodule_search_locations = [str(folder)]
        module.__path__ = [str(folder)]
        module.__package__ = name
        sys.modules.setdefault(name, module)


def _siglip_encoder_input_cast(policy) -> None:
    """openpi's SigLIP cast (see the module doc): the encoder's input in the encoder's dtype
    when that is bfloat16."""
    import torch

    encoder = policy.model.paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder
    if not encoder.layers or encoder.layers[0].self_attn.q_proj.weight.dtype != torch.bfloat16:
        return

    def cast(module, args, kwargs):
        if "inputs_embeds" in kwargs:
            kwargs["inputs_embeds"] = kwargs["inputs_embeds"].to(torch.bfloat16)
        elif args:
            args = (args[0].to(torch.bfloat16), *args[1:])
        return args, kwargs

    encoder.register_forward_pre_hook(cast, with_kwargs=True)


def import_lerobot(small: bool) -> dict:
    """LeRobot's PI05 over the shim; with `small`, at reference.py's reduced sizes."""
    tf_version = _require_transformers_4()
    sys.path.insert(0, str(PI05_TESTS))
    import lerobot_shim

    lerobot_shim.install()
    import torchvision  # noqa: F401  (its own optional PyAV probe runs before the stand-in exists)

    av_stand_in = _stand_in_for_av()
    _enter_packages_without_init("lerobot.policies", "lerobot.policies.pi05")
    import lerobot
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05 import modeling_pi05
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.utils import constants

    image = 224
    if small:
        import reference  # patches modeling_pi05.get_gemma_config and the SigLIP size

        image = reference.IMAGE
    return dict(modeling=modeling_pi05, Config=PI05Config, FeatureType=FeatureType, PolicyFeature=PolicyFeature,
                constants=constants, image=image, lerobot_version=lerobot.__version__,
                transformers_version=tf_version, av_stand_in=av_stand_in)


def make_config(lero: dict, args, device: str):
    c = lero["constants"]
    config = lero["Config"](dtype=args.dtype, gradient_checkpointing=not args.no_checkpointing, device=device,
                          chunk_size=args.horizon, n_action_steps=args.horizon, max_action_dim=args.action_dim,
                          max_state_dim=args.action_dim, image_resolution=(lero["image"], lero["image"]),
                          tokenizer_max_length=args.tokens)
    ft, pf = lero["FeatureType"], lero["PolicyFeature"]
    config.input_features = {f"{c.OBS_IMAGES}.cam{i}": pf(type=ft.VISUAL, shape=(3, lero["image"], lero["image"]))
                             for i in range(args.cameras)}
    config.input_features[c.OBS_STATE] = pf(type=ft.STATE, shape=(args.action_dim,))
    config.output_features = {c.ACTION: pf(type=ft.ACTION, shape=(args.action_dim,))}
    return config


def count(params) -> dict:
    total, by_dtype, trainable = 0, {}, 0
    for p in params:
        n = p.numel()
        total += n
        trainable += n if p.requires_grad else 0
        key = str(p.dtype).removeprefix("torch.")
        by_dtype[key] = by_dtype.get(key, 0) + n
    return dict(params=total, trainable_params=trainable, params_by_dtype=by_dtype)


def make_batch(lero: dict, args, device):
    import torch

    c = lero["constants"]
    g = torch.Generator(device=device).manual_seed(args.seed + 1)
    size = (args.batch, 3, lero["image"], lero["image"])
    batch = {f"{c.OBS_IMAGES}.cam{i}": torch.rand(size, generator=g, device=device) for i in range(args.cameras)}
    batch[c.OBS_LANGUAGE_TOKENS] = torch.randint(0, VOCAB, (args.batch, args.tokens), generator=g, device=device)
    batch[c.OBS_LANGUAGE_ATTENTION_MASK] = torch.ones((args.batch, args.tokens), dtype=torch.bool, device=device)
    batch[c.OBS_STATE] = torch.rand((args.batch, args.action_dim), generator=g, device=device) * 2 - 1
    batch[c.ACTION] = torch.randn((args.batch, args.horizon, args.action_dim), generator=g, device=device)
    return batch


def device_name(device: str) -> str:
    import torch

    if device == "cuda":
        return torch.cuda.get_device_name()
    return f"{platform.processor() or platform.machine()} CPU, {torch.get_num_threads()} threads"


def count_only(lero: dict, args) -> dict:
    """Full construction on the meta device: shapes and dtypes, no storage."""
    import torch

    config = make_config(lero, args, "cpu")
    t0 = time.perf_counter()
    with torch.device("meta"):
        # PI05Policy moves itself to config.device, which meta tensors cannot do; PI05Pytorch is
        # everything it holds (the policy's parameters are `model.*`).
        model = lero["modeling"].PI05Pytorch(config)
    if config.gradient_checkpointing:
        model.gradient_checkpointing_enable()
    pali = model.paligemma_with_expert.paligemma.model
    expert = model.paligemma_with_expert.gemma_expert
    parts = {
        "vision": count(pali.vision_tower.parameters())["params"],
        "projector": count(pali.multi_modal_projector.parameters())["params"],
        # With the token embedding (PaliGemma's lm_head is tied to it).
        "vlm": count(pali.language_model.parameters())["params"],
        "expert": count(expert.model.parameters())["params"],
        # LeRobot drops the expert's embed_tokens but keeps its lm_head (1024 × 257 152),
        # which no forward uses: it never gets a gradient, so AdamW never updates it.
        "expert_lm_head_unused": count(expert.lm_head.parameters())["params"],
    }
    parts["other"] = count(model.parameters())["params"] - sum(parts.values())
    return dict(mode="count", build_s=round(time.perf_counter() - t0, 3), params_by_part=parts,
                **count(model.parameters()))


def train(lero: dict, args) -> dict:
    import torch

    device = args.device
    if device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch.cuda.is_available() is False")
    torch.manual_seed(args.seed)
    config = make_config(lero, args, device)
    t0 = time.perf_counter()
    with torch.device(device):  # random init where the model will run
        policy = lero["modeling"].PI05Policy(config)
    _siglip_encoder_input_cast(policy)
    policy.train()
    optim_preset = config.get_optimizer_preset()
    optimizer = optim_preset.build(policy.get_optim_params())
    clip = optim_preset.grad_clip_norm
    batch = make_batch(lero, args, device)

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    sync()
    build_s = time.perf_counter() - t0
    weights_bytes = 0
    if device == "cuda":
        weights_bytes = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()

    step_s, losses, grad_norms = [], [], []
    for _ in range(args.warmup + args.steps):
        sync()
        start = time.perf_counter()
        loss, _ = policy.forward(batch)  # LeRobot's loss; its loss_dict already syncs (.item())
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(policy.parameters(), clip)
        optimizer.step()
        optimizer.zero_grad()
        sync()
        step_s.append(time.perf_counter() - start)
        losses.append(loss.item())
        grad_norms.append(grad_norm.item())

    timed = step_s[args.warmup:]
    mean_s = sum(timed) / len(timed)
    state_by_dtype = {}
    for state in optimizer.state.values():
        for key in ("exp_avg", "exp_avg_sq"):
            t = state[key]
            name = str(t.dtype).removeprefix("torch.")
            state_by_dtype[name] = state_by_dtype.get(name, 0) + t.numel() * t.element_size()
    trained = sum(p.numel() for p in optimizer.state)  # parameters AdamW updated (those with a gradient)
    mem = (torch.cuda.max_memory_allocated(), torch.cuda.max_memory_reserved()) if device == "cuda" else (0, 0)
    return dict(
        mode="train",
        build_s=round(build_s, 3),
        mean_step_s=mean_s,
        samples_per_s=args.batch / mean_s,
        step_s=[round(s, 4) for s in step_s],
        max_memory_allocated=mem[0],
        max_memory_reserved=mem[1],
        weights_bytes=weights_bytes,
        losses=losses,
        loss_finite=all(math.isfinite(x) for x in losses),
        grad_norms=grad_norms,
        optimizer="torch.optim.AdamW (PI05Config.get_optimizer_preset)",
        lr=optim_preset.lr,
        betas=list(optim_preset.betas),
        weight_decay=optim_preset.weight_decay,
        grad_clip_norm=clip,
        optimizer_state_bytes_by_dtype=state_by_dtype,
        trained_params=trained,
        checkpointing_enabled_in_model=policy.model.gradient_checkpointing_enabled,
        **count(policy.parameters()),
    )


def main(argv=None) -> int:
    args = parse_args(argv)
    # One JSON line on stdout; whatever LeRobot or transformers print goes to stderr.
    with contextlib.redirect_stdout(sys.stderr):
        lero = import_lerobot(args.small)
        import torch

        result = count_only(lero, args) if args.device == "meta" else train(lero, args)
    report = dict(
        bench="lerobot_pi05_steps",
        device=args.device,
        device_name=device_name(args.device) if args.device != "meta" else "meta",
        torch=torch.__version__,
        transformers=lero["transformers_version"],
        lerobot=lero["lerobot_version"],
        python=platform.python_version(),
        sizes="small (tests/pi05/reference.py)" if args.small else "pi05 (gemma_2b + gemma_300m, SigLIP So400m/14)",
        steps=args.steps,
        warmup=args.warmup,
        batch=args.batch,
        dtype=args.dtype,
        gradient_checkpointing=not args.no_checkpointing,
        cameras=args.cameras,
        image_size=lero["image"],
        horizon=args.horizon,
        action_dim=args.action_dim,
        prompt_tokens=args.tokens,
        av_stand_in=lero["av_stand_in"],
        **result,
    )
    print(json.dumps(report), flush=True)
    return 0 if report.get("loss_finite", True) else 1


if __name__ == "__main__":
    sys.exit(main())
