#!/usr/bin/env python3
"""Runs the ingest benchmark (called by bench/run.sh, which generates the logs and builds first).

    bench.py --bench-bin PATH --quovla PATH --log KIND:FORMAT:PATH ... [--out bench/out/results.json]

For every log it runs, each as its own process under `/usr/bin/time -v` (peak RSS = "Maximum
resident set size"), after reading the log once so that every tool starts from a warm page cache:

  quovla decode     bench binary `decode`: open + messages() + Decoder::decode + walk every field
  quovla read       bench binary `read`: open + messages(), no decode
  quovla inspect    `quovla inspect PATH` (reads every message without decoding; wall time of the process)
  quovla cat --json `quovla cat PATH --json > /dev/null` (decode + JSON formatting; wall time)
  python rosbags    bench/py_read.py rosbags (AnyReader + deserialize + the same walk)
  python mcap       bench/py_read.py mcap (make_reader + mcap_ros2 DecoderFactory + the same walk), MCAP only
  bare zstd         bench binary `bare-zstd`: the MCAP's chunk records, zstd-decompressed only (zstd MCAP only)

The bench binary and the Python script time themselves (open to last message, without process
start, Rust nothing to import, Python imports excluded); the CLI lines are wall time of the
whole process. `--repeat` runs of quovla decode / read and bare zstd are made, each repeating
whole passes for at least `--min-seconds`; the median time per pass is reported. Python runs
once; with `--py-max-messages N` (or `--py-max-seconds`) it stops after that many messages and
its rate is that of the prefix it read (flagged `prefix`), and its checksum is compared with
quovla's over exactly the same first N messages.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
PY = sys.executable


def disk_bytes(path: Path) -> int:
    if path.is_dir():
        return sum(disk_bytes(p) for p in path.iterdir())
    return path.stat().st_size


def warm(path: Path) -> None:
    for p in ([path] if path.is_file() else sorted(path.rglob("*"))):
        if p.is_file():
            with open(p, "rb") as f:
                while f.read(16 << 20):
                    pass


def timed(cmd: list[str], stdout_json: bool, env: dict | None = None) -> dict:
    """Runs cmd under /usr/bin/time -v; returns wall seconds, peak RSS and the JSON it printed."""
    with tempfile.NamedTemporaryFile("r", suffix=".time") as tf:
        full = ["/usr/bin/time", "-v", "-o", tf.name, *cmd]
        tic = time.perf_counter()
        proc = subprocess.run(full, stdout=subprocess.PIPE if stdout_json else subprocess.DEVNULL,
                              stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})})
        wall = time.perf_counter() - tic
        report = Path(tf.name).read_text()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", report)
    f = re.search(r"Minor \(reclaiming a frame\) page faults: (\d+)", report)
    u = re.search(r"User time \(seconds\): ([0-9.]+)", report)
    k = re.search(r"System time \(seconds\): ([0-9.]+)", report)
    out = {"wall_s": wall, "rss_kib": int(m.group(1)) if m else None, "minor_faults": int(f.group(1)) if f else None,
           "cpu_s": float(u.group(1)) + float(k.group(1)) if u and k else None}
    if stdout_json:
        out["json"] = json.loads(proc.stdout.strip().splitlines()[-1])
    return out


# glibc malloc settings that stop it from returning freed memory to the kernel (no mmap for
# blocks under 32 MiB, no trimming of the heap top): a diagnostic, to show how much of a run is
# spent faulting in fresh pages for buffers that are allocated and freed again for every chunk.
GLIBC_NO_RETURN = "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=4294967296"


def run_bench_bin(bench_bin: str, mode: str, path: Path, repeat: int, min_seconds: float,
                  check_at: int | None = None, env: dict | None = None) -> dict:
    cmd = [bench_bin, mode, str(path), "--min-seconds", str(min_seconds)]
    if check_at:
        cmd += ["--check-at", str(check_at)]
    runs = [timed(cmd, True, env) for _ in range(repeat)]
    secs = [r["json"]["seconds"] for r in runs]
    res = dict(runs[0]["json"])
    res["seconds"] = statistics.median(secs)
    res["seconds_all"] = secs
    res["cpu_seconds"] = statistics.median(r["json"]["cpu_seconds"] for r in runs)
    res["rss_kib"] = max(r["rss_kib"] for r in runs)
    # faults of one pass (the first run's, divided by its passes)
    res["minor_faults"] = runs[0]["minor_faults"] // max(1, runs[0]["json"].get("passes", 1))
    return res


def row(kind, fmt, path, tool, res, total_messages, extra=None) -> dict:
    size = disk_bytes(path)
    msgs = res.get("messages") or 0
    seconds = res["seconds"]
    prefix = bool(res.get("prefix"))
    # A prefix read covers that fraction of the (time-uniform) log.
    frac = msgs / total_messages if prefix and total_messages else 1.0
    cpu = res.get("cpu_seconds")
    r = {"workload": kind, "format": fmt, "path": str(path), "bytes": size, "tool": tool, "messages": msgs,
         "seconds": round(seconds, 4), "mb_per_s": size * frac / seconds / 1e6,
         "cpu_seconds": cpu, "mb_per_cpu_s": size * frac / cpu / 1e6 if cpu else None,
         "msgs_per_s": msgs / seconds if msgs else None, "peak_rss_mib": res["rss_kib"] / 1024,
         "minor_faults": res.get("minor_faults"), "passes": res.get("passes", 1), "prefix": prefix}
    if extra:
        r.update(extra)
    return r


def bench_log(args, kind: str, fmt: str, path: Path) -> list[dict]:
    rows = []
    warm(path)
    say = lambda s: print(f"  {s}", file=sys.stderr, flush=True)  # noqa: E731
    say(f"{kind} {fmt} {path} ({disk_bytes(path) / 1e6:.0f} MB)")
    dec = run_bench_bin(args.bench_bin, "decode", path, args.repeat, args.min_seconds, args.py_max_messages)
    total = dec["messages"]
    say(f"quovla decode {dec['seconds']:.3f} s per pass ({dec['seconds_all']}, {dec['passes']} passes)")
    rows.append(row(kind, fmt, path, "quovla decode", dec, total,
                    {"check": dec["sum"] + dec["len"], "check_prefix": dec.get("check_at"),
                     "check_prefix_messages": dec.get("check_at_messages"),
                     "payload_bytes": dec["payload_bytes"], "seconds_all": dec["seconds_all"]}))
    rd = run_bench_bin(args.bench_bin, "read", path, args.repeat, args.min_seconds)
    say(f"quovla read {rd['seconds']:.3f} s")
    rows.append(row(kind, fmt, path, "quovla read (no decode)", rd, total, {"seconds_all": rd["seconds_all"]}))
    ins = timed([args.quovla, "inspect", str(path)], False)
    say(f"quovla inspect {ins['wall_s']:.3f} s")
    rows.append(row(kind, fmt, path, "quovla inspect", {"seconds": ins["wall_s"], "messages": total,
                                                       "cpu_seconds": ins["cpu_s"],
                                                       "rss_kib": ins["rss_kib"],
                                                       "minor_faults": ins["minor_faults"]}, total))
    if not args.skip_cat:
        cat = timed([args.quovla, "cat", str(path), "--json"], False)
        say(f"quovla cat --json {cat['wall_s']:.3f} s")
        rows.append(row(kind, fmt, path, "quovla cat --json", {"seconds": cat["wall_s"], "messages": total,
                                                              "cpu_seconds": cat["cpu_s"],
                                                              "rss_kib": cat["rss_kib"],
                                                              "minor_faults": cat["minor_faults"]}, total))
    peers = ["rosbags"]
    mcap_file = None
    if fmt == "mcap":
        mcap_file = path
    elif fmt == "ros2-mcap":
        mcap_file = next(iter(sorted(path.glob("*.mcap"))), None)
    if mcap_file is not None:
        peers.append("mcap")
    for peer in peers:
        target = mcap_file if peer == "mcap" else path
        cmd = [PY, str(HERE / "py_read.py"), peer, str(target)]
        if args.py_max_seconds:
            cmd += ["--max-seconds", str(args.py_max_seconds)]
        if args.py_max_messages:
            cmd += ["--max-messages", str(args.py_max_messages)]
        r = timed(cmd, True)
        res = dict(r["json"], rss_kib=r["rss_kib"], minor_faults=r["minor_faults"])
        say(f"python {peer} {res['seconds']:.3f} s, {res['messages']} msgs{' (prefix)' if res['prefix'] else ''}")
        extra = {"check": res["sum"], "payload_bytes": res["payload_bytes"]}
        rows.append(row(kind, fmt, path, f"python {peer}" + (" (.mcap file)" if target != path else ""), res,
                        total, extra))
    if fmt == "mcap" and args.bare_zstd.get(str(path)):
        bz = run_bench_bin(args.bench_bin, "bare-zstd", path, args.repeat, args.min_seconds)
        say(f"bare zstd {bz['seconds']:.3f} s")
        rows.append(row(kind, fmt, path, "bare zstd (chunks only)", bz, total,
                        {"decompressed_bytes": bz["decompressed_bytes"], "seconds_all": bz["seconds_all"]}))
        tuned = run_bench_bin(args.bench_bin, "decode", path, args.repeat, args.min_seconds,
                              env={"GLIBC_TUNABLES": GLIBC_NO_RETURN})
        say(f"quovla decode, glibc keeps freed memory {tuned['seconds']:.3f} s")
        rows.append(row(kind, fmt, path, "diag: quovla decode, malloc keeps memory", tuned, total,
                        {"env": {"GLIBC_TUNABLES": GLIBC_NO_RETURN}, "seconds_all": tuned["seconds_all"]}))
    return rows


def fmt_table(rows: list[dict]) -> str:
    head = ["workload", "format", "size MB", "tool", "messages", "s", "cpu s", "MB/s", "msgs/s", "peak RSS MiB",
            "minor faults", "quovla÷this", "(cpu)", "check"]
    lines = []
    by_file: dict[str, dict] = {}
    for r in rows:
        if r["tool"] == "quovla decode":
            by_file[r["path"]] = r
    table = []
    for r in rows:
        q = by_file.get(r["path"])
        ratio = ratio_cpu = ""
        if q and r is not q and not r["tool"].startswith(("quovla ", "diag:")):
            ratio = f"{q['mb_per_s'] / r['mb_per_s']:.2f}×"
            if q.get("mb_per_cpu_s") and r.get("mb_per_cpu_s"):
                ratio_cpu = f"{q['mb_per_cpu_s'] / r['mb_per_cpu_s']:.2f}×"
        check = ""
        if "check" in r and q and r is not q:
            want = q["check"]
            if r["prefix"]:
                want = q.get("check_prefix") if r["messages"] == q.get("check_prefix_messages") else None
            if want is None:
                check = "n/a"
            else:
                ok = abs(r["check"] - want) <= 1e-9 * max(1.0, abs(want))
                check = "same" if ok else "DIFFERS"
        table.append([r["workload"], r["format"], f"{r['bytes'] / 1e6:.0f}", r["tool"] + (" [prefix]" if r["prefix"] else ""),
                      f"{r['messages']}" if r["messages"] else "-", f"{r['seconds']:.3f}",
                      f"{r['cpu_seconds']:.2f}" if r.get("cpu_seconds") is not None else "-", f"{r['mb_per_s']:.1f}",
                      f"{r['msgs_per_s']:,.0f}" if r["msgs_per_s"] else "-", f"{r['peak_rss_mib']:.0f}",
                      f"{r['minor_faults']:,}" if r.get("minor_faults") is not None else "-", ratio, ratio_cpu,
                      check])
    widths = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(head)]
    right = {2, 4, 5, 6, 7, 8, 9, 10, 11, 12}
    def line(cells):
        return "  ".join(c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    lines.append(line(head))
    lines.append("  ".join("-" * w for w in widths))
    prev = None
    for t in table:
        if prev is not None and (t[0], t[1]) != prev:
            lines.append("")
        prev = (t[0], t[1])
        lines.append(line(t))
    return "\n".join(lines)


LEGEND = """\
s: wall seconds per pass (quovla decode/read, bare zstd: median of the runs, each repeating whole passes
  for at least --min-seconds). cpu s: CPU seconds (user + system, all threads) of the same work.
quovla÷this: quovla decode's MB/s (file bytes per second) divided by this row's; (cpu): the same by CPU
  time, which is steadier than wall time on a shared machine.
[prefix]: the reader stopped after the first messages (log-time order); its MB/s is the file's bytes
  scaled by the fraction of messages it read.
check: quovla's walk sum (numbers + string and byte-array lengths) equals the peer's over the same
  messages ('same'): both sides touched the same values.
minor faults: page faults of one pass (fresh memory the kernel had to zero and map).
diag: the quovla decode binary with GLIBC_TUNABLES={env}
  (glibc keeps freed buffers instead of unmapping / trimming them): the cost of per-chunk fresh memory."""


def targets(rows: list[dict]) -> list[dict]:
    out = []
    files = {}
    for r in rows:
        files.setdefault(r["path"], {})[r["tool"]] = r
    for path, tools in files.items():
        q = tools.get("quovla decode")
        if not q:
            continue
        if q["workload"] == "joint1k" and "python rosbags" in tools:
            p = tools["python rosbags"]
            ratio = q["msgs_per_s"] / p["msgs_per_s"]
            g = {"target": f"joint1k {q['format']}: quovla decode ≥ 20× python rosbags (msgs/s)",
                 "value": round(ratio, 2), "goal": 20.0, "met": ratio >= 20.0}
            if q.get("mb_per_cpu_s") and p.get("mb_per_cpu_s"):
                g["value_cpu"] = round(q["mb_per_cpu_s"] / p["mb_per_cpu_s"], 2)
            out.append(g)
        bz = tools.get("bare zstd (chunks only)")
        if q["workload"] == "images" and bz:
            ratio = q["mb_per_s"] / bz["mb_per_s"]
            goal = {"target": f"images {q['format']}: quovla decode ≥ 70 % of bare zstd of the same chunks",
                    "value": round(ratio, 3), "goal": 0.70, "met": ratio >= 0.70}
            if q.get("mb_per_cpu_s") and bz.get("mb_per_cpu_s"):
                goal["value_cpu"] = round(q["mb_per_cpu_s"] / bz["mb_per_cpu_s"], 3)
            diag = tools.get("diag: quovla decode, malloc keeps memory")
            if diag:
                goal["diag_value_malloc_keeps_memory"] = round(diag["mb_per_s"] / bz["mb_per_s"], 3)
            out.append(goal)
    return out


def git_state() -> dict:
    def git(*a):
        r = subprocess.run(["git", *a], cwd=HERE.parent, capture_output=True, text=True)
        return r.stdout.strip() if r.returncode == 0 else None
    dirty = git("status", "--porcelain", "--", "crates")
    return {"commit": git("rev-parse", "HEAD"), "crates_dirty": bool(dirty), "crates_status": dirty}


def peer_versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("rosbags", "mcap", "mcap-ros2-support", "numpy"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bench-bin", required=True)
    ap.add_argument("--quovla", required=True)
    ap.add_argument("--log", action="append", required=True, help="KIND:FORMAT:PATH[:bare-zstd]")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--py-max-seconds", type=float, default=0.0)
    ap.add_argument("--py-max-messages", type=int, default=0)
    ap.add_argument("--min-seconds", type=float, default=1.0)
    ap.add_argument("--skip-cat", action="store_true")
    ap.add_argument("--out", type=Path, default=HERE / "out" / "results.json")
    args = ap.parse_args()
    args.bare_zstd = {}
    logs = []
    for spec in args.log:
        parts = spec.split(":")
        kind, fmt, path = parts[0], parts[1], Path(parts[2])
        args.bare_zstd[str(path)] = "bare-zstd" in parts[3:]
        logs.append((kind, fmt, path))
    tic = time.perf_counter()
    load_start = os.getloadavg()
    if load_start[0] > 1.0:
        print(f"note: load average {load_start[0]:.2f} at the start: other work on this machine makes the "
              "timings noisy", file=sys.stderr)
    rows = []
    for kind, fmt, path in logs:
        rows.extend(bench_log(args, kind, fmt, path))
    goals = targets(rows)
    table = fmt_table(rows)
    print()
    print(table)
    print()
    print(LEGEND.format(env=GLIBC_NO_RETURN))
    load_end = os.getloadavg()
    print(f"load average (1 min) at start {load_start[0]:.2f}, at end {load_end[0]:.2f}; {os.cpu_count()} CPUs")
    for g in goals:
        extra = f" (by CPU time: {g['value_cpu']})" if "value_cpu" in g else ""
        if "diag_value_malloc_keeps_memory" in g:
            extra = f" (diag, malloc keeping freed memory: {g['diag_value_malloc_keeps_memory']})"
        print(f"{'MET ' if g['met'] else 'MISS'}  {g['target']}: {g['value']}{extra}")
    result = {
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "loadavg_start": load_start, "loadavg_end": load_end},
        "peers": peer_versions(),
        "git": git_state(),
        "repeat": args.repeat, "min_seconds": args.min_seconds, "py_max_seconds": args.py_max_seconds,
        "py_max_messages": args.py_max_messages, "rows": rows, "targets": goals,
        "bench_seconds": round(time.perf_counter() - tic, 1),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"results: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
