"""Controllers by name, for configs, the CLI and the benchmark."""

from __future__ import annotations

from typing import Any

from .._errors import ParameterError
from ._base import Controller

__all__ = ["CONTROLLERS", "make_controller"]

#: kind -> (one-line description, needs a learned model)
CONTROLLERS: dict[str, tuple[str, bool]] = {
    "iddottc": ("the paper's law (IDDOTTC), eqs. (32)-(50)", True),
    "feedforward": ("U = Û*, the model's reference input only", True),
    "one_step": ("one-step inverse of the model at the measured state", True),
    "mpc": ("offset-free nonlinear MPC on the model, per agent", True),
    "mfac": ("compact-form dynamic-linearisation MFAC (Hou), model-free", False),
    "pid": ("discrete PID per agent and channel, with anti-windup", False),
    "oracle": ("one-step inverse of the true plant (the limit)", False),
}


def make_controller(
    kind: str, *, model: Any, plant: Any, options: dict[str, Any] | None = None
) -> Controller:
    """Build a controller of ``kind`` from its keyword options.

    ``model`` is the learned model (used by the model-based kinds), ``plant`` the
    true plant (used by the oracle, and for the input box of the model-free ones).
    ``iddottc`` takes ``preset="paper"`` or ``"plus"`` (:meth:`IDDOTTC.paper`,
    :meth:`IDDOTTC.plus`; the other options override the preset's).
    Unknown kinds and unknown or bad options raise :class:`ParameterError`.
    """
    from .baselines import MFAC, MPC, PID, FeedForward, OneStepInverse, Oracle
    from .iddottc import IDDOTTC

    options = dict(options or {})
    label = options.pop("label", None)
    preset = options.pop("preset", None) if kind == "iddottc" else None
    presets = {None: IDDOTTC, "paper": IDDOTTC.paper, "plus": IDDOTTC.plus}
    if preset not in presets:
        raise ParameterError(f"iddottc preset must be 'paper' or 'plus'; got {preset!r}")
    factories = {
        "iddottc": lambda: presets[preset](model, **options, **({"label": label} if label else {})),
        "feedforward": lambda: FeedForward(model, **options),
        "one_step": lambda: OneStepInverse(model, **options),
        "mpc": lambda: MPC(model, **options),
        "mfac": lambda: MFAC(plant, **options),
        "pid": lambda: PID(plant, **options),
        "oracle": lambda: Oracle(plant, **options),
    }
    if kind not in factories:
        raise ParameterError(f"unknown controller {kind!r}; valid: {sorted(factories)}")
    try:
        return factories[kind]()
    except ParameterError:
        raise
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"controller {kind!r}: {exc}") from None
