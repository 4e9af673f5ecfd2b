"""The closed loop's pictures and summary from a run folder (sim/run.sh's $SIM_OUT):

    python -m sim.quovla_sim.report --out out/sim

writes report.json (every number), report.md (the tables README quotes), success.png (success
per task for the expert, QuoVLA, the no-quotient baseline and the blind control),
success_vs_step.png (QuoVLA's held-out success against training step) and training.png (the
two runs' training and validation losses).
"""

from __future__ import annotations

import argparse
import json
import os
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

VARIANTS = [
    ("expert", "scripted expert"),
    ("quovla", "QuoVLA"),
    ("no-quant", "no quotient (π0.5-style)"),
    ("blind", "QuoVLA, blind (grey images)"),
]


def load(path: Path) -> dict | None:
    return json.loads(path.read_text()) if path.exists() else None


def metrics(run: Path) -> tuple[list[dict], list[dict]]:
    train, val = [], []
    path = run / "metrics.jsonl"
    if path.exists():
        for line in path.read_text().splitlines():
            r = json.loads(line)
            (val if "validation" in r else train).append(r.get("validation", r))
    return train, val


Points = list[tuple[int, dict]]  # (x, eval.json), sorted by x


def success_line(path: Path, series: list[tuple[str, str, Points]], tasks: list[str], xlabel: str, title: str) -> None:
    """Success per task and mean (y) against each series' x, one line style per series
    (name, matplotlib style, points); an unnamed series labels its lines by task alone."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, style, points in series:
        prefix = f"{name}: " if name else ""
        xs = [x for x, _ in points]
        for i, t in enumerate(tasks):
            ax.plot(xs, [r["tasks"][t]["success_rate"] for _, r in points], style, marker="o", color=f"C{i}", label=prefix + t)
        ax.plot(xs, [r["mean_success"] for _, r in points], style, marker="s", color="black", label=prefix + "mean")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (held-out seeds)")
    ax.set_ylim(0, 1.05)
    ax.set_title(title)
    ax.legend(fontsize=8 if len(series) == 1 else 6, ncol=len(series))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".part")
    with tmp.open("w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--demo-runs", type=Path, nargs="*", default=[], help="run folders with fewer demonstrations")
    a = p.parse_args(argv)
    ev = a.out / "eval"
    results = {k: load(ev / f"{k}.json") for k, _ in VARIANTS}
    tasks = next((list(r["tasks"]) for r in results.values() if r), [])
    curve = []
    for f in sorted(ev.glob("curve-step-*.json")):
        r = load(f)
        curve.append((int(re.search(r"step-(\d+)", f.name).group(1)), r))
    if results["quovla"] and results["quovla"].get("checkpoint_step") is not None:
        curve.append((int(results["quovla"]["checkpoint_step"]), results["quovla"]))
    curve.sort(key=lambda c: c[0])
    timings = {}
    tsv = a.out / "timings.tsv"
    if tsv.exists():
        for line in tsv.read_text().splitlines():
            name, secs = line.split("\t")
            timings[name] = timings.get(name, 0.0) + float(secs)
    record = load(a.out / "logs" / "record.json") or {}

    # success.png: one group of bars per task (and the mean), one bar per variant.
    fig, ax = plt.subplots(figsize=(8, 4))
    groups = tasks + ["mean"]
    width = 0.8 / len(VARIANTS)
    for i, (key, name) in enumerate(VARIANTS):
        r = results[key]
        if not r:
            continue
        ys = [r["tasks"][t]["success_rate"] for t in tasks] + [r["mean_success"]]
        xs = np.arange(len(groups)) + (i - (len(VARIANTS) - 1) / 2) * width
        ax.bar(xs, ys, width, label=f"{name}")
    ax.set_xticks(np.arange(len(groups)), groups)
    ax.set_ylim(0, 1.3)
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_ylabel("success rate (held-out seeds)")
    n = next((r["tasks"][t]["episodes"] for r in results.values() if r for t in tasks), 0)
    ax.set_title(f"MetaWorld, {n} episodes per task")
    ax.legend(fontsize=8, loc="upper center", ncol=2)
    fig.tight_layout()
    fig.savefig(a.out / "success.png", dpi=120)
    plt.close(fig)

    # success_vs_step.png
    if curve:
        success_line(a.out / "success_vs_step.png", [("", "-", curve)], tasks, "training step", "QuoVLA: success against training step")

    # training.png
    fig, ax = plt.subplots(figsize=(6, 4))
    losses = {}
    for run, name in [("run-quovla", "QuoVLA"), ("run-no-quant", "no quotient")]:
        train, val = metrics(a.out / run)
        if train:
            ax.plot([r["step"] for r in train], [r["l_q"] for r in train], alpha=0.6, label=f"{name}: flow loss (train)")
        if val:
            ax.plot([r["step"] for r in val], [r["flow_loss"] for r in val], marker="o", label=f"{name}: flow loss (validation)")
            losses[run] = val[-1]
    ax.set_yscale("log")
    ax.set_xlabel("training step")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(a.out / "training.png", dpi=120)
    plt.close(fig)

    # success_vs_demos.png: this run and the --demo-runs, by demonstrations per task, for both
    # objectives.
    by_demos: dict[str, list[tuple[int, dict]]] = {"quovla": [], "no-quant": []}
    for run in [a.out, *a.demo_runs]:
        rec = load(run / "logs" / "record.json")
        for key in by_demos:
            r = load(run / "eval" / f"{key}.json")
            if r and rec:
                by_demos[key].append((rec["episodes_requested"], r))
    for points in by_demos.values():
        points.sort(key=lambda d: d[0])
    several = any(len(points) > 1 for points in by_demos.values())
    if several:
        series = [
            (name, style, by_demos[key])
            for key, style, name in [("quovla", "-", "QuoVLA"), ("no-quant", "--", "no quotient")]
            if len(by_demos[key]) > 1
        ]
        steps = {r.get("checkpoint_step") for _, _, points in series for _, r in points}
        each = f" ({steps.pop()} steps each)" if len(steps) == 1 else ""
        success_line(a.out / "success_vs_demos.png", series, tasks, "expert demonstrations per task", "Success against demonstrations" + each)

    summary = {
        "tasks": tasks,
        "success": {
            k: ({t: r["tasks"][t]["success_rate"] for t in tasks} | {"mean": r["mean_success"]}) if r else None
            for k, r in results.items()
        },
        "episodes_per_task": n,
        "curve": [{"step": s, "mean": r["mean_success"], **{t: r["tasks"][t]["success_rate"] for t in tasks}} for s, r in curve],
        "by_demonstrations": [
            {"policy": key, "demos_per_task": k, "mean": r["mean_success"], **{t: r["tasks"][t]["success_rate"] for t in tasks}}
            for key, points in by_demos.items()
            for k, r in points
        ],
        "latency_ms": results["quovla"]["latency_ms"] if results["quovla"] else None,
        "validation": losses,
        "demonstrations": {t: {"kept": v["kept"], "dropped": v["dropped"], "frames": v["frames"]} for t, v in record.get("tasks", {}).items()},
        "stage_seconds": timings,
        "total_seconds": round(sum(timings.values()), 1),
    }
    write(a.out / "report.json", json.dumps(summary, indent=1) + "\n")

    lines = ["| policy | " + " | ".join(tasks) + " | mean |", "|---" * (len(tasks) + 2) + "|"]
    for key, name in VARIANTS:
        s = summary["success"][key]
        if s:
            lines.append(f"| {name} | " + " | ".join(f"{100 * s[t]:.0f} %" for t in tasks) + f" | {100 * s['mean']:.1f} % |")
    lines += ["", f"{n} held-out episodes per task.", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.0f} |" for k, v in timings.items()]
    lines += [f"| total | {summary['total_seconds']:.0f} |"]
    if curve:
        lines += ["", "| training step | " + " | ".join(tasks) + " | mean |", "|---" * (len(tasks) + 2) + "|"]
        for c in summary["curve"]:
            lines.append(f"| {c['step']} | " + " | ".join(f"{100 * c[t]:.0f} %" for t in tasks) + f" | {100 * c['mean']:.1f} % |")
    if several:
        lines += ["", "| policy | demonstrations per task | " + " | ".join(tasks) + " | mean |", "|---" * (len(tasks) + 3) + "|"]
        for d in summary["by_demonstrations"]:
            lines.append(f"| {d['policy']} | {d['demos_per_task']} | " + " | ".join(f"{100 * d[t]:.0f} %" for t in tasks) + f" | {100 * d['mean']:.1f} % |")
    write(a.out / "report.md", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
