"""Controllers on agents of order (n_y, n_u) (lags): the known-regressor reading.

The plant is an :class:`iddc.Plant` of lags (2, 2) on a ring of three agents,

    y_i(k+1) = 0.6 y_i(k) − 0.25 y_i(k−1) + 0.1 Σφ_i(k) + 0.05 Σφ_i(k−1)
               + u_i(k) + 0.4 u_i(k−1) + a (sin y_i(k) + 0.05 u_i(k)²),

with a mild nonlinearity a = 0.1 (a = 0: linear, for hand-worked values); its
unbound ``local`` refuses to run, so a controller that forgets to bind it fails.
Checked: the batched IDDOTTC step against the per-agent reference
(:class:`iddc.testing.NaiveIDDOTTC`, extended independently) to 1e-9; every
model-based controller closes the loop with the exact lag model and tracks better
than with a first-order (wrong-order) model of the same plant; the MPC's lagged
horizon prediction against a hand rollout; hand-worked inputs of the one-step
inverse and Û* (32'); a lag model whose past terms vanish gives the first-order
controller's numbers, and a first-order controller carries nothing.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import iddc
from iddc import IDDOTTC, Graph, Plant, _local
from iddc._errors import ModelError, ParameterError
from iddc.control import Observation
from iddc.control._history import History, bound_map, history_init, history_push
from iddc.control._horizon import HorizonProblem
from iddc.control._lag_horizon import LagPlan, linearise_lagged, rollout_lagged
from iddc.control.baselines import MPC, PID, FeedForward, OneStepInverse, Oracle
from iddc.testing import NaiveIDDOTTC

pytestmark = pytest.mark.float64

RING = Graph.ring(3)
#: in-degrees 1, 2, 1, 2: padded neighbour slots (d_max = 2)
PADDED = Graph.from_edges(4, [(0, 3), (1, 0), (1, 2), (2, 1), (3, 2), (3, 0)])
COEF = (0.6, -0.25, 0.1, 0.05, 1.0, 0.4)


@functools.cache
def _lag_step(graph):
    """The plant's step in the window form, Yw (2, N, 1), Uw (2, N, 1), newest first
    (one function per graph, so that plants of one graph share compiled code)."""
    index, mask = np.asarray(graph.neighbour_index), np.asarray(graph.neighbour_mask)

    def neighbours(Y):
        return jnp.where(mask[..., None], Y[index], 0.0).sum(axis=1)

    def step(Yw, Uw, params):
        a1, a2, c0, c1, b0, b1, nl = (params[i] for i in range(7))
        y, y1, u, u1 = Yw[0], Yw[1], Uw[0], Uw[1]
        return (
            a1 * y + a2 * y1 + c0 * neighbours(y) + c1 * neighbours(y1) + b0 * u + b1 * u1
            + nl * (jnp.sin(y) + 0.05 * u**2)
        )  # fmt: skip

    return step


def lag_plant(graph=RING, nl=0.1, coef=COEF, bound=2.0):
    """The plant above as an :class:`iddc.Plant` of lags (2, 2)."""
    return Plant(
        graph, 1, 1, _lag_step(graph), lags=(2, 2), u_bounds=(-bound, bound),
        params=jnp.asarray([*coef, nl], jnp.float64),
    )  # fmt: skip


def _first_order_fn(y, phi, u, params):
    a, c, b, e, f = (params[i] for i in range(5))
    return a * y + c * phi.sum(axis=(1, 2))[:, None] + b * u + e * jnp.sin(y) + f * u**2


@eqx.filter_jit
def closed_loop_step(plant, ctrl, state, y, past, k):
    """One controller step and one step of the lag plant, in one program."""
    g = plant.graph
    u, state = ctrl.step(state, Observation(k, y, jnp.ones(g.n_agents, bool)))
    phi = _local.gather_neighbours(jnp.asarray(g.neighbour_index), jnp.asarray(g.neighbour_mask), y)
    y_next = plant.at(plant.context_of(*past)).local(y, phi, u)
    past = History(_local.shift_past(past.y_past, y), _local.shift_past(past.u_past, u))
    return u, state, y_next, past


def simulate(plant, ctrl, ref, y0=None, *, record=False):
    """The lag plant in closed loop (before the start Y(−j) = y(0), U(−j) = 0).
    Returns the outputs Y(0 … T) and, with ``record``, the inputs U(0 … T−1) and the
    controller states before each step and after the last (T + 1 of them: the step
    from ``states[k]`` at y(k) gave U(k) and ``states[k + 1]``)."""
    n_agents = plant.graph.n_agents
    y = jnp.zeros((n_agents, 1)) if y0 is None else y0
    past = History(y[None], jnp.zeros((1, n_agents, 1)))
    state = ctrl.init(ref, y)
    ys, us, states = [y], [], []
    for k in range(ref.shape[0] - 2):
        states.append(state)
        u, state, y, past = closed_loop_step(plant, ctrl, state, y, past, jnp.asarray(k))
        us.append(u)
        ys.append(y)
    states.append(state)
    out = np.asarray(jnp.stack(ys))
    return (out, np.asarray(jnp.stack(us)), states) if record else out


def first_order_model(plant, seed=0, steps=400):
    """A first-order model of the lag plant: least squares on random excitation
    (features y, Σφ, u, sin y, u² of the same step)."""
    rng = np.random.default_rng(seed)
    U = rng.uniform(-1.0, 1.0, (steps, plant.graph.n_agents, 1))
    Y = np.asarray(plant.rollout(jnp.asarray(U)))  # Y(0 … steps)
    index, mask = np.asarray(plant.graph.neighbour_index), np.asarray(plant.graph.neighbour_mask)
    y = Y[:-1, :, 0]
    nbrs = np.where(mask[None], y[:, index], 0.0).sum(axis=2)
    feats = np.stack([y, nbrs, U[..., 0], np.sin(y), U[..., 0] ** 2], axis=-1).reshape(-1, 5)
    params, *_ = np.linalg.lstsq(feats, Y[1:, :, 0].reshape(-1), rcond=None)
    return Plant.from_local(plant.graph, _first_order_fn, n=1, m=1, u_bounds=(-2.0, 2.0),
                            params=jnp.asarray(params))  # fmt: skip


def constant_reference(value, steps, n_agents=3):
    return jnp.full((steps + 2, n_agents, 1), value)


# ------------------------------------------------------------- IDDOTTC vs the naive step
@pytest.mark.parametrize(("feedback", "norm"), [("predicted", "global"), ("measured", "local")])
def test_iddottc_step_matches_naive_reference_on_a_lag_plant(feedback, norm):
    """From closed-loop states of the exact lag model on a graph with padding slots,
    the batched step and the per-agent reference give the same U(k), B(k), Ǧ(k),
    Ĝ(k−1), Ŷ(k) and past windows, to 1e-9, at every step (k = 0 … 5)."""
    plant = lag_plant(PADDED)
    ctrl = IDDOTTC(plant, beta=0.5, c=-0.3, feedback=feedback, norm=norm, alpha_grid=24,
                   alpha_refine=10, dtype=jnp.float64)  # fmt: skip
    ref = jnp.asarray(0.4 + 0.2 * np.sin(0.3 * np.arange(8)))[:, None, None] * jnp.ones((1, 4, 1))
    y0 = jnp.asarray([[0.1], [-0.2], [0.3], [0.0]])
    # the batched step's U(k) and new state are those of the compiled closed loop (the
    # step from states[k] at y(k)): no second program for the step alone
    ys, us, states = simulate(plant, ctrl, ref, y0, record=True)
    naive = NaiveIDDOTTC(ctrl)
    smask = np.asarray(PADDED.support_mask)[..., None, None]
    for k, state in enumerate(states[:-1]):
        obs = Observation(jnp.asarray(k), jnp.asarray(ys[k]), jnp.ones(4, bool))
        u_b, s_b = us[k], states[k + 1]
        u_n, s_n = naive.step(state, obs)
        diffs = [np.max(np.abs(np.asarray(u_b) - u_n))]
        for name in ("b_prev", "g_check", "g_prev"):
            a, b = np.asarray(getattr(s_b, name)), np.asarray(getattr(s_n, name))
            diffs.append(np.max(np.abs(np.where(smask, a - b, 0.0))))
        diffs.append(np.max(np.abs(np.asarray(s_b.diagnostics.y_hat) - s_n.diagnostics.y_hat)))
        diffs += [
            np.max(np.abs(np.asarray(a) - b)) for a, b in zip(s_b.past, s_n.past, strict=True)
        ]
        assert max(diffs) < 1e-9, (k, diffs)


# ------------------------------------------------ closed loops: exact lag vs first order
T = 30
#: (RMSE over k = 1 … T, largest |e| over the last 10 steps) that the exact lag model
#: must reach; measured (float64, y* = 0.5 from y(0) = 0), exact lag model against
#: the first-order model: iddottc 0.294 / 0.043 against 0.368 / 0.157; plus 0.257 /
#: 5.9e-5 against 0.462 / 0.263; one_step 3e-16 / 1e-15 against 0.075 / 0.061;
#: feedforward 0.074 / 4e-8 against 0.248 / 0.234; mpc 4.5e-3 / 7e-14 against
#: 0.077 / 0.012; mpc rti 4.4e-3 / 7e-14 against 0.077 / 0.012
CLOSED_LOOP = {
    "iddottc": (lambda m: IDDOTTC(m, dtype=jnp.float64), 0.32, 0.06),
    "plus": (lambda m: IDDOTTC.plus(m, dtype=jnp.float64), 0.28, 1e-4),
    "one_step": (OneStepInverse, 1e-12, 1e-12),
    "feedforward": (FeedForward, 0.08, 1e-6),
    "mpc": (lambda m: MPC(m, horizon=5), 1e-2, 1e-9),
    "mpc_rti": (lambda m: MPC(m, horizon=5, solver="rti"), 1e-2, 1e-9),
}


def tracking(plant, ctrl, ref):
    e = simulate(plant, ctrl, ref)[1:] - np.asarray(ref[1 : T + 1])
    return float(np.sqrt(np.mean(e**2))), float(np.abs(e[-10:]).max())


@pytest.fixture(scope="module")
def plants():
    plant = lag_plant()
    return plant, first_order_model(plant)


@pytest.mark.parametrize("kind", sorted(CLOSED_LOOP))
def test_exact_lag_model_tracks_better_than_a_first_order_model(kind, plants):
    """Each model-based controller, given the exact lag model, tracks a constant
    reference to its threshold, and better than given the least-squares first-order
    model of the same plant (the wrong order)."""
    plant, first_order = plants
    make, rmse_max, final_max = CLOSED_LOOP[kind]
    ref = constant_reference(0.5, T)
    rmse_lag, final_lag = tracking(plant, make(plant), ref)
    rmse_first, final_first = tracking(plant, make(first_order), ref)
    assert rmse_lag < rmse_max and final_lag < final_max, (rmse_lag, final_lag)
    assert rmse_lag < rmse_first and final_lag < final_first, (
        (rmse_lag, final_lag),
        (rmse_first, final_first),
    )


def test_oracle_and_pid_on_a_lag_plant():
    """The Oracle (the plant bound at each step's past) tracks exactly from step 1;
    the model-free PID runs on the lag plant and settles."""
    plant = lag_plant()
    ref = constant_reference(0.5, T)
    rmse, final = tracking(plant, Oracle(plant), ref)
    assert rmse < 1e-12 and final < 1e-12
    ys = simulate(plant, PID(plant), ref)
    assert np.all(np.isfinite(ys)) and np.abs(ys[-10:] - 0.5).max() < 5e-3


def test_one_step_inverse_hand_worked_on_a_linear_lag_plant():
    """y* = 0.5, y(0) = 0 (so Y(−1) = 0, U(−1) = 0), linear plant: the inverse of
    0.5 = 0.6 y(k) − 0.25 y(k−1) + 0.1 φ(k) + 0.05 φ(k−1) + u + 0.4 u(k−1) gives
    u(0) = 0.5, u(1) = 0.5 − 0.3 − 0.05 − 0.2 = −0.05,
    u(2) = 0.5 − (0.3 − 0.125 + 0.05 + 0.025 − 0.02) = 0.27, and y(k) = 0.5 from k = 1."""
    plant = lag_plant(nl=0.0)  # the closed-loop tests' horizon T: their compiled programs
    ys, us, _ = simulate(plant, OneStepInverse(plant), constant_reference(0.5, T), record=True)
    np.testing.assert_allclose(us[:3, :, 0], np.repeat([[0.5], [-0.05], [0.27]], 3, 1), atol=1e-12)
    np.testing.assert_allclose(ys[1:], 0.5, atol=1e-12)


def test_reference_input_is_quasi_steady_for_lags():
    """Û* (32') with the reference's own past and every past input equal to u: for a
    constant y* = 0.5 on the linear plant, 0.5 = (0.6 − 0.25 + 0.1 + 0.05) 0.5 + 1.4 u,
    u = 0.25 / 1.4, at every step (and the model's residual there is zero)."""
    plant = lag_plant(nl=0.0)
    ref = constant_reference(0.5, T)  # the closed-loop tests' horizon: their programs
    state = FeedForward(plant).init(ref, jnp.zeros((3, 1)))
    np.testing.assert_allclose(state.reference_input, 0.25 / 1.4, atol=1e-12)
    assert float(jnp.max(state.cost)) < 1e-20
    ctrl = IDDOTTC(plant, dtype=jnp.float64)
    np.testing.assert_allclose(ctrl.init(ref, jnp.zeros((3, 1))).u_star, 0.25 / 1.4, atol=1e-12)


# ------------------------------------------------------------- the MPC's lagged horizon
def test_mpc_lagged_horizon_prediction_against_a_hand_rollout():
    """ŷ(k+1 … k+H) of :func:`rollout_lagged` equals a plain per-agent, per-stage
    rollout of the plant's equation: own past = measured, then ŷ(k), ŷ(k+1), ...;
    neighbours' past = measured, then the rows assumed for them; past input =
    applied, then the plan. Its sensitivities equal central finite differences."""
    plant = lag_plant(PADDED)
    rng = np.random.default_rng(3)
    H, N, d_max = 4, 4, PADDED.max_degree
    y_meas, y_before = rng.normal(size=(N, 1)), rng.normal(size=(N, 1))
    u_before = rng.normal(size=(N, 1))
    y0, bias = rng.normal(size=(N, 1)), 0.1 * rng.normal(size=(N, 1))
    assumed = np.concatenate([y_meas[None], rng.normal(size=(H - 1, N, 1))])
    U = rng.uniform(-1.0, 1.0, (H, N, 1))
    index, mask = np.asarray(PADDED.neighbour_index), np.asarray(PADDED.neighbour_mask)
    phi = np.where(mask[None, :, :, None], assumed[:, index], 0.0)  # (H, N, d, 1)
    p = HorizonProblem(
        y0=jnp.asarray(y0), phi=jnp.asarray(phi), target=jnp.zeros((H, N, 1)),
        bias=jnp.asarray(bias), u_prev=jnp.asarray(u_before), lo=-jnp.ones((N, 1)),
        hi=jnp.ones((N, 1)), q=jnp.ones(1), r_du=jnp.zeros(1), r_u=jnp.zeros(1),
        terminal=jnp.ones(()),
    )  # fmt: skip
    plan = LagPlan(History(jnp.asarray(y_before[None]), jnp.asarray(u_before[None])),
                   jnp.asarray(assumed), jnp.asarray(7))  # fmt: skip
    rollout = eqx.filter_jit(rollout_lagged)  # one program for the 1 + 2 H rollouts
    Y = np.asarray(rollout(plant, p, plan, jnp.asarray(U)))

    a1, a2, c0, c1, b0, b1 = COEF
    nl = 0.1
    hand = np.zeros((H, N))
    for i in range(N):
        nbrs = index[i][mask[i]]
        y_own, y_own_past, u_past = y0[i, 0], y_before[i, 0], u_before[i, 0]
        nb_past = y_before[nbrs, 0].sum()
        for j in range(H):
            nb_now = assumed[j, nbrs, 0].sum()
            u = U[j, i, 0]
            linear = a1 * y_own + a2 * y_own_past + c0 * nb_now + c1 * nb_past + b0 * u
            hand[j, i] = linear + b1 * u_past + nl * (np.sin(y_own) + 0.05 * u**2) + bias[i, 0]
            y_own_past, y_own, u_past, nb_past = y_own, hand[j, i], u, nb_now
    np.testing.assert_allclose(Y[..., 0], hand, atol=1e-13)
    assert d_max == 2

    _, S = eqx.filter_jit(linearise_lagged)(plant, p, plan, jnp.asarray(U))
    h = 1e-6
    for col in range(H):
        dU = np.zeros_like(U)
        dU[col] = h
        up, down = (rollout(plant, p, plan, jnp.asarray(U + s * dU)) for s in (1, -1))
        fd = (np.asarray(up) - np.asarray(down)) / (2 * h)
        np.testing.assert_allclose(np.asarray(S)[..., 0, col], fd[..., 0], atol=1e-8)


# ------------------------------------------------------------------- first order unchanged
def test_a_lag_model_whose_past_terms_vanish_gives_the_first_order_numbers():
    """Lags (2, 2) with zero coefficients on y(k−1), φ(k−1), u(k−1) is the first-order
    plant: every controller's inputs agree with those of the first-order map (which
    takes the unchanged path) to rounding."""
    coef = (0.6, 0.0, 0.1, 0.0, 1.0, 0.0)
    lagged = lag_plant(nl=0.1, coef=coef)
    params = jnp.asarray([0.6, 0.1, 1.0 + 0.0, 0.1, 0.005])
    first = Plant.from_local(RING, _first_order_fn, n=1, m=1, u_bounds=(-2.0, 2.0),
                             params=params)  # fmt: skip
    ref = constant_reference(0.5, T)  # the closed-loop tests' programs
    for kind in ("iddottc", "one_step", "feedforward", "mpc"):
        make = CLOSED_LOOP[kind][0]
        _, us_lag, _ = simulate(lagged, make(lagged), ref, record=True)
        _, us_first, states = simulate(lagged, make(first), ref, record=True)
        np.testing.assert_allclose(us_lag, us_first, atol=1e-10, rtol=0)
        assert getattr(states[-1], "past", None) is None  # a first-order map carries nothing


def test_first_order_maps_are_not_bound():
    """bound_map of a first-order map without history is the map itself; its
    windows are None and stay None."""
    first = Plant.from_local(RING, lambda y, phi, u: 0.5 * y + u, n=1, m=1, u_bounds=(-1, 1))
    assert history_init(first, jnp.zeros((3, 1))) is None
    assert history_push(None, jnp.zeros((3, 1)), jnp.zeros((3, 1))) is None
    assert bound_map(first, None, 3) is first
    hist = history_init(lag_plant(), jnp.ones((3, 1)))
    assert hist.y_past.shape == (1, 3, 1) and float(hist.y_past.min()) == 1.0
    assert hist.u_past.shape == (1, 3, 1) and float(jnp.abs(hist.u_past).max()) == 0.0


class BadLags:
    """A model-like object whose ``lags`` is not (n_y, n_u)."""

    graph, n, m, lags = RING, 1, 1, (0, 2)
    u_lower, u_upper = -np.ones((3, 1)), np.ones((3, 1))

    def local(self, y, phi, u):
        return y + u


def test_lag_errors_are_clear():
    """A bad ``lags`` on the model is a ModelError naming the value; online adaptation
    of a lag map that is not a learned model is refused as for a first-order one."""
    with pytest.raises(ModelError, match=r"lags must be \(n_y, n_u\).*\(0, 2\)"):
        OneStepInverse(BadLags()).init(constant_reference(0.5, 3), jnp.zeros((3, 1)))
    with pytest.raises(ParameterError, match=r"adaptation='rls' needs an iddc.model.Model"):
        IDDOTTC(lag_plant(), adaptation="rls")


@functools.cache
def _time_varying_step():
    index = np.asarray(RING.neighbour_index)[:, 0]

    def step(Y, U, k):
        return 0.5 * Y + 0.1 * Y[index] + U + 0.05 * k

    return step


def test_oracle_binds_a_time_varying_plant_at_each_step():
    """The Oracle inverts the plant of step k (``plant.at(h, k=k)``): with the
    time-varying term known it tracks exactly; y(k+1) = 0.5 y + 0.1 φ + u + 0.05 k."""
    plant = Plant(RING, 1, 1, _time_varying_step(), time_varying=True, u_bounds=(-2.0, 2.0))
    ctrl = Oracle(plant)
    ref = constant_reference(0.5, 6)
    state = ctrl.init(ref, jnp.zeros((3, 1)))
    step = eqx.filter_jit(ctrl.step)
    y = jnp.zeros((3, 1))
    for k in range(6):
        u, state = step(state, Observation(jnp.asarray(k), y, jnp.ones(3, bool)))
        # hand-worked: u(k) = 0.5 − 0.5 y − 0.1 y_nbr − 0.05 k
        np.testing.assert_allclose(u, 0.5 - 0.6 * y - 0.05 * k, atol=1e-12)
        y = 0.5 * y + 0.1 * y + u + 0.05 * k
        np.testing.assert_allclose(y, 0.5, atol=1e-12)


# ------------------------------------------------------------------ a learned lag model
@pytest.fixture(scope="module")
def lag_model():
    """A (2, 2) network fitted to the lag plant, and the plant."""
    plant = lag_plant()
    data = iddc.excite(plant, 300, seed=0)
    return plant, iddc.fit(data, lags=(2, 2), hidden=(16,), epochs=5, quiet=True,
                           dtype=jnp.float64)  # fmt: skip


def learned_iddottc(model, chunk_size):
    """IDDOTTC on the learned model, the options of the naive comparison (24 grid
    points, 10 refinements; the same options, the same compiled loop)."""
    return IDDOTTC(model, alpha_grid=24, alpha_refine=10, chunk_size=chunk_size,
                   dtype=jnp.float64)  # fmt: skip


def test_iddottc_with_a_learned_lag_model_matches_naive_reference(lag_model):
    """The learned (2, 2) model, bound by ``Model.at``, through the batched step and
    the per-agent reference (which binds it agent by agent): the same U(k), B(k),
    Ǧ(k), Ĝ(k−1), Ŷ(k) along a closed loop, to 1e-8."""
    plant, model = lag_model
    ctrl = learned_iddottc(model, chunk_size=None)  # the chunk test's loop: one program
    ref = constant_reference(0.5, 6)
    # the batched step's U(k) and new state: those of the compiled closed loop
    ys, us, states = simulate(plant, ctrl, ref, record=True)
    naive = NaiveIDDOTTC(ctrl)
    smask = np.asarray(RING.support_mask)[..., None, None]
    for k, state in enumerate(states[:-1]):
        obs = Observation(jnp.asarray(k), jnp.asarray(ys[k]), jnp.ones(3, bool))
        (u_b, s_b), (u_n, s_n) = (us[k], states[k + 1]), naive.step(state, obs)
        diffs = [np.max(np.abs(np.asarray(u_b) - u_n))]
        for name in ("b_prev", "g_check", "g_prev"):
            a, b = np.asarray(getattr(s_b, name)), np.asarray(getattr(s_n, name))
            diffs.append(np.max(np.abs(np.where(smask, a - b, 0.0))))
        diffs.append(np.max(np.abs(np.asarray(s_b.diagnostics.y_hat) - s_n.diagnostics.y_hat)))
        assert max(diffs) < 1e-8, (k, diffs)


def test_lag_model_in_simulate_with_online_adaptation(lag_model):
    """iddc.simulate drives IDDOTTC (with RLS adaptation on the model bound at
    h(k−1)), the one-step inverse and the MPC on the learned lag model against the
    lag plant: finite, inside D_u, and tracking a constant reference."""
    plant, model = lag_model
    ref = constant_reference(0.5, T)
    for ctrl, final_max in (
        (IDDOTTC.plus(model, adaptation="rls", dtype=jnp.float64), 0.05),
        (OneStepInverse(model, compensation="residual"), 0.05),
        (MPC(model, horizon=3), 0.05),
    ):
        traj = iddc.simulate(plant, ctrl, ref, T)
        Y, U = np.asarray(traj.Y), np.asarray(traj.U)
        assert np.all(np.isfinite(Y)) and np.all(np.abs(U) <= 2.0 + 1e-12)
        assert np.abs(Y[-5:] - 0.5).max() < final_max, (ctrl.name, np.abs(Y[-5:] - 0.5).max())


def test_lag_model_passes_in_chunks_of_agents_give_the_same_loop(lag_model):
    """The bound learned model goes through the step's passes in chunks of agents
    (its agent-wise form, h sliced with the agents): chunks of 2 of 3 agents and one
    batch give the same closed loop."""
    plant, model = lag_model
    ref = constant_reference(0.5, 6)
    one = simulate(plant, learned_iddottc(model, chunk_size=None), ref)
    chunked = simulate(plant, learned_iddottc(model, chunk_size=2), ref)
    np.testing.assert_allclose(chunked, one, atol=1e-12, rtol=0)


def test_time_varying_plant_feedforward_and_mpc_bind_each_step():
    """Û* (32) and the MPC's stages bind the time-varying plant at their own step:
    for y* = 0.5, û*(k) = 0.5 − 0.6 · 0.5 − 0.05 k = 0.2 − 0.05 k, and the MPC
    without input penalties tracks exactly from step 1."""
    plant = Plant(RING, 1, 1, _time_varying_step(), time_varying=True, u_bounds=(-2.0, 2.0))
    ref = constant_reference(0.5, 8)
    state = FeedForward(plant).init(ref, jnp.zeros((3, 1)))
    hand = 0.2 - 0.05 * np.arange(9)
    np.testing.assert_allclose(state.reference_input[:, :, 0], np.repeat(hand[:, None], 3, 1),
                               atol=1e-10)  # fmt: skip
    traj = iddc.simulate(plant, MPC(plant, horizon=3, r_du=0.0, disturbance=False), ref, 8)
    np.testing.assert_allclose(np.asarray(traj.Y)[1:], 0.5, atol=1e-8)
