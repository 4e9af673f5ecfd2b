#!/usr/bin/env bash
# The closed loop (sim/README.md): record MetaWorld experts as ROS 2 MCAP logs → quovla convert,
# validate, chunk → quovla train (QuoVLA, and the no-quotient baseline) → quovla serve → the
# openpi-client evaluator → eval.json, GIFs and PNGs. `make sim` runs it; SIM_QUICK=1 is the
# few-minute variant. Every stage that finds its output complete skips itself (a killed run
# resumes); stage times go to $SIM_OUT/timings.json.
set -euo pipefail
cd "$(dirname "$0")/.."

QUICK="${SIM_QUICK:-0}"
if [ "$QUICK" = 1 ]; then
    OUT="${SIM_OUT:-out/sim-quick}"
    DEMOS="${SIM_DEMOS:-6}"            # per task
    STEPS="${SIM_STEPS:-40}"
    EVAL_EPISODES="${SIM_EPISODES:-3}"
    CURVE_EPISODES="${SIM_CURVE_EPISODES:-2}"
    EVERY=10
else
    OUT="${SIM_OUT:-out/sim}"
    DEMOS="${SIM_DEMOS:-200}"
    STEPS="${SIM_STEPS:-3000}"
    EVAL_EPISODES="${SIM_EPISODES:-50}"
    CURVE_EPISODES="${SIM_CURVE_EPISODES:-20}"
    EVERY=500
fi
QUOVLA="${QUOVLA:-${CARGO_TARGET_DIR:-target}/release/quovla}"
PY="${SIM_PYTHON:-.venv-sim/bin/python}"
HORIZON=10
# Which objectives to train and evaluate (the expert is always evaluated; the blind control and
# the curve need quovla): SIM_OBJECTIVES=no-quant for the experiments in sim/README.md.
OBJECTIVES=" ${SIM_OBJECTIVES:-quovla no-quant} "
wants() { [[ "$OBJECTIVES" == *" $1 "* ]]; }
REPLAN="${SIM_REPLAN:-5}"

[ -x "$QUOVLA" ] || { echo "no quovla binary at $QUOVLA (make build, or set QUOVLA)" >&2; exit 1; }
mkdir -p "$OUT/configs" "$OUT/eval"
TIMINGS="$OUT/timings.tsv"
touch "$TIMINGS"
stage() { # name command...: runs and times one stage
    local name="$1"; shift
    local t0; t0=$(date +%s%N)
    echo "== $name"
    "$@"
    local ms=$((($(date +%s%N) - t0) / 1000000))
    printf '%s\t%d.%03d\n' "$name" $((ms / 1000)) $((ms % 1000)) >> "$TIMINGS"
}

# 1. Record: the experts' successful episodes, one MCAP per episode (resumes).
stage record "$PY" -m sim.quovla_sim.record --out "$OUT/logs" --episodes "$DEMOS" --hold "${SIM_HOLD:-0}"

# 2. Convert, check, chunk.
convert() {
    "$QUOVLA" convert --config sim/convert.toml --output "$OUT/frames" --overwrite --quiet "$OUT/logs"
    "$QUOVLA" validate "$OUT/frames" --deep
    "$QUOVLA" chunk "$OUT/frames" --horizon "$HORIZON" --output "$OUT/chunks" --overwrite
    "$QUOVLA" validate "$OUT/chunks" --deep
}
stage convert convert

# 3. Train: the committed configs, pointed at this run's folders (and shortened when quick).
derive() { # committed-config run-name
    sed -e "s|^dataset = .*|dataset = \"$OUT/chunks\"|" \
        -e "s|^output = .*|output = \"$OUT/$2\"|" \
        -e "s|^steps = .*|steps = $STEPS|" \
        -e "s|^decay_steps = .*|decay_steps = $STEPS|" \
        -e "s|^every = 500|every = $EVERY|" \
        "$1" > "$OUT/configs/$2.toml"
    [ "$QUICK" != 1 ] || sed -i -e "s|^warmup_steps = .*|warmup_steps = 5|" -e "s|^every = 250|every = $EVERY|" "$OUT/configs/$2.toml"
}
train() { # run-name
    local resume=()
    [ -d "$OUT/$1/checkpoints" ] && resume=(--resume)
    "$QUOVLA" train --config "$OUT/configs/$1.toml" --quiet "${resume[@]}"
}
derive configs/sim_metaworld.toml run-quovla
derive configs/sim_metaworld_no_quant.toml run-no-quant
wants quovla && stage train-quovla train run-quovla
wants no-quant && stage train-no-quant train run-no-quant

# 4. Evaluate behind quovla serve, through openpi-client, on held-out seeds.
SERVER_PID=""
serve() { # checkpoint → sets URL
    local log="$OUT/eval/serve.log"
    rm -f "$log.out"  # never read the previous server's address
    "$QUOVLA" serve --checkpoint "$1" --port 0 --stats-every 0 > "$log.out" 2> "$log" &
    SERVER_PID=$!
    for _ in $(seq 1 600); do
        URL=$(sed -n 's/^listening on \(ws:\/\/.*\)$/\1/p' "$log.out" 2>/dev/null || true)
        [ -n "$URL" ] && return 0
        kill -0 "$SERVER_PID" 2>/dev/null || { cat "$log" >&2; return 1; }
        sleep 0.1
    done
    echo "quovla serve did not start" >&2; return 1
}
unserve() {
    if [ -n "$SERVER_PID" ]; then
        kill "$SERVER_PID" 2>/dev/null || true
        wait "$SERVER_PID" 2>/dev/null || true
        SERVER_PID=""
    fi
}
trap unserve EXIT
trap 'unserve; exit 130' INT TERM
done_json() { "$PY" -c 'import json, sys; json.load(open(sys.argv[1]))' "$1" 2>/dev/null; }
evaluate() { # checkpoint out.json label episodes [extra evaluator flags]
    local ckpt="$1" out="$2" label="$3" n="$4"; shift 4
    if done_json "$out"; then echo "$out exists"; return 0; fi
    serve "$ckpt"
    "$PY" -m sim.quovla_sim.evaluate --url "$URL" --out "$out" --label "$label" --episodes "$n" \
        --replan-steps "$REPLAN" --record-json "$OUT/logs/record.json" "$@"
    unserve
}
eval_all() {
    done_json "$OUT/eval/expert.json" || "$PY" -m sim.quovla_sim.evaluate --expert --out "$OUT/eval/expert.json" \
        --label expert --episodes "$EVAL_EPISODES" --record-json "$OUT/logs/record.json"
    if wants quovla; then
        evaluate "$OUT/run-quovla" "$OUT/eval/quovla.json" quovla "$EVAL_EPISODES"
        evaluate "$OUT/run-quovla" "$OUT/eval/blind.json" blind "$EVAL_EPISODES" --blind --videos 1
    fi
    if wants no-quant; then
        evaluate "$OUT/run-no-quant" "$OUT/eval/no-quant.json" no-quant "$EVAL_EPISODES"
    fi
}
stage evaluate eval_all
curve() { # every earlier checkpoint of the QuoVLA run, on fewer episodes
    local final; final=$(ls "$OUT/run-quovla/checkpoints" | sort | tail -1)
    for c in $(ls "$OUT/run-quovla/checkpoints" | sort); do
        [ "$c" = "$final" ] && continue
        evaluate "$OUT/run-quovla/checkpoints/$c" "$OUT/eval/curve-$c.json" "quovla@$c" "$CURVE_EPISODES" --videos 0
    done
}
wants quovla && stage curve curve

# 5. Pictures and the summary.
# SIM_DEMO_RUNS: other run folders (fewer demonstrations) to plot against this one.
stage report "$PY" -m sim.quovla_sim.report --out "$OUT" ${SIM_DEMO_RUNS:+--demo-runs $SIM_DEMO_RUNS}
cat "$OUT/report.md"
