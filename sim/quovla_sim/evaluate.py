"""Evaluates a policy in MetaWorld on seeds never used for recording, counting MetaWorld's own
`success` signal within each task's step limit.

    python -m quovla_sim.evaluate --out eval.json --url ws://127.0.0.1:8000 [--blind]
    python -m quovla_sim.evaluate --out expert.json --expert

The served policy is reached through the real openpi-client (`WebsocketClientPolicy`): each
query sends both camera images, the 4-dim state and the prompt, and the first --replan-steps
actions of the returned chunk are executed (openpi's LIBERO example does the same). --blind
replaces every image with a constant grey one: a policy that succeeds as often blind does not
use vision. A connection that fails mid-episode (the server restarted) is reopened and that
episode is run again from its start; the retries are reported. An episode that reaches the
task's step limit is a failure.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing as mp
import os
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import websockets.exceptions

from .files import write_json
from .scene import ACTION_REPEAT, TASKS, Cell

HELD_OUT_SEED_START = 100_000

# What a server that went away looks like from the client: the socket closing under a call,
# a refused reconnection, a deadline passing, or the server's own error text (RuntimeError).
# (ConnectionError and TimeoutError are OSErrors.)
CONNECTION_ERRORS = (OSError, RuntimeError, websockets.exceptions.WebSocketException)


class ServedPolicy:
    """The openpi client with a deadline on every call and reconnection after a failure."""

    def __init__(self, url: str, *, connect_timeout: float, infer_timeout: float) -> None:
        self.url = url
        self.connect_timeout = connect_timeout
        self.infer_timeout = infer_timeout
        self.client = None
        self.metadata: dict = {}
        self.reconnects = 0
        self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)

    def _healthz(self) -> bool:
        http = self.url.replace("ws://", "http://", 1).rstrip("/") + "/healthz"
        try:
            with urllib.request.urlopen(http, timeout=2) as r:
                return r.status == 200
        except OSError:
            return False

    def connect(self) -> None:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        deadline = time.monotonic() + self.connect_timeout
        while True:
            if self._healthz():
                # The client's constructor waits for the metadata frame without a deadline.
                future = self._pool.submit(WebsocketClientPolicy, host=self.url)
                try:
                    self.client = future.result(timeout=max(1.0, deadline - time.monotonic()))
                    self.metadata = self.client.get_server_metadata()
                    return
                except concurrent.futures.TimeoutError:
                    self._pool.shutdown(wait=False)
                    self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
                except CONNECTION_ERRORS:
                    pass  # refused, 503 over the connection limit, closed mid-handshake
            if time.monotonic() > deadline:
                raise ConnectionError(f"no policy server answered at {self.url} within {self.connect_timeout:.0f} s")
            time.sleep(0.5)

    def drop(self) -> None:
        if self.client is not None:
            try:
                self.client._ws.close()
            except Exception:  # noqa: BLE001 - the connection is being thrown away
                pass
        self.client = None

    def infer(self, obs: dict) -> dict:
        if self.client is None:
            self.reconnects += 1
            self.connect()
        future = self._pool.submit(self.client.infer, obs)
        try:
            return future.result(timeout=self.infer_timeout)
        except concurrent.futures.TimeoutError:
            # Closing the socket wakes the blocked receive in the worker thread.
            self.drop()
            try:
                future.exception(timeout=5)
            except concurrent.futures.TimeoutError:
                # Still blocked: abandon that thread; the next call gets a fresh one.
                self._pool.shutdown(wait=False)
                self._pool = concurrent.futures.ThreadPoolExecutor(max_workers=1)
            raise TimeoutError(f"no answer within {self.infer_timeout:.0f} s")


def blank(images: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Constant grey images of each camera's shape (the blind control)."""
    return {k: np.full_like(v, 128) for k, v in images.items()}


def observation(cell: Cell, images: dict[str, np.ndarray]) -> dict:
    # The server's default keys: the first camera as observation/image, the others by name.
    names = list(images)
    obs = {"observation/image": images[names[0]]}
    for n in names[1:]:
        obs[f"observation/{n}"] = images[n]
    obs["observation/state"] = cell.state().astype(np.float32)
    obs["prompt"] = cell.prompt
    return obs


def run_episode(cell: Cell, seed: int, policy: ServedPolicy | None, *, replan: int, blind: bool, video: list | None):
    """(success, control steps, client latencies in ms). Raises on a connection failure."""
    cell.reset(seed)
    plan: list[np.ndarray] = []
    latencies = []
    steps = 0
    while not cell.out_of_time():
        if policy is None:
            action = cell.expert_action()
            if video is not None:
                video.append(cell.images())
        else:
            if not plan:
                images = cell.images()
                if video is not None:
                    video.append(images)
                t = time.perf_counter()
                result = policy.infer(observation(cell, blank(images) if blind else images))
                latencies.append((time.perf_counter() - t) * 1e3)
                chunk = np.asarray(result["actions"], dtype=np.float64)
                if chunk.ndim != 2 or chunk.shape[1] < 4 or not np.all(np.isfinite(chunk)):
                    raise ValueError(f"the server answered an action chunk of shape {chunk.shape}")
                plan = list(chunk[:replan])
            action = plan.pop(0)
        steps += 1
        if cell.act(action):
            return True, steps, latencies
    return False, steps, latencies


def run_unit(arg: tuple[dict, dict]) -> dict:
    """One task's slice of seeds on one connection: outcomes, latencies, reconnections."""
    job, unit = arg
    task = unit["task"]
    policy = None
    if job["url"]:
        policy = ServedPolicy(job["url"], connect_timeout=job["connect_timeout"], infer_timeout=job["infer_timeout"])
        policy.connect()
    cell = Cell(task)
    outcomes, latency = [], []
    for i, seed in enumerate(unit["seeds"]):
        filmed = unit["first"] and i < job["videos"]
        retries = 0
        while True:
            video = [] if filmed else None
            try:
                ok, steps, lat = run_episode(cell, seed, policy, replan=job["replan"], blind=job["blind"], video=video)
                break
            except CONNECTION_ERRORS as e:
                if policy is None:
                    raise
                retries += 1
                print(f"{task} seed {seed}: {type(e).__name__}: {e}; reconnecting (retry {retries})", file=sys.stderr)
                policy.drop()
                if retries > job["max_retries"]:
                    raise
        latency += lat
        outcomes.append({"seed": seed, "success": ok, "steps": steps, "retries": retries})
        if video:
            folder = Path(job["video_dir"])
            folder.mkdir(parents=True, exist_ok=True)
            per_frame = cell.control_dt * (1 if policy is None else job["replan"])
            save_gif(video, folder / f"{task}-seed{seed}-{'success' if ok else 'failure'}.gif", fps=1.0 / per_frame)
    result = {
        "task": task,
        "outcomes": outcomes,
        "latency": latency,
        "reconnects": policy.reconnects if policy else 0,
        "metadata": policy.metadata if policy else {},
        "max_control_steps": cell.max_control_steps,
    }
    cell.close()
    if policy is not None:
        policy.drop()
    return result


def save_gif(frames: list[dict[str, np.ndarray]], path: Path, fps: float) -> None:
    from PIL import Image

    tiles = [np.concatenate(list(f.values()), axis=1) for f in frames]
    scale = 3
    images = [Image.fromarray(np.kron(t, np.ones((scale, scale, 1), dtype=np.uint8))) for t in tiles]
    tmp = path.with_name(path.name + ".part")
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    os.replace(tmp, path)


def percentiles(values: list[float]) -> dict:
    if not values:
        return {}
    a = np.asarray(values)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)), "max": float(a.max()), "n": len(values)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="eval.json to write")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--url", help="the quovla serve address, ws://HOST:PORT")
    src.add_argument("--expert", action="store_true", help="MetaWorld's scripted expert instead")
    p.add_argument("--label", default=None)
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--episodes", type=int, default=50, help="per task")
    p.add_argument("--seed-start", type=int, default=HELD_OUT_SEED_START)
    p.add_argument("--record-json", type=Path, help="the recorder's record.json: refuse seeds it used")
    p.add_argument("--replan-steps", type=int, default=5)
    p.add_argument("--blind", action="store_true", help="constant grey images instead of the cameras")
    p.add_argument("--videos", type=int, default=2, help="GIFs of the first N episodes per task")
    p.add_argument("--video-dir", type=Path, default=None)
    p.add_argument("--connect-timeout", type=float, default=120.0)
    p.add_argument("--infer-timeout", type=float, default=60.0)
    p.add_argument("--max-retries", type=int, default=3, help="per episode, after a connection failure")
    p.add_argument("--jobs", type=int, default=max(1, os.cpu_count() or 1), help="evaluator processes (one connection each)")
    a = p.parse_args(argv)
    tasks = [t for t in a.tasks.split(",") if t]
    for t in tasks:
        if t not in TASKS:
            p.error(f"unknown task {t!r}; known: {', '.join(TASKS)}")
    if a.replan_steps < 1:
        p.error("--replan-steps must be at least 1")
    seeds = list(range(a.seed_start, a.seed_start + a.episodes))
    if a.record_json is not None:
        used = json.loads(a.record_json.read_text())
        for t in tasks:
            info = used["tasks"].get(t, {})
            seen = set(info.get("kept_seeds", [])) | set(info.get("dropped_seeds", []))
            overlap = sorted(seen & set(seeds))
            if overlap:
                p.error(f"{t}: seeds {overlap[:5]}... were used for recording; pick another --seed-start")
    # Units of work: each task's seeds in up to --jobs contiguous slices, run by a pool of
    # processes with a connection each, so one simulates while another's query is in the model.
    units = []
    for task in tasks:
        k = max(1, min(a.jobs, len(seeds)))
        for j in range(k):
            part = seeds[j * len(seeds) // k : (j + 1) * len(seeds) // k]
            if part:
                units.append({"task": task, "seeds": part, "first": j == 0})
    video_dir = a.video_dir or a.out.parent / (a.out.stem + "-videos")
    job = {
        "url": a.url,
        "replan": a.replan_steps,
        "blind": a.blind,
        "videos": a.videos,
        "video_dir": str(video_dir),
        "connect_timeout": a.connect_timeout,
        "infer_timeout": a.infer_timeout,
        "max_retries": a.max_retries,
    }
    t0 = time.time()
    if len(units) > 1 and a.jobs > 1:
        with mp.get_context("spawn").Pool(min(a.jobs, len(units))) as pool:
            done = pool.map(run_unit, [(job, u) for u in units])
    else:
        done = [run_unit((job, u)) for u in units]
    metadata = done[0]["metadata"] if done else {}
    report = {
        "label": a.label or ("expert" if a.expert else ("blind" if a.blind else "policy")),
        "policy": "scripted expert (metaworld.policies)" if a.expert else "quovla serve via openpi-client",
        "url": a.url,
        "blind": a.blind,
        "replan_steps": None if a.expert else a.replan_steps,
        "action_repeat": ACTION_REPEAT,
        "seeds": [seeds[0], seeds[-1]] if seeds else [],
        "checkpoint": metadata.get("checkpoint"),
        "checkpoint_step": metadata.get("checkpoint_step"),
        "tasks": {},
    }
    all_latency = [x for d in done for x in d["latency"]]
    for task in tasks:
        mine = [d for d in done if d["task"] == task]
        outcomes = sorted((o for d in mine for o in d["outcomes"]), key=lambda o: o["seed"])
        wins = [o for o in outcomes if o["success"]]
        report["tasks"][task] = {
            "success_rate": len(wins) / len(outcomes) if outcomes else 0.0,
            "successes": len(wins),
            "episodes": len(outcomes),
            "mean_steps_success": float(np.mean([o["steps"] for o in wins])) if wins else None,
            "max_control_steps": mine[0]["max_control_steps"],
            "retried_episodes": sum(o["retries"] > 0 for o in outcomes),
            "episodes_detail": outcomes,
        }
        print(f"{report['label']} {task}: {len(wins)}/{len(outcomes)} success", flush=True)
    rates = [v["success_rate"] for v in report["tasks"].values()]
    report["mean_success"] = float(np.mean(rates)) if rates else 0.0
    report["latency_ms"] = percentiles(all_latency)
    report["reconnects"] = sum(d["reconnects"] for d in done)
    report["seconds"] = round(time.time() - t0, 1)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    write_json(a.out, report)
    print(f"{report['label']}: mean success {report['mean_success']:.3f} in {report['seconds']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
