"""``formation``: six planar vehicles keeping a moving hexagon.

Equations (agent i = 0..5, output ``p_i ∈ R²`` the position, input ``u_i ∈ R²``,
own construction)::

    p_i(k+1) = p_i + T_s [ v_max,i R(θ_i) tanh(u_i) − λ p_i + κ tanh(p̄_i − p_i) ]
    p̄_i = (1/d_i) Σ_{j ∈ N_i} p_j

``tanh`` acts per component. The actuator is a saturating velocity command
``v_max,i tanh(u_i)`` misaligned by the angle ``θ_i`` (``R(θ)`` the rotation by θ);
``−λ p_i`` is a weak leak (a drag towards the origin, as of a tether) that makes the
open loop bounded (without it a constant input would drive the vehicle away for
ever); ``κ tanh(p̄_i − p_i)`` is a weak saturating attraction to the neighbours'
mean position. ``T_s = 0.2``, ``λ = 0.25``, ``κ = 0.1``,
``v_max = (1.0, 0.9, 1.1, 0.95, 1.05, 1.0)``,
``θ = (0, 5, −5, 10, −10, 3)`` degrees.

Graph: ``Graph.ring_with_chords(6, [(0, 3), (2, 5), (4, 1)])``: agent i receives
``p_{i-1}``; agents 0, 2 and 4 also receive ``p_3``, ``p_5`` and ``p_1``.

Boxes: ``D_u = [-2, 2]²``, ``D_y = [-6, 6]²``. Per component
``|p_i(k+1)| <= (1 − T_s λ) |p_i| + T_s (κ + v_max,i (|cos θ_i| + |sin θ_i|) tanh 2)
<= 0.95 |p_i| + 0.255``, which stays below 6 whenever ``|p_i| <= 6``: ``D_y`` is
invariant under any input in ``D_u``.

Assumption A2: ``∂f_i/∂u_i = T_s v_max,i R(θ_i) diag(1 − tanh² u_i)`` is invertible on
``D_u`` (smallest singular value ``>= 0.2 · 0.9 · (1 − tanh² 2) > 0.01``).

Default reference: a translating hexagon, ``p*_i(k) = c(k) + o_i`` with offsets
``o_i = (cos(iπ/3), sin(iπ/3))`` and the common centre
``c(k) = (cos(2πk/400), sin(2πk/400))``. The exact reference input stays within
``|u| < 0.75``.

Origin: own construction for this project (a kinematic formation-keeping
task of the kind common in the multi-agent literature).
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

T_S = 0.2
LEAK = 0.25
KAPPA = 0.1
V_MAX = np.array([1.0, 0.9, 1.1, 0.95, 1.05, 1.0])
THETA = np.deg2rad([0.0, 5.0, -5.0, 10.0, -10.0, 3.0])
U_MAX = 2.0
Y_MAX = 6.0
RADIUS = 1.0  # hexagon offsets
CENTRE_RADIUS = 1.0
PERIOD = 400.0

INFO = BenchmarkInfo(
    name="formation",
    description="6 planar vehicles with saturating misaligned velocity actuators keeping a "
    "moving hexagon (own construction)",
    n_agents=6,
    n=2,
    m=2,
    c=-0.9,
    steps=400,
    options=("noise_std",),
)



@jax.jit  # one compiled computation instead of many eager ops
def _local(y: jax.Array, phi: jax.Array, u: jax.Array, prm: dict) -> jax.Array:
    k, d = as_dtype(y, prm["gain"], prm["degrees"])
    v = jnp.einsum("irc,ic->ir", k, jnp.tanh(u))
    pull = jnp.tanh(neighbour_mean(phi, d) - y)
    return y + T_S * (v - LEAK * y + KAPPA * pull)


def make(*, noise_std: float = 0.0) -> Plant:
    """The ``formation`` plant.

    ``p_i(k+1) = p_i + T_s [v_max,i R(θ_i) tanh(u_i) − λ p_i + κ tanh(p̄_i − p_i)]``,
    six agents on ``Graph.ring_with_chords(6, [(0, 3), (2, 5), (4, 1)])``,
    ``D_u = [-2, 2]²``, ``D_y = [-6, 6]²`` (see the module docstring). Default
    reference: a hexagon of radius 1 whose centre circles the origin. Origin: own
    construction.

    Parameters
    ----------
    noise_std : float or array_like of shape (2,)
        Standard deviation of the additive position-measurement noise.

    Returns
    -------
    Plant

    Examples
    --------
    >>> p = make()
    >>> float(np.abs(p.step(p.y0, np.zeros((6, 2)))).max())
    0.0
    """
    graph = Graph.ring_with_chords(6, [(0, 3), (2, 5), (4, 1)])
    rot = np.stack(
        [np.stack([np.cos(THETA), -np.sin(THETA)], 1), np.stack([np.sin(THETA), np.cos(THETA)], 1)],
        axis=1,
    )  # (N, 2, 2), rot[i] = R(θ_i)
    prm = {"gain": V_MAX[:, None, None] * rot, "degrees": degrees_of(graph.in_degrees)}
    return suite_plant(
        INFO, graph, _local, u_max=U_MAX, y_max=Y_MAX, noise_std=noise_std, params=prm
    )


def default_reference(steps: int, *, noise_std: float = 0.0) -> np.ndarray:
    """A hexagon of radius 1 whose centre circles the origin once in 400 steps.

    Returns shape (steps + 2, 6, 2); ``ref[k, i] = c(k) + o_i`` (module docstring).

    Examples
    --------
    >>> r = default_reference(400)
    >>> r[0, 0].tolist(), r[100, 3].round(6).tolist()
    ([2.0, 0.0], [-1.0, 1.0])
    """
    del noise_std  # a plant option; the reference does not depend on it
    centre = reference.sine(
        steps, 1, 2, amplitude=CENTRE_RADIUS, period=PERIOD, phase=[np.pi / 2, 0.0]
    )
    angle = np.arange(6) * np.pi / 3
    offsets = RADIUS * np.stack([np.cos(angle), np.sin(angle)], axis=1)  # (6, 2)
    return centre + offsets[None]
