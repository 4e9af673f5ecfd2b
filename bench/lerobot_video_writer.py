#!/usr/bin/env python3
"""LeRobot's own video writer on the frames of a quovla frame dataset (bench/bench_video.py).

    HF_HUB_OFFLINE=1 .venv-pi05/bin/python bench/lerobot_video_writer.py --source DS --out DIR

Reads DS (a quovla JPEG conversion: cameras as JPEG bytes, 224×224) one episode at a time,
decodes its frames with Pillow, and writes them with `LeRobotDataset.create(...,
use_videos=True)` / `add_frame` / `save_episode` / `finalize` at its defaults (libsvtav1, crf 30,
g 2, its image writer). Times only the writing (add_frame + save_episode + finalize); prints one
JSON line: frames, seconds, frames/s, dataset bytes.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
from PIL import Image  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--source", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = json.loads((args.source / "meta/info.json").read_text())
    cams = [k for k, f in info["features"].items() if f["dtype"] in ("image", "video")]
    features = {}
    for k in cams:
        h, w, c = info["features"][k]["shape"]
        features[k] = {"dtype": "video", "shape": (h, w, c), "names": ["height", "width", "channels"]}
    for k in ("observation.state", "action"):
        f = info["features"][k]
        features[k] = {"dtype": "float32", "shape": tuple(f["shape"]), "names": f["names"]}
    tasks = pq.read_table(args.source / "meta/tasks.parquet").to_pandas()
    task_of = {int(r.task_index): str(name) for name, r in tasks.iterrows()}
    ds = LeRobotDataset.create(repo_id="local/bench-video", fps=info["fps"], root=args.out,
                               features=features, use_videos=True)
    files = sorted((args.source / "data").glob("*/*.parquet"))
    frames = 0
    writing = 0.0
    for path in files:
        pf = pq.ParquetFile(path)
        for g in range(pf.num_row_groups):
            t = pf.read_row_group(g).to_pydict()
            decoded = {k: [np.asarray(Image.open(io.BytesIO(c["bytes"])).convert("RGB")) for c in t[k]]
                       for k in cams}
            tic = time.perf_counter()
            for i in range(len(t["timestamp"])):
                frame = {k: decoded[k][i] for k in cams}
                frame["observation.state"] = np.asarray(t["observation.state"][i], dtype=np.float32)
                frame["action"] = np.asarray(t["action"][i], dtype=np.float32)
                frame["task"] = task_of[int(t["task_index"][i])]
                ds.add_frame(frame)
            ds.save_episode()
            writing += time.perf_counter() - tic
            frames += len(t["timestamp"])
    tic = time.perf_counter()
    ds.finalize()
    writing += time.perf_counter() - tic
    size = sum(p.stat().st_size for p in args.out.rglob("*") if p.is_file())
    print(json.dumps({"frames": frames, "seconds": writing, "frames_per_s": frames / writing,
                      "dataset_bytes": size}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
