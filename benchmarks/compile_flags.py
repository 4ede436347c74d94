"""XLA's CPU code generator and iddc's compile time: the flag of
``iddc.prefer_fast_compilation`` against XLA's default, in alternating fresh processes.

    python benchmarks/compile_flags.py                      # 3 rounds, table
    python benchmarks/compile_flags.py --rounds 2 --json bench-results/compile_flags.json
    python benchmarks/compile_flags.py --no-run             # the closed loops only

Each round starts one process per setting (XLA's default, ``IDDC_XLA_FLAGS=off``,
then ``--xla_cpu_use_fusion_emitters=false``), alternating, so that both see the same
machine load. A process builds the default run's plant, reference and an untrained
model of its architecture, and for IDDOTTC (paper and plus), the one-step inverse and
the MPC times the first closed loop (cold: tracing and compiling, no persistent cache)
and the second (warm), and records the steady RMSE of the loop (both settings must
give the same numbers). With ``--run`` (the default) each round also times the whole
default ``iddc run`` from a cold cache in each setting. The table gives the median
over rounds and the ratio flag / default.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from iddc._runtime import FAST_COMPILE_FLAG  # (no JAX imported: iddc is lazy)

CHILD = r"""
import json, time
import jax
jax.config.update("jax_enable_compilation_cache", False)
from iddc import pipeline as cell
from iddc.config import load_config, load_plant
config, _ = load_config(None)
plant = load_plant(config.plant, None)
ref = cell.build_reference(config, plant)
model = cell.untrained_model(config, plant)
out = {}
for spec in config.controllers:
    if spec.kind not in ("iddottc", "one_step", "mpc"):
        continue
    ctrl = cell.build_controller(config, spec, model=model, plant=plant,
                                 options=cell.start_options(config, spec))
    row = {}
    for key in ("cold", "warm"):
        t = time.perf_counter()
        traj = cell.close_loop(config, plant, ctrl, ref)
        row[key] = time.perf_counter() - t
    row["steady_rmse"] = float(traj.metrics()["overall"]["steady_rmse"])
    out[spec.name] = row
print(json.dumps(out))
"""

#: the environment of each setting's processes (the loops' child is plain Python, so
#: the flag is set as prefer_fast_compilation would set it)
SETTINGS = {"default": {"IDDC_XLA_FLAGS": "off"}, "flag": {"XLA_FLAGS": FAST_COMPILE_FLAG}}


def _env(setting: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "IDDC_XLA_FLAGS")}
    env["JAX_PLATFORMS"] = "cpu"
    env.update(SETTINGS[setting])
    return env


def loops(setting: str) -> dict[str, Any]:
    out = subprocess.run([sys.executable, "-c", CHILD], env=_env(setting), check=True,
                         capture_output=True, text=True)  # fmt: skip
    return json.loads(out.stdout.strip().splitlines()[-1])


def whole_run(setting: str) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**_env(setting), "IDDC_JAX_CACHE": str(Path(tmp) / "cache")}
        t = time.perf_counter()
        subprocess.run(["iddc", "run", "--out", str(Path(tmp) / "run"), "--quiet"],
                       env=env, check=True, capture_output=True)  # fmt: skip
        return time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--run", action=argparse.BooleanOptionalAction, default=True,
                   help="also time the whole default iddc run, cold")  # fmt: skip
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    records: dict[str, list[Any]] = {s: [] for s in SETTINGS}
    runs: dict[str, list[float]] = {s: [] for s in SETTINGS}
    for r in range(args.rounds):
        for setting in SETTINGS:
            records[setting].append(loops(setting))
            if args.run:
                runs[setting].append(whole_run(setting))
            print(f"round {r + 1}/{args.rounds} {setting}: done", file=sys.stderr, flush=True)
    med = lambda xs: statistics.median(xs)  # noqa: E731
    names = list(records["default"][0])
    rows = []
    print("| closed loop | cold, default (s) | cold, flag (s) | ratio | warm, default (s) "
          "| warm, flag (s) | steady RMSE equal |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    for name in names:
        c0 = med([rec[name]["cold"] for rec in records["default"]])
        c1 = med([rec[name]["cold"] for rec in records["flag"]])
        w0 = med([rec[name]["warm"] for rec in records["default"]])
        w1 = med([rec[name]["warm"] for rec in records["flag"]])
        same = all(
            a[name]["steady_rmse"] == b[name]["steady_rmse"]
            for a, b in zip(records["default"], records["flag"], strict=True)
        )
        rows.append({"name": name, "cold_default": c0, "cold_flag": c1, "warm_default": w0,
                     "warm_flag": w1, "same_rmse": same})  # fmt: skip
        print(f"| {name} | {c0:.2f} | {c1:.2f} | {c1 / c0:.2f} | {w0:.3f} | {w1:.3f} | "
              f"{'yes' if same else 'NO'} |")  # fmt: skip
    if args.run:
        r0, r1 = med(runs["default"]), med(runs["flag"])
        print(f"| `iddc run` default, cold cache | {r0:.1f} | {r1:.1f} | {r1 / r0:.2f} | | | |")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"loops": rows, "records": records, "runs": runs},
                                        indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
