"""Records MetaWorld's scripted experts as one ROS 2 MCAP log per successful episode.

    python -m quovla_sim.record --out DIR --episodes 100 [--tasks reach-v3,push-v3] [--workers 2]

Seeds count up from --seed-start per task; an expert episode that does not succeed within the
task's step limit is dropped and counted. `DIR/record.json` lists every seed tried, kept or
dropped, so the evaluator can refuse to test on a seed the policy was trained on. Logs already
present are kept (a killed run resumes where it stopped).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

CLOCK_BASE_NS = 1_766_000_000 * 1_000_000_000  # a wall-clock-like start, 2025-12


def log_name(task: str, seed: int) -> str:
    return f"{task}/seed_{seed:06d}.mcap"


def logged_frames(path: Path) -> int:
    """Control ticks in a finished log: its command messages, from the MCAP summary."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        raise ValueError(f"{path}: no MCAP summary (not written by this recorder?)")
    ids = [cid for cid, ch in summary.channels.items() if ch.topic == "/robot/command"]
    return sum(summary.statistics.channel_message_counts.get(cid, 0) for cid in ids)


def record_one(out: Path, task: str, seed: int, cell=None, hold: int = 0) -> dict:
    """Runs the expert on one seed; writes the log only if it succeeded. `hold` more control
    steps are logged after the first success (the expert keeps acting), as an operator holds
    the pose a moment before stopping the recording."""
    from .ros2_log import EpisodeLog
    from .scene import Cell

    path = out / log_name(task, seed)
    if path.exists():
        return {"task": task, "seed": seed, "kept": True, "frames": logged_frames(path), "resumed": True}
    own = cell is None
    cell = cell or Cell(task)
    cell.reset(seed)
    frames = []
    success = False
    extra = 0
    while not cell.out_of_time():
        images = cell.images()
        state = cell.state()
        action = cell.expert_action()
        frames.append((images, state, action))
        success = cell.act(action) or success
        if success:
            if extra >= hold:
                break
            extra += 1
    result = {"task": task, "seed": seed, "kept": success, "frames": len(frames), "env_steps": cell.env_steps}
    if success:
        start = CLOCK_BASE_NS + seed * 1_000_000_000_000
        dt = int(round(cell.control_dt * 1e9))
        meta = {"task": task, "seed": seed, "prompt": cell.prompt, "control_dt_s": cell.control_dt, "hold_steps": hold}
        log = EpisodeLog(path, meta)
        try:
            log.task(cell.prompt, start)
            for i, (images, state, action) in enumerate(frames):
                log.frame(start + i * dt, images, state, action)
            log.commit()
        except BaseException:
            log.discard()
            raise
    if own:
        cell.close()
    return result


def _worker(args: tuple[str, str, list[int], int, int]) -> list[dict]:
    out, task, seeds, want, hold = args
    from .scene import Cell

    cell = Cell(task)
    results = []
    kept = 0
    for seed in seeds:
        if kept >= want:
            break
        r = record_one(Path(out), task, seed, cell, hold)
        kept += r["kept"]
        results.append(r)
    cell.close()
    return results


def main(argv: list[str] | None = None) -> int:
    from .scene import TASKS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--episodes", type=int, default=100, help="successful episodes per task")
    p.add_argument("--tasks", default=",".join(TASKS))
    p.add_argument("--seed-start", type=int, default=0)
    p.add_argument("--workers", type=int, default=max(1, os.cpu_count() or 1))
    p.add_argument("--hold", type=int, default=0, help="control steps logged after the first success")
    a = p.parse_args(argv)
    tasks = [t for t in a.tasks.split(",") if t]
    for t in tasks:
        if t not in TASKS:
            p.error(f"unknown task {t!r}; known: {', '.join(TASKS)}")
    if a.episodes < 1 or a.hold < 0 or a.workers < 1:
        p.error("--episodes and --workers must be at least 1, --hold at least 0")
    for t in tasks:
        have = len(list((a.out / t).glob("*.mcap")))
        if have > a.episodes:
            # convert reads the whole folder: the extra logs would train the policy too.
            p.error(f"{a.out / t} already holds {have} logs, more than --episodes {a.episodes}; use another --out")
    a.out.mkdir(parents=True, exist_ok=True)
    previous = a.out / "record.json"
    if previous.exists() and json.loads(previous.read_text()).get("hold", 0) != a.hold:
        p.error(f"{a.out} holds logs recorded with another --hold; delete it or use another --out")
    # A log still named .part was being written when a run died: it is incomplete, drop it.
    for part in a.out.glob("*/*.mcap.part"):
        part.unlink()
    t0 = time.time()
    # Each job gets its own slice of seeds; a job whose expert fails moves on to its spare seeds.
    jobs = []
    per_task_jobs = max(1, a.workers // len(tasks)) if a.workers >= len(tasks) else 1
    for t in tasks:
        share = [a.episodes // per_task_jobs + (i < a.episodes % per_task_jobs) for i in range(per_task_jobs)]
        start = a.seed_start
        for want in share:
            span = want * 2 + 10
            jobs.append((str(a.out), t, list(range(start, start + span)), want, a.hold))
            start += span
    with mp.get_context("spawn").Pool(min(a.workers, len(jobs))) as pool:
        results = [r for rs in pool.imap_unordered(_worker, jobs) for r in rs]
    summary = {"tasks": {}, "seconds": round(time.time() - t0, 1), "episodes_requested": a.episodes, "hold": a.hold}
    for t in tasks:
        rs = sorted((r for r in results if r["task"] == t), key=lambda r: r["seed"])
        kept = [r["seed"] for r in rs if r["kept"]]
        dropped = [r["seed"] for r in rs if not r["kept"]]
        summary["tasks"][t] = {
            "kept": len(kept),
            "dropped": len(dropped),
            "kept_seeds": kept,
            "dropped_seeds": dropped,
            "frames": sum(r["frames"] or 0 for r in rs if r["kept"]),
        }
        if len(kept) < a.episodes:
            print(f"{t}: only {len(kept)} of {a.episodes} expert episodes succeeded", file=sys.stderr)
    from .files import write_json

    write_json(a.out / "record.json", summary)
    for t, s in summary["tasks"].items():
        print(f"{t}: kept {s['kept']}, dropped {s['dropped']}, {s['frames']} frames")
    print(f"recorded in {summary['seconds']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
