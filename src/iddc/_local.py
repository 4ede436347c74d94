"""Batched per-agent maps and block-sparse matrices over the graph.

A *local map* is a function ``f(y, phi, u) -> y_next`` batched over agents with
shapes ``(N, n), (N, d_max, n), (N, m) -> (N, n)`` that is **row-separable**: row i
of the output depends only on row i of each input (agent i's own regressor
``x_i = [y_i; φ_i; u_i]``). Padding slots of ``phi`` hold zeros. Both the true plant
and the learned model are local maps, so the controller, the oracle baseline and
the Theorem 2 monitor share one set of tools.

Block rows of Ĝ, Ǧ, G and the gain B are supported on ``S_i = [i, N_i...]`` and are
stored as ``(N, d_max + 1, r, n)`` arrays (``r = n`` for Ĝ, ``r = m`` for B), never
as dense ``(N r, N n)`` matrices.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

LocalFn = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]

# Above this many rows (N * n) spectral norms use Lanczos instead of a dense SVD: the
# measured crossover (float32, 2-core CPU: at 64 rows the SVD takes 0.34 ms and 20
# Lanczos steps 0.26 ms; at 512 rows 26 ms against 0.78 ms, both to about 1e-7).
DENSE_NORM_LIMIT = 64


class JacobianBlocks(NamedTuple):
    """Per-agent Jacobian blocks of a local map at one point.

    ``fy`` (N, n, n) = ∂f_i/∂y_i; ``fphi`` (N, d_max, n, n), slot s = ∂f_i/∂y_{N_i[s]}
    (zero on padding slots); ``fu`` (N, n, m) = ∂f_i/∂u_i.
    """

    fy: jax.Array
    fphi: jax.Array
    fu: jax.Array


def gather_neighbours(index: jax.Array, mask: jax.Array, Y: jax.Array) -> jax.Array:
    """``φ`` for every agent: ``Y[N_i]`` padded with zeros, shape (N, d_max, n)."""
    return jnp.where(mask[..., None], Y[index], 0.0)


def jacobian_blocks(
    fn: LocalFn, y: jax.Array, phi: jax.Array, u: jax.Array, mask: jax.Array
) -> JacobianBlocks:
    """Jacobian blocks of a row-separable local map by forward mode.

    Because row i depends only on agent i's inputs, one JVP with the same unit
    tangent in every agent gives column c of every agent's Jacobian at once: the
    cost is ``p = n + d_max n + m`` batched evaluations, independent of N.
    """
    n_agents, n = y.shape
    d_max = phi.shape[1]
    m = u.shape[1]
    p = n + d_max * n + m
    eye = jnp.eye(p, dtype=y.dtype)

    def column(e: jax.Array) -> jax.Array:
        ty = jnp.broadcast_to(e[:n], (n_agents, n))
        tphi = jnp.broadcast_to(e[n : n + d_max * n].reshape(d_max, n), (n_agents, d_max, n))
        tu = jnp.broadcast_to(e[n + d_max * n :], (n_agents, m))
        return jax.jvp(fn, (y, phi, u), (ty, tphi, tu))[1]

    cols = jax.vmap(column)(eye)  # (p, N, n)
    jac = jnp.moveaxis(cols, 0, -1)  # (N, n, p)
    fy = jac[:, :, :n]
    fphi = jac[:, :, n : n + d_max * n].reshape(n_agents, n, d_max, n).transpose(0, 2, 1, 3)
    fphi = jnp.where(mask[:, :, None, None], fphi, 0.0)
    fu = jac[:, :, n + d_max * n :]
    return JacobianBlocks(fy, fphi, fu)


def state_blocks(jac: JacobianBlocks) -> jax.Array:
    """``F_Y + F'_Y`` as support blocks (N, d_max + 1, n, n): slot 0 = ``F_{i,y}``."""
    return jnp.concatenate([jac.fy[:, None], jac.fphi], axis=1)


# ----------------------------------------------------------------- block-sparse ops
def block_matvec(
    blocks: jax.Array, support: jax.Array, smask: jax.Array, x: jax.Array
) -> jax.Array:
    """``(M x)_i = Σ_s M[i, s] x[S_i[s]]`` for support blocks M (N, S, r, n), x (N, n)."""
    xs = jnp.where(smask[..., None], x[support], 0.0)  # (N, S, n)
    return jnp.einsum("isrn,isn->ir", blocks, xs)


def block_rmatvec(
    blocks: jax.Array, support: jax.Array, smask: jax.Array, v: jax.Array
) -> jax.Array:
    """``Mᵀ v`` for support blocks M (N, S, r, n) and v (N, r); result (N, n)."""
    contrib = jnp.einsum("isrn,ir->isn", blocks, v)
    contrib = jnp.where(smask[..., None], contrib, 0.0)
    out = jnp.zeros((v.shape[0], blocks.shape[-1]), dtype=v.dtype)
    return out.at[support.reshape(-1)].add(contrib.reshape(-1, blocks.shape[-1]))


def block_to_dense(blocks: jax.Array, support: jax.Array, smask: jax.Array) -> jax.Array:
    """Dense ``(N r, N n)`` matrix of support blocks (for tests and small systems)."""
    n_agents, n_slots, r, n = blocks.shape
    dense = jnp.zeros((n_agents, r, n_agents, n), dtype=blocks.dtype)
    rows = jnp.repeat(jnp.arange(n_agents), n_slots)
    b = jnp.where(smask[..., None, None], blocks, 0.0).reshape(-1, r, n)
    dense = dense.at[rows, :, support.reshape(-1), :].add(b)
    return dense.reshape(n_agents * r, n_agents * n)


def dense_to_block(
    dense: np.ndarray, support: np.ndarray, smask: np.ndarray, r: int, n: int
) -> np.ndarray:
    """Inverse of :func:`block_to_dense` on the support (entries off the support are dropped)."""
    n_agents = support.shape[0]
    d4 = np.asarray(dense).reshape(n_agents, r, n_agents, n)
    out = np.zeros((n_agents, support.shape[1], r, n), dtype=d4.dtype)
    for i in range(n_agents):
        for s in range(support.shape[1]):
            if smask[i, s]:
                out[i, s] = d4[i, :, support[i, s], :]
    return out


def spectral_norm(
    blocks: jax.Array,
    support: jax.Array,
    smask: jax.Array,
    *,
    iterations: int = 20,
    v0: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Induced 2-norm of a square block-sparse matrix M (N, S, n, n).

    Exact (dense SVD) when ``N n <= DENSE_NORM_LIMIT``. Otherwise ``iterations``
    steps of Golub–Kahan–Lanczos bidiagonalisation started from ``v0`` (O(N) each:
    one product with M and one with Mᵀ, like a power-iteration step), with full
    reorthogonalisation of both bases, and the largest singular value of the small
    bidiagonal matrix. The estimate never exceeds ‖M‖ (to rounding) and converges
    much faster than power iteration: roughly as power iteration with a gap
    ``√(1 − σ₂²/σ₁²)`` instead of ``1 − σ₂²/σ₁²``, and it is exact once the Krylov
    space holds the top singular vector (always when ``iterations ≥ N n``).
    Returns ``(norm, v)``; ``v``, the Ritz vector of the largest singular value,
    warm-starts the next call (the step's matrices change slowly).
    """
    n_agents, _, r, n = blocks.shape
    if v0 is None:
        v0 = jnp.ones((n_agents, n), dtype=blocks.dtype)
    if n_agents * r <= DENSE_NORM_LIMIT:
        dense = block_to_dense(blocks, support, smask)
        return jnp.linalg.norm(dense, ord=2), v0
    dt = blocks.dtype
    tiny = jnp.finfo(dt).tiny
    k = iterations

    def orthogonalise(w: jax.Array, basis: jax.Array) -> jax.Array:
        # classical Gram–Schmidt twice ("twice is enough"); unused rows of basis are 0
        for _ in range(2):
            w = w - jnp.tensordot(jnp.tensordot(basis, w, axes=2), basis, axes=1)
        return w

    def body(j: int, carry: tuple) -> tuple:
        V, U, alphas, betas = carry
        u = orthogonalise(block_matvec(blocks, support, smask, V[j]), U)
        a = jnp.linalg.norm(u)
        U = U.at[j].set(u / jnp.maximum(a, tiny))
        w = orthogonalise(block_rmatvec(blocks, support, smask, U[j]), V)
        b = jnp.linalg.norm(w)
        V = V.at[j + 1].set(w / jnp.maximum(b, tiny))
        return V, U, alphas.at[j].set(a), betas.at[j].set(b)

    v = v0 / jnp.maximum(jnp.linalg.norm(v0), tiny)
    V = jnp.zeros((k + 1, n_agents, n), dt).at[0].set(v)
    U = jnp.zeros((k, n_agents, r), dt)
    zeros = jnp.zeros((k,), dt)
    V, U, alphas, betas = jax.lax.fori_loop(0, k, body, (V, U, zeros, zeros))
    bidiagonal = jnp.diag(alphas) + jnp.diag(betas[:-1], 1)  # M V_k = U_k B_k
    _, sv, vt = jnp.linalg.svd(bidiagonal)
    ritz = jnp.tensordot(vt[0], V[:k], axes=1)
    ritz = jnp.where(jnp.linalg.norm(ritz) > tiny, ritz, v)  # M = 0: keep the start
    return sv[0], ritz


def row_inf_norms(blocks: jax.Array, smask: jax.Array) -> jax.Array:
    """∞-norm (largest absolute row sum) of each block row, shape (N,)."""
    absrow = jnp.where(smask[..., None, None], jnp.abs(blocks), 0.0).sum(axis=(1, 3))  # (N, r)
    return absrow.max(axis=1)


# ---------------------------------------------------------------- lags (NARX)
#: The first-order agent of the paper: ``lags = (n_y, n_u) = (1, 1)``.
FIRST_ORDER = (1, 1)


def check_lags(lags: object, owner: str) -> tuple[int, int]:
    """``(n_y, n_u)``, two integers >= 1; ValueError naming ``owner`` otherwise."""
    ok = (
        isinstance(lags, tuple | list)
        and len(lags) == 2
        and all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in lags)
    )
    if not ok or min(int(v) for v in lags) < 1:  # type: ignore[union-attr]
        raise ValueError(
            f"{owner}: lags must be (n_y, n_u), two integers >= 1 (the number of past "
            f"outputs and inputs each agent's next output depends on); got {lags!r}"
        )
    return int(lags[0]), int(lags[1])  # type: ignore[index]


def context_size(lags: tuple[int, int], n: int, d_max: int, m: int) -> int:
    """``p_h``: columns of an agent's past regressor (0 for a first-order agent)."""
    l_y, l_u = lags[0] - 1, lags[1] - 1
    return l_y * n + l_y * d_max * n + l_u * m


def context_of(
    y_past: jax.Array, u_past: jax.Array, index: jax.Array, mask: jax.Array
) -> jax.Array:
    """Every agent's *past regressor* h_i(k), the entries of its NARX regressor that
    are known before u(k) is chosen, (N, p_h).

    ``y_past`` (n_y − 1, N, n) holds Y(k−1), Y(k−2), ... (newest first) and
    ``u_past`` (n_u − 1, N, m) holds U(k−1), U(k−2), .... Agent i's row is, in this
    order: its own past outputs ``y_i(k−1), ..., y_i(k−n_y+1)``; its neighbours'
    past outputs, lag by lag (``φ_i(k−1)``, then ``φ_i(k−2)``, ...), each in the
    slot layout of ``φ`` (ascending neighbours, padding slots zero); its own past
    inputs ``u_i(k−1), ..., u_i(k−n_u+1)``. Together with the current ``(y_i(k),
    φ_i(k), u_i(k))`` this is the regressor of an agent of order (n_y, n_u). Works on
    NumPy arrays too (the data set's regressors use the same layout).
    """
    xp = jnp if isinstance(y_past, jax.Array) or isinstance(u_past, jax.Array) else np
    n_agents = y_past.shape[1]
    own = xp.moveaxis(y_past, 0, 1).reshape(n_agents, -1)  # (N, l_y n)
    phi = xp.where(mask[None, :, :, None], y_past[:, index], 0.0)  # (l_y, N, d, n)
    phi = xp.moveaxis(phi, 0, 1).reshape(n_agents, -1)  # (N, l_y d n)
    inputs = xp.moveaxis(u_past, 0, 1).reshape(n_agents, -1)  # (N, l_u m)
    return xp.concatenate([own, phi.astype(own.dtype), inputs.astype(own.dtype)], axis=1)


def context_mask(lags: tuple[int, int], n: int, m: int, mask: np.ndarray) -> np.ndarray:
    """(N, p_h) bool: True on the real columns of :func:`context_of` (False on the
    padding slots of the neighbours' past outputs)."""
    l_y, l_u = lags[0] - 1, lags[1] - 1
    n_agents = mask.shape[0]
    phi = np.tile(np.repeat(mask, n, axis=1), (1, l_y))
    return np.concatenate(
        [np.ones((n_agents, l_y * n), bool), phi, np.ones((n_agents, l_u * m), bool)], axis=1
    )


def start_past(
    y0: jax.Array, lags: tuple[int, int], m: int, xp: object = jnp
) -> tuple[jax.Array, jax.Array]:
    """The past windows of a run's first step, the one convention of plants, models and
    controllers: Y(−j) = y(0) and U(−j) = 0, shapes (n_y − 1, N, n) and (n_u − 1, N,
    m) in ``y0``'s dtype (``xp``: ``jnp`` or ``np``)."""
    y_past = xp.broadcast_to(y0[None], (lags[0] - 1, *y0.shape))  # type: ignore[attr-defined]
    u_past = xp.zeros((lags[1] - 1, y0.shape[0], m), y0.dtype)  # type: ignore[attr-defined]
    return y_past, u_past


def shift_past(past: jax.Array, newest: jax.Array) -> jax.Array:
    """A window one step on: ``newest`` in front, the oldest entry dropped (a window
    of length 0 stays empty). NumPy in, NumPy out (the host loop of
    :func:`iddc.simulate`); JAX otherwise."""
    if past.shape[0] == 0:
        return past
    host = isinstance(past, np.ndarray) and isinstance(newest, np.ndarray)
    xp = np if host else jnp
    return xp.concatenate([newest[None].astype(past.dtype), past[:-1]], axis=0)


class AgentMap:
    """What the controllers need of a plant or a model (structural protocol).

    Attributes ``graph`` (:class:`~iddc.Graph`), ``n``, ``m`` and a method
    ``local(y, phi, u)`` that is a row-separable local map. :class:`~iddc.Plant`
    and :class:`~iddc.Model` both satisfy it, so the true plant can stand in for a
    model (the oracle baseline, equation-level tests with an exact model).
    """

    graph: object
    n: int
    m: int

    def local(self, y: jax.Array, phi: jax.Array, u: jax.Array) -> jax.Array:  # pragma: no cover
        raise NotImplementedError


def chunked_map(fn: Callable[..., object], n_agents: int, chunk: int, *args: object) -> object:
    """Apply ``fn`` to agents in chunks of at most ``chunk`` (a loop over chunks).

    Every leaf of ``args`` has a leading axis of length N; ``fn`` receives the same
    structure with leading axis ``c`` and returns a pytree of such arrays. The chunks
    are balanced, ``c = ⌈N / ⌈N / chunk⌉⌉``, so that N = 10,000 with ``chunk=1024``
    runs 10 chunks of 1,000: the arguments are then reshaped (free) and mapped over.
    Where c does not divide N the last chunk starts at N − c and overlaps the one
    before it (its first agents are computed twice, the same way; each agent's row
    depends on that agent's leaves only). Padding N up to a multiple of c instead
    concatenated a copy of every leaf, the weights included, on every call: at
    N = 100,000 (98 chunks of 1,021) that was 4.1 GB of temporaries and a step of
    5.3 s, against 139 MB at N = 40,000 (no padding).
    """
    n_chunks = -(-n_agents // chunk)
    chunk = -(-n_agents // n_chunks)
    if n_chunks * chunk == n_agents:

        def split(a: jax.Array) -> jax.Array:
            return a.reshape(n_chunks, chunk, *a.shape[1:])

        out = jax.lax.map(lambda c: fn(*c), jax.tree_util.tree_map(split, args))
        return jax.tree_util.tree_map(lambda a: a.reshape(n_agents, *a.shape[2:]), out)

    starts = np.minimum(np.arange(n_chunks) * chunk, n_agents - chunk).astype(np.int32)

    def take(start: jax.Array) -> object:
        return jax.tree_util.tree_map(
            lambda a: jax.lax.dynamic_slice_in_dim(a, start, chunk, axis=0), args
        )  # fmt: skip

    shapes = jax.eval_shape(lambda c: fn(*c), take(jnp.int32(0)))
    init = jax.tree_util.tree_map(
        lambda s: jnp.zeros((n_agents, *s.shape[1:]), s.dtype), shapes
    )  # fmt: skip

    def body(i: jax.Array, acc: object) -> object:
        start = jnp.asarray(starts)[i]
        return jax.tree_util.tree_map(
            lambda o, r: jax.lax.dynamic_update_slice_in_dim(o, r, start, axis=0),
            acc, fn(*take(start)),
        )  # fmt: skip

    return jax.lax.fori_loop(0, n_chunks, body, init)
