"""``scalable_ring``: N two-output agents on a circulant graph, for speed benchmarks.

Equations (agent i = 0..N-1, n = m = 2, own construction)::

    y_i1(k+1) = a1_i tanh(y_i1) + s_i tanh(y_i2) + b_i tanh(φ̄_i1)
                + g1_i (1 + 0.2 tanh²(y_i1)) u_i1 + w_i tanh(u_i2)
    y_i2(k+1) = a2_i tanh(y_i2) − s_i tanh(y_i1) + b_i tanh(φ̄_i2)
                + g2_i (1 + 0.2 tanh²(y_i2)) u_i2 + w_i tanh(u_i1)

with ``φ̄_i = (1/d_i) Σ_{j ∈ N_i} y_j``. The heterogeneous parameters are drawn
once from ``numpy.random.default_rng(seed)``: ``a1, a2 ~ U(0.3, 0.6)``,
``s ~ U(−0.2, 0.2)``, ``b ~ U(0.1, 0.3)``, ``g1, g2 ~ U(0.8, 1.2)``,
``w ~ U(0, 0.3)``.

Graph: ``Graph.circulant(N, [1, 2, N // 2])``: agent i receives ``y_{i-1}``,
``y_{i-2}`` and ``y_{i-N//2}`` (indices mod N). Offsets that coincide for small N
are merged, so agents have 3 neighbours for N >= 6, 2 for N = 3..5 and 1 for N = 2.
N = 1 is the single agent (no neighbour): ``φ̄`` is 0 and the coupling term
``b tanh(φ̄)`` vanishes, leaving one 2×2 system.

Boxes: ``D_u = [-1, 1]²``, ``D_y = [-3, 3]²``. Every term is bounded, so
``|y_ic(k+1)| <= 0.6 + 0.2 + 0.3 + 1.44 + 0.3 tanh 1 < 2.8`` for any input in
``D_u``: ``D_y`` is invariant.

Assumption A2: ``∂f_i/∂u_i = [[g1_i (1 + 0.2 tanh² y_i1), w_i (1 − tanh² u_i2)],
[w_i (1 − tanh² u_i1), g2_i (1 + 0.2 tanh² y_i2)]]`` has determinant
``>= 0.8² − 0.3² > 0.5``.

Cost: the step and the Jacobian blocks are vectorised over agents (O(N)), and so is
building the plant: its :class:`~iddc.Graph` is built from its 3N edges, never as the
dense N×N adjacency (0.4 s and about 100 MB at N = 100 000).

Default reference: ``y*_i1(k) = 0.6 sin(2πk/80 + 2πi/N)``,
``y*_i2(k) = 0.6 cos(2πk/80 + 2πi/N)`` (a wave travelling round the ring).

Origin: own construction for this project.
"""

from __future__ import annotations

from numbers import Integral
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .. import reference
from .._errors import ParameterError
from ..graph import Graph
from ..plant import Plant
from ._common import BenchmarkInfo, as_dtype, check_seed, degrees_of, neighbour_mean, suite_plant

__all__ = ["INFO", "MAX_AGENTS", "default_reference", "make"]

MAX_AGENTS = 100_000
U_MAX = 1.0
Y_MAX = 3.0

INFO = BenchmarkInfo(
    name="scalable_ring",
    description="N (1..100 000) heterogeneous 2x2 agents on a circulant graph with 3 "
    "neighbours each, for speed benchmarks (own construction)",
    n_agents=100,
    n=2,
    m=2,
    c=-0.3,
    steps=200,
    options=("noise_std", "n_agents", "seed"),
)


def _check_agents(n_agents: Any) -> int:
    if (
        isinstance(n_agents, bool)
        or not isinstance(n_agents, Integral)
        or not 1 <= int(n_agents) <= MAX_AGENTS
    ):
        raise ParameterError(
            f"n_agents must be an int in 1..{MAX_AGENTS}; got {n_agents!r}"
        )
    return int(n_agents)


def _parameters(n_agents: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "a1": rng.uniform(0.3, 0.6, n_agents),
        "a2": rng.uniform(0.3, 0.6, n_agents),
        "s": rng.uniform(-0.2, 0.2, n_agents),
        "b": rng.uniform(0.1, 0.3, n_agents),
        "g1": rng.uniform(0.8, 1.2, n_agents),
        "g2": rng.uniform(0.8, 1.2, n_agents),
        "w": rng.uniform(0.0, 0.3, n_agents),
    }


@jax.jit  # one compiled computation instead of many eager ops
def _local(y: jax.Array, phi: jax.Array, u: jax.Array, prm: dict) -> jax.Array:
    names = ("a1", "a2", "s", "b", "g1", "g2", "w", "degrees")
    a1, a2, s, b, g1, g2, w, d = as_dtype(y, *(prm[k] for k in names))
    t1, t2 = jnp.tanh(y[:, 0]), jnp.tanh(y[:, 1])
    h = jnp.tanh(neighbour_mean(phi, d))
    v1, v2 = jnp.tanh(u[:, 0]), jnp.tanh(u[:, 1])
    f1 = a1 * t1 + s * t2 + b * h[:, 0] + g1 * (1 + 0.2 * t1**2) * u[:, 0] + w * v2
    f2 = a2 * t2 - s * t1 + b * h[:, 1] + g2 * (1 + 0.2 * t2**2) * u[:, 1] + w * v1
    return jnp.stack([f1, f2], axis=1)


def make(*, noise_std: float = 0.0, n_agents: int = 100, seed: int = 0) -> Plant:
    """The ``scalable_ring`` plant with ``n_agents`` agents.

    Two coupled saturating outputs and two cross-coupled inputs per agent (equations
    in the module docstring), on ``Graph.circulant(N, [1, 2, N // 2])``,
    ``D_u = [-1, 1]²``, ``D_y = [-3, 3]²``. Default reference: a sine/cosine pair
    travelling round the ring. Origin: own construction.

    Parameters
    ----------
    noise_std : float or array_like of shape (2,)
        Standard deviation of the additive measurement noise.
    n_agents : int
        N, from 1 (a single agent, no coupling) to 100 000.
    seed : int
        Seed of the heterogeneous parameters.

    Returns
    -------
    Plant

    Examples
    --------
    >>> p = make(n_agents=12, seed=1)
    >>> p.n_agents, p.graph.in_degrees.tolist()[:3]
    (12, [3, 3, 3])
    """
    n_agents = _check_agents(n_agents)
    seed = check_seed(seed)
    prm = _parameters(n_agents, seed)
    graph = Graph.circulant(n_agents, [1, 2, n_agents // 2])
    prm = {**prm, "degrees": degrees_of(graph.in_degrees)}
    return suite_plant(
        INFO, graph, _local, u_max=U_MAX, y_max=Y_MAX, noise_std=noise_std, params=prm
    )


def default_reference(
    steps: int, *, noise_std: float = 0.0, n_agents: int = 100, seed: int = 0
) -> np.ndarray:
    """A sine/cosine pair travelling round the ring, shape (steps + 2, n_agents, 2).

    Examples
    --------
    >>> default_reference(10, n_agents=8)[0, 0].tolist()
    [0.0, 0.6]
    """
    del noise_std  # a plant option; the reference does not depend on it
    n_agents = _check_agents(n_agents)
    check_seed(seed)
    return reference.sine(
        steps,
        n_agents,
        2,
        amplitude=0.6,
        period=80.0,
        phase=[0.0, np.pi / 2],
        phase_step=2 * np.pi / n_agents,
    )
