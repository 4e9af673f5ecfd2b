#!/usr/bin/env python3
"""The Python peer of `quovla convert` for `make bench`: a log to a LeRobot-like frame dataset,
written the way conversion scripts are written today (rosbags, Pillow, numpy, pyarrow).

    py_convert.py --config bench/convert_jpeg.toml --output DIR LOG [--workers N]

It reads the same convert config as quovla (only the subset bench/convert_jpeg.toml uses:
`fps`, `sync.max_age`, `episodes.marker`, cameras with `resize` + jpeg/png `format`,
`state.parts` with `joints` + `field`, `action.parts` with `fields` (plain or `a[i:j]`
slices), `task.topic`) and does the same job:

- read: `rosbags.highlevel.AnyReader`, every message on the configured topics deserialized
  (`reader.deserialize`), in log-time order;
- episodes: one per message on `episodes.marker` (here /task), the prompt is that message;
- sync (numpy): frames on a `fps` grid from the first time every stream has a message; every
  stream sampled *as of* the frame time (`np.searchsorted`, latest message at or before it, at
  most `max_age` old); a frame with a stale stream is dropped; joints picked by name;
- images (Pillow): decode the picked JPEG, openpi's `resize_with_pad` (openpi_client
  image_tools: PIL BILINEAR — antialiased — then pasted centred on black), encode JPEG/PNG;
- write (pyarrow): `data/chunk-000/file-000.parquet` (one row group per episode, snappy, the
  LeRobot v3.0 columns incl. `struct<bytes, path>` images and the `huggingface` features
  metadata), `meta/info.json`, `meta/tasks.parquet`, `meta/episodes/chunk-000/file-000.parquet`
  (with per-episode stats) and `meta/stats.json` (numpy: exact quantiles of state/action; image
  stats per channel from every frame decoded again, as LeRobot samples ≤ 100 frames per episode
  and an episode here has 50).

One process by default, as typical scripts are; `--workers N` runs the image work (decode,
resize, encode) in a `multiprocessing.Pool` of N processes, the reading and sync staying in the
main process. Prints one JSON line: frames, episodes, seconds (imports excluded), CPU seconds of
this process and its workers, peak RSS of this process (VmHWM).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import re
import resource
import shutil
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

_SLICE = re.compile(r"^([A-Za-z_][\w.]*)\[(\d+):(\d+)\]$")


# --- openpi_client.image_tools.resize_with_pad, for one PIL image ---------------------------------
def resize_with_pad(image, width: int, height: int):
    from PIL import Image

    cur_width, cur_height = image.size
    if cur_width == width and cur_height == height:
        return image
    ratio = max(cur_width / width, cur_height / height)
    resized_height = int(cur_height / ratio)
    resized_width = int(cur_width / ratio)
    resized_image = image.resize((resized_width, resized_height), resample=Image.BILINEAR)
    zero_image = Image.new(resized_image.mode, (width, height), 0)
    pad_height = max(0, int((height - resized_height) / 2))
    pad_width = max(0, int((width - resized_width) / 2))
    zero_image.paste(resized_image, (pad_width, pad_height))
    return zero_image


def process_image(job: tuple[bytes, tuple[int, int] | None, str, int]) -> bytes:
    """Decode + resize_with_pad + encode: the per-frame work."""
    from PIL import Image

    data, size, fmt, quality = job
    img = Image.open(io.BytesIO(data)).convert("RGB")
    if size is not None:
        img = resize_with_pad(img, *size)
    out = io.BytesIO()
    if fmt == "jpeg":
        img.save(out, format="JPEG", quality=quality)
    else:
        img.save(out, format="PNG")
    return out.getvalue()


# --- the config subset ---------------------------------------------------------------------------
def load_config(path: Path) -> dict:
    cfg = tomllib.loads(path.read_text())
    known = {"fps", "sync", "task", "episodes", "cameras", "state", "action", "on_error", "images"}
    if set(cfg) - known:
        raise SystemExit(f"{path}: py_convert.py does not handle {sorted(set(cfg) - known)}")
    sync = cfg.get("sync", {})
    if sync.get("time", "log") != "log" or "reference" in sync:
        raise SystemExit(f"{path}: py_convert.py handles log time on a grid only")
    if "derive" in cfg.get("action", {}):
        raise SystemExit(f"{path}: py_convert.py handles command-topic actions only")
    max_age = float(sync.get("max_age", 0.25))
    streams = []  # (kind, name, topic, extra)
    for cam in cfg.get("cameras", []):
        r = cam.get("resize")
        streams.append(("camera", cam["name"], cam["topic"],
                        {"size": (r["width"], r["height"]) if r else None, "format": cam.get("format", "png"),
                         "quality": int(cam.get("quality", 90))}))
    for key in ("state", "action"):
        for part in cfg.get(key, {}).get("parts", []):
            if part.get("interpolate"):
                raise SystemExit(f"{path}: py_convert.py does not interpolate")
            if "joints" in part:
                streams.append((key, key, part["topic"], {"joints": part["joints"],
                                                           "field": part.get("field", "position")}))
            else:
                streams.append((key, key, part["topic"], {"fields": part["fields"]}))
    return {"fps": int(cfg.get("fps", 10)), "max_age_ns": int(round(max_age * 1e9)),
            "marker": cfg.get("episodes", {}).get("marker"), "task_topic": cfg.get("task", {}).get("topic"),
            "streams": streams, "state_names": names_of(cfg, "state"), "action_names": names_of(cfg, "action")}


def names_of(cfg: dict, key: str) -> list[str]:
    names = []
    for part in cfg.get(key, {}).get("parts", []):
        if "names" in part:
            names += part["names"]
        elif "joints" in part:
            names += part["joints"] if part.get("field", "position") == "position" else \
                [f"{j}.{part['field']}" for j in part["joints"]]
        else:
            for f in part["fields"]:
                m = _SLICE.match(f)
                names += [f"{m[1]}[{i}]" for i in range(int(m[2]), int(m[3]))] if m else [f]
    return names


def getpath(msg, path: str):
    for p in path.split("."):
        msg = getattr(msg, p)
    return msg


def extractor(extra: dict):
    """A function message -> float64 vector for a numeric part (joints by name, cached per name list)."""
    if "joints" in extra:
        joints, field = extra["joints"], extra["field"]
        cache: dict[tuple, np.ndarray] = {}

        def by_name(msg):
            key = tuple(msg.name)
            idx = cache.get(key)
            if idx is None:
                pos = {n: i for i, n in enumerate(key)}
                idx = cache[key] = np.array([pos[j] for j in joints])
            return np.asarray(getattr(msg, field), dtype=np.float64)[idx]
        return by_name

    getters = []
    for f in extra["fields"]:
        m = _SLICE.match(f)
        if m:
            getters.append(lambda msg, p=m[1], a=int(m[2]), b=int(m[3]): np.asarray(getpath(msg, p))[a:b])
        else:
            getters.append(lambda msg, p=f: [getpath(msg, p)])
    return lambda msg: np.concatenate([np.asarray(g(msg), dtype=np.float64) for g in getters])


# --- the conversion ------------------------------------------------------------------------------
def sync_episode(cfg: dict, ep: dict) -> tuple[list[int], dict[int, np.ndarray]]:
    """Grid frame times and, per stream, the as-of message index of every kept frame."""
    streams = cfg["streams"]
    times = [np.asarray(ep["times"][i], dtype=np.int64) for i in range(len(streams))]
    if any(len(t) == 0 for t in times):
        return [], {}
    start = max(int(t[0]) for t in times)
    end = max(int(t[-1]) for t in times)
    step = 1e9 / cfg["fps"]
    n = int((end - start) // step) + 2
    grid = start + np.round(np.arange(n) * step).astype(np.int64)
    grid = grid[grid <= end]
    ok = np.ones(len(grid), dtype=bool)
    picks = {}
    for i, t in enumerate(times):
        j = np.searchsorted(t, grid, side="right") - 1  # latest message at or before the frame
        fresh = j >= 0
        fresh[fresh] &= (grid[fresh] - t[j[fresh]]) <= cfg["max_age_ns"]
        ok &= fresh
        picks[i] = j
    keep = np.flatnonzero(ok)
    if len(keep) == 0:
        return [], {}
    # Incomplete frames before the first / after the last complete one are leading / trailing.
    return grid[keep].tolist(), {i: j[keep] for i, j in picks.items()}


class Writer:
    """A LeRobot v3.0-like dataset: data, tasks, episodes and stats."""

    def __init__(self, root: Path, cfg: dict):
        import pyarrow as pa

        self.pa = pa
        self.root, self.cfg = root, cfg
        if root.exists():
            shutil.rmtree(root)
        (root / "data/chunk-000").mkdir(parents=True)
        (root / "meta/episodes/chunk-000").mkdir(parents=True)
        self.cams = [s for s in cfg["streams"] if s[0] == "camera"]
        sd, ad = len(cfg["state_names"]), len(cfg["action_names"])
        img = pa.struct([("bytes", pa.binary()), ("path", pa.string())])
        item = pa.field("item", pa.float32())  # the child name `datasets` writes
        fields = [("observation.state", pa.list_(item, sd)), ("action", pa.list_(item, ad))]
        fields += [(f"observation.images.{c[1]}", img) for c in self.cams]
        fields += [("timestamp", pa.float32())] + [(k, pa.int64()) for k in
                                                   ("frame_index", "episode_index", "index", "task_index")]
        hf = {}
        for name, typ in fields:
            if pa.types.is_struct(typ):
                hf[name] = {"_type": "Image"}
            elif pa.types.is_fixed_size_list(typ):
                hf[name] = {"feature": {"dtype": "float32", "_type": "Value"}, "length": typ.list_size, "_type": "List"}
            else:
                hf[name] = {"dtype": str(typ).replace("float", "float32"), "_type": "Value"}
        self.schema = pa.schema(fields, metadata={"huggingface": json.dumps({"info": {"features": hf}})})
        self.data = None
        self.file_index = 0
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.total = 0
        self.all_state, self.all_action = [], []
        self.img_hist = {c[1]: np.zeros((3, 256), dtype=np.int64) for c in self.cams}
        self.img_count = {c[1]: 0 for c in self.cams}

    def _open(self):
        import pyarrow.parquet as pq

        path = self.root / f"data/chunk-000/file-{self.file_index:03d}.parquet"
        self.data = pq.ParquetWriter(path, self.schema, compression="snappy", use_dictionary=True)
        self.data_path = path

    def write_episode(self, task: str, timestamps: np.ndarray, state: np.ndarray, action: np.ndarray,
                      images: dict[str, list[bytes]]) -> None:
        pa = self.pa
        n = len(timestamps)
        if self.data is not None and self.data_path.stat().st_size > 100 << 20:  # LeRobot's 100 MB files
            self.data.close()
            self.data = None
            self.file_index += 1
        if self.data is None:
            self._open()
        ti = self.tasks.setdefault(task, len(self.tasks))
        ei = len(self.episodes)
        cols = [pa.FixedSizeListArray.from_arrays(pa.array(state.astype(np.float32).ravel()), type=self.schema.field(0).type),
                pa.FixedSizeListArray.from_arrays(pa.array(action.astype(np.float32).ravel()), type=self.schema.field(1).type)]
        for c in self.cams:
            ext = "jpg" if c[3]["format"] == "jpeg" else "png"
            cols.append(pa.StructArray.from_arrays(
                [pa.array(images[c[1]], pa.binary()), pa.array([f"frame-{k:06d}.{ext}" for k in range(n)])],
                names=["bytes", "path"]))
        cols += [pa.array(timestamps.astype(np.float32)), pa.array(np.arange(n)), pa.array(np.full(n, ei)),
                 pa.array(np.arange(self.total, self.total + n)), pa.array(np.full(n, ti))]
        self.data.write_table(pa.Table.from_arrays(cols, schema=self.schema))
        ep = {"episode_index": ei, "tasks": [task], "length": n, "data/chunk_index": 0,
              "data/file_index": self.file_index, "dataset_from_index": self.total,
              "dataset_to_index": self.total + n}
        for key, x in (("observation.state", state), ("action", action)):
            for s, v in vec_stats(x.astype(np.float32).astype(np.float64)).items():
                ep[f"stats/{key}/{s}"] = v
        for c in self.cams:
            # Image stats as LeRobot computes them per episode: decoded sampled frames, per channel
            # in [0, 1]; kept as a 256-bin histogram so the dataset's stats merge exactly.
            from PIL import Image

            pix = np.stack([np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in images[c[1]]])
            hist = np.stack([np.bincount(pix[..., ch].ravel(), minlength=256) for ch in range(3)])
            self.img_hist[c[1]] += hist
            self.img_count[c[1]] += n
            for s, v in hist_stats(hist, n).items():
                ep[f"stats/observation.images.{c[1]}/{s}"] = v
        self.episodes.append(ep)
        self.all_state.append(state.astype(np.float32))
        self.all_action.append(action.astype(np.float32))
        self.total += n

    def finish(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self.data is not None:
            self.data.close()
        pq.write_table(pa.Table.from_pylist(self.episodes), self.root / "meta/episodes/chunk-000/file-000.parquet")
        tasks = pa.table({"task_index": pa.array(list(self.tasks.values()), pa.int64()),
                          "task": pa.array(list(self.tasks))})
        pq.write_table(tasks, self.root / "meta/tasks.parquet")
        stats = {"observation.state": vec_stats(np.concatenate(self.all_state).astype(np.float64)),
                 "action": vec_stats(np.concatenate(self.all_action).astype(np.float64))}
        for c in self.cams:
            stats[f"observation.images.{c[1]}"] = hist_stats(self.img_hist[c[1]], self.img_count[c[1]])
        (self.root / "meta/stats.json").write_text(json.dumps(stats, indent=4) + "\n")
        cfg = self.cfg
        feats = {"observation.state": {"dtype": "float32", "shape": [len(cfg["state_names"])],
                                       "names": cfg["state_names"]},
                 "action": {"dtype": "float32", "shape": [len(cfg["action_names"])], "names": cfg["action_names"]}}
        for c in self.cams:
            w, h = c[3]["size"]
            feats[f"observation.images.{c[1]}"] = {"dtype": "image", "shape": [h, w, 3],
                                                    "names": ["height", "width", "channels"]}
        feats["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
        for k in ("frame_index", "episode_index", "index", "task_index"):
            feats[k] = {"dtype": "int64", "shape": [1], "names": None}
        info = {"codebase_version": "v3.0", "robot_type": None, "total_episodes": len(self.episodes),
                "total_frames": self.total, "total_tasks": len(self.tasks), "chunks_size": 1000,
                "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": cfg["fps"],
                "splits": {"train": f"0:{len(self.episodes)}"},
                "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "video_path": None,
                "features": feats}
        (self.root / "meta/info.json").write_text(json.dumps(info, indent=4) + "\n")


def vec_stats(x: np.ndarray) -> dict:
    qs = np.quantile(x, [0.01, 0.10, 0.50, 0.90, 0.99], axis=0)
    return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
            "std": x.std(0).tolist(), "count": [len(x)], "q01": qs[0].tolist(), "q10": qs[1].tolist(),
            "q50": qs[2].tolist(), "q90": qs[3].tolist(), "q99": qs[4].tolist()}


def hist_stats(hist: np.ndarray, frames: int) -> dict:
    v = np.arange(256) / 255.0
    tot = hist.sum(1)
    mean = (hist * v).sum(1) / tot
    std = np.sqrt((hist * (v - mean[:, None]) ** 2).sum(1) / tot)
    cdf = np.cumsum(hist, 1)
    out = {"min": v[np.argmax(hist > 0, 1)], "max": v[255 - np.argmax(hist[:, ::-1] > 0, 1)], "mean": mean,
           "std": std}
    for q in (1, 10, 50, 90, 99):
        out[f"q{q:02d}"] = v[np.array([np.searchsorted(cdf[c], q / 100 * tot[c]) for c in range(3)])]
    out = {k: [[[float(c)]] for c in val] for k, val in out.items()}
    out["count"] = [frames]
    return out


def convert(cfg: dict, log: Path, output: Path, workers: int) -> dict:
    from rosbags.highlevel import AnyReader

    streams = cfg["streams"]
    by_topic: dict[str, list[int]] = {}
    for i, s in enumerate(streams):
        by_topic.setdefault(s[2], []).append(i)
    extract = {i: extractor(s[3]) for i, s in enumerate(streams) if s[0] != "camera"}
    marker, task_topic = cfg["marker"], cfg["task_topic"]
    writer = Writer(output, cfg)
    pool = None
    if workers > 1:
        import multiprocessing

        pool = multiprocessing.get_context("fork").Pool(workers)
    stats = {"messages": 0, "frames": 0, "episodes": 0, "dropped": 0}

    def new_episode(task):
        return {"task": task, "times": [[] for _ in streams], "values": [[] for _ in streams]}

    def flush(ep):
        if ep is None:
            return
        times, picks = sync_episode(cfg, ep)
        if not times:
            return
        t0 = times[0]
        timestamps = (np.asarray(times, dtype=np.int64) - t0) / 1e9
        vec = {"state": [], "action": []}
        images = {}
        for i, s in enumerate(streams):
            j = picks[i]
            if s[0] == "camera":
                jobs = [(ep["values"][i][k], s[3]["size"], s[3]["format"], s[3]["quality"]) for k in j]
                images[s[1]] = pool.map(process_image, jobs, chunksize=8) if pool else [process_image(x) for x in jobs]
            else:
                vec[s[0]].append(np.stack([ep["values"][i][k] for k in j]))
        writer.write_episode(ep["task"], timestamps, np.concatenate(vec["state"], 1),
                             np.concatenate(vec["action"], 1), images)
        stats["frames"] += len(times)
        stats["episodes"] += 1

    topics = set(by_topic) | {t for t in (marker, task_topic) if t}
    ep = None
    last_task = None
    with AnyReader([log]) as reader:
        conns = [c for c in reader.connections if c.topic in topics]
        for conn, t, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            stats["messages"] += 1
            if conn.topic == task_topic:
                last_task = msg.data
            if conn.topic == marker:
                flush(ep)
                ep = new_episode(last_task)
                continue
            if ep is None:
                if marker is None:
                    ep = new_episode(last_task)
                else:
                    continue
            for i in by_topic.get(conn.topic, ()):
                ep["times"][i].append(t)
                if streams[i][0] == "camera":
                    ep["values"][i].append(msg.data.tobytes())
                else:
                    ep["values"][i].append(extract[i](msg))
        flush(ep)
    writer.finish()
    if pool:
        pool.close()
        pool.join()
    return stats


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--output", type=Path, required=True)
    ap.add_argument("--workers", type=int, default=1, help="processes for the image work (default 1: none)")
    ap.add_argument("log", type=Path)
    args = ap.parse_args()
    # Imports are not timed (quovla's process start is not timed either).
    import PIL.Image  # noqa: F401
    import pyarrow.parquet  # noqa: F401
    import rosbags.highlevel  # noqa: F401

    cfg = load_config(args.config)
    start = time.perf_counter()
    cpu0 = time.process_time()
    stats = convert(cfg, args.log, args.output, args.workers)
    seconds = time.perf_counter() - start
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = time.process_time() - cpu0 + children.ru_utime + children.ru_stime
    with open("/proc/self/status") as f:
        hwm = next((int(line.split()[1]) for line in f if line.startswith("VmHWM:")), 0)
    print(json.dumps({"tool": "python", "workers": args.workers, **stats, "seconds": round(seconds, 3),
                      "cpu_seconds": round(cpu, 2), "frames_per_s": stats["frames"] / seconds,
                      "vmhwm_kib": hwm, "pid": os.getpid()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
