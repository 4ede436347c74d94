"""The recommended controller against the goals of the plus issue, from robustness runs.

    python benchmarks/robustness.py --seeds 5 --conditions noise0 --json bench-results/n0.json
    python benchmarks/robustness.py --seeds 5 --tune-seeds 3 --conditions noise1,noise5 \\
        --json bench-results/n15.json
    python benchmarks/plus_goals.py bench-results/n0.json bench-results/n15.json

Reads one or more JSON results of ``benchmarks/robustness.py`` and merges their cells
(a later file's cell replaces an earlier one of the same plant, condition, seed and
controller: runs of some controllers only, e.g. the MPC's, can be added). Prints, per
noise condition, the steady RMSE of every controller (mean over the seeds; ``(n=…)``
where a controller has fewer seeds than the others), then per plant and condition:

- plus / the best tuned peer (the one-step inverses, the MPC, MFAC, PID). Goal: ≤ 0.3
  at 0 % noise, ≤ 0.7 at 1 %;
- plus / the best other law of iddc, the oracle excepted. Goal: ≤ 1 (at 0, 1 and 5 %);
- plus / the paper's law. Goal: ≤ 1.05 everywhere.

With cells of the ``change`` condition (the plant's input effect × 1.2 at half the
horizon, 1 % noise) also their steady RMSE table, plus / paper there, and the steps
each law takes to be back within 2 × its pre-change steady RMSE (worst over the seeds;
``—``: not back on some seed). Goal for plus: ≤ 30 steps.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from robustness_protocol import by_law, merged_cells

CONTROLLERS = ("paper", "plus", "feedforward", "one_step", "one_step+res", "mpc", "mfac",
               "pid", "oracle")  # fmt: skip
PEERS = ("one_step", "one_step+res", "mpc", "mfac", "pid")
OTHERS = ("paper", "feedforward", *PEERS)
#: the goal of plus / the best tuned peer per condition (None: none)
PEER_GOAL = {"noise0": 0.3, "noise1": 0.7, "noise5": None}


def _change(acc: dict, cells: list[dict[str, Any]], plants: list[str]) -> None:
    rec = by_law(cells, "recovery_steps")
    print(
        "\n### change: plus / paper (≤ 1.05), and the steps until the error is back within "
        "2 × its pre-change steady RMSE (worst over seeds; goal for plus ≤ 30)"
    )
    print("| plant | plus / paper | " + " | ".join(c for c in CONTROLLERS if c != "oracle") + " |")
    print("|---" * len(CONTROLLERS) + "|---|")
    for plant in plants:
        if not acc.get(("change", plant, "plus")):
            continue
        ratio = np.mean(acc[("change", plant, "plus")]) / np.mean(acc[("change", plant, "paper")])
        steps = []
        for ctrl in CONTROLLERS[:-1]:
            v = rec.get(("change", plant, ctrl), [])
            steps.append("—" if not v or None in v else str(max(v)))
        print(f"| {plant} | {ratio:.3g} | " + " | ".join(steps) + " |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("results", nargs="+", type=Path)
    args = ap.parse_args(argv)
    cells = merged_cells(args.results)
    acc = by_law(cells)
    plants = list(dict.fromkeys(plant for _, plant, _ in acc))
    conds = [c for c in PEER_GOAL if any(k[0] == c for k in acc)]
    shown = [*conds, *(["change"] if any(k[0] == "change" for k in acc) else [])]
    for cond in shown:
        counts = [len(v) for k, v in acc.items() if k[0] == cond]
        print(f"\n### {cond}: steady RMSE, mean over {max(counts)} seeds")
        print("| plant | " + " | ".join(CONTROLLERS) + " |")
        print("|---" * (len(CONTROLLERS) + 1) + "|")
        for plant in plants:
            row = []
            for ctrl in CONTROLLERS:
                v = acc.get((cond, plant, ctrl), [])
                n = "" if len(v) == max(counts) else f" (n={len(v)})"
                row.append(f"{np.mean(v):.3g}{n}" if v else "—")
            print(f"| {plant} | " + " | ".join(row) + " |")
    if conds:
        print("\n### goals: plus / best tuned peer, plus / best other law, plus / paper")
        print("| condition | plant | plus / best peer (goal) | best peer | plus / best "
              "other (≤ 1) | best other | plus / paper (≤ 1.05) |")  # fmt: skip
        print("|---|---|---|---|---|---|---|")
    for cond in conds:
        for plant in plants:
            m = {c: float(np.mean(acc[(cond, plant, c)])) for c in CONTROLLERS
                 if acc.get((cond, plant, c))}  # fmt: skip
            if "plus" not in m or "paper" not in m:
                continue
            peer = min((c for c in PEERS if c in m), key=m.__getitem__)
            other = min((c for c in OTHERS if c in m), key=m.__getitem__)
            goal = PEER_GOAL[cond]
            print(f"| {cond} | {plant} | {m['plus'] / m[peer]:.3g}"
                  f"{f' (≤ {goal:g})' if goal else ''} | {peer} | {m['plus'] / m[other]:.3g} | "
                  f"{other} | {m['plus'] / m['paper']:.3g} |")  # fmt: skip
    if "change" in shown:
        _change(acc, cells, plants)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
