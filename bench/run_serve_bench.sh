#!/usr/bin/env bash
# `quovla serve` through the real openpi-client (tests/serve/openpi_driver.py bench): infer
# latency (p50/p99) of one client for the demo's tiny checkpoint, the part of it spent outside
# the model (client-measured latency minus the server's model time: protocol, decode, resize,
# normalize, tokenize, encode), and throughput with 1, 4 and 16 concurrent clients.
#
#   bash bench/run_serve_bench.sh          # trains out/demo-run first if it is missing (make demo's steps)
#   REQUESTS=500 bash bench/run_serve_bench.sh
#
# Writes bench/out/serve.json and prints a table. Environment: REQUESTS (single-client
# requests, default 300; each concurrency level runs about as many), OPENPI_VENV, VENV.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=bench/out
TARGET=${CARGO_TARGET_DIR:-target}
QUOVLA=$TARGET/release/quovla
REQUESTS=${REQUESTS:-300}
OPENPI_VENV=${OPENPI_VENV:-.venv-openpi}
VENV=${VENV:-.venv}
mkdir -p "$OUT"

make --no-print-directory build openpi-venv venv >&2
if [ ! -d out/demo-run/checkpoints ] || [ ! -d out/fixtures-chunks ]; then
  make --no-print-directory convert chunk train >&2
fi

# One validation row of the demo's chunk dataset as the observation (the peer test's helper).
"$VENV/bin/python" - <<'PY' >&2
import json, sys
from pathlib import Path
sys.path.insert(0, "tests/peer")
from test_serve import validation_row, write_spec
row = validation_row(Path("out/fixtures-dataset"), Path("out/fixtures-chunks"))
out = Path("bench/out/serve-spec"); out.mkdir(parents=True, exist_ok=True)
write_spec(out, row, row["prompt"], 0)
PY

"$QUOVLA" serve --checkpoint out/demo-run --port 0 --stats-every 0 > "$OUT/serve.stdout" 2> "$OUT/serve.log" &
SERVER=$!
trap 'kill $SERVER 2>/dev/null || true' EXIT
for _ in $(seq 100); do grep -q listening "$OUT/serve.stdout" 2>/dev/null && break; sleep 0.2; done
URL=$(sed -n 's/^listening on //p' "$OUT/serve.stdout")
"$OPENPI_VENV/bin/python" tests/serve/openpi_driver.py bench --url "$URL" --spec "$OUT/serve-spec/spec.json" \
  --out "$OUT/serve.json" --requests "$REQUESTS"
kill -TERM $SERVER; wait $SERVER || true; trap - EXIT

"$VENV/bin/python" - <<'PY'
import json
r = json.load(open("bench/out/serve.json"))
s = r["single"]
print(f"quovla serve, tiny demo checkpoint, openpi-client, one client, {s['requests']} requests")
print(f"{'':24}{'p50 ms':>10}{'p99 ms':>10}")
for name, key in (("client infer()", "client_ms"), ("model", "model_ms"), ("server", "server_ms"), ("outside the model", "outside_model_ms")):
    print(f"{name:24}{s[key]['p50']:>10.2f}{s[key]['p99']:>10.2f}")
print(f"{'clients':>8}{'requests':>10}{'seconds':>10}{'requests/s':>12}")
for c in (1, 4, 16):
    t = r[f"clients_{c}"]
    print(f"{c:>8}{t['requests']:>10}{t['seconds']:>10.2f}{t['requests_per_s']:>12.1f}")
PY
