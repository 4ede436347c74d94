"""``mfac_net_siso``: the classic MFAC SISO plant made a five-agent network.

Origin. The single plant ``y(k+1) = y(k) / (1 + y(k)²) + u(k)³`` is Example 3 of
Narendra & Parthasarathy (IEEE Trans. Neural Networks, 1990) and a standard test
plant in Hou & Jin, *Model Free Adaptive Control: Theory and Applications* (CRC
Press, 2013). The network version below is an own construction for this project.

Equations (agent i = 0..4, n = m = 1)::

    y_i(k+1) = y_i / (1 + y_i²) + b_i φ̄_i / (1 + φ̄_i²) + g_i (u_i³ + γ u_i),
    φ̄_i = (1/d_i) Σ_{j ∈ N_i} y_j,

with ``b = (0.4, 0.3, 0.5, 0.35, 0.45)``, ``g = (1.0, 0.8, 1.2, 0.9, 1.1)`` and
``γ = 0.3`` by default.

Departure from the book plant: ``∂(u³)/∂u = 3u²`` vanishes at ``u = 0``, so the
book plant violates Assumption A2 (``rank ∂f/∂u = m``) there. The linear term
``γ u`` (``γ > 0``) restores A2: ``∂f_i/∂u_i = g_i (3u_i² + γ) >= 0.8 γ``.

Graph: ``Graph.ring_with_chords(5, [(0, 2), (3, 0)])``: agent i receives
``y_{i-1}``; agent 0 also receives ``y_2`` and agent 3 also ``y_0``.

Boxes: ``D_u = [-1.5, 1.5]`` and ``D_y = [-Y, Y]`` with
``Y = ceil(1 + max b / 2 + max g · (1.5³ + 1.5 γ))``, which is 6 for the default γ.
Since ``|y/(1+y²)| <= 1/2`` for every y, ``|y_i(k+1)| <= 1/2 + b_i/2 + g_i (1.5³ + 1.5 γ)
< Y``: ``D_y`` is invariant under any input in ``D_u``.

Default reference: the MFAC-book-like square wave ``y*_i(k) = ±0.5`` switching every
50 steps (period 100), the same for every agent; the exact reference input stays
within ``|u| < 1``.
"""

from __future__ import annotations

from numbers import Real

import jax
import numpy as np

from .. import reference
from .._errors import ParameterError
from ..graph import Graph
from ..plant import Plant
from ._common import BenchmarkInfo, as_dtype, degrees_of, neighbour_mean, suite_plant

__all__ = ["INFO", "default_reference", "make"]

B = np.array([0.4, 0.3, 0.5, 0.35, 0.45])
G = np.array([1.0, 0.8, 1.2, 0.9, 1.1])
U_MAX = 1.5

INFO = BenchmarkInfo(
    name="mfac_net_siso",
    description="y(k+1) = y/(1+y²) + u³ (Narendra & Parthasarathy 1990; Hou & Jin's MFAC "
    "book) as 5 coupled agents, plus γu to keep A2 (own construction)",
    n_agents=5,
    n=1,
    m=1,
    c=-0.5,
    steps=400,
    options=("noise_std", "gamma"),
)


def _y_max(gamma: float) -> float:
    return float(np.ceil(1.0 + 0.5 * B.max() + G.max() * (U_MAX**3 + U_MAX * gamma)))


@jax.jit  # one compiled computation instead of many eager ops
def _local(y: jax.Array, phi: jax.Array, u: jax.Array, prm: dict) -> jax.Array:
    b, g, gamma, d = as_dtype(y, prm["b"], prm["g"], prm["gamma"], prm["degrees"])
    h = neighbour_mean(phi, d)
    return y / (1 + y**2) + b * h / (1 + h**2) + g * (u**3 + gamma * u)


def make(*, noise_std: float = 0.0, gamma: float = 0.3) -> Plant:
    """The ``mfac_net_siso`` plant.

    ``y_i(k+1) = y_i/(1+y_i²) + b_i φ̄_i/(1+φ̄_i²) + g_i (u_i³ + γ u_i)``, five agents on
    ``Graph.ring_with_chords(5, [(0, 2), (3, 0)])``, ``D_u = [-1.5, 1.5]``; ``D_y`` is
    ``[-6, 6]`` for the default γ (see the module docstring). Default reference: a
    ±0.5 square wave of period 100. Origin: Narendra & Parthasarathy (1990) / Hou & Jin
    (2013) for the single plant; the network and the γu term are own construction.

    Parameters
    ----------
    noise_std : float
        Standard deviation of the additive measurement noise.
    gamma : float
        Coefficient γ > 0 of the linear input term that keeps Assumption A2 at u = 0
        (the book plant has γ = 0).

    Returns
    -------
    Plant

    Examples
    --------
    >>> p = make(gamma=0.5)
    >>> np.asarray(p.step(p.y0, np.ones((5, 1))), dtype=float).ravel().round(3).tolist()
    [1.5, 1.2, 1.8, 1.35, 1.65]
    """
    if isinstance(gamma, bool) or not isinstance(gamma, Real) or not 0 < gamma < np.inf:
        raise ParameterError(
            f"gamma must be a finite real > 0 (gamma = 0 violates Assumption A2 at u = 0); "
            f"got {gamma!r}"
        )
    gamma = float(gamma)
    graph = Graph.ring_with_chords(5, [(0, 2), (3, 0)])

    prm = {"b": B[:, None], "g": G[:, None], "gamma": gamma,
           "degrees": degrees_of(graph.in_degrees)}  # fmt: skip
    return suite_plant(
        INFO, graph, _local, u_max=U_MAX, y_max=_y_max(gamma), noise_std=noise_std, params=prm
    )


def default_reference(steps: int, *, noise_std: float = 0.0, gamma: float = 0.3) -> np.ndarray:
    """The square wave ``y*_i(k) = ±0.5`` of period 100 steps, shape (steps + 2, 5, 1).

    Examples
    --------
    >>> default_reference(100)[[0, 49, 50], 0, 0].tolist()
    [0.5, 0.5, -0.5]
    """
    del noise_std, gamma  # plant options; the reference does not depend on them
    return reference.square(steps, 5, 1, amplitude=0.5, period=100.0)
