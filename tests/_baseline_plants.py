"""Plants and a biased model shared by the baseline tests (``test_baselines.py``):
linear and nonlinear SISO rings, a coupled MIMO ring, a tall plant (n = 2 outputs,
m = 1 input), and a model with a constant additive error."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from iddc import Graph, Plant

__all__ = ["B_MIMO", "BiasedModel", "linear_ring_plant", "mimo_plant", "nonlinear_ring_plant",
           "tall_plant"]  # fmt: skip


def linear_ring_plant(
    graph: Graph, a: float = 0.5, b: float = 0.3, g: Any = 0.8, u_bounds: Any = (-2.0, 2.0)
) -> Plant:
    """``y_i' = a y_i + b h_i + g_i u_i`` with ``h_i`` the mean of the neighbours.

    One module-level local map with a, b, g as ``params`` (pytree leaves): linear
    plants on one graph share their compiled programs, whatever a, b, g and the box."""
    params = {
        "a": np.asarray(a, float), "b": np.asarray(b, float),
        "degrees": np.asarray(graph.in_degrees, float)[:, None],
        "gain": np.broadcast_to(np.asarray(g, float), (graph.n_agents,))[:, None].copy(),
    }  # fmt: skip
    return Plant.from_local(graph, _linear_local, n=1, m=1, u_bounds=u_bounds, name="linear",
                            params=params)  # fmt: skip


def _linear_local(y: jax.Array, phi: jax.Array, u: jax.Array, params: Any) -> jax.Array:
    """linear_ring_plant's map; keeps y's dtype."""
    a, b, d, k = (jnp.asarray(params[key], y.dtype) for key in ("a", "b", "degrees", "gain"))
    return a * y + b * phi.sum(axis=1) / d + k * u


@functools.cache
def nonlinear_ring_plant(n_agents: int = 4) -> Plant:
    """A SISO ring that is nonlinear in y and u (monotone in u, so invertible)."""

    def local(y: jax.Array, phi: jax.Array, u: jax.Array) -> jax.Array:
        return 0.6 * jnp.tanh(y) + 0.2 * jnp.sin(phi[:, 0]) + u + 0.1 * u**3

    return Plant.from_local(Graph.ring(n_agents), local, n=1, m=1, u_bounds=(-2.0, 2.0))


B_MIMO = np.array([[1.0, 0.2], [-0.1, 0.8]])


@functools.cache
def mimo_plant() -> Plant:
    """3 agents on a ring, n = m = 2, coupled through the neighbour's output."""

    def local(y: jax.Array, phi: jax.Array, u: jax.Array) -> jax.Array:
        return 0.5 * jnp.tanh(y) + 0.1 * phi[:, 0] + u @ jnp.asarray(B_MIMO.T, u.dtype)

    return Plant.from_local(Graph.ring(3), local, n=2, m=2, u_bounds=(-1.5, 1.5))


@functools.cache
def tall_plant() -> Plant:
    """3 agents, n = 2 outputs, m = 1 input (a second, driven output)."""

    def local(y: jax.Array, phi: jax.Array, u: jax.Array) -> jax.Array:
        y1 = 0.5 * y[:, :1] + 0.1 * phi[:, 0, :1] + u
        y2 = 0.3 * y[:, 1:] + 0.4 * y[:, :1] + 0.2 * u
        return jnp.concatenate([y1, y2], axis=1)

    return Plant.from_local(Graph.ring(3), local, n=2, m=1, u_bounds=(-1.0, 1.0))


class BiasedModel(NamedTuple):
    """A model of ``plant`` with a constant additive error: ``f̂ = f + c``."""

    plant: Plant
    bias: jax.Array

    @property
    def graph(self) -> Graph:
        return self.plant.graph

    @property
    def n(self) -> int:
        return self.plant.n

    @property
    def m(self) -> int:
        return self.plant.m

    @property
    def u_lower(self) -> np.ndarray:
        return self.plant.u_lower

    @property
    def u_upper(self) -> np.ndarray:
        return self.plant.u_upper

    def local(self, y: jax.Array, phi: jax.Array, u: jax.Array) -> jax.Array:
        return self.plant.local(y, phi, u) + self.bias
