"""Property-based fuzzing (hypothesis): random graphs, random plants, random configs.

Properties: valid input never raises and gives a consistent object; invalid input
raises only documented iddc errors (never another exception); a closed loop that
reports success holds no NaN or inf in its outputs, measurements, inputs or metrics,
keeps every input inside D_u, and flags exactly the measurements that were lost.

Profiles (registered in ``tests/conftest.py``, chosen by ``HYPOTHESIS_PROFILE``):
``ci`` (default; 30 examples per test, derandomised) and ``long`` (2,000 examples
per test, random seed): ``HYPOTHESIS_PROFILE=long pytest tests/test_fuzz.py``.

Compilation is kept out of the per-example cost: the IDDOTTC loop runs on a model
whose parameters are pytree leaves (an Equinox module), so one compiled step serves
every parameter draw of a structure; the random-graph loop uses the model-free
baselines, whose compiled step depends only on (N, n, m).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest
import yaml
from hypothesis import assume, given, note
from hypothesis import strategies as st

import iddc
from iddc import Graph, Plant, Status
from iddc._errors import ConfigError, GraphError, IDDCError, PlantError
from iddc.config import RunConfig, apply_overrides, parse_config

# ------------------------------------------------------------------ strategies


@st.composite
def strongly_connected(draw: Any, min_agents: int = 2, max_agents: int = 8) -> np.ndarray:
    """A random strongly connected 0/1 adjacency: a random Hamiltonian cycle plus edges."""
    N = draw(st.integers(min_agents, max_agents))
    perm = draw(st.permutations(range(N)))
    a = np.zeros((N, N), np.int8)
    for k in range(N):
        a[perm[k], perm[(k - 1) % N]] = 1
    extra = draw(st.lists(st.tuples(st.integers(0, N - 1), st.integers(0, N - 1)), max_size=2 * N))
    for i, j in extra:
        if i != j:
            a[i, j] = 1
    return a


ENTRIES = st.sampled_from([0, 1, 1, 0, 2, -1, 0.5, math.nan, math.inf])


@st.composite
def any_matrix(draw: Any) -> np.ndarray:
    rows = draw(st.integers(0, 6))
    cols = draw(st.one_of(st.just(rows), st.integers(0, 6)))
    return np.array(
        draw(
            st.lists(st.lists(ENTRIES, min_size=cols, max_size=cols), min_size=rows, max_size=rows)
        ),
        dtype=float,
    ).reshape(rows, cols)


# ------------------------------------------------------------------ graphs


@given(strongly_connected())
def test_every_strongly_connected_graph_is_accepted_and_consistent(a: np.ndarray) -> None:
    g = Graph(a)
    assert g.n_agents == a.shape[0] and np.array_equal(g.adjacency, a)
    assert np.all(g.in_degrees >= 1)
    for i in range(g.n_agents):
        nb = g.neighbours(i)
        assert list(nb) == sorted(nb) and i not in nb
        assert list(nb) == np.flatnonzero(a[i]).tolist()
        assert g.neighbour_index[i, g.neighbour_mask[i]].tolist() == list(nb)
    np.testing.assert_allclose(g.laplacian_weights.sum(axis=1), 1.0)
    assert nx.is_strongly_connected(g.to_networkx())
    assert Graph.from_dict(g.to_dict()) == g
    assert Graph.from_networkx(g.to_networkx()) == g


@given(any_matrix())
def test_any_matrix_gives_a_valid_graph_or_a_graph_error(a: np.ndarray) -> None:
    try:
        g = Graph(a)
    except GraphError as exc:
        assert str(exc)
        return
    # accepted: then it really is a square 0/1 matrix, no self-loop, strongly connected
    # (N = 1: the single agent [[0]], which has no neighbour)
    assert a.shape[0] == a.shape[1] >= 1
    assert a.shape[0] > 1 or a.tolist() == [[0.0]]
    assert set(np.unique(a)) <= {0.0, 1.0} and not np.any(np.diag(a))
    assert nx.is_strongly_connected(g.to_networkx())


@given(st.integers(1, 12).flatmap(
    lambda n: st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=40)
    .map(lambda edges: (n, edges))))  # fmt: skip
def test_reachability_from_agent_0_in_python_equals_scipy_and_networkx(case: Any) -> None:
    """The strong-connectivity check's search (Python below ``_PY_BFS_EDGES`` edges,
    scipy above): the same agents as networkx's descendants of agent 0."""
    from iddc import graph as graph_module

    n, edges = case
    src = np.array([e[0] for e in edges], np.int64)
    dst = np.array([e[1] for e in edges], np.int64)
    here = graph_module._reached_from_0(src, dst, n)
    limit = graph_module._PY_BFS_EDGES
    try:
        graph_module._PY_BFS_EDGES = -1  # every search by scipy
        by_scipy = graph_module._reached_from_0(src, dst, n)
    finally:
        graph_module._PY_BFS_EDGES = limit
    g = nx.DiGraph()
    g.add_nodes_from(range(n))
    g.add_edges_from(edges)
    expected = np.zeros(n, bool)
    expected[[0, *nx.descendants(g, 0)]] = True
    assert here.tolist() == by_scipy.tolist() == expected.tolist()


@given(strongly_connected(min_agents=3), st.data())
def test_removing_every_in_edge_of_an_agent_is_named(a: np.ndarray, data: Any) -> None:
    i = data.draw(st.integers(0, a.shape[0] - 1))
    a = a.copy()
    a[i] = 0
    with pytest.raises(GraphError, match=rf"agents without a neighbour: \[{i}\]"):
        Graph(a)


# ------------------------------------------------------------------ a plant family


class Family(eqx.Module):
    """``f_i(y, φ, u) = a_i ⊙ tanh(y) + b_i ⊙ tanh(mean φ) + (1 + q_i ⊙ tanh(y)²) ⊙ G_i u``.

    A parameterised family of heterogeneous nonlinear agents with f(0, 0, 0) = 0 and
    A1-A4 for |a| < 1, small |b|, G_i of full column rank. The parameters are pytree
    leaves, so IDDOTTC's compiled step is shared by every draw of one structure. The
    same object is the true plant (``Plant.from_local(graph, fam.local, ...)``) and
    the controller's model (the exact-model case).
    """

    a: jax.Array  # (N, n)
    b: jax.Array  # (N, n)
    q: jax.Array  # (N, n)
    G: jax.Array  # (N, n, m)
    u_lower: np.ndarray
    u_upper: np.ndarray
    graph: Graph = eqx.field(static=True)
    n: int = eqx.field(static=True)
    m: int = eqx.field(static=True)
    dtype: str = eqx.field(static=True, default="float32")

    def local(self, y: jax.Array, phi: jax.Array, u: jax.Array) -> jax.Array:
        d = jnp.asarray(self.graph.in_degrees, y.dtype)[:, None]
        gu = jnp.einsum("inm,im->in", self.G.astype(y.dtype), u)
        return (self.a * jnp.tanh(y) + self.b * jnp.tanh(phi.sum(1) / d)
                + (1.0 + self.q * jnp.tanh(y) ** 2) * gu)  # fmt: skip


@st.composite
def family(draw: Any, graph: Graph, n: int, m: int) -> Family:
    N = graph.n_agents

    def floats(lo: float, hi: float, shape: tuple[int, ...]) -> np.ndarray:
        size = int(np.prod(shape))
        return np.array(draw(st.lists(st.floats(lo, hi), min_size=size, max_size=size))).reshape(
            shape
        )

    G = np.zeros((N, n, m))
    G[:, np.arange(m), np.arange(m)] = floats(0.5, 1.5, (N, m))
    G += floats(-0.2, 0.2, (N, n, m)) * (np.arange(n)[:, None] >= m)  # unactuated rows
    ub = draw(st.floats(0.5, 3.0))
    return Family(
        a=jnp.asarray(floats(-0.8, 0.8, (N, n))), b=jnp.asarray(floats(-0.25, 0.25, (N, n))),
        q=jnp.asarray(floats(0.0, 0.5, (N, n))), G=jnp.asarray(G),
        u_lower=np.full((N, m), -ub), u_upper=np.full((N, m), ub), graph=graph, n=n, m=m,
    )  # fmt: skip


def _family_local(y: jax.Array, phi: jax.Array, u: jax.Array, fam: Family) -> jax.Array:
    return fam.local(y, phi, u)


def plant_of(fam: Family, **kwargs: Any) -> Plant:
    """The true plant of a draw: one module-level map with the draw as ``params``
    (pytree leaves), so plants of one structure share compiled code too."""
    return Plant.from_local(fam.graph, _family_local, n=fam.n, m=fam.m, params=fam,
                            u_bounds=(fam.u_lower, fam.u_upper), **kwargs)  # fmt: skip


@st.composite
def lost_measurements(draw: Any, steps: int, n_agents: int) -> frozenset[tuple[int, int]]:
    return frozenset(draw(st.lists(st.tuples(st.integers(0, steps), st.integers(0, n_agents - 1)),
                                   max_size=6)))  # fmt: skip


def fault_hook(lost: frozenset[tuple[int, int]], value: float) -> Any:
    def hook(k: int, y: np.ndarray) -> np.ndarray:
        for kk, i in lost:
            if kk == k:
                y[i] = value
        return y

    return hook


def check_run(traj: iddc.Trajectory, plant: Plant, steps: int, lost: Any) -> None:
    """The contract of every closed loop, whatever its status."""
    assert isinstance(traj.status, Status) and traj.message
    T = traj.steps
    assert traj.Y.shape[0] == traj.Y_measured.shape[0] == traj.held.shape[0] == T + 1
    assert np.all(traj.U >= plant.u_lower - 1e-9) and np.all(traj.U <= plant.u_upper + 1e-9)
    expected = np.zeros_like(traj.held)
    for k, i in lost:
        if k <= T:
            expected[k, i] = True
    np.testing.assert_array_equal(traj.held, expected)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        metrics = traj.metrics()
    if traj.ok:
        assert T == steps
        for name in ("Y", "Y_measured", "U"):
            assert np.all(np.isfinite(getattr(traj, name))), name
        for key, value in metrics["overall"].items():
            assert value is None or np.all(np.isfinite(value)), key
    else:
        assert T <= steps and traj.status != Status.SUCCESS


# IDDOTTC on a few fixed structures (one compilation each); every parameter random.
STRUCTURES = [
    (Graph.ring(3), 1, 1, "predicted", "global"),
    (Graph.ring_with_chords(4), 2, 1, "measured", "global"),
    (Graph.complete(3), 2, 2, "predicted", "local"),
]
STEPS = 20


@given(st.sampled_from(range(len(STRUCTURES))), st.data())
def test_iddottc_on_random_plants_of_the_family(which: int, data: Any) -> None:
    graph, n, m, feedback, norm = STRUCTURES[which]
    fam = data.draw(family(graph, n, m))
    noise = data.draw(st.sampled_from([0.0, 0.0, 1e-3]))
    # valid by construction (the checks are fuzzed in the tests below); skipping them
    # here saves two compilations per example
    plant = plant_of(fam, noise_std=noise, check=False)
    c = data.draw(st.floats(-0.9, -0.05))
    eps = data.draw(st.floats(1e-4, 1e-1))
    amp = data.draw(st.floats(0.0, 0.5))
    ref = iddc.reference.sine(STEPS, graph.n_agents, n, amplitude=amp * float(fam.u_upper[0, 0]),
                              period=data.draw(st.floats(8.0, 60.0)), phase_step=0.7)  # fmt: skip
    lost = data.draw(lost_measurements(STEPS, graph.n_agents))
    y0 = data.draw(st.floats(-0.5, 0.5))
    ctrl = iddc.IDDOTTC(fam, beta=0.5, c=c, eps=eps, feedback=feedback, norm=norm)
    traj = iddc.simulate(plant, ctrl, ref, STEPS, seed=data.draw(st.integers(0, 2**31 - 1)),
                         y0=[y0] * n, measurement_fault=fault_hook(lost, math.nan))  # fmt: skip
    note(f"status {traj.status.name}: {traj.message}")
    check_run(traj, plant, STEPS, lost)
    assert traj.ok, traj.message  # an exact model on a stable family: never gives up


@given(strongly_connected(max_agents=6), st.sampled_from([(1, 1), (2, 1), (2, 2)]),
       st.sampled_from(["pid", "mfac"]), st.data())  # fmt: skip
def test_baselines_on_random_graphs_and_plants(
    a: np.ndarray, nm: tuple[int, int], kind: str, data: Any
) -> None:
    graph = Graph(a)
    n, m = nm
    fam = data.draw(family(graph, n, m))
    plant = plant_of(fam)
    ctrl = iddc.PID(plant) if kind == "pid" else iddc.MFAC(plant)
    ref = iddc.reference.sine(STEPS, graph.n_agents, n, amplitude=0.3, period=25.0)
    lost = data.draw(lost_measurements(STEPS, graph.n_agents))
    value = data.draw(st.sampled_from([math.nan, math.inf, -math.inf]))
    traj = iddc.simulate(plant, ctrl, ref, STEPS, measurement_fault=fault_hook(lost, value))
    note(f"status {traj.status.name}: {traj.message}")
    check_run(traj, plant, STEPS, lost)


@given(strongly_connected(max_agents=5), st.sampled_from(["offset", "leak", "shape"]),
       st.floats(0.01, 2.0))  # fmt: skip
def test_defective_plants_are_rejected_with_a_plant_error(
    a: np.ndarray, defect: str, size: float
) -> None:
    graph = Graph(a)
    N = graph.n_agents
    outsiders = [(i, j) for i in range(N) for j in range(N) if i != j and not a[i, j]]
    assume(defect != "leak" or outsiders)
    i, j = outsiders[0] if outsiders else (0, 0)

    def step(Y: jax.Array, U: jax.Array) -> jax.Array:
        out = 0.5 * jnp.tanh(Y) + U
        if defect == "offset":
            return out + size  # f(0, 0, 0) ≠ 0
        if defect == "leak":
            return out.at[i].add(size * Y[j])  # agent i hears a non-neighbour
        return out[:-1]  # wrong shape

    with pytest.raises((PlantError, iddc.ShapeError)) as info:
        Plant(graph, 1, 1, step, u_bounds=(-1, 1))
    if defect == "leak":
        assert f"depends on y_{j}" in str(info.value)


# ------------------------------------------------------------------ configs

_VALUE = st.one_of(
    st.none(), st.booleans(), st.integers(-5, 5000), st.floats(allow_nan=True),
    st.text(max_size=8), st.lists(st.integers(-2, 64), max_size=3),
)  # fmt: skip
_SECTION_KEYS = {
    "data": ["signal", "steps", "amplitude", "options", "stepz"],
    "model": ["hidden", "activation", "epochs", "batch_size", "learning_rate", "validation",
              "patience", "weight_decay", "hiden"],
    "reference": ["kind", "options", "amplitude"],
    "plant": ["name", "file", "factory", "options"],
    "metrics": ["skip", "delta", "window"],
}  # fmt: skip
_GOOD = {
    "name": st.from_regex(r"[A-Za-z0-9_.-]{1,12}", fullmatch=True),
    "seed": st.integers(0, 100),
    "steps": st.integers(5, 500),
    "data.signal": st.sampled_from(["uniform", "aprbs", "multisine"]),
    "data.steps": st.integers(50, 5000),
    "data.amplitude": st.floats(0.01, 1.0),
    "model.hidden": st.lists(st.integers(1, 64), min_size=1, max_size=3),
    "model.activation": st.sampled_from(["tanh", "softplus", "silu"]),
    "model.epochs": st.integers(1, 300),
    "reference.kind": st.sampled_from(["default", "sine", "square", "step", "constant"]),
    "plant.name": st.sampled_from(["ring4_siso", "coupled_mimo", "formation"]),
    "monitor": st.booleans(),
    "figures": st.lists(st.sampled_from(["png", "svg"]), max_size=2, unique=True),
}


@st.composite
def configs(draw: Any) -> dict[str, Any]:
    """Mostly valid configs, some with one bad key or value mixed in."""
    cfg: dict[str, Any] = {}
    for key in draw(st.lists(st.sampled_from(sorted(_GOOD)), unique=True, max_size=8)):
        section, _, leaf = key.rpartition(".")
        node = cfg.setdefault(section, {}) if section else cfg
        node[leaf or key] = draw(_GOOD[key])
    if draw(st.booleans()):
        cfg["controllers"] = [
            {"kind": k, "label": f"c{i}"}
            for i, k in enumerate(draw(st.lists(st.sampled_from(
                ["iddottc", "feedforward", "one_step", "mpc", "mfac", "pid", "oracle"]),
                min_size=1, max_size=4)))
        ]  # fmt: skip
    if draw(st.booleans()):  # spoil one value
        section = draw(st.sampled_from([None, *_SECTION_KEYS]))
        key = draw(st.sampled_from(
            ["name", "seed", "steps", "monitor", "figures", "controllers", "unknown"]
            if section is None else _SECTION_KEYS[section]))  # fmt: skip
        value = draw(_VALUE)
        if section is None:
            cfg[key] = value
        else:
            node = cfg.setdefault(section, {})
            if isinstance(node, dict):
                node[key] = value
    return cfg


@given(configs())
def test_random_configs_validate_or_raise_config_errors(data: dict[str, Any]) -> None:
    try:
        cfg = parse_config(data, source="<fuzz>")
    except ConfigError as exc:
        assert str(exc).startswith("invalid config:") or "<fuzz>" in str(exc)
        return
    assert isinstance(cfg, RunConfig)
    again = parse_config(yaml.safe_load(cfg.to_yaml()))  # the resolved YAML round-trips
    assert again == cfg


@given(st.text(st.characters(blacklist_categories=("Cs",)), max_size=80))
def test_random_yaml_text_loads_or_raises_a_config_error(tmp_path_factory: Any, text: str) -> None:
    path = tmp_path_factory.getbasetemp() / "fuzz.yaml"
    path.write_text(text, encoding="utf-8")
    try:
        cfg, _ = iddc.config.load_config(path)
    except ConfigError:
        return
    assert isinstance(cfg, RunConfig)


_KEY = st.from_regex(r"[a-z_]{1,8}(\.[a-z_]{1,8}|\[[0-9]\]){0,3}", fullmatch=True)


@given(st.lists(st.one_of(st.tuples(_KEY, st.text(max_size=10)).map("=".join),
                          st.text(max_size=12)), max_size=3))  # fmt: skip
def test_random_overrides_apply_or_raise_config_errors(items: list[str]) -> None:
    base = {"steps": 50, "controllers": [{"kind": "pid"}], "data": {"steps": 100}}
    try:
        out = apply_overrides(base, items)
    except ConfigError:
        return
    assert isinstance(out, dict)
    try:
        parse_config(out)
    except ConfigError:
        pass


# ------------------------------------------------------------------ simulate's boundary

_FIXED = {}


def fixed_plant() -> Plant:
    if "plant" not in _FIXED:
        _FIXED["plant"] = Plant.from_local(
            Graph.ring(3), lambda y, phi, u: 0.5 * jnp.tanh(y) + 0.2 * phi.sum(1) + u,
            n=1, m=1, u_bounds=(-1, 1),
        )  # fmt: skip
    return _FIXED["plant"]


@given(
    st.tuples(st.integers(0, 14), st.integers(0, 4), st.integers(0, 3)),
    st.one_of(st.integers(-2, 12), st.floats(allow_nan=True), st.booleans()),
    st.one_of(st.none(), st.tuples(st.integers(0, 4), st.integers(0, 3))),
    st.sampled_from([0.0, math.nan, math.inf]),
)
def test_simulate_rejects_bad_shapes_only_with_documented_errors(
    ref_shape: tuple[int, int, int], steps: Any, y0_shape: Any, fill: float
) -> None:
    plant = fixed_plant()
    ref = np.zeros(ref_shape)
    if ref.size:
        ref.flat[0] = fill
    y0 = None if y0_shape is None else np.zeros(y0_shape)
    try:
        traj = iddc.simulate(plant, iddc.PID(plant), ref, steps, y0=y0)
    except IDDCError as exc:
        assert isinstance(exc, ValueError) and str(exc)
        return
    assert isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1
    assert ref_shape[0] >= steps + 2 and ref_shape[1:] == (3, 1) and fill == 0.0
    assert traj.ok and np.all(np.isfinite(traj.Y))
