#!/usr/bin/env bash
# Issue 18's GPU benchmark, one script within 10 minutes on one H100 or H200 (DESIGN §21,
# bench/README.md "GPU"): π0.5-sized training steps with random weights, bf16 matrix products
# and activation checkpointing, batch 32 — quovla (its `cuda` build) and then LeRobot's PI05 on
# the same GPU (PyTorch from the machine's image, LeRobot's source carried as wheels).
#
# The GPU machine has CUDA 13, nvcc and PyTorch but no network and no Rust toolchain, so
# everything it runs is made here first:
#
#   bash bench/gpu/build.sh        # bench/gpu/bin/quovla, built with --features cuda (sm_90a)
#   bash bench/gpu/fetch_wheels.sh # bench/gpu/wheels/: LeRobot and what its PI05 imports
#
# and then, there, from the repository root (both folders carried):
#
#   bash bench/gpu/run.sh
#
# Prints one JSON object (and writes it to $OUT/gpu_bench.json, OUT default bench/gpu/out):
# per side the mean step time after the warm-up steps, samples/s, the peak GPU memory
# (nvidia-smi, sampled every 100 ms, less what was in use before), and for quovla the memory
# plan's prediction beside its measured peak. Environment: BATCH (32), STEPS (20 timed),
# WARMUP (2), DEVICE (cuda:0; `cpu` runs the same flow on the CPU with PRESET=tiny, to check
# the script), PRESET (pi05), SKIP_LEROBOT=1, QUOVLA_BIN, PYTHON (python3: the one with
# PyTorch), WHEELS (bench/gpu/wheels; `none` installs nothing, where LeRobot is installed).
set -euo pipefail
cd "$(dirname "$0")/../.."

here=bench/gpu
out=${OUT:-$here/out}
bin=${QUOVLA_BIN:-$here/bin/quovla}
batch=${BATCH:-32}
steps=${STEPS:-20}
warmup=${WARMUP:-2}
device=${DEVICE:-cuda:0}
preset=${PRESET:-pi05}
py=${PYTHON:-python3}
mkdir -p "$out"
work=$(mktemp -d "${TMPDIR:-/tmp}/quovla-gpu.XXXXXX")
trap 'rm -rf "$work"' EXIT
log() { printf '== %s\n' "$*" >&2; }

[ -x "$bin" ] || { log "no quovla binary at $bin (bash bench/gpu/build.sh makes it)"; exit 1; }
gpu=0
if [ "$device" != cpu ]; then
    gpu=1
    # cudarc links cuBLAS, cuBLASLt, cuRAND and NVRTC by name (candle's `dynamic-linking`); on
    # the GPU machine they are the nvidia-* wheels of the image's PyTorch, and libcuda is the
    # driver's.
    nvlibs=$("$py" - <<'EOF'
import glob, os, site
dirs = set()
for sp in site.getsitepackages():
    for lib in glob.glob(os.path.join(sp, "nvidia", "**", "lib*.so*"), recursive=True):
        dirs.add(os.path.dirname(lib))
print(":".join(sorted(dirs)))
EOF
)
    export LD_LIBRARY_PATH="$nvlibs${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
    if ldd "$bin" | grep 'not found' >&2; then
        log "the binary's libraries above are missing"
        exit 1
    fi
    nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader >&2
fi

# Runs "$@" while nvidia-smi samples the GPU's memory every 100 ms; writes the peak above the
# memory in use before, in MiB, to $work/peak.$name.
with_gpu_peak() {
    local name=$1
    shift
    if [ "$gpu" = 0 ]; then
        "$@"
        echo 0 >"$work/peak.$name"
        return
    fi
    local idle
    idle=$(nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits | head -1)
    nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 100 >"$work/smi.$name" &
    local poller=$!
    local rc=0
    "$@" || rc=$?
    kill "$poller" 2>/dev/null || true
    wait "$poller" 2>/dev/null || true
    sort -n "$work/smi.$name" | tail -1 | awk -v idle="$idle" '{print $1 - idle}' >"$work/peak.$name"
    return "$rc"
}

# The data: the repository's fixture logs through convert and chunk, as a user runs them (the
# images are resized to the preset's 224 px by the loader).
log "fixtures → LeRobot dataset → chunk dataset"
"$bin" convert --config fixtures/convert.toml --output "$work/dataset" fixtures >&2
"$bin" chunk "$work/dataset" --output "$work/chunks" >&2

# π0.5 tokenizes its prompts; with random weights any vocabulary will do: a word-level one with
# PaliGemma's special tokens (every token id is below the model's vocabulary).
mkdir -p "$work/tokenizer"
cat >"$work/tokenizer/tokenizer.json" <<'EOF'
{"version": "1.0", "truncation": null, "padding": null,
 "added_tokens": [
  {"id": 0, "content": "<pad>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true},
  {"id": 2, "content": "<bos>", "single_word": false, "lstrip": false, "rstrip": false, "normalized": false, "special": true}],
 "normalizer": null, "pre_tokenizer": {"type": "Whitespace"}, "post_processor": null, "decoder": null,
 "model": {"type": "WordLevel", "vocab": {"<pad>": 0, "<unk>": 1, "<bos>": 2, "pick": 3, "place": 4, "the": 5, "block": 6}, "unk_token": "<unk>"}}
EOF

cat >"$work/train.toml" <<EOF
dataset = "$work/chunks"
output = "$work/run"
preset = "$preset"
tokenizer = "$work/tokenizer"
steps = $((steps + warmup))
batch_size = $batch
seed = 1
log_every = 1
activation_checkpointing = true
precision = "bf16"
[validation]
every = 0
EOF

log "quovla: $preset, batch $batch, $warmup + $steps steps on $device (the memory plan's probes run on the CPU first)"
with_gpu_peak quovla "$bin" train --config "$work/train.toml" --device "$device" --json \
    --no-checkpoints >"$work/quovla_summary.json"

lerobot_json='null'
if [ "${SKIP_LEROBOT:-0}" != 1 ]; then
    wheels=${WHEELS:-$here/wheels}
    if [ "$wheels" != none ]; then
        "$py" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
            --target "$work/site" "$wheels"/*.whl >&2
        export PYTHONPATH="$work/site${PYTHONPATH:+:$PYTHONPATH}"
    fi
    lerobot_device=cuda
    [ "$gpu" = 1 ] || lerobot_device=cpu
    small=()
    [ "$preset" = pi05 ] || small=(--small)
    log "LeRobot PI05: batch $batch, $warmup + $steps steps on $lerobot_device, bfloat16, gradient checkpointing"
    with_gpu_peak lerobot "$py" "$here/lerobot_pi05_steps.py" --device "$lerobot_device" \
        --batch "$batch" --steps "$steps" --warmup "$warmup" "${small[@]}" \
        >"$work/lerobot.json"
    lerobot_json=$(tail -1 "$work/lerobot.json")
fi

python3 - "$work" "$batch" "$warmup" "$lerobot_json" "$preset" "$device" >"$out/gpu_bench.json" <<'EOF'
import json, sys
from pathlib import Path

work, batch, warmup, lerobot = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), json.loads(sys.argv[4])
preset, device = sys.argv[5], sys.argv[6]
summary = json.loads((work / "quovla_summary.json").read_text())
steps = [json.loads(l) for l in (work / "run" / "metrics.jsonl").read_text().splitlines() if '"step"' in l]
timed = [s for s in steps if s["step"] > warmup]
seconds = [s["time_data_s"] + s["time_forward_s"] + s["time_backward_s"] + s["time_optimizer_s"] for s in timed]
step_s = sum(seconds) / len(seconds)
plan = summary["plan"]
persistent = sum(p["weight_bytes"] + p["grad_bytes"] + p["optimizer_bytes"] for p in plan["parts"])
acts = plan.get("activations") or {"fixed_bytes": 0, "per_sample_bytes": 0}
planned = persistent + acts["fixed_bytes"] + acts["per_sample_bytes"] * batch
mib = 1024 * 1024
quovla = {
    "steps_timed": len(timed),
    "step_s": step_s,
    "samples_per_s": batch / step_s,
    "forward_s": sum(s["time_forward_s"] for s in timed) / len(timed),
    "backward_s": sum(s["time_backward_s"] for s in timed) / len(timed),
    "optimizer_s": sum(s["time_optimizer_s"] for s in timed) / len(timed),
    "data_s": sum(s["time_data_s"] for s in timed) / len(timed),
    "peak_gpu_mib": float((work / "peak.quovla").read_text()),
    "planned_device_mib": planned / mib,
    "loss_first": steps[0]["loss"],
    "loss_last": steps[-1]["loss"],
}
result = {"preset": preset, "device": device, "batch": batch, "warmup": warmup, "quovla": quovla, "lerobot": lerobot}
if preset != "pi05":
    result["note"] = "quovla's tiny preset beside LeRobot's reduced PI05: a check of this script, not a comparison"
if lerobot:
    lerobot["peak_gpu_mib"] = float((work / "peak.lerobot").read_text())
    result["samples_per_s_ratio"] = quovla["samples_per_s"] / lerobot["samples_per_s"]
    result["peak_gpu_memory_ratio"] = (
        quovla["peak_gpu_mib"] / lerobot["peak_gpu_mib"] if lerobot["peak_gpu_mib"] else None
    )
print(json.dumps(result, indent=2))
EOF
cat "$out/gpu_bench.json"
