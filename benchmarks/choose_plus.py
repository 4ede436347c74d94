"""Which IDDOTTC combination is ``plus``: candidates on every suite plant and noise level.

    python benchmarks/choose_plus.py --seeds 2 --json bench-results/choose_plus.json

The protocol: every suite plant (``scalable_ring`` at N = 20) × measurement noise
{0, 1, 5 %} of the reference's range, and a plant change at 1 % noise (the input
effect × 1.2 at half the horizon, :func:`iddc.testing.changed_plant`) ×
``--seeds`` seeds (each seed: its own
excitation record of 3,000 samples, fit and noise), 300 steps of the plant's default
reference, steady RMSE of the true outputs. Every candidate runs on the same data,
model and noise. Printed: the mean steady RMSE per plant and noise level, and per
candidate the worst ratio to the best candidate over all cells (the criterion: the
candidate whose worst ratio is smallest is ``plus``).

The MFAC book's Examples 4.1 and 4.2 are cells of the protocol too (noise-free,
time-varying, each on a first-order and a NARX model):
``benchmarks/literature.py --plus-candidates NAMES --json PATH`` runs them, and
``--merge RESULTS... --literature PATH...`` prints the table and the criterion over
every cell without running anything.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

CANDIDATES: dict[str, dict[str, Any]] = {
    "paper": {"feedback": "predicted"},
    "residual_0.8": {"feedback": "measured", "compensation": "residual", "residual_filter": 0.8},
    "kalman_measured": {"feedback": "measured", "compensation": "kalman"},
    "kalman_predicted": {"feedback": "predicted", "compensation": "kalman"},
    "kalman_measured_m25": {"feedback": "measured", "compensation": "kalman", "memory": 25.0},
    "kalman_measured_m100": {"feedback": "measured", "compensation": "kalman", "memory": 100.0},
    "kalman_measured_rls": {"feedback": "measured", "compensation": "kalman", "adaptation": "rls"},
    "trend_measured": {"feedback": "measured", "compensation": "trend"},
    "trend_measured_b3": {"feedback": "measured", "compensation": "trend", "beta": 3.0},
    "trend_measured_b10": {"feedback": "measured", "compensation": "trend", "beta": 10.0},
    "trend_measured_m25": {"feedback": "measured", "compensation": "trend", "memory": 25.0},
    "trend_measured_b2": {"feedback": "measured", "compensation": "trend", "beta": 2.0},
    "trend_measured_m25_b3": {"feedback": "measured", "compensation": "trend", "memory": 25.0,
                              "beta": 3.0},
    # noise-weighted feedback (IDDOTTC noise_weight = κ), on the preset above
    **{f"trend_measured_m25_b3_w{k:g}": {"feedback": "measured", "compensation": "trend",
                                         "memory": 25.0, "beta": 3.0, "noise_weight": k}
       for k in (4.0, 8.0, 16.0)},
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plants", default=None)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--noise", default="0,0.01,0.05,change")
    ap.add_argument("--candidates", default=None, help=f"subset of {list(CANDIDATES)}")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--merge", type=Path, nargs="+", default=None,
                    help="no run: the table of these result files' cells (a run split "
                         "by plants or candidates; every cell depends only on its plant, "
                         "noise, seed and candidate)")  # fmt: skip
    ap.add_argument("--literature", type=Path, nargs="+", default=None,
                    help="with --merge: also these results of benchmarks/literature.py "
                         "--plus-candidates (the MFAC book's plants, a cell per model)")
    args = ap.parse_args(argv)
    if args.merge:
        merged: dict[tuple[str, str, int], dict[str, Any]] = {}
        for path in args.merge:
            for cell in json.loads(path.read_text())["cells"]:
                merged.setdefault((cell["plant"], cell["noise"], cell["seed"]), {}).update(cell)
        for path in args.literature or []:  # noise-free; the model's lags name the cell
            for c in json.loads(path.read_text())["cells"]:
                key = (c["plant"], f"0, lags {tuple(c['model'])}", c["seed"])
                row = merged.setdefault(key, {"plant": key[0], "noise": key[1], "seed": key[2]})
                row[c["controller"]] = c.get("steady_rmse", float("inf"))
        cells = list(merged.values())
        keys = ("plant", "noise", "seed")
        labels = [k for k in CANDIDATES if all(k in c for c in cells)]
        _report([{k: c[k] for k in (*keys, *labels)} for c in cells], labels)
        return 0

    import jax

    import iddc
    from iddc import benchmarks
    from iddc.testing import changed_plant

    plants = args.plants.split(",") if args.plants else benchmarks.names()
    noises = args.noise.split(",")
    chosen = args.candidates.split(",") if args.candidates else list(CANDIDATES)
    bad = [c for c in chosen if c not in CANDIDATES]
    if bad:
        ap.error(f"unknown candidates {bad}; valid: {list(CANDIDATES)}")
    cells: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for name in plants:
        opts = {"n_agents": 20} if name == "scalable_ring" else {}
        ref = benchmarks.default_reference(name, args.steps, **opts)
        span = float(np.ptp(ref))
        c = benchmarks.info(name).c
        for cond in noises:
            noise = 0.01 if cond == "change" else float(cond)
            plant = benchmarks.make(name, noise_std=noise * span, **opts)
            change = (args.steps // 2, changed_plant(plant, 1.2)) if cond == "change" else None
            for seed in range(args.seeds):
                model = iddc.fit(iddc.excite(plant, 3000, seed=seed), seed=seed, quiet=True)
                row = {}
                for label in chosen:
                    kw = CANDIDATES[label]
                    ctrl = iddc.IDDOTTC(model, c=c, **kw)
                    traj = iddc.simulate(plant, ctrl, ref, args.steps, seed=seed,
                                         plant_change=change)  # fmt: skip
                    row[label] = traj.metrics()["overall"]["steady_rmse"]
                cells.append({"plant": name, "noise": cond, "seed": seed, **row})
                print(f"{name:14s} {cond:6s} seed {seed}: "
                      + ", ".join(f"{k} {v:.3g}" for k, v in row.items()),
                      file=sys.stderr, flush=True)  # fmt: skip
        jax.clear_caches()  # a new plant's programs are new: drop the old (memory maps)
    worst = _report(cells, chosen)
    print(f"({time.perf_counter() - t0:.0f} s)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"cells": cells, "worst_ratio": worst,
                                         "seeds": args.seeds, "steps": args.steps}, indent=1))
    return 0


def _report(cells: list[dict[str, Any]], chosen: list[str]) -> dict[str, float]:
    """Print the mean table and each candidate's worst ratio; return the ratios."""
    table: dict[tuple[str, str], dict[str, Any]] = {}
    for cell in cells:
        key = (cell["plant"], cell["noise"])
        for label in chosen:
            table.setdefault(key, {}).setdefault(label, []).append(cell[label])
    mean = {k: {lab: float(np.mean(v)) for lab, v in row.items()} for k, row in table.items()}
    print("| plant | noise | " + " | ".join(chosen) + " |")
    print("|---|---" + "|---" * len(chosen) + "|")
    for (name, noise), row in mean.items():
        best = min(row.values())
        print(f"| {name} | {noise} | " + " | ".join(
            f"**{v:.3g}**" if v == best else f"{v:.3g}" for v in row.values()) + " |")  # fmt: skip
    worst = {lab: max(row[lab] / min(row.values()) for row in mean.values()) for lab in chosen}
    print("\nworst ratio to the best candidate over all cells: "
          + ", ".join(f"{k} {v:.2f}" for k, v in sorted(worst.items(), key=lambda kv: kv[1])))
    return worst


if __name__ == "__main__":
    raise SystemExit(main())
