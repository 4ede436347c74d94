"""``ring4_siso``: four heterogeneous saturating SISO agents on a ring with a chord.

Equations (agent i = 0..3, n = m = 1, own construction)::

    y_i(k+1) = a_i tanh(y_i) + b_i tanh(φ̄_i) + g_i (1 + 0.3 tanh²(y_i)) u_i,
    φ̄_i = (1/d_i) Σ_{j ∈ N_i} y_j,

with ``a = (0.5, 0.6, 0.4, 0.55)``, ``b = (0.3, 0.25, 0.35, 0.2)``,
``g = (1.0, 0.8, 1.2, 0.9)``.

Graph: :meth:`Graph.ring_with_chords(4) <iddc.Graph.ring_with_chords>`; agent i
receives ``y_{i-1}`` and agent 0 also ``y_2``.

Boxes: ``D_u = [-1, 1]``, ``D_y = [-3, 3]``. Since
``|y_i(k+1)| <= a_i + b_i + 1.3 g_i <= 2.51`` for every ``y`` and every ``u ∈ D_u``,
``D_y`` is invariant: any input sequence in ``D_u`` keeps the outputs in ``D_y``.

Assumptions: A1 (smooth), A2 (``∂f_i/∂u_i = g_i (1 + 0.3 tanh² y_i) >= 0.8``),
A3 (the ring is strongly connected), ``f_i(0, 0, 0) = 0``.

Default reference: ``y*_i(k) = 0.8 sin(2πk/50 + iπ/2)`` (per-agent phase offsets).
The reference input that tracks it exactly stays within ``|u| < 0.6``, inside
``D_u``. Origin: own construction for this project.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import reference
from ..graph import Graph
from ..plant import Plant
from ._common import BenchmarkInfo, as_dtype, degrees_of, neighbour_mean, suite_plant

__all__ = ["INFO", "default_reference", "make"]

A = np.array([0.5, 0.6, 0.4, 0.55])
B = np.array([0.3, 0.25, 0.35, 0.2])
G = np.array([1.0, 0.8, 1.2, 0.9])
U_MAX = 1.0
Y_MAX = 3.0

INFO = BenchmarkInfo(
    name="ring4_siso",
    description="4 heterogeneous saturating SISO agents, directed ring with a chord "
    "(own construction)",
    n_agents=4,
    n=1,
    m=1,
    c=-0.3,
    steps=300,
    options=("noise_std",),
)


@jax.jit  # one compiled computation instead of many eager ops
def _local(y: jax.Array, phi: jax.Array, u: jax.Array, prm: dict) -> jax.Array:
    a, b, g, d = as_dtype(y, prm["a"], prm["b"], prm["g"], prm["degrees"])
    t = jnp.tanh(y)
    return a * t + b * jnp.tanh(neighbour_mean(phi, d)) + g * (1 + 0.3 * t**2) * u


def make(*, noise_std: float = 0.0) -> Plant:
    """The ``ring4_siso`` plant.

    ``y_i(k+1) = a_i tanh(y_i) + b_i tanh(φ̄_i) + g_i (1 + 0.3 tanh²(y_i)) u_i`` with
    ``φ̄_i`` the mean of the neighbours' outputs, on ``Graph.ring_with_chords(4)``;
    ``D_u = [-1, 1]``, ``D_y = [-3, 3]`` (see the module docstring). Default reference:
    ``0.8 sin(2πk/50 + iπ/2)``. Origin: own construction.

    Parameters
    ----------
    noise_std : float
        Standard deviation of the additive measurement noise.

    Returns
    -------
    Plant

    Examples
    --------
    >>> p = make()
    >>> p.step(p.y0, np.full((4, 1), 0.5)).shape
    (4, 1)
    """
    graph = Graph.ring_with_chords(4)

    prm = {"a": A[:, None], "b": B[:, None], "g": G[:, None],
           "degrees": degrees_of(graph.in_degrees)}  # fmt: skip
    return suite_plant(
        INFO, graph, _local, u_max=U_MAX, y_max=Y_MAX, noise_std=noise_std, params=prm
    )


def default_reference(steps: int, *, noise_std: float = 0.0) -> np.ndarray:
    """``y*_i(k) = 0.8 sin(2πk/50 + iπ/2)``, shape (steps + 2, 4, 1).

    Examples
    --------
    >>> default_reference(10).shape
    (12, 4, 1)
    """
    del noise_std  # a plant option; the reference does not depend on it
    return reference.sine(steps, 4, 1, amplitude=0.8, period=50.0, phase_step=np.pi / 2)
