"""The MPC's two solvers side by side: Gauss–Newton against the real-time iteration.

    python benchmarks/mpc_solvers.py --plants ring4_siso,coupled_mimo,mfac_net_siso,formation

For each plant and noise level (0, 1, 5 % of the reference's range): one model
(3,000 excitation samples, 200 epochs, seed 0), then the steady RMSE of the MPC with
its defaults (H = 10) under ``solver="gauss-newton"`` (5 iterations) and
``solver="rti"`` with 5, 2 (its default) and 1 QP iterations, seed 0.
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv: list[str] | None = None) -> int:
    import jax

    import iddc
    from iddc import benchmarks, simulate

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--plants", default="ring4_siso,coupled_mimo,mfac_net_siso,formation")
    ap.add_argument("--steps", type=int, default=300)
    args = ap.parse_args(argv)
    variants = {
        "gauss-newton": {}, "rti, 5 it.": {"solver": "rti", "iterations": 5},
        "rti, 2 it.": {"solver": "rti"}, "rti, 1 it.": {"solver": "rti", "iterations": 1},
    }  # fmt: skip
    print("| plant | noise | " + " | ".join(variants) + " |")
    print("|---" * (len(variants) + 2) + "|")
    for name in args.plants.split(","):
        opts = {"n_agents": 20} if name == "scalable_ring" else {}
        ref = benchmarks.default_reference(name, args.steps, **opts)
        for noise in (0.0, 0.01, 0.05):
            plant = benchmarks.make(name, noise_std=noise * float(np.ptp(ref)), **opts)
            model = iddc.fit(iddc.excite(plant, 3000, seed=0), epochs=200, seed=0, quiet=True)
            row = [simulate(plant, iddc.MPC(model, **kw), ref, args.steps, seed=0)
                   .metrics()["overall"]["steady_rmse"] for kw in variants.values()]  # fmt: skip
            print(f"| {name} | {noise:.0%} | " + " | ".join(f"{v:.3g}" for v in row) + " |",
                  flush=True)  # fmt: skip
            jax.clear_caches()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
