#!/usr/bin/env python3
"""LeRobot compatibility check of a quovla frame dataset (a one-off, not CI: LeRobot is an 8 GB
venv). DESIGN §4: "LeRobot itself is the judge of compatibility".

    python3 -m venv /tmp/lerobot-venv && /tmp/lerobot-venv/bin/pip install lerobot==0.4.4
    cargo build --release -p quovla
    target/release/quovla convert --config fixtures/convert.toml --output /tmp/fixtures-ds fixtures --overwrite
    HF_HUB_OFFLINE=1 /tmp/lerobot-venv/bin/python bench/lerobot_check.py [--root /tmp/fixtures-ds]

What it checks, with `LeRobotDataset("local/fixtures", root=ROOT)` (offline):
- len / num_episodes / fps against meta/info.json;
- ds[0]: keys, shapes and dtypes (cameras float32 C×H×W in [0, 1], state/action float32 [dim]),
  items' state/action/timestamp/indices equal to the Parquet rows (pyarrow; every item, or
  --max-items evenly spaced, default 1000: an item costs LeRobot tens of ms), and the camera
  tensors of about 40 of them equal to Pillow's decode of the stored bytes / 255;
- ds.meta: fps, features, tasks, episodes (lengths, index ranges), stats (keys, shapes, and the
  state/action stats against numpy over the data);
- a torch DataLoader over a few batches (num_workers 0 and 2);
- delta_timestamps={"action": [i/fps for i in range(50)]}: action [50, dim] and action_is_pad,
  against the episode's own rows (padding = the last row repeated, as LeRobot clamps);
- episodes=[1, 2]: a subset load.

Every Python warning and every log record at WARNING or above is printed verbatim (prefixed
`WARNING(python)` / `WARNING(log)`) and counted. Exit status 1 when any check fails.
"""

from __future__ import annotations

import argparse
import io
import json
import logging
import os
import sys
import time
import warnings
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

CAPTURED: list[str] = []
FAILURES: list[str] = []


def _showwarning(message, category, filename, lineno, file=None, line=None):
    text = f"WARNING(python) {category.__name__}: {message} [{filename}:{lineno}]"
    CAPTURED.append(text)
    print(text, flush=True)


class _Handler(logging.Handler):
    def emit(self, record):
        text = f"WARNING(log) {record.levelname} {record.name}: {record.getMessage()}"
        CAPTURED.append(text)
        print(text, flush=True)


warnings.simplefilter("always")
warnings.showwarning = _showwarning
logging.basicConfig(level=logging.INFO, format="log %(levelname)s %(name)s: %(message)s")
logging.getLogger().addHandler(_Handler(level=logging.WARNING))


def check(cond: bool, what: str) -> None:
    print(f"  {'ok  ' if cond else 'FAIL'} {what}", flush=True)
    if not cond:
        FAILURES.append(what)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=Path("/tmp/fixtures-ds"))
    ap.add_argument("--repo-id", default="local/fixtures")
    ap.add_argument("--horizon", type=int, default=50)
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--max-items", type=int, default=1000,
                    help="compare at most this many items (evenly spaced) with the Parquet rows; 0 = all")
    args = ap.parse_args()

    import numpy as np
    import pyarrow.parquet as pq
    import torch
    from PIL import Image
    from importlib.metadata import version

    import lerobot
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    print("versions: " + ", ".join(f"{p} {version(p)}" for p in
                                   ("lerobot", "datasets", "pyarrow", "pandas", "torch", "numpy", "pillow")))
    print(f"lerobot at {Path(lerobot.__file__).parent}; HF_HUB_OFFLINE={os.environ.get('HF_HUB_OFFLINE')}")
    root = args.root
    info = json.loads((root / "meta/info.json").read_text())
    fps = info["fps"]
    features = info["features"]
    cams = [k for k, f in features.items() if f["dtype"] in ("image", "video")]
    vecs = [k for k, f in features.items() if f["dtype"] == "float32" and f["shape"] != [1]]
    print(f"dataset {root}: info.json says {info['total_episodes']} episodes, {info['total_frames']} frames, "
          f"fps {fps}, cameras {cams}, vectors {vecs}")

    # The Parquet rows, read independently of LeRobot (pyarrow), to compare values with.
    files = sorted((root / "data").glob("chunk-*/file-*.parquet"))
    table = pq.read_table(files[0]) if len(files) == 1 else __import__("pyarrow").concat_tables(
        [pq.read_table(f) for f in files])
    rows = {c: table.column(c).to_pylist() for c in table.column_names if c not in cams}
    vec_np = {k: np.asarray(rows[k], dtype=np.float32) for k in vecs}

    print("\n== LeRobotDataset(repo_id, root)")
    tic = time.perf_counter()
    ds = LeRobotDataset(args.repo_id, root=root)
    print(f"  loaded in {time.perf_counter() - tic:.2f} s")
    print(f"  repr: {ds!r}".replace("\n", "\n  "))
    check(len(ds) == info["total_frames"], f"len(ds) = {len(ds)} == total_frames {info['total_frames']}")
    check(ds.num_episodes == info["total_episodes"], f"num_episodes = {ds.num_episodes}")
    check(ds.fps == fps, f"ds.fps = {ds.fps}")

    print("\n== ds[0]")
    item = ds[0]
    for k, v in item.items():
        desc = f"{type(v).__name__} {tuple(v.shape)} {v.dtype}" if isinstance(v, torch.Tensor) else repr(v)
        print(f"  {k}: {desc}")
    expected_keys = set(features) | {"task"}
    check(set(item) == expected_keys, f"keys = features + task (missing {expected_keys - set(item)}, "
                                      f"extra {set(item) - expected_keys})")
    for cam in cams:
        h, w, c = features[cam]["shape"]
        t = item[cam]
        check(t.dtype == torch.float32 and tuple(t.shape) == (c, h, w),
              f"{cam}: float32 {c}×{h}×{w} (got {t.dtype} {tuple(t.shape)})")
        check(float(t.min()) >= 0.0 and float(t.max()) <= 1.0, f"{cam}: values in [0, 1] "
                                                                f"({float(t.min()):.3f}..{float(t.max()):.3f})")
    for k in vecs:
        dim = features[k]["shape"][0]
        check(item[k].dtype == torch.float32 and tuple(item[k].shape) == (dim,),
              f"{k}: float32 ({dim},) (got {item[k].dtype} {tuple(item[k].shape)})")
    for k in ("frame_index", "episode_index", "index", "task_index"):
        check(item[k].dtype == torch.int64 and item[k].ndim == 0, f"{k}: int64 scalar")
    check(item["timestamp"].dtype == torch.float32 and item["timestamp"].ndim == 0, "timestamp: float32 scalar")
    check(isinstance(item["task"], str) and item["task"] != "", f"task is a string: {item['task']!r}")

    items = range(len(ds)) if not args.max_items or args.max_items >= len(ds) else \
        sorted(set(np.linspace(0, len(ds) - 1, args.max_items).round().astype(int).tolist()))
    print(f"\n== {len(items)} of {len(ds)} items against the Parquet rows")
    bad_vec = bad_idx = bad_img = 0
    probe = set(items[:: max(1, len(items) // 40)]) | {len(ds) - 1}
    img_col = {cam: table.column(cam) for cam in cams}
    for i in items:
        it = ds[i]
        for k in vecs:
            if not np.array_equal(it[k].numpy(), vec_np[k][i]):
                bad_vec += 1
        for k in ("frame_index", "episode_index", "index", "task_index"):
            if int(it[k]) != rows[k][i]:
                bad_idx += 1
        if float(it["timestamp"]) != np.float32(rows["timestamp"][i]):
            bad_idx += 1
        if i in probe:
            for cam in cams:
                raw = img_col[cam][i].as_py()["bytes"]
                ref = np.asarray(Image.open(io.BytesIO(raw)).convert("RGB"), dtype=np.float32) / 255.0
                got = it[cam].permute(1, 2, 0).numpy()
                if not np.allclose(got, ref, atol=1e-6):
                    bad_img += 1
    check(bad_vec == 0, f"state/action of {len(items)} items equal the Parquet rows ({bad_vec} differ)")
    check(bad_idx == 0, f"timestamp and indices of {len(items)} items equal the Parquet rows ({bad_idx} differ)")
    check(bad_img == 0, f"camera tensors of {len(probe)} items = Pillow decode / 255 ({bad_img} differ)")
    ts_ok = all(abs(rows["timestamp"][i] - rows["frame_index"][i] / fps) < 1e-4 for i in range(len(ds)))
    check(ts_ok, "every row: timestamp == frame_index / fps (LeRobot's tolerance 1e-4 s)")

    print("\n== ds.meta")
    meta = ds.meta
    print(f"  fps {meta.fps}, total_episodes {meta.total_episodes}, total_frames {meta.total_frames}, "
          f"total_tasks {meta.total_tasks}, robot_type {meta.robot_type}")
    print(f"  camera_keys {meta.camera_keys}, image_keys {meta.image_keys}, video_keys {meta.video_keys}")
    for k, f in meta.features.items():
        print(f"  feature {k}: dtype {f['dtype']} shape {f['shape']} names {f.get('names')}")
    check(meta.fps == fps, "meta.fps")
    check(meta.camera_keys == cams and meta.video_keys == [], "camera keys are image (not video) features")
    print("  tasks:\n    " + meta.tasks.to_string().replace("\n", "\n    "))
    check(len(meta.tasks) == info["total_tasks"], f"{len(meta.tasks)} tasks")
    eps = meta.episodes
    print(f"  episodes: {type(eps).__name__}, {len(eps)} rows, columns {eps.column_names[:8]} ... "
          f"({len(eps.column_names)} in all)")
    lengths = [e["length"] for e in eps]
    print(f"  episode lengths {lengths}")
    check(sum(lengths) == len(ds), "sum of episode lengths == len(ds)")
    contiguous = all(eps[i]["dataset_from_index"] == (eps[i - 1]["dataset_to_index"] if i else 0)
                     and eps[i]["dataset_to_index"] - eps[i]["dataset_from_index"] == eps[i]["length"]
                     for i in range(len(eps)))
    check(contiguous, "episode index ranges are contiguous and match lengths")
    for i in range(len(eps)):
        task = eps[i]["tasks"][0]
        first = ds[eps[i]["dataset_from_index"]]
        if first["task"] != task or int(first["episode_index"]) != i:
            check(False, f"episode {i}: first item's task/episode_index match the episodes table")
            break
    else:
        check(True, "every episode's first item has its episode_index and task")
    stats = meta.stats
    print(f"  stats keys {sorted(stats)}")
    for k in sorted(stats):
        shapes = {s: tuple(np.asarray(v).shape) for s, v in stats[k].items()}
        print(f"    {k}: {shapes}")
    for cam in cams:
        check(np.asarray(stats[cam]["mean"]).shape == (3, 1, 1), f"stats[{cam}].mean shape (3, 1, 1)")
    for k in vecs:
        x = vec_np[k].astype(np.float64)
        s = stats[k]
        ok = (np.allclose(s["mean"], x.mean(0), rtol=1e-6, atol=1e-7)
              and np.allclose(s["std"], x.std(0), rtol=1e-5, atol=1e-7)
              and np.allclose(s["min"], x.min(0)) and np.allclose(s["max"], x.max(0))
              and all(np.allclose(s[f"q{q:02d}"], np.quantile(x, q / 100, axis=0), rtol=1e-6, atol=1e-7)
                      for q in (1, 10, 50, 90, 99))
              and int(np.asarray(s["count"]).ravel()[0]) == len(x))
        check(ok, f"stats[{k}] (mean std min max q01..q99 count) == numpy over the data")

    print("\n== DataLoader")
    for workers in (0, 2):
        loader = torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True, num_workers=workers,
                                             generator=torch.Generator().manual_seed(0))
        tic = time.perf_counter()
        n = 0
        for b, batch in enumerate(loader):
            if b == 0:
                print(f"  num_workers={workers} batch 0: " + ", ".join(
                    f"{k} {tuple(v.shape)} {v.dtype}" if isinstance(v, torch.Tensor) else f"{k} list[{len(v)}]"
                    for k, v in batch.items()))
                for cam in cams:
                    h, w, c = features[cam]["shape"]
                    check(tuple(batch[cam].shape) == (32, c, h, w), f"batch[{cam}] is [32, {c}, {h}, {w}]")
            n += 1
            if n >= args.batches:
                break
        print(f"  num_workers={workers}: {n} batches in {time.perf_counter() - tic:.2f} s")
        check(n == args.batches, f"num_workers={workers}: {n} batches")

    print(f"\n== delta_timestamps: action over {args.horizon} steps")
    deltas = [i / fps for i in range(args.horizon)]
    dsd = LeRobotDataset(args.repo_id, root=root, delta_timestamps={"action": deltas})
    adim = features["action"]["shape"][0]
    bad = 0
    for e in range(len(eps)):
        start, end = eps[e]["dataset_from_index"], eps[e]["dataset_to_index"]
        for i in sorted({start, start + (end - start) // 2, end - 1}):
            it = dsd[i]
            a, pad = it["action"], it["action_is_pad"]
            if tuple(a.shape) != (args.horizon, adim) or pad.dtype != torch.bool or tuple(pad.shape) != (args.horizon,):
                bad += 1
                continue
            want_pad = np.array([i + d >= end for d in range(args.horizon)])
            rows_idx = [min(i + d, end - 1) for d in range(args.horizon)]
            if not np.array_equal(pad.numpy(), want_pad) or not np.array_equal(a.numpy(), vec_np["action"][rows_idx]):
                bad += 1
        if e == 0:
            it = dsd[start]
            print(f"  episode 0 (length {end - start}) item 0: action {tuple(it['action'].shape)} "
                  f"{it['action'].dtype}, action_is_pad {tuple(it['action_is_pad'].shape)} "
                  f"{it['action_is_pad'].dtype}, {int(it['action_is_pad'].sum())} padded")
            it = dsd[end - 1]
            print(f"  episode 0 last item: {int(it['action_is_pad'].sum())} of {args.horizon} padded")
    check(bad == 0, f"action chunks and action_is_pad at the start/middle/end of every episode ({bad} wrong)")
    loader = torch.utils.data.DataLoader(dsd, batch_size=16, shuffle=True, num_workers=0,
                                         generator=torch.Generator().manual_seed(0))
    batch = next(iter(loader))
    print(f"  batch: action {tuple(batch['action'].shape)}, action_is_pad {tuple(batch['action_is_pad'].shape)}, "
          f"padded fraction {float(batch['action_is_pad'].float().mean()):.3f}")
    check(tuple(batch["action"].shape) == (16, args.horizon, adim), "batched action chunks")

    print("\n== episodes=[1, 2]")
    dss = LeRobotDataset(args.repo_id, root=root, episodes=[1, 2])
    want = eps[1]["length"] + eps[2]["length"]
    check(len(dss) == want, f"len = {len(dss)} == episode 1 + 2 lengths {want}")
    check({int(dss[j]["episode_index"]) for j in range(len(dss))} == {1, 2}, "only episodes 1 and 2")
    first = dss[0]
    check(int(first["index"]) == eps[1]["dataset_from_index"], "first item is episode 1's first frame")

    print(f"\n== {len(CAPTURED)} warnings (Python warnings + log records at WARNING or above)")
    for w in CAPTURED:
        print(f"  {w}")
    print(f"== {len(FAILURES)} failed checks")
    for f in FAILURES:
        print(f"  FAIL {f}")
    return 1 if FAILURES else 0


if __name__ == "__main__":
    sys.exit(main())
