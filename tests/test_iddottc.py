"""Equation-level tests of the paper's controller with a linear plant and its exact model."""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from iddc import Graph, Plant
from iddc._errors import ParameterError
from iddc._local import (
    JacobianBlocks,
    block_to_dense,
    gather_neighbours,
    jacobian_blocks,
    state_blocks,
)
from iddc.control._solvers import chebyshev_nodes
from iddc.control.iddottc import (
    IDDOTTC,
    Regressor,
    g_from_jacobians,
    gain,
    search_alpha,
)
from iddc.control.iddottc._mean_value import g_hat_tangent, residuals_at_nodes, rows_at_alpha
from iddc.control.iddottc._state import Topology
from iddc.monitor import theorem2_monitor, true_mean_value_alpha
from iddc.simulation import simulate

pytestmark = pytest.mark.float64

GRAPH = Graph.ring_with_chords(4)  # unequal in-degrees: agent 0 has 2 neighbours
A = np.array([0.5, 0.6, 0.4, 0.55])
B = np.array([0.2, 0.1, 0.25, 0.15])
G = np.array([1.0, 0.8, 1.2, 0.9])
T = 60


@functools.cache  # one plant object: built (and checked) once, its programs shared
def linear_siso() -> Plant:
    deg = jnp.asarray(GRAPH.in_degrees, float)

    def local(y, phi, u):
        return A[:, None] * y + B[:, None] * phi.sum(1) / deg[:, None] + G[:, None] * u

    return Plant.from_local(GRAPH, local, n=1, m=1, u_bounds=(-5, 5), name="linear")


@functools.cache
def linear_mimo(n: int = 2, m: int = 2, seed: int = 1) -> Plant:
    rng = np.random.default_rng(seed)
    N = GRAPH.n_agents
    Ay = 0.4 * rng.uniform(-1, 1, (N, n, n))
    Aphi = 0.15 * rng.uniform(-1, 1, (N, GRAPH.max_degree, n, n))
    Bu = np.eye(n, m)[None] * rng.uniform(0.8, 1.2, (N, 1, 1)) + 0.2 * rng.uniform(
        -1, 1, (N, n, m)
    )

    def local(y, phi, u):
        return (
            jnp.einsum("inj,ij->in", Ay, y)
            + jnp.einsum("isnj,isj->in", Aphi, phi)
            + jnp.einsum("inm,im->in", Bu, u)
        )

    return Plant.from_local(GRAPH, local, n=n, m=m, u_bounds=(-5, 5), name="linear_mimo")


def sine_reference(n: int = 1) -> np.ndarray:
    k = np.arange(T + 2)[:, None, None]
    i = np.arange(4)[None, :, None]
    c = np.arange(n)[None, None, :]
    return 0.5 * np.sin(2 * np.pi * k / 30 + 0.7 * i + 1.3 * c) + 0.1 * i


Y0 = np.full((4, 1), 0.8)


def run(plant: Plant, **kw):
    ctrl = IDDOTTC(plant, beta=kw.pop("beta", 0.5), c=-0.3, dtype=jnp.float64, **kw)
    ref = sine_reference(plant.n)
    y0 = np.full((4, plant.n), 0.8)
    return ctrl, simulate(plant, ctrl, ref, T, y0=y0), ref


def test_reference_input_equals_analytic_inverse():
    plant = linear_siso()
    ctrl = IDDOTTC(plant, dtype=jnp.float64)
    ref = sine_reference()
    state = ctrl.init(ref, Y0)
    h = np.stack([ref[:, GRAPH.neighbours(i), 0].mean(1) for i in range(4)], 1)  # h*(k)
    u_exact = (ref[1:, :, 0] - A * ref[:-1, :, 0] - B * h[:-1]) / G
    np.testing.assert_allclose(np.asarray(state.u_star)[..., 0], u_exact, atol=1e-9)


def test_initial_gain_matches_lambda_a_kron_plus_c():
    plant = linear_mimo(n=2, m=1)
    ctrl = IDDOTTC(plant, c=-0.4, dtype=jnp.float64)
    dense = np.asarray(
        block_to_dense(
            ctrl.initial_gain(), jnp.asarray(GRAPH.support_index), jnp.asarray(GRAPH.support_mask)
        )
    )
    i_mn = np.eye(1, 2)
    expected = np.kron(GRAPH.laplacian_weights, i_mn) + np.kron(np.eye(4), -0.4 * i_mn)
    np.testing.assert_allclose(dense, expected, atol=1e-12)


@pytest.mark.parametrize("feedback", ["predicted", "measured"])
def test_error_decreases_every_step_after_k2(feedback):
    _, traj, _ = run(linear_siso(), feedback=feedback)
    e = np.linalg.norm(traj.error.reshape(T + 1, -1), axis=1)
    assert np.all(np.diff(e[2:40]) < 0)
    assert e[-1] < 1e-8


def test_error_decreases_mimo_and_underactuated_is_bounded():
    _, traj, _ = run(linear_mimo())
    e = np.linalg.norm(traj.error.reshape(T + 1, -1), axis=1)
    assert np.all(np.diff(e[2:30]) < 0) and e[-1] < 1e-8
    _, traj_u, _ = run(linear_mimo(n=2, m=1))
    assert traj_u.ok and np.all(np.isfinite(traj_u.Y))


def test_g_hat_reproduces_predicted_error():
    """Predicted mode: Ĝ(α̂(k)) E(k) = Ŷ(k+1) − Y*(k+1) (49) for an exact model."""
    _, traj, ref = run(linear_siso())
    sup, smask = jnp.asarray(GRAPH.support_index), jnp.asarray(GRAPH.support_mask)
    for k in range(2, 20):
        g_hat = block_to_dense(jnp.asarray(traj.diagnostics["g_hat_prev"][k + 1]), sup, smask)
        y_hat_next = traj.diagnostics["y_hat"][k + 1]
        lhs = np.asarray(g_hat) @ traj.error[k].ravel()
        np.testing.assert_allclose(lhs, (y_hat_next - ref[k + 1]).ravel(), atol=1e-9)


def test_contraction_target_norm_is_one_over_one_plus_beta_plus_error():
    """(42): ‖Ǧ(k)‖₂ = 1/(1 + β + ‖E(k−1)‖), the spectral norm taken independently of
    the controller's (an SVD of the dense matrix, not the Lanczos iteration that built
    Ǧ), and the controller's reported norm agrees with it."""
    beta = 0.7
    _, traj, _ = run(linear_mimo(), beta=beta)
    e = np.linalg.norm(traj.error.reshape(T + 1, -1), axis=1)
    k = np.arange(2, 25)
    sup, smask = jnp.asarray(GRAPH.support_index), jnp.asarray(GRAPH.support_mask)
    dense = [np.asarray(block_to_dense(jnp.asarray(traj.diagnostics["g_check"][i]), sup, smask))
             for i in k]  # fmt: skip
    svd_norm = np.array([np.linalg.svd(g, compute_uv=False)[0] for g in dense])
    np.testing.assert_allclose(svd_norm, 1 / (1 + beta + e[k - 1]), rtol=1e-9)
    np.testing.assert_allclose(traj.diagnostics["g_check_norm"][k], svd_norm, rtol=1e-9)


def test_local_mode_block_rows_have_inf_norm_below_bound():
    beta = 0.5
    _, traj, _ = run(linear_mimo(), norm="local", beta=beta)
    gc = traj.diagnostics["g_check"][2:]
    row_norms = np.abs(gc).sum(axis=(2, 4)).max(axis=-1)  # (T', N)
    # strictly below 1/(1+β) while the error is non-zero; = 1/(1+β+0) in the limit
    assert np.all(row_norms[:20] < 1 / (1 + beta))
    assert np.all(row_norms <= 1 / (1 + beta) + 1e-12)
    assert np.all(row_norms > 0)
    e = np.linalg.norm(traj.error.reshape(T + 1, -1), axis=1)
    assert e[-1] < 1e-6


def test_gain_solves_equation_45_when_m_equals_n():
    rng = np.random.default_rng(3)
    N, S, n = 4, 3, 2
    jac = JacobianBlocks(
        jnp.asarray(rng.normal(size=(N, n, n))),
        jnp.asarray(rng.normal(size=(N, S - 1, n, n))),
        jnp.asarray(rng.normal(size=(N, n, n)) + 2 * np.eye(n)),
    )
    g_check = jnp.asarray(rng.normal(size=(N, S, n, n)))
    b, cond, ill = gain(jac, g_check)
    lhs = jnp.einsum("inm,ismk->isnk", jac.fu, b)
    np.testing.assert_allclose(lhs, g_check - state_blocks(jac), atol=1e-6)
    assert np.all(np.isfinite(cond)) and not np.any(ill)


def test_gain_rank_deficient_is_regularised_and_flagged():
    N, S, n = 3, 2, 2
    fu = np.zeros((N, n, n))
    fu[1] = [[1.0, 1.0], [1.0, 1.0]]  # rank 1
    jac = JacobianBlocks(jnp.zeros((N, n, n)), jnp.zeros((N, S - 1, n, n)), jnp.asarray(fu))
    b, _cond, ill = gain(jac, jnp.ones((N, S, n, n)))
    assert np.all(np.isfinite(np.asarray(b)))
    assert np.all(np.asarray(ill))
    assert np.asarray(b)[0].max() == 0.0  # a zero F_u gives a zero gain, not NaN


def test_alpha_hat_matches_grid_search_on_nonlinear_model():
    deg = jnp.asarray(GRAPH.in_degrees, float)

    def local(y, phi, u):
        return 0.6 * jnp.tanh(2 * y) + 0.3 * jnp.sin(phi.sum(1) / deg[:, None]) + u + 0.4 * u**3

    plant = Plant.from_local(GRAPH, local, n=1, m=1, u_bounds=(-2, 2))
    rng = np.random.default_rng(5)
    idx, mask = jnp.asarray(GRAPH.neighbour_index), jnp.asarray(GRAPH.neighbour_mask)
    sup, smask = jnp.asarray(GRAPH.support_index), jnp.asarray(GRAPH.support_mask)
    nb = lambda Y: gather_neighbours(idx, mask, Y)  # noqa: E731
    y_star, y = (jnp.asarray(rng.uniform(-1, 1, (4, 1))) for _ in range(2))
    u_star, u = (jnp.asarray(rng.uniform(-1, 1, (4, 1))) for _ in range(2))
    x_star, x = Regressor(y_star, nb(y_star), u_star), Regressor(y, nb(y), u)
    err = y - y_star
    b = IDDOTTC(plant, dtype=jnp.float64).initial_gain()
    target = jnp.asarray(rng.uniform(-1, 1, (4, 1)))
    alpha, g_hat, resid = eqx.filter_jit(estimate_g_hat)(plant.local, x_star, x, err, b, target,
                                                         GRAPH)  # fmt: skip
    # brute force: the residual of row (i, 0) on a fine grid of α shared by all rows
    dense_err = np.asarray(err).ravel()

    @jax.jit
    @jax.vmap
    def residual_at(a):
        z = x_star.lerp(x, jnp.full((4,), a))
        jb = jacobian_blocks(plant.local, z.y, z.phi, z.u, mask)
        ge = block_to_dense(g_from_jacobians(jb, b), sup, smask) @ err.ravel()
        return jnp.abs(target.ravel() - ge)

    brute = residual_at(jnp.linspace(1e-4, 1 - 1e-4, 4001))
    best = np.asarray(brute).min(axis=0)  # (N,)
    assert np.all(np.asarray(resid).ravel() <= best + 1e-6)
    # and Ĝ(α̂) E reproduces the residual the search reported
    ge_hat = np.asarray(block_to_dense(g_hat, sup, smask)) @ dense_err
    np.testing.assert_allclose(
        np.abs(np.asarray(target).ravel() - ge_hat), np.asarray(resid).ravel(), atol=1e-9
    )
    assert np.all((np.asarray(alpha) > 0) & (np.asarray(alpha) < 1))


def estimate_g_hat(fn, x_star, x, error, gain_, target_error, graph, grid=16, refine=6):
    """(39), (40), (49) then (41), (50) with the stage functions the step calls:
    ``(α̂, Ĝ blocks, the residual at α̂)`` for regressors x̂*, x, error E, gain B and
    the target ``Y(k+1) − Y*(k+1)``."""
    top = Topology.of(graph, target_error.dtype)
    d = g_hat_tangent(error, gain_, top)
    nodes = chebyshev_nodes(grid, target_error.dtype)
    h, _ = residuals_at_nodes(fn, x_star, x, d, nodes)
    alpha = search_alpha(target_error[None] - h, nodes, refine)
    g_hat, residual, _ = rows_at_alpha(fn, x_star, x, d, gain_, target_error, alpha, top.mask)
    return alpha, g_hat, residual


def test_true_mean_value_alpha_is_one_half_for_a_quadratic():
    def local(y, phi, u):
        return 0.3 * y**2 + 0.1 * phi.sum(1) ** 2 + u**2 + u

    plant = Plant.from_local(GRAPH, local, n=1, m=1, u_bounds=(-1, 1))
    idx, mask = jnp.asarray(GRAPH.neighbour_index), jnp.asarray(GRAPH.neighbour_mask)
    rng = np.random.default_rng(2)
    ys = [jnp.asarray(rng.uniform(-1, 1, (4, 1))) for _ in range(4)]
    x_star = Regressor(ys[0], gather_neighbours(idx, mask, ys[0]), ys[1])
    x = Regressor(ys[2], gather_neighbours(idx, mask, ys[2]), ys[3])
    alpha, resid = eqx.filter_jit(true_mean_value_alpha)(plant.local, x_star, x)
    np.testing.assert_allclose(alpha, 0.5, atol=1e-5)
    assert float(jnp.max(resid)) < 1e-5


def test_monitor_exact_linear_model_meets_theorem_2():
    plant = linear_siso()
    _, traj, _ = run(plant, eps=1e-14)  # no freezing: B(k) always achieves Ǧ(k)
    rep = theorem2_monitor(plant, traj, beta=0.5)
    assert rep.fraction == 1.0
    np.testing.assert_allclose(rep.delta_c[: T - 1], 0.0, atol=1e-9)
    np.testing.assert_allclose(rep.delta_p[2 : T - 1], 0.0, atol=1e-9)
    assert rep.threshold == pytest.approx(0.5 / 3)


def test_tolerance_check_freezes_gain():
    """III-D: once ‖e_i(k−1)‖ < ε_i the gain B_i stays; Ĝ then departs from Ǧ."""
    plant = linear_siso()
    _, traj, _ = run(plant, eps=1e-3)
    frozen = traj.diagnostics["frozen"]
    gains = traj.diagnostics["gain"]
    e = np.linalg.norm(traj.error, axis=2)  # (T+1, N)
    ks, agents = np.nonzero(frozen)
    assert ks.size > 0
    for k, i in zip(ks, agents, strict=True):
        assert e[k - 1, i] < 1e-3
        np.testing.assert_array_equal(gains[k, i], gains[k - 1, i])
    rep = theorem2_monitor(plant, traj, beta=0.5)
    assert np.nanmax(rep.delta_p) > 0


def test_monitor_biased_model_reports_delta_c():
    plant = linear_siso()

    deg = jnp.asarray(GRAPH.in_degrees, float)

    def wrong(y, phi, u):  # 30 % error in the input gain
        return A[:, None] * y + B[:, None] * phi.sum(1) / deg[:, None] + 1.3 * G[:, None] * u

    model = Plant.from_local(GRAPH, wrong, n=1, m=1, u_bounds=(-5, 5))
    ctrl = IDDOTTC(model, dtype=jnp.float64)
    traj = simulate(plant, ctrl, sine_reference(), T, y0=Y0)
    rep = theorem2_monitor(plant, traj, beta=0.5)
    assert np.nanmax(rep.delta_c) > 0.05
    assert 0.0 <= rep.fraction <= 1.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"beta": 0.0}, "beta must be"),
        ({"beta": -1.0}, "beta must be"),
        ({"c": 1.0}, "0 < |c_j| < 1"),
        ({"c": 0.0}, "0 < |c_j| < 1"),
        ({"eps": 0.0}, "eps must be"),
        ({"feedback": "psychic"}, "feedback must be one of"),
        ({"norm": "frobenius"}, "norm must be one of"),
        ({"alpha_grid": 1}, "alpha_grid must be"),
        ({"rcond": 2.0}, r"rcond must be a real number in \(0, 1\)"),
    ],
)
def test_bad_hyper_parameters(kwargs, match):
    with pytest.raises(ParameterError, match=match.replace("|", r"\|")):
        IDDOTTC(linear_siso(), **kwargs)


def test_unknown_keyword_is_rejected():
    with pytest.raises(TypeError, match="unexpected keyword"):
        IDDOTTC(linear_siso(), gamma=1.0)  # type: ignore[call-arg]


def test_float32_default_runs_and_stays_float32():
    plant = linear_siso()
    ctrl = IDDOTTC(plant)
    assert ctrl.dtype == jnp.float32
    traj = simulate(plant, ctrl, sine_reference(), 30, y0=Y0)
    assert traj.ok
    assert traj.diagnostics["gain"].dtype == np.float32
    assert np.linalg.norm(traj.error[-1]) < 1e-3


@pytest.mark.parametrize("norm", ["global", "local"])
def test_chunk_size_does_not_change_results(norm):
    from iddc import benchmarks
    from iddc.model import Model

    # N = 13: chunk_size 5 gives 3 balanced chunks of 5 (the last overlapping the second
    # by 2 agents), 13 one chunk
    plant = benchmarks.make("scalable_ring", n_agents=13)
    ref = benchmarks.default_reference("scalable_ring", 8, n_agents=13)
    with jax.enable_x64(True):
        model = Model.untrained(
            plant.graph, 2, 2, u_bounds=(plant.u_lower, plant.u_upper), hidden=(8,), seed=0,
            dtype=jnp.float64,
        )  # fmt: skip
        runs = [
            simulate(plant, IDDOTTC(model, chunk_size=c, norm=norm, dtype=jnp.float64), ref, 8)
            for c in (None, 5, 13, 64)
        ]
    # Equal to rounding, amplified by 8 closed-loop steps of an untrained model: a chunk
    # changes XLA's product shapes, hence the order of sums (the bar is 1e-5).
    for other in runs[1:]:
        np.testing.assert_allclose(other.U, runs[0].U, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(  # gains reach ~150 here (untrained model)
            other.diagnostics["gain"], runs[0].diagnostics["gain"], rtol=1e-6, atol=1e-6
        )


@functools.cache
def _sine_plant() -> Plant:
    def local(y, phi, u):
        return 0.3 * y + 0.5 * jnp.sin(5.0 * y) + 0.1 * phi.sum(1) + u

    return Plant.from_local(Graph.ring(3), local, n=1, m=1, u_bounds=(-3, 3))


def _two_root_case(alpha_grid: int, t: float):
    """A step (k = 2) of IDDOTTC on an exact sine model where the mean-value residual
    of (49) of agent 0 has several roots in (0, 1): along the line from x̂*(1) to x(1)
    the derivative 0.3 + 2.5 cos(5 y) swings through ±2.8."""
    from iddc import IDDOTTC
    from iddc.control import Observation

    plant = _sine_plant()
    ctrl = IDDOTTC(plant, c=-0.3, dtype=jnp.float64, feedback="measured", alpha_grid=alpha_grid)
    ref = jnp.zeros((6, 3, 1), jnp.float64)
    st = _jit_init(ctrl, ref, jnp.zeros((3, 1), jnp.float64))
    y_prev = jnp.asarray([[1.2], [0.0], [0.0]])
    st = st._replace(
        k=jnp.asarray(2, jnp.int32), y_prev=y_prev, e_prev=y_prev - ref[1],
        u_prev=jnp.asarray([[0.1], [0.0], [0.0]]), u_star_prev=st.u_star[1],
        g_prev=jnp.full_like(st.g_prev, 0.2), g_prev2=jnp.full_like(st.g_prev, 0.1),
    )  # fmt: skip
    y = jnp.asarray([[t], [0.0], [0.0]])
    obs = Observation(jnp.asarray(2, jnp.int32), y, jnp.ones(3, bool))
    u, new = _jit_step(ctrl, st, obs)
    return plant, st, np.asarray(u), float(new.diagnostics.alpha[0, 0])


# The step and init as users' loops run them (compiled; once per alpha_grid, shared by
# both values of t), instead of op by op.
_jit_step = eqx.filter_jit(lambda ctrl, state, obs: ctrl.step(state, obs))
_jit_init = eqx.filter_jit(lambda ctrl, ref, y0: ctrl.init(ref, y0))


@pytest.mark.parametrize("t", [0.5, -1.5])
def test_several_mean_value_roots_give_the_root_nearest_half_whatever_the_grid(t):
    """(49) with several roots: the one nearest ½, for alpha_grid 12, 16 and 24 alike
    (the old rule, the sign-change cell with ends nearest zero, picked 0.81 with 12
    nodes and 0.23 with 16 for t = 0.5)."""
    from scipy.optimize import brentq

    runs = [_two_root_case(grid, t) for grid in (12, 16, 24)]
    plant, st, _, _ = runs[0]
    g = plant.graph
    index, mask = jnp.asarray(g.neighbour_index), jnp.asarray(g.neighbour_mask)
    nb = lambda Y: gather_neighbours(index, mask, Y)  # noqa: E731
    x = Regressor(st.y_prev, nb(st.y_prev), st.u_prev)
    x_star = Regressor(st.reference[1], nb(st.reference[1]), st.u_star_prev)
    d = g_hat_tangent(st.e_prev, st.b_prev, Topology.of(g, jnp.float64))

    def r(a: float) -> float:
        h, _ = residuals_at_nodes(plant.local, x_star, x, d, np.asarray([a]))
        return t - float(h[0, 0, 0])

    dense = np.linspace(1e-6, 1 - 1e-6, 2001)
    vals = t - np.asarray(residuals_at_nodes(plant.local, x_star, x, d, dense)[0][:, 0, 0])
    cells = np.flatnonzero(vals[:-1] * vals[1:] < 0)
    assert cells.size >= 2  # really several roots
    roots = np.array([brentq(r, dense[q], dense[q + 1], xtol=1e-14) for q in cells])
    nearest = roots[np.argmin(np.abs(roots - 0.5))]
    alphas = [a for *_, a in runs]
    np.testing.assert_allclose(alphas, nearest, atol=1e-6)
    for _, _, u, _ in runs[1:]:
        np.testing.assert_allclose(u, runs[0][2], atol=1e-6)


def test_both_root_solvers_take_the_root_nearest_half():
    """Quadratics (α − a)(α − b) with two roots in (0, 1), and a positive one: the
    interpolating search (12 and 24 nodes) and the monitor's bounded search return
    the root nearest ½, and the minimum where there is no root."""
    from iddc.control._solvers import (
        bounded_root_or_min,
        chebyshev_nodes,
        interpolated_root_or_min,
    )

    pairs = np.array([[0.2, 0.7], [0.1, 0.45], [0.55, 0.95], [0.3, 0.62]])
    expect = np.array([0.7, 0.45, 0.55, 0.62])

    def signed(al):  # (5,) -> (5,): four two-root quadratics and (α − 0.3)² + 0.01
        two = (al[:4] - pairs[:, 0]) * (al[:4] - pairs[:, 1])
        return jnp.concatenate([two, ((al[4] - 0.3) ** 2 + 0.01)[None]])

    for count in (12, 24):
        nodes = chebyshev_nodes(count, jnp.float64)
        values = jax.vmap(lambda a: signed(jnp.full((5,), a)))(jnp.asarray(nodes))
        alpha, val = jax.jit(functools.partial(interpolated_root_or_min, nodes=nodes))(values)
        np.testing.assert_allclose(np.asarray(alpha), [*expect, 0.3], atol=1e-9)
        assert float(val[4]) == pytest.approx(0.01, rel=1e-9)
    alpha, val = jax.jit(lambda: bounded_root_or_min(signed, (5,), jnp.float64))()
    np.testing.assert_allclose(np.asarray(alpha[:4]), expect, atol=1e-9)
    assert float(alpha[4]) == pytest.approx(0.3, abs=1e-4) and float(val[4]) < 0.01 + 1e-8


def test_a_model_swapped_in_with_tree_at_is_used_throughout():
    """The step derives the learned model's fast path (its transposed kernels and its
    origin term z(v(0))) from the model it holds, so a controller whose model is
    swapped with ``eqx.tree_at`` steps exactly like one built on the new model (and
    not like the old one)."""
    import equinox as eqx

    from iddc import Model
    from iddc.control import Observation

    graph = Graph.circulant(6, [1, 2])
    old, new = (Model.untrained(graph, 2, 2, u_bounds=(-1.0, 1.0), hidden=(8, 8), seed=s,
                                dtype=jnp.float64) for s in (0, 1))  # fmt: skip
    swapped = eqx.tree_at(lambda c: c.model, IDDOTTC(old, dtype=jnp.float64), new)
    fresh, stale = IDDOTTC(new, dtype=jnp.float64), IDDOTTC(old, dtype=jnp.float64)
    rng = np.random.default_rng(0)
    ref = jnp.asarray(rng.uniform(-0.5, 0.5, (8, 6, 2)))
    step = eqx.filter_jit(lambda c, s, o: c.step(s, o))
    state = fresh.init(ref, jnp.asarray(rng.uniform(-0.5, 0.5, (6, 2))))
    for k in range(4):
        obs = Observation(jnp.asarray(k, jnp.int32), jnp.asarray(rng.uniform(-0.5, 0.5, (6, 2))),
                          jnp.ones(6, bool))  # fmt: skip
        (u_s, s_s), (u_f, s_f) = step(swapped, state, obs), step(fresh, state, obs)
        np.testing.assert_array_equal(u_s, u_f)
        for a, b in zip(jax.tree_util.tree_leaves(s_s), jax.tree_util.tree_leaves(s_f),
                        strict=True):  # fmt: skip
            np.testing.assert_array_equal(a, b)
        if k >= 1:  # the old model's step differs: the swap really changed the model
            assert np.max(np.abs(np.asarray(step(stale, state, obs)[0]) - u_f)) > 1e-6
        state = s_f
