#!/usr/bin/env python3
"""Joins the Rust and PyTorch training-step numbers of bench/run_train_bench.sh into one table
and bench/out/train_bench.json.

  train_bench_report.py --out JSON --rust R1.json [--rust R2.json ...] --torch T1.json [...]
                        [--adamw ADAMW.json] [--check CHECK.json] [--load "1.0 2.0 3.0" ...]

Each --rust file is what `QUOVLA_BENCH_JSON=… cargo bench -p quovla-model --bench model` wrote,
each --torch file what `torch_tiny.py --json` wrote, one per round (rounds alternate Rust and
torch); the table shows the median over rounds of each number, and the spread of the ratio.
"""

from __future__ import annotations

import argparse
import json
import statistics

VARIANTS = [
    "quovla (quotient + raw branch)",
    "quotient, no raw branch",
    "plain pi05 forward (no quotient, no raw branch)",
]


def med(xs):
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if xs else None


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--rust", action="append", default=[])
    ap.add_argument("--torch", action="append", default=[])
    ap.add_argument("--adamw")
    ap.add_argument("--check")
    ap.add_argument("--load", action="append", default=[])
    args = ap.parse_args()
    rust = [json.load(open(p)) for p in args.rust]
    torch_runs = [json.load(open(p)) for p in args.torch]
    adamw = json.load(open(args.adamw)) if args.adamw else {}
    check = json.load(open(args.check)) if args.check else None

    rows = {}
    for v in VARIANTS:
        r = {k: med([run[v][k] for run in rust if v in run]) for k in ("forward_ms", "backward_ms", "step_ms")}
        t = {k: med([run["variants"][v][k] for run in torch_runs if v in run["variants"]])
             for k in ("forward_ms", "backward_ms", "optimizer_ms", "adamw_only_ms", "step_ms", "step_sgd_ms")}
        ad = adamw.get("without quotient" if v.startswith("plain") else "with quotient", {})
        r["optimizer_ms"] = ad.get("optimizer_ms")
        # Rust's bench "backward" is backward + a plain SGD update; its "step" = forward + that.
        # Per-round ratios of like with like: Rust step ÷ torch step with the same SGD update.
        ratios = [rr[v]["step_ms"] / tt["variants"][v]["step_sgd_ms"]
                  for rr, tt in zip(rust, torch_runs) if v in rr and v in tt["variants"]]
        fwd_ratios = [rr[v]["forward_ms"] / tt["variants"][v]["forward_ms"]
                      for rr, tt in zip(rust, torch_runs) if v in rr and v in tt["variants"]]
        r["step_adamw_est_ms"] = (r["forward_ms"] + r["backward_ms"] + r["optimizer_ms"]
                                  if r["optimizer_ms"] is not None else None)
        rows[v] = {
            "rust": r,
            "torch": t,
            "ratio_step_sgd": med(ratios),
            "ratio_step_sgd_per_round": ratios,
            "ratio_forward": med(fwd_ratios),
            "ratio_forward_per_round": fwd_ratios,
            # like with like: Rust backward + SGD against torch step(sgd) − forward
            "ratio_backward": (r["backward_ms"] / (t["step_sgd_ms"] - t["forward_ms"]))
            if t["step_sgd_ms"] and r["backward_ms"] else None,
            "ratio_optimizer": (r["optimizer_ms"] / t["optimizer_ms"])
            if r["optimizer_ms"] and t["optimizer_ms"] else None,
            "ratio_step_adamw": (r["step_adamw_est_ms"] / t["step_ms"]) if r["step_adamw_est_ms"] else None,
        }

    def f(x, w=8, d=1):
        return f"{x:{w}.{d}f}" if x is not None else " " * (w - 1) + "-"

    print()
    print(f"training step, tiny preset, batch 8, CPU — median over {len(rust)} round(s), each the median of its own runs")
    print("ratio = quovla ÷ torch (above 1: quovla slower). Rust 'backward' = backward + SGD update (benches/model.rs);")
    print("Rust optimizer = AdamW::step with clipping (examples/adamw_tiny.rs); torch optimizer = clip_grad_norm_ + AdamW.step.")
    hdr = f"{'variant':<48} {'side':<6} {'forward':>8} {'backward':>9} {'optim':>7} {'step(sgd)':>10} {'step(adamw)':>12}"
    print(hdr)
    print("-" * len(hdr))
    for v in VARIANTS:
        row = rows[v]
        r, t = row["rust"], row["torch"]
        t_bwd_sgd = t["step_sgd_ms"] - t["forward_ms"] if t["step_sgd_ms"] is not None else None
        print(f"{v[:48]:<48} {'quovla':<6} {f(r['forward_ms'])} {f(r['backward_ms'], 9)} {f(r['optimizer_ms'], 7)} "
              f"{f(r['step_ms'], 10)} {f(r['step_adamw_est_ms'], 12)}")
        print(f"{'':<48} {'torch':<6} {f(t['forward_ms'])} {f(t['backward_ms'], 9)} {f(t['optimizer_ms'], 7)} "
              f"{f(t['step_sgd_ms'], 10)} {f(t['step_ms'], 12)}")
        spread = row["ratio_step_sgd_per_round"]
        sp = f" (rounds: {', '.join(f'{x:.2f}' for x in spread)})" if len(spread) > 1 else ""
        print(f"{'':<48} {'ratio':<6} {f(row['ratio_forward'], 8, 2)} {f(r['backward_ms'] / t_bwd_sgd if t_bwd_sgd else None, 9, 2)} "
              f"{f(r['optimizer_ms'] / t['optimizer_ms'] if r['optimizer_ms'] and t['optimizer_ms'] else None, 7, 2)} "
              f"{f(row['ratio_step_sgd'], 10, 2)} {f(row['ratio_step_adamw'], 12, 2)}{sp}")
    print("(Rust step(adamw) = forward + backward/SGD + AdamW, an estimate; torch backward column = backward alone,")
    print(" the backward ratio compares with torch's step(sgd) − forward, i.e. backward + the same SGD update.)")
    if check is not None:
        print()
        verdict = check.get("agree_1e-4")
        print(f"cross-check (same weights and batch): {'AGREE' if verdict else 'DISAGREE'} to 1e-4 relative")
        for k, val in check.get("torch", {}).items():
            rv = check.get("rust", {}).get(k)
            if rv is not None:
                print(f"  {k:<12} rust {rv:.7f}  torch {val:.7f}")
        grads = check.get("grads", {})
        if grads:
            w = max(grads.items(), key=lambda kv: kv[1])
            print(f"  gradients: worst relative L2 difference {w[1]:.1e} ({w[0]})")
    out = {"variants": rows, "rounds": len(rust), "load_average": args.load,
           "torch_version": torch_runs[0].get("torch_version") if torch_runs else None,
           "threads": torch_runs[0].get("threads") if torch_runs else None,
           "rust_runs": rust, "torch_runs": torch_runs, "adamw": adamw, "check": check}
    with open(args.out, "w") as fh:
        json.dump(out, fh, indent=2)
    print(f"\nwritten {args.out}")


if __name__ == "__main__":
    main()
