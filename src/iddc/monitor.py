"""Theorem 2 monitor (51): does the paper's sufficient condition hold along a run?

``δ_p(k) = ‖Ĝ(k) − Ǧ(k)‖`` is computable online; in simulation, with the true plant
known and differentiable, ``δ_c(k) = ‖G(k) − Ĝ(k)‖`` with G(k) of (28): the true
Jacobians at the true mean-value points between ``x_i*(k) = [y_i*; φ_i*; u_i*]``
(u* the true reference input of (10)) and the actual regressor ``x_i(k)``, row by
row (docs/algorithm.md §5). The condition is ``max(δ_c, δ_p) < β / (2(1 + β))``.
"""

from __future__ import annotations

from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ._black_box import BlackBoxPlant, untraceable
from ._errors import ParameterError
from ._lagged import refuse
from ._local import FIRST_ORDER, gather_neighbours
from ._monitor_report import Theorem2Report
from .control._solvers import bounded_root_or_min
from .control.iddottc._contraction import matrix_norm
from .control.iddottc._mean_value import Regressor, g_from_jacobians, jacobian_rows_at
from .control.iddottc._reference_input import reference_input
from .plant import Plant
from .trajectory import Trajectory

__all__ = ["Theorem2Report", "theorem2_monitor", "true_mean_value_alpha"]


def true_mean_value_alpha(
    fn: Any, x_star: Regressor, x: Regressor, *, grid: int = 32, refine: int = 30
) -> tuple[jax.Array, jax.Array]:
    """α_ij ∈ (0, 1) with ``f_ij(x) − f_ij(x*) = ∇f_ij(x* + α(x − x*)) · (x − x*)``.

    A root of the signed residual where there is one (the root nearest ½ of several,
    the controller's rule), else ``min |residual|``
    (:func:`~iddc.control._solvers.bounded_root_or_min`). Returns (α (N, n), the
    absolute residual left (N, n)).
    """
    diff = Regressor(x.y - x_star.y, x.phi - x_star.phi, x.u - x_star.u)
    lhs = fn(*x) - fn(*x_star)
    n = x.y.shape[1]

    def signed(alpha: jax.Array) -> jax.Array:
        rows = []
        for j in range(n):
            z = x_star.lerp(x, alpha[:, j])
            rows.append(jax.jvp(fn, tuple(z), tuple(diff))[1][:, j])
        return lhs - jnp.stack(rows, 1)

    def shared(a: jax.Array) -> jax.Array:  # every row at the same α: one JVP
        z = x_star.lerp(x, jnp.full(x.y.shape[:1], a, x.y.dtype))
        return lhs - jax.jvp(fn, tuple(z), tuple(diff))[1]

    return bounded_root_or_min(signed, x.y.shape, x.y.dtype, grid=grid, refine=refine,
                               shared=shared)  # fmt: skip


def applies_to(plant: Any) -> bool:
    """Whether the monitor can run on ``plant``: a JAX plant of first-order,
    time-invariant agents (Theorem 2's setting; δ_c needs the true Jacobians)."""
    return not isinstance(plant, BlackBoxPlant) and (
        getattr(plant, "lags", FIRST_ORDER) == FIRST_ORDER
        and not getattr(plant, "time_varying", False)
    )


def theorem2_monitor(
    plant: Plant, trajectory: Trajectory, *, beta: float | None = None, norm: str | None = None
) -> Theorem2Report:
    """Evaluate (51) along an IDDOTTC trajectory.

    Parameters
    ----------
    plant : the true plant of the run (JAX-differentiable; a black-box plant,
        :meth:`Plant.from_numpy`, is a PlantError, and so is a plant with lags or a
        time-varying one: Theorem 2 is stated for first-order, time-invariant agents).
    trajectory : a run of :class:`IDDOTTC` with ``record_matrices=True``.
    beta, norm : the controller's β and norm mode; by default the ones the trajectory
        recorded (:attr:`Trajectory.hyperparameters`), so nothing is restated. Given,
        they test the run against another bound (e.g. a smaller β).
    """
    if isinstance(plant, BlackBoxPlant):
        raise untraceable(
            plant, "theorem2_monitor (δ_c uses the true Jacobians)",
            "pass the same plant written with jax.numpy (iddc.Plant), or read δ_p from the "
            "trajectory's 'g_hat_prev' and 'g_check' diagnostics",
        )  # fmt: skip
    if not applies_to(plant):
        raise refuse(plant, "theorem2_monitor (Theorem 2, (51))")
    recorded = trajectory.hyperparameters
    if beta is None:
        if "beta" not in recorded:
            raise ParameterError(
                f"the trajectory of {trajectory.controller!r} records no beta (not an IDDOTTC "
                f"run, or a file from before iddc recorded hyper-parameters): pass beta="
            )
        beta = float(recorded["beta"])
    if norm is None:
        norm = str(recorded.get("norm", "global"))
    diag = trajectory.diagnostics
    for key in ("gain", "g_check", "g_hat_prev"):
        if key not in diag:
            raise ParameterError(
                f"the trajectory lacks the recorded {key!r} blocks: run IDDOTTC with "
                f"record_matrices=True to use the Theorem 2 monitor"
            )
    if not beta > 0:
        raise ParameterError(f"beta must be > 0; got {beta!r}")
    T = trajectory.steps
    g = plant.graph
    support, smask = jnp.asarray(g.support_index), jnp.asarray(g.support_mask)
    dt = jnp.asarray(diag["gain"]).dtype
    ref = jnp.asarray(trajectory.reference, dt)
    Y = jnp.asarray(trajectory.Y[:T], dt)
    U = jnp.asarray(trajectory.U, dt)
    B = jnp.asarray(diag["gain"], dt)
    G_true, no_root, ref_res = _true_g(plant, ref, Y, U, B)
    G_hat = np.full(np.shape(G_true), np.nan)
    G_hat[: T - 1] = np.asarray(diag["g_hat_prev"][1:])  # Ĝ(k) is recorded at step k + 1
    G_check = np.asarray(diag["g_check"])

    def norms(blocks: np.ndarray) -> np.ndarray:
        return np.asarray(_norms(jnp.asarray(np.nan_to_num(blocks), dt), support, smask, norm))

    k = np.arange(T)
    have_hat = k < T - 1
    designed = k >= 2
    delta_c = np.where(have_hat, norms(np.asarray(G_true) - np.nan_to_num(G_hat)), np.nan)
    delta_p = np.where(have_hat & designed, norms(np.nan_to_num(G_hat) - G_check), np.nan)
    threshold = beta / (2 * (1 + beta))
    valid = designed & have_hat
    fraction = (
        float(np.mean(np.maximum(delta_c, delta_p)[valid] < threshold)) if valid.any() else 0.0
    )
    return Theorem2Report(
        delta_c=delta_c,
        delta_p=delta_p,
        g_true_norm=norms(np.asarray(G_true)),
        g_hat_norm=np.where(have_hat, norms(np.nan_to_num(G_hat)), np.nan),
        g_check_norm=np.where(designed, norms(G_check), np.nan),
        threshold=float(threshold),
        fraction=fraction,
        no_root_fraction=float(np.mean(np.asarray(no_root))),
        reference_residual=float(ref_res),
        norm=norm,
    )


@jax.jit
def _true_g(
    plant: Plant, ref: jax.Array, Y: jax.Array, U: jax.Array, B: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """G(k) of (28) along a run (T steps), the rows without a mean-value root, and the
    residual ‖y*(k+1) − f(x*(k))‖ of the true reference input; one program per plant
    structure and horizon."""
    T = Y.shape[0]
    g = plant.graph
    index, mask = jnp.asarray(g.neighbour_index), jnp.asarray(g.neighbour_mask)
    lo, hi = jnp.asarray(plant.u_lower, ref.dtype), jnp.asarray(plant.u_upper, ref.dtype)
    u_star, _ = reference_input(plant.local, ref, lo, hi, index, mask, iterations=30)
    phi_star = jax.vmap(lambda Yk: gather_neighbours(index, mask, Yk))(ref[: T + 1])
    ref_res = jnp.linalg.norm(
        ref[1 : T + 1] - jax.vmap(plant.local)(ref[:T], phi_star[:T], u_star[:T]), axis=-1
    )

    def per_step(y_star, ph_star, us, y, u, b):  # type: ignore[no-untyped-def]
        x_star = Regressor(y_star, ph_star, us)
        x = Regressor(y, gather_neighbours(index, mask, y), u)
        alpha, resid = true_mean_value_alpha(plant.local, x_star, x)
        jac = jacobian_rows_at(plant.local, x_star, x, alpha, mask)
        scale = jnp.abs(plant.local(*x) - plant.local(*x_star)) + 1e-9
        return g_from_jacobians(jac, b), resid > 1e-4 * scale + 1e-7

    G_true, no_root = jax.vmap(per_step)(ref[:T], phi_star[:T], u_star[:T], Y, U, B)
    return G_true, no_root, jnp.max(ref_res)


@partial(jax.jit, static_argnames="norm")
def _norms(blocks: jax.Array, support: jax.Array, smask: jax.Array, norm: str) -> jax.Array:
    """The matrix norm of (42) of every step's support blocks."""
    return jax.vmap(lambda b: matrix_norm(b, support, smask, norm)[0])(blocks)
