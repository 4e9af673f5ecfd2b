#!/usr/bin/env python3
"""LeRobot's DataLoader over a LeRobot video dataset (bench/README.md, "Video"): samples/s at
a batch size, shuffled, with the 50-step action window quovla's chunk rows carry.

    HF_HUB_OFFLINE=1 .venv-pi05/bin/python bench/lerobot_video_loader.py --root DIR [--batch 32]
        [--batches 30] [--workers 2]

Prints one JSON line: samples/s after the first batch (which pays for the workers' start).
"""

from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", required=True)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--batches", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--horizon", type=int, default=50)
    args = ap.parse_args()
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    meta = json.load(open(os.path.join(args.root, "meta/info.json")))
    fps = meta["fps"]
    ds = LeRobotDataset("local/bench-video", root=args.root,
                        delta_timestamps={"action": [i / fps for i in range(args.horizon)]})
    loader = torch.utils.data.DataLoader(ds, batch_size=args.batch, shuffle=True, num_workers=args.workers,
                                         generator=torch.Generator().manual_seed(0))
    it = iter(loader)
    t0 = time.perf_counter()
    next(it)
    first = time.perf_counter() - t0
    t = time.perf_counter()
    n = 0
    for _ in range(args.batches):
        b = next(it)
        n += len(b["index"])
    s = time.perf_counter() - t
    print(json.dumps({"samples_per_s": n / s, "first_batch_s": first, "batch": args.batch,
                      "batches": args.batches, "workers": args.workers, "backend": ds.video_backend}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
