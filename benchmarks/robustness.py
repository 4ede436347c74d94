"""Robustness experiments (issue: beyond the paper): one table per condition.

    python benchmarks/robustness.py --seeds 5 --json bench-results/robustness.json
    python benchmarks/robustness.py --plants ring4_siso,coupled_mimo --conditions noise1,change
    python benchmarks/robustness.py --seeds 2 --controllers one_step,one_step+res,mpc

Conditions and controllers: see `benchmarks/robustness_protocol.py`. Prints, per condition, the
mean steady RMSE over seeds of every controller on every plant, and the issue's goal
check at 1 % noise (plus / min(MFAC, one-step), plus / oracle, paper / feed-forward).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from robustness_protocol import CONDITIONS, ROBUST_CONTROLLERS, goal_check, robustness


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--plants", default=None, help="comma-separated suite plants (default all)")
    ap.add_argument("--conditions", default=None, help=f"subset of {list(CONDITIONS)}")
    ap.add_argument("--controllers", default=None,
                    help=f"comma-separated subset of {list(ROBUST_CONTROLLERS)}")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--tune-seeds", type=int, default=1,
                    help="noise seeds each tuning trial is scored on (every peer alike)")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--epochs", type=int, default=200)
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    res = robustness(
        plants=args.plants.split(",") if args.plants else None,
        conditions=args.conditions.split(",") if args.conditions else None,
        controllers=args.controllers.split(",") if args.controllers else None,
        tune_seeds=args.tune_seeds,
        seeds=args.seeds, steps=args.steps, epochs=args.epochs,
        log=lambda m: print(m, file=sys.stderr, flush=True),
    )  # fmt: skip
    shown = res["config"]["controllers"]
    for cond, table in res["tables"].items():
        print(f"\n## {cond}: steady RMSE, mean over {args.seeds} seeds")
        print("| plant | " + " | ".join(shown) + " |")
        print("|---" * (len(shown) + 1) + "|")
        for plant, row in table.items():
            print(f"| {plant} | " + " | ".join(f"{row[c]:.3g}" for c in shown) + " |")
    goal = goal_check(res["tables"])
    if goal:
        print("\n## goal check at 1 % noise (ratios; goal: ≤ 0.2, ≤ 2, ≤ 1)")
        print("| plant | plus / min(MFAC, one-step) | plus / oracle | paper / feed-forward |")
        print("|---|---|---|---|")
        for plant, g in goal.items():
            print(f"| {plant} | {g['plus_vs_best_baseline']:.3g} | {g['plus_vs_oracle']:.3g} | "
                  f"{g['paper_vs_feedforward']:.3g} |")  # fmt: skip
    res["goal"] = goal
    rec = [c for c in res["cells"] if "recovery_steps" in c]
    if rec:
        print("\n## change: steps until the error is back within 2 × its pre-change steady "
              "RMSE (10-step RMS; worst over seeds, — = never)")
        print("| plant | " + " | ".join(shown) + " |")
        print("|---" * (len(shown) + 1) + "|")
        for plant in dict.fromkeys(c["plant"] for c in rec):
            row = []
            for ctrl in shown:
                vals = [c["recovery_steps"] for c in rec
                        if c["plant"] == plant and c["controller"] == ctrl]  # fmt: skip
                row.append("—" if not vals or None in vals else str(max(vals)))
            print(f"| {plant} | " + " | ".join(row) + " |")
    res["seconds"] = time.perf_counter() - t0
    if args.json:
        from iddc._io import atomic_write_text

        atomic_write_text(args.json, json.dumps(res, indent=2))
    print(f"\n({res['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
