"""One validation layer for the controllers' hyper-parameters.

Each controller states its parameters' constraints once, in a table (name →
constraint, in the spirit of scikit-learn's ``_parameter_constraints``), and checks
its keyword arguments with :func:`validate`. A value out of range raises
:class:`~iddc.ParameterError`; a value of the wrong *type* (a string where a number
is expected, a bool or a float where an integer is) raises
:class:`~iddc._errors.ParameterTypeError`, which is both a ``ParameterError`` and a
``TypeError``. Every message names the owner, the parameter, its value and what was
expected, e.g. ``MFAC: eta must be a real number in (0, 2]; got 3.0``.

Names shared by several controllers have one entry here (:data:`SHARED`), so that
e.g. ``residual_filter`` means, and is checked, the same everywhere; :data:`IDDOTTC`
is the table of the paper's law's scalar options.

Examples
--------
>>> table = {"beta": Real(0.0, note="eq. 42"), "horizon": Integer(min=1),
...          "solver": OneOf(("gauss-newton", "rti"))}
>>> validate("MPC", {"beta": 0.5, "horizon": 3, "solver": "rti"}, table)
{'beta': 0.5, 'horizon': 3, 'solver': 'rti'}
>>> validate("MPC", {"horizon": True}, table)
Traceback (most recent call last):
...
iddc._errors.ParameterTypeError: MPC: horizon must be an integer >= 1; got True
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._errors import ParameterError, ParameterTypeError
from ._adaptation import ADAPTATIONS

__all__ = [
    "IDDOTTC",
    "SHARED",
    "Boolean",
    "Components",
    "Constraint",
    "Integer",
    "OneOf",
    "Real",
    "validate",
]


class Constraint:
    """What a parameter may be: ``check(name, value)`` returns the value, normalised
    (a float, an int, ...), or raises."""

    def check(self, name: str, value: Any) -> Any:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(frozen=True)
class Real(Constraint):
    """A real number in an interval; ``closed`` says which ends belong to it.

    ``Real(0, 2, closed="right")`` is (0, 2]; ``allow_inf`` lets an open-ended
    interval take ±inf itself (a threshold that is off); ``allow_none`` lets the
    option be None (a feature that is off); ``note`` is added to the message
    (``"eq. 42"``).
    """

    low: float = -math.inf
    high: float = math.inf
    closed: str = "neither"  # "neither", "left", "right", "both"
    allow_inf: bool = False
    note: str = ""
    allow_none: bool = False

    def _interval(self) -> str:
        left = "[" if self.closed in ("left", "both") else "("
        right = "]" if self.closed in ("right", "both") else ")"
        text = f"real number in {left}{_fmt(self.low)}, {_fmt(self.high)}{right}"
        return f"{text} ({self.note})" if self.note else text

    def describe(self) -> str:
        return ("None or a " if self.allow_none else "a ") + self._interval()

    def check(self, name: str, value: Any) -> float | None:
        if value is None and self.allow_none:
            return None
        if isinstance(value, bool | str | bytes) or np.ndim(value) != 0:
            raise ParameterTypeError(f"{name} must be {self.describe()}; got {value!r}")
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ParameterTypeError(f"{name} must be {self.describe()}; got {value!r}") from None
        if math.isnan(v) or (math.isinf(v) and not self.allow_inf):
            raise ParameterError(f"{name} must be a finite {self._interval()}; got {v!r}")
        low_ok = v >= self.low if self.closed in ("left", "both") else v > self.low
        high_ok = v <= self.high if self.closed in ("right", "both") else v < self.high
        if not (low_ok and high_ok):
            raise ParameterError(f"{name} must be {self.describe()}; got {v!r}")
        return v


@dataclass(frozen=True)
class Integer(Constraint):
    """An integer (not a bool, not a float) ``>= min`` (and ``<= max``); ``None`` too
    where ``allow_none``."""

    min: int = 1
    max: int | None = None
    allow_none: bool = False

    def describe(self) -> str:
        text = f"an integer >= {self.min}" if self.max is None else (
            f"an integer in [{self.min}, {self.max}]"
        )
        return f"None or {text}" if self.allow_none else text

    def check(self, name: str, value: Any) -> int | None:
        if value is None and self.allow_none:
            return None
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise ParameterTypeError(f"{name} must be {self.describe()}; got {value!r}")
        if value < self.min or (self.max is not None and value > self.max):
            raise ParameterError(f"{name} must be {self.describe()}; got {value!r}")
        return int(value)


@dataclass(frozen=True)
class OneOf(Constraint):
    """One of ``choices`` (strings compared with ``==``, other choices by identity,
    so that ``None`` is not ``0`` and ``True`` is not ``1``)."""

    choices: tuple[Any, ...]

    def check(self, name: str, value: Any) -> Any:
        for c in self.choices:
            if value is c or (isinstance(value, str) and isinstance(c, str) and value == c):
                return c
        raise ParameterError(f"{name} must be one of {list(self.choices)!r}; got {value!r}")


@dataclass(frozen=True)
class Boolean(Constraint):
    """``True`` or ``False`` (a numpy bool too; not 0 or 1, not a string)."""

    def check(self, name: str, value: Any) -> bool:
        if not isinstance(value, bool | np.bool_):
            raise ParameterTypeError(f"{name} must be True or False; got {value!r}")
        return bool(value)


@dataclass(frozen=True)
class Components(Constraint):
    """A finite number ``> low`` (``>= low`` with ``closed=True``) for every component,
    or ``size`` of them (one per component): returns a float (size,) array."""

    size: int
    low: float = 0.0
    closed: bool = False

    def check(self, name: str, value: Any) -> np.ndarray:
        bound = f">= {_fmt(self.low)}" if self.closed else f"> {_fmt(self.low)}"
        message = (
            f"{name} must be a finite number {bound} or {self.size} such numbers (one per "
            f"component); got {value!r}"
        )
        if isinstance(value, bool | str | bytes):
            raise ParameterTypeError(message)
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ParameterTypeError(message) from None
        ok = (
            arr.shape in ((), (self.size,))
            and bool(np.all(np.isfinite(arr)))
            and bool(np.all(arr >= self.low) if self.closed else np.all(arr > self.low))
        )
        if not ok:
            raise ParameterError(message)
        return np.broadcast_to(arr, (self.size,)).astype(float).copy()


def validate(owner: str, params: Mapping[str, Any], table: Mapping[str, Constraint]) -> dict:
    """Check ``params`` against ``table``; return the normalised values by name.

    A name the table does not know is a :class:`~iddc._errors.ParameterTypeError`
    (as Python's own unexpected keyword argument would be); the messages start with
    ``owner`` (the controller's class name).
    """
    unknown = sorted(set(params) - set(table))
    if unknown:
        raise ParameterTypeError(
            f"{owner} got unexpected keyword argument(s) {unknown}; valid: {sorted(table)}"
        )
    out = {}
    for name, value in params.items():
        try:
            out[name] = table[name].check(name, value)
        except ParameterError as exc:
            raise type(exc)(f"{owner}: {exc}") from None
    return out


def _fmt(x: float) -> str:
    if math.isinf(x):
        return "inf" if x > 0 else "-inf"
    return f"{x:g}"


#: One entry per name that several controllers take (one meaning, one check).
SHARED: dict[str, Constraint] = {
    "iterations": Integer(min=1),
    "residual_filter": Real(0.0, 1.0, closed="left"),
    "memory": Real(1.0),
    "bias_filter": Real(0.0, 1.0, closed="left"),
}

#: IDDOTTC's scalar options (``c``, ``eps`` and ``noise_std`` are per channel or per
#: agent and are checked by the law itself), for ``validate("IDDOTTC", ..., IDDOTTC)``.
IDDOTTC: dict[str, Constraint] = {
    "beta": Real(0.0, note="eq. 42"),
    "feedback": OneOf(("predicted", "measured")),
    "norm": OneOf(("global", "local")),
    "alpha_grid": Integer(min=2),
    "alpha_refine": Integer(min=0),
    "iterations": SHARED["iterations"],
    "rcond": Real(0.0, 1.0),
    "norm_iterations": Integer(min=1),
    "compensation": OneOf((None, "residual", "kalman", "trend")),
    "residual_filter": SHARED["residual_filter"],
    "memory": SHARED["memory"],
    "noise_weight": Real(0.0, allow_none=True),
    "adaptation": OneOf((None, *ADAPTATIONS)),
    "forgetting": Real(0.5, 1.0, closed="right"),
    "adapt_rate": Real(0.0, 1.0),
    "chunk_size": Integer(min=1, allow_none=True),
    "record_matrices": Boolean(),
}
