"""The controller interface shared by the paper's law and every baseline.

A controller is an immutable :class:`equinox.Module` holding hyper-parameters (and,
where it uses one, a model). It is driven through two pure functions:

``init(reference, y0) -> state``
    ``reference`` is the whole reference ``Y*`` of shape (T + 2, N, n), known in
    advance (so a controller may precompute, e.g. ``Û*`` for the horizon), and
    ``y0`` the first measured output (N, n).
``step(state, obs) -> (U, state)``
    ``obs`` carries the step index ``k`` and the measured output ``y(k)``; the
    result is the input ``U(k)`` (N, m), already inside ``D_u``, and the new state.

States are immutable pytrees (NamedTuples) so that ``step`` can be jitted and the
runner, :func:`iddc.simulate`, drives any controller the same way. ``diagnostics``
picks from a state the per-step series that the runner records (gain norms,
monitor quantities, flags).
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["Controller", "Observation", "hyper"]


class Observation(NamedTuple):
    """What the controller receives at step k.

    ``k``: scalar int array; ``y``: measured output ``y(k)`` (N, n); ``valid``: (N,)
    bool, False where a measurement was missing or non-finite (the runner then
    passes the last valid value in ``y``).
    """

    k: jax.Array
    y: jax.Array
    valid: jax.Array


class Controller(eqx.Module):
    """Abstract controller: ``init(reference, y0) -> state``, ``step(state, obs)``."""

    #: True when ``init`` is built of compiled programs of its own: the runner then
    #: calls it as it is instead of compiling it whole, so that controllers sharing
    #: such a program (Û* (32) of one model) share its compilation too.
    compiled_init: ClassVar[bool] = False

    @property
    @abc.abstractmethod
    def name(self) -> str:
        """Short name used in tables and file names."""

    @property
    @abc.abstractmethod
    def n_inputs(self) -> int:
        """m, the input dimension per agent."""

    @abc.abstractmethod
    def init(self, reference: jax.Array, y0: jax.Array) -> Any:
        """Initial state for a run against ``reference`` (T + 2, N, n)."""

    @abc.abstractmethod
    def step(self, state: Any, obs: Observation) -> tuple[jax.Array, Any]:
        """Input ``U(k)`` (N, m) in ``D_u`` and the next state."""

    def diagnostics(self, state: Any) -> dict[str, jax.Array]:
        """Per-step series to record from the state after a step (default: none)."""
        return {}


def hyper(value: float) -> jax.Array:
    """A numeric hyper-parameter as a controller leaf: a weakly typed 0-d array.

    Static fields are for what changes the program (sizes, modes, layouts). A value
    such as β or a PID gain is a traced leaf instead, so controllers that differ only
    in such values share compiled code (and can be vmapped over); weakly typed, so it
    takes the dtype of the arrays it meets, exactly as a Python float would.
    """
    return jnp.asarray(float(value))


def as_reference_array(reference: Any, dtype: Any) -> jax.Array:
    """The reference as a JAX array of the controller's dtype."""
    return jnp.asarray(reference, dtype=dtype)
