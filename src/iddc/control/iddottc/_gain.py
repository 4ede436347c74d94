"""The initial gain (33), (35), the predicted input and midpoint (43), (44), the
feedback gain B(k) (45)–(47), and (beyond the paper) its noise weighting."""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from ..._local import JacobianBlocks, block_matvec, state_blocks
from ._mean_value import Regressor

if TYPE_CHECKING:
    from ._state import Box, Topology

__all__ = [
    "gain",
    "initial_gain",
    "jacobi_svd",
    "midpoint",
    "predicted_input",
    "weight_by_confidence",
]


def initial_gain(c: jax.Array, topology: Topology, m: int, n: int) -> jax.Array:
    """Eq. (33)/(35): ``B(0) = B(1) = ΛA ⊗ I_{m×n} + C``, C_i = [diag(c) 0].

    Support blocks (N, S, m, n): slot 0 is ``C_i``, slot s ≥ 1 is ``I_{m×n}/d_i``.
    """
    degrees, smask = topology.degrees, topology.smask
    i_mn = jnp.eye(m, n, dtype=c.dtype)
    own = jnp.zeros((m, n), c.dtype).at[jnp.arange(m), jnp.arange(m)].set(c)
    nb = (1.0 / degrees)[:, None, None, None] * i_mn
    nb = jnp.where(smask[:, 1:, None, None], nb, 0.0)
    own = jnp.broadcast_to(own, (degrees.shape[0], 1, m, n))
    return jnp.concatenate([own, nb], axis=1)


def predicted_input(
    u_star: jax.Array,
    gain_prev: jax.Array,
    error_prev: jax.Array,
    gain_prev2: jax.Array,
    error_prev2: jax.Array,
    topology: Topology,
    box: Box,
) -> jax.Array:
    """Eq. (43): ``Û(k) = Û*(k) + 2 B(k−1) E(k−1) − B(k−2) E(k−2)``.

    Clipped to ``D_u`` (a departure documented in the controller: the applied input
    is saturated, so its prediction is too).
    """
    support, smask = topology.support, topology.smask
    u = (
        u_star
        + 2.0 * block_matvec(gain_prev, support, smask, error_prev)
        - block_matvec(gain_prev2, support, smask, error_prev2)
    )
    return box.clip(u)


def midpoint(x_star: Regressor, x: Regressor) -> Regressor:
    """The point of (44): ``ž_i = x̂_i* + ½ (x_i − x̂_i*)``, at which ``F̌`` is taken
    (in the same model pass as the rows of Ĝ, :func:`~._passes.rows_pass`)."""
    return x_star.lerp(x, jnp.full(x.y.shape[:1], 0.5, x.y.dtype))


#: Largest m for which the gain's SVD is one-sided Jacobi (elementwise over agents);
#: above it, LAPACK's batched SVD.
JACOBI_MAX_M = 6


def jacobi_svd(a: jax.Array, sweeps: int | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One-sided (Hestenes) Jacobi SVD of many small matrices, ``a`` (N, n, m).

    Rotates column pairs of ``A`` until they are orthogonal: ``A V = W`` with W's
    columns orthogonal, so ``σ_j = ‖w_j‖`` and ``A = (W/σ) diag(σ) Vᵀ``. Every
    operation is elementwise over the N matrices (XLA fuses them), where LAPACK's
    batched SVD runs one small call per matrix; for the controller's m ≤ 3 that is
    ~10–20× faster at N = 1,000. Jacobi has high relative accuracy; the sweeps are a
    fixed count (m = 2: one rotation is exact, the second sweep cleans rounding).
    Returns ``(W (N, n, m), σ (N, m), V (N, m, m))``, σ unsorted.
    """
    n_agents, _, m = a.shape
    if sweeps is None:
        sweeps = 0 if m == 1 else 2 if m == 2 else 8
    tiny = jnp.finfo(a.dtype).tiny
    v = jnp.broadcast_to(jnp.eye(m, dtype=a.dtype), (n_agents, m, m))

    def rotate(w: jax.Array, v: jax.Array, p: int, q: int) -> tuple[jax.Array, jax.Array]:
        wp, wq = w[:, :, p], w[:, :, q]
        alpha = jnp.sum(wp * wp, axis=1)
        beta = jnp.sum(wq * wq, axis=1)
        gamma = jnp.sum(wp * wq, axis=1)
        active = jnp.abs(gamma) > tiny
        zeta = (beta - alpha) / (2.0 * jnp.where(active, gamma, 1.0))
        t = jnp.where(zeta >= 0, 1.0, -1.0) / (jnp.abs(zeta) + jnp.hypot(1.0, zeta))
        t = jnp.where(active, t, 0.0)
        c = 1.0 / jnp.sqrt(1.0 + t * t)
        s = c * t

        def apply(x: jax.Array) -> jax.Array:
            xp, xq = x[:, :, p], x[:, :, q]
            x = x.at[:, :, p].set(c[:, None] * xp - s[:, None] * xq)
            return x.at[:, :, q].set(s[:, None] * xp + c[:, None] * xq)

        return apply(w), apply(v)

    def sweep(_: int, carry: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        w, v = carry
        for p in range(m - 1):
            for q in range(p + 1, m):
                w, v = rotate(w, v, p, q)
        return w, v

    # unrolled when short: straight-line code fuses across rotations (fewer kernels)
    unroll = sweeps * m * (m - 1) // 2 <= 24
    w, v = jax.lax.fori_loop(0, sweeps, sweep, (a, v), unroll=unroll) if sweeps else (a, v)
    return w, jnp.sqrt(jnp.sum(w * w, axis=1)), v


def gain(
    jac: JacobianBlocks, g_check: jax.Array, *, rcond: float = 1e-6
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Eq. (47): ``B_i = (F̌_{i,u}ᵀ F̌_{i,u})⁻¹ F̌_{i,u}ᵀ (Ǧ_i − F̌_{i,Y})``, per agent.

    ``F̌_U`` is block diagonal, so B is N independent least-squares solves, each
    giving agent i's block row on its support ``{i} ∪ N_i`` (the global Nn×Nm
    system is never formed). The solve is a Tikhonov-filtered SVD,
    ``B_i = V diag(s / (s² + λ²)) Uᵀ R_i`` with ``λ = rcond · s_max``: exact to
    ``(λ/s_min)²`` when A4 holds and bounded (never NaN) when ``F̌_{i,u}`` is
    rank-deficient. The SVD is :func:`jacobi_svd` for ``m ≤ JACOBI_MAX_M``
    (``U diag(s) = F V`` there, so ``V diag(s/(s²+λ²)) Uᵀ = V diag(1/(s²+λ²)) (FV)ᵀ``
    needs no division by s), LAPACK's above.

    Returns
    -------
    gain : (N, S, m, n); cond : (N,) condition number of ``F̌_{i,u}`` (inf when
    singular); ill : (N,) bool, True where the regularisation mattered
    (``s_min ≤ √rcond · s_max``, so a zero F̌_u is flagged).
    """
    fu = jac.fu  # (N, n, m)
    rhs = g_check - state_blocks(jac)  # (N, S, n, n)
    tiny = jnp.finfo(fu.dtype).tiny
    if fu.shape[2] <= JACOBI_MAX_M:
        w, s, v = jacobi_svd(fu)  # w = F V = U diag(s)
        s_max = jnp.max(s, axis=1, keepdims=True)
        s_min = jnp.min(s, axis=1)
        lam = rcond * s_max
        inv = 1.0 / (s * s + lam * lam + tiny)
        pinv = jnp.einsum("imk,ik,ink->imn", v, inv, w)  # (N, m, n)
    else:
        u_, s, vt = jnp.linalg.svd(fu, full_matrices=False)  # (N,n,m), (N,m), (N,m,m)
        s_max = s[:, :1]
        s_min = s[:, -1]
        lam = rcond * s_max
        filt = s / (s * s + lam * lam + tiny)
        pinv = jnp.einsum("imk,ik,ink->imn", jnp.swapaxes(vt, 1, 2), filt, u_)  # (N, m, n)
    b = jnp.einsum("imn,isnl->isml", pinv, rhs)
    s_top = s_max[:, 0]
    cond = jnp.where(s_min > 0, s_top / jnp.where(s_min > 0, s_min, 1.0), jnp.inf)
    ill = s_min <= jnp.sqrt(rcond) * s_top
    return b, cond, ill


def weight_by_confidence(
    b: jax.Array, filter_gain: jax.Array, topology: Topology, kappa: jax.Array
) -> jax.Array:
    """Beyond the paper: each error's feedback weighted by the bias filter's trust in it.

    ``B_i`` (N, S, m, n) acts on the errors ``e_j`` of its support ``j ∈ S_i``; the
    columns acting on output l of agent j are multiplied by

        ω_{j,l}(k) = min(1, κ K_{j,l}(k)),

    ``K`` (N, n) the gain the bias filter chose for that output
    (:mod:`iddc.control._estimator`): 1 when the one-step model error is signal (no
    noise, a drifting bias), small when it is mostly white noise. For one agent
    with one output and open-loop error dynamics ``f`` (``F̌_Y``), the designed
    ``G = Ǧ`` becomes ``ω Ǧ + (1 − ω) f``: the law moves from the contraction of (42)
    towards the feed-forward (with the bias removed by Û*), whose error takes in no
    measurement noise, in proportion to the share of noise the filter measures.
    Padding slots are left as they are.
    """
    w = jnp.minimum(1.0, kappa * filter_gain)  # (N, n)
    ws = jnp.where(topology.smask[:, :, None], w[topology.support], 1.0)  # (N, S, n)
    return b * ws[:, :, None, :].astype(b.dtype)
