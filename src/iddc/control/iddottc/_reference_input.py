"""Reference input estimate Û* (32), computed ahead for the whole horizon."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from ..._local import LocalFn, gather_neighbours
from .._solvers import invert_local

__all__ = ["reference_input", "reference_input_of"]


def reference_input(
    fn: LocalFn,
    reference: jax.Array,
    lo: jax.Array,
    hi: jax.Array,
    index: jax.Array,
    mask: jax.Array,
    *,
    iterations: int = 20,
) -> tuple[jax.Array, jax.Array]:
    """Eq. (32): ``û_i*(k) = argmin_{u ∈ D_u} ‖y_i*(k+1) − f̂_i(y_i*(k), φ_i*(k), u)‖``.

    The problem depends only on the reference, so it is solved for every step of the
    horizon in one call: a ``lax.scan`` over k, each step batched over agents and
    warm-started from ``û*(k−1)``.

    Parameters
    ----------
    fn : the model's local map.
    reference : (T + 2, N, n) ``Y*``.
    lo, hi : (N, m) input box ``D_u``.
    index, mask : the graph's padded neighbour index and mask.

    Returns
    -------
    u_star : (T + 1, N, m) ``Û*(0..T)``.
    cost : (T + 1, N) ``‖y*(k+1) − f̂(x*(k))‖²`` at the solution (0 when reachable).
    """

    lo = jnp.asarray(lo, reference.dtype)
    hi = jnp.asarray(hi, reference.dtype)

    def body(u_prev: jax.Array, rows: tuple[jax.Array, jax.Array]) -> tuple:
        y_now, y_next = rows
        phi = gather_neighbours(index, mask, y_now)
        u, cost = invert_local(fn, y_now, phi, y_next, lo, hi, u_warm=u_prev, iterations=iterations)
        return u, (u, cost)

    _, (u_star, cost) = jax.lax.scan(body, 0.5 * (lo + hi), (reference[:-1], reference[1:]))
    return u_star, cost


@eqx.filter_jit
def reference_input_of(
    model: Any, reference: jax.Array, lo: jax.Array, hi: jax.Array, index: jax.Array,
    mask: jax.Array, iterations: int,
) -> tuple[jax.Array, jax.Array]:  # fmt: skip
    """:func:`reference_input` of ``model.local`` (a model or a plant), compiled once
    per model structure and horizon: every controller that needs Û* of the same model
    (IDDOTTC, the feed-forward baseline, the MPC) runs this one program."""
    return reference_input(model.local, reference, lo, hi, index, mask, iterations=iterations)
