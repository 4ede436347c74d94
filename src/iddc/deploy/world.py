"""The simulated plant as its own process (the "world"): ``python -m iddc.deploy.world``.

The world owns the whole physical state ``Y(k)`` of the config's :class:`~iddc.Plant`,
exactly as hardware does: no agent runs a piece of the plant, and the physical
coupling between neighbouring plants never crosses the network. Per sampling step
k (the wire format is :mod:`.messages`, documented for any language in
``docs/deployment.md``):

1. measure ``y(k)`` (the plant's output plus its seeded noise, what
   :func:`iddc.simulate` draws) and publish ``y_i(k)`` to each agent i, with the
   input ``u_i(k−1)`` it applied over the last period and ``INPUT_HELD`` when that
   input was held;
2. collect ``u_i(k)`` from every agent until the deadline: the next sampling
   instant ``t0 + (k+1)/rate`` at a fixed rate, else ``input_timeout`` seconds
   (the lockstep of a simulation waits for every input that comes);
3. apply zero-order hold: an input that did not come by the deadline is the
   previous one (flagged); a killed controller leaves its plant running on its
   last input, as hardware would;
4. ``Y(k+1) = plant.step(Y(k), U(k))`` (saturation to D_u inside).

At the end it writes ``deploy/world.npz``: the true ``Y`` (T+1, N, n), the measured
one, the applied ``U`` (T, N, m), ``input_held`` (T, N) and the loop latency
(T, N): seconds from publishing ``y_i(k)`` to receiving ``u_i(k)`` (also for an
input that came too late to be applied).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_write_npz
from . import messages as msg

__all__ = ["World", "check_world_plant", "main"]


def check_world_plant(plant: Any) -> None:
    """ConfigError unless the world can step ``plant`` (a first-order plant)."""
    from .._errors import ConfigError

    lags = tuple(getattr(plant, "lags", (1, 1)))
    if lags != (1, 1) or bool(getattr(plant, "time_varying", False)):
        raise ConfigError(
            f"plant {plant.name!r} has lags {lags}"
            f"{' and is time-varying' if getattr(plant, 'time_varying', False) else ''}: "
            "iddc deploy runs first-order plants (lags (1, 1)) only; the agents' messages "
            "carry one step of outputs and inputs"
        )


class _Inputs:
    """The agents' ``u_i(k)`` by step, filled from zenoh's callback threads."""

    def __init__(self, n_agents: int, m: int) -> None:
        self.cond = threading.Condition()
        self.N, self.m = n_agents, m
        self.got: dict[int, dict[int, tuple[np.ndarray, float]]] = {}
        self.arrivals: list[tuple[int, int, float]] = []  # (step, agent, time), late ones too
        self.late = 0

    def on_sample(self, sample: Any) -> None:
        now = time.time()
        try:
            m = msg.decode(sample.payload.to_bytes(), msg.INPUT)
            (u,) = m.split(self.m)
        except ValueError:
            return
        if not 0 <= m.agent < self.N:
            return
        with self.cond:
            self.got.setdefault(m.step, {})[m.agent] = (u.copy(), now)
            self.arrivals.append((m.step, m.agent, now))
            self.cond.notify_all()

    def wait(self, k: int, deadline: float) -> dict[int, tuple[np.ndarray, float]]:
        """The inputs of step k that came by ``deadline`` (time.time())."""
        with self.cond:
            while len(self.got.get(k, {})) < self.N:
                left = deadline - time.time()
                if left <= 0:
                    break
                self.cond.wait(left)
            out = dict(self.got.pop(k, {}))
            for s in [s for s in self.got if s < k]:
                self.late += len(self.got.pop(s))
        return out


class World:
    """The plant process of the deployment in run folder ``folder`` (module docstring)."""

    def __init__(self, config: Any, spec: Any, base: Path | None, folder: Path,
                 session: dict[str, Any]) -> None:  # fmt: skip
        import jax

        from .._runtime import x64_enabled
        from ._config import deployed_controller, needs_x64

        cspec = deployed_controller(config, spec)
        if needs_x64(cspec) and not x64_enabled():
            from .._errors import ConfigError

            raise ConfigError(
                f"controller {cspec.name!r} computes in float64: start the world with "
                "JAX_ENABLE_X64=1 (iddc deploy does)"
            )
        import jax.numpy as jnp

        from ..config import load_plant

        self.config, self.spec, self.folder, self.session = config, spec, Path(folder), session
        self.plant = load_plant(config.plant, base)
        check_world_plant(self.plant)
        self.jnp = jnp
        self.dtype = np.dtype("float64" if needs_x64(cspec) else "float32")
        self.N, self.n, self.m = self.plant.n_agents, self.plant.n, self.plant.m
        self.T = int(config.steps)
        self.keys = jax.random.split(jax.random.key(int(config.seed)), self.T + 1)
        self.run_id = session["run_id"]

    def _measure(self, Y: np.ndarray, k: int) -> np.ndarray:
        if not getattr(self.plant, "_noisy", bool(np.any(self.plant.noise_std))):
            return Y.copy()
        return np.asarray(self.plant.measure(self.jnp.asarray(Y, self.dtype), self.keys[k]), float)

    def _step(self, Y: np.ndarray, U: np.ndarray) -> np.ndarray:
        from .._black_box import BlackBoxPlant

        if isinstance(self.plant, BlackBoxPlant):
            return np.asarray(self.plant.step(Y, U), float)
        jnp = self.jnp
        return np.asarray(self.plant.step(jnp.asarray(Y, self.dtype), jnp.asarray(U, self.dtype)),
                          float)  # fmt: skip

    def run(self) -> int:
        """Wait for the launcher's start, run steps 0..T, write ``deploy/world.npz``."""
        import zenoh

        from .._black_box import BlackBoxPlant

        N, m = self.N, self.m
        Y = np.asarray(self.plant.y0, float).copy()
        if isinstance(self.plant, BlackBoxPlant):
            self.plant.reset(Y)
        self._measure(Y, 0), self._step(Y, np.zeros((N, m)))  # compile before saying ready
        if isinstance(self.plant, BlackBoxPlant):
            self.plant.reset(Y)
        inputs = _Inputs(N, m)
        go: dict[str, Any] = {}
        started = threading.Event()

        def on_start(sample: Any) -> None:
            try:
                go.update(json.loads(sample.payload.to_bytes()))
            except ValueError:
                return
            started.set()

        session = zenoh.open(msg.zenoh_config("client", self.session["endpoint"]))
        try:
            subs = [session.declare_subscriber(msg.key_u(self.run_id, "*"), inputs.on_sample),
                    session.declare_subscriber(msg.key_start(self.run_id), on_start)]  # fmt: skip
            pubs = [session.declare_publisher(msg.key_plant(self.run_id, i), express=True,
                                              congestion_control=zenoh.CongestionControl.BLOCK)
                    for i in range(N)]  # fmt: skip
            session.put(msg.key_plant_ready(self.run_id), json.dumps({"pid": os.getpid()}))
            parent = os.environ.get("IDDC_PARENT_PID")
            deadline = time.perf_counter() + float(self.spec.start_timeout)
            while not started.wait(0.05):
                gone = parent and not msg.process_alive(int(parent))
                if time.perf_counter() > deadline or gone:
                    return 3
            rec = self._loop(pubs, inputs, Y, go, parent)
            session.put(msg.key_plant_done(self.run_id), json.dumps({"steps": rec["steps"]}))
            atomic_write_npz(self.folder / "deploy" / "world.npz",
                             {k: v for k, v in rec.items() if k != "steps"},
                             {"steps": rec["steps"], "late_inputs": inputs.late})  # fmt: skip
            time.sleep(0.2)  # let the last messages leave before the session closes
            del subs
        finally:
            session.close()
        return 0

    def _loop(self, pubs: list[Any], inputs: _Inputs, Y: np.ndarray, go: dict[str, Any],
              parent: str | None) -> dict[str, Any]:  # fmt: skip
        N, n, m, T = self.N, self.n, self.m, self.T
        t0, rate = float(go.get("t0") or time.time()), self.spec.rate
        wait_s = float(self.spec.input_timeout or 2.0 * self.spec.timeout)
        nan = np.nan
        rec = {"Y": np.full((T + 1, N, n), nan), "Y_measured": np.full((T + 1, N, n), nan),
               "U": np.zeros((T, N, m)), "input_held": np.zeros((T, N), bool),
               "loop_latency": np.full((T, N), nan), "t_pub": np.full(T + 1, nan)}  # fmt: skip
        U = np.zeros((N, m))
        held = np.zeros(N, bool)
        steps = T
        for k in range(T + 1):
            if parent and not msg.process_alive(int(parent)):
                steps = k - 1
                break
            if rate:
                ahead = t0 + k / rate - time.time()
                if ahead > 0:
                    time.sleep(ahead)
            Ym = self._measure(Y, k)
            t_pub = time.time()
            for i in range(N):
                flags = msg.INPUT_HELD if k and held[i] else 0
                pubs[i].put(msg.encode(msg.MEASUREMENT, i, k, Ym[i], U[i], flags=flags,
                                       sent=t_pub))  # fmt: skip
            rec["Y"][k], rec["Y_measured"][k], rec["t_pub"][k] = Y, Ym, t_pub
            if k == T:
                break
            deadline = t0 + (k + 1) / rate if rate else t_pub + wait_s
            got = inputs.wait(k, deadline)
            for i in range(N):
                if i in got:
                    U[i], held[i] = got[i][0], False
                else:
                    held[i] = True  # zero-order hold: the previous input stays on
            rec["U"][k] = np.clip(U, self.plant.u_lower, self.plant.u_upper)
            rec["input_held"][k] = held
            Y = self._step(Y, U)
        with inputs.cond:  # measurement published -> input received, late inputs too
            for step, i, t in inputs.arrivals:
                if 0 <= step < T and np.isnan(rec["loop_latency"][step, i]):
                    rec["loop_latency"][step, i] = t - rec["t_pub"][step]
        rec["steps"] = steps
        return rec


def main(argv: list[str] | None = None) -> int:
    from ._config import load_deploy

    p = argparse.ArgumentParser(prog="python -m iddc.deploy.world")
    p.add_argument("config", help="the deployment's config (deploy/config.yaml)")
    p.add_argument("--out", required=True, help="the run folder iddc deploy made")
    args = p.parse_args(argv)
    from .._runtime import prefer_fast_compilation, use_compilation_cache

    prefer_fast_compilation()
    use_compilation_cache()
    config, spec, base = load_deploy(args.config)
    folder = Path(args.out)
    session = json.loads((folder / "deploy" / "session.json").read_text(encoding="utf-8"))
    return World(config, spec, base, folder, session).run()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
