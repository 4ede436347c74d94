"""Fair peers: a controller's hyper-parameters tuned per plant, on a tuning seed.

A comparison is only as fair as its weakest-tuned law: MFAC with its textbook
defaults can be several times worse than MFAC tuned to the plant. :func:`tune`
gives every controller kind the same treatment: a seeded random search over a
stated space (log-uniform where a parameter is a scale, uniform where it is a
fraction), always including the defaults, scored by the steady RMSE of a closed
loop on the given plant and reference with measurement noise drawn from a
*tuning seed* (:data:`TUNING_SEED`, never one of the evaluation seeds 0, 1, …),
so that no evaluation run is the run the parameters were chosen on. Under
measurement noise one realisation's score cannot tell laws a few per cent apart:
``seeds=S`` scores each trial by the mean over the S noise seeds from the tuning
seed on.

Every trial of one kind shares one compiled program (the hyper-parameters are
array leaves), so a trial costs one warm closed loop: tens of milliseconds for the
small suite plants. The defaults run first (they compile that program), then the
other trials on ``workers`` threads: JAX runs a compiled loop without holding
Python's lock, so two threads on two cores took 24 MPC trials in 10.0–11.8 s against
17.6–18.3 s one after the other (``ring4_siso``, 200 steps, 2026-12-22), with the
same scores: a trial's result does not depend on the threads.

==============  =============================================================
kind            space (the defaults are always trial 0)
==============  =============================================================
``mfac``        rho ∈ [0.05, 1], lam ∈ [0.01, 10] (log), eta ∈ [0.1, 2],
                mu ∈ [0.1, 10] (log)
``pid``         kp ∈ [0.02, 2] (log), ki ∈ [0.01, 1] (log), kd ∈ [0, 0.5]
``iddottc``     beta ∈ [0.1, 30] (log), |c| ∈ [0.05, 0.95] with the sign of
                the given (or suggested) c
``one_step``    residual_filter ∈ [0, 0.95] (with residual compensation on)
``mpc``         r_du ∈ [1e-4, 1] (log), memory ∈ [10, 300] (log),
                bias_filter ∈ [0, 0.95], estimator ∈ {kalman, residual}, at
                the given horizon (a horizon is a program of its own: to choose
                one, tune at each, e.g. ``base={"horizon": h}``, and keep the
                best)
==============  =============================================================

A choice (:data:`CHOICES`) is drawn uniformly; each of its values is a program of its
own, compiled by the first trial that draws it. ``candidates`` are points the search
always tries besides the defaults: a special case known to be good (the MPC at
H = 1 with the one-step inverse's tuned residual filter contains that peer), or a
previous tuning's best.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._errors import IDDCError, ParameterError

__all__ = ["CHOICES", "PEERS", "SPACES", "TUNING_SEED", "TuneResult", "base_options", "tune"]

#: The noise seed of every tuning run (evaluation runs use seeds 0, 1, 2, …).
TUNING_SEED = 7919

#: The peers tuned by default (``iddc run``'s ``tune:``, ``iddc bench --tune``);
#: IDDOTTC's presets are chosen by protocol instead.
PEERS = ("one_step", "mpc", "mfac", "pid")

#: kind -> parameter -> (low, high, "log" | "lin"); every kind is one of the
#: registry's (:data:`iddc.control.KINDS`), and every parameter one of its options.
SPACES: dict[str, dict[str, tuple[float, float, str]]] = {
    "mfac": {
        "rho": (0.05, 1.0, "lin"), "lam": (0.01, 10.0, "log"),
        "eta": (0.1, 2.0, "lin"), "mu": (0.1, 10.0, "log"),
    },
    "pid": {"kp": (0.02, 2.0, "log"), "ki": (0.01, 1.0, "log"), "kd": (0.0, 0.5, "lin")},
    "iddottc": {"beta": (0.1, 30.0, "log"), "c": (0.05, 0.95, "log")},
    "one_step": {"residual_filter": (0.0, 0.95, "lin")},
    "mpc": {
        "r_du": (1e-4, 1.0, "log"), "memory": (10.0, 300.0, "log"),
        "bias_filter": (0.0, 0.95, "lin"),
    },
}  # fmt: skip

#: kind -> parameter -> its values, drawn uniformly (structural options: each value
#: changes the program); the first is the kind's default
CHOICES: dict[str, dict[str, tuple[Any, ...]]] = {
    "mpc": {"estimator": ("kalman", "residual")},
}


@dataclass
class TuneResult:
    """What :func:`tune` found: the ``best`` options (the ``base`` options with the
    tuned values), their ``score`` (steady RMSE on the tuning seed, the mean over
    ``seeds`` noise seeds from it), the ``default`` score, and every trial as
    ``(options, score)``."""

    kind: str
    best: dict[str, Any]
    score: float
    default: float
    seed: int
    trials: list[tuple[dict[str, Any], float]] = field(default_factory=list)
    seconds: float = 0.0
    seeds: int = 1

    def to_dict(self) -> dict[str, Any]:
        clean = lambda v: None if not math.isfinite(v) else v  # noqa: E731
        return {
            "kind": self.kind, "best": self.best, "score": clean(self.score),
            "default": clean(self.default), "seed": self.seed, "seeds": self.seeds,
            "seconds": self.seconds,
            "trials": [{"options": o, "score": clean(s)} for o, s in self.trials],
        }  # fmt: skip


def base_options(kind: str, options: dict[str, Any]) -> dict[str, Any]:
    """The fixed options a tuning of ``kind`` starts from: ``options`` with what the
    search needs switched on (the one-step inverse's residual compensation, whose
    filter it tunes)."""
    out = dict(options)
    if kind == "one_step":
        out.setdefault("compensation", "residual")
    return out


def _sample(
    space: dict[str, tuple[float, float, str]],
    choices: dict[str, tuple[Any, ...]],
    rng: np.random.Generator,
) -> dict:
    out: dict[str, Any] = {}
    for name, (lo, hi, scale) in space.items():
        u = rng.uniform()
        out[name] = float(math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))
                          if scale == "log" else lo + u * (hi - lo))  # fmt: skip
    for name, values in choices.items():  # after the numbers (kinds without draw as before)
        out[name] = values[int(rng.integers(len(values)))]
    return out


def tune(
    kind: str,
    plant: Any,
    reference: Any,
    *,
    model: Any = None,
    steps: int | None = None,
    base: dict[str, Any] | None = None,
    trials: int = 32,
    seed: int = TUNING_SEED,
    skip: int | None = None,
    fixed: Any = (),
    workers: int | None = None,
    candidates: Any = (),
    seeds: int = 1,
) -> TuneResult:
    """Tune controller ``kind``'s hyper-parameters on ``plant`` and ``reference``.

    Parameters
    ----------
    kind : one of :data:`SPACES` (``"mfac"``, ``"pid"``, ``"iddottc"``, ``"one_step"``,
        ``"mpc"``).
    plant : the plant (its measurement noise is part of the problem).
    reference : (T + 2, N, n) reference; ``steps`` defaults to its horizon T.
    model : the learned model, for the model-based kinds.
    base : fixed options (e.g. IDDOTTC's ``feedback``); the tuned ones are added.
    trials : number of closed loops (the defaults plus ``trials − 1`` random points;
        the search's own random numbers come from ``seed`` too).
    seed : the noise seed of every trial (:data:`TUNING_SEED`; use a seed that no
        evaluation run uses).
    skip : the steady window's start, as in :meth:`iddc.Trajectory.metrics`.
    fixed : names of parameters not to tune (set by the user: they stay as in
        ``base``).
    candidates : options (dicts) tried besides the defaults, each over ``base``
        (the trials' count grows by their number).
    seeds : closed loops per trial, with the noise of seeds ``seed``, ``seed + 1``,
        …; the score is the mean of their steady RMSEs (with measurement noise, one
        realisation's score cannot tell laws a few per cent apart).
    workers : threads that run trials at once (default: 2, or 1 on a one-core
        machine); the results do not depend on it. Trials on a plant that is not a
        plain JAX function (a black-box or stateful plant: a device, a simulator with
        state) always run one after the other.

    Returns
    -------
    TuneResult, whose ``best`` goes to the controller as keyword options.

    Raises
    ------
    ParameterError
        an unknown kind, ``trials`` < 1, ``workers`` < 1, a candidate that is not a
        dict, or a model-based kind without a model.
    """
    from ._rollout import can_compile
    from ._runtime import x64_enabled
    from .control._registry import KINDS, make_controller
    from .control._validation import Integer
    from .simulation import simulate

    if kind not in SPACES:
        raise ParameterError(f"cannot tune controller kind {kind!r}; tunable: {sorted(SPACES)}")
    trials = Integer(min=1).check("trials", trials)
    seeds = Integer(min=1).check("seeds", seeds)
    workers = Integer(min=1).check("workers", min(2, os.cpu_count() or 1) if workers is None
                                   else workers)  # fmt: skip
    if KINDS[kind].needs_model and model is None:
        raise ParameterError(f"tuning {kind!r} needs the learned model (model=...)")
    ref = np.asarray(reference, float)
    horizon = ref.shape[0] - 2 if steps is None else int(steps)
    base = base_options(kind, base or {})
    space = {k: v for k, v in SPACES[kind].items() if k not in set(fixed)}
    choices = {k: v for k, v in CHOICES.get(kind, {}).items() if k not in set(fixed)}
    if isinstance(candidates, Mapping | str):
        raise ParameterError(f"candidates must be a list of option dicts; got {candidates!r}")
    bad = [c for c in candidates if not isinstance(c, Mapping)]
    if bad:
        raise ParameterError(f"candidates must be dicts of options; got {bad[0]!r}")
    sign = 1.0
    if kind == "iddottc":
        c0 = base.get("c", -0.3)
        sign = -1.0 if float(np.ravel(c0)[0]) < 0 else 1.0
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()

    def score(options: dict[str, Any]) -> float:
        vals = []
        try:
            ctrl = make_controller(kind, model=model, plant=plant, options=options)
            for s in range(seed, seed + seeds):  # one controller, a closed loop per seed
                traj = simulate(plant, ctrl, ref, horizon, seed=s)
                if not traj.ok:
                    return math.inf
                vals.append(float(traj.metrics(skip=skip)["overall"]["steady_rmse"]))
        except IDDCError:
            return math.inf
        val = float(np.mean(vals))
        return val if math.isfinite(val) else math.inf

    points = [{**base, **dict(c)} for c in candidates]
    for _ in range(trials - 1 if space or choices else 0):  # in order: same for any workers
        point = _sample(space, choices, rng)
        if "c" in point:
            point["c"] = sign * point["c"]
        points.append({**base, **point})
    default = score(dict(base))  # alone: it compiles the program every trial runs
    results: list[tuple[dict[str, Any], float]] = [(dict(base), default)]
    x64 = x64_enabled()  # the caller's (thread-local) 64-bit mode, in every thread
    pure = can_compile(plant, np.dtype(np.float64 if x64 else np.float32))
    if workers == 1 or len(points) < 2 or not pure:
        results += [(options, score(options)) for options in points]
    else:
        from concurrent.futures import ThreadPoolExecutor

        def trial(options: dict[str, Any]) -> float:
            import jax

            with jax.enable_x64(x64):
                return score(options)

        with ThreadPoolExecutor(min(workers, len(points))) as pool:
            results += list(zip(points, pool.map(trial, points), strict=True))
    best, best_score = min(results, key=lambda r: r[1])
    return TuneResult(kind=kind, best=best, score=best_score, default=default, seed=seed,
                      trials=results, seconds=time.perf_counter() - t0, seeds=seeds)  # fmt: skip
