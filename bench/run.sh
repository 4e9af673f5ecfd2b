#!/usr/bin/env bash
# `make bench`: ingest throughput of quovla against Python rosbags / mcap on the same files, then
# `quovla convert` against a Python conversion script and the codec floor (bench/bench_convert.py).
#
#   bash bench/run.sh                 # everything (≈ 12 min the first time, ≈ 6 min with the logs cached,
#                                     #  + ≈ 8 min for convert, + 4 min to generate its log the first time)
#   JOINT_S=300 IMAGES_S=10 bash bench/run.sh   # shorter logs
#   SKIP_INGEST=1 bash bench/run.sh   # convert only;  SKIP_CONVERT=1: ingest only
#
# Environment: JOINT_S (log seconds of joint1k, default 1500), IMAGES_S (images, default 30),
# REPEAT (runs of each quovla measurement, median reported; default 3), MIN_SECONDS (each
# quovla run repeats whole passes for at least this long; default 1), PY_MAX_MESSAGES (a Python
# reader stops after this many messages and reports the rate of that prefix, whose checksum is
# compared with quovla's over the same prefix; default 500000, 0 = whole file), PY_MAX_SECONDS
# (the same by time; default 0 = off), SKIP_CAT=1 (no `quovla cat --json` lines), VENV.
# Training step: SKIP_TRAIN=1 skips bench/run_train_bench.sh (quovla vs PyTorch, tiny preset;
# its own ROUNDS, ITERS, TORCH_VENV, SKIP_CHECK). Serving: SKIP_SERVE=1 skips
# bench/run_serve_bench.sh (openpi-client against quovla serve; its own REQUESTS).
# Convert: CONVERT_S (seconds of the `--large jpeg` log, default 600), CONVERT_JOBS (quovla
# --jobs and the floor's threads, default 2), CONVERT_REPEAT (runs of quovla convert, median;
# default 1), PY_WORKERS (also run the Python script with a multiprocessing pool of this many
# processes; default 2, 0 = no), SKIP_JOBS1=1 (no `quovla convert --jobs 1` line).
# Video: SKIP_VIDEO=1 skips bench/bench_video.py (quovla convert to H.264 video vs LeRobot's
# writer on the same frames; needs the pi05 venv, PI05_VENV, for LeRobot).
#
# Logs come from tools/gen_fixtures.py --large and are cached in bench/out/<kind>-<S>s/ (about
# 1.6 GB for joint1k at 1500 s, 0.65 GB for images at 30 s, 0.56 GB for jpeg at 600 s); the tables
# go to stdout, bench/out/results.json (ingest) and bench/out/results-convert.json (convert).
# See bench/README.md for what each line measures.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV=${VENV:-.venv}
PY=$VENV/bin/python
JOINT_S=${JOINT_S:-1500}
IMAGES_S=${IMAGES_S:-30}
REPEAT=${REPEAT:-3}
PY_MAX_SECONDS=${PY_MAX_SECONDS:-0}
PY_MAX_MESSAGES=${PY_MAX_MESSAGES:-500000}
MIN_SECONDS=${MIN_SECONDS:-1}
SKIP_INGEST=${SKIP_INGEST:-0}
SKIP_CONVERT=${SKIP_CONVERT:-0}
CONVERT_S=${CONVERT_S:-600}
CONVERT_JOBS=${CONVERT_JOBS:-2}
CONVERT_REPEAT=${CONVERT_REPEAT:-1}
PY_WORKERS=${PY_WORKERS:-2}
OUT=bench/out
CARGO=${CARGO:-cargo}
TARGET=${CARGO_TARGET_DIR:-target}

log() { printf '== %s\n' "$*" >&2; }

if [ ! -x /usr/bin/time ]; then
  log "/usr/bin/time is missing (peak RSS needs it): trying apt-get install time"
  if command -v sudo >/dev/null 2>&1; then sudo apt-get install -y time >&2; else apt-get install -y time >&2; fi
fi

# Benchmark-only Python packages (none at present beyond tests/requirements.txt).
if grep -qv '^\s*\(#\|$\)' bench/requirements.txt 2>/dev/null; then
  "$VENV/bin/pip" install --quiet --disable-pip-version-check -r bench/requirements.txt
fi

mkdir -p "$OUT"

# gen KIND SECONDS FORMATS: bench/out/KIND-Ss/, written to a temporary folder and renamed when
# complete, so an interrupted run never leaves a half log in the cache.
gen() {
  local kind=$1 secs=$2 formats=$3 dir="$OUT/$1-$2s"
  if [ -f "$dir/.complete" ]; then
    log "$kind ${secs}s logs cached in $dir"
  else
    for stale in "$OUT/$kind"-*s; do
      [ -e "$stale" ] && [ "$stale" != "$dir" ] && { log "removing stale $stale"; rm -rf "$stale"; }
    done
    log "generating $kind ${secs}s ($formats) into $dir"
    rm -rf "$dir.tmp" "$dir"
    "$PY" tools/gen_fixtures.py --large "$kind" --seconds "$secs" --formats "$formats" --out "$dir.tmp" >&2
    touch "$dir.tmp/.complete"
    mv "$dir.tmp" "$dir"
  fi
}
if [ "$SKIP_INGEST" != 1 ]; then
  gen joint1k "$JOINT_S" mcap,ros1,ros2-sqlite3,ros2-mcap
  gen images "$IMAGES_S" mcap
fi
[ "$SKIP_CONVERT" != 1 ] && gen jpeg "$CONVERT_S" mcap

log "building release (quovla CLI)"
"$CARGO" build --release -p quovla >&2

if [ "$SKIP_INGEST" != 1 ]; then
  log "building the ingest bench binary"
  BENCH_BIN=$("$CARGO" bench -p quovla-logs --bench read --no-run --message-format=json 2>/dev/null |
    "$PY" -c 'import json,sys
exe=[m["executable"] for m in map(json.loads,sys.stdin) if m.get("reason")=="compiler-artifact" and m.get("executable") and m["target"]["name"]=="read"]
print(exe[-1])')
  [ -x "$BENCH_BIN" ] || { echo "bench binary not found" >&2; exit 1; }

  J="$OUT/joint1k-${JOINT_S}s"
  I="$OUT/images-${IMAGES_S}s"
  args=(--bench-bin "$BENCH_BIN" --quovla "$TARGET/release/quovla" --repeat "$REPEAT"
        --min-seconds "$MIN_SECONDS" --py-max-seconds "$PY_MAX_SECONDS" --py-max-messages "$PY_MAX_MESSAGES"
        --out "$OUT/results.json"
        --log "joint1k:mcap:$J/joint1k.mcap"
        --log "joint1k:ros1:$J/joint1k.bag"
        --log "joint1k:ros2-sqlite3:$J/joint1k_ros2"
        --log "joint1k:ros2-mcap:$J/joint1k_ros2mcap"
        --log "images:mcap:$I/images.mcap:bare-zstd")
  [ "${SKIP_CAT:-0}" = 1 ] && args+=(--skip-cat)
  log "running ingest (each tool on each file; progress below, table at the end)"
  "$PY" bench/bench.py "${args[@]}"
fi

if [ "$SKIP_CONVERT" != 1 ]; then
  # The codec floor comes from crates/episodes/examples/timing.rs (quovla_episodes::image::codec_floor).
  cargs=(--quovla "$TARGET/release/quovla" --config bench/convert_jpeg.toml
         --log "$OUT/jpeg-${CONVERT_S}s/jpeg.mcap" --seconds "$CONVERT_S" --jobs "$CONVERT_JOBS"
         --repeat "$CONVERT_REPEAT" --py-workers "$PY_WORKERS" --work "$OUT/convert"
         --out "$OUT/results-convert.json")
  if [ -f crates/episodes/examples/timing.rs ]; then
    log "building the timing example (codec floor)"
    "$CARGO" build --release -p quovla-episodes --example timing >&2
    cargs+=(--timing-bin "$TARGET/release/examples/timing")
  else
    log "crates/episodes/examples/timing.rs is missing: no codec floor line"
  fi
  [ "${SKIP_JOBS1:-0}" = 1 ] && cargs+=(--no-jobs1)
  log "running convert (quovla, the codec floor, Python; table at the end)"
  "$PY" bench/bench_convert.py "${cargs[@]}"
fi

if [ "$SKIP_CONVERT" != 1 ] && [ "${SKIP_VIDEO:-0}" != 1 ]; then
  # Video cameras: quovla convert to H.264 video (and to JPEG for the size reference) against
  # LeRobot's own writer on the same frames, in LeRobot's venv (make pi05-venv).
  PI05_PY=${PI05_VENV:-.venv-pi05}/bin/python
  if [ -x "$PI05_PY" ]; then
    log "running video (quovla convert to video vs LeRobot's writer; table at the end)"
    "$PY" bench/bench_video.py --quovla "$TARGET/release/quovla" --log "$OUT/jpeg-${CONVERT_S}s/jpeg.mcap" \
      --lerobot-python "$PI05_PY" --jobs "$CONVERT_JOBS" --work "$OUT/video" --out "$OUT/results-video.json"
  else
    log "no $PI05_PY (make pi05-venv): skipping the video bench"
  fi
fi

if [ "${SKIP_DATA:-0}" != 1 ]; then
  # Stats over 10 M frames × 32 dims with quovla-stats and np.quantile on the same data in the
  # same run (the bench binary runs numpy itself), then chunk-building and validate rows/s on a
  # synthetic 100k-frame dataset.
  log "running stats (quovla-stats vs numpy, 10 M × 32)"
  "$CARGO" bench -p quovla-stats
  log "running chunk and validate speed (100k frames)"
  "$CARGO" test --release -p quovla-dataset --test it speed:: -- --ignored --nocapture
fi

if [ "${SKIP_TRAIN:-0}" != 1 ]; then
  # The training step of the tiny preset: quovla (candle) against the same model in PyTorch on
  # the CPU, plus the cross-check of the objective on one batch (bench/out/train_bench.json).
  log "running the training-step bench (quovla vs PyTorch, tiny preset)"
  bash bench/run_train_bench.sh
fi

if [ "${SKIP_SERVE:-0}" != 1 ]; then
  # `quovla serve` through the real openpi-client: latency, the part outside the model, and
  # throughput with 1, 4 and 16 clients (bench/out/serve.json).
  log "running the serve bench (openpi-client against quovla serve, tiny demo checkpoint)"
  bash bench/run_serve_bench.sh
fi
