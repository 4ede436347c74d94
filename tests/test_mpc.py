"""The MPC peer: its horizon problem against closed-form and SciPy optima, its bounds,
its disturbance model, the one-step inverse as its H = 1 case, and its coordination."""

from __future__ import annotations

import functools

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
from compile_counter import new_programs
from scipy.optimize import lsq_linear

import iddc
from iddc import Graph, ParameterError, Plant
from iddc.control import Observation, make_controller
from iddc.control._horizon import HorizonProblem, solve_horizon, solve_rti
from iddc.control.baselines import MPC, OneStepInverse

pytestmark = pytest.mark.float64

A = np.array([[0.6, 0.2], [-0.1, 0.5]])
B = np.array([[1.0, 0.3], [0.2, 0.8]])
C = np.array([[0.15, 0.0], [0.05, 0.1]])


def _linear(y, phi, u):
    return y @ A.T + u @ B.T + phi.sum(axis=1) @ C.T


def _problem(rng, box: float, H: int = 6, N: int = 3) -> HorizonProblem:
    n, m = 2, 2
    return HorizonProblem(
        y0=jnp.asarray(rng.normal(size=(N, n))),
        phi=jnp.asarray(rng.normal(size=(H, N, 1, n))),
        target=jnp.asarray(rng.normal(size=(H, N, n))),
        bias=jnp.asarray(0.1 * rng.normal(size=(N, n))),
        u_prev=jnp.asarray(rng.normal(size=(N, m))),
        lo=jnp.full((N, m), -box), hi=jnp.full((N, m), box),
        q=jnp.asarray([1.0, 2.0]), r_du=jnp.asarray([0.1, 0.3]), r_u=jnp.asarray([0.01, 0.02]),
        terminal=jnp.asarray(5.0),
    )  # fmt: skip


def _rollout(p: HorizonProblem, U) -> np.ndarray:
    """The linear model's predictions ŷ(1 … H) of the plan U, step by step."""
    y, out = np.asarray(p.y0), []
    for j in range(U.shape[0]):
        y = np.asarray(_linear(y, np.asarray(p.phi[j]), np.asarray(U[j]))) + np.asarray(p.bias)
        out.append(y)
    return np.stack(out)


def _least_squares(p: HorizonProblem, i: int, box: float) -> np.ndarray:
    """Agent i's problem written out by hand: ŷ = free response + Γ U, the cost as one
    stacked least-squares system, solved by SciPy's bounded-variable least squares."""
    H, _, n = p.target.shape
    m = p.u_prev.shape[1]
    G = np.zeros((H * n, H * m))
    free = np.zeros(H * n)
    y = np.asarray(p.y0[i])
    for j in range(H):
        y = A @ y + C @ np.asarray(p.phi[j, i].sum(axis=0)) + np.asarray(p.bias[i])
        free[j * n : (j + 1) * n] = y
        for l in range(j + 1):
            G[j * n : (j + 1) * n, l * m : (l + 1) * m] = np.linalg.matrix_power(A, j - l) @ B
    w = np.ones(H)
    w[-1] = float(p.terminal)
    Wq = np.sqrt(np.kron(w, np.asarray(p.q)))
    L = np.eye(H) - np.eye(H, k=-1)
    R = np.kron(L, np.diag(np.sqrt(np.asarray(p.r_du))))
    e0 = np.zeros(H * m)
    e0[:m] = np.sqrt(np.asarray(p.r_du)) * np.asarray(p.u_prev[i])
    S = np.kron(np.eye(H), np.diag(np.sqrt(np.asarray(p.r_u))))
    lhs = np.vstack([Wq[:, None] * G, R, S])
    rhs = np.concatenate([Wq * (np.asarray(p.target[:, i]).ravel() - free), e0, np.zeros(H * m)])
    sol = lsq_linear(lhs, rhs, bounds=(-box, box), method="bvls", tol=1e-15)
    return sol.x.reshape(H, m)


@pytest.mark.parametrize("box", [100.0, 0.3], ids=["unconstrained", "bounds active"])
def test_horizon_solution_is_the_least_squares_optimum(box: float) -> None:
    p = _problem(np.random.default_rng(0), box)
    U, cost, Y = solve_horizon(_linear, p, jnp.zeros((1, 6, 3, 2)), iterations=8)
    for i in range(3):
        expected = _least_squares(p, i, box)
        np.testing.assert_allclose(np.asarray(U[:, i]), expected, atol=1e-6)
    if box < 1:  # the bounds bind somewhere, and hold everywhere
        assert np.any(np.abs(np.asarray(U)) >= box - 1e-12)
    assert np.all(np.abs(np.asarray(U)) <= box)
    # the reported cost and predictions are those of the returned plan
    e = np.asarray(Y) - np.asarray(p.target)
    assert np.isfinite(np.asarray(cost)).all() and np.all(np.asarray(cost) >= np.sum(
        np.asarray(p.q) * e[:-1] ** 2, axis=(0, 2)))  # fmt: skip


@pytest.mark.parametrize("box", [100.0, 0.3], ids=["unconstrained", "bounds active"])
def test_real_time_iteration_on_a_linear_model_is_exact_from_any_trajectory(box: float) -> None:
    """Linearised about an arbitrary (inconsistent) trajectory, a linear model is its
    own linearisation: the QP's solution is the optimum, its predictions the rollout's."""
    rng = np.random.default_rng(2)
    p = _problem(rng, box)
    ybar = jnp.asarray(rng.normal(size=(6, 3, 2)))
    ubar = jnp.asarray(rng.normal(size=(6, 3, 2)))
    U, _, Y = solve_rti(_linear, p, ybar, ubar, iterations=10)
    for i in range(3):
        np.testing.assert_allclose(np.asarray(U[:, i]), _least_squares(p, i, box), atol=1e-6)
    np.testing.assert_allclose(np.asarray(Y), _rollout(p, U), atol=1e-10)


def _ring_plant(fn, *, bounds: float = 5.0, n: int = 2, m: int = 2, agents: int = 3, **kw):
    return Plant.from_local(Graph.ring(agents), fn, n=n, m=m, u_bounds=(-bounds, bounds), **kw)


def _uncoupled(y, phi, u, p):
    """y' = p0 y + p1 tanh(y) + p2 u + p3: the uncoupled plants and models below are
    this one function with other parameters (a leaf), so that their closed loops of
    one controller structure share one compiled program."""
    return p[0] * y + p[1] * jnp.tanh(y) + p[2] * u + p[3]


def _uncoupled_plant(*coef: float, bounds: float = 1.0, **kw) -> Plant:
    """:func:`_uncoupled` with coefficients ``coef`` (p0 … p3) on the ring of 3."""
    return _ring_plant(_uncoupled, n=1, m=1, bounds=bounds, params=jnp.asarray(coef), **kw)


@functools.cache
def _simple_plant() -> Plant:
    """y' = 0.5 y + u on a ring of 3, |u| <= 1: one instance (and one set of compiled
    programs) for every test that uses this plant."""
    return _uncoupled_plant(0.5, 0.0, 1.0, 0.0)


#: the closed loops' horizon T: one reference length, so one controller state shape
STEPS = 60


def _tanh_cubic(y, phi, u):
    return 0.6 * jnp.tanh(y) + 0.2 * phi[:, 0] + u + 0.1 * u**3


@pytest.mark.parametrize("solver", ["gauss-newton", "rti"])
def test_controller_plan_is_the_closed_form_optimum_of_its_stated_problem(solver: str) -> None:
    """Step 0 of the controller: measured φ at stage 0, the neighbours' references
    later, u(−1) = Û*(0) (the state's ``u``); its plan is the problem's optimum."""
    plant = _ring_plant(_linear)
    H = 4
    ctrl = MPC(plant, horizon=H, q=[1.0, 0.5], r_du=0.2, r_u=0.05, terminal=3.0,
               disturbance=False, iterations=8, solver=solver)  # fmt: skip
    rng = np.random.default_rng(1)
    ref = jnp.asarray(0.3 * rng.normal(size=(8, 3, 2)))
    y0 = jnp.asarray(0.5 * rng.normal(size=(3, 2)))
    state = ctrl.init(ref, y0)
    # compiled as one program (as every loop runs it): faster than op by op
    u, new = eqx.filter_jit(ctrl.step)(state, Observation(jnp.asarray(0), y0, jnp.ones(3, bool)))
    idx = np.asarray(plant.graph.neighbour_index)[:, :1]
    phi = np.stack([np.asarray(y0)[idx]] + [np.asarray(ref[j])[idx] for j in range(1, H)])
    p = HorizonProblem(
        y0=y0, phi=jnp.asarray(phi), target=ref[1 : H + 1], bias=jnp.zeros((3, 2)),
        u_prev=state.u, lo=jnp.full((3, 2), -5.0), hi=jnp.full((3, 2), 5.0),
        q=jnp.asarray([1.0, 0.5]), r_du=jnp.full(2, 0.2), r_u=jnp.full(2, 0.05),
        terminal=jnp.asarray(3.0),
    )  # fmt: skip
    for i in range(3):
        np.testing.assert_allclose(np.asarray(new.plan[:, i]), _least_squares(p, i, 5.0),
                                   atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(np.asarray(u), np.asarray(new.plan[0]))


def test_inputs_never_leave_the_box_for_an_unreachable_reference() -> None:
    plant = _uncoupled_plant(0.0, 0.5, 0.2, 0.0, bounds=0.4)  # 0.5 tanh(y) + 0.2 u
    ref = np.full((STEPS + 2, 3, 1), 3.0)  # far beyond what |u| <= 0.4 can reach
    traj = iddc.simulate(plant, MPC(plant, horizon=5), ref, STEPS)
    U = np.asarray(traj.U)
    assert np.all(U <= 0.4) and np.all(U >= -0.4)
    assert np.all(np.asarray(traj.diagnostics["saturated"])[5:])  # pushed onto the bound


@pytest.mark.parametrize("solver", ["gauss-newton", "rti"])
def test_a_constant_model_bias_leaves_no_steady_offset(solver: str) -> None:
    plant = _simple_plant()
    model = _uncoupled_plant(0.5, 0.0, 1.0, 0.1, check=False)  # 0.5 y + u + 0.1
    ref = np.full((STEPS + 2, 3, 1), 0.3)
    on = iddc.simulate(plant, MPC(model, horizon=5, solver=solver), ref, STEPS)
    off = iddc.simulate(plant, MPC(model, horizon=5, disturbance=False, solver=solver), ref,
                        STEPS)  # fmt: skip
    assert np.max(np.abs(np.asarray(on.error)[-10:])) < 1e-6
    assert np.min(np.abs(np.asarray(off.error)[-10:])) > 0.05  # the model's bias, uncorrected
    bias = np.asarray(on.diagnostics["bias_norm"])[-1]
    np.testing.assert_allclose(bias, 0.1, atol=1e-6)  # d̂ = −c, measured


def test_horizon_one_without_penalties_is_the_one_step_inverse() -> None:
    plant = _ring_plant(_tanh_cubic, n=1, m=1, bounds=1.0)
    ref = iddc.reference.sine(STEPS, 3, 1, amplitude=0.4, period=20.0, phase_step=0.5)
    mpc = iddc.simulate(plant, MPC(plant, horizon=1, r_du=0.0, disturbance=False), ref, STEPS)
    one = iddc.simulate(plant, OneStepInverse(plant), ref, STEPS)
    np.testing.assert_allclose(np.asarray(mpc.U), np.asarray(one.U), atol=1e-6)  # float32
    assert mpc.metrics()["overall"]["steady_rmse"] < 1e-6  # the exact model: dead-beat


def test_horizon_one_with_a_bias_filter_is_the_residual_compensated_inverse() -> None:
    """A constant model error is a residual the bias filter takes as it is (gain 1), so
    the plan predicts with the residual low-passed by ``bias_filter``: the one-step
    inverse with ``compensation="residual"`` and that ``residual_filter``."""
    f = _tanh_cubic
    plant = _ring_plant(f, n=1, m=1, bounds=1.0)
    model = _ring_plant(lambda y, phi, u: f(y, phi, u) + 0.05, n=1, m=1, bounds=1.0,
                        check=False)  # fmt: skip
    ref = iddc.reference.sine(STEPS, 3, 1, amplitude=0.4, period=20.0, phase_step=0.5)
    mpc = iddc.simulate(plant, MPC(model, horizon=1, r_du=0.0, bias_filter=0.5), ref, STEPS)
    one = iddc.simulate(
        plant, OneStepInverse(model, compensation="residual", residual_filter=0.5), ref, STEPS
    )
    assert np.all(np.asarray(mpc.diagnostics["kalman_gain"]) == 1.0)  # the premise
    np.testing.assert_allclose(np.asarray(mpc.U), np.asarray(one.U), atol=1e-5)


def test_the_residual_estimator_makes_horizon_one_the_compensated_inverse() -> None:
    """A model error that follows the trajectory (a wrong gain on y): the Kalman bank,
    started from a noise level, takes gains below 1 and so differs from the one-step
    inverse with residual compensation; ``estimator="residual"`` takes each residual as
    it is (d̂ = z), and H = 1 is then that inverse for any ``bias_filter``."""
    f = _tanh_cubic
    plant = _ring_plant(f, n=1, m=1, bounds=1.0)
    model = _ring_plant(lambda y, phi, u: f(y, phi, u) + 0.15 * y, n=1, m=1, bounds=1.0,
                        check=False)  # fmt: skip
    ref = iddc.reference.sine(STEPS, 3, 1, amplitude=0.4, period=20.0, phase_step=0.5)
    for a in (0.0, 0.6):
        one = iddc.simulate(
            plant, OneStepInverse(model, compensation="residual", residual_filter=a), ref,
            STEPS,
        )  # fmt: skip
        res = iddc.simulate(plant, MPC(model, horizon=1, r_du=0.0, estimator="residual",
                                       bias_filter=a), ref, STEPS)  # fmt: skip
        kal = iddc.simulate(plant, MPC(model, horizon=1, r_du=0.0, bias_filter=a,
                                       noise_std=0.05), ref, STEPS)  # fmt: skip
        np.testing.assert_allclose(np.asarray(res.U), np.asarray(one.U), atol=1e-6)
        assert np.all(np.asarray(res.diagnostics["kalman_gain"]) == 1.0)
        assert np.min(np.asarray(kal.diagnostics["kalman_gain"])) < 1.0  # the premise
        assert np.max(np.abs(np.asarray(kal.U) - np.asarray(one.U))) > 1e-3


def test_jacobi_exchange_predicts_the_coupled_neighbours() -> None:
    """With the exact model, the plan's two-step prediction ŷ(k+2) is off only through
    the neighbours' φ(k+1): their references (``none``) or their exchanged plans
    (``jacobi``). During a transient the exchanged plans are far closer."""
    plant = _ring_plant(lambda y, phi, u: 0.5 * y + 0.6 * phi[:, 0] + u, n=1, m=1, agents=4,
                        bounds=5.0)  # fmt: skip
    ref = np.zeros((32, 4, 1))
    y0 = np.array([[1.0], [-1.0], [0.5], [2.0]])
    errors = {}
    for coordination in ("none", "jacobi"):
        ctrl = MPC(plant, horizon=5, r_du=2.0, disturbance=False, coordination=coordination,
                   sweeps=4)  # fmt: skip
        state = ctrl.init(jnp.asarray(ref), jnp.asarray(y0))
        step = eqx.filter_jit(type(ctrl).step)
        Y, preds, outs = jnp.asarray(y0), [], [np.asarray(y0)]
        for k in range(8):
            u, state = step(ctrl, state, Observation(jnp.asarray(k), Y, jnp.ones(4, bool)))
            preds.append(np.asarray(state.predicted[1]))
            Y = plant.step(Y, u)
            outs.append(np.asarray(Y))
        errors[coordination] = max(np.abs(preds[k] - outs[k + 2]).max() for k in range(6))
    assert errors["jacobi"] < 0.2 * errors["none"], errors


def test_hyper_parameter_values_share_one_program() -> None:
    plant = _simple_plant()
    ref = np.full((STEPS + 2, 3, 1), 0.3)  # (the bias test's loop: its programs, if it ran)
    iddc.simulate(plant, MPC(plant, horizon=5), ref, STEPS)
    with new_programs() as count:
        iddc.simulate(plant, MPC(plant, horizon=5, q=2.0, r_du=0.5, r_u=0.1, terminal=4.0,
                                 memory=20.0), ref, STEPS)  # fmt: skip
    assert count["n"] == 0


def test_registered_for_configs_and_the_cli() -> None:
    plant = _simple_plant()
    ctrl = make_controller("mpc", model=plant, plant=plant, options={"horizon": 2})
    assert isinstance(ctrl, MPC) and ctrl.horizon == 2 and ctrl.name == "mpc"
    with pytest.raises(ParameterError, match=r"controller 'mpc'.*horizonn"):
        make_controller("mpc", model=plant, plant=plant, options={"horizonn": 2})


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"horizon": 0}, r"horizon must be an integer >= 1; got 0"),
        ({"horizon": 2.5}, r"horizon must be an integer >= 1; got 2.5"),
        ({"q": 0.0}, r"q must be a finite number > 0 .*got 0.0"),
        ({"q": [1.0, 2.0]}, r"q must be .* or 1 such numbers .*got \[1.0, 2.0\]"),
        ({"r_du": -0.1}, r"r_du must be a finite number >= 0"),
        ({"r_u": float("nan")}, r"r_u must be a finite number >= 0"),
        ({"terminal": 0}, r"terminal must be a real number in \(0, inf\)"),
        ({"memory": 1.0}, r"memory must be a real number in \(1, inf\)"),
        ({"bias_filter": 1.0}, r"bias_filter must be a real number in \[0, 1\); got 1.0"),
        ({"disturbance": "yes"}, r"disturbance must be True or False; got 'yes'"),
        ({"estimator": "ekf"}, r"estimator must be one of \['kalman', 'residual'\]; got 'ekf'"),
        ({"coordination": "gauss"}, r"coordination must be one of \['none', 'jacobi'\]"),
        ({"sweeps": 0}, r"sweeps must be an integer >= 1"),
        ({"solver": "sqp"}, r"solver must be one of \['gauss-newton', 'rti'\]; got 'sqp'"),
        ({"noise_std": -1.0}, r"noise_std must be None or finite numbers >= 0"),
    ],
)
def test_bad_options_are_refused_by_name(kw, match) -> None:
    plant = _simple_plant()
    with pytest.raises(ParameterError, match=match):
        MPC(plant, **kw)
