"""``coupled_mimo``: three 2×2 MIMO agents with cross-coupled inputs.

Origin. Own construction after the form of the two-input two-output nonlinear
example plant of Hou & Jin, *Model Free Adaptive Control: Theory and Applications*
(CRC Press, 2013; Example 5.4 there): a rational self term, a ``sin·cos`` term and a
bilinear input term in output 1, a rational self term in output 2, and each input
acting on both outputs. Changes: the delays are removed (every delayed signal is
replaced by its current value and the delayed input terms are dropped), the
coefficients are this project's, and a saturating neighbour coupling is added.

Equations (agent i = 0..2, n = m = 2)::

    y_i1(k+1) = θ1_i y_i1² / (1 + 2 y_i1² + y_i2²) + 0.7 sin(y_i1) cos(y_i1)
                + 0.09 u_i1² + g1_i u_i1 + 0.5 u_i2 + b_i tanh(φ̄_i1)
    y_i2(k+1) = θ2_i y_i2² / (1 + 2 y_i2² + y_i1²)
                + 0.5 u_i1 + g2_i u_i2 + b_i tanh(φ̄_i2)

with ``φ̄_i = (1/d_i) Σ_{j ∈ N_i} y_j`` (per component), ``θ1 = (1.0, 0.8, 1.2)``,
``θ2 = (2.0, 1.8, 2.2)``, ``g1 = (1.2, 1.0, 1.4)``, ``g2 = (1.0, 1.2, 0.9)``,
``b = (0.3, 0.2, 0.25)``.

Graph: ``Graph.ring_with_chords(3, [(0, 1)])``: agent i receives ``y_{i-1}``, agent
0 also ``y_1``.

Boxes: ``D_u = [-1.5, 1.5]²``, ``D_y = [-5, 5]²``. Every state term is bounded
(``|θ y²/(1 + 2y² + …)| <= θ/2``, ``|0.7 sin cos| <= 0.35``, ``|tanh| <= 1``), so
``|y_i1(k+1)| <= 4.3`` and ``|y_i2(k+1)| <= 4.0`` for any input in ``D_u``: ``D_y``
is invariant.

Assumption A2: the input matrix ``∂f_i/∂u_i = [[g1_i + 0.18 u_i1, 0.5], [0.5, g2_i]]``
has determinant ``>= (1.0 - 0.27) · 0.9 - 0.25 > 0.4`` on ``D_u``: invertible.

Default reference: ``y*_i1(k) = 0.6 sin(2πk/80 + 2πi/3)`` and
``y*_i2(k) = ±0.4``, a square wave of period 120 steps advanced by 20 i steps. The
exact reference input stays inside ``D_u``.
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

THETA1 = np.array([1.0, 0.8, 1.2])
THETA2 = np.array([2.0, 1.8, 2.2])
G1 = np.array([1.2, 1.0, 1.4])
G2 = np.array([1.0, 1.2, 0.9])
B = np.array([0.3, 0.2, 0.25])
U_MAX = 1.5
Y_MAX = 5.0

INFO = BenchmarkInfo(
    name="coupled_mimo",
    description="3 agents with 2x2 cross-coupled nonlinear dynamics after the MIMO example "
    "of Hou & Jin's MFAC book, delays removed, neighbour coupling (own construction)",
    n_agents=3,
    n=2,
    m=2,
    c=-0.4,
    steps=300,
    options=("noise_std",),
)


@jax.jit  # one compiled computation instead of many eager ops
def _local(y: jax.Array, phi: jax.Array, u: jax.Array, prm: dict) -> jax.Array:
    th1, th2, g1, g2, b, d = as_dtype(y, *(prm[k] for k in _NAMES))
    y1, y2 = y[:, 0], y[:, 1]
    u1, u2 = u[:, 0], u[:, 1]
    h = jnp.tanh(neighbour_mean(phi, d))
    f1 = (
        th1 * y1**2 / (1 + 2 * y1**2 + y2**2)
        + 0.7 * jnp.sin(y1) * jnp.cos(y1)
        + 0.09 * u1**2
        + g1 * u1
        + 0.5 * u2
        + b * h[:, 0]
    )
    f2 = th2 * y2**2 / (1 + 2 * y2**2 + y1**2) + 0.5 * u1 + g2 * u2 + b * h[:, 1]
    return jnp.stack([f1, f2], axis=1)


_NAMES = ("theta1", "theta2", "g1", "g2", "b", "degrees")


def make(*, noise_std: float = 0.0) -> Plant:
    """The ``coupled_mimo`` plant.

    ``y_i1⁺ = θ1_i y_i1²/(1+2y_i1²+y_i2²) + 0.7 sin y_i1 cos y_i1 + 0.09 u_i1² + g1_i u_i1
    + 0.5 u_i2 + b_i tanh φ̄_i1``, ``y_i2⁺ = θ2_i y_i2²/(1+2y_i2²+y_i1²) + 0.5 u_i1 + g2_i u_i2
    + b_i tanh φ̄_i2``, three agents on ``Graph.ring_with_chords(3, [(0, 1)])``,
    ``D_u = [-1.5, 1.5]²``, ``D_y = [-5, 5]²`` (see the module docstring). Default
    reference: a sine in output 1 and a square wave in output 2 per agent. Origin: own
    construction after the MIMO example of Hou & Jin's MFAC book, delays removed.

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
    >>> p.step(p.y0, np.zeros((3, 2))).tolist()
    [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0]]
    """
    graph = Graph.ring_with_chords(3, [(0, 1)])

    values = (THETA1, THETA2, G1, G2, B, degrees_of(graph.in_degrees))
    prm = dict(zip(_NAMES, values, strict=True))
    return suite_plant(
        INFO, graph, _local, u_max=U_MAX, y_max=Y_MAX, noise_std=noise_std, params=prm
    )


def default_reference(steps: int, *, noise_std: float = 0.0) -> np.ndarray:
    """A sine in output 1 and a square wave in output 2, shape (steps + 2, 3, 2).

    Examples
    --------
    >>> default_reference(10)[0].round(3).tolist()
    [[0.0, 0.4], [0.52, 0.4], [-0.52, 0.4]]
    """
    del noise_std  # a plant option; the reference does not depend on it
    first = reference.sine(steps, 3, 1, amplitude=0.6, period=80.0, phase_step=2 * np.pi / 3)
    second = reference.square(steps, 3, 1, amplitude=0.4, period=120.0, phase_step=20.0)
    return np.concatenate([first, second], axis=2)
