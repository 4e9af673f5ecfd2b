#!/usr/bin/env bash
# The training-step benchmark: quovla (candle, `cargo bench -p quovla-model --bench model`) against
# the same model and objective in PyTorch (bench/torch_tiny.py), tiny preset, batch 8, on the CPU,
# in one run, rounds alternating the two sides; then the cross-check of the objective on the same
# weights and batch. Called by bench/run.sh (`make bench`; SKIP_TRAIN=1 skips it) or by hand:
#
#   bash bench/run_train_bench.sh
#   ROUNDS=3 ITERS=20 bash bench/run_train_bench.sh
#
# Environment: ROUNDS (Rust/torch rounds, default 2), ITERS (timed runs per number on each side,
# median; default 10), WARMUP (torch warm-up runs, default 2; the Rust bench warms up once),
# TORCH_VENV (default bench/out/torch-venv; created with torch from the PyTorch CPU index, or
# from PyPI if that index cannot be reached), SKIP_CHECK=1 (no cross-check), CARGO, CARGO_TARGET_DIR.
#
# Writes bench/out/train_bench.json (and the per-round files under bench/out/train/).
set -euo pipefail
cd "$(dirname "$0")/.."

ROUNDS=${ROUNDS:-2}
ITERS=${ITERS:-10}
WARMUP=${WARMUP:-2}
TORCH_VENV=${TORCH_VENV:-bench/out/torch-venv}
CARGO=${CARGO:-cargo}
TARGET=${CARGO_TARGET_DIR:-target}
OUT=$PWD/bench/out/train  # absolute: cargo bench runs in the crate folder
TPY=$TORCH_VENV/bin/python

log() { printf '== %s\n' "$*" >&2; }

mkdir -p "$OUT"
if ! { [ -x "$TPY" ] && "$TPY" -c 'import torch, safetensors, numpy' 2>/dev/null; }; then
  [ -x "$TPY" ] || { log "creating $TORCH_VENV"; python3 -m venv "$TORCH_VENV"; }
  PIP=("$TORCH_VENV/bin/pip" install --disable-pip-version-check --quiet)
  log "installing torch (CPU wheel index first)"
  if ! timeout 300 "${PIP[@]}" torch --index-url https://download.pytorch.org/whl/cpu >&2; then
    log "the PyTorch CPU index is not reachable: torch from PyPI (brings its CUDA libraries, ≈ 3 GB; unused here)"
    "${PIP[@]}" torch >&2
  fi
  "${PIP[@]}" safetensors numpy >&2
fi

log "building the model bench, the AdamW timing and the dump example (release)"
"$CARGO" bench -p quovla-model --bench model --no-run >&2
"$CARGO" build --release -p quovla-train --example adamw_tiny >&2
"$CARGO" build --release -p quovla-model --example dump_batch >&2

loadavg() { cut -d' ' -f1-3 /proc/loadavg; }
LOADS=(--load "start $(loadavg)")
RUST_ARGS=()
TORCH_ARGS=()
for r in $(seq 1 "$ROUNDS"); do
  log "round $r/$ROUNDS: quovla (cargo bench -p quovla-model --bench model), load $(loadavg)"
  QUOVLA_BENCH_ITERS=$ITERS QUOVLA_BENCH_JSON=$OUT/rust-$r.json "$CARGO" bench -p quovla-model --bench model
  log "round $r/$ROUNDS: torch (bench/torch_tiny.py), load $(loadavg)"
  "$TPY" bench/torch_tiny.py --iters "$ITERS" --warmup "$WARMUP" --json "$OUT/torch-$r.json"
  RUST_ARGS+=(--rust "$OUT/rust-$r.json")
  TORCH_ARGS+=(--torch "$OUT/torch-$r.json")
  LOADS+=(--load "after round $r $(loadavg)")
done
log "AdamW step of quovla-train (examples/adamw_tiny.rs)"
"$TARGET/release/examples/adamw_tiny" "$ITERS" "$OUT/adamw.json"

CHECK_ARGS=()
if [ "${SKIP_CHECK:-0}" != 1 ]; then
  log "cross-check: the Rust objective on one batch (examples/dump_batch.rs), then torch on the same files"
  "$TARGET/release/examples/dump_batch" "$OUT/check"
  "$TPY" bench/torch_tiny.py --check "$OUT/check/weights.safetensors" "$OUT/check/inputs.safetensors" \
    --json "$OUT/check.json"
  CHECK_ARGS=(--check "$OUT/check.json")
fi

"$TPY" bench/train_bench_report.py --out bench/out/train_bench.json "${RUST_ARGS[@]}" "${TORCH_ARGS[@]}" \
  --adamw "$OUT/adamw.json" "${CHECK_ARGS[@]}" "${LOADS[@]}"
