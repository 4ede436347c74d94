"""IDDOTTC: the paper's indirect data-driven output trajectory-tracking controller.

:meth:`IDDOTTC.step` is one step of docs/algorithm.md §4 (the paper's Section
III-B to III-D), its stages in the paper's order, each one call:

====  ======================  ===============================  ==================
§     stage                   function                         paper
====  ======================  ===============================  ==================
4.1   reference input         :func:`reference_input` (init)   (32)
4.2   prediction              :func:`~._passes.nodes_pass`     (34), (36)
4.3   steps k = 0, 1          :func:`initial_gain`             (33), (35)
4.4   α̂ and Ĝ                 :func:`search_alpha`,            (37), (39)–(41),
                              :func:`~._passes.rows_pass`      (49), (50)
4.5   desired contraction     :func:`contraction_target`       (42)
4.6   predicted input,        :func:`predicted_input`,         (43), (44)
      midpoint Jacobians      :func:`midpoint` (F̌ in pass 2)
4.7   gain                    :func:`gain`                     (45)–(47)
4.8   tolerance check         :func:`freeze_gain`              III-D
4.7   control                 :func:`control_input`            (48)
====  ======================  ===============================  ==================

The model is evaluated in two batched passes (:mod:`._passes`): pass 1 gives the
prediction and the derivatives α̂'s search needs; pass 2 the Jacobian rows at α̂
and, at the same time, F̌ at the midpoint ž(k), so the point of (43), (44) is formed
before Ĝ is. The beyond-the-paper switches (docs/algorithm.md §6) enter after the
prediction (:func:`~._compensation.compensate`, (32) again online) and at the end
(online adaptation).

Timing (docs/algorithm.md §4.2). ``step`` is called with the measured ``y(k)``.
With ``feedback="predicted"`` (the paper) the input U(k) is computed as if in the
interval (k−1, k), before y(k) is known: it uses ``Ŷ(k) = f̂(x(k−1))`` and Ĝ(k−1)
is estimated against ``Ŷ(k)`` (49), except Ĝ(0), which (39) estimates against the
measured Y(1). With ``feedback="measured"`` y(k) is used in place of ``Ŷ(k)``.

Departures from the paper, each also stated where it happens:
- the predicted input Û(k) of (43) is clipped to D_u (the applied input is);
- the gain solve (47) is Tikhonov-filtered so that a rank-deficient ``F̌_{i,u}``
  (A4 failing) gives a bounded gain and a flag, never NaN.

The tolerance check of III-D freezes ``B_i`` on the latest measured error
``e_i(k−1)`` in both timing modes, which is the paper's rule.

Agents of order (n_y, n_u) (lags; for (1, 1) this is the paper exactly, the same
program). At step k the past regressor h(k) = [y(k−1), ..., y(k−n_y+1); φ(k−1),
..., φ(k−n_y+1); u(k−1), ..., u(k−n_u+1)] is known (measured outputs, the inputs
applied, :mod:`iddc.control._history`), and f̂ is used bound at it, f̂(y, φ, u; h(k))
(``model.at(h(k))``), a first-order map of x = (y, φ, u). Every Jacobian, segment
and solve is over x only; the known entries are shared by the actual and the
reference regressor of the same step. The equations that change:

1. (34), (36), (49), (37), (41), (50): Ŷ(k) = f̂(x(k−1); h(k−1)); α̂(k−1) and the
   rows of Ĝ(k−1) on the segment from x̂*(k−1) to x(k−1) of f̂(·; h(k−1)).
2. (44)–(47): F̌ = ∂f̂(ž(k); h(k)), the midpoint Jacobians of the map bound at
   step k's past (model pass 2 is then split: one pass per bound map).
3. (32'), in ``init``: û*(k) = argmin ‖y*(k+1) − f̂(x*(k, u); h*(k, u))‖ with the
   reference's own past, y*(k−1), ..., (y*(−j) = y*(0)) and every past input equal
   to u (quasi-steady; exact for a constant reference at steady state). Online
   (§6, compensation) (32) is solved bound at h(k).
4. §6 online adaptation: the sample (x(k−1), y(k)) of the model bound at h(k−1).
   Before the start Y(−j) = y(0), U(−j) = 0.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp

from ..._local import AgentMap
from .._adaptation import adapt_init, adapt_update, adapted_model
from .._base import Controller, Observation, hyper
from .._estimator import PRIOR_SAMPLES, estimator_init, prior_variance
from .._history import bound_map, history_init, history_push
from .._solvers import chebyshev_nodes
from ._compensation import BIAS_FILTERS, compensate, compensated_reference_input
from ._contraction import contraction_target
from ._diagnostics import IDDOTTCDiagnostics, diagnose
from ._gain import gain, initial_gain, midpoint, predicted_input, weight_by_confidence
from ._law import control_input, freeze_gain
from ._mean_value import Regressor, g_hat_tangent, search_alpha
from ._options import check_dtype, check_options
from ._passes import ModelPasses, nodes_pass, rows_pass, with_fast_path
from ._reference_input import reference_input_of
from ._state import Box, IDDOTTCState, Topology

__all__ = ["IDDOTTC", "IDDOTTCDiagnostics", "IDDOTTCState"]

class IDDOTTC(Controller):
    """The paper's controller (docs/algorithm.md §4), batched over agents.

    Parameters
    ----------
    model : AgentMap
        The learned model f̂ (:class:`iddc.model.Model`) or any object with
        ``graph``, ``n``, ``m``, ``u_lower``, ``u_upper`` and ``local(y, φ, u)`` (a
        :class:`iddc.Plant` gives the exact-model case). A model of order
        (n_y, n_u) (``lags``, with ``context_of`` and ``at(h, k)``) is used bound at
        each step's known past (the extension to lags above).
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
        data) or the decentralised block-row ∞-norm (docs/algorithm.md §4.5).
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
        Lanczos (Golub–Kahan) steps for the spectral norm of (42) when N·n > 64
        (dense SVD below), warm-started from the previous step's Ritz vector; 20
        steps are accurate to ~1e-6 from a cold start on random block-sparse
        matrices (60 power-iteration steps, the earlier method: ~3e-4).
    compensation : {None, "residual", "kalman", "trend"}
        Beyond the paper: subtract the one-step model error from the target of (32)
        (:mod:`._compensation`). In the predicted timing the estimate of step k−1 is
        used (y(k) is not yet known); in measured timing that of k. ``"residual"``:
        the last measured error, low-pass filtered by ``residual_filter``.
        ``"kalman"``: a bias Kalman filter whose gain follows the noise and drift
        it measures (:mod:`iddc.control._estimator`); the filtered output ỹ(k) then stands in
        for the measurement as the law's feedback and in (49) (E(k) and the
        regressors stay measured; a lost sample's held value is replaced by ỹ(k)
        there too). ``"trend"``: the same filter whose bank also
        holds drifting-bias (α–β) members, (32) solved against the bias it
        predicts for k + 1.
    residual_filter : float in [0, 1)
        First-order filter of the residual (0: none), for noisy measurements.
    noise_std : float, array (N,) or (N, n), or None
        With the bias filter only: the sensor noise's standard deviation, if
        known: the filter starts from it (None: from the model's validation RMSE, if it has
        one) and then follows the noise it measures.
    memory : float > 1, default 50
        With the bias filter only: the window, in steps, of the noise
        statistics, and the inverse of the least gain.
    noise_weight : float > 0 or None
        With the bias filter only, beyond the paper: κ, each error's feedback in
        B(k) weighted by ``min(1, κ K)``, K the gain the filter chose for that output
        (:func:`._gain.weight_by_confidence`): where the model error is mostly
        noise the law leans towards the feed-forward Û*, which takes in no noise.
        None: off (the gain of (47) as designed).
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
        :class:`iddc.model.Model` is chunked (:mod:`._passes`). The default is measured
        (``benchmarks/step_latency.py --chunk-size``, this project's 2-core
        machine): with two model passes per step small chunks only add overhead
        (N = 1,000: 34 ms per step with chunks of 64, 27 ms unchunked), while at
        N = 10,000 chunks of 1,000 beat one batch (287 vs 380 ms). A learned ``model``
        keeps its fast path (``Model.with_fast_path``).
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
    noise_weight: jax.Array | None
    _prior_var: jax.Array
    adaptation: str | None = eqx.field(static=True)
    forgetting: jax.Array
    adapt_rate: jax.Array
    chunk_size: int | None = eqx.field(static=True)
    record_matrices: bool = eqx.field(static=True)
    dtype: Any = eqx.field(static=True)
    label: str = eqx.field(static=True)
    topology: Topology
    box: Box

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
        noise_weight: float | None = None,
        adaptation: str | None = None,
        forgetting: float = 0.99,
        adapt_rate: float = 1e-2,
        chunk_size: int | None = 1024,
        record_matrices: bool = True,
        dtype: Any = None,
        label: str = "iddottc",
    ) -> None:
        beta_v, c_arr, eps_arr = check_options(
            model, beta=beta, c=c, eps=eps, feedback=feedback, norm=norm,
            alpha_grid=alpha_grid, alpha_refine=alpha_refine, iterations=iterations,
            rcond=rcond, norm_iterations=norm_iterations, compensation=compensation,
            residual_filter=residual_filter, memory=memory, noise_weight=noise_weight,
            adaptation=adaptation, forgetting=forgetting, adapt_rate=adapt_rate,
            chunk_size=chunk_size,
        )  # fmt: skip
        dt = check_dtype(dtype or getattr(model, "dtype", None) or jnp.float32)
        # the bias filter's starting noise level: the user's, else the fit's residuals
        prior_var = prior_variance(model, noise_std, model.graph.n_agents, int(model.n), dt)
        self.model = with_fast_path(model, adaptation)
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
        self.noise_weight = None if noise_weight is None else hyper(noise_weight)
        self._prior_var = prior_var
        self.adaptation = adaptation
        self.forgetting = hyper(forgetting)
        self.adapt_rate = hyper(adapt_rate)
        self.chunk_size = None if chunk_size is None else int(chunk_size)
        self.record_matrices = bool(record_matrices)
        self.label = label
        self.topology = Topology.of(model.graph, self.dtype)
        self.box = Box.of(model, self.dtype)

    # ----------------------------------------------------------------- presets
    @classmethod
    def paper(cls, model: AgentMap, **overrides: Any) -> IDDOTTC:
        """Everything as the paper: predicted timing, spectral norm (global)."""
        kwargs: dict[str, Any] = {"feedback": "predicted", "norm": "global"}
        kwargs.update(overrides)
        return cls(model, **kwargs)

    @classmethod
    def plus(cls, model: AgentMap, **overrides: Any) -> IDDOTTC:
        """The recommended law: the paper's, with measured feedback, the noise-aware,
        offset-free bias filter with drifting-bias members (``compensation="trend"``,
        memory 25 steps, :mod:`iddc.control._estimator`), a faster contraction
        (β = 3, ‖Ǧ‖ ≤ 1/4) and each error's feedback weighted by the filter's trust
        in it (``noise_weight=8``): the model error's bias and its drift are
        removed, and where the data say the one-step error is noise the law leans
        towards the feed-forward, which takes none of it in.

        Chosen by ``benchmarks/choose_plus.py`` over every suite plant × noise 0, 1,
        5 % of the reference's range, and a plant change at 1 %, × 2 seeds, and the
        MFAC book's Examples 4.1 and 4.2 on a first-order and a NARX model × 3 seeds
        (the table is in ``benchmarks/results/choose_plus.md``), as the candidate
        whose worst ratio to the best candidate of each cell is least: 1.36, against
        1.44 and 1.80 with κ = 16 and 4, 2.85 unweighted (the previous preset), 9.38
        for the level-only filter and 522 for :meth:`paper`.
        """
        kwargs: dict[str, Any] = {"feedback": "measured", "norm": "global", "beta": 3.0,
                                  "compensation": "trend", "memory": 25.0,
                                  "noise_weight": 8.0, "label": "plus"}  # fmt: skip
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

    def initial_gain(self) -> jax.Array:
        """``B(0) = B(1) = ΛA ⊗ I_{m×n} + C`` (33), (35) as support blocks (N, S, m, n)."""
        return initial_gain(self.c, self.topology, self.model.m, self.model.n)

    def init(self, reference: Any, y0: Any) -> IDDOTTCState:
        ref = jnp.asarray(reference, self.dtype)
        # Û* (32) in a program of its own, shared with every controller of this model
        top, box = self.topology, self.box
        plain = self.model.replace(fast=None) if getattr(self.model, "fast", None) else self.model
        u_star = reference_input_of(plain, ref, box.lo, box.hi, top.index, top.mask,
                                    self.iterations)[0]  # fmt: skip
        return _initial_state(self, ref, jnp.asarray(y0, self.dtype), u_star)

    def _state0(self, ref: jax.Array, y0: jax.Array, u_star: jax.Array) -> IDDOTTCState:
        n_agents, n = y0.shape
        b0 = self.initial_gain()
        zeros_g = jnp.zeros((n_agents, self.topology.support.shape[1], n, n), self.dtype)
        prior_weight = jnp.minimum(PRIOR_SAMPLES / self.memory, 1.0)
        return IDDOTTCState(
            k=jnp.asarray(0, jnp.int32), reference=ref, u_star=u_star, y_prev=y0,
            u_prev=jnp.zeros((n_agents, self.model.m), self.dtype),
            e_prev=jnp.zeros_like(y0), e_prev2=jnp.zeros_like(y0), b_prev=b0, b_prev2=b0,
            g_prev=zeros_g, g_prev2=zeros_g, g_check=zeros_g,
            norm_vector=jnp.ones((n_agents, n), self.dtype),
            residual=jnp.zeros_like(y0),
            estimator=estimator_init(y0, self._prior_var, prior_weight,
                                     trend=self.compensation == "trend"),
            u_star_prev=u_star[0], adapt=adapt_init(self.adaptation, self.model),
            diagnostics=IDDOTTCDiagnostics.initial(y0),
            past=history_init(self.model, y0, self.dtype),
        )  # fmt: skip

    def step(self, state: IDDOTTCState, obs: Observation) -> tuple[jax.Array, IDDOTTCState]:
        top, box, dt = self.topology, self.box, self.dtype
        k, ref = state.k, state.reference
        y, y_star = jnp.asarray(obs.y, dt), ref[k]
        fitted = adapted_model(self.adaptation, self.model, state.adapt)
        # lags: f̂ bound at the past of step k−1 (Ŷ(k), α̂, Ĝ(k−1)) and of step k (F̌, Û*)
        past = history_push(state.past, state.y_prev, state.u_prev)
        if past is None:  # first order: the model itself
            model, model_k, sampled = ModelPasses(fitted, self.chunk_size, dt), None, self.model
        else:
            k_prev = jnp.maximum(k - 1, 0)
            model = ModelPasses(bound_map(fitted, state.past, k_prev), self.chunk_size, dt)
            model_k = ModelPasses(bound_map(fitted, past, k), self.chunk_size, dt)
            sampled = bound_map(self.model, state.past, k_prev)  # the sample x(k−1) -> y(k)
        measured = self.feedback == "measured"

        # §4.1 (32): the reference input Û*(k), solved ahead for the horizon in init
        u_star_k = state.u_star[k]

        # §4.2 (34), (36): the prediction Ŷ(k) = f̂(x(k−1)) (at k = 0 the preset y(0)).
        # Model pass 1 also takes (49)'s directional derivatives at the Chebyshev nodes
        # on the line from x̂*(k−1) to x(k−1), along d = [E; E_φ; B E](k−1) (§4.4).
        r_prev = ref[jnp.maximum(k - 1, 0)]
        x_star_prev = Regressor(r_prev, top.neighbours(r_prev), state.u_star_prev)
        x_prev = Regressor(state.y_prev, top.neighbours(state.y_prev), state.u_prev)
        d = g_hat_tangent(state.e_prev, state.b_prev, top)
        nodes = chebyshev_nodes(self.alpha_grid, dt)
        h_nodes, f_prev = nodes_pass(model, x_star_prev, x_prev, d, nodes)
        y_hat = jnp.where(k >= 1, f_prev, y)
        # §6: the model error's bias; the predicted timing uses its estimate of k − 1
        comp = compensate(
            self.compensation, k, y, y_hat, f_prev, obs.valid, state.residual,
            state.estimator, residual_filter=self.residual_filter, memory=self.memory,
        )  # fmt: skip
        y_hat, y_law = comp.y_hat, comp.y_law
        y_fb = y_law if measured else y_hat  # what the law feeds back as Y(k)
        if self.compensation is not None or self.adaptation is not None:
            # §6: (32) again, online, against y*(k+1) − r̄ and/or with the adapted model
            r_used = comp.residual if measured else state.residual
            u_star_k = compensated_reference_input(
                (model if model_k is None else model_k).local, y_star, ref[k + 1], r_used,
                u_star_k, top, box, iterations=max(5, self.iterations // 2),
            )  # fmt: skip

        # §4.3 (33), (35): at k = 0, 1 the law uses the initial gain B(0) = B(1)
        designing = k >= 2
        b_initial = self.initial_gain()

        # §4.4 (39), (40), (49): α̂(k−1) against Y(k) (measured mode, and k − 1 = 0) or
        # Ŷ(k), on the nodes' interpolant (no model pass) ...
        target_err = jnp.where(measured | (k == 1), y_law, y_hat) - y_star
        alpha = search_alpha(target_err[None] - h_nodes, nodes, self.alpha_refine)
        # ... then (37), (41), (50): Ĝ(k−1) from the Jacobian rows at α̂, in model pass 2,
        # which also takes F̌ at the midpoint ž(k) of (44) (§4.6): Û(k) (43), ž(k) first.
        u_pred = predicted_input(
            u_star_k, state.b_prev, state.e_prev, state.b_prev2, state.e_prev2, top, box
        )
        x_star_k = Regressor(y_star, top.neighbours(y_star), u_star_k)
        z_mid = midpoint(x_star_k, Regressor(y_fb, top.neighbours(y_fb), u_pred))
        g_new, jac_mid = rows_pass(
            model, x_star_prev, x_prev, d, state.b_prev, target_err, alpha, top.mask, z_mid,
            model_k,
        )
        have_g = k >= 1
        g_prev = jnp.where(have_g, g_new, state.g_prev)
        g_prev2 = jnp.where(have_g, state.g_prev, state.g_prev2)

        # §4.5 (42): the desired contraction Ǧ(k)
        g_check, pv = contraction_target(
            g_prev, g_prev2, state.e_prev, self.beta, top, norm=self.norm,
            v0=state.norm_vector, iterations=self.norm_iterations,
        )  # fmt: skip

        # §4.7 (45)–(47): the gain B(k) from F̌ at ž(k) (§4.6, from pass 2)
        b_new, cond, ill = gain(jac_mid, g_check, rcond=self.rcond)
        if self.noise_weight is not None:  # beyond the paper: by the filter's trust
            b_new = weight_by_confidence(b_new, comp.estimator.gain, top, self.noise_weight)
        # §4.8 (III-D): agent i keeps B_i(k−1) while its last measured ‖e_i‖ < ε_i
        e_norm_prev = jnp.linalg.norm(state.e_prev, axis=1)
        b_new, frozen = freeze_gain(b_new, state.b_prev, e_norm_prev, self.eps, k >= 3)
        b = jnp.where(designing, b_new, b_initial)
        g_check = jnp.where(designing, g_check, jnp.zeros_like(g_check))
        # §4.7 (48) (and (33), (35) at k < 2): the control, clipped to D_u
        u, saturated = control_input(u_star_k, b, y_fb - y_star, top, box)

        # §6 online adaptation on the sample (x(k−1), y(k)), used from step k + 1 on
        adapt = state.adapt
        if self.adaptation is not None:
            new_adapt = adapt_update(
                self.adaptation, sampled, state.adapt, tuple(x_prev), y,
                obs.valid & (k >= 1), forgetting=self.forgetting, rate=self.adapt_rate,
            )  # fmt: skip
            adapt = jax.tree_util.tree_map(
                lambda a, b: jnp.where(k >= 1, a, b), new_adapt, state.adapt
            )

        diagnostics = diagnose(
            self, state, k, alpha, g_new, g_check, pv, b, cond, ill, frozen, saturated, y_hat
        )
        new = IDDOTTCState(
            k=k + 1, reference=ref, u_star=state.u_star, y_prev=comp.y_kept, u_prev=u,
            e_prev=comp.y_kept - y_star, e_prev2=state.e_prev, b_prev=b, b_prev2=state.b_prev,
            g_prev=g_prev, g_prev2=g_prev2, g_check=g_check,
            norm_vector=jnp.where(designing, pv, state.norm_vector),
            residual=comp.residual, estimator=comp.estimator, u_star_prev=u_star_k,
            adapt=adapt, diagnostics=diagnostics, past=past,
        )  # fmt: skip
        return u, new

    def diagnostics(self, state: IDDOTTCState) -> dict[str, jax.Array]:
        """Per-step series (``state.diagnostics`` and, with ``record_matrices``, the
        support blocks ``gain`` = B(k), ``g_check`` = Ǧ(k), ``g_hat_prev`` = Ĝ(k−1)).

        ``g_hat_norm_prev`` = ‖Ĝ(k−1)‖, ``delta_p_prev`` = ‖Ĝ(k−1) − Ǧ(k−1)‖,
        ``alpha_prev`` = α̂(k−1); ``g_check_norm`` = ‖Ǧ(k)‖, ``gain_norm`` = ‖B_i(k)‖_F.
        """
        diag = state.diagnostics
        out = {
            "alpha_prev": diag.alpha,
            "g_hat_norm_prev": diag.g_hat_norm,
            "delta_p_prev": diag.delta_p,
            "g_check_norm": diag.g_check_norm,
            "gain_norm": diag.gain_norm,
            "cond": diag.cond,
            "ill_conditioned": diag.ill_conditioned,
            "frozen": diag.frozen,
            "saturated": diag.saturated,
            "y_hat": diag.y_hat,
        }
        if self.compensation in BIAS_FILTERS:
            out["kalman_gain"] = state.estimator.gain  # (N, n) K of the bias filter
        if self.record_matrices:
            out.update(gain=state.b_prev, g_check=state.g_check, g_hat_prev=state.g_prev)
        return out


@eqx.filter_jit
def _initial_state(ctrl: IDDOTTC, ref: jax.Array, y0: jax.Array, u_star: jax.Array) -> Any:
    """The state at k = 0 around a computed Û*, compiled once per controller structure."""
    return ctrl._state0(ref, y0, u_star)
