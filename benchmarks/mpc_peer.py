"""The MPC peer against the one-step inverse: the MPC issue's goal check.

    python benchmarks/robustness.py --seeds 2 --conditions noise0,noise1,noise5,change \\
        --json bench-results/robustness.json
    python benchmarks/mpc_peer.py bench-results/robustness.json [more.json ...]

Reads one or more JSON results of ``benchmarks/robustness.py`` (several when the
plants were run in separate processes, or when some controllers were run again with
``--controllers``), merges their cells (a later file's cell replaces an earlier one of
the same plant, condition, seed and controller) and prints, per condition,
the steady RMSE table of every controller (mean over seeds), then the goal check:
per plant and condition the ratio of the tuned MPC to the one-step inverse without
and with (tuned) residual compensation, and the horizons and bias estimators the
tuning chose (one per seed; ``none``: no disturbance model). Goal: at 0 % noise ≤ 1
(no worse); at 1 % and 5 % < 1 (better).
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np
from robustness_protocol import by_law, merged_cells


def _estimator(options: dict) -> str:
    """The bias estimate an MPC cell ran with: ``kalman``, ``residual`` or ``none``."""
    if options.get("disturbance", True) is False:
        return "none"
    return str(options.get("estimator", "kalman"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("results", nargs="+", type=Path)
    args = ap.parse_args(argv)
    cells = merged_cells(args.results)
    controllers = list(dict.fromkeys(c["controller"] for c in cells))
    acc = by_law(cells)
    conds = list(dict.fromkeys(c["condition"] for c in cells))
    plants = list(dict.fromkeys(c["plant"] for c in cells))
    seeds = len({c["seed"] for c in cells})
    mean = {k: float(np.mean(v)) for k, v in acc.items()}
    for cond in conds:
        print(f"\n## {cond}: steady RMSE, mean over {seeds} seeds")
        print("| plant | " + " | ".join(controllers) + " |")
        print("|---" * (len(controllers) + 1) + "|")
        for plant in plants:
            row = [mean.get((cond, plant, c), float("nan")) for c in controllers]
            print(f"| {plant} | " + " | ".join(f"{v:.3g}" for v in row) + " |")
    print(
        "\n## MPC goal check: tuned MPC / one-step inverse (plain, tuned residual "
        "compensation); goal ≤ 1 at noise0, < 1 at noise1 and noise5"
    )
    print("| condition | plant | mpc / one_step | mpc / one_step+res | chosen (H, estimator) |")
    print("|---|---|---|---|---|")
    for cond in conds:
        for plant in plants:
            m = mean.get((cond, plant, "mpc"))
            if m is None:
                continue
            hs = Counter((c["options"].get("horizon"), _estimator(c["options"]))
                         for c in cells if c["condition"] == cond and c["plant"] == plant
                         and c["controller"] == "mpc")  # fmt: skip
            print(f"| {cond} | {plant} | {m / mean[(cond, plant, 'one_step')]:.3g} | "
                  f"{m / mean[(cond, plant, 'one_step+res')]:.3g} | "
                  + ", ".join(f"H={h} {e}: {n}" for (h, e), n in sorted(hs.items()))
                  + " |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
