"""The one pipeline: excite → fit → controllers → closed loops → metrics → monitor.

Every entry point builds its runs through these functions: ``iddc run``
(:mod:`iddc.runs`, which caches each stage in a run folder), sweeps
(:mod:`iddc.sweep`, one cell per controller), ``iddc bench`` (:mod:`iddc.bench`), the
robustness protocol (``benchmarks/``) and the single-process run of ``iddc deploy``.
A default (IDDOTTC's suggested c for a suite plant, a controller's label, which
peers are tuned) therefore lives in exactly one place, here.

A *cell* is a resolved :class:`~iddc.config.RunConfig`: plant, reference, data,
model, controllers, metrics, tuning and monitor settings. :func:`run_cell` runs it
whole; the stage functions (:func:`record_data`, :func:`fit_model`,
:func:`controller_options`, :func:`tuned_options`, :func:`build_controller`,
:func:`close_loop`, :func:`evaluate`) are the same steps one at a time, for callers
that store or share what a stage produced (a run folder resumes from it; a sweep
shares one data set and model between the cells of a group).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

import numpy as np

from ._errors import ConfigError, IDDCError, ParameterError
from .config import ControllerSpec, RunConfig

__all__ = [
    "CellResult",
    "build_controller",
    "build_reference",
    "close_loop",
    "controller_options",
    "evaluate",
    "fit_model",
    "needs_model",
    "plant_identity",
    "record_data",
    "run_cell",
    "start_options",
    "tuned_options",
]


@dataclasses.dataclass(frozen=True)
class CellResult:
    """What :func:`run_cell` produced.

    Attributes
    ----------
    plant : the plant the loops ran on.
    reference : (T + 2, N, n) Y*.
    dataset : the recorded excitation (Phase A), or None when no controller needs a
        model and none was given.
    model : the fitted per-agent model (Phase B), or None likewise.
    trajectories : controller name → :class:`~iddc.Trajectory`.
    metrics : controller name → metrics dict (:meth:`Trajectory.metrics`, plus
        ``tuned_options`` for a tuned peer and ``theorem2_fraction`` for a monitored
        IDDOTTC run).
    monitors : controller name → :class:`~iddc.Theorem2Report`, for the IDDOTTC
        runs when the config's ``monitor`` is on.
    tuned : controller name → the options a tuned peer ran with.
    """

    plant: Any
    reference: np.ndarray
    dataset: Any
    model: Any
    trajectories: dict[str, Any]
    metrics: dict[str, dict[str, Any]]
    monitors: dict[str, Any]
    tuned: dict[str, dict[str, Any]]


def build_reference(config: RunConfig, plant: Any) -> np.ndarray:
    """The reference (T + 2, N, n) the config asks for: the suite plant's default,
    a sine within the output box for a user plant, or one of :mod:`iddc.reference`'s
    shapes with the config's options."""
    from . import benchmarks, reference

    spec, T = config.reference, config.steps
    N, n = plant.n_agents, plant.n
    if spec.kind == "default":
        if config.plant.name is not None:
            opts = {k: v for k, v in config.plant.options.items() if k in ("n_agents",)}
            return benchmarks.default_reference(config.plant.name, T, **opts)
        amp = 0.3 * np.minimum(np.abs(plant.y_lower), np.abs(plant.y_upper)).min()
        return reference.sine(T, N, n, amplitude=float(amp), period=50.0, phase_step=0.5)
    fn = getattr(reference, spec.kind)
    try:
        return fn(T, N, n, **spec.options)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"reference: {spec.kind}({spec.options}) failed: {exc}") from None


def plant_identity(config: RunConfig, base: Path | None) -> dict[str, Any]:
    """What identifies the config's plant for caching: its spec, plus the content
    hash of a user plant file (an edited file is a new plant)."""
    ident: dict[str, Any] = config.plant.model_dump(mode="json")
    if config.plant.file is not None:
        p = Path(config.plant.file)
        p = p if p.is_absolute() or base is None else base / p
        if p.is_file():
            ident["file_sha256"] = hashlib.sha256(p.read_bytes()).hexdigest()
    return ident


def needs_model(config: RunConfig) -> bool:
    """Whether any of the config's controllers uses the learned model."""
    from .control._registry import CONTROLLERS

    return any(CONTROLLERS[c.kind][1] for c in config.controllers)


def record_data(config: RunConfig, plant: Any) -> Any:
    """Phase A: excite the plant as ``config.data`` says and record the data set."""
    from .data import excite

    spec = config.data
    try:
        return excite(plant, spec.steps, signal=spec.signal, seed=config.seed,
                      amplitude=spec.amplitude, **spec.options)  # fmt: skip
    except ParameterError as exc:
        raise ConfigError(f"data: {exc}") from None


def fit_model(config: RunConfig, dataset: Any, *, quiet: bool = True) -> Any:
    """Phase B: one network per agent, with ``config.model``'s architecture and
    training settings."""
    from .model import fit

    spec = config.model.model_dump()
    spec["hidden"] = tuple(spec["hidden"])
    spec["lags"] = tuple(config.model.lags)  # left out of the dump when (1, 1)
    return fit(dataset, seed=config.seed, quiet=quiet, **spec)


def controller_options(config: RunConfig, spec: ControllerSpec) -> dict[str, Any]:
    """The keyword options ``spec``'s controller is built with: its own, plus, for
    IDDOTTC, the suite plant's suggested c (unless set) and the spec's name as
    label. This is the only place those defaults are filled in."""
    from . import benchmarks

    options = dict(spec.options)
    if spec.kind == "iddottc":
        if "c" not in options and config.plant.name is not None:
            options["c"] = benchmarks.info(config.plant.name).c
        options["label"] = spec.name
    return options


def is_tuned(config: RunConfig, spec: ControllerSpec) -> bool:
    """Whether the config tunes this controller before it runs."""
    return config.tune.enabled and spec.kind in config.tune.kinds


def start_options(config: RunConfig, spec: ControllerSpec) -> dict[str, Any]:
    """The options ``spec``'s controller is built with before any tuning:
    :func:`controller_options`, where a tuned peer's search starts (the program its
    tuned runs use)."""
    options = controller_options(config, spec)
    if is_tuned(config, spec):
        from .tuning import base_options

        options = base_options(spec.kind, options)
    return options


def untrained_model(config: RunConfig, plant: Any) -> Any:
    """An untrained model of ``config.model``'s architecture for ``plant``: the
    shapes (hence the programs) of the fitted one, before it exists."""
    from .model import Model

    return Model.untrained(
        plant.graph, plant.n, plant.m, u_bounds=(plant.u_lower, plant.u_upper),
        hidden=tuple(config.model.hidden), activation=config.model.activation,
        lags=tuple(config.model.lags),
    )  # fmt: skip


def tuned_options(
    config: RunConfig, spec: ControllerSpec, plant: Any, reference: np.ndarray, model: Any,
) -> dict[str, Any]:  # fmt: skip
    """The result of tuning ``spec``'s controller (:func:`iddc.tune`): a JSON-ready
    dict whose ``"best"`` holds the options it runs with. The options the spec sets
    stay fixed; the search runs ``config.tune.trials`` closed loops on the tuning
    seed."""
    from .tuning import tune

    options = controller_options(config, spec)
    res = tune(
        spec.kind, plant, reference, model=model, steps=config.steps,
        base={k: v for k, v in options.items() if k != "label"},
        trials=config.tune.trials, skip=config.metrics.skip, fixed=set(spec.options),
        seeds=config.tune.seeds,
    )  # fmt: skip
    return res.to_dict()


def build_controller(
    config: RunConfig, spec: ControllerSpec, *, model: Any, plant: Any,
    options: dict[str, Any] | None = None,
) -> Any:  # fmt: skip
    """The controller of ``spec`` (with ``options`` in place of
    :func:`controller_options` when given, e.g. tuned ones); a bad option's value
    or type is a :class:`~iddc.ConfigError` naming the controller."""
    from .control._registry import make_controller

    if options is None:
        options = controller_options(config, spec)
    try:
        return make_controller(spec.kind, model=model, plant=plant, options=options)
    except (IDDCError, TypeError, ValueError) as exc:
        i = next((j for j, c in enumerate(config.controllers) if c.name == spec.name), None)
        where = f"controllers[{i}] ({spec.name})" if i is not None else spec.name
        raise ConfigError(f"{where}: {exc}") from None


def close_loop(
    config: RunConfig, plant: Any, controller: Any, reference: np.ndarray, *,
    plant_change: Any = None,
) -> Any:  # fmt: skip
    """The closed loop of ``config.steps`` steps with the config's seed."""
    from .simulation import simulate

    return simulate(plant, controller, reference, config.steps, seed=config.seed,
                    plant_change=plant_change)  # fmt: skip


def evaluate(
    config: RunConfig, spec: ControllerSpec, plant: Any, trajectory: Any
) -> tuple[dict[str, Any], Any]:
    """``(metrics, monitor report or None)`` of one closed loop: the tracking
    metrics with ``config.metrics``' skip and δ, and, for an IDDOTTC run when
    ``config.monitor`` is on and the run recorded its blocks, the Theorem 2 monitor
    (its β and norm come from the trajectory's record of the controller)."""
    metrics = trajectory.metrics(skip=config.metrics.skip, delta=config.metrics.delta)
    report = None
    if wants_monitor(config, spec, plant) and "gain" in trajectory.diagnostics:
        from .monitor import theorem2_monitor

        report = theorem2_monitor(plant, trajectory)
        metrics["theorem2_fraction"] = report.fraction
    return metrics, report


def wants_monitor(config: RunConfig, spec: ControllerSpec, plant: Any = None) -> bool:
    """Whether the Theorem 2 monitor runs on this controller's loop (never on a
    black-box plant: its δ_c needs the true Jacobians; nor on agents with lags or a
    time-varying plant: the theorem is stated for first-order, time-invariant ones)."""
    from .monitor import applies_to

    return spec.kind == "iddottc" and config.monitor and (plant is None or applies_to(plant))


def run_cell(
    config: RunConfig,
    *,
    base: Path | None = None,
    plant: Any = None,
    reference: np.ndarray | None = None,
    dataset: Any = None,
    model: Any = None,
    tuned: dict[str, dict[str, Any]] | None = None,
    plant_change: Any = None,
    quiet: bool = True,
) -> CellResult:
    """Run one cell: excite, fit, then every controller's closed loop, metrics and
    monitor.

    Parameters
    ----------
    config : the resolved cell.
    base : the folder a user plant file's relative path is resolved against.
    plant, reference : the plant and reference to use instead of building them from
        the config (a sweep's topology, a protocol's perturbed plant).
    dataset, model : a data set and fitted model to reuse (the cells of a sweep group
        share them); built from the config when not given and needed.
    tuned : controller name → options to run with instead of tuning or the spec's
        own (a protocol that tunes once for several cells).
    plant_change : ``(step, plant)``: the true plant is replaced at that step.
    """
    from .config import load_plant

    plant = plant if plant is not None else load_plant(config.plant, base)
    reference = reference if reference is not None else build_reference(config, plant)
    if model is None and needs_model(config):
        dataset = dataset if dataset is not None else record_data(config, plant)
        model = fit_model(config, dataset, quiet=quiet)
    given = dict(tuned or {})
    trajectories: dict[str, Any] = {}
    metrics: dict[str, dict[str, Any]] = {}
    monitors: dict[str, Any] = {}
    chosen: dict[str, dict[str, Any]] = {}
    for spec in config.controllers:
        options = None
        if spec.name in given:
            options = {**given[spec.name], **_label(config, spec)}
            chosen[spec.name] = given[spec.name]
        elif is_tuned(config, spec):
            best = tuned_options(config, spec, plant, reference, model)["best"]
            options = {**best, **_label(config, spec)}
            chosen[spec.name] = best
        ctrl = build_controller(config, spec, model=model, plant=plant, options=options)
        traj = close_loop(config, plant, ctrl, reference, plant_change=plant_change)
        m, report = evaluate(config, spec, plant, traj)
        if spec.name in chosen:
            m["tuned_options"] = chosen[spec.name]
        trajectories[spec.name], metrics[spec.name] = traj, m
        if report is not None:
            monitors[spec.name] = report
    return CellResult(plant=plant, reference=reference, dataset=dataset, model=model,
                      trajectories=trajectories, metrics=metrics, monitors=monitors,
                      tuned=chosen)  # fmt: skip


def _label(config: RunConfig, spec: ControllerSpec) -> dict[str, Any]:
    """The label entry of :func:`controller_options` (kept when options are replaced
    by tuned ones)."""
    opts = controller_options(config, spec)
    return {"label": opts["label"]} if "label" in opts else {}
