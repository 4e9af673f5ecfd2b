#!/usr/bin/env python3
"""Video conversion against LeRobot's own writer, on the same log, in one run (bench/README.md,
"Video").

    python3 bench/bench_video.py --quovla target/release/quovla --log bench/out/jpeg-600s/jpeg.mcap \
        --lerobot-python .venv-pi05/bin/python --work bench/out/video --out bench/out/results-video.json

1. `quovla convert` with bench/convert_jpeg.toml (JPEG-in-Parquet, the size reference) and with
   bench/convert_video.toml (both cameras as H.264 video): wall seconds, CPU, peak RSS, bytes.
2. LeRobot's writer (bench/lerobot_video_writer.py: add_frame / save_episode / finalize with its
   default encoder) on the decoded frames of (1)'s JPEG dataset: its own timer around the writing
   (reading and decoding the JPEGs excluded, so it is LeRobot's writer alone), peak RSS of the
   process.
frames/s = dataset frames (both cameras + state + action) per second.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def timed(cmd: list[str], env: dict | None = None) -> dict:
    """Runs cmd under /usr/bin/time -v: wall seconds, CPU seconds, peak RSS, stdout."""
    with tempfile.NamedTemporaryFile("r", suffix=".time") as tf:
        tic = time.perf_counter()
        proc = subprocess.run(["/usr/bin/time", "-v", "-o", tf.name, *cmd], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})})
        wall = time.perf_counter() - tic
        report = Path(tf.name).read_text()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()[-3000:]}")
    num = lambda pat: float(m.group(1)) if (m := re.search(pat, report)) else float("nan")
    return {"wall_s": wall, "cpu_s": num(r"User time \(seconds\): ([0-9.]+)") + num(r"System time \(seconds\): ([0-9.]+)"),
            "rss_mib": num(r"Maximum resident set size \(kbytes\): (\d+)") / 1024, "stdout": proc.stdout}


def disk_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def frames_of(root: Path) -> int:
    return int(json.loads((root / "meta/info.json").read_text())["total_frames"])


def convert(args, config: Path, out: Path) -> dict:
    r = timed([str(args.quovla), "convert", "--config", str(config), "--output", str(out), str(args.log),
               "--overwrite", "--jobs", str(args.jobs), "--quiet"])
    frames = frames_of(out)
    return {"frames": frames, "seconds": r["wall_s"], "frames_per_s": frames / r["wall_s"], "cpu_s": r["cpu_s"],
            "rss_mib": r["rss_mib"], "dataset_bytes": disk_bytes(out), "bytes_per_frame": disk_bytes(out) / frames,
            "timer": "process wall"}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quovla", type=Path, required=True)
    ap.add_argument("--log", type=Path, required=True)
    ap.add_argument("--lerobot-python", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    say = lambda m: print(f"== {m}", file=sys.stderr, flush=True)

    say("quovla convert, JPEG in Parquet")
    jpeg = convert(args, HERE / "convert_jpeg.toml", args.work / "quovla-jpeg")
    say("quovla convert, H.264 video")
    video = convert(args, HERE / "convert_video.toml", args.work / "quovla-video")
    say("LeRobot's writer on the same frames (libsvtav1, its defaults)")
    lerobot_out = args.work / "lerobot-video"
    shutil.rmtree(lerobot_out, ignore_errors=True)
    r = timed([str(args.lerobot_python), str(HERE / "lerobot_video_writer.py"), "--source", str(args.work / "quovla-jpeg"),
               "--out", str(lerobot_out)], env={"HF_HUB_OFFLINE": "1"})
    lr = json.loads(r["stdout"].strip().splitlines()[-1])
    lerobot = {**lr, "rss_mib": r["rss_mib"], "process_wall_s": r["wall_s"], "bytes_per_frame": lr["dataset_bytes"] / lr["frames"],
               "timer": "in process, writing only (frames decoded beforehand)"}

    rows = [("quovla convert → H.264 video", video), ("quovla convert → JPEG in Parquet", jpeg),
            ("LeRobot add_frame/save_episode (AV1)", lerobot)]
    print(f"{'tool':40} {'frames':>7} {'s':>7} {'frames/s':>9} {'× LeRobot':>10} {'RSS MiB':>8} {'bytes/frame':>12}")
    for name, m in rows:
        print(f"{name:40} {m['frames']:7d} {m['seconds']:7.1f} {m['frames_per_s']:9.1f} "
              f"{m['frames_per_s'] / lerobot['frames_per_s']:10.2f} {m['rss_mib']:8.0f} {m['bytes_per_frame']:12.0f}")
    print(f"video bytes/frame vs JPEG-in-Parquet: {video['bytes_per_frame'] / jpeg['bytes_per_frame']:.3f}")
    args.out.write_text(json.dumps({"quovla_video": video, "quovla_jpeg": jpeg, "lerobot_video": lerobot,
                                    "log": str(args.log), "jobs": args.jobs}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
