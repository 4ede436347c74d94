"""Noise-aware, offset-free estimation of the model error (beyond the paper).

A controller built on a learned model leaves a steady bias wherever the model is
wrong. A fixed low-pass filter of the one-step residual removes it, but is too slow
without noise and feeds each sample's noise into the input with it. This module
(shared by IDDOTTC's ``compensation="kalman"`` and ``"trend"``, and the MPC's
disturbance model) separates the two per agent i and output row j, from the data,
with the disturbance model of offset-free MPC (Muske & Badgwell 2002; Pannocchia &
Rawlings 2003): the one-step model error is a slowly varying bias seen through white
noise,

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
exponentially weighted mean of its squared innovation over ``memory`` steps.
Since S(K) is least at K*, the bank's least S is the gain used (the ratio 2
between neighbours costs at most a few % of error variance, S being flat near its
minimum). The gain is kept ≥ 1/``memory``.

Relative statistics. Each step's squared innovations enter the means divided by
their common level at that step, ``c(k)``, a short average (``PRIOR_SAMPLES``
steps) of the members' mean ν²:

    S̃_m(k) = ρ S̃_m(k−1) + (1 − ρ) ν_m(k)² / c(k),    ρ = 1 − 1/memory.

Under stationary noise c is nearly constant and the ranking is that of S. But a
closed loop's start-up transient gives innovations 10⁴ times its steady ones, and
through an exponential mean's tail (ρ²⁵⁰ = 0.006 for a memory of 50) those would
still rank the members hundreds of steps later, holding the gain at ¼–½ where 1
is right (measured on ``formation`` without noise: 4× the one-step inverse's
error). Relative, a step counts by how the members compare on it, not by its size.

A drifting bias: trend members (``trend=True``, IDDOTTC's
``compensation="trend"``). Along a smooth reference the model error drifts
smoothly, and the local-level predictor d̂(k) of the next sample lags by one
step's drift. The local-linear-trend model ``d(k) = d(k−1) + b(k−1) + w(k)``,
``b(k) = b(k−1) + w_b(k)`` has as its steady filters the α–β filters

    ν(k) = z(k) − (d̂(k−1) + b̂(k−1))
    d̂(k) = d̂(k−1) + b̂(k−1) + α ν(k),    b̂(k) = b̂(k−1) + β ν(k),

and the bank then also holds the critically damped ones (discounted least
squares, Brown's double smoothing: α = 1 − θ², β = (1 − θ)², θ ∈ :data:`TREND`).
They predict the next sample's bias as ``d̂(k) + b̂(k)``: for a sine of period 40
their innovation is 3.6× (θ = ¼) smaller than the level filter's at K = 1, while
for white noise their S is larger than the slow level members' (1.16–3.3 R against
1.00–1.07 R for K ≤ ⅛), so noise keeps choosing the level members. The filter in
use takes the chosen member's slope (0 for a level member) and moves its own level
on with the chosen α.

Before any sample every S is 0 and the gain is 1 (the first residual is taken as it
is). With a noise variance R₀ known beforehand, the statistics start instead from
white noise of that variance (``S_m = 2 R₀ / (2 − K_m)``, the value for q = 0,
R = R₀; for a trend member the level filter's K with the same white-noise S) with
the weight of ``PRIOR_SAMPLES`` = 10 samples, and c from their mean: a slow
filter for the first few steps, until the run's own samples say otherwise. The
prior's share fades over ``PRIOR_SAMPLES`` samples whatever the memory, so that a
prior far above the closed loop's own innovations cannot choose the gain long after
the start. R₀ is the sensor noise the user gives (``noise_std``), else the model's
one-step error on its fit's held-out data (the validation RMSE per agent and output).

A drifting bias (a moving operating point, a changed plant) favours the fast
members, white measurement noise the slow ones: the filter speeds up and slows
down on its own.
"""

from __future__ import annotations

import functools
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

#: The discounts θ of the trend members (``trend=True``): critically damped α–β
#: filters, α = 1 − θ², β = (1 − θ)². θ = 0 (the straight-line extrapolation
#: 2z(k) − z(k−1)) is left out: in closed loop with a model whose input effect is
#: more than a third off it is unstable; θ = ¼ stays stable to ±50 %.
TREND = (0.25, 0.5, 0.75, 0.875)


class EstimatorState(NamedTuple):
    """Per agent and output row: the bias estimate ``d`` = d̂(k) (N, n) and its slope
    ``slope`` = b̂(k) (0 without trend members); the bank's levels ``bank_d``, slopes
    ``bank_b``, averages of relative squared innovations ``bank_s`` and the prior's
    fading share of them ``prior_s`` (M, N, n); the innovations' common level
    ``scale`` with its weight ``scale_w`` (N, n); and the gain ``gain`` = K (α) used
    last (N, n)."""

    d: jax.Array
    slope: jax.Array
    bank_d: jax.Array
    bank_b: jax.Array
    bank_s: jax.Array
    prior_s: jax.Array
    scale: jax.Array
    scale_w: jax.Array
    gain: jax.Array

    @property
    def prediction(self) -> jax.Array:
        """The bias predicted for the next sample, ``d̂(k) + b̂(k)``."""
        return self.d + self.slope


@functools.cache
def _members(trend: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The members' (α, β) and the K of a level filter with the same white-noise
    innovation variance ``S = 2R / (2 − K)`` (for a level member its own K; for a
    trend member from the sum of its prediction's squared impulse response)."""
    alpha, beta = list(BANK), [0.0] * len(BANK)
    if trend:
        alpha += [1.0 - t * t for t in TREND]
        beta += [(1.0 - t) ** 2 for t in TREND]
    k_eff = list(BANK)
    for a, b in zip(alpha[len(BANK):], beta[len(BANK):], strict=True):
        level = slope = g = 0.0
        for j in range(4000):  # the prediction's response to a unit sample at 0
            p = level + slope
            nu = (1.0 if j == 0 else 0.0) - p
            level, slope = p + a * nu, slope + b * nu
            g += (level + slope) ** 2
        k_eff.append(2.0 - 2.0 / (1.0 + g))
    return np.asarray(alpha), np.asarray(beta), np.asarray(k_eff)


def _bank(values: np.ndarray, dtype: jnp.dtype) -> jax.Array:
    return jnp.asarray(values, dtype)[:, None, None]


def estimator_init(
    like: jax.Array,
    prior_var: jax.Array | None = None,
    prior_weight: jax.Array | float = 1.0,
    *,
    trend: bool = False,
    relative: bool = True,
) -> EstimatorState:
    """The state before any sample: d̂ = 0 (``like`` (N, n) gives the shape and dtype).

    ``prior_var`` (N, n): a noise variance R₀ known beforehand (the sensor's, or the
    model's one-step error on held-out data), taken as ``prior_weight`` of the
    averages' total weight (1: a whole memory) of white noise of that variance
    (``S_m = 2 R₀ / (2 − K_m)``) until the run's own samples replace it; None (or
    NaN in a row): no statistics (the gain is 1 at the first sample). ``trend``:
    the bank also holds the local-linear-trend members (:data:`TREND`).
    ``relative``: the statistics of :func:`estimator_update` (False: absolute).
    """
    _, _, k_eff = _members(bool(trend))
    z = jnp.zeros_like(like)
    bank = jnp.zeros((len(k_eff), *like.shape), like.dtype)
    if prior_var is None:
        return EstimatorState(z, z, bank, bank, bank, bank, z, z, jnp.ones_like(like))
    var = jnp.broadcast_to(jnp.asarray(prior_var, like.dtype), like.shape)
    known = jnp.isfinite(var)  # NaN: no prior for that row
    w = jnp.where(known, jnp.asarray(prior_weight, like.dtype), 0.0)
    s_m = 2.0 * jnp.where(known, var, 0.0) / (2.0 - _bank(k_eff, like.dtype))
    level = jnp.mean(s_m, axis=0)  # the prior's common level, the scale's start
    unit = jnp.maximum(level, jnp.finfo(like.dtype).tiny) if relative else 1.0
    prior_s = jnp.where(known, w * s_m / unit, 0.0)
    return EstimatorState(z, z, bank, bank, bank, prior_s, w * level, w, jnp.ones_like(like))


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
    relative: bool = True,
) -> EstimatorState:
    """One step of the filter with the model error ``z`` (N, n), used where ``valid``
    (N, n) (elsewhere only the time update: each level moves on by its slope, the
    statistics are kept).

    ``relative=False`` (the MPC's disturbance model, measured and tuned so): the
    members ranked by their absolute squared innovations, the prior fading with the
    memory.

    ``memory``: the window of the innovation statistics (ρ = 1 − 1/memory) and the
    gain's floor 1/memory. The prior's share of the statistics fades over
    ``PRIOR_SAMPLES`` samples (or the memory, if shorter), whatever the memory, so
    that a prior far above the run's own innovations (a model error on held-out
    data that the closed loop never sees) cannot choose the gain long after the
    start.
    """
    alpha, beta, _ = _members(est.bank_d.shape[0] > len(BANK))
    rho = 1.0 - 1.0 / memory
    rho_prior = jnp.minimum(rho, 1.0 - 1.0 / PRIOR_SAMPLES) if relative else rho
    a_m, b_m = _bank(alpha, z.dtype), _bank(beta, z.dtype)
    pred = est.bank_d + est.bank_b
    nu = z[None] - pred  # (M, N, n) each member's innovation
    # each step's squared innovations relative to their common level at that step
    # (a short average of the members' mean ν², started from the prior's): a step
    # counts by how the members compare on it, not by its size, so that a start-up
    # transient 10⁴ times the steady innovations cannot rank the members through
    # the long average's exponential tail
    stat, scale, scale_w = nu * nu, est.scale, est.scale_w
    if relative:
        level = jnp.mean(stat, axis=0)
        scale = jnp.where(valid, rho_prior * scale + (1.0 - rho_prior) * level, scale)
        scale_w = jnp.where(valid, rho_prior * scale_w + (1.0 - rho_prior), scale_w)
        tiny = jnp.finfo(z.dtype).tiny
        stat = stat / jnp.maximum(scale / jnp.maximum(scale_w, tiny), tiny)
    bank_s = jnp.where(valid[None], rho * est.bank_s + (1.0 - rho) * stat, est.bank_s)
    prior_s = jnp.where(valid[None], rho_prior * est.prior_s, est.prior_s)
    best = jnp.argmin(bank_s + prior_s, axis=0)  # (N, n): the least innovation variance
    gain = jnp.maximum(jnp.asarray(alpha, z.dtype)[best], 1.0 / memory)
    bank_b = jnp.where(valid[None], est.bank_b + b_m * nu, est.bank_b)
    # the filter in use: its level moves on with the chosen gain; its slope is the
    # chosen member's (0 for a level member)
    slope = jnp.take_along_axis(bank_b, best[None], axis=0)[0]
    return EstimatorState(
        d=jnp.where(valid, est.prediction + gain * (z - est.prediction), est.prediction),
        slope=jnp.where(valid, slope, est.slope),
        bank_d=jnp.where(valid[None], pred + a_m * nu, pred),
        bank_b=bank_b,
        bank_s=bank_s,
        prior_s=prior_s,
        scale=scale,
        scale_w=scale_w,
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
