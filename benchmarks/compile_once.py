"""Compile once, roll out compiled: what a closed loop costs cold, warm and anew.

    python benchmarks/compile_once.py                       # both parts, table
    python benchmarks/compile_once.py --json bench-results/compile_once.json
    python benchmarks/compile_once.py --large 0             # skip the N = 1,000 part

Part 1 (``ring4_siso``, N = 4, IDDOTTC on a learned 32×32 MLP, 150 steps, float32),
in one fresh process: the first run (cold: tracing and compiling everything), the
same controller again (warm), then runs with a *new* fitted model of the same shapes,
a new plant instance, new hyper-parameter values (β, c) and a new MFAC tuning, each
timed on its first call and counted in XLA lowerings (a lowering is a new program;
zero means the compiled code was shared). The Python step-by-step loop
(``simulate(..., compiled=False)``) is timed warm in the same run as the baseline.

Part 2 (``scalable_ring``, N = ``--large`` agents, n = m = 2, 64×64 MLP, float32,
``record_matrices=False``): the bare jitted IDDOTTC step on a fixed state (the
latency of ``benchmarks/step_latency.py``) against the closed loop per step,
compiled and Python, warm, over ``--steps`` steps. Reported apart: the scan itself
(one compiled chunk of 64 steps, per step) and the start (measuring y(0) and the
controller's init, which solves the reference input (32) for the whole horizon); the
whole ``simulate`` per step includes both and the host's bookkeeping.

Goals (issue "compile once"): new model or plant ≤ 1.5 × warm; warm ≤ 1 ms a step at
N = 4; at N = 1,000 the closed loop ≤ 1.2 × the bare step (the scan's per-step time;
the start is a once-per-run cost that grows with the horizon).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any


def _lowerings() -> dict[str, int]:
    from jax._src import monitoring

    counts = {"n": 0}

    def listener(event: str, duration: float, **kwargs: Any) -> None:
        if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
            counts["n"] += 1

    monitoring.register_event_duration_secs_listener(listener)
    return counts


def _timed(fn: Any, counts: dict[str, int]) -> tuple[float, int]:
    n0, t = counts["n"], time.perf_counter()
    fn()
    return time.perf_counter() - t, counts["n"] - n0


def part_small(steps: int, repeats: int) -> dict[str, Any]:
    counts = _lowerings()
    import iddc
    from iddc import benchmarks

    plant = benchmarks.make("ring4_siso")
    ref = benchmarks.default_reference("ring4_siso", steps)
    data = iddc.excite(plant, 1000, seed=0)
    models = [
        iddc.fit(data, hidden=(32, 32), epochs=5, seed=s, quiet=True) for s in (0, 1)
    ]
    ctrl = iddc.IDDOTTC(models[0], beta=0.5, c=-0.3)

    def run(p: Any, c: Any, **kw: Any) -> Any:
        return iddc.simulate(p, c, ref, steps, **kw)

    rows: list[dict[str, Any]] = []
    cold, n_cold = _timed(lambda: run(plant, ctrl), counts)
    rows.append({"case": "cold (first run)", "s": cold, "lowerings": n_cold})
    warm = statistics.median(_timed(lambda: run(plant, ctrl), counts)[0] for _ in range(repeats))
    rows.append({"case": "warm, same controller", "s": warm, "lowerings": 0})
    cases = {
        "new fitted model": lambda: run(plant, iddc.IDDOTTC(models[1], beta=0.5, c=-0.3)),
        "new plant instance": lambda: run(
            benchmarks.make("ring4_siso"), iddc.IDDOTTC(models[0], beta=0.5, c=-0.3)
        ),
        "new beta and c": lambda: run(plant, iddc.IDDOTTC(models[0], beta=0.9, c=-0.2)),
    }
    for name, fn in cases.items():
        s, n = _timed(fn, counts)
        rows.append({"case": name, "s": s, "lowerings": n, "x_warm": s / warm})
    # another horizon of the same 64-step bucket (the reference is padded to whole
    # chunks): 20 steps fewer, the same programs
    short = steps - 20
    s, n = _timed(lambda: iddc.simulate(plant, ctrl, ref[: short + 2], short), counts)
    rows.append({"case": f"new horizon ({short} steps)", "s": s, "lowerings": n,
                 "x_warm": s / (warm * short / steps), "steps": short})  # fmt: skip
    _timed(lambda: run(plant, iddc.MFAC(plant)), counts)
    s, n = _timed(lambda: run(plant, iddc.MFAC(plant, rho=1.0, lam=0.3)), counts)
    rows.append({"case": "MFAC, new rho and lam", "s": s, "lowerings": n})
    run(plant, ctrl, compiled=False)
    loop = statistics.median(
        _timed(lambda: run(plant, ctrl, compiled=False), counts)[0] for _ in range(repeats)
    )
    rows.append({"case": "warm, Python loop (baseline)", "s": loop, "lowerings": 0})
    for r in rows:
        r["ms_per_step"] = 1e3 * r["s"] / r.get("steps", steps)
    return {"steps": steps, "rows": rows, "warm_speedup_vs_loop": loop / warm}


def part_large(n_agents: int, steps: int, repeats: int) -> dict[str, Any]:
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    import iddc
    from iddc import benchmarks
    from iddc.control import Observation

    plant = benchmarks.make("scalable_ring", n_agents=n_agents)
    ref = benchmarks.default_reference("scalable_ring", steps, n_agents=n_agents)
    data = iddc.excite(plant, 300, seed=0)
    model = iddc.fit(data, hidden=(64, 64), epochs=1, quiet=True)
    ctrl = iddc.IDDOTTC(model, c=-0.3, record_matrices=False)

    step = eqx.filter_jit(lambda c, s, o: c.step(s, o))
    state = ctrl.init(jnp.asarray(ref, jnp.float32), jnp.zeros((n_agents, 2), jnp.float32))
    y = jnp.asarray(ref[0] * 0.5, jnp.float32)
    valid = jnp.ones(n_agents, bool)
    for k in range(5):
        _, state = step(ctrl, state, Observation(jnp.asarray(k, jnp.int32), y, valid))
    obs = Observation(jnp.asarray(5, jnp.int32), y, valid)
    jax.block_until_ready(step(ctrl, state, obs))
    times = []
    for _ in range(max(20, repeats * 4)):
        t = time.perf_counter()
        jax.block_until_ready(step(ctrl, state, obs))
        times.append(time.perf_counter() - t)
    bare = statistics.median(times)

    def closed(compiled: bool) -> float:
        iddc.simulate(plant, ctrl, ref, steps, compiled=compiled)  # warm
        ts = []
        for _ in range(repeats):
            t = time.perf_counter()
            iddc.simulate(plant, ctrl, ref, steps, compiled=compiled)
            ts.append(time.perf_counter() - t)
        return statistics.median(ts) / steps

    # the scan alone: one chunk of CHUNK steps from a started loop
    from iddc import _rollout

    refj = jnp.asarray(ref, jnp.float32)
    y0 = jnp.zeros((n_agents, 2), jnp.float32)
    keys = jax.random.key_data(jax.random.split(jax.random.key(0), _rollout.CHUNK + 1))  # raw
    ks = jnp.arange(_rollout.CHUNK, dtype=jnp.int32)
    big = jnp.asarray(2**30, jnp.int32)

    def start() -> Any:
        return jax.block_until_ready(_rollout.start(plant, ctrl, refj, y0, keys[0]))

    def chunk(carry: Any) -> Any:
        return jax.block_until_ready(
            _rollout.run_chunk(plant, None, ctrl, carry, ks, keys[1:], jnp.asarray(steps), big)
        )

    carry = start()[0]
    chunk(carry)
    t_start, t_chunk = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        carry = start()[0]
        t_start.append(time.perf_counter() - t)
        t = time.perf_counter()
        chunk(carry)
        t_chunk.append(time.perf_counter() - t)
    scan = statistics.median(t_chunk) / _rollout.CHUNK
    comp = closed(True)
    loop = closed(False)
    return {
        "n_agents": n_agents,
        "steps": steps,
        "bare_step_ms": 1e3 * bare,
        "scan_ms_per_step": 1e3 * scan,
        "start_s": statistics.median(t_start),
        "closed_loop_compiled_ms_per_step": 1e3 * comp,
        "closed_loop_python_ms_per_step": 1e3 * loop,
        "scan_over_bare": scan / bare,
        "compiled_over_bare": comp / bare,
        "python_over_bare": loop / bare,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--large", type=int, default=1000, help="N of part 2 (0: skip)")
    ap.add_argument("--large-steps", type=int, default=128)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")

    out: dict[str, Any] = {"load_average_start": os.getloadavg()[0]}
    out["small"] = small = part_small(args.steps, args.repeats)
    print(f"ring4_siso, IDDOTTC, {args.steps} steps (float32)")
    print(f"{'case':32s} {'s':>8s} {'ms/step':>8s} {'lowerings':>9s} {'x warm':>7s}")
    for r in small["rows"]:
        xw = f"{r['x_warm']:.2f}" if "x_warm" in r else ""
        print(f"{r['case']:32s} {r['s']:8.3f} {r['ms_per_step']:8.3f} {r['lowerings']:9d} {xw:>7s}")
    print(f"warm compiled loop vs Python loop: {small['warm_speedup_vs_loop']:.1f}x faster")
    if args.large:
        out["large"] = big = part_large(args.large, args.large_steps, max(2, args.repeats // 2))
        print(f"\nscalable_ring N = {big['n_agents']}, {big['steps']} steps (float32)")
        print(f"bare step                 {big['bare_step_ms']:8.2f} ms")
        print(
            f"scan, per step            {big['scan_ms_per_step']:8.2f} ms/step "
            f"({big['scan_over_bare']:.2f} x bare)"
        )
        print(f"start (reference input (32) for the horizon, y(0), init) {big['start_s']:.2f} s")
        print(
            f"closed loop, compiled     {big['closed_loop_compiled_ms_per_step']:8.2f} ms/step "
            f"({big['compiled_over_bare']:.2f} x bare)"
        )
        print(
            f"closed loop, Python loop  {big['closed_loop_python_ms_per_step']:8.2f} ms/step "
            f"({big['python_over_bare']:.2f} x bare)"
        )
    out["load_average_end"] = os.getloadavg()[0]
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
