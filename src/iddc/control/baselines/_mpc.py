r"""Offset-free nonlinear MPC on the learned model, decentralised (beyond the paper).

The peer a control engineer would pick with a learned model of each agent: every
agent plans its own inputs over a horizon of H steps on its own model, under the
input box, penalising input moves, and applies the first (receding horizon). With
the disturbance model on, a bias estimate d̂ (by default the same noise-aware filter
as IDDOTTC's ``compensation="kalman"``, :mod:`iddc.control._estimator`; or the last
one-step residual, as dynamic matrix control estimates it) is added to every
prediction and the filtered output ỹ is the plan's initial state, so that a model
bias leaves no steady offset (Muske & Badgwell 2002; Pannocchia & Rawlings 2003).

Decentralised information: agent i uses its own measured (or filtered) output, its
neighbours' measured outputs at step k, and for the later stages of the horizon its
neighbours' *references* y*_{N_i}(k+j), as a neighbour that tracks well will be
there. With ``coordination="jacobi"`` the agents then exchange their predicted
trajectories ``sweeps`` times within the step (each sweep re-plans against the
neighbours' plans of the previous one), so the plan accounts for the coupling; on
hardware each exchange would be one broadcast of an H-step prediction (the
process-per-agent deployment runs IDDOTTC only, so far).

Agents of order (n_y, n_u) (lags): the first stage's map is bound at the measured
past of step k (:mod:`iddc.control._history`); over the horizon the predicted
outputs and the planned inputs shift into the past windows of the later stages
(:mod:`iddc.control._lag_horizon`), and the neighbours' past outputs are the rows
the plan assumes for them (measured, then references or exchanged plans). The
one-step seed and forecast are of the map bound at step k.
"""

from __future__ import annotations

from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from ... import _local
from .._base import Controller, Observation, hyper
from .._estimator import (
    PRIOR_SAMPLES,
    EstimatorState,
    estimator_init,
    estimator_update,
    prior_variance,
)
from .._history import History, bound_map, history_init, history_push
from .._horizon import HorizonProblem, solve_horizon, solve_rti
from .._lag_horizon import LagPlan, linearise_lagged
from .._solvers import invert_local, with_dtype
from .._validation import SHARED, Boolean, Components, Constraint, Integer, OneOf, Real, validate
from ..iddottc._reference_input import reference_input_of
from ._checks import check_model, check_reference, input_box, saturation_flags

__all__ = ["MPC", "MPCState"]

#: Levenberg–Marquardt iterations of the one-step inversion that seeds the plan.
_INVERSE_ITERATIONS = 20

#: Iterations per step by solver: Gauss–Newton linearisations of the nonlinear
#: problem; projected Newton iterations of the one QP of a real-time iteration (its
#: warm start, the shifted last plan, usually has the right active set).
_DEFAULT_ITERATIONS = {"gauss-newton": 5, "rti": 2}


class MPCState(NamedTuple):
    """State of :class:`MPC` (H = horizon).

    ``reference`` (T + 2, N, n); ``reference_input`` (T + 1, N, m): Û* (32), the
    seed of the plan's later stages; ``plan`` (H, N, m): the last plan u(k … k+H−1);
    ``predicted`` (H, N, n): its predictions ŷ(k+1 … k+H); ``u`` (N, m): u(k−1)
    (before step 0: Û*(0), the nominal input); ``prediction`` (N, n):
    f̂(y(k−1), φ(k−1), u(k−1)), the model's forecast of y(k) from the last
    measurement (without the bias); ``y_filtered`` (N, n): the plan's initial state
    ỹ(k); ``estimator``: the bias filter; ``bias`` (N, n): d̄(k), the bias the plan
    predicts with (d̂ through the ``bias_filter``); ``cost`` (N,): J of the last plan;
    ``started`` (): False before step 0.
    """

    reference: jax.Array
    reference_input: jax.Array
    plan: jax.Array
    predicted: jax.Array
    u: jax.Array
    prediction: jax.Array
    y_filtered: jax.Array
    estimator: EstimatorState
    bias: jax.Array
    cost: jax.Array
    started: jax.Array
    past: History | None = None  # lags: the past windows of step k


class MPC(Controller):
    r"""Decentralised, offset-free nonlinear MPC on a learned model.

    At step k every agent i solves, over its inputs :math:`u_i(k), \dots, u_i(k+H-1)
    \in D_u`,

    .. math::

        \min \sum_{j=1}^{H} w_j \|\hat y_i(k+j) - y_i^*(k+j)\|_Q^2
        + \sum_{j=0}^{H-1} \|\Delta u_i(k+j)\|_R^2 + \|u_i(k+j)\|_S^2,
        \qquad
        \hat y_i(k+j+1) = \hat f_i(\hat y_i(k+j), \varphi_i(k+j), u_i(k+j)) + \hat d_i(k),

    from :math:`\hat y_i(k) = \tilde y_i(k)`, with :math:`w_j = 1` but
    :math:`w_H` = ``terminal``, :math:`\Delta u(k) = u(k) - u(k-1)`, and applies the
    first input. :math:`\varphi_i(k)` is measured; :math:`\varphi_i(k+j)`, j ≥ 1, are
    the neighbours' references (``coordination="none"``) or their predicted
    trajectories exchanged ``sweeps`` times (``"jacobi"``). The plan starts from the
    better of the previous plan shifted by one step and the one-step inverse
    followed by Û*; :func:`~iddc.control._horizon.solve_horizon` then runs
    ``iterations`` projected Gauss–Newton iterations for all agents at once. With
    H = 1 and no input penalties the plan is the one-step inverse's input (the
    one-step inverse is the special case). ``solver="rti"`` trades the exact solve
    for speed at scale (below).

    With ``disturbance=True`` the one-step model error
    :math:`z_i(k) = y_i(k) - \hat f_i(x_i(k-1))`, with the measured regressor
    :math:`x_i(k-1) = [y_i(k-1); \varphi_i(k-1); u_i(k-1)]`, gives the bias
    estimate :math:`\hat d_i(k)`, which, through the ``bias_filter``, enters every
    prediction; the filtered output
    :math:`\tilde y_i(k) = \hat f_i(x_i(k-1)) + \hat d_i(k)` is the
    initial state: a constant model bias leaves no steady offset. Without it,
    :math:`\hat d \equiv 0` and :math:`\tilde y = y`. Two estimators:

    - ``estimator="kalman"``: the noise-aware bias filter (a bank of fixed-gain
      filters; the gain with the least innovation variance over ``memory`` steps is
      used), which averages white measurement noise out of d̂;
    - ``estimator="residual"``: :math:`\hat d_i(k) = z_i(k)`, the last residual as
      it is (the output-disturbance estimate of dynamic matrix control, Cutler &
      Ramaker 1980), so :math:`\tilde y = y`. Without noise a learned model's error
      is not white but follows the trajectory, and the newest residual is its best
      estimate: the bank, started from the fit's held-out error as its noise level,
      averages it for the first tens of steps, and in fast transients keeps gains
      below 1. With this estimator, H = 1 and no input penalties the MPC is the
      one-step inverse with ``compensation="residual"`` and
      ``residual_filter`` = ``bias_filter``, so a tuning over both estimators
      contains that peer.

    Parameters
    ----------
    model : model-like
        ``graph``, ``n``, ``m``, a row-separable ``local(y, phi, u)`` and the box
        ``u_lower``, ``u_upper`` ((N, m) arrays).
    horizon : int, default 10
        H, the prediction and control horizon (changes the program).
    q : float or array (n,), default 1.0
        Output weight Q (diagonal), > 0.
    r_du : float or array (m,), default 0.01
        Input-move weight R (diagonal), ≥ 0.
    r_u : float or array (m,), default 0.0
        Input weight S (diagonal), ≥ 0. A positive S trades a steady offset for less
        input.
    terminal : float, default 1.0
        Weight w_H of the last stage relative to Q, > 0.
    iterations : int, optional
        Iterations per solve: projected Gauss–Newton iterations (default 5), or with
        ``solver="rti"`` projected Newton iterations of its QP (default 2).
    disturbance : bool, default True
        Estimate the model's bias and remove it (offset-free).
    estimator : {"kalman", "residual"}, default "kalman"
        The bias estimate d̂ (above; changes the program).
    memory : float > 1, default 50
        Window, in steps, of the Kalman bias filter's innovation statistics.
    bias_filter : float in [0, 1), default 0
        Pole a of a first-order low-pass on the bias estimate the plan predicts with,
        :math:`\bar d(k) = a \bar d(k-1) + (1 - a) \hat d(k)` (the robustness filter
        of internal-model control on the plant–model mismatch; the state ỹ keeps
        d̂). Still offset-free (d̄ = d̂ at steady state). With
        ``estimator="residual"``, H = 1 with this pole is the one-step inverse with
        ``compensation="residual"``, ``residual_filter=a``.
    noise_std : float, array (N,) or (N, n), or None
        The sensor noise, if known: the bias filter's starting noise level (else the
        model's one-step error on its fit's held-out data).
    coordination : {"none", "jacobi"}, default "none"
        Neighbours' future outputs: their references, or exchanged plans.
    sweeps : int, default 2
        Plan exchanges per step with ``coordination="jacobi"``.
    solver : {"gauss-newton", "rti"}, default "gauss-newton"
        ``"gauss-newton"``: ``iterations`` projected Gauss–Newton iterations on the
        nonlinear problem, from the better of two seeds (above). ``"rti"``: one
        real-time iteration (Diehl et al. 2005) — the model linearised once, at
        every stage at once, about the last plan's predictions shifted by a step,
        and the resulting box-constrained QP solved by ``iterations`` projected
        Newton iterations; the optimisation converges over the steps rather than
        within one, at a fraction of the cost for large N (no H-step sequence of
        model evaluations). Without the one-step seed, H = 1 is not exactly the
        one-step inverse.

    Raises
    ------
    ParameterError
        A hyper-parameter outside its range (the message names it).
    ModelError
        ``model`` lacks one of the attributes above.

    Examples
    --------
    >>> import jax, jax.numpy as jnp
    >>> from iddc import Graph, Plant
    >>> from iddc.control._base import Observation
    >>> from iddc.control.baselines import MPC
    >>> plant = Plant.from_local(Graph.ring(3), lambda y, phi, u: 0.5 * y + u,
    ...                          n=1, m=1, u_bounds=(-1, 1))
    >>> ctrl = MPC(plant, horizon=1, r_du=0.0, disturbance=False)
    >>> state = ctrl.init(jnp.full((4, 3, 1), 0.2), jnp.zeros((3, 1)))
    >>> step = jax.jit(MPC.step)  # one program (eager, each operation dispatches alone)
    >>> u, state = step(ctrl, state, Observation(jnp.asarray(0), jnp.zeros((3, 1)),
    ...                                          jnp.ones(3, bool)))
    >>> [round(float(v), 4) for v in u[:, 0]]
    [0.2, 0.2, 0.2]
    """

    compiled_init = True  # Û* in its own program, shared with IDDOTTC

    #: the hyper-parameters' constraints (:func:`iddc.control._validation.validate`);
    #: the weights ``q`` (n), ``r_du``, ``r_u`` (m) are :class:`Components` of the
    #: model's sizes, ``noise_std`` is checked by the bias filter
    parameters: ClassVar[dict[str, Constraint]] = {
        "horizon": Integer(min=1), "iterations": Integer(min=1, allow_none=True),
        "solver": OneOf(("gauss-newton", "rti")), "disturbance": Boolean(),
        "estimator": OneOf(("kalman", "residual")),
        "coordination": OneOf(("none", "jacobi")), "sweeps": Integer(min=1),
        "terminal": Real(0.0), "memory": SHARED["memory"],
        "bias_filter": SHARED["bias_filter"],
    }  # fmt: skip

    model: Any
    horizon: int = eqx.field(static=True)
    iterations: int = eqx.field(static=True)
    disturbance: bool = eqx.field(static=True)
    estimator: str = eqx.field(static=True)
    coordination: str = eqx.field(static=True)
    sweeps: int = eqx.field(static=True)
    solver: str = eqx.field(static=True)
    q: jax.Array
    r_du: jax.Array
    r_u: jax.Array
    terminal: jax.Array
    memory: jax.Array
    bias_filter: jax.Array
    u_lower: jax.Array
    u_upper: jax.Array
    neighbour_index: jax.Array
    neighbour_mask: jax.Array
    _prior_var: jax.Array

    def __init__(
        self,
        model: Any,
        *,
        horizon: int = 10,
        q: Any = 1.0,
        r_du: Any = 0.01,
        r_u: Any = 0.0,
        terminal: float = 1.0,
        iterations: int | None = None,
        disturbance: bool = True,
        estimator: str = "kalman",
        memory: float = 50.0,
        bias_filter: float = 0.0,
        noise_std: Any = None,
        coordination: str = "none",
        sweeps: int = 2,
        solver: str = "gauss-newton",
    ) -> None:
        n_agents, n, m = check_model(model, "MPC")
        p = validate("MPC", {
            "horizon": horizon, "solver": solver, "iterations": iterations,
            "disturbance": disturbance, "estimator": estimator,
            "coordination": coordination, "sweeps": sweeps,
            "terminal": terminal, "memory": memory, "bias_filter": bias_filter,
        }, self.parameters)  # fmt: skip
        weights = validate("MPC", {"q": q, "r_du": r_du, "r_u": r_u}, {
            "q": Components(n), "r_du": Components(m, closed=True),
            "r_u": Components(m, closed=True),
        })  # fmt: skip
        self.horizon = p["horizon"]
        self.solver = p["solver"]
        self.iterations = (
            _DEFAULT_ITERATIONS[self.solver] if p["iterations"] is None else p["iterations"]
        )
        self.disturbance = p["disturbance"]
        self.estimator = p["estimator"]
        self.coordination = p["coordination"]
        self.sweeps = p["sweeps"]
        self.q, self.r_du, self.r_u = (jnp.asarray(weights[w]) for w in ("q", "r_du", "r_u"))
        self.terminal = hyper(p["terminal"])
        self.memory = hyper(p["memory"])
        self.bias_filter = hyper(p["bias_filter"])
        # the bias filter's starting noise level: the user's, else the fit's residuals
        self._prior_var = prior_variance(
            model, noise_std, n_agents, n, getattr(model, "dtype", None) or jnp.float32
        )
        lo, hi = input_box(model, "MPC")
        self.model = model
        self.u_lower = jnp.asarray(lo)
        self.u_upper = jnp.asarray(hi)
        self.neighbour_index = jnp.asarray(model.graph.neighbour_index)
        self.neighbour_mask = jnp.asarray(model.graph.neighbour_mask)

    @property
    def name(self) -> str:
        return "mpc"

    @property
    def n_inputs(self) -> int:
        return int(self.model.m)

    def init(self, reference: jax.Array, y0: jax.Array) -> MPCState:
        """Û*(0 … T) for ``reference`` (T + 2, N, n) and the state before step 0."""
        ref, y0 = check_reference(reference, y0, self.model.graph.n_agents, self.model.n, "MPC")
        lo, hi = (jnp.asarray(b, ref.dtype) for b in (self.u_lower, self.u_upper))
        u_star, _ = reference_input_of(
            self.model, ref, lo, hi, self.neighbour_index, self.neighbour_mask,
            _INVERSE_ITERATIONS,
        )  # fmt: skip
        return _initial_state(self, ref, y0, u_star)

    def _state0(self, ref: jax.Array, y0: jax.Array, u_star: jax.Array) -> MPCState:
        n_agents = y0.shape[0]
        plan = u_star[_rows(jnp.zeros((), jnp.int32), self.horizon, u_star.shape[0])]
        weight = jnp.minimum(PRIOR_SAMPLES / self.memory, 1.0)
        return MPCState(
            reference=ref,
            reference_input=u_star,
            plan=plan,
            predicted=jnp.broadcast_to(y0, (self.horizon, *y0.shape)),
            u=plan[0],
            prediction=y0,
            y_filtered=y0,
            estimator=estimator_init(y0, self._prior_var.astype(y0.dtype), weight,
                                     relative=False),
            bias=jnp.zeros_like(y0),
            cost=jnp.zeros((n_agents,), ref.dtype),
            started=jnp.zeros((), bool),
            past=history_init(self.model, y0),
        )

    def step(self, state: MPCState, obs: Observation) -> tuple[jax.Array, MPCState]:
        """``u(k)``: the first input of the plan that minimises the horizon cost."""
        ref = state.reference
        dtype = ref.dtype
        k = jnp.asarray(obs.k, jnp.int32)
        fn = with_dtype(bound_map(self.model, state.past, k).local, dtype)  # lags: at h(k)
        y = jnp.asarray(obs.y, dtype)
        valid = jnp.broadcast_to(jnp.asarray(obs.valid, bool)[:, None], y.shape)
        gather = lambda Y: _local.gather_neighbours(  # noqa: E731
            self.neighbour_index, self.neighbour_mask, Y
        )
        phi0 = gather(y)
        if self.disturbance:
            fresh = valid & state.started
            if self.estimator == "residual":  # d̂(k) = z(k) (gain 1), held where invalid
                d = jnp.where(fresh, y - state.prediction, state.estimator.d)
                est = state.estimator._replace(d=d, gain=jnp.ones_like(d))
            else:
                est = estimator_update(state.estimator, y - state.prediction, fresh,
                                       memory=self.memory.astype(dtype),
                                       relative=False)  # fmt: skip
            forecast = state.prediction + est.d
            y0 = jnp.where(state.started, forecast, y)
            a = self.bias_filter.astype(dtype)  # d̄ = a d̄ + (1 − a) d̂, held where invalid
            bias = jnp.where(valid, a * state.bias + (1.0 - a) * est.d, state.bias)
        else:
            est = state.estimator
            y0 = jnp.where(valid | ~state.started, y, state.prediction)
            bias = jnp.zeros_like(y)
        h = self.horizon
        target = ref[_rows(k + 1, h, ref.shape[0])]  # y*(k+1 … k+H)
        assumed = ref[_rows(k + 1, h - 1, ref.shape[0])]  # the neighbours' y(k+1 …)
        later = gather_rows(gather, assumed)
        lo = jnp.broadcast_to(jnp.asarray(self.u_lower, dtype), state.u.shape)
        hi = jnp.broadcast_to(jnp.asarray(self.u_upper, dtype), state.u.shape)
        problem = HorizonProblem(
            y0=y0, phi=jnp.concatenate([phi0[None], later]), target=target, bias=bias,
            u_prev=state.u, lo=lo, hi=hi, q=self.q.astype(dtype),
            r_du=self.r_du.astype(dtype), r_u=self.r_u.astype(dtype),
            terminal=self.terminal.astype(dtype),
        )  # fmt: skip
        u_star = state.reference_input[_rows(k, h, state.reference_input.shape[0])]
        shifted = jnp.where(
            state.started, jnp.concatenate([state.plan[1:], state.plan[-1:]]), u_star
        )
        def lin(p: HorizonProblem, later_y: jax.Array) -> Any:
            """The lagged prediction of problem p (None: first order, the default)."""
            if state.past is None:
                return None
            plan = LagPlan(state.past, jnp.concatenate([y[None], later_y]), k)
            return lambda U: linearise_lagged(self.model, p, plan, U)

        if self.solver == "rti":  # about the last plan's predictions, shifted
            ybar = jnp.concatenate([y0[None], state.predicted[1:]])
            plan, cost, predicted = solve_rti(fn, problem, ybar, shifted,
                                              iterations=self.iterations,
                                              linearised=lin(problem, assumed))  # fmt: skip
        else:  # two seeds: the last plan shifted, and the one-step inverse then Û*
            u_inv, _ = invert_local(
                fn, y0, phi0, target[0] - bias, lo, hi, u_warm=shifted[0],
                iterations=_INVERSE_ITERATIONS,
            )  # fmt: skip
            seeds = jnp.stack([shifted, jnp.concatenate([u_inv[None], u_star[1:]])])
            plan, cost, predicted = solve_horizon(fn, problem, seeds,
                                                  iterations=self.iterations,
                                                  linearised=lin(problem, assumed))  # fmt: skip
        if self.coordination == "jacobi":

            def exchange(_: int, carry: tuple) -> tuple:
                plan, _cost, predicted = carry
                p = problem._replace(
                    phi=jnp.concatenate([phi0[None], gather_rows(gather, predicted[:-1])])
                )
                lin_p = None if state.past is None else lin(p, predicted[:-1])
                if self.solver == "rti":
                    ybar = jnp.concatenate([y0[None], predicted[:-1]])
                    return solve_rti(fn, p, ybar, plan, iterations=self.iterations,
                                     linearised=lin_p)  # fmt: skip
                return solve_horizon(fn, p, plan[None], iterations=self.iterations,
                                     linearised=lin_p)  # fmt: skip

            plan, cost, predicted = jax.lax.fori_loop(
                0, self.sweeps, exchange, (plan, cost, predicted)
            )
        u = plan[0]
        new = MPCState(
            reference=ref,
            reference_input=state.reference_input,
            plan=plan,
            predicted=predicted,
            u=u,
            prediction=fn(y, phi0, u),  # the one-step forecast from the measurement
            y_filtered=y0,
            estimator=est,
            bias=bias,
            cost=cost,
            started=jnp.ones((), bool),
            past=history_push(state.past, y, u),
        )
        return u, new

    def diagnostics(self, state: MPCState) -> dict[str, jax.Array]:
        """``saturated`` (N,) bool; ``cost`` (N,): the plan's horizon cost J;
        ``bias_norm`` (N,): ‖d̂_i(k)‖; with the disturbance model, ``kalman_gain``
        (N, n): the bias filter's gain (1 with ``estimator="residual"``)."""
        lo = jnp.asarray(self.u_lower, state.u.dtype)
        hi = jnp.asarray(self.u_upper, state.u.dtype)
        out = {
            "saturated": saturation_flags(state.u, lo, hi),
            "cost": state.cost,
            "bias_norm": jnp.linalg.norm(state.estimator.d, axis=-1),
        }
        if self.disturbance:
            out["kalman_gain"] = state.estimator.gain
        return out


def _rows(start: jax.Array, count: int, size: int) -> jax.Array:
    """Indices start … start + count − 1, clamped to [0, size − 1]."""
    return jnp.clip(start + jnp.arange(count, dtype=jnp.int32), 0, size - 1)


def gather_rows(gather: Any, rows: jax.Array) -> jax.Array:
    """φ for each of ``rows`` (S, N, n): (S, N, d_max, n)."""
    return jax.vmap(gather)(rows)


@eqx.filter_jit
def _initial_state(ctrl: MPC, ref: jax.Array, y0: jax.Array, u_star: jax.Array) -> MPCState:
    """The state at k = 0 around a computed Û*, compiled once per controller structure."""
    return ctrl._state0(ref, y0, u_star)
