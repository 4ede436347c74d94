"""Run-folder helpers of :func:`iddc.runs.run_pipeline`: each controller's options
and the background compilation of every closed loop while the model trains."""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from ._errors import IDDCError
from .config import RunConfig

__all__ = ["controller_options", "monitor_options", "precompile"]


def controller_options(config: RunConfig, spec: Any) -> dict[str, Any]:
    """The controller's keyword options: IDDOTTC gets the suite plant's suggested c
    (unless set) and its config name as label."""
    from . import benchmarks

    options = dict(spec.options)
    if spec.kind == "iddottc":
        if "c" not in options and config.plant.name is not None:
            options["c"] = benchmarks.info(config.plant.name).c
        options["label"] = spec.name
    return options


def monitor_options(options: dict[str, Any]) -> dict[str, Any]:
    """The Theorem 2 monitor's β and norm for an IDDOTTC run with these options."""
    return {"beta": float(options.get("beta", 0.5)), "norm": str(options.get("norm", "global"))}


def precompile(config: RunConfig, plant: Any, ref: np.ndarray) -> list[threading.Thread]:
    """Compile every closed loop (and the Theorem 2 monitor) in two background threads,
    with an untrained model of the configured architecture, while the main thread
    fits the model.

    Programs depend on shapes, not values (a model is a pytree of parameter leaves),
    so the real runs afterwards find them compiled; on two cores this hides most of
    the compilation behind the fit. Failures here are ignored: the real stage meets
    (and reports) them again.
    """
    from .control._registry import make_controller
    from .control.iddottc import theorem2_monitor
    from .model import Model
    from .simulation import simulate

    try:
        model = Model.untrained(
            plant.graph, plant.n, plant.m, u_bounds=(plant.u_lower, plant.u_upper),
            hidden=tuple(config.model.hidden), activation=config.model.activation,
        )  # fmt: skip
    except IDDCError:
        return []
    from .tuning import base_options

    def warm_options(spec: Any) -> dict[str, Any]:  # the tuned runs' program, if tuned
        options = controller_options(config, spec)
        if config.tune.enabled and spec.kind in config.tune.kinds:
            options = base_options(spec.kind, options)
        return options

    specs = [(spec, warm_options(spec)) for spec in config.controllers]

    def work(group: list[tuple[Any, dict[str, Any]]]) -> None:
        for spec, options in group:
            try:
                ctrl = make_controller(spec.kind, model=model, plant=plant, options=options)
                traj = simulate(plant, ctrl, ref, config.steps, seed=config.seed)
                if spec.kind == "iddottc" and config.monitor and traj.steps == config.steps:
                    theorem2_monitor(plant, traj, **monitor_options(options))
            except Exception:
                pass

    heavy = [s for s in specs if s[0].kind == "iddottc"]
    # the feed-forward law runs IDDOTTC's program for Û*: compiled last, so that the
    # heavy thread has compiled that program by then (two threads compiling one
    # program both pay for it)
    light = sorted((s for s in specs if s[0].kind != "iddottc"),
                   key=lambda s: s[0].kind == "feedforward")  # fmt: skip
    threads = [threading.Thread(target=work, args=(g,), daemon=True) for g in (heavy, light) if g]
    for thread in threads:
        thread.start()
    return threads
