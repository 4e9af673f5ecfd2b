#!/usr/bin/env python3
"""The Python peers of `crates/logs/benches/read.rs`: read and fully decode a log.

    py_read.py rosbags PATH [--max-seconds S]   # rosbags AnyReader + reader.deserialize
    py_read.py mcap    PATH [--max-seconds S]   # mcap make_reader + mcap_ros2 DecoderFactory
    options: --touch full|none (default full), --max-messages N

`rosbags` reads ROS1 bags, ROS2 bag folders (sqlite3 or mcap storage) and plain `.mcap` files
(its McapReader). `mcap` reads `.mcap` files with `iter_decoded_messages()` (log-time order,
like quovla).

What "touch full" does (the same as the Rust side): every field of every decoded message is
visited; numbers are summed (numeric numpy arrays with `.sum()`, lists element by element),
strings add `len()`, byte arrays (`bytes` / uint8 `ndarray`, e.g. `Image.data`) add `len()`
only. `--touch none` only deserializes (rosbags and mcap_ros2 both build the whole message
eagerly, so that is already a complete decode).

With `--max-seconds` the read stops after the first message past that budget (a prefix of the
log, which is uniform in time); the line then says `"prefix": true`, and `messages` /
`payload_bytes` count what was read. Prints one JSON line like the Rust side.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def disk_bytes(path: Path) -> int:
    if path.is_dir():
        return sum(disk_bytes(p) for p in path.iterdir())
    return path.stat().st_size


_FIELDS: dict[type, tuple[str, ...]] = {}
_NUM = (int, float, bool)
_LEN = (str, bytes, bytearray, memoryview)


def _fields(t: type) -> tuple[str, ...]:
    names = _FIELDS.get(t)
    if names is None:
        if dataclasses.is_dataclass(t):  # rosbags: constants and __msgtype__ are fields with defaults
            names = tuple(f.name for f in dataclasses.fields(t) if f.default is dataclasses.MISSING)
        else:  # mcap_ros2 dynamic classes
            names = tuple(n for n in getattr(t, "__slots__", ()) if not n.startswith("__"))
        _FIELDS[t] = names
    return names


def touch(x) -> float:
    t = type(x)
    if t in _NUM:
        return x
    if t in _LEN:
        return len(x)
    if t is np.ndarray:
        if x.dtype == np.uint8 or x.dtype == np.int8:
            return x.size
        return float(x.sum())
    if t is list or t is tuple:
        s = 0.0
        for e in x:
            s += touch(e)
        return s
    s = 0.0
    for n in _fields(t):
        s += touch(getattr(x, n))
    return s


def vmhwm_kib() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    return 0


def read_rosbags(path: Path, full: bool, deadline: float, max_messages: int):
    from rosbags.highlevel import AnyReader

    n = payload = 0
    acc = 0.0
    prefix = False
    with AnyReader([path]) as reader:
        for conn, _t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if full:
                acc += touch(msg)
            n += 1
            payload += len(raw)
            if n >= max_messages or ((n & 255) == 0 and time.perf_counter() > deadline):
                prefix = True
                break
        total = sum(c.msgcount for c in reader.connections)
    return n, payload, acc, prefix, total


def read_mcap(path: Path, full: bool, deadline: float, max_messages: int):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    n = payload = 0
    acc = 0.0
    prefix = False
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, _channel, message, decoded in reader.iter_decoded_messages():
            if full:
                acc += touch(decoded)
            n += 1
            payload += len(message.data)
            if n >= max_messages or ((n & 255) == 0 and time.perf_counter() > deadline):
                prefix = True
                break
        summary = reader.get_summary()
        total = summary.statistics.message_count if summary and summary.statistics else n
    return n, payload, acc, prefix, total


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tool", choices=["rosbags", "mcap"])
    ap.add_argument("path", type=Path)
    ap.add_argument("--touch", choices=["full", "none"], default="full")
    ap.add_argument("--max-seconds", type=float, default=float("inf"))
    ap.add_argument("--max-messages", type=int, default=sys.maxsize)
    args = ap.parse_args()
    # Imports are not timed (quovla's process start is not timed either).
    import rosbags.highlevel  # noqa: F401
    import mcap.reader  # noqa: F401
    import mcap_ros2.decoder  # noqa: F401

    start = time.perf_counter()
    cpu_start = time.process_time()
    fn = read_rosbags if args.tool == "rosbags" else read_mcap
    n, payload, acc, prefix, total = fn(args.path, args.touch == "full", start + args.max_seconds,
                                        args.max_messages)
    seconds = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    print(json.dumps({
        "tool": f"python-{args.tool}", "mode": f"decode-touch-{args.touch}", "path": str(args.path),
        "bytes": disk_bytes(args.path), "messages": n, "messages_total": total, "prefix": prefix,
        "seconds": round(seconds, 6), "cpu_seconds": round(cpu, 3), "payload_bytes": payload, "sum": acc, "vmhwm_kib": vmhwm_kib(),
        "pid": os.getpid(),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
