#!/usr/bin/env python3
"""`make bench`, convert part: `quovla convert` against a Python script doing the same job
(bench/py_convert.py) and against the bare codec floor, on the same log in one run.

    bench_convert.py --quovla target/release/quovla --timing-bin target/release/examples/timing \
        --config bench/convert_jpeg.toml --log bench/out/jpeg-600s/jpeg.mcap [--jobs 2] [--py-workers 2]

Every tool runs as its own process under `/usr/bin/time -v` (peak RSS = "Maximum resident set
size"; CPU = user + system), after one read of the log to warm the page cache:

- quovla convert: `quovla convert --config C --output D LOG --overwrite --jobs N --quiet`,
  wall time of the process (also with `--jobs 1` unless --no-jobs1);
- quovla extract only: crates/episodes/examples/timing.rs (`extract_episodes`: read, sync,
  decode/resize/encode; no dataset written), its own timer; RAYON_NUM_THREADS=N;
- codec floor: the same example's `floor` mode: `quovla_episodes::image::codec_floor` over as
  many images per camera as there are frames, read into memory first (decode + resize +
  encode alone, rayon, N threads), its own timer; the two cameras' times added;
- python: bench/py_convert.py (rosbags + Pillow + numpy + pyarrow, one process), its own timer
  (imports excluded); with --py-workers P also `--workers P` (a multiprocessing.Pool for the
  image work).

The check column compares the Python dataset with quovla's: frames per episode, tasks,
state/action/timestamp/index columns equal (`same`), and the mean absolute pixel difference of
the decoded camera frames (the resize filter is the same, Pillow's fixed-point BILINEAR, which
quovla runs through `fast_image_resize`; the JPEG codecs differ: libjpeg-turbo with 4:2:0 chroma
vs zune-jpeg + jpeg-encoder with 4:4:4).
"""

from __future__ import annotations

import argparse
import filecmp
import io
import json
import os
import platform
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from bench import disk_bytes, git_state, timed, warm  # noqa: E402

PY = sys.executable


def frames_of(dataset: Path) -> tuple[int, int]:
    info = json.loads((dataset / "meta/info.json").read_text())
    return info["total_frames"], info["total_episodes"]


def run_quovla(args, jobs: int) -> dict:
    out = args.work / f"quovla-ds-j{jobs}"
    cmd = [args.quovla, "convert", "--config", str(args.config), "--output", str(out), str(args.log),
           "--overwrite", "--jobs", str(jobs), "--quiet"]
    runs = [timed(cmd, False) for _ in range(args.repeat)]
    walls = [r["wall_s"] for r in runs]
    frames, episodes = frames_of(out)
    return {"tool": f"quovla convert --jobs {jobs}", "frames": frames, "episodes": episodes,
            "seconds": statistics.median(walls), "seconds_all": walls,
            "cpu_s": statistics.median(r["cpu_s"] for r in runs), "rss_kib": max(r["rss_kib"] for r in runs),
            "dataset": str(out), "dataset_bytes": disk_bytes(out), "timer": "process wall"}


def same_tree(a: Path, b: Path) -> bool:
    """Every file of two dataset folders byte for byte."""
    fa = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    fb = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    return fa == fb and all(filecmp.cmp(a / f, b / f, shallow=False) for f in fa)


def run_timing(args) -> dict:
    """The timing example, stdout parsed: extract seconds, floor seconds per camera."""
    import tempfile

    with tempfile.NamedTemporaryFile("r", suffix=".time") as tf:
        cmd = ["/usr/bin/time", "-v", "-o", tf.name, args.timing_bin, str(args.config), str(args.log), "floor"]
        proc = subprocess.run(cmd, capture_output=True, text=True,
                              env={**os.environ, "RAYON_NUM_THREADS": str(args.jobs)})
        report = Path(tf.name).read_text()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    text = proc.stdout
    m = re.search(r"extract: (\d+) episodes, (\d+) frames, ([0-9.]+) s(?:, cpu ([0-9.]+) s)?", text)
    floors = re.findall(r"floor (\S+): (\d+)/(\d+) images, ([0-9.]+) s(?:, cpu ([0-9.]+) s)?", text)
    rss = re.search(r"Maximum resident set size \(kbytes\): (\d+)", report)
    if not m or not floors:
        raise RuntimeError(f"unexpected output of the timing example:\n{text}")
    bad = [f for f in floors if f[1] != f[2]]
    if bad:
        raise RuntimeError(f"codec floor: some images failed: {bad}")
    return {"episodes": int(m[1]), "frames": int(m[2]), "extract_s": float(m[3]),
            "extract_cpu_s": float(m[4]) if m[4] else None,
            "floor_s": sum(float(f[3]) for f in floors),
            "floor_cpu_s": sum(float(f[4]) for f in floors) if all(f[4] for f in floors) else None,
            "floor_cameras": {f[0]: {"images": int(f[2]), "seconds": float(f[3])} for f in floors},
            "rss_kib": int(rss[1]) if rss else None, "stdout": text}


def run_python(args, workers: int) -> dict:
    out = args.work / f"python-ds-w{workers}"
    cmd = [PY, str(HERE / "py_convert.py"), "--config", str(args.config), "--output", str(out), str(args.log),
           "--workers", str(workers)]
    r = timed(cmd, True)
    j = r["json"]
    frames, episodes = frames_of(out)
    assert frames == j["frames"], (frames, j)
    name = "python (1 process)" if workers <= 1 else f"python --workers {workers}"
    return {"tool": name, "frames": frames, "episodes": episodes, "seconds": j["seconds"],
            "cpu_s": j["cpu_seconds"], "rss_kib": r["rss_kib"], "process_wall_s": r["wall_s"],
            "dataset": str(out), "dataset_bytes": disk_bytes(out), "timer": "in process, imports excluded"}


def compare(quovla_ds: Path, py_ds: Path) -> dict:
    """Python's dataset against quovla's: same frames and values, pixel difference of images."""
    import numpy as np
    import pyarrow.parquet as pq
    from PIL import Image

    def table(root):
        import pyarrow as pa
        return pa.concat_tables([pq.read_table(f) for f in sorted((root / "data").glob("chunk-*/file-*.parquet"))])

    a, b = table(quovla_ds), table(py_ds)
    out = {"rows_quovla": a.num_rows, "rows_python": b.num_rows}
    if a.num_rows != b.num_rows:
        out["same"] = False
        return out
    cols = ["observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"]
    diff = {}
    for c in cols:
        x = np.asarray(a.column(c).combine_chunks().flatten() if c in cols[:2] else a.column(c))
        y = np.asarray(b.column(c).combine_chunks().flatten() if c in cols[:2] else b.column(c))
        diff[c] = float(np.abs(x.astype(np.float64) - y.astype(np.float64)).max())
    out["max_abs_diff"] = diff
    ta = json.loads((quovla_ds / "meta/info.json").read_text())["total_tasks"]
    tb = json.loads((py_ds / "meta/info.json").read_text())["total_tasks"]
    ea = pq.read_table(quovla_ds / "meta/episodes/chunk-000/file-000.parquet", columns=["length", "tasks"])
    eb = pq.read_table(py_ds / "meta/episodes/chunk-000/file-000.parquet", columns=["length", "tasks"])
    same_eps = ea.column("length").to_pylist() == eb.column("length").to_pylist() and \
        ea.column("tasks").to_pylist() == eb.column("tasks").to_pylist()
    out["same"] = all(v == 0 for v in diff.values()) and ta == tb and same_eps
    cams = [c for c in a.column_names if c.startswith("observation.images.")]
    step = max(1, a.num_rows // 200)
    pix = {}
    for cam in cams:
        d = []
        for i in range(0, a.num_rows, step):
            x = np.asarray(Image.open(io.BytesIO(a.column(cam)[i].as_py()["bytes"])).convert("RGB"), np.float64)
            y = np.asarray(Image.open(io.BytesIO(b.column(cam)[i].as_py()["bytes"])).convert("RGB"), np.float64)
            d.append(np.abs(x - y).mean())
        pix[cam] = round(float(np.mean(d)), 3)
    out["mean_abs_pixel_diff"] = pix
    return out


def fmt_table(rows: list[dict], ref: dict) -> str:
    head = ["tool", "frames", "seconds", "frames/s", "CPU s", "CPU ms/frame", "peak RSS MiB", "quovla÷this",
            "(cpu)", "check"]
    lines = [head]
    for r in rows:
        fps = r["frames"] / r["seconds"]
        cpu = r.get("cpu_s")
        ratio = ref["frames"] / ref["seconds"] / fps
        cratio = (r["cpu_s"] / r["frames"]) / (ref["cpu_s"] / ref["frames"]) if cpu and ref.get("cpu_s") else None
        lines.append([r["tool"], str(r["frames"]), f"{r['seconds']:.2f}", f"{fps:.0f}",
                      f"{cpu:.1f}" if cpu else "-", f"{1e3 * cpu / r['frames']:.2f}" if cpu else "-",
                      f"{r['rss_kib'] / 1024:.0f}" if r.get("rss_kib") else "-", f"{ratio:.2f}",
                      f"{cratio:.2f}" if cratio else "-", r.get("check", "")])
    widths = [max(len(line[i]) for line in lines) for i in range(len(head))]
    out = []
    for k, line in enumerate(lines):
        out.append("  ".join(c.ljust(w) if i in (0, 9) else c.rjust(w) for i, (c, w) in enumerate(zip(line, widths))))
        if k == 0:
            out.append("  ".join("-" * w for w in widths))
    return "\n".join(out)


LEGEND = """\
quovla÷this: the first line's frames/s over this line's (wall); (cpu): this line's CPU per frame over the first
line's. frames/s = dataset frames / seconds; a frame is both cameras' images + state + action.
quovla extract only: read + sync + decode/resize/encode, no dataset written (crates/episodes/examples/timing.rs).
codec floor: decode + resize_with_pad + encode alone for as many images per camera as frames, from memory
(quovla_episodes::image::codec_floor, RAYON_NUM_THREADS={jobs}); its RSS column is the example's whole process
(it holds every camera message of the log in memory for the floor). Their CPU is the process's own
(/proc/self/stat) around the extraction and around the floor's codec calls.
check: --jobs 1 against --jobs 2, every file byte for byte (DESIGN §8: output independent of threads);
the Python dataset against quovla's (same = equal frames, episodes, tasks, state/action/timestamp/index);
px = mean |difference| of decoded pixels (grey levels), from the different JPEG decoders and encoders."""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quovla", required=True)
    ap.add_argument("--timing-bin", help="crates/episodes/examples/timing (floor); omitted: no floor line")
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--log", type=Path, required=True)
    ap.add_argument("--seconds", type=float, help="the log's length (for the output)")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-jobs1", action="store_true", help="no `quovla convert --jobs 1` line")
    ap.add_argument("--py-workers", type=int, default=2, help="also run py_convert.py --workers P (0: no)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of quovla convert (median)")
    ap.add_argument("--work", type=Path, default=HERE / "out" / "convert")
    ap.add_argument("--out", type=Path, default=HERE / "out" / "results-convert.json")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    tic = time.perf_counter()
    load_start = os.getloadavg()
    if load_start[0] > 1.0:
        print(f"note: load average {load_start[0]:.2f} at the start: other work on this machine makes the "
              "timings noisy", file=sys.stderr)
    warm(args.log)

    def say(msg):
        print(f"== {msg}", file=sys.stderr, flush=True)

    rows = []
    say(f"quovla convert --jobs {args.jobs}")
    q = run_quovla(args, args.jobs)
    rows.append(q)
    if not args.no_jobs1 and args.jobs != 1:
        say("quovla convert --jobs 1")
        q1 = run_quovla(args, 1)
        same = same_tree(Path(q["dataset"]), Path(q1["dataset"]))
        q1["check"] = f"{'byte-identical to' if same else 'DIFFERS from'} --jobs {args.jobs}"
        q1["identical_to_first"] = same
        shutil.rmtree(q1["dataset"])  # only the first line's dataset is kept (bench/out stays small)
        rows.append(q1)
    timing = None
    if args.timing_bin:
        say("timing example: extract only, then the codec floor")
        timing = run_timing(args)
        rows.append({"tool": "quovla extract only (no write)", "frames": timing["frames"],
                     "seconds": timing["extract_s"], "cpu_s": timing["extract_cpu_s"], "rss_kib": None,
                     "timer": "in process"})
        rows.append({"tool": f"codec floor ({args.jobs} threads)", "frames": timing["frames"],
                     "seconds": timing["floor_s"], "cpu_s": timing["floor_cpu_s"], "rss_kib": timing["rss_kib"],
                     "cameras": timing["floor_cameras"], "timer": "in process, images in memory"})
    say("python (1 process)")
    py = run_python(args, 1)
    rows.append(py)
    pyw = None
    if args.py_workers > 1:
        say(f"python --workers {args.py_workers}")
        pyw = run_python(args, args.py_workers)
        rows.append(pyw)
    say("comparing the Python datasets with quovla's")
    for r in (py, pyw):
        if r is None:
            continue
        c = compare(Path(q["dataset"]), Path(r["dataset"]))
        r["compare"] = c
        px = ", ".join(f"{k.removeprefix('observation.images.')} {v}" for k, v in c.get("mean_abs_pixel_diff", {}).items())
        r["check"] = ("same" if c["same"] else "DIFFERENT") + (f"; px {px}" if px else "")
    if pyw is not None:
        shutil.rmtree(pyw["dataset"])
    load_end = os.getloadavg()

    goals = []
    ratio = (q["frames"] / q["seconds"]) / (py["frames"] / py["seconds"])
    cpu_ratio = (py["cpu_s"] / py["frames"]) / (q["cpu_s"] / q["frames"])
    goals.append({"target": f"quovla convert --jobs {args.jobs} >= 10x python (1 process), frames/s",
                  "value": round(ratio, 2), "value_cpu": round(cpu_ratio, 2), "met": ratio >= 10})
    if timing:
        over = q["seconds"] / timing["floor_s"]
        goal = {"target": "quovla convert within 1.5x of the codec floor (time / floor time)",
                "value": round(over, 2), "met": over <= 1.5}
        if timing["floor_cpu_s"]:
            goal["value_cpu"] = round(q["cpu_s"] / timing["floor_cpu_s"], 2)
        goals.append(goal)

    print()
    secs = f", {args.seconds:g} s log" if args.seconds else ""
    print(f"convert: {args.log} ({disk_bytes(args.log) / 1e6:.0f} MB{secs}), config {args.config}, "
          f"{q['episodes']} episodes")
    print(fmt_table(rows, q))
    print()
    print(LEGEND.format(jobs=args.jobs))
    print(f"load average (1 min) at start {load_start[0]:.2f}, at end {load_end[0]:.2f}; {os.cpu_count()} CPUs")
    for g in goals:
        extra = f" (by CPU time: {g['value_cpu']})" if "value_cpu" in g else ""
        print(f"{'MET ' if g['met'] else 'MISS'}  {g['target']}: {g['value']}{extra}")
    from importlib.metadata import version

    result = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "loadavg_start": load_start, "loadavg_end": load_end},
        "peers": {p: version(p) for p in ("rosbags", "pillow", "numpy", "pyarrow")},
        "git": git_state(), "log": str(args.log), "log_bytes": disk_bytes(args.log), "log_seconds": args.seconds,
        "config": str(args.config), "jobs": args.jobs, "repeat": args.repeat,
        "rows": [{**r, "frames_per_s": r["frames"] / r["seconds"]} for r in rows],
        "timing_stdout": timing["stdout"] if timing else None, "targets": goals,
        "bench_seconds": round(time.perf_counter() - tic, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"results: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
