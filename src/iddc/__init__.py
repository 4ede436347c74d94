"""iddc: decentralised, data-driven trajectory tracking for nonlinear multi-agent systems.

The pipeline of the paper (IDDOTTC): describe agents on a directed graph
(:class:`Graph`, :class:`Plant`, or a suite plant from :mod:`iddc.benchmarks`),
excite and record (:func:`excite` -> :class:`Dataset`), fit one network per agent
(:func:`fit` -> :class:`Model`), close the loop (:func:`simulate` with
:class:`IDDOTTC` or a baseline -> :class:`Trajectory`), and measure
(:meth:`Trajectory.metrics`, :func:`theorem2_monitor`).

The public names below are loaded lazily, so ``import iddc`` is cheap; JAX is
imported on first use of a name that needs it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

_EXPORTS: dict[str, str] = {
    # graph, plant, reference, data, model
    "Graph": "iddc.graph",
    "Plant": "iddc.plant",
    "Dataset": "iddc.data",
    "excite": "iddc.data",
    "RichnessWarning": "iddc.data",
    "Model": "iddc.model",
    "fit": "iddc.model",
    # control
    "Controller": "iddc.control._base",
    "Observation": "iddc.control._base",
    "IDDOTTC": "iddc.control.iddottc",
    "theorem2_monitor": "iddc.monitor",
    "Theorem2Report": "iddc.monitor",
    "run_cell": "iddc.pipeline",
    "CellResult": "iddc.pipeline",
    "FeedForward": "iddc.control.baselines",
    "OneStepInverse": "iddc.control.baselines",
    "Oracle": "iddc.control.baselines",
    "MFAC": "iddc.control.baselines",
    "MPC": "iddc.control.baselines",
    "PID": "iddc.control.baselines",
    "make_controller": "iddc.control._registry",
    # closed loop and results
    "simulate": "iddc.simulation",
    "Loop": "iddc.loop",
    "use_compilation_cache": "iddc._runtime",
    "prefer_fast_compilation": "iddc._runtime",
    "tune": "iddc.tuning",
    "TuneResult": "iddc.tuning",
    "Trajectory": "iddc.trajectory",
    "tracking_metrics": "iddc.metrics",
    # errors and status
    "IDDCError": "iddc._errors",
    "GraphError": "iddc._errors",
    "ShapeError": "iddc._errors",
    "BoundsError": "iddc._errors",
    "PlantError": "iddc._errors",
    "ParameterError": "iddc._errors",
    "ParameterTypeError": "iddc._errors",
    "DataError": "iddc._errors",
    "ModelError": "iddc._errors",
    "ConfigError": "iddc._errors",
    "Status": "iddc._errors",
}
_SUBMODULES = ("benchmarks", "reference", "data", "model", "control", "config", "runs",
               "plotting", "report", "metrics", "monitor", "pipeline")  # fmt: skip

__all__ = [
    "IDDOTTC",
    "MFAC",
    "MPC",
    "PID",
    "BoundsError",
    "CellResult",
    "ConfigError",
    "Controller",
    "DataError",
    "Dataset",
    "FeedForward",
    "Graph",
    "GraphError",
    "IDDCError",
    "Loop",
    "Model",
    "ModelError",
    "Observation",
    "OneStepInverse",
    "Oracle",
    "ParameterError",
    "ParameterTypeError",
    "Plant",
    "PlantError",
    "RichnessWarning",
    "ShapeError",
    "Status",
    "Theorem2Report",
    "Trajectory",
    "TuneResult",
    "benchmarks",
    "excite",
    "fit",
    "make_controller",
    "prefer_fast_compilation",
    "reference",
    "run_cell",
    "simulate",
    "theorem2_monitor",
    "tracking_metrics",
    "tune",
    "use_compilation_cache",
]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    if name in _SUBMODULES:
        return importlib.import_module(f"iddc.{name}")
    raise AttributeError(f"module 'iddc' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*__all__, *_SUBMODULES, "__version__"])


if TYPE_CHECKING:  # pragma: no cover
    from . import benchmarks, reference
    from ._errors import (
        BoundsError,
        ConfigError,
        DataError,
        GraphError,
        IDDCError,
        ModelError,
        ParameterError,
        ParameterTypeError,
        PlantError,
        ShapeError,
        Status,
    )
    from ._runtime import prefer_fast_compilation, use_compilation_cache
    from .control._base import Controller, Observation
    from .control._registry import make_controller
    from .control.baselines import MFAC, MPC, PID, FeedForward, OneStepInverse, Oracle
    from .control.iddottc import IDDOTTC
    from .data import Dataset, RichnessWarning, excite
    from .graph import Graph
    from .loop import Loop
    from .metrics import tracking_metrics
    from .model import Model, fit
    from .monitor import Theorem2Report, theorem2_monitor
    from .pipeline import CellResult, run_cell
    from .plant import Plant
    from .simulation import simulate
    from .trajectory import Trajectory
    from .tuning import TuneResult, tune
