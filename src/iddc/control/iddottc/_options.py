"""IDDOTTC's options checked at construction: each bad value raises ParameterError
naming it and what was expected (a wrong type a ParameterTypeError, also a TypeError).

The scalar options are checked against the shared constraint table
(:data:`iddc.control._validation.IDDOTTC`, whose shared names — ``residual_filter``,
``memory``, ``iterations`` — mean and are checked the same in every controller);
``c`` and ``eps``, per channel and per agent, and the model are checked here."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..._errors import ParameterError
from .._adaptation import check_adaptation
from .._validation import IDDOTTC as PARAMETERS
from .._validation import validate
from ._compensation import BIAS_FILTERS

__all__ = ["check_dtype", "check_options"]


def check_dtype(dtype: Any) -> Any:
    """``dtype`` as a JAX dtype; a ParameterError unless it is a floating dtype
    (``float32``, ``float64``, ``float16``, ``bfloat16``)."""
    import jax.numpy as jnp

    try:
        dt = jnp.dtype(dtype)
    except TypeError:
        dt = None
    if dt is None or not jnp.issubdtype(dt, jnp.floating):
        raise ParameterError(
            f"dtype must be a floating dtype (float32, float64, float16, bfloat16); got {dtype!r}"
        )
    return dt


def check_options(
    model: Any, *, beta: Any, c: Any, eps: Any, feedback: Any, norm: Any, alpha_grid: Any,
    alpha_refine: Any, iterations: Any, rcond: Any, norm_iterations: Any,
    compensation: Any, residual_filter: Any, memory: Any, noise_weight: Any,
    adaptation: Any, forgetting: Any, adapt_rate: Any, chunk_size: Any,
) -> tuple[float, np.ndarray, np.ndarray]:  # fmt: skip
    """Raise ParameterError for the first bad option; return β, ``c`` as (m,) and
    ``eps`` as (N,) float arrays."""
    for attr in ("graph", "n", "m", "local", "u_lower", "u_upper"):
        if not hasattr(model, attr):
            raise ParameterError(
                f"model must provide graph, n, m, u_lower, u_upper and local(y, phi, u) "
                f"(an iddc Model or Plant); {type(model).__name__} has no {attr!r}"
            )
    graph = model.graph
    n_agents, m = graph.n_agents, int(model.m)
    checked = validate("IDDOTTC", {
        "beta": beta, "feedback": feedback, "norm": norm, "alpha_grid": alpha_grid,
        "alpha_refine": alpha_refine, "iterations": iterations, "rcond": rcond,
        "norm_iterations": norm_iterations, "compensation": compensation,
        "residual_filter": residual_filter, "memory": memory, "noise_weight": noise_weight,
        "adaptation": adaptation, "forgetting": forgetting, "adapt_rate": adapt_rate,
        "chunk_size": chunk_size,
    }, PARAMETERS)  # fmt: skip
    beta_v = float(checked["beta"])
    c_arr = _real_array(c, (m,))
    if c_arr is None or not np.all((np.abs(c_arr) > 0) & (np.abs(c_arr) < 1)):
        raise ParameterError(
            f"c must be a scalar or {m} values with 0 < |c_j| < 1 (eq. 33); got {c!r}"
        )
    eps_arr = _real_array(eps, (n_agents,))
    if eps_arr is None or not np.all(np.isfinite(eps_arr) & (eps_arr > 0)):
        raise ParameterError(
            f"eps must be a scalar or ({n_agents},) array of tolerances > 0; got {eps!r}"
        )
    if noise_weight is not None and compensation not in BIAS_FILTERS:
        raise ParameterError(
            f"noise_weight={noise_weight!r} weights the feedback by the bias filter's "
            f"gain: it needs compensation={' or '.join(map(repr, BIAS_FILTERS))} "
            f"(got {compensation!r})"
        )
    check_adaptation(adaptation, model, forgetting, adapt_rate)
    return beta_v, c_arr, eps_arr


def _real_array(v: Any, shape: tuple[int, ...]) -> np.ndarray | None:
    """``v`` (a real scalar or an array of ``shape``) as a float array of ``shape``."""
    try:
        arr = np.asarray(v)
    except (TypeError, ValueError):
        return None
    if arr.dtype.kind not in "iuf" or arr.ndim > 1 or arr.size not in (1, int(np.prod(shape))):
        return None
    return np.broadcast_to(arr.astype(float), shape).copy()
