"""``underactuated``: four agents with two outputs and one input each (m < n).

Equations (agent i = 0..3, n = 2, m = 1, own construction)::

    y_i1(k+1) = a_i tanh(y_i1) + b_i tanh(φ̄_i1) + g_i (1 + 0.2 tanh²(y_i2)) u_i
    y_i2(k+1) = λ_i y_i2 + κ_i tanh(y_i1) + ε sin(u_i) + c_i tanh(φ̄_i2)

with ``φ̄_i = (1/d_i) Σ_{j ∈ N_i} y_j`` (per component), ``a = (0.5, 0.4, 0.6, 0.45)``,
``b = (0.2, 0.3, 0.25, 0.15)``, ``g = (1.0, 0.9, 1.1, 0.8)``,
``λ = (0.7, 0.6, 0.75, 0.65)``, ``κ = (0.3, 0.25, 0.2, 0.35)``, ``ε = 0.2``,
``c = (0.1, 0.1, 0.1, 0.1)``.

Graph: ``Graph.circulant(4, [1, 3])``, a bidirectional ring (agent i receives
``y_{i-1}`` and ``y_{i+1}``).

Boxes: ``D_u = [-1, 1]``, ``D_y = [-2.5, 2.5]²``. ``|y_i1(k+1)| <= a_i + b_i + 1.2 g_i
<= 2.22`` and ``|y_i2(k+1)| <= λ_i |y_i2| + κ_i + ε + c_i``, which stays below 2.5
whenever ``|y_i2| <= 2.5`` (``(κ_i + ε + c_i) / (1 - λ_i) <= 2``): ``D_y`` is
invariant under any input in ``D_u``.

Assumption A2: ``∂f_i/∂u_i = [g_i (1 + 0.2 tanh² y_i2), ε cos u_i]ᵀ`` has norm
``>= g_i >= 0.8``: rank 1 = m.

What is reachable. With one input, the outputs agent i can reach at step k + 1 form
the curve ``{f_i(y_i, φ_i, u) : u ∈ D_u}``, so a reference for both outputs is in
general *not* trackable and the least-squares gain (47) can only find a
compromise. The first output is trackable whenever
``|y*_i1(k+1) - a_i tanh y*_i1(k) - b_i tanh φ̄*_i1(k)| <= g_i (1 + 0.2 tanh² y*_i2(k))``;
the second then follows its own stable dynamics (``|λ_i| < 1``).

Default reference: ``y*_i1(k) = 0.7 sin(2πk/60 + iπ/2)``, and ``y*_i2`` is the
response of the second output when the first follows ``y*_i1`` exactly (the input
``u*`` solves the first equation in closed form; ``y*_i2(0) = 0``). The default
reference is therefore exactly trackable in *both* outputs, with ``|u*| < 0.6``.

Origin: own construction for this project.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import reference
from ..graph import Graph
from ..plant import Plant
from ._common import BenchmarkInfo, as_dtype, degrees_of, neighbour_mean, suite_plant

__all__ = ["INFO", "default_reference", "make"]

A = np.array([0.5, 0.4, 0.6, 0.45])
B = np.array([0.2, 0.3, 0.25, 0.15])
G = np.array([1.0, 0.9, 1.1, 0.8])
LAM = np.array([0.7, 0.6, 0.75, 0.65])
KAPPA = np.array([0.3, 0.25, 0.2, 0.35])
EPS = np.full(4, 0.2)
C = np.full(4, 0.1)
U_MAX = 1.0
Y_MAX = 2.5

INFO = BenchmarkInfo(
    name="underactuated",
    description="4 agents with 2 outputs and 1 input each on a bidirectional ring "
    "(own construction)",
    n_agents=4,
    n=2,
    m=1,
    c=-0.3,
    steps=300,
    options=("noise_std",),
)


def _graph() -> Graph:
    return Graph.circulant(4, [1, 3])


def _dynamics(xp: ModuleType, y: Any, h: Any, u: Any, p: tuple[Any, ...]) -> Any:
    """Both output equations; ``h`` is the neighbour mean (N, 2), ``u`` is (N,)."""
    a, b, g, lam, kappa, eps, c = p
    y1, y2 = y[:, 0], y[:, 1]
    f1 = a * xp.tanh(y1) + b * xp.tanh(h[:, 0]) + g * (1 + 0.2 * xp.tanh(y2) ** 2) * u
    f2 = lam * y2 + kappa * xp.tanh(y1) + eps * xp.sin(u) + c * xp.tanh(h[:, 1])
    return xp.stack([f1, f2], axis=1)


@jax.jit  # one compiled computation instead of many eager ops
def _local(y: jax.Array, phi: jax.Array, u: jax.Array, prm: dict) -> jax.Array:
    p = as_dtype(y, *prm["dynamics"])
    (d,) = as_dtype(y, prm["degrees"])
    return _dynamics(jnp, y, neighbour_mean(phi, d), u[:, 0], p)


def make(*, noise_std: float = 0.0) -> Plant:
    """The ``underactuated`` plant.

    ``y_i1⁺ = a_i tanh y_i1 + b_i tanh φ̄_i1 + g_i (1 + 0.2 tanh² y_i2) u_i``,
    ``y_i2⁺ = λ_i y_i2 + κ_i tanh y_i1 + 0.2 sin u_i + 0.1 tanh φ̄_i2``, four agents on
    ``Graph.circulant(4, [1, 3])``, ``D_u = [-1, 1]``, ``D_y = [-2.5, 2.5]²`` (see the
    module docstring for what is reachable). Default reference: a sine in output 1 and
    the matching response of output 2, reachable in both. Origin: own construction.

    Parameters
    ----------
    noise_std : float or array_like of shape (2,)
        Standard deviation of the additive measurement noise.

    Returns
    -------
    Plant

    Examples
    --------
    >>> p = make()
    >>> (p.n, p.m), p.step(p.y0, np.ones((4, 1))).shape
    ((2, 1), (4, 2))
    """
    graph = _graph()

    prm = {"dynamics": (A, B, G, LAM, KAPPA, EPS, C), "degrees": degrees_of(graph.in_degrees)}
    return suite_plant(
        INFO, graph, _local, u_max=U_MAX, y_max=Y_MAX, noise_std=noise_std, params=prm
    )


def default_reference(steps: int, *, noise_std: float = 0.0) -> np.ndarray:
    """A sine in output 1 and the matching response of output 2, shape (steps + 2, 4, 2).

    ``y*_i1(k) = 0.7 sin(2πk/60 + iπ/2)``; ``y*_i2`` is computed step by step from
    ``y*_i2(0) = 0`` with the input that makes the first output exact, so the whole
    reference is reachable (see the module docstring).

    Examples
    --------
    >>> r = default_reference(20)
    >>> r.shape, r[0, :, 1].tolist()
    ((22, 4, 2), [0.0, 0.0, 0.0, 0.0])
    """
    del noise_std  # a plant option; the reference does not depend on it
    first = reference.sine(steps, 4, 1, amplitude=0.7, period=60.0, phase_step=np.pi / 2)
    graph = _graph()
    weights = graph.laplacian_weights  # row i averages the neighbours (N = 4: dense is fine)
    p = (A, B, G, LAM, KAPPA, EPS, C)
    ref = np.zeros((steps + 2, 4, 2))
    ref[:, :, 0] = first[:, :, 0]
    for k in range(steps + 1):
        y, h = ref[k], weights @ ref[k]
        u = (ref[k + 1, :, 0] - A * np.tanh(y[:, 0]) - B * np.tanh(h[:, 0])) / (
            G * (1 + 0.2 * np.tanh(y[:, 1]) ** 2)
        )
        ref[k + 1, :, 1] = _dynamics(np, y, h, u, p)[:, 1]
    return ref
