"""Per-step latency of the batched IDDOTTC step against a naive per-agent reference.

    python benchmarks/step_latency.py                      # N = 1, 10, 100, 1000, 10000
    python benchmarks/step_latency.py --sizes 10 1000 --repeats 100 --json latency.json
    python benchmarks/step_latency.py --dtype float64
    python benchmarks/step_latency.py --sizes 1000 --controllers iddottc mpc

``--controllers`` adds rows for other controllers on the same model in the same
process (``mpc``: :class:`iddc.MPC` with its defaults, H = 10, five Gauss–Newton
iterations; ``mpc-rti``: the same with ``solver="rti"``), so that they compare with
the IDDOTTC row measured beside them.

For every N, in a fresh subprocess (so that compile caches and peak memory do not
leak from one size into the next): build ``scalable_ring`` (n = m = 2, three
neighbours), record 300 excitation steps and fit a 64×64 MLP per agent quickly (the
ridge linear part plus one epoch: latency does not depend on the fit's quality, only
the shapes), run the jitted batched step :meth:`iddc.IDDOTTC.step` for five
closed-loop steps (so the state is a real one, past k = 2 where the gain design and
the freeze check start), then time that step ``--repeats`` times on the same state
(``jax.block_until_ready`` on the input and the new state). In the same process, for
N ≤ ``--naive-max``, :class:`iddc.testing.NaiveIDDOTTC` (one agent at a time in
NumPy/SciPy) runs the same step from the same state a few times; the table shows
the speed-up and the largest difference of U between the two.

Then :class:`iddc.Loop` runs the same controller in closed loop with the plant for
as many steps: "packed ms" is its compiled program alone (the state and the outputs
packed into a few buffers, :mod:`iddc.control._packed`) on one state, timed like the
bare step, and "Loop ms" / "Loop p90" are whole ``loop(y)`` calls, what a real-time
caller waits for (the hold, the record and the read-back included, the plant's step
not). ``--fast-compilation`` sets ``iddc.prefer_fast_compilation()``'s XLA flag, as
the command line does, for every size.

Reported per N: compile time (lower + compile of the step), median and p90 step
time, the naive median, the speed-up, peak resident memory while compiling and
stepping (``VmHWM`` after resetting it through ``/proc/self/clear_refs``; the
process's lifetime peak ``ru_maxrss`` where that is not possible) and XLA's own
account of the step's buffers (arguments, outputs, temporaries). The minimum and the
1-minute load average are recorded too: on a shared machine the median moves with
other processes' load, the minimum much less.

N = 1 is not a valid graph (an agent needs a neighbour, docs/algorithm.md §1); it is
measured at N = 2, the smallest ``scalable_ring``, and labelled so.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

DEFAULT_SIZES = (1, 10, 100, 1000, 10000)
EXCITATION_STEPS = 300
WARMUP_STEPS = 5


def _naive_repeats(n_agents: int) -> int:
    return 20 if n_agents <= 10 else 5 if n_agents <= 100 else 3


def _rss_mb(field: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


def _reset_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def _git_revision() -> str | None:
    """``HEAD`` of the checkout this script lives in, ``+dirty`` with local changes."""
    root = Path(__file__).resolve().parent.parent

    def git(*cmd: str) -> str:
        return subprocess.run(
            ["git", *cmd], cwd=root, text=True, capture_output=True, check=True
        ).stdout.strip()

    try:
        rev = git("rev-parse", "--short", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.CalledProcessError):
        return None
    return rev + ("+dirty" if dirty else "")


def worker(n_requested: int, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Everything for one N, in this process; returns one record per controller."""
    import gc

    import jax

    if args.dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    import iddc
    from iddc import benchmarks

    n_agents = max(n_requested, 2)
    dtype = jnp.dtype(args.dtype)
    t = time.perf_counter()
    plant = benchmarks.make("scalable_ring", n_agents=n_agents)
    data = iddc.excite(plant, EXCITATION_STEPS, seed=0)
    model = iddc.fit(data, hidden=(64, 64), epochs=1, quiet=True, dtype=dtype)
    setup_s = time.perf_counter() - t
    records = []
    for name in args.controllers:
        rec: dict[str, Any] = {"n_requested": n_requested, "n_agents": n_agents,
                               "dtype": args.dtype, "controller": name, "setup_s": setup_s}
        rec["load_average_start"] = os.getloadavg()[0]
        records.append(_time_controller(name, plant, model, rec, args))
        gc.collect()
    return records


def _time_controller(
    name: str, plant: Any, model: Any, rec: dict[str, Any], args: argparse.Namespace
) -> dict[str, Any]:
    """Compile and time ``name``'s step on ``model``; fills and returns ``rec``."""
    import gc
    import resource

    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import iddc
    from iddc import benchmarks
    from iddc.control import Observation
    from iddc.testing import NaiveIDDOTTC

    n_agents = plant.graph.n_agents
    dtype = jnp.dtype(args.dtype)
    if name in ("mpc", "mpc-rti"):
        ctrl: Any = iddc.MPC(model, solver="rti" if name == "mpc-rti" else "gauss-newton")
        rec["horizon"] = ctrl.horizon
        rec["iterations"] = ctrl.iterations
    else:
        kw: dict[str, Any] = {}
        if args.chunk_size != "default":
            kw["chunk_size"] = None if args.chunk_size.lower() == "none" else int(args.chunk_size)
        ctrl = iddc.IDDOTTC(model, c=-0.3, record_matrices=False, dtype=dtype, **kw)
        rec["chunk_size"] = ctrl.chunk_size
    rec["degree"] = int(plant.graph.max_degree)
    ref = benchmarks.default_reference("scalable_ring", WARMUP_STEPS + 4, n_agents=n_agents)
    state = ctrl.init(jnp.asarray(ref, dtype), jnp.asarray(plant.y0, dtype))
    valid = jnp.ones(n_agents, bool)
    dyn, static = eqx.partition(ctrl, eqx.is_array)

    def step(d: Any, s: Any, o: Any) -> Any:
        return eqx.combine(d, static).step(s, o)

    def obs_at(k: int, y: Any) -> Any:
        return Observation(jnp.asarray(k, jnp.int32), jnp.asarray(y, dtype), valid)

    gc.collect()
    rec["rss_setup_mb"] = _rss_mb("VmRSS")
    peak_reset = _reset_peak()

    t = time.perf_counter()
    compiled = jax.jit(step).lower(dyn, state, obs_at(0, plant.y0)).compile()
    rec["compile_s"] = time.perf_counter() - t
    mem = compiled.memory_analysis()
    if mem is not None:
        for key in ("argument", "output", "temp"):
            rec[f"xla_{key}_mb"] = getattr(mem, f"{key}_size_in_bytes") / 2**20

    Y = plant.y0
    for k in range(WARMUP_STEPS):  # closed loop: a real state past the first design steps
        u, state = compiled(dyn, state, obs_at(k, Y))
        Y = plant.step(jnp.asarray(Y, dtype), u)
    obs = obs_at(WARMUP_STEPS, Y)
    for _ in range(3):
        jax.block_until_ready(compiled(dyn, state, obs))

    t_first = time.perf_counter()
    jax.block_until_ready(compiled(dyn, state, obs))
    t_first = time.perf_counter() - t_first
    repeats = args.repeats
    if t_first * repeats > args.budget:
        repeats = max(10, int(args.budget / t_first))
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = compiled(dyn, state, obs)
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t)
    u_batched, s_batched = out
    _time_loop(ctrl, plant, dtype, repeats, rec)
    rec["repeats"] = repeats
    rec["median_ms"] = 1e3 * float(np.median(times))
    rec["p90_ms"] = 1e3 * float(np.percentile(times, 90))
    rec["min_ms"] = 1e3 * float(np.min(times))
    rec["load_average_end"] = os.getloadavg()[0]
    rec["peak_rss_mb"] = _rss_mb("VmHWM") if peak_reset else None
    if rec["peak_rss_mb"] is None:
        rec["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        rec["peak_rss_is_lifetime"] = True

    if name == "iddottc" and n_agents <= args.naive_max:
        t = time.perf_counter()
        naive = NaiveIDDOTTC(ctrl)
        rec["naive_setup_s"] = time.perf_counter() - t
        reps = args.naive_repeats or _naive_repeats(n_agents)
        ntimes = []
        for _ in range(reps):
            t = time.perf_counter()
            u_naive, s_naive = naive.step(state, obs)
            ntimes.append(time.perf_counter() - t)
        rec["naive_repeats"] = reps
        rec["naive_median_ms"] = 1e3 * float(np.median(ntimes))
        rec["speedup"] = rec["naive_median_ms"] / rec["median_ms"]
        rec["max_abs_dU"] = float(np.max(np.abs(np.asarray(u_batched, float) - u_naive)))
        on = plant.graph.support_mask[..., None, None]
        rec["max_abs_dB"] = float(
            np.max(np.abs(np.where(on, np.asarray(s_batched.b_prev, float) - s_naive.b_prev, 0)))
        )
    return rec


def _time_loop(ctrl: Any, plant: Any, dtype: Any, repeats: int, rec: dict[str, Any]) -> None:
    """The same step as :class:`iddc.Loop` runs it, what a real-time caller gets: its
    packed program alone on one state (``packed_*``), and whole ``loop(y)`` calls in
    closed loop with the plant (``loop_*``: the hold, the record and the read-back
    included; the plant's step not timed)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import iddc
    from iddc import benchmarks
    from iddc.control import Observation

    steps = WARMUP_STEPS + repeats
    ref = benchmarks.default_reference("scalable_ring", steps + 1, n_agents=plant.graph.n_agents)
    loop = iddc.Loop(ctrl, ref, y0=plant.y0, dtype=dtype)
    plant_step = jax.jit(plant.step)
    Y = np.asarray(plant.y0)
    times = []
    for k in range(steps):
        t = time.perf_counter()
        u = loop(Y)
        times.append(time.perf_counter() - t)
        if k == WARMUP_STEPS:  # the packed program, timed on one state like the bare step
            prog, params, state = loop._stepper.program, loop._stepper.params, loop._state
            obs = Observation(np.asarray(k + 1, np.int32), np.asarray(Y, dtype),
                              np.ones(plant.graph.n_agents, bool))  # fmt: skip
            ptimes = []
            for _ in range(repeats):
                t = time.perf_counter()
                jax.block_until_ready(prog(params, state, obs, loop._trips))
                ptimes.append(time.perf_counter() - t)
            rec["packed_median_ms"] = 1e3 * float(np.median(ptimes))
            rec["packed_min_ms"] = 1e3 * float(np.min(ptimes))
        Y = np.asarray(plant_step(jnp.asarray(Y), jnp.asarray(u)))
    lt = np.asarray(times[WARMUP_STEPS + 1 :])
    rec["loop_median_ms"] = 1e3 * float(np.median(lt))
    rec["loop_p90_ms"] = 1e3 * float(np.percentile(lt, 90))
    rec["loop_min_ms"] = 1e3 * float(np.min(lt))


def _table(records: list[dict[str, Any]], dtype: str) -> None:
    def f(v: Any, fmt: str) -> str:
        return "—" if v is None else format(v, fmt)

    header = [
        "N", "controller", "compile s", "median ms", "p90 ms", "min ms", "packed ms",
        "Loop ms", "Loop p90", "naive ms", "speed-up",
        "peak RSS MB", "XLA temp MB", "max|ΔU|", "load",
    ]  # fmt: skip
    rows = []
    for r in records:
        n = str(r["n_agents"]) + (" (for 1)" if r["n_requested"] != r["n_agents"] else "")
        rows.append([
            n, r.get("controller", "iddottc"), f(r.get("compile_s"), ".1f"),
            f(r.get("median_ms"), ".3f"),
            f(r.get("p90_ms"), ".3f"), f(r.get("min_ms"), ".3f"),
            f(r.get("packed_median_ms"), ".3f"), f(r.get("loop_median_ms"), ".3f"),
            f(r.get("loop_p90_ms"), ".3f"), f(r.get("naive_median_ms"), ".1f"),
            f(r.get("speedup"), ".0f") + ("×" if r.get("speedup") else ""),
            f(r.get("peak_rss_mb"), ".0f"), f(r.get("xla_temp_mb"), ".1f"),
            f(r.get("max_abs_dU"), ".1e"), f(r.get("load_average_end"), ".1f"),
        ])  # fmt: skip
    try:
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"Step latency, scalable_ring, 64×64 MLP, {dtype}")
        for h in header:
            table.add_column(h, justify="right")
        for row in rows:
            table.add_row(*row)
        Console(width=160).print(table)
    except ImportError:  # pragma: no cover
        widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
        print("  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True)))
        for row in rows:
            print("  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=list(DEFAULT_SIZES))
    p.add_argument("--repeats", type=int, default=50, help="timed batched steps per N")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32")
    p.add_argument("--naive-max", type=int, default=1000, help="largest N for the naive run")
    p.add_argument("--naive-repeats", type=int, default=0, help="0: 20/5/3 by N")
    p.add_argument(
        "--budget", type=float, default=240.0,
        help="seconds of timed batched steps per N (above it: fewer repeats, at least 10)",
    )  # fmt: skip
    p.add_argument(
        "--chunk-size", default="default",
        help="the controller's chunk_size: an integer, 'none', or 'default' (its default)",
    )  # fmt: skip
    p.add_argument(
        "--controllers", nargs="+", default=["iddottc"], choices=("iddottc", "mpc", "mpc-rti"),
        help="controllers timed on the same model, in the same process",
    )  # fmt: skip
    p.add_argument(
        "--fast-compilation", action="store_true",
        help="call iddc.prefer_fast_compilation() first, as the command line does",
    )  # fmt: skip
    p.add_argument("--json", type=Path, default=None, help="write the records here")
    p.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.worker is not None:
        print(json.dumps(worker(args.worker, args)))
        return 0

    records = []
    if args.fast_compilation:  # in XLA_FLAGS, which the workers inherit
        from iddc import prefer_fast_compilation

        args.fast_compilation = prefer_fast_compilation()
    env = {**os.environ, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
    for n in args.sizes:
        cmd = [
            sys.executable, __file__, "--worker", str(n), "--repeats", str(args.repeats),
            "--dtype", args.dtype, "--naive-max", str(args.naive_max),
            "--naive-repeats", str(args.naive_repeats), "--budget", str(args.budget),
            "--chunk-size", str(args.chunk_size), "--controllers", *args.controllers,
        ]  # fmt: skip
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
        if proc.returncode != 0:
            print(f"N = {n}: worker failed\n{proc.stderr[-3000:]}", file=sys.stderr)
            records.append({"n_requested": n, "n_agents": max(n, 2), "error": proc.stderr[-3000:]})
            continue
        wall = time.perf_counter() - t
        for rec in json.loads(proc.stdout.strip().splitlines()[-1]):
            rec["wall_s"] = wall
            records.append(rec)
            print(
                f"N = {rec['n_agents']} {rec['controller']}: median {rec['median_ms']:.3f} ms, "
                f"p90 {rec['p90_ms']:.3f} ms, Loop {rec['loop_median_ms']:.3f} ms"
                + (f", naive {rec['naive_median_ms']:.1f} ms" if "naive_median_ms" in rec else "")
                + f" ({wall:.0f} s)",
                flush=True,
            )
    _table([r for r in records if "error" not in r], args.dtype)
    if args.json is not None:
        import jax

        meta = {
            "benchmark": "step_latency",
            "plant": "scalable_ring",
            "hidden": [64, 64],
            "dtype": args.dtype,
            "fast_compilation": bool(args.fast_compilation),
            "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "cpu_count": os.cpu_count(),
            "machine": platform.processor() or platform.machine(),
            "python": platform.python_version(),
            "jax": jax.__version__,
            "date": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "git": _git_revision(),
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"meta": meta, "results": records}, indent=2))
        print(f"wrote {args.json}")
    return 0 if all("error" not in r for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())
