"""Deployment latency: N agent processes over eclipse-zenoh at a fixed sampling rate.

    python benchmarks/deploy_latency.py                     # N = 10 agents at 100 Hz
    python benchmarks/deploy_latency.py --agents 10 --rate 100 --steps 300 --json lat.json
    python benchmarks/deploy_latency.py --config examples/deploy.yaml --rate 50  # yours

Runs ``iddc deploy`` on ``scalable_ring`` with N agents (a small model: the point is
the communication and the per-step work, not the fit), or the deployment of
``--config`` (its ``deploy.rate`` and ``deploy.timeout`` set from ``--rate`` and
``--timeout``, its ``steps`` from ``--steps`` when given), at ``--rate`` Hz on
127.0.0.1, and prints the median and 99th percentile over every agent and step of:

- loop latency: from the plant's publishing y(k) to its receiving agent i's u_i(k)
  (what a real plant waits for its inputs);
- message latency: one-way, from a neighbour's send to this agent's receive;
- neighbour wait: from this agent's own publish until every neighbour's step-k
  message is in (what lockstep costs);
- compute: the controller step plus the agent's simulated plant;
- step: measure → publish → wait → compute, and the period between step starts.

``late`` is the fraction of steps that started more than half a period behind the
schedule t0 + k / rate (the rate was not kept). The machine's load average is
printed beside: every agent is a JAX process, so on a small machine shared with
other work the figures measure the CPU as much as the network.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import textwrap
from pathlib import Path

CONFIG = """
name: latency
steps: {steps}
seed: 0
plant: {{name: scalable_ring, options: {{n_agents: {agents}}}}}
data: {{steps: 600}}
model: {{hidden: [16], epochs: 20}}
monitor: false
figures: [png]
controllers:
  - {{kind: iddottc, label: local, norm: local}}
deploy: {{rate: {rate}, timeout: {timeout}, checkpoint_every: 50, start_timeout: 600}}
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=10)
    p.add_argument("--rate", type=float, default=100.0)
    p.add_argument("--steps", type=int, default=None, help="default: 300 (--config: its own)")
    p.add_argument("--config", type=Path, default=None,
                   help="deploy this config instead of scalable_ring with --agents")  # fmt: skip
    p.add_argument("--timeout", type=float, default=0.5, help="neighbour timeout (s)")
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    p.add_argument("--out", type=Path, default=None, help="run folder (default: a temp dir)")
    args = p.parse_args(argv)

    from iddc import use_compilation_cache
    from iddc.deploy import deploy

    use_compilation_cache()
    work = Path(tempfile.mkdtemp(prefix="iddc-latency-"))
    overrides: list[str] = []
    if args.config is None:
        cfg = work / "latency.yaml"
        cfg.write_text(textwrap.dedent(CONFIG.format(
            steps=300 if args.steps is None else args.steps, agents=args.agents,
            rate=args.rate, timeout=args.timeout,
        )))  # fmt: skip
    else:
        cfg = args.config
        overrides = [f"deploy.rate={args.rate}", f"deploy.timeout={args.timeout}"]
        overrides += [] if args.steps is None else [f"steps={args.steps}"]
    load0 = os.getloadavg()[0]
    res = deploy(cfg, out=args.out or work / "run", overrides=overrides,
                 log=lambda m: print(f"  {m}", flush=True))  # fmt: skip
    s = res.summary
    agents = s["agents"]
    t = s["timing"]
    rows = [("loop (y published -> u in)", t["loop_latency"]),
            ("message latency (one-way)", t["message_latency"]),
            ("neighbour wait per step", t["neighbour_wait"]),
            ("compute per step", t["compute"]), ("step (measure..apply)", t["step"]),
            ("period between steps", t["period"])]  # fmt: skip
    print(f"\n{agents} agents at {args.rate:g} Hz, {s['steps']} steps, status "
          f"{s['status']}; load average {load0:.1f} before, {os.getloadavg()[0]:.1f} after "
          f"({os.cpu_count()} cores)")
    print(f"{'':28s} {'median':>10s} {'p99':>10s} {'samples':>8s}")
    for name, d in rows:
        med = "—" if d["median_ms"] is None else f"{d['median_ms']:.3f} ms"
        p99 = "—" if d["p99_ms"] is None else f"{d['p99_ms']:.3f} ms"
        print(f"{name:28s} {med:>10s} {p99:>10s} {d['n']:>8d}")
    late = t.get("late_fraction")
    print(f"steps started late (> half a period): {'—' if late is None else f'{100 * late:.1f} %'}"
          f"; neighbour values held: {s['held_neighbour_values']}; max |ΔY| vs single process: "
          f"{s['max_abs_deviation_y']:.3g}")
    result = {"agents": agents, "rate_hz": args.rate, "steps": s["steps"],
              "status": s["status"], "timing": t, "load_average": [load0, os.getloadavg()[0]],
              "cpu_count": os.cpu_count(), "held_neighbour_values": s["held_neighbour_values"],
              "run": str(res.path)}  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=1))
    return 0 if s["status"] == "SUCCESS" else 1


if __name__ == "__main__":
    sys.exit(main())
