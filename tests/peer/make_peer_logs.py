#!/usr/bin/env python3
"""Debug helper: write the peer logs and what quovla should print for them.

    .venv/bin/python tests/peer/make_peer_logs.py OUT_DIR

For every variant in peerlib.VARIANTS (ros1-*, ros2-*, mcap-*)
it writes the log under OUT_DIR/<variant>/ plus
OUT_DIR/<variant>.cat.jsonl (the expected `quovla cat PATH --json` lines, in
log-time order) and OUT_DIR/<variant>.inspect.json (the expected parts of
`quovla inspect PATH --json`), so a reader can be debugged without pytest:

    target/debug/quovla cat OUT_DIR/ros1-lz4/peer_ros1-lz4.bag --json | diff - OUT_DIR/ros1-lz4.cat.jsonl

(a diff shows formatting differences too; the tests compare values, e.g.
float32 after rounding to float32, and ignore key order.)
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import peerlib  # noqa: E402


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    out = Path(sys.argv[1])
    for v in peerlib.VARIANTS:
        d = out / v
        if d.exists():
            shutil.rmtree(d)
        log = peerlib.write_variant(v, d)
        view = peerlib.read_peer(log)
        errs = peerlib.self_check(log, view)
        if errs:
            print(f"{v}: the peer disagrees with what was written:\n  " + "\n  ".join(errs[:20]), file=sys.stderr)
            return 1
        with (out / f"{v}.cat.jsonl").open("w") as f:
            for line in peerlib.expected_lines(view):
                line.pop("msgtype")
                f.write(json.dumps(line, ensure_ascii=False) + "\n")
        exp = peerlib.expected_inspect(log)
        exp = {"path": str(log.path), **exp, "topics": list(exp["topics"].values())}
        (out / f"{v}.inspect.json").write_text(json.dumps(exp, indent=1) + "\n")
        print(f"{v:<14} {log.path}  ({len(log.planned)} messages, format {log.format})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
