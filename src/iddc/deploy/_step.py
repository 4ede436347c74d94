"""One agent's IDDOTTC step, from its own and its neighbours' data only.

:meth:`IDDOTTC.step <iddc.IDDOTTC.step>` computes every agent's row at once. With
``norm="local"``, row i of every quantity in it (α̂, Ĝ, Ǧ, Û, F̌, B, U, the residual of
§6) depends only on rows ``S_i = {i} ∪ N_i`` of the measured outputs, of the state
and of the reference, and on row i of the model, with one exception: the
prediction ``ŷ_j(k) = f̂_j(x_j(k−1))`` of each neighbour j (34), which row i uses in
the paper's predicted timing (in ``φ̂_i(k)`` of (44) and in the feedback of (48)).
``ŷ_j(k)`` needs ``φ_j(k−1)``, the outputs of j's own neighbours (2-hop data), so a
deployed agent does not recompute it: agent j sends it.

The batched step is reused unchanged. Agent i runs it with a *listening* view of the
model (:class:`Listening`): row i is the model itself; every other row j is the
constant ``ŷ_j(k)`` received from j. Row j of the model enters row i of the step
only through ``ŷ_j(k)`` (every other use of the model is row-separable: Jacobians,
α̂ searches, the reference-input solves), so row i of the result is the batched
controller's row i, computed from S_i data. ``tests/test_deploy.py`` checks this:
row i does not change when the rows outside S_i of the state and the measurement
are replaced by garbage, and the multi-process run reproduces the single-process
trajectory.

Not supported here: online model adaptation (``adaptation="rls"|"sgd"``) updates
the model's own parameters, which a listening view does not carry. The whole-system
diagnostics ``g_hat_norm``, ``g_check_norm`` and ``delta_p`` (a max over rows) mix
in rows an agent does not know; deployments report the per-row ones.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._local import gather_neighbours
from ..control._base import Observation

__all__ = [
    "Listening",
    "agent_step",
    "model_prediction",
    "own_prediction",
    "state_from_arrays",
    "state_to_arrays",
]


class Listening(eqx.Module):
    """Agent i's view of the model: row i is ``inner``; row j ≠ i is the constant
    ``heard[j]`` (the prediction ``ŷ_j(k)`` agent j sent).

    Satisfies the model protocol the controllers use (``graph``, ``n``, ``m``,
    ``u_lower``, ``u_upper``, ``dtype``, ``local``).
    """

    inner: Any
    own: jax.Array  # (N,) bool, True on row i only
    heard: jax.Array  # (N, n)

    @property
    def graph(self) -> Any:
        return self.inner.graph

    @property
    def n(self) -> int:
        return int(self.inner.n)

    @property
    def m(self) -> int:
        return int(self.inner.m)

    @property
    def u_lower(self) -> np.ndarray:
        return self.inner.u_lower

    @property
    def u_upper(self) -> np.ndarray:
        return self.inner.u_upper

    @property
    def dtype(self) -> Any:
        return getattr(self.inner, "dtype", None)

    def local(self, y: jax.Array, phi: jax.Array, u: jax.Array) -> jax.Array:
        out = self.inner.local(y, phi, u)
        return jnp.where(self.own[:, None], out, jnp.asarray(self.heard, out.dtype))


def check_deployable(ctrl: Any) -> None:
    """Raise ConfigError unless ``ctrl`` is an IDDOTTC that an agent can run alone."""
    from .._errors import ConfigError
    from ..control.iddottc import IDDOTTC

    if not isinstance(ctrl, IDDOTTC):
        raise ConfigError(
            f"only the paper's controller (kind: iddottc) can be deployed; got {ctrl.name!r}"
        )
    if ctrl.norm != "local":
        raise ConfigError(
            f"controller {ctrl.name!r} uses norm={ctrl.norm!r}: the global spectral norm of "
            "(42) needs every agent's data. Deploy with norm: local (docs/algorithm.md §4.5), "
            "where agent i needs only its neighbours"
        )
    if getattr(ctrl, "adaptation", None) is not None:
        raise ConfigError(
            f"controller {ctrl.name!r} adapts the model online (adaptation="
            f"{ctrl.adaptation!r}); deployed agents do not support that yet"
        )


@eqx.filter_jit
def own_prediction(ctrl: Any, state: Any, y: jax.Array) -> jax.Array:
    """``Ŷ(k) = f̂(x(k−1))`` (34) for every row; ``y(k)`` at k = 0.

    Agent i publishes its own row, which depends on ``y(k−1)`` on ``S_i`` and on its
    own ``u_i(k−1)`` only.
    """
    y = jnp.asarray(y, ctrl.dtype)
    return jnp.where(state.k >= 1, _prediction(ctrl, state.y_prev, state.u_prev), y)


def _prediction(ctrl: Any, y_prev: jax.Array, u_prev: jax.Array) -> jax.Array:
    """``f̂(y(k−1), φ(k−1), u(k−1))`` for every row, in the controller's dtype."""
    graph = ctrl.model.graph
    index, mask = jnp.asarray(graph.neighbour_index), jnp.asarray(graph.neighbour_mask)
    y_prev = jnp.asarray(y_prev, ctrl.dtype)
    u_prev = jnp.asarray(u_prev, ctrl.dtype)
    return ctrl.local(y_prev, gather_neighbours(index, mask, y_prev), u_prev)


@eqx.filter_jit
def model_prediction(ctrl: Any, y_prev: jax.Array, u_prev: jax.Array) -> jax.Array:
    """``f̂(y(k−1), φ(k−1), u(k−1))`` for every row (:func:`own_prediction`'s map): an
    agent's model-based guess of a neighbour's ``y_j(k)`` when neither j's step-k
    message nor its prediction came (the rows the agent does not hear are filled in
    by the caller)."""
    return _prediction(ctrl, y_prev, u_prev)


@eqx.filter_jit
def agent_step(
    ctrl: Any, state: Any, obs: Observation, own: jax.Array, heard: jax.Array
) -> tuple[jax.Array, Any, dict[str, jax.Array]]:
    """:meth:`IDDOTTC.step` of agent i with its neighbours' predictions as heard.

    Parameters
    ----------
    ctrl : IDDOTTC with ``norm="local"``.
    state : agent i's copy of the state; only rows on ``S_i`` matter.
    obs : ``y`` (N, n) holds agent i's own and its neighbours' measured outputs
        (other rows are never read for row i).
    own : (N,) bool, True on row i.
    heard : (N, n), row j = ``ŷ_j(k)`` as received from neighbour j.

    Returns
    -------
    (U (N, m), new state, diagnostics); agent i applies row i of U.
    """
    view = Listening(ctrl.model, own, heard)
    listening = eqx.tree_at(lambda c: c.model, ctrl, view)
    u, new = listening.step(state, obs)
    return u, new, listening.diagnostics(new)


class PackedAgent:
    """Agent i's step (:func:`agent_step`) and prediction (:func:`own_prediction`) as
    programs on a packed state (:mod:`iddc.control._packed`): the state is a few
    buffers between steps instead of about 36 arrays, and the step's input and
    diagnostics come back in one. At N = 4 in float64 that took the step from 0.41 to
    0.22–0.28 ms and the prediction from 0.08 to 0.04 ms; the numbers are the
    step's to float rounding (the deployed run equals the single-process one to
    1e-9 over 40 steps, ``tests/test_deploy.py``).

    ``state`` is packed by :meth:`pack` and looked into (NumPy, in place) by
    :meth:`unpack`, for the hand-over and the checkpoint."""

    def __init__(self, ctrl: Any, state: Any) -> None:
        from ..control._packed import ControllerPrograms

        def step(c: Any, s: Any, o: Observation, own: Any, heard: Any) -> Any:
            u, new, diag = agent_step(c, s, o, own, heard)
            return (u, diag), new

        programs = ControllerPrograms(ctrl, state)
        self._step = programs.program(step)
        self._predict = programs.program(own_prediction, advances=False)
        self._params, self.pack, self.layout = programs.params, programs.pack, programs.layout

    def unpack(self, packed: Any) -> Any:
        return self.layout.unpack_host(packed)

    def step(self, packed: Any, obs: Observation, own: Any, heard: Any) -> tuple[Any, Any, Any]:
        """``(U (N, m), diagnostics, new packed state)``, U and diagnostics as NumPy."""
        out, new = self._step(self._params, packed, obs, own, heard)
        u, diag = self._step.out_host(out)
        return u, diag, new

    def predict(self, packed: Any, y: Any) -> np.ndarray:
        """:func:`own_prediction` for every row, as NumPy."""
        return self._predict.out_host(self._predict(self._params, packed, y))


def state_to_arrays(state: Any) -> dict[str, np.ndarray]:
    """A controller state (NamedTuple of arrays, possibly nested) as flat numpy arrays."""
    leaves, _ = jax.tree_util.tree_flatten(state)
    return {f"state__{i:03d}": np.asarray(v) for i, v in enumerate(leaves)}


def state_from_arrays(arrays: dict[str, Any], like: Any) -> Any:
    """Inverse of :func:`state_to_arrays`; structure and dtypes from ``like``."""
    leaves, treedef = jax.tree_util.tree_flatten(like)
    restored = [
        jnp.asarray(arrays[f"state__{i:03d}"], dtype=jnp.asarray(ref).dtype)
        for i, ref in enumerate(leaves)
    ]
    return jax.tree_util.tree_unflatten(treedef, restored)
