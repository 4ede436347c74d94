"""Robustness experiments: the paper's law and ``plus`` against the baselines.

Conditions, each a variation of a base case (1 % measurement noise, 3,000 excitation
samples, the plant's default reference, no plant change):

=============  ==============================================================
``noise0``     no measurement noise
``noise1``     noise std = 1 % of the reference's range (the base case)
``noise5``     5 % of the range
``data500``    models fitted on 500 samples
``data5000``   models fitted on 5,000 samples
``change``     at half the horizon the plant's input effect steps up by 20 %:
               ``f̃(y, φ, u) = f(y, φ, 0) + 1.2 (f(y, φ, u) − f(y, φ, 0))`` (the
               analogue of the MFAC book's time-varying example; f̃(0) = 0 and
               A2 still hold)
``step``       a step reference: 0.5 × the default reference's amplitude from k = 10
``sine``       one sine of period 40 at 0.6 × the default reference's amplitude
=============  ==============================================================

Every condition runs on every suite plant with several seeds; the result is one
table per condition of steady RMSE (mean over seeds) for ``paper``, ``plus``,
feed-forward, the one-step inverse with and without residual compensation, the MPC,
MFAC, PID and the oracle. The peers are tuned (:func:`iddc.tune` on the tuning seed,
never an evaluation seed): MFAC and PID once per plant and condition, the residual
filter of the one-step inverse and the MPC (horizon, r_du, memory, bias_filter,
estimator: :func:`tune_mpc`)
per fitted model; every cell records the options it ran with.
Used by ``benchmarks/robustness.py``; every cell goes through :func:`iddc.run_cell`.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from iddc import ParameterError
from iddc.config import ControllerSpec, DataSpec, ModelSpec, PlantSpec, RunConfig, TuneSpec
from iddc.pipeline import fit_model, record_data, run_cell

__all__ = [
    "CONDITIONS",
    "MPC_HORIZONS",
    "ROBUST_CONTROLLERS",
    "by_law",
    "merged_cells",
    "robustness",
    "tune_mpc",
]

CONDITIONS: dict[str, dict[str, Any]] = {
    "noise0": {"noise": 0.0},
    "noise1": {},
    "noise5": {"noise": 0.05},
    "data500": {"data_steps": 500},
    "data5000": {"data_steps": 5000},
    "change": {"change": 1.2},
    "step": {"reference": "step"},
    "sine": {"reference": "sine"},
}
_BASE = {"noise": 0.01, "data_steps": 3000, "change": None, "reference": "default"}

#: result label -> the tuned kind whose options it ran with
_TUNED_AS = {"one_step+res": "one_step", "mpc": "mpc", "mfac": "mfac", "pid": "pid"}

#: the MPC horizons tried when it is tuned (each is a program of its own)
MPC_HORIZONS = (1, 3, 10)

ROBUST_CONTROLLERS = (
    "paper", "plus", "feedforward", "one_step", "one_step+res", "mpc", "mfac", "pid", "oracle",
)  # fmt: skip


def tune_mpc(
    plant: Any, ref: np.ndarray, model: Any, *, steps: int, trials: int,
    one_step: dict[str, Any] | None = None, seeds: int = 1,
) -> dict[str, Any]:  # fmt: skip
    """The MPC's best options over :data:`MPC_HORIZONS`: at each horizon ``trials``
    // 2 (at least 1) closed loops of :func:`iddc.tune` (its r_du, memory,
    bias_filter and estimator), the best score over all horizons kept. At H = 1 the
    MPCs that are the one-step inverses are candidates too, so that the MPC's search
    contains the peers it generalises: the plain inverse (no disturbance model, no
    input penalty) and, given ``one_step`` (the one-step inverse's tuned options on
    this model), the compensated one (``estimator="residual"`` with its residual
    filter). ``seeds``: tuning seeds per trial (:func:`iddc.tune`)."""
    from iddc.tuning import tune

    def candidates(h: int) -> list[dict[str, Any]]:
        if h != 1:
            return []
        out: list[dict[str, Any]] = [{"disturbance": False, "r_du": 0.0}]
        if one_step is not None:
            a = float(one_step.get("residual_filter", 0.0))
            out.append({"estimator": "residual", "r_du": 0.0, "bias_filter": a})
        return out

    results = [tune("mpc", plant, ref, model=model, steps=steps, base={"horizon": h},
                    trials=max(1, trials // 2), candidates=candidates(h), seeds=seeds)
               for h in MPC_HORIZONS]  # fmt: skip
    return min(results, key=lambda r: r.score).best


def _reference(kind: str, name: str, steps: int, opts: dict[str, Any]) -> np.ndarray:
    from iddc import benchmarks, reference

    ref = benchmarks.default_reference(name, steps, **opts)
    if kind == "default":
        return ref
    amp = 0.5 * float(np.max(np.abs(ref)))
    _, N, n = ref.shape
    if kind == "step":
        return reference.step(steps, N, n, level=0.5 * amp, at=10)
    return reference.sine(steps, N, n, amplitude=0.6 * amp, period=40.0, phase_step=0.5)


#: result label -> (kind, options, config label): the label of a result table
#: (``one_step+res``) need not be a valid config label
_SPECS: dict[str, tuple[str, dict[str, Any], str]] = {
    "paper": ("iddottc", {"preset": "paper"}, "paper"),
    "plus": ("iddottc", {"preset": "plus"}, "plus"),
    "feedforward": ("feedforward", {}, "feedforward"),
    "one_step": ("one_step", {}, "one_step"),
    "one_step+res": ("one_step", {}, "one_step_res"),
    "mpc": ("mpc", {}, "mpc"),
    "mfac": ("mfac", {}, "mfac"),
    "pid": ("pid", {}, "pid"),
    "oracle": ("oracle", {}, "oracle"),
}


def _cell(name: str, opts: dict[str, Any], seed: int, steps: int, epochs: int,
          data_steps: int, controllers: Sequence[str]) -> RunConfig:  # fmt: skip
    """The pipeline's cell: ``controllers`` (labels of :data:`ROBUST_CONTROLLERS`),
    tuned options given by the protocol (so the cell's own tuning is off), no
    monitor."""
    return RunConfig(
        name="robustness", seed=seed, steps=steps, plant=PlantSpec(name=name, options=opts),
        data=DataSpec(steps=data_steps), model=ModelSpec(epochs=epochs),
        controllers=[ControllerSpec(kind=_SPECS[c][0], label=_SPECS[c][2], **_SPECS[c][1])
                     for c in controllers],
        tune=TuneSpec(enabled=False), monitor=False, figures=[],
    )  # fmt: skip


def robustness(
    *,
    plants: Sequence[str] | None = None,
    conditions: Sequence[str] | None = None,
    seeds: int = 5,
    steps: int = 300,
    epochs: int = 200,
    tune_trials: int = 16,
    controllers: Sequence[str] | None = None,
    tune_seeds: int = 1,
    log: Callable[[str], None] = lambda msg: None,
) -> dict[str, Any]:
    """Run the experiments; returns ``{"cells": [...], "tables": {condition: {plant:
    {controller: mean steady RMSE}}}, "config": {...}}`` (JSON-ready).
    ``controllers``: a subset of :data:`ROBUST_CONTROLLERS` (default all; a peer
    not among them is not tuned). ``tune_seeds``: noise seeds each tuning trial is
    scored on (the same for every peer)."""
    import jax

    from iddc import benchmarks
    from iddc.metrics import recovery_steps
    from iddc.testing import changed_plant
    from iddc.tuning import tune

    plants = list(plants or benchmarks.names())
    conds = list(conditions or CONDITIONS)
    bad = [c for c in conds if c not in CONDITIONS]
    if bad:
        raise ParameterError(f"unknown conditions {bad}; valid: {list(CONDITIONS)}")
    chosen = list(controllers or ROBUST_CONTROLLERS)
    bad = [c for c in chosen if c not in ROBUST_CONTROLLERS]
    if bad:
        raise ParameterError(f"unknown controllers {bad}; valid: {list(ROBUST_CONTROLLERS)}")
    wanted = {_TUNED_AS[c] for c in chosen if c in _TUNED_AS}
    if "mpc" in wanted:
        wanted.add("one_step")  # its tuned filter is a candidate of the MPC's search
    cells: list[dict[str, Any]] = []
    for name in plants:
        opts = {"n_agents": 20} if name == "scalable_ring" else {}
        span = float(np.ptp(benchmarks.default_reference(name, steps, **opts)))
        for cond in conds:
            spec = {**_BASE, **CONDITIONS[cond]}
            plant = benchmarks.make(name, noise_std=spec["noise"] * span, **opts)
            ref = _reference(spec["reference"], name, steps, opts)
            # the peers tuned once per plant and condition on the tuning seed (the
            # one-step inverse per model, below); IDDOTTC's presets are not tuned
            tuned = {k: tune(k, plant, ref, steps=steps, trials=tune_trials,
                             seeds=tune_seeds).best
                     for k in ("mfac", "pid") if k in wanted}  # fmt: skip
            for seed in range(seeds):
                config = _cell(name, opts, seed, steps, epochs, spec["data_steps"], chosen)
                model = fit_model(config, record_data(config, plant))
                if "one_step" in wanted:
                    tuned["one_step"] = tune("one_step", plant, ref, model=model,
                                             steps=steps, trials=tune_trials,
                                             seeds=tune_seeds).best  # fmt: skip
                if "mpc" in wanted:
                    tuned["mpc"] = tune_mpc(
                        plant, ref, model, steps=steps, trials=tune_trials,
                        one_step=tuned["one_step"], seeds=tune_seeds,
                    )  # fmt: skip
                change = None
                if spec["change"] is not None:
                    change = (steps // 2, changed_plant(plant, spec["change"]))
                given = {_SPECS[label][2]: tuned[kind] for label, kind in _TUNED_AS.items()
                         if label in chosen}  # fmt: skip
                res = run_cell(config, plant=plant, reference=ref, model=model, tuned=given,
                               plant_change=change)  # fmt: skip
                for label in chosen:
                    traj = res.trajectories[_SPECS[label][2]]
                    m = res.metrics[_SPECS[label][2]]
                    cells.append({"plant": name, "condition": cond, "seed": seed,
                                  "controller": label, "status": m["status"],
                                  "steady_rmse": m["overall"]["steady_rmse"],
                                  "options": tuned.get(_TUNED_AS.get(label, ""), {})})  # fmt: skip
                    if change is not None and traj.ok:
                        cells[-1]["recovery_steps"] = recovery_steps(
                            traj.error, change[0], skip=steps // 4
                        )
                log(f"{name:14s} {cond:9s} seed {seed}: " + ", ".join(
                    f"{c['controller']} {c['steady_rmse']:.3g}"
                    for c in cells[-len(chosen):]))  # fmt: skip
        # programs are shared within a plant (compile once); a new plant's are new, so
        # the old ones go (a long run otherwise exhausts the memory maps)
        jax.clear_caches()
    return {"cells": cells, "tables": _tables(cells), "config": {
        "plants": plants, "conditions": conds, "seeds": seeds, "steps": steps,
        "epochs": epochs, "controllers": chosen, "tune_seeds": tune_seeds}}  # fmt: skip


def _tables(cells: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, float]]]:
    out: dict[str, dict[str, dict[str, float]]] = {}
    for (cond, plant, ctrl), vals in by_law(cells).items():
        out.setdefault(cond, {}).setdefault(plant, {})[ctrl] = float(np.mean(vals))
    return out


def goal_check(tables: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The issue's goal per plant at 1 % noise: plus ≤ 0.2 × min(MFAC, one-step) and
    ≤ 2 × oracle; paper ≤ feed-forward."""
    out = {}
    for plant, row in tables.get("noise1", {}).items():
        if not {"mfac", "one_step", "plus", "oracle", "paper", "feedforward"} <= set(row):
            continue  # a run of some of the controllers
        best = min(row["mfac"], row["one_step"])
        out[plant] = {
            "plus_vs_best_baseline": row["plus"] / best,
            "plus_vs_oracle": row["plus"] / max(row["oracle"], 1e-300),
            "paper_vs_feedforward": row["paper"] / row["feedforward"],
        }
    return out


def merged_cells(paths: Sequence[Path]) -> list[dict[str, Any]]:
    """The cells of several JSON results of :func:`robustness` (several processes of
    some plants each, or some controllers run again), in the files' order; a later
    file's cell replaces an earlier one of the same plant, condition, seed and
    controller."""
    merged: dict[tuple[str, str, int, str], dict[str, Any]] = {}
    for path in paths:
        for c in json.loads(Path(path).read_text())["cells"]:
            merged[(c["plant"], c["condition"], c["seed"], c["controller"])] = c
    return list(merged.values())


def by_law(cells: list[dict[str, Any]], key: str = "steady_rmse") -> dict[tuple, list[Any]]:
    """(condition, plant, controller) -> the cells' ``key`` of each seed (``recovery_steps``
    of the change condition: None where the error never came back or the run failed)."""
    out: dict[tuple[str, str, str], list[Any]] = defaultdict(list)
    for c in cells:
        if key == "steady_rmse" or c["condition"] == "change":
            out[(c["condition"], c["plant"], c["controller"])].append(c.get(key))
    return out
