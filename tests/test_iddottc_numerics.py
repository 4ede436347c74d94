"""The numerical kernels IDDOTTC's step is built from, each against an independent
reference: the bounded scalar minimiser and the interpolated root-or-minimum search of
(39)/(49) (polynomials, a dense grid, convergence in the number of nodes), barycentric
interpolation, the Lanczos spectral norm of (42) (dense SVD), the reverse-mode Jacobian
rows of (37) (forward mode) and their pull-back (plain autodiff), the Jacobi SVD of
(47) (LAPACK), and the passes over agents in chunks (the map over all agents at once).
The controller's equations themselves: ``test_iddottc.py``."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iddc import Graph
from iddc._local import (
    JacobianBlocks,
    block_to_dense,
    chunked_map,
    gather_neighbours,
    jacobian_blocks,
    state_blocks,
)
from iddc.control._solvers import bounded_scalar_min
from iddc.control.iddottc import Regressor, gain

pytestmark = pytest.mark.float64


def test_bounded_scalar_min_matches_brute_force():
    rng = np.random.default_rng(0)
    a, b, c = (jnp.asarray(rng.uniform(-3, 3, 50)) for _ in range(3))

    def objective(x):
        return jnp.abs(jnp.sin(a * x + b) + c * x)  # smooth, possibly with a root

    alpha, val = jax.jit(lambda: bounded_scalar_min(objective, (50,), jnp.float64))()
    grid = jnp.linspace(1e-6, 1 - 1e-6, 20001)
    brute = jax.vmap(lambda t: objective(jnp.full((50,), t)))(grid).min(axis=0)
    assert np.all(np.asarray(val) <= np.asarray(brute) + 1e-4)
    np.testing.assert_allclose(objective(alpha), val, atol=1e-12)


def _sine_family(n_problems=200, seed=1):
    rng = np.random.default_rng(seed)
    a, b, c = (jnp.asarray(rng.uniform(-3, 3, n_problems)) for _ in range(3))
    return lambda x: jnp.sin(a * x + b) + c * x  # smooth; some have a root in (0, 1), some not


def _brute_min_abs(signed, n_problems):
    grid = jnp.linspace(1e-6, 1 - 1e-6, 20001)
    return jnp.abs(jax.vmap(lambda t: signed(jnp.full((n_problems,), t)))(grid)).min(axis=0)


def test_interpolated_root_or_min_is_exact_for_polynomials():
    """Values of polynomials of degree < G: the interpolant is the function itself, so
    roots and minima come out to rounding (against numpy's roots and a dense grid)."""
    from iddc.control._solvers import chebyshev_nodes, interpolated_root_or_min

    rng = np.random.default_rng(4)
    nodes = chebyshev_nodes(12, jnp.float64)
    roots = rng.uniform(0.05, 0.95, 40)
    # 40 cubics with one root each in (0, 1) and 40 positive quadratics without one
    cubic = [np.poly1d([1.0, 0.0, 0.3]) * np.poly1d([1.0, -r]) for r in roots]
    quad = [np.poly1d([1.0, -2 * c, c * c + 0.01 + 0.1 * rng.uniform()]) for c in roots]
    polys = cubic + quad
    values = jnp.asarray(np.stack([[q(float(t)) for q in polys] for t in nodes]))
    alpha, val = jax.jit(functools.partial(interpolated_root_or_min, nodes=nodes))(values)
    alpha, val = np.asarray(alpha), np.asarray(val)
    np.testing.assert_allclose(alpha[:40], roots, atol=1e-12)
    assert np.all(val[:40] < 1e-13)
    np.testing.assert_allclose(alpha[40:], roots, atol=1e-9)  # vertices of the quadratics
    np.testing.assert_allclose(val[40:], [q(r) for q, r in zip(quad, roots, strict=True)],
                               rtol=1e-12)  # fmt: skip


def test_barycentric_interpolates_polynomials_exactly_and_hits_nodes():
    from iddc.control._solvers import barycentric, chebyshev_nodes

    nodes = chebyshev_nodes(9, jnp.float64)
    assert float(nodes[0]) == pytest.approx(1e-6) and float(nodes[-1]) == pytest.approx(1 - 1e-6)
    assert np.all(np.diff(np.asarray(nodes)) > 0)
    coef = np.random.default_rng(0).normal(size=(5, 9))  # 5 polynomials of degree 8
    poly = lambda x: sum(coef[:, d] * x**d for d in range(9))  # noqa: E731
    values = jnp.stack([poly(float(t)) for t in nodes])  # (9, 5)
    x = jnp.asarray([0.0137, 0.5, 0.77, 0.999, float(nodes[3])])
    expect = np.array([poly(float(xi))[i] for i, xi in enumerate(x)])
    np.testing.assert_allclose(barycentric(values, nodes, x), expect, rtol=1e-11, atol=1e-12)
    assert float(barycentric(values, nodes, x)[4]) == float(values[3, 4])  # exact at a node


def test_interpolated_root_or_min_converges_with_nodes():
    from iddc.control._solvers import chebyshev_nodes, interpolated_root_or_min

    signed = _sine_family()
    brute = np.asarray(_brute_min_abs(signed, 200))
    errors = []
    for count in (8, 12, 16):
        nodes = chebyshev_nodes(count, jnp.float64)
        values = jax.vmap(lambda t: signed(jnp.full((200,), t)))(nodes)
        alpha, _ = jax.jit(functools.partial(interpolated_root_or_min, nodes=nodes))(values)
        true = np.asarray(jnp.abs(signed(alpha)))  # the real residual at the interpolated α
        errors.append(np.max(true - brute))
    # geometric convergence in the number of nodes (|a| <= 3: analytic, moderate frequency)
    assert errors[0] < 1e-2 and errors[1] < 1e-5 and errors[2] < 1e-8, errors


@pytest.mark.parametrize("n_agents", [40, 300])
def test_lanczos_spectral_norm_matches_dense_svd(n_agents):
    """Above DENSE_NORM_LIMIT rows the norm of (42) is iterative: 20 Lanczos steps
    give the dense SVD's value cold (to 1e-5), warm-started after a perturbation (to
    1e-10), never above it, and 0 for the zero matrix; just above the switch (80 rows)
    as well as far above it."""
    from iddc._local import DENSE_NORM_LIMIT, spectral_norm

    g = Graph.circulant(n_agents, [1, 2, 5])
    sup, sm = jnp.asarray(g.support_index), jnp.asarray(g.support_mask)
    rng = np.random.default_rng(0)
    blocks = jnp.asarray(rng.normal(size=(n_agents, sup.shape[1], 2, 2)))
    assert n_agents * 2 > DENSE_NORM_LIMIT
    norm = jax.jit(lambda b, v: spectral_norm(b, sup, sm, iterations=20, v0=v))
    exact = np.linalg.norm(np.asarray(block_to_dense(blocks, sup, sm)), 2)
    est, v = norm(blocks, jnp.ones((n_agents, 2)))
    assert exact * (1 - 1e-5) <= float(est) <= exact * (1 + 1e-12)
    moved = blocks + 0.01 * jnp.asarray(rng.normal(size=blocks.shape))
    exact2 = np.linalg.norm(np.asarray(block_to_dense(moved, sup, sm)), 2)
    est2, _ = norm(moved, v)
    np.testing.assert_allclose(float(est2), exact2, rtol=1e-10)
    zero, _ = norm(jnp.zeros_like(blocks), jnp.ones((n_agents, 2)))
    assert float(zero) == 0.0


@pytest.fixture(scope="module")
def ring6():
    """scalable_ring with 6 agents and a model fitted on it (shared by the reverse-mode
    Jacobian and pull-back tests)."""
    import iddc
    from iddc import benchmarks

    plant = benchmarks.make("scalable_ring", n_agents=6)
    data = iddc.excite(plant, 200, seed=0)
    return plant, iddc.fit(data, hidden=(16, 16), epochs=2, quiet=True, dtype=jnp.float64)


@pytest.mark.parametrize("with_extra", [False, True])
def test_reverse_mode_jacobian_rows_equal_forward_mode(ring6, with_extra):
    """(37): the reverse-mode rows (one pull-back per row, through the learned model's
    transposed kernels) equal row j of the forward-mode Jacobian at ẑ_ij."""
    from iddc.control.iddottc import jacobian_rows_at

    plant, model = ring6
    form = model.agent_form(reverse=True)
    idx, mask = jnp.asarray(plant.graph.neighbour_index), jnp.asarray(plant.graph.neighbour_mask)
    rng = np.random.default_rng(3)

    def point():
        y = jnp.asarray(rng.normal(size=(6, 2)))
        return Regressor(y, gather_neighbours(idx, mask, y), jnp.asarray(rng.normal(size=(6, 2))))

    x_star, x, extra = point(), point(), point()
    alpha = jnp.asarray(rng.uniform(size=(6, 2)))
    fast = lambda y, phi, u: form.fn_reverse((form.leaves, form.kernels_t), y, phi, u)  # noqa: E731
    out = jacobian_rows_at(fast, x_star, x, alpha, mask, extra=extra if with_extra else None)
    rows, at_extra = out if with_extra else (out, None)
    for j in range(2):
        z = x_star.lerp(x, alpha[:, j])
        ref = jacobian_blocks(model.local, z.y, z.phi, z.u, mask)
        np.testing.assert_allclose(rows.fy[:, j], ref.fy[:, j], atol=1e-12)
        np.testing.assert_allclose(rows.fphi[:, :, j], ref.fphi[:, :, j], atol=1e-12)
        np.testing.assert_allclose(rows.fu[:, j], ref.fu[:, j], atol=1e-12)
    if with_extra:
        ref = jacobian_blocks(model.local, extra.y, extra.phi, extra.u, mask)
        for a, b in zip(at_extra, ref, strict=True):
            np.testing.assert_allclose(a, b, atol=1e-12)


def test_transposed_kernel_pullback_gives_the_parameter_gradient_too(ring6):
    """The custom pull-back of the reverse-mode form is the true VJP in every argument:
    its parameter gradient equals plain autodiff's (so nothing trained through it is
    silently wrong). (The module's fitted model: two hidden layers, fitted normalisation.)"""
    plant, model = ring6
    form = model.agent_form(reverse=True)  # no fast path: z(v(0)) computed, exact gradients
    rng = np.random.default_rng(0)
    n_agents, d_max = plant.n_agents, plant.graph.max_degree
    y, phi, u = (jnp.asarray(rng.normal(size=s))
                 for s in ((n_agents, 2), (n_agents, d_max, 2), (n_agents, 2)))  # fmt: skip

    def loss(params, reverse):
        leaves = (params, *form.leaves[1:])
        out = form.fn_reverse((leaves, form.kernels_t), y, phi, u) if reverse else form.fn(
            leaves, y, phi, u)  # fmt: skip
        return jnp.sum(jnp.sin(out))

    g_fast = jax.grad(loss)(model.params, True)
    g_plain = jax.grad(loss)(model.params, False)
    for a, b in zip(jax.tree_util.tree_leaves(g_fast), jax.tree_util.tree_leaves(g_plain),
                    strict=True):  # fmt: skip
        np.testing.assert_allclose(a, b, atol=1e-12)


@pytest.mark.parametrize(("n", "m"), [(2, 1), (2, 2), (3, 2), (2, 3), (4, 3), (6, 6)])
def test_jacobi_svd_matches_lapack(n, m):
    """(47)'s SVD: singular values equal LAPACK's (relative 1e-12, also the small ones
    of an ill-conditioned matrix), A V = W with V orthogonal, zero and rank-deficient
    matrices included; the gain equals the LAPACK-based solve."""
    from iddc.control.iddottc._gain import JACOBI_MAX_M, jacobi_svd

    rng = np.random.default_rng(n * 10 + m)
    a = rng.normal(size=(50, n, m))
    a[0] = 0.0
    a[1, :, -1] = a[1, :, 0]  # rank-deficient
    a[2] = a[2] * np.logspace(0, -6, m)[None]  # singular values spread over 1e6
    w, s, v = jacobi_svd(jnp.asarray(a))
    ref = np.linalg.svd(a, compute_uv=False)  # (50, min(n, m)), descending
    got = np.sort(np.asarray(s), axis=1)[:, ::-1][:, : min(n, m)]
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(np.einsum("inj,imj->inm", w, v), a, atol=1e-13)
    eye = np.broadcast_to(np.eye(m), (50, m, m))
    np.testing.assert_allclose(np.einsum("ikm,ikl->iml", v, v), eye, atol=1e-13)
    assert m <= JACOBI_MAX_M
    jac = JacobianBlocks(jnp.asarray(rng.normal(size=(50, n, n))),
                         jnp.asarray(rng.normal(size=(50, 2, n, n))), jnp.asarray(a))  # fmt: skip
    g_check = jnp.asarray(rng.normal(size=(50, 3, n, n)))
    b, cond, ill = gain(jac, g_check, rcond=1e-6)
    u_, sv, vt = np.linalg.svd(a, full_matrices=False)
    lam = 1e-6 * sv[:, :1]
    pinv = np.einsum("ikm,ik,ink->imn", vt, sv / (sv**2 + lam**2 + 1e-300), u_)
    rhs = np.asarray(g_check - state_blocks(jac))
    expected = np.einsum("imn,isnl->isml", pinv, rhs)
    # agent 1's null direction enters as s_min/λ² with s_min at rounding level, which
    # differs between the two SVDs: compare it only to the regularisation level
    keep = np.arange(50) != 1
    np.testing.assert_allclose(np.asarray(b)[keep], expected[keep], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(b)[1], expected[1], atol=1e-3)
    assert bool(ill[0]) and np.isinf(cond[0]) and (m == 1 or bool(ill[1]))


@pytest.mark.parametrize("n_agents,chunk", [(13, 5), (12, 5), (12, 4), (7, 7), (1, 3)])
def test_chunked_map_is_the_map_over_all_agents_with_or_without_overlap(n_agents, chunk):
    """Per-agent work in chunks equals it on all agents at once, bitwise: where the
    chunk does not divide N (13 in chunks of 5: starts 0, 5, 8) the last chunk
    overlaps the one before it instead of padding every leaf with copies."""
    rng = np.random.default_rng(0)
    w = jnp.asarray(rng.normal(size=(n_agents, 3, 4)), jnp.float32)
    x = jnp.asarray(rng.normal(size=(n_agents, 4)), jnp.float32)

    def fn(w, x):
        h = jnp.tanh(jnp.einsum("aij,aj->ai", w, x))
        return {"h": h, "s": h.sum(1) * x[:, 0]}

    whole = jax.jit(fn)(w, x)
    parts = jax.jit(lambda w, x: chunked_map(fn, n_agents, chunk, w, x))(w, x)
    for key in ("h", "s"):
        np.testing.assert_array_equal(np.asarray(parts[key]), np.asarray(whole[key]), key)
