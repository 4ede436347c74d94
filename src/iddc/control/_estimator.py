"""Noise-aware, offset-free estimation of the model error (beyond the paper).

A controller built on a learned model leaves a steady bias wherever the model is
wrong. A fixed low-pass filter of the one-step residual removes it, but is too slow
without noise and feeds each sample's noise into the input with it. This module
(shared by IDDOTTC's ``compensation="kalman"`` and the MPC's disturbance model)
separates the two per agent i and output row j, from the data, with the
disturbance model of offset-free MPC (Muske & Badgwell 2002; Pannocchia & Rawlings
2003): the one-step model error is a slowly varying bias seen through white noise,

    z(k) = y(k) − f̂(x(k−1))                the measured one-step model error
    z(k) = d(k) + v(k),    d(k) = d(k−1) + w(k),

``v`` white of variance R (sensor noise and the model error's fast part), ``w``
white of variance q (the bias's drift: a plant change, a new operating point).
The filter is

    ν(k) = z(k) − d̂(k−1)                   innovation
    d̂(k) = d̂(k−1) + K ν(k)                 the bias estimate
    ỹ(k) = f̂(x(k−1)) + d̂(k)                the filtered output.

For a fixed gain K the bias error e = d − d̂ obeys ``e(k) = (1 − K)(e(k−1) + w(k)) −
K v(k)``, so at steady state

    Var e = ((1 − K)² q + K² R) / (K (2 − K)),
    S(K) = E[ν²] = Var e + q + R = (q + K² R) / (K (2 − K)) + R,

and the Kalman gain, the K that minimises S, is ``K* = s / (1 + s)`` with
``s = (λ + √(λ² + 4λ)) / 2``, ``λ = q / R`` (s R is the prior variance P⁻, the
positive root of the Riccati equation ``P⁻² − q P⁻ − q R = 0``; the posterior
variance is ``K* R``). With R = 0 (no noise) K* = 1: the residual as it is; with
q = 0 (a constant bias) K* → 0: the bias averaged over ever more samples.

The gain from the data. q and R are not known, and estimating q as a difference
of second moments is ill-conditioned when q ≪ R. Instead a bank of fixed-gain
filters, ``K_m = 2^−m`` for m = 0 … 7, runs beside the one in use, each keeping an
exponentially weighted mean of its squared innovation over ``memory`` steps
(normalised by its weight, so unbiased from the first samples). Since S(K) is
least at K*, the bank's least S is the gain used (the ratio 2 between neighbours
costs at most a few % of error variance, S being flat near its minimum). The gain
is kept ≥ 1/``memory``.

Before any sample every S is 0 and the gain is 1 (the first residual is taken as it
is). With a noise variance R₀ known beforehand, the statistics start instead from
white noise of that variance (``S_m = 2 R₀ / (2 − K_m)``, the value for q = 0,
R = R₀) with the weight of ``PRIOR_SAMPLES`` = 10 samples: a slow filter for the
first few steps, until the run's own samples say otherwise.
R₀ is the sensor noise the user gives (``noise_std``), else the model's one-step
error on its fit's held-out data (the validation RMSE per agent and output).

A drifting bias (a moving operating point, a changed plant) favours the fast
members, white measurement noise the slow ones: the filter speeds up and slows
down on its own.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ParameterError

__all__ = [
    "EstimatorState",
    "estimator_init",
    "estimator_update",
    "noise_variance",
    "prior_variance",
    "steady_gain",
    "validation_variance",
]


#: The weight, in samples, of a known noise variance in the initial statistics.
PRIOR_SAMPLES = 10.0

#: The bank's gains K_m = 2^−m, m = 0 … 7.
BANK = tuple(2.0**-m for m in range(8))


class EstimatorState(NamedTuple):
    """Per agent and output row: the bias estimate ``d`` = d̂(k) (N, n), the bank's
    estimates ``bank_d`` and weighted innovation sums ``bank_s`` (M, N, n) with
    their weight ``weight`` (N, n), and the gain ``gain`` = K used last (N, n)."""

    d: jax.Array
    bank_d: jax.Array
    bank_s: jax.Array
    weight: jax.Array
    gain: jax.Array


def _bank(dtype: jnp.dtype) -> jax.Array:
    return jnp.asarray(BANK, dtype)[:, None, None]


def estimator_init(
    like: jax.Array, prior_var: jax.Array | None = None, prior_weight: jax.Array | float = 1.0
) -> EstimatorState:
    """The state before any sample: d̂ = 0 (``like`` (N, n) gives the shape and dtype).

    ``prior_var`` (N, n): a noise variance R₀ known beforehand (the sensor's, or the
    model's one-step error on held-out data), taken as ``prior_weight`` of the
    averages' total weight (1: a whole memory) of white noise of that variance
    (``S_m = 2 R₀ / (2 − K_m)``) until the run's own samples replace it; None (or
    NaN in a row): no statistics (the gain is 1 at the first sample).
    """
    z = jnp.zeros_like(like)
    bank_d = jnp.zeros((len(BANK), *like.shape), like.dtype)
    if prior_var is None:
        return EstimatorState(z, bank_d, bank_d, z, jnp.ones_like(like))
    var = jnp.broadcast_to(jnp.asarray(prior_var, like.dtype), like.shape)
    known = jnp.isfinite(var)  # NaN: no prior for that row
    k = _bank(like.dtype)
    w = jnp.where(known, jnp.asarray(prior_weight, like.dtype), 0.0)
    s = jnp.where(known, w * 2.0 * jnp.where(known, var, 0.0) / (2.0 - k), 0.0)
    return EstimatorState(z, bank_d, s, w, jnp.ones_like(like))


def steady_gain(q: jax.Array, r: jax.Array) -> jax.Array:
    """The steady-state Kalman gain ``K = s / (1 + s)``, ``s = (λ + √(λ² + 4λ)) / 2``,
    ``λ = q / r``, of the local-level model (1 where r = 0)."""
    tiny = jnp.finfo(jnp.result_type(q, r)).tiny
    lam = q / jnp.maximum(r, tiny)
    s = 0.5 * (lam + jnp.sqrt(lam * lam + 4.0 * lam))
    return jnp.where(r > tiny, s / (1.0 + s), 1.0)


def estimator_update(
    est: EstimatorState,
    z: jax.Array,
    valid: jax.Array,
    *,
    memory: jax.Array,
) -> EstimatorState:
    """One step of the filter with the model error ``z`` (N, n), used where ``valid``
    (N, n) (elsewhere the state is kept).

    ``memory``: the window of the innovation statistics (ρ = 1 − 1/memory) and the
    gain's floor 1/memory.
    """
    rho = 1.0 - 1.0 / memory
    k_bank = _bank(z.dtype)
    nu = z[None] - est.bank_d  # (M, N, n) each member's innovation
    bank_s = jnp.where(valid[None], rho * est.bank_s + (1.0 - rho) * nu * nu, est.bank_s)
    weight = jnp.where(valid, rho * est.weight + (1.0 - rho), est.weight)
    best = jnp.argmin(bank_s, axis=0)  # (N, n): the least innovation variance
    gain = jnp.maximum(jnp.asarray(BANK, z.dtype)[best], 1.0 / memory)
    return EstimatorState(
        d=jnp.where(valid, est.d + gain * (z - est.d), est.d),
        bank_d=jnp.where(valid[None], est.bank_d + k_bank * nu, est.bank_d),
        bank_s=bank_s,
        weight=weight,
        gain=jnp.where(valid, gain, est.gain),
    )


def validation_variance(model: Any, n_agents: int, n: int, dtype: Any) -> jax.Array:
    """The model's one-step error variance per agent and output on its fit's held-out
    data; NaN where there is none (e.g. a plant as the model, or an untrained one):
    always an array, so that fitted and unfitted models share one program."""
    var = np.full((n_agents, n), np.nan)
    try:
        rmse = np.asarray(model.validation["one_step_rmse"], dtype=float)
    except (AttributeError, KeyError, TypeError, ValueError):
        rmse = None
    if rmse is not None and rmse.shape in ((n_agents, n), (n_agents,)):
        var = np.broadcast_to((rmse**2).reshape(n_agents, -1), (n_agents, n)).copy()
    return jnp.asarray(var.astype(dtype))


def prior_variance(model: Any, noise_std: Any, n_agents: int, n: int, dtype: Any) -> jax.Array:
    """The bias filter's starting noise variance R₀ (N, n) in ``dtype``: the user's
    ``noise_std`` squared if given (checked: a bad value raises ParameterError), else
    the model's one-step error on its fit's held-out data (NaN where there is none)."""
    noise_var = noise_variance(noise_std, n_agents, n)
    if noise_var is None:
        return validation_variance(model, n_agents, n, dtype)
    return jnp.asarray(noise_var.astype(dtype))


def noise_variance(noise_std: Any, n_agents: int, n: int) -> np.ndarray | None:
    """``noise_std`` (None, a number, one per agent or one per agent and output) as
    the variance per agent and output (N, n); a bad value raises ParameterError."""
    if noise_std is None:
        return None
    try:
        arr = np.asarray(noise_std, dtype=float)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape not in ((), (n_agents,), (n_agents, n)) or not (
        np.all(np.isfinite(arr)) and np.all(arr >= 0)
    ):
        raise ParameterError(
            f"noise_std must be None or finite numbers >= 0: one, one per agent "
            f"({n_agents},) or one per agent and output ({n_agents}, {n}); got {noise_std!r}"
        )
    if arr.ndim == 1:
        arr = arr[:, None]
    return np.broadcast_to(arr**2, (n_agents, n)).copy()
