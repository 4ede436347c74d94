"""Batched numerical solvers shared by the controllers and the monitor.

``invert_local``
    The bounded one-step inversion ``argmin_{u ∈ D_u} ‖t_i − f_i(y_i, φ_i, u)‖``
    for every agent at once: the reference input estimate (32), the one-step
    inverse and oracle baselines, and the true ``u*`` of (10) for the monitor.
    Projected Levenberg–Marquardt with a fixed iteration count and several
    starting points (the best is kept), so it jits and vmaps and never loops in
    Python.
``bounded_scalar_min``
    Minimise many independent scalar functions on (0, 1) at once: a uniform grid
    and then golden-section search in the bracket around the best grid point (the
    Theorem 2 monitor's true mean-value points).
``interpolated_root_or_min``
    The same for ``|r(α)|`` with r smooth and signed, from r's values at Chebyshev
    nodes only: Illinois steps where r changes sign, successive parabolic
    interpolation elsewhere, on the polynomial interpolant (:func:`barycentric`), so
    that the refinement needs no further evaluations of r (the mean-value
    coefficients α̂ of (49): one batched pass of the model instead of one per
    refinement step).
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._local import LocalFn

__all__ = [
    "barycentric",
    "bounded_root_or_min",
    "bounded_scalar_min",
    "chebyshev_nodes",
    "input_jacobian",
    "interpolated_root_or_min",
    "invert_local",
    "value_and_input_jacobian",
    "with_dtype",
]


def with_dtype(fn: LocalFn, dtype: jnp.dtype) -> LocalFn:
    """``fn`` with its output cast to ``dtype`` (a plant written with float64 constants
    must not change the dtype of a float32 solver's loop carry)."""

    def cast(y: jax.Array, phi: jax.Array, u: jax.Array) -> jax.Array:
        return fn(y, phi, u).astype(dtype)

    return cast


def value_and_input_jacobian(
    fn: LocalFn, y: jax.Array, phi: jax.Array, u: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """``fn(y, φ, u)`` (N, n) and ``∂f_i/∂u_i`` (N, n, m) for every agent: m
    forward-mode tangents vmapped around one JVP, so the primal is evaluated once."""
    eye = jnp.eye(u.shape[1], dtype=u.dtype)

    def col(e: jax.Array) -> tuple[jax.Array, jax.Array]:
        return jax.jvp(lambda uu: fn(y, phi, uu), (u,), (jnp.broadcast_to(e, u.shape),))

    return jax.vmap(col, out_axes=(None, -1))(eye)


def input_jacobian(fn: LocalFn, y: jax.Array, phi: jax.Array, u: jax.Array) -> jax.Array:
    """``∂f_i/∂u_i`` for every agent, (N, n, m), by m forward-mode passes."""
    return value_and_input_jacobian(fn, y, phi, u)[1]


def _lm_starts(
    fn: LocalFn,
    y: jax.Array,
    phi: jax.Array,
    target: jax.Array,
    starts: jax.Array,
    lo: jax.Array,
    hi: jax.Array,
    iterations: int,
    warm: bool,
) -> tuple[jax.Array, jax.Array]:
    """Projected Levenberg–Marquardt from each of ``starts`` (S, N, m) in turn, in one
    ``while_loop``; returns the lowest-cost (u, cost) per agent (the earlier start on
    ties).

    A start stops once every agent's residual is at the dtype's rounding level
    (``_CONVERGED``), after at most ``iterations`` iterations. With ``warm`` the first
    start is a warm start, and when it has reached every agent's target (``_REACHED``)
    the other starts are skipped. One loop body serves every start (the starts run
    one after the other, not vmapped side by side), so a program holds one copy of
    the solver: half the compilation of a warm solve plus a vmapped multi-start.
    """
    n_starts, m = starts.shape[0], starts.shape[2]
    eye = jnp.eye(m, dtype=starts.dtype)
    starts = jnp.clip(starts, lo, hi)
    tol = _tolerance(target, _CONVERGED)
    reached = _tolerance(target, _REACHED)
    mu0 = jnp.full(starts.shape[1:2], 1e-3, dtype=starts.dtype)
    inf = jnp.full(starts.shape[1:2], jnp.inf, dtype=starts.dtype)

    def cost(u: jax.Array) -> jax.Array:
        r = target - fn(y, phi, u)
        return jnp.sum(r * r, axis=1)

    def body(carry: tuple[jax.Array, ...]) -> tuple:
        i, s, u, c, mu, best_u, best_c = carry
        f, J = value_and_input_jacobian(fn, y, phi, u)  # (N, n), (N, n, m)
        r = target - f
        c = jnp.where(jnp.isinf(c), jnp.sum(r * r, axis=1), c)  # a fresh start's cost
        JtJ = jnp.einsum("inm,inp->imp", J, J)
        Jtr = jnp.einsum("inm,in->im", J, r)
        scale = jnp.trace(JtJ, axis1=1, axis2=2)[:, None, None] / m + 1e-12
        H = JtJ + mu[:, None, None] * scale * eye
        du = jnp.linalg.solve(H, Jtr[..., None])[..., 0]
        u_new = jnp.clip(u + du, lo, hi)
        c_new = cost(u_new)
        better = c_new < c
        u = jnp.where(better[:, None], u_new, u)
        c = jnp.where(better, c_new, c)
        mu = jnp.clip(jnp.where(better, mu * 0.3, mu * 4.0), 1e-9, 1e9)
        i = i + 1
        # this start is done: keep what beats the earlier starts, go on to the next
        done = (i >= iterations) | ~jnp.any(c > tol)
        improve = done & (c < best_c)
        best_u = jnp.where(improve[:, None], u, best_u)
        best_c = jnp.where(improve, c, best_c)
        skip = warm & (s == 0) & ~jnp.any(c > reached)
        s = jnp.where(done, jnp.where(skip, n_starts, s + 1), s)
        nxt = jax.lax.dynamic_index_in_dim(starts, jnp.minimum(s, n_starts - 1), keepdims=False)
        u = jnp.where(done, nxt, u)
        c = jnp.where(done, inf, c)
        mu = jnp.where(done, mu0, mu)
        i = jnp.where(done, 0, i)
        return i, s, u, c, mu, best_u, best_c

    zero = jnp.zeros((), jnp.int32)
    carry = (zero, zero, starts[0], inf, mu0, starts[0], inf)
    *_, best_u, best_c = jax.lax.while_loop(lambda cr: cr[1] < n_starts, body, carry)
    # no start gave a finite cost (a model that returns NaN there): say so with NaN
    return best_u, jnp.where(jnp.isinf(best_c), jnp.nan, best_c)


def _tolerance(target: jax.Array, epsilons: float) -> jax.Array:
    """(N,) cost ``‖target − f‖²`` of a residual of ``epsilons`` machine epsilons of
    the target's scale ``1 + ‖target‖``."""
    eps = jnp.finfo(target.dtype).eps
    scale = 1.0 + jnp.sqrt(jnp.sum(target * target, axis=1))
    return (epsilons * eps * scale) ** 2


#: A solve has converged (and stops) at a residual of 4 machine epsilons of the
#: target's scale (5e-7 relative in float32, 9e-16 in float64).
_CONVERGED = 4.0
#: A warm solve has found the target (and the other starts are skipped) at 1,000
#: epsilons (1.2e-4 relative in float32): below it the cost is a root's, not a
#: local minimum's.
_REACHED = 1000.0


def invert_local(
    fn: LocalFn,
    y: jax.Array,
    phi: jax.Array,
    target: jax.Array,
    lo: jax.Array,
    hi: jax.Array,
    *,
    u_warm: jax.Array | None = None,
    iterations: int = 20,
) -> tuple[jax.Array, jax.Array]:
    """``argmin_{u ∈ [lo, hi]} ‖target − fn(y, φ, u)‖`` per agent.

    Parameters
    ----------
    fn : local map (N, n), (N, d_max, n), (N, m) -> (N, n)
    y, phi, target : (N, n), (N, d_max, n), (N, n)
    lo, hi : (N, m) input box
    u_warm : (N, m), optional
        A warm start (e.g. the previous step's solution), tried first. Zero, the box
        centre and the points at 20 % and 80 % of the box are tried always without a
        warm start, and with one only when some agent's warm solve has not reached
        its target (a residual above 1,000 machine epsilons of the target's scale,
        e.g. an unreachable reference); the lowest cost wins, the warm start on ties.
    iterations : int
        Most Levenberg–Marquardt iterations per start (each start stops once every
        agent has converged).

    Returns
    -------
    u : (N, m) the minimiser found; cost : (N,) ``‖target − f‖²`` there.
    """
    lo = jnp.asarray(lo, y.dtype)
    hi = jnp.asarray(hi, y.dtype)
    phi = jnp.asarray(phi, y.dtype)
    target = jnp.asarray(target, y.dtype)
    fn = with_dtype(fn, y.dtype)
    starts = [jnp.zeros_like(lo), 0.5 * (lo + hi), lo + 0.2 * (hi - lo), lo + 0.8 * (hi - lo)]
    if u_warm is not None:  # the warm start's solution comes first (wins ties)
        starts.insert(0, jnp.asarray(u_warm, y.dtype))
    return _lm_starts(
        fn, y, phi, target, jnp.stack(starts), lo, hi, iterations, warm=u_warm is not None
    )


def bounded_scalar_min(
    objective: Callable[[jax.Array], jax.Array],
    shape: tuple[int, ...],
    dtype: jnp.dtype,
    *,
    grid: int = 16,
    refine: int = 20,
    eps: float = 1e-6,
    shared: Callable[[jax.Array], jax.Array] | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Minimise independent scalar functions over (0, 1), all at once.

    ``objective(alpha)`` maps an array of shape ``shape`` (one α per problem) to
    the objective values of the same shape; problem p's value may depend only on
    ``alpha[p]``. A uniform grid of ``grid`` interior points locates the best
    bracket, then ``refine`` golden-section steps shrink it by 0.618 each.
    ``shared(a)``, if given, evaluates every problem at the same scalar α = a (often
    one pass where ``objective`` needs several); it must equal
    ``objective(full(shape, a))``. Returns ``(alpha, value)``.
    """
    pts = (jnp.arange(grid, dtype=dtype) + 0.5) / grid
    at_all = shared if shared is not None else (lambda a: objective(jnp.full(shape, a, dtype)))
    vals = jax.vmap(at_all)(pts)  # (grid, *shape)
    best = jnp.argmin(vals, axis=0)
    h = 1.0 / grid
    a = jnp.clip(pts[best] - h, eps, 1 - eps)
    b = jnp.clip(pts[best] + h, eps, 1 - eps)
    g = (jnp.sqrt(5.0) - 1) / 2
    c = b - g * (b - a)
    d = a + g * (b - a)
    fc, fd = objective(c), objective(d)

    def body(_: int, carry: tuple) -> tuple:
        a, b, c, d, fc, fd = carry
        left = fc < fd  # minimum in [a, d]
        a2 = jnp.where(left, a, c)
        b2 = jnp.where(left, d, b)
        c2 = jnp.where(left, b2 - g * (b2 - a2), d)
        d2 = jnp.where(left, c, a2 + g * (b2 - a2))
        fnew = objective(jnp.where(left, c2, d2))
        fc2 = jnp.where(left, fnew, fd)
        fd2 = jnp.where(left, fc, fnew)
        return a2, b2, c2, d2, fc2, fd2

    a, b, c, d, fc, fd = jax.lax.fori_loop(0, refine, body, (a, b, c, d, fc, fd))
    # the bracket's ends too, so that a minimum on the boundary of (0, 1) is found
    cand = jnp.stack([c, d, a, b])
    fcand = jnp.stack([fc, fd, objective(a), objective(b)])
    pick = jnp.argmin(fcand, axis=0)
    alpha = jnp.take_along_axis(cand, pick[None], axis=0)[0]
    value = jnp.take_along_axis(fcand, pick[None], axis=0)[0]
    # Never return worse than the best grid point.
    grid_best = jnp.min(vals, axis=0)
    alpha = jnp.where(value <= grid_best, alpha, pts[best])
    return alpha, jnp.minimum(value, grid_best)


def _secant_point(a: jax.Array, b: jax.Array, fa: jax.Array, fb: jax.Array) -> jax.Array:
    """The regula falsi point of the bracket [a, b] (b where fa = fb), kept in it."""
    den = fb - fa
    x = jnp.where(den != 0, b - fb * (b - a) / jnp.where(den != 0, den, 1.0), b)
    return jnp.clip(x, jnp.minimum(a, b), jnp.maximum(a, b))


def _illinois_update(
    a: jax.Array, b: jax.Array, fa: jax.Array, fb: jax.Array, x: jax.Array, fx: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """The Illinois bracket after evaluating ``fx`` = f(x): (a, b, fa, fb) with x as
    the new b; the old b becomes a where the sign changed, else f(a) is halved."""
    swap = fx * fb < 0
    return jnp.where(swap, b, a), x, jnp.where(swap, fb, 0.5 * fa), fx


def bounded_root_or_min(
    signed: Callable[[jax.Array], jax.Array],
    shape: tuple[int, ...],
    dtype: jnp.dtype,
    *,
    grid: int = 32,
    refine: int = 30,
    eps: float = 1e-6,
    shared: Callable[[jax.Array], jax.Array] | None = None,
) -> tuple[jax.Array, jax.Array]:
    """``min |r_p(α)|`` over (0, 1) for many independent signed functions, with the
    root rule of :func:`interpolated_root_or_min` on the functions themselves.

    ``signed(alpha)`` and ``shared(a)`` as in :func:`bounded_scalar_min`, signed.
    Where r changes sign on the uniform grid of ``grid`` cells over [eps, 1 − eps],
    the root nearest ½ (the sign-change cell whose midpoint is nearest ½, the left
    one on a tie), solved by ``refine`` Illinois steps; elsewhere the minimum of |r|
    (:func:`bounded_scalar_min`). Returns ``(alpha, |r(alpha)|)``.
    """
    pts = jnp.linspace(eps, 1.0 - eps, grid + 1, dtype=dtype)
    at_all = shared if shared is not None else (lambda a: signed(jnp.full(shape, a, dtype)))
    vals = jax.vmap(at_all)(pts)  # (grid + 1, *shape)
    change = vals[:-1] * vals[1:] < 0
    bracketed = jnp.any(change, axis=0)
    dist = jnp.abs(0.5 * (pts[:-1] + pts[1:]) - 0.5).reshape((grid,) + (1,) * len(shape))
    q = jnp.argmin(jnp.where(change, dist, jnp.inf), axis=0)
    take = lambda a, i: jnp.take_along_axis(a, i[None], axis=0)[0]  # noqa: E731
    a, b = pts[q], pts[q + 1]
    fa, fb = take(vals, q), take(vals, q + 1)

    def body(_: int, carry: tuple) -> tuple:
        a, b, fa, fb = carry
        x = _secant_point(a, b, fa, fb)
        return _illinois_update(a, b, fa, fb, x, signed(x))

    a, b, fa, fb = jax.lax.fori_loop(0, refine, body, (a, b, fa, fb))
    at_min, v_min = bounded_scalar_min(
        lambda al: jnp.abs(signed(al)), shape, dtype, grid=grid, eps=eps,
        shared=None if shared is None else (lambda s_: jnp.abs(shared(s_))),
    )  # fmt: skip
    return jnp.where(bracketed, b, at_min), jnp.where(bracketed, jnp.abs(fb), v_min)


def chebyshev_nodes(count: int, dtype: jnp.dtype, *, eps: float = 1e-6) -> np.ndarray:
    """``count`` Chebyshev points of the second kind on ``[eps, 1 − eps]``, increasing
    (both ends included): the nodes on which polynomial interpolation of a smooth
    function is well conditioned (Lebesgue constant ~ (2/π) log count).

    A numpy array (computed on the host, a constant of any jitted caller), so that
    :func:`interpolated_root_or_min` builds its interpolation matrix once, at trace
    time, not in every call."""
    g = np.arange(count, dtype=float)
    t = 0.5 * (1.0 - np.cos(np.pi * g / (count - 1)))
    return (eps + (1.0 - 2.0 * eps) * t).astype(jnp.dtype(dtype))


def barycentric(values: jax.Array, nodes: jax.Array, x: jax.Array) -> jax.Array:
    """The polynomial through ``(nodes, values)`` at x, for many problems at once.

    ``values`` (G, *shape) at the G :func:`chebyshev_nodes` (any affine image of
    them), ``x`` of ``shape`` (one abscissa per problem). The second barycentric
    formula with the weights ``(−1)^g`` (halved at the ends) of Chebyshev points of
    the second kind: O(G) per point, backward stable, exact at the nodes.
    """
    count = nodes.shape[0]
    w = jnp.where(jnp.arange(count) % 2 == 0, 1.0, -1.0).astype(values.dtype)
    w = w.at[0].multiply(0.5).at[-1].multiply(0.5)
    expand = (count,) + (1,) * x.ndim
    diff = x[None] - nodes.reshape(expand)
    hit = diff == 0
    c = w.reshape(expand) / jnp.where(hit, 1.0, diff)
    p = jnp.sum(c * values, axis=0) / jnp.sum(c, axis=0)
    at_node = jnp.sum(jnp.where(hit, values, 0.0), axis=0)  # the nodes are distinct
    return jnp.where(jnp.any(hit, axis=0), at_node, p)


def _barycentric_matrix(nodes: jax.Array, x: jax.Array) -> jax.Array:
    """(len(x), G) matrix P with ``P @ values = barycentric(values, nodes, x)``."""
    count = nodes.shape[0]
    eye = jnp.eye(count, dtype=nodes.dtype)
    return jax.vmap(lambda xi: barycentric(eye, nodes, jnp.full((count,), xi)))(x)


def _fine_grid_impl(nodes: jax.Array, sub: int) -> tuple[jax.Array, jax.Array]:
    frac = jnp.arange(sub, dtype=nodes.dtype) / sub
    fine = jnp.concatenate(
        [(nodes[:-1, None] + frac[None] * (nodes[1:] - nodes[:-1])[:, None]).ravel(), nodes[-1:]]
    )
    return fine, _barycentric_matrix(nodes, fine)


@functools.lru_cache(maxsize=32)
def _fine_grid(nodes: bytes, dtype: str, sub: int) -> tuple[np.ndarray, np.ndarray]:
    """Each cell between the nodes cut into ``sub``: the fine grid (M,) and the (M, G)
    matrix P with ``P @ values = barycentric(values, nodes, fine)``.

    Constants of any jitted caller, computed once per process by one compiled
    program, called as an executable so that it runs even inside a caller's trace
    (op by op, eagerly, the same arithmetic costs ~40 compilations)."""
    nd = np.frombuffer(nodes, dtype)
    spec = jax.ShapeDtypeStruct(nd.shape, nd.dtype)
    compiled = jax.jit(_fine_grid_impl, static_argnums=1).lower(spec, sub).compile()
    fine, interp = compiled(nd)
    return np.asarray(fine), np.asarray(interp)


def interpolated_root_or_min(
    values: jax.Array, nodes: jax.Array, *, iterations: int = 6, subdivisions: int = 16
) -> tuple[jax.Array, jax.Array]:
    """Minimise ``|r_p(α)|`` between the first and last node for many independent
    smooth signed residuals, from their values at Chebyshev nodes only.

    ``values`` (G, *shape) are ``r`` at the :func:`chebyshev_nodes` ``nodes``. The
    search runs on the polynomial interpolant ``p`` of the values
    (:func:`barycentric`), so it needs no further evaluations of r:

    1. the interpolant on a fine grid (each cell between nodes cut into
       ``subdivisions``; one matrix product for all problems);
    2. a root beats no root, and of several roots the one **nearest ½** is taken:
       among the fine cells where p changes sign, the one whose midpoint is nearest
       ½ (the left one on a tie). The rule is a property of r, not of the grid, so
       any node count that resolves the roots picks the same root. Without a sign
       change: the fine point of least |p| in the two cells around the node of
       least |r|;
    3. ``iterations`` derivative-free steps on the interpolant, one evaluation per
       problem each: Illinois (modified regula falsi) in the fine bracket for a
       root, successive parabolic interpolation on the three fine points around
       the best one for a minimum of |p| without a root. On a fine cell the
       interpolant is nearly linear (nearly quadratic), so a few steps reach
       rounding.

    Without a root, the best node and the best fine point stay candidates. For a
    function analytic near the interval the interpolant converges geometrically in
    G. Returns ``(alpha, |p(alpha)|)``, both of shape ``shape``.
    """
    count = nodes.shape[0]
    shape = values.shape[1:]
    flat = values.reshape(count, -1)  # (G, K)
    dtype = flat.dtype
    cols = jnp.arange(flat.shape[1])
    take = lambda a, i: jnp.take_along_axis(a, i[None], axis=0)[0]  # noqa: E731
    absv = jnp.abs(flat)
    best = jnp.argmin(absv, axis=0)

    # 2. the interpolant on the fine grid (node q is fine point q * subdivisions)
    sub = subdivisions
    # the fine grid and its interpolation matrix depend on the nodes alone (concrete:
    # chebyshev_nodes returns numpy): constants of a jitted caller, built on the host
    # once per process (evaluated eagerly in JAX they cost ~40 compilations)
    fine, interp = map(jnp.asarray, _fine_grid(np.asarray(nodes, dtype).tobytes(),
                                               np.dtype(dtype).str, sub))  # fmt: skip
    nodes = jnp.asarray(nodes, dtype)
    n_fine = fine.shape[0]
    vf = interp @ flat  # (M, K)
    vf = vf.at[::sub].set(flat)  # exactly the node values at the nodes
    # bracketed: of the fine cells where p changes sign, the one nearest ½
    fchange = vf[:-1] * vf[1:] < 0  # (M - 1, K)
    bracketed = jnp.any(fchange, axis=0)
    dist = jnp.abs(0.5 * (fine[:-1] + fine[1:]) - 0.5)  # a constant of the grid
    fpair = jnp.argmin(jnp.where(fchange, dist[:, None], jnp.inf), axis=0)
    ra, rb = fine[fpair], fine[fpair + 1]
    fra, frb = vf[fpair, cols], vf[fpair + 1, cols]
    # unbracketed: the fine point of least |p| within the cells around the best node
    win2 = jnp.clip((best[None] - 1) * sub + jnp.arange(2 * sub + 1)[:, None], 0, n_fine - 1)
    fbest = take(win2, jnp.argmin(jnp.abs(vf[win2, cols]), axis=0))
    lo_i, hi_i = jnp.maximum(fbest - 1, 0), jnp.minimum(fbest + 1, n_fine - 1)
    ma, mb = fine[lo_i], fine[hi_i]

    def p(x: jax.Array) -> jax.Array:
        return barycentric(flat, nodes, x)

    def vertex(x0: jax.Array, x1: jax.Array, x2: jax.Array, f0: jax.Array, f1: jax.Array,
               f2: jax.Array) -> jax.Array:  # fmt: skip
        """Abscissa of the parabola's vertex through three points (x1 if degenerate)."""
        num = (x1 - x0) ** 2 * (f1 - f2) - (x1 - x2) ** 2 * (f1 - f0)
        den = (x1 - x0) * (f1 - f2) - (x1 - x2) * (f1 - f0)
        v = jnp.where(den != 0, x1 - 0.5 * num / jnp.where(den != 0, den, 1.0), x1)
        return jnp.clip(v, jnp.minimum(x0, x2), jnp.maximum(x0, x2))

    # minimum: the fine point of least |p| and its neighbours, p signed so that the
    # minimum of |p| is a minimum of sp (p keeps its sign there)
    sgn = jnp.where(vf[fbest, cols] < 0, -1.0, 1.0).astype(dtype)
    m0, m1, m2 = ma, fine[fbest], mb
    h0, h1, h2 = sgn * vf[lo_i, cols], sgn * vf[fbest, cols], sgn * vf[hi_i, cols]

    def body(_: int, carry: tuple) -> tuple:
        a, b, fa, fb, m0, m1, m2, h0, h1, h2 = carry
        # root: an Illinois step in the bracket [a, b], f(a) f(b) < 0
        x = _secant_point(a, b, fa, fb)
        # minimum: a step of successive parabolic interpolation on (m0, m1, m2)
        v = vertex(m0, m1, m2, h0, h1, h2)
        fx, fv = jax.vmap(p)(jnp.stack([x, v]))  # both problems kinds in one evaluation
        a2, _, fa2, _ = _illinois_update(a, b, fa, fb, x, fx)
        hv = sgn * fv
        better, right = hv < h1, v > m1
        # keep the best point in the middle, and the bracket of the minimum around it
        n0 = jnp.where(better, jnp.where(right, m1, m0), jnp.where(right, m0, v))
        n1 = jnp.where(better, v, m1)
        n2 = jnp.where(better, jnp.where(right, m2, m1), jnp.where(right, v, m2))
        k0 = jnp.where(better, jnp.where(right, h1, h0), jnp.where(right, h0, hv))
        k1 = jnp.where(better, hv, h1)
        k2 = jnp.where(better, jnp.where(right, h2, h1), jnp.where(right, hv, h2))
        return a2, x, fa2, fx, n0, n1, n2, k0, k1, k2

    carry = (ra, rb, fra, frb, m0, m1, m2, h0, h1, h2)
    _, xr, _, fxr, _, xm, _, _, hm, _ = jax.lax.fori_loop(0, iterations, body, carry, unroll=True)
    # a root: the one nearest ½ (another root's node must not win on |p|); none: the
    # least |p| of the best node, the best fine point and the refined minimum
    cand = jnp.stack([nodes[best], fine[fbest], xm])
    fcand = jnp.stack([jnp.abs(take(flat, best)), jnp.abs(vf[fbest, cols]), jnp.abs(hm)])
    pick = jnp.argmin(fcand, axis=0)
    alpha = jnp.where(bracketed, xr, take(cand, pick))
    value = jnp.where(bracketed, jnp.abs(fxr), take(fcand, pick))
    return alpha.reshape(shape), value.reshape(shape)
