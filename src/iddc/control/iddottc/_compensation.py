"""Residual compensation of the model-error bias (beyond the paper, docs/algorithm.md §6).

The paper's law leaves a steady bias: ``Û* ≠ U*`` enters the error as
``F_U (Û* − U*)``, which no gain B removes. With the last measured one-step model
error ``r_i(k) = y_i(k) − f̂_i(x_i(k−1))`` (optionally low-pass filtered,
``r̄(k) = a r̄(k−1) + (1 − a) r(k)``) the reference input is solved against the
corrected target,

    û_i*(k) = argmin_{u ∈ D_u} ‖y_i*(k+1) − r̄_i − f̂_i(y_i*(k), φ_i*(k), u)‖,

so that for a plant = model + slowly varying offset the reference point x̂* is the
true plant's, and the steady error vanishes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import jax
import jax.numpy as jnp

from ..._local import LocalFn
from .._estimator import EstimatorState, estimator_update
from .._solvers import invert_local

if TYPE_CHECKING:
    from ._state import Box, Topology

__all__ = [
    "BIAS_FILTERS",
    "Compensated",
    "compensate",
    "compensated_reference_input",
    "filtered_residual",
]

#: the compensation kinds that run the bias filter (:mod:`iddc.control._estimator`)
BIAS_FILTERS = ("kalman", "trend")


class Compensated(NamedTuple):
    """What the compensation gives the step at k."""

    y_hat: jax.Array  # Ŷ(k): f̂(x(k−1)) + r̄(k−1) (the estimate of k − 1: y(k) is unknown)
    y_law: jax.Array  # what the law reads as y(k): ỹ(k) = f̂(x(k−1)) + d̂(k) ("kalman")
    residual: jax.Array  # r̄(k) (or d̂(k))
    estimator: EstimatorState
    y_kept: jax.Array  # y(k) for the next step's regressors and E(k): ỹ(k) where lost


def compensate(
    kind: str | None,
    k: jax.Array,
    y: jax.Array,
    y_hat: jax.Array,
    f_prev: jax.Array,
    valid: jax.Array,
    residual_prev: jax.Array,
    estimator: EstimatorState,
    *,
    residual_filter: Any,
    memory: Any,
) -> Compensated:
    """The one-step model error ``y(k) − f̂(x(k−1))`` of step k (``kind`` None: off).

    ``"residual"``: :func:`filtered_residual`. ``"kalman"``: the bias filter
    (:mod:`iddc.control._estimator`) on ``z(k) = y(k) − f̂(x(k−1))``; its filtered output
    ``ỹ(k) = f̂(x(k−1)) + d̂(k)`` replaces y(k) as the law's feedback and in (49) (a
    lost sample: the prediction with d̂(k−1)); E(k) and the regressors stay
    measured, as in the paper, except where a sample is lost: there ỹ(k), not the
    runner's held value (``y_kept``). ``"trend"``: the same filter with the bank's
    local-linear-trend members, and the bias predicted for the next sample,
    ``d̂(k) + b̂(k)``, as the one (32) is solved against. At k = 0 nothing is
    estimated.
    """
    residual, y_law, y_kept = residual_prev, y, y
    if kind == "residual":
        residual = jnp.where(
            k >= 1, filtered_residual(y, f_prev, residual_prev, valid, residual_filter),
            residual_prev,
        )  # fmt: skip
    elif kind in BIAS_FILTERS:
        ok = jnp.broadcast_to((valid & (k >= 1))[:, None], y.shape)
        estimator = estimator_update(estimator, y - f_prev, ok, memory=memory)
        # the bias of y(k+1) − f̂(x(k)): d̂(k), with a trend d̂(k) + b̂(k)
        residual = jnp.where(k >= 1, estimator.prediction, residual_prev)
        y_law = jnp.where(k >= 1, f_prev + estimator.d, y)
        y_kept = jnp.where(valid[:, None], y, y_law)
    if kind is not None:  # the prediction with the estimate of k − 1
        y_hat = jnp.where(k >= 1, f_prev + residual_prev, y)
    return Compensated(y_hat, y_law, residual, estimator, y_kept)


def filtered_residual(
    y: jax.Array, y_pred: jax.Array, r_prev: jax.Array, valid: jax.Array, a: float
) -> jax.Array:
    """``r̄(k) = a r̄(k−1) + (1 − a)(y(k) − ŷ(k))``; held where the measurement is invalid."""
    r = a * r_prev + (1.0 - a) * (y - y_pred)
    return jnp.where(valid[:, None], r, r_prev)


def compensated_reference_input(
    fn: LocalFn,
    y_star: jax.Array,
    y_star_next: jax.Array,
    residual: jax.Array,
    u_warm: jax.Array,
    topology: Topology,
    box: Box,
    *,
    iterations: int = 10,
) -> jax.Array:
    """Eq. (32) against ``y*(k+1) − r̄``, warm-started from the uncompensated Û*(k)."""
    phi = topology.neighbours(y_star)
    u, _ = invert_local(
        fn, y_star, phi, y_star_next - residual, box.lo, box.hi, u_warm=u_warm,
        iterations=iterations,
    )  # fmt: skip
    return u
