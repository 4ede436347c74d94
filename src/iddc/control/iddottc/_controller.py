"""IDDOTTC: the paper's indirect data-driven output trajectory-tracking controller.

One step of ALGORITHM.md §4, each stage in its own module:

=====================  ===========================================  ==================
stage                  function                                     paper
=====================  ===========================================  ==================
reference input        :func:`reference_input`                      (32)
prediction             ``model.local`` at x(k−1)                    (34), (36)
α̂ and Ĝ                :func:`estimate_g_hat`                        (37), (39)–(41),
                                                                    (49), (50)
desired contraction    :func:`contraction_target`                   (42)
predicted input        :func:`predicted_input`                      (43)
midpoint Jacobians     :func:`midpoint_jacobians`                   (44)
                       (in the same model pass as the rows at α̂)
gain                   :func:`gain`                                 (45)–(47)
control                :func:`control_input`                        (33), (35), (48)
tolerance check        :func:`freeze_gain`                          III-D
=====================  ===========================================  ==================

Timing (ALGORITHM.md §4.2). ``step`` is called with the measured ``y(k)``. With
``feedback="predicted"`` (the paper) the input U(k) is computed as if in the interval
(k−1, k), before y(k) is known: it uses ``Ŷ(k) = f̂(x(k−1))`` and Ĝ(k−1) is
estimated against ``Ŷ(k)`` (49), except Ĝ(0), which (39) estimates against the
measured Y(1). With ``feedback="measured"`` y(k) is used in place of ``Ŷ(k)``.

Departures from the paper, each also stated where it happens:
- the predicted input Û(k) of (43) is clipped to D_u (the applied input is);
- the gain solve (47) is Tikhonov-filtered so that a rank-deficient ``F̌_{i,u}``
  (A4 failing) gives a bounded gain and a flag, never NaN.

The tolerance check of III-D freezes ``B_i`` on the latest measured error
``e_i(k−1)`` in both timing modes, which is the paper's rule.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..._errors import ParameterError
from ..._local import AgentMap, chunked_map, gather_neighbours
from .._adaptation import (
    AdaptState,
    adapt_init,
    adapt_update,
    adapted_model,
    check_adaptation,
)
from .._base import Controller, Observation, hyper
from .._estimator import (
    PRIOR_SAMPLES,
    EstimatorState,
    estimator_init,
    estimator_update,
    prior_variance,
)
from .._solvers import chebyshev_nodes
from ._compensation import compensated_reference_input, filtered_residual
from ._contraction import contraction_target, matrix_norm
from ._gain import gain, initial_gain, midpoint, predicted_input
from ._law import control_input, freeze_gain
from ._mean_value import (
    Regressor,
    g_hat_tangent,
    residuals_at_nodes,
    rows_at_alpha,
    search_alpha,
)
from ._reference_input import reference_input_of

__all__ = ["IDDOTTC", "IDDOTTCState"]

_FEEDBACK = ("predicted", "measured")
_NORMS = ("global", "local")


class IDDOTTCState(NamedTuple):
    """Everything IDDOTTC carries between steps (support blocks (N, S, ·, n))."""

    k: jax.Array
    reference: jax.Array  # (T+2, N, n) Y*
    u_star: jax.Array  # (T+1, N, m) Û*
    y_prev: jax.Array  # Y(k−1) measured
    u_prev: jax.Array  # U(k−1) applied
    e_prev: jax.Array  # E(k−1)
    e_prev2: jax.Array  # E(k−2)
    b_prev: jax.Array  # B(k−1)
    b_prev2: jax.Array  # B(k−2)
    g_prev: jax.Array  # Ĝ(k−1) (after this step's estimate)
    g_prev2: jax.Array  # Ĝ(k−2)
    g_check: jax.Array  # Ǧ(k) of the last step
    norm_vector: jax.Array  # warm start of the spectral-norm (Lanczos) iteration
    # per-step diagnostics of the last step
    alpha: jax.Array  # α̂(k−1), (N, n)
    g_hat_norm: jax.Array  # ‖Ĝ(k−1)‖
    g_check_norm: jax.Array  # ‖Ǧ(k)‖
    delta_p: jax.Array  # ‖Ĝ(k−1) − Ǧ(k−1)‖
    gain_norm: jax.Array  # (N,) Frobenius norm of B_i(k)
    cond: jax.Array  # (N,) condition number of F̌_{i,u}
    ill_conditioned: jax.Array  # (N,) bool
    frozen: jax.Array  # (N,) bool
    saturated: jax.Array  # (N,) bool
    y_hat: jax.Array  # Ŷ(k)
    # beyond the paper (ALGORITHM.md §6)
    residual: jax.Array  # r̄(k), the filtered one-step model error (zero when off)
    estimator: EstimatorState  # the Kalman bias filter's state (unused unless "kalman")
    u_star_prev: jax.Array  # the Û*(k−1) actually used (compensated or not)
    adapt: AdaptState  # adapted model parameters (empty when off)


class IDDOTTC(Controller):
    """The paper's controller (ALGORITHM.md §4), batched over agents.

    Parameters
    ----------
    model : AgentMap
        The learned model f̂ (:class:`iddc.model.Model`) or any object with
        ``graph``, ``n``, ``m``, ``u_lower``, ``u_upper`` and ``local(y, φ, u)`` (a
        :class:`iddc.Plant` gives the exact-model case).
    beta : float, default 0.5
        β > 0 of (42); larger β asks for faster contraction.
    c : float or sequence of m floats, default -0.3
        Diagonal of the initial gains ``C_i(0) = C_i(1)``, ``0 < |c_j| < 1`` (33).
        For a plant with positive input gain a stabilising c is negative.
    eps : float or (N,) array, default 1e-3
        Tolerance ε_i > 0 of the error check (III-D).
    feedback : {"predicted", "measured"}
        The paper's timing (predictions in place of measurements) or measured y(k).
    norm : {"global", "local"}
        Spectral norm of the whole system in (42) (the paper, needs every agent's
        data) or the decentralised block-row ∞-norm (ALGORITHM.md §4.5).
    alpha_grid : int, default 16
        Chebyshev nodes of the α̂ search on (0, 1): one batched model pass evaluates
        every row's residual at all of them (see :mod:`._mean_value`).
    alpha_refine : int, default 6
        Refinement steps on the nodes' polynomial interpolant after a fine grid on
        it (Illinois where the residual changes sign, successive parabolic
        interpolation elsewhere): arithmetic only, no model passes.
    iterations : int
        Levenberg–Marquardt iterations of the reference-input solve (32).
    rcond : float
        Relative Tikhonov level of the gain solve (47).
    norm_iterations : int, default 20
        Lanczos (Golub–Kahan) steps for the spectral norm of (42) when N·n > 512
        (dense SVD below), warm-started from the previous step's Ritz vector; 20
        steps are accurate to ~1e-6 from a cold start on random block-sparse
        matrices (60 power-iteration steps, the earlier method: ~3e-4).
    compensation : {None, "residual", "kalman"}
        Beyond the paper: subtract the one-step model error from the target of (32)
        (:mod:`._compensation`). In the predicted timing the estimate of step k−1 is
        used (y(k) is not yet known); in measured timing that of k. ``"residual"``:
        the last measured error, low-pass filtered by ``residual_filter``.
        ``"kalman"``: a bias Kalman filter whose gain follows the noise and drift
        it measures (:mod:`iddc.control._estimator`); the filtered output ỹ(k) then stands in
        for the measurement as the law's feedback and in (49) (E(k) and the
        regressors stay measured).
    residual_filter : float in [0, 1)
        First-order filter of the residual (0: none), for noisy measurements.
    noise_std : float, array (N,) or (N, n), or None
        ``"kalman"`` only: the sensor noise's standard deviation, if known: the
        filter starts from it (None: from the model's validation RMSE, if it has
        one) and then follows the noise it measures.
    memory : float > 1, default 50
        ``"kalman"`` only: the window, in steps, of the noise statistics, and the
        inverse of the least gain.
    adaptation : {None, "rls", "sgd"}
        Beyond the paper: update the model online from closed-loop data
        (:mod:`iddc.control._adaptation`); needs a learned :class:`iddc.model.Model`.
    forgetting : float in (0.5, 1]
        RLS forgetting factor λ.
    adapt_rate : float in (0, 1)
        SGD step size (normalised units).
    chunk_size : int or None, default 1024
        At most this many agents go through each model pass together (a ``lax.map``
        over balanced chunks, :func:`iddc._local.chunked_map`), so that a pass's
        intermediates stay in cache at large N; None evaluates all agents in one
        batch. Results do not depend on it. Only a learned
        :class:`iddc.model.Model` is chunked. The default is measured
        (``benchmarks/step_latency.py --chunk-size``, this project's 2-core
        machine): with two model passes per step small chunks only add overhead
        (N = 1,000: 34 ms per step with chunks of 64, 27 ms unchunked), while at
        N = 10,000 chunks of 1,000 beat one batch (287 vs 380 ms). A learned model's
        hidden kernels are also kept transposed (one more copy of them) for the
        reverse-mode Jacobian pass, and its outputs at the origin precomputed.
    record_matrices : bool
        Record the support blocks of B, Ǧ, Ĝ and the norms ‖Ĝ‖, ‖Ǧ‖, δ_p every step
        (needed by the Theorem 2 monitor); turn off for speed at large N.
    dtype : jnp dtype, optional
        Floating dtype; default the model's (``model.dtype``) or float32.

    Examples
    --------
    >>> import iddc
    >>> plant = iddc.benchmarks.make("ring4_siso")
    >>> ctrl = iddc.IDDOTTC(plant, beta=0.5, c=-0.3)   # the exact model
    >>> ctrl.name
    'iddottc'
    """

    compiled_init = True  # Û* in its own program, shared with FeedForward

    model: Any
    beta: jax.Array
    c: jax.Array
    eps: jax.Array
    feedback: str = eqx.field(static=True)
    norm: str = eqx.field(static=True)
    alpha_grid: int = eqx.field(static=True)
    alpha_refine: int = eqx.field(static=True)
    iterations: int = eqx.field(static=True)
    rcond: jax.Array
    norm_iterations: int = eqx.field(static=True)
    compensation: str | None = eqx.field(static=True)
    residual_filter: jax.Array
    memory: jax.Array
    _prior_var: jax.Array
    adaptation: str | None = eqx.field(static=True)
    forgetting: jax.Array
    adapt_rate: jax.Array
    chunk_size: int | None = eqx.field(static=True)
    record_matrices: bool = eqx.field(static=True)
    dtype: Any = eqx.field(static=True)
    label: str = eqx.field(static=True)
    _index: jax.Array
    _mask: jax.Array
    _support: jax.Array
    _smask: jax.Array
    _degrees: jax.Array
    _lo: jax.Array
    _hi: jax.Array
    _kernels_t: tuple[jax.Array, ...] | None
    _z0: jax.Array | None

    def __init__(
        self,
        model: AgentMap,
        *,
        beta: float = 0.5,
        c: Any = -0.3,
        eps: Any = 1e-3,
        feedback: str = "predicted",
        norm: str = "global",
        alpha_grid: int = 16,
        alpha_refine: int = 6,
        iterations: int = 20,
        rcond: float = 1e-6,
        norm_iterations: int = 20,
        compensation: str | None = None,
        residual_filter: float = 0.0,
        noise_std: Any = None,
        memory: float = 50.0,
        adaptation: str | None = None,
        forgetting: float = 0.99,
        adapt_rate: float = 1e-2,
        chunk_size: int | None = 1024,
        record_matrices: bool = True,
        dtype: Any = None,
        label: str = "iddottc",
    ) -> None:
        for attr in ("graph", "n", "m", "local", "u_lower", "u_upper"):
            if not hasattr(model, attr):
                raise ParameterError(
                    f"model must provide graph, n, m, u_lower, u_upper and local(y, phi, u) "
                    f"(an iddc Model or Plant); {type(model).__name__} has no {attr!r}"
                )
        graph = model.graph
        n_agents, m = graph.n_agents, int(model.m)
        beta_v = _real(beta)
        if beta_v is None or not (np.isfinite(beta_v) and beta_v > 0):
            raise ParameterError(f"beta must be a finite number > 0 (eq. 42); got {beta!r}")
        c_arr = _real_array(c, (m,))
        if c_arr is None or not np.all((np.abs(c_arr) > 0) & (np.abs(c_arr) < 1)):
            raise ParameterError(
                f"c must be a scalar or {m} values with 0 < |c_j| < 1 (eq. 33); got {c!r}"
            )
        eps_arr = _real_array(eps, (n_agents,))
        if eps_arr is None or not np.all(np.isfinite(eps_arr) & (eps_arr > 0)):
            raise ParameterError(
                f"eps must be a scalar or ({n_agents},) array of tolerances > 0; got {eps!r}"
            )
        if feedback not in _FEEDBACK:
            raise ParameterError(f"feedback must be one of {_FEEDBACK}; got {feedback!r}")
        if norm not in _NORMS:
            raise ParameterError(f"norm must be one of {_NORMS}; got {norm!r}")
        for label_, v, low in (
            ("alpha_grid", alpha_grid, 2),
            ("alpha_refine", alpha_refine, 0),
            ("iterations", iterations, 1),
            ("norm_iterations", norm_iterations, 1),
        ):
            if not isinstance(v, int | np.integer) or v < low:
                raise ParameterError(f"{label_} must be an integer >= {low}; got {v!r}")
        for name_, v, interval in (
            ("rcond", rcond, "(0, 1)"),
            ("forgetting", forgetting, "(0.5, 1]"),
            ("adapt_rate", adapt_rate, "(0, 1)"),
        ):
            if _real(v) is None:
                raise ParameterError(f"{name_} must lie in {interval}; got {v!r}")
        if not (0 < rcond < 1):
            raise ParameterError(f"rcond must lie in (0, 1); got {rcond!r}")
        if compensation not in (None, "residual", "kalman"):
            raise ParameterError(
                f"compensation must be None, 'residual' or 'kalman'; got {compensation!r}"
            )
        if _real(memory) is None or not memory > 1:
            raise ParameterError(f"memory must be a number > 1 (steps); got {memory!r}")
        dt = jnp.dtype(dtype or getattr(model, "dtype", None) or jnp.float32)
        # the bias filter's starting noise level: the user's, else the fit's residuals
        prior_var = prior_variance(model, noise_std, n_agents, int(model.n), dt)
        if _real(residual_filter) is None or not (0.0 <= residual_filter < 1.0):
            raise ParameterError(f"residual_filter must lie in [0, 1); got {residual_filter!r}")
        check_adaptation(adaptation, model, forgetting, adapt_rate)
        if chunk_size is not None and (
            not isinstance(chunk_size, int | np.integer) or chunk_size < 1
        ):
            raise ParameterError(f"chunk_size must be None or an integer >= 1; got {chunk_size!r}")
        self.model = model
        self.beta = hyper(beta_v)
        self.dtype = dt
        self.c = jnp.asarray(c_arr.astype(self.dtype))  # cast on the host: no compiled op
        self.eps = jnp.asarray(eps_arr.astype(self.dtype))
        self.feedback = feedback
        self.norm = norm
        self.alpha_grid = int(alpha_grid)
        self.alpha_refine = int(alpha_refine)
        self.iterations = int(iterations)
        self.rcond = hyper(rcond)
        self.norm_iterations = int(norm_iterations)
        self.compensation = compensation
        self.residual_filter = hyper(residual_filter)
        self.memory = hyper(memory)
        self._prior_var = prior_var
        self.adaptation = adaptation
        self.forgetting = hyper(forgetting)
        self.adapt_rate = hyper(adapt_rate)
        self.chunk_size = None if chunk_size is None else int(chunk_size)
        self.record_matrices = bool(record_matrices)
        self.label = label
        # device arrays, not numpy: a jitted step takes them as arguments, and numpy
        # ones would be copied to the device on every call
        dt = self.dtype
        self._index = jnp.asarray(graph.neighbour_index)
        self._mask = jnp.asarray(graph.neighbour_mask)
        self._support = jnp.asarray(graph.support_index)
        self._smask = jnp.asarray(graph.support_mask)
        self._degrees = jnp.asarray(np.asarray(graph.in_degrees).astype(dt))
        self._lo = jnp.asarray(np.asarray(model.u_lower, dtype=float).astype(dt))
        self._hi = jnp.asarray(np.asarray(model.u_upper, dtype=float).astype(dt))

        # a learned model's hidden kernels, transposed once, for the reverse-mode pass
        # (recomputed in the step when SGD adapts them)
        from ...model._agentwise import agent_form

        form = agent_form(model) if adaptation != "sgd" else None
        self._kernels_t = None if form is None else form.kernels_t
        # and the network at the origin, z(v(0)), a constant unless the model adapts
        self._z0 = None
        if form is not None and adaptation is None:
            from ...model._network import origin_outputs

            mask = jnp.asarray(model.regressor_mask())
            self._z0 = origin_outputs(
                model.params, model.x_mean, model.x_scale, mask, model.activation
            )

    # ----------------------------------------------------------------- presets
    @classmethod
    def paper(cls, model: AgentMap, **overrides: Any) -> IDDOTTC:
        """Everything as the paper: predicted timing, spectral norm (global)."""
        kwargs: dict[str, Any] = {"feedback": "predicted", "norm": "global"}
        kwargs.update(overrides)
        return cls(model, **kwargs)

    @classmethod
    def plus(cls, model: AgentMap, **overrides: Any) -> IDDOTTC:
        """The recommended law: the paper's, with measured feedback and the
        noise-aware, offset-free bias filter (``compensation="kalman"``, memory 50
        steps, :mod:`iddc.control._estimator`): the model error's bias is removed, the sample's
        noise is kept out of the input as far as the data say it is noise.

        Chosen by ``benchmarks/choose_plus.py`` (every suite plant × noise 0, 1,
        5 % of the reference range, and a plant change at 1 % × 2 seeds; the table
        is in ``benchmarks/results/choose_plus.md``) as the candidate whose worst
        ratio to the best candidate of each cell is least (1.59, against 1.82 for
        memory 25, 2.19 for 100, 4.43 for the earlier preset, a residual filtered at
        0.8, and 39.6 for :meth:`paper`). Against the paper's law it is 3.4–25×
        better without noise and 1.3–3.7× after the plant change, and within 7 %
        of it at 1 and 5 % noise (better on most plants); the earlier preset was
        up to 3.5× worse than the paper under noise.
        """
        kwargs: dict[str, Any] = {
            "feedback": "measured",
            "norm": "global",
            "compensation": "kalman",
            "label": "plus",
        }
        kwargs.update(overrides)
        return cls(model, **kwargs)

    # ---------------------------------------------------------------- protocol
    @property
    def name(self) -> str:
        return self.label

    @property
    def n_inputs(self) -> int:
        return int(self.model.m)

    def local(self, y: jax.Array, phi: jax.Array, u: jax.Array) -> jax.Array:
        """The (fitted) model's local map in the controller's dtype."""
        return self.model.local(y, phi, u).astype(self.dtype)

    def _local_of(self, state: IDDOTTCState) -> Any:
        """The local map of the model as adapted so far (the fitted one when off)."""
        model = adapted_model(self.adaptation, self.model, state.adapt)
        return lambda y, phi, u: model.local(y, phi, u).astype(self.dtype)

    def _per_agent(self, state: IDDOTTCState, work: Any, *args: Any, reverse: bool = False) -> Any:
        """``work(fn, *args)`` on all agents, in chunks of ``chunk_size`` when the model
        has an agent-wise form (every leaf of ``args`` has a leading axis N).

        ``reverse``: ``work`` differentiates ``fn`` in reverse mode only; a learned
        model then pulls back through its transposed kernels (faster; no JVP).
        """
        from ...model._agentwise import agent_form

        n_agents = self.model.graph.n_agents
        model = adapted_model(self.adaptation, self.model, state.adapt)
        # the transposed kernels are computed here (unused ones compile away) only when
        # SGD adapts the hidden layers, z(v(0)) only when the model adapts
        form = agent_form(model, self._kernels_t, self._z0)
        if form is None:  # a plant or another local map: plain autodiff, no chunks
            return work(self._local_of(state), *args)
        leaves = (form.leaves, form.kernels_t) if reverse else form.leaves
        fc = form.fn_reverse if reverse else form.fn
        dt = self.dtype

        def chunk(lv: Any, *a: Any) -> Any:
            return work(lambda y, phi, u: fc(lv, y, phi, u).astype(dt), *a)

        if self.chunk_size is None or n_agents <= self.chunk_size:
            return chunk(leaves, *args)
        return chunked_map(chunk, n_agents, self.chunk_size, leaves, *args)

    def _arrays(self) -> tuple[jax.Array, ...]:
        return self._index, self._mask, self._support, self._smask, self._lo, self._hi

    def initial_gain(self) -> jax.Array:
        """``B(0) = B(1) = ΛA ⊗ I_{m×n} + C`` (33), (35) as support blocks (N, S, m, n)."""
        return initial_gain(
            self.c,
            self._degrees,
            self._smask,
            self.model.m,
            self.model.n,
        )

    def init(self, reference: Any, y0: Any) -> IDDOTTCState:
        ref = jnp.asarray(reference, self.dtype)
        # Û* (32) in a program of its own, shared with every controller of this model
        u_star = reference_input_of(
            self.model, ref, self._lo, self._hi, self._index, self._mask, self.iterations
        )[0]
        return _initial_state(self, ref, jnp.asarray(y0, self.dtype), u_star)

    def _state0(self, ref: jax.Array, y0: jax.Array, u_star: jax.Array) -> IDDOTTCState:
        dt = self.dtype
        support = self._support
        n_agents, n = y0.shape
        m, s = self.model.m, support.shape[1]
        b0 = self.initial_gain()
        zeros_g = jnp.zeros((n_agents, s, n, n), dt)
        zn = jnp.zeros((n_agents,), dt)
        zb = jnp.zeros((n_agents,), bool)
        return IDDOTTCState(
            k=jnp.asarray(0, jnp.int32),
            reference=ref,
            u_star=u_star,
            y_prev=y0,
            u_prev=jnp.zeros((n_agents, m), dt),
            e_prev=jnp.zeros_like(y0),
            e_prev2=jnp.zeros_like(y0),
            b_prev=b0,
            b_prev2=b0,
            g_prev=zeros_g,
            g_prev2=zeros_g,
            g_check=zeros_g,
            norm_vector=jnp.ones((n_agents, n), dt),
            alpha=jnp.zeros((n_agents, n), dt),
            g_hat_norm=jnp.asarray(jnp.nan, dt),
            g_check_norm=jnp.asarray(jnp.nan, dt),
            delta_p=jnp.asarray(jnp.nan, dt),
            gain_norm=zn,
            cond=zn,
            ill_conditioned=zb,
            frozen=zb,
            saturated=zb,
            y_hat=y0,
            residual=jnp.zeros_like(y0),
            estimator=estimator_init(
                y0, self._prior_var, jnp.minimum(PRIOR_SAMPLES / self.memory, 1.0),
            ),
            u_star_prev=u_star[0],
            adapt=adapt_init(self.adaptation, self.model),
        )

    def step(self, state: IDDOTTCState, obs: Observation) -> tuple[jax.Array, IDDOTTCState]:
        fn = self._local_of(state)
        index, mask, support, smask, lo, hi = self._arrays()
        k = state.k
        ref = state.reference
        y = jnp.asarray(obs.y, self.dtype)
        y_star = ref[k]
        nb = lambda Y: gather_neighbours(index, mask, Y)  # noqa: E731

        # Model pass 1 (ALGORITHM.md §4.3): along the line from x̂*(k−1) to x(k−1), the
        # directional derivatives h(α_g) = ∇f̂(ẑ(α_g)) · d of (49) at the Chebyshev nodes,
        # and the prediction (34) Ŷ(k) = f̂(x(k−1)) as one more point of the same pass.
        x_prev = Regressor(state.y_prev, nb(state.y_prev), state.u_prev)
        r_prev = ref[jnp.maximum(k - 1, 0)]
        x_star_prev = Regressor(r_prev, nb(r_prev), state.u_star_prev)
        d = g_hat_tangent(state.e_prev, state.b_prev, support, smask, index, mask)
        nodes = chebyshev_nodes(self.alpha_grid, self.dtype)

        def nodes_work(f: Any, xs: Any, xp: Any, dd: Any) -> Any:
            h, fx = residuals_at_nodes(f, Regressor(*xs), Regressor(*xp), Regressor(*dd), nodes)
            return jnp.moveaxis(h, 0, 1), fx  # agents first, for the chunks

        h_nodes, f_prev = self._per_agent(
            state, nodes_work, tuple(x_star_prev), tuple(x_prev), tuple(d)
        )
        # at k = 0 the preset y(0) is known
        y_hat = jnp.where(k >= 1, f_prev, y)

        # §6 residual compensation: r̄(k) from y(k) − f̂(x(k−1)). The predicted timing
        # uses r̄(k−1), both in (32) and to correct the prediction ŷ(k) itself.
        residual = state.residual
        estimator = state.estimator
        y_law = y  # what the law reads as y(k): ỹ(k) with the Kalman compensation
        if self.compensation == "residual":
            residual = jnp.where(
                k >= 1,
                filtered_residual(y, f_prev, state.residual, obs.valid, self.residual_filter),
                state.residual,
            )
        elif self.compensation == "kalman":
            # the bias filter on z(k) = y(k) − f̂(x(k−1)); the filtered output
            # ỹ(k) = f̂(x(k−1)) + d̂(k) replaces y(k) as the law's feedback and in (49)
            # (a lost sample: the prediction with d̂(k−1)); E(k) and the regressors
            # stay measured, as in the paper
            ok = jnp.broadcast_to((obs.valid & (k >= 1))[:, None], y.shape)
            estimator = estimator_update(
                state.estimator, y - f_prev, ok, memory=self.memory
            )
            residual = jnp.where(k >= 1, estimator.d, state.residual)
            y_law = jnp.where(k >= 1, f_prev + residual, y)
        if self.compensation is not None:  # the prediction with the estimate of k − 1
            y_hat = jnp.where(k >= 1, f_prev + state.residual, y)
        r_used = residual if self.feedback == "measured" else state.residual
        y_fb = y_law if self.feedback == "measured" else y_hat

        # (39), (40), (49): α̂(k−1) against Y(k) (measured mode, and k−1 = 0) or Ŷ(k),
        # on the nodes' interpolant (no model pass).
        use_meas = (self.feedback == "measured") | (k == 1)
        target_err = jnp.where(use_meas, y_law, y_hat) - y_star
        alpha = search_alpha(
            target_err[None] - jnp.moveaxis(h_nodes, 1, 0), nodes, self.alpha_refine
        )

        # (32) online when compensating or adapting; (43): Û(k); the midpoint ž(k) of (44).
        u_star_k = state.u_star[k]
        if self.compensation is not None or self.adaptation is not None:
            # (32) again, online: against y*(k+1) − r̄ and/or with the adapted model
            u_star_k = compensated_reference_input(
                fn, y_star, ref[k + 1], r_used, u_star_k, lo, hi, index, mask,
                iterations=max(5, self.iterations // 2),
            )  # fmt: skip
        u_pred = predicted_input(
            u_star_k, state.b_prev, state.e_prev, state.b_prev2, state.e_prev2,
            support, smask, lo, hi,
        )  # fmt: skip
        x_star_k = Regressor(y_star, nb(y_star), u_star_k)
        x_k = Regressor(y_fb, nb(y_fb), u_pred)
        z_mid = midpoint(x_star_k, x_k)

        # Model pass 2: the Jacobian rows at α̂ (37), (41) and F̌ at the midpoint (44).
        def rows_work(f: Any, xs: Any, xp: Any, dd: Any, b: Any, te: Any, al: Any, mk: Any,
                      zm: Any) -> Any:  # fmt: skip
            return rows_at_alpha(
                f, Regressor(*xs), Regressor(*xp), Regressor(*dd), b, te, al, mk,
                extra=Regressor(*zm),
            )  # fmt: skip

        g_new, _, jac_mid = self._per_agent(
            state, rows_work, tuple(x_star_prev), tuple(x_prev), tuple(d), state.b_prev,
            target_err, alpha, mask, tuple(z_mid), reverse=True,
        )  # fmt: skip
        have_g = k >= 1
        g_prev = jnp.where(have_g, g_new, state.g_prev)
        g_prev2 = jnp.where(have_g, state.g_prev, state.g_prev2)
        nan = jnp.asarray(jnp.nan, self.dtype)
        g_hat_norm = delta_p = nan
        if self.record_matrices:  # monitor series (diagnostics only; off for speed)
            g_hat_norm, _ = matrix_norm(
                g_new, support, smask, self.norm, v0=state.norm_vector,
                iterations=self.norm_iterations,
            )  # fmt: skip
            delta_p, _ = matrix_norm(
                g_new - state.g_check, support, smask, self.norm, v0=state.norm_vector,
                iterations=self.norm_iterations,
            )  # fmt: skip

        # (42): Ǧ(k); (47): B(k) from F̌ at the midpoint.
        g_check, pv = contraction_target(
            g_prev, g_prev2, state.e_prev, self.beta, support, smask, norm=self.norm,
            v0=state.norm_vector, iterations=self.norm_iterations,
        )  # fmt: skip
        b_new, cond, ill = gain(jac_mid, g_check, rcond=self.rcond)

        # III-D: freeze B_i while the last measured ‖e_i‖ < ε_i (k − 1 ≥ 2).
        e_norm_prev = jnp.linalg.norm(state.e_prev, axis=1)
        b_new, frozen = freeze_gain(b_new, state.b_prev, e_norm_prev, self.eps, k >= 3)
        designing = k >= 2
        b = jnp.where(designing, b_new, self.initial_gain())
        g_check = jnp.where(designing, g_check, jnp.zeros_like(g_check))

        # (33), (35), (48): the control.
        u, saturated = control_input(u_star_k, b, y_fb - y_star, support, smask, lo, hi)

        # §6 online adaptation on the sample (x(k−1), y(k)), used from step k + 1 on.
        adapt = state.adapt
        if self.adaptation is not None:
            new_adapt = adapt_update(
                self.adaptation, self.model, state.adapt, tuple(x_prev), y,
                obs.valid & (k >= 1), forgetting=self.forgetting, rate=self.adapt_rate,
            )  # fmt: skip
            adapt = jax.tree_util.tree_map(
                lambda a, b: jnp.where(k >= 1, a, b), new_adapt, state.adapt
            )

        g_check_norm = nan
        if self.record_matrices:
            g_check_norm = matrix_norm(
                g_check, support, smask, self.norm, v0=pv, iterations=self.norm_iterations
            )[0]
        new = IDDOTTCState(
            k=k + 1,
            reference=ref,
            u_star=state.u_star,
            y_prev=y,
            u_prev=u,
            e_prev=y - y_star,
            e_prev2=state.e_prev,
            b_prev=b,
            b_prev2=state.b_prev,
            g_prev=g_prev,
            g_prev2=g_prev2,
            g_check=g_check,
            norm_vector=jnp.where(designing, pv, state.norm_vector),
            alpha=jnp.where(have_g, alpha, 0.0),
            g_hat_norm=jnp.where(have_g, g_hat_norm, nan),
            g_check_norm=jnp.where(designing, g_check_norm, nan),
            delta_p=jnp.where(k >= 3, delta_p, nan),
            gain_norm=jnp.sqrt(jnp.sum(b * b, axis=(1, 2, 3))),
            cond=jnp.where(designing, cond, jnp.nan),
            ill_conditioned=designing & ill,
            frozen=designing & frozen,
            saturated=saturated,
            y_hat=y_hat,
            residual=residual,
            estimator=estimator,
            u_star_prev=u_star_k,
            adapt=adapt,
        )
        return u, new

    def diagnostics(self, state: IDDOTTCState) -> dict[str, jax.Array]:
        """Per-step series; ``*_prev`` quantities refer to step k − 1.

        ``g_hat_norm`` = ‖Ĝ(k−1)‖, ``delta_p`` = ‖Ĝ(k−1) − Ǧ(k−1)‖, ``alpha`` =
        α̂(k−1); ``g_check_norm`` = ‖Ǧ(k)‖, ``gain_norm`` = ‖B_i(k)‖_F, and (with
        ``record_matrices``) the support blocks ``gain`` = B(k), ``g_check`` = Ǧ(k),
        ``g_hat`` = Ĝ(k−1).
        """
        out = {
            "alpha_prev": state.alpha,
            "g_hat_norm_prev": state.g_hat_norm,
            "delta_p_prev": state.delta_p,
            "g_check_norm": state.g_check_norm,
            "gain_norm": state.gain_norm,
            "cond": state.cond,
            "ill_conditioned": state.ill_conditioned,
            "frozen": state.frozen,
            "saturated": state.saturated,
            "y_hat": state.y_hat,
        }
        if self.compensation == "kalman":
            out["kalman_gain"] = state.estimator.gain  # (N, n) K of the bias filter
        if self.record_matrices:
            out.update(gain=state.b_prev, g_check=state.g_check, g_hat_prev=state.g_prev)
        return out


def _real(v: Any) -> float | None:
    """``float(v)`` for a real scalar (not bool, not a string), else None."""
    if isinstance(v, bool | str | bytes) or not isinstance(
        v, int | float | np.integer | np.floating
    ):
        return None
    return float(v)


def _real_array(v: Any, shape: tuple[int, ...]) -> np.ndarray | None:
    """``v`` (a real scalar or an array of ``shape``) as a float array of ``shape``."""
    try:
        arr = np.asarray(v)
    except (TypeError, ValueError):
        return None
    if arr.dtype.kind not in "iuf" or arr.ndim > 1 or arr.size not in (1, int(np.prod(shape))):
        return None
    return np.broadcast_to(arr.astype(float), shape).copy()


@eqx.filter_jit
def _initial_state(ctrl: IDDOTTC, ref: jax.Array, y0: jax.Array, u_star: jax.Array) -> Any:
    """The state at k = 0 around a computed Û*, compiled once per controller structure."""
    return ctrl._state0(ref, y0, u_star)
