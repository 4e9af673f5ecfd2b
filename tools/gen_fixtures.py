#!/usr/bin/env python3
"""Generate quovla's synthetic teleoperation recordings.

Default mode writes the committed fixtures (one episode per log file):

    .venv/bin/python tools/gen_fixtures.py --out fixtures

    fixtures/mcap/episode_000.mcap .. episode_011.mcap   plain MCAP, ros2 profile, zstd chunks
    fixtures/ros2/episode_000/ .. episode_002/            ROS2 bags, sqlite3 storage, metadata v9
    fixtures/ros1/episode_000.bag .. episode_004.bag      ROS1 bags v2.0, lz4 (bz2 for 001, none for 003) chunks

Benchmark mode writes one long log per format (tasks change every 5 s) into
--out, never into fixtures/ unless asked to:

    .venv/bin/python tools/gen_fixtures.py --large joint1k --seconds 60 --out bench/out
    .venv/bin/python tools/gen_fixtures.py --large images  --seconds 20 --out bench/out
    .venv/bin/python tools/gen_fixtures.py --large jpeg    --seconds 60 --out bench/out

The output is a function of --seed only: re-running gives byte-identical files
(none of the writers embeds wall-clock times). A summary of every file goes to
stdout (--json for a machine-readable one).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from quovla_fixtures.recording import Recording, TopicSpec  # noqa: E402
from quovla_fixtures.scene import TASKS, Tremor, plan_segment  # noqa: E402
from quovla_fixtures.writers import open_log  # noqa: E402

ORIGIN_S = 1_717_000_000  # 2024-05-29T16:26:40Z; episode g starts ORIGIN_S + 600 g
EPISODE_S = 4.0


def fixture_topics(image_hz: float, wrist_hz: float, joints_hz: float, task_repeat_hz: float) -> list[TopicSpec]:
    return [
        TopicSpec("/task", "task", task_repeat_hz),
        TopicSpec("/camera/image_raw", "image", image_hz, latency=(0.008, 0.020), jitter=0.001, size=(80, 60)),
        TopicSpec("/camera/wrist/compressed", "wrist_jpeg", wrist_hz, latency=(0.010, 0.025), jitter=0.001,
                  size=(64, 64)),
        TopicSpec("/joint_states", "joints", joints_hz, latency=(0.0005, 0.002)),
        TopicSpec("/arm/command", "command", 20.0, latency=(0.001, 0.003)),
    ]


# (format, folder, episode count, topics, per-episode writer options)
FIXTURE_SETS = [
    ("mcap", "mcap", 12, fixture_topics(10.0, 15.0, 50.0, 1.0), lambda i: {"compression": "zstd"}),
    ("ros2-sqlite3", "ros2", 3, fixture_topics(10.0, 10.0, 100.0, 0.0), lambda i: {}),
    ("ros1", "ros1", 5, fixture_topics(10.0, 15.0, 50.0, 0.0),
     lambda i: {"compression": {1: "bz2", 3: "none"}.get(i, "lz4")}),
]
REORDER_FILE = ("mcap", 1)  # mcap/episode_001.mcap
REORDER_WINDOW = (1.0, 2.5)  # s after the episode start


def file_name(fmt: str, i: int) -> str:
    return {"mcap": f"episode_{i:03d}.mcap", "ros2-sqlite3": f"episode_{i:03d}", "ros1": f"episode_{i:03d}.bag"}[fmt]


def summarize(w, rec: Recording, extra: dict) -> dict:
    topics = []
    for spec in rec.topics:
        n = w.counts.get(spec.name, 0)
        first, last = w.first.get(spec.name), w.last.get(spec.name)
        hz = (n - 1) / ((last - first) / 1e9) if n > 1 and last > first else 0.0
        topics.append({"name": spec.name, "type": spec.msgtype, "count": n, "first_ns": first, "last_ns": last,
                       "hz": round(hz, 2), **({"size": list(spec.size)} if spec.size[0] else {})})
    return {"path": str(w.path), "format": w.format, "bytes": w.size(),
            "start_ns": min(w.first.values()), "end_ns": max(w.last.values()),
            "message_count": sum(w.counts.values()), "topics": topics, **extra}


def write_fixtures(out: Path, seed: int) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    summaries = []
    g = 0
    for fmt, folder, count, topics, opts in FIXTURE_SETS:
        for i in range(count):
            rng = np.random.default_rng([seed, g])
            task = TASKS[g % len(TASKS)]
            seg = plan_segment(rng, 0, 0.0, EPISODE_S, task, Tremor.make(rng))
            reorder = REORDER_WINDOW if (fmt, i) == REORDER_FILE else None
            rec = Recording(topics, [seg], (ORIGIN_S + 600 * g) * 1_000_000_000, seed=seed * 1000 + g,
                            reorder=reorder)
            w = open_log(fmt, out / folder / file_name(fmt, i), **opts(i))
            rec.write(w)
            w.close()
            extra = {"episode": g, "task": task, "blocks": {k: [round(x, 3) for x in v] for k, v in seg.blocks.items()}}
            if reorder:
                extra["joint_names_reordered_s"] = list(reorder)
            if fmt == "ros1":
                extra["compression"] = opts(i)["compression"]
            summaries.append(summarize(w, rec, extra))
            g += 1
    return summaries


LARGE_DEFAULT_FORMATS = {"joint1k": ["mcap", "ros1", "ros2-sqlite3"], "images": ["mcap"], "jpeg": ["mcap"]}


def large_topics(kind: str, noise: float) -> list[TopicSpec]:
    if kind == "joint1k":
        return [TopicSpec("/task", "task", 0.0), TopicSpec("/joint_states", "joints", 1000.0, latency=(0.0002, 0.0008))]
    cams = {
        "images": [
            TopicSpec("/camera/image_raw", "image", 30.0, latency=(0.008, 0.020), jitter=0.001, size=(640, 480), noise=noise),
            TopicSpec("/camera/wrist/image_raw", "wrist_image", 30.0, latency=(0.010, 0.025), jitter=0.001,
                      size=(640, 480), noise=noise),
        ],
        "jpeg": [
            TopicSpec("/camera/image_raw/compressed", "jpeg", 30.0, latency=(0.008, 0.020), jitter=0.001,
                      size=(640, 480), noise=noise),
            TopicSpec("/camera/wrist/compressed", "wrist_jpeg", 30.0, latency=(0.010, 0.025), jitter=0.001,
                      size=(640, 480), noise=noise),
        ],
    }[kind]
    return [TopicSpec("/task", "task", 0.0), *cams,
            TopicSpec("/joint_states", "joints", 100.0, latency=(0.0005, 0.002)),
            TopicSpec("/arm/command", "command", 20.0, latency=(0.001, 0.003))]


def write_large(kind: str, seconds: float, out: Path, seed: int, formats: list[str], ros1_compression: str,
                noise: float) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 10_000, len(kind)])
    tremor = Tremor.make(rng)
    segs = []
    q, g, t0 = None, None, 0.0
    seg_len = 5.0
    while t0 < seconds - 1e-9:
        dur = min(seg_len, seconds - t0)
        seg = plan_segment(rng, len(segs), t0, dur, TASKS[len(segs) % len(TASKS)], tremor, q, g)
        segs.append(seg)
        q, g = seg.qg, seg.gg
        t0 += dur
    summaries = []
    for fmt in formats:
        name = {"mcap": f"{kind}.mcap", "ros1": f"{kind}.bag", "ros2-sqlite3": f"{kind}_ros2",
                "ros2-mcap": f"{kind}_ros2mcap"}[fmt]
        opts = {}
        if fmt == "mcap":
            opts = {"compression": "none" if kind == "jpeg" else "zstd", "chunk_size": 4 << 20}
        elif fmt == "ros1":
            opts = {"compression": ros1_compression, "chunk_threshold": 1 << 20}
        rec = Recording(large_topics(kind, noise), segs, ORIGIN_S * 1_000_000_000, seed=seed * 1000 + 999)
        tic = time.perf_counter()
        w = open_log(fmt, out / name, **opts)
        rec.write(w)
        w.close()
        s = summarize(w, rec, {"kind": kind, "seconds": seconds, "segments": len(segs),
                               "write_s": round(time.perf_counter() - tic, 2)})
        summaries.append(s)
    return summaries


def print_summary(summaries: list[dict]) -> None:
    total = 0
    for s in summaries:
        total += s["bytes"]
        head = f"{s['path']}  [{s['format']}]  {s['bytes'] / 1024:.1f} KiB  {s['message_count']} msgs  " \
               f"{(s['end_ns'] - s['start_ns']) / 1e9:.3f} s"
        if "task" in s:
            head += f"  task={s['task']!r}"
        if "compression" in s:
            head += f"  chunks={s['compression']}"
        if "joint_names_reordered_s" in s:
            head += f"  joint names reordered in [{s['joint_names_reordered_s'][0]}, " \
                    f"{s['joint_names_reordered_s'][1]}) s"
        if "write_s" in s:
            head += f"  written in {s['write_s']} s"
        print(head)
        for t in s["topics"]:
            size = f" {t['size'][0]}x{t['size'][1]}" if "size" in t else ""
            print(f"    {t['name']:<30} {t['type']:<32} {t['count']:>6} msgs  {t['hz']:>7.2f} Hz{size}")
    print(f"total {total / 1024:.1f} KiB in {len(summaries)} logs")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="output folder (fixtures/ for the committed set)")
    ap.add_argument("--seed", type=int, default=7, help="random seed (default 7, the committed fixtures)")
    ap.add_argument("--large", choices=sorted(LARGE_DEFAULT_FORMATS), help="write one long benchmark log per format")
    ap.add_argument("--seconds", type=float, default=60.0, help="length of a --large log (default 60)")
    ap.add_argument("--formats", help="comma list for --large: mcap,ros1,ros2-sqlite3,ros2-mcap")
    ap.add_argument("--ros1-compression", choices=["none", "lz4", "bz2"], default="lz4",
                    help="chunk compression of --large ROS1 bags (default lz4)")
    ap.add_argument("--noise", type=float, default=1.0,
                    help="camera sensor noise (std, grey levels) of --large images/jpeg (default 1; 0 = clean)")
    ap.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = ap.parse_args(argv)
    if args.large:
        if args.seconds <= 0:
            ap.error("--seconds must be positive")
        formats = args.formats.split(",") if args.formats else LARGE_DEFAULT_FORMATS[args.large]
        bad = [f for f in formats if f not in ("mcap", "ros1", "ros2-sqlite3", "ros2-mcap")]
        if bad:
            ap.error(f"unknown format(s) {bad}")
        summaries = write_large(args.large, args.seconds, args.out, args.seed, formats, args.ros1_compression,
                                args.noise)
    else:
        summaries = write_fixtures(args.out, args.seed)
    if args.json:
        print(json.dumps(summaries, indent=1))
    else:
        print_summary(summaries)
    return 0


if __name__ == "__main__":
    sys.exit(main())
