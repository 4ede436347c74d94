"""Conformance suite every benchmark plant must pass, plus the registry's errors.

Per plant: f(0, 0, 0) = 0, shapes, A1 (JAX Jacobians = central finite differences,
in float64), A2 (rank F_u = m on D_y × D_u), A3 (strong connectivity), row
separability, invariance of D_y and open-loop boundedness under inputs in D_u, and a
default reference inside D_y that the true plant tracks exactly with inputs in D_u.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
from collections.abc import Callable

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest

from iddc import Plant, benchmarks
from iddc._errors import ParameterError, PlantError
from iddc._local import JacobianBlocks
from iddc.benchmarks import scalable_ring

pytestmark = pytest.mark.float64

# Small sizes for the parametrised suite; scalable_ring at full size is tested once.
OPTIONS: dict[str, dict[str, int]] = {"scalable_ring": {"n_agents": 12}}
NAMES = benchmarks.names()
SAMPLES = 100  # points of D_y x D_u per check (x N agents)


@dataclasses.dataclass(frozen=True)
class Case:
    """One benchmark plant with its compiled maps, batched over a leading sample axis."""

    name: str
    plant: Plant
    options: dict[str, int]
    local: Callable[..., jax.Array]  # (S, N, n), (S, N, d, n), (S, N, m) -> (S, N, n)
    jacobians: Callable[..., JacobianBlocks]  # (S, N, n), (S, N, m) -> blocks with axis S
    neighbours: Callable[[jax.Array], jax.Array]  # (S, N, n) -> (S, N, d, n)

    def samples(self, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """SAMPLES uniform points of D_y and D_u, float64."""
        p = self.plant
        rng = np.random.default_rng(seed)
        Y = rng.uniform(p.y_lower, p.y_upper, size=(SAMPLES, *p.y_lower.shape))
        U = rng.uniform(p.u_lower, p.u_upper, size=(SAMPLES, *p.u_lower.shape))
        return Y, U


@pytest.fixture(scope="module", params=NAMES)
def case(request: pytest.FixtureRequest) -> Case:
    name = request.param
    opts = OPTIONS.get(name, {})
    plant = benchmarks.make(name, **opts)
    return Case(
        name,
        plant,
        opts,
        jax.jit(jax.vmap(plant.local)),
        jax.jit(jax.vmap(plant.jacobians)),
        jax.jit(jax.vmap(plant.neighbours_of)),
    )


def _invert(plant: Plant, ref: np.ndarray, iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Newton for u*(k) with y*(k+1) = f(y*(k), φ*(k), u*(k)), all k and agents at
    once (float64). Returns (u*, residual), shapes (T+1, N, m) and (T+1, N, n)."""

    @jax.jit
    def solve(Y: jax.Array, Yn: jax.Array) -> tuple[jax.Array, jax.Array]:
        phi = jax.vmap(plant.neighbours_of)(Y)
        f = jax.vmap(plant.local)

        def body(_: int, U: jax.Array) -> jax.Array:
            r = f(Y, phi, U) - Yn
            J = jax.vmap(plant.jacobians)(Y, U).fu  # (K, N, n, m)
            Jt = jnp.swapaxes(J, -1, -2)
            return U - jnp.linalg.solve(Jt @ J, Jt @ r[..., None])[..., 0]

        U = jax.lax.fori_loop(0, iterations, body, jnp.zeros((*Y.shape[:2], plant.m)))
        return U, f(Y, phi, U) - Yn

    with jax.enable_x64(True):
        U, r = solve(jnp.asarray(ref[:-1]), jnp.asarray(ref[1:]))
        return np.asarray(U), np.asarray(r)


# ------------------------------------------------------------------ the paper's setting
def test_info_matches_plant(case: Case) -> None:
    meta = benchmarks.info(case.name)
    plant = case.plant
    assert meta.name == case.name == plant.name
    assert (meta.n, meta.m) == (plant.n, plant.m)
    assert plant.m <= plant.n
    assert plant.n_agents == case.options.get("n_agents", meta.n_agents)
    assert -1 < meta.c < 0 and meta.steps > 0 and meta.description
    assert "noise_std" in meta.options
    with pytest.raises(dataclasses.FrozenInstanceError):
        meta.c = 0.5  # type: ignore[misc]


@pytest.mark.parametrize("name", NAMES)
def test_options_match_signatures_and_docs(name: str) -> None:
    """``info(name).options`` is exactly the keyword-only parameters of the module's
    ``make`` and ``default_reference``, and every option is documented in ``make``."""
    module = importlib.import_module(f"iddc.benchmarks.{name}")
    options = benchmarks.info(name).options
    for fn in (module.make, module.default_reference):
        params = inspect.signature(fn).parameters.values()
        assert tuple(p.name for p in params if p.kind is p.KEYWORD_ONLY) == options
    make_doc, module_doc = module.make.__doc__ or "", module.__doc__ or ""
    for option in options:
        assert f"{option} :" in make_doc
    assert "Origin" in module_doc and "Default reference" in module_doc


def test_origin_is_a_fixed_point(case: Case) -> None:
    plant = case.plant
    N, n, m, d = plant.n_agents, plant.n, plant.m, plant.graph.max_degree
    out = plant.local(jnp.zeros((N, n)), jnp.zeros((N, d, n)), jnp.zeros((N, m)))
    assert out.shape == (N, n)
    np.testing.assert_array_equal(np.asarray(out), 0.0)
    np.testing.assert_array_equal(np.asarray(plant.step(np.zeros((N, n)), np.zeros((N, m)))), 0)


def test_shapes_and_dtype(case: Case) -> None:
    plant = case.plant
    N, n, m, d = plant.n_agents, plant.n, plant.m, plant.graph.max_degree
    Y, U = case.samples(0)
    assert plant.step(Y[0], U[0]).shape == (N, n)
    with jax.enable_x64(True):
        jac = case.jacobians(jnp.asarray(Y), jnp.asarray(U))
        assert jac.fy.shape == (SAMPLES, N, n, n)
        assert jac.fphi.shape == (SAMPLES, N, d, n, n)
        assert jac.fu.shape == (SAMPLES, N, n, m)
        # The local map keeps the precision of its inputs, whether or not x64 is on.
        for dtype in (jnp.float32, jnp.float64):
            y = jnp.asarray(Y, dtype)
            out = case.local(y, case.neighbours(y), jnp.asarray(U, dtype))
            assert out.shape == (SAMPLES, N, n) and out.dtype == dtype


def test_a1_jacobians_match_finite_differences(case: Case) -> None:
    plant = case.plant
    n, m, d = plant.n, plant.m, plant.graph.max_degree
    real_slot = plant.graph.neighbour_mask[None, :, :, None]  # (1, N, d, 1)
    h = 1e-6
    with jax.enable_x64(True):
        Y, U = case.samples(1)
        phi = np.asarray(case.neighbours(jnp.asarray(Y)))
        jac = case.jacobians(jnp.asarray(Y), jnp.asarray(U))

        def f(y: np.ndarray, p: np.ndarray, u: np.ndarray) -> np.ndarray:
            return np.asarray(case.local(jnp.asarray(y), jnp.asarray(p), jnp.asarray(u)))

        # One coordinate perturbed in every agent at once: the rows are separable.
        for c in range(n):
            e = np.zeros_like(Y)
            e[..., c] = h
            fd = (f(Y + e, phi, U) - f(Y - e, phi, U)) / (2 * h)
            np.testing.assert_allclose(np.asarray(jac.fy[..., c]), fd, atol=1e-6)
            for s in range(d):
                e = np.zeros_like(phi)
                e[:, :, s, c] = h
                fd = (f(Y, phi + e, U) - f(Y, phi - e, U)) / (2 * h)
                fd = np.where(real_slot[:, :, s], fd, 0.0)
                np.testing.assert_allclose(np.asarray(jac.fphi[:, :, s, :, c]), fd, atol=1e-6)
        for c in range(m):
            e = np.zeros_like(U)
            e[..., c] = h
            fd = (f(Y, phi, U + e) - f(Y, phi, U - e)) / (2 * h)
            np.testing.assert_allclose(np.asarray(jac.fu[..., c]), fd, atol=1e-6)


def test_a2_input_jacobian_has_full_column_rank(case: Case) -> None:
    plant = case.plant
    Y, U = case.samples(2)  # SAMPLES x N >= 300 points of D_y x D_u
    U[0] = 0.0  # where u³ alone would lose rank
    U[1] = plant.u_upper  # the corners, where saturating actuators are weakest
    U[2] = plant.u_lower
    with jax.enable_x64(True):
        fu = np.asarray(case.jacobians(jnp.asarray(Y), jnp.asarray(U)).fu)
    sigma = np.linalg.svd(fu, compute_uv=False)  # (SAMPLES, N, m)
    assert sigma.shape[-1] == plant.m
    assert sigma.min() > 1e-3


def test_a3_graph_is_strongly_connected(case: Case) -> None:
    assert nx.is_strongly_connected(case.plant.graph.to_networkx())
    assert case.plant.graph.in_degrees.min() >= 1


def test_rows_depend_only_on_own_regressor(case: Case) -> None:
    plant = case.plant
    Y, U = case.samples(3)
    J = np.asarray(jax.jit(jax.jacfwd(lambda y: plant.step(y, U[0])))(Y[0]))  # (N, n, N, n)
    allowed = plant.graph.adjacency.astype(bool) | np.eye(plant.n_agents, dtype=bool)
    assert np.abs(J).max(axis=(1, 3))[~allowed].max(initial=0.0) == 0.0


# ----------------------------------------------------------------- boxes and stability
def test_output_box_is_invariant(case: Case) -> None:
    """One step from anywhere in D_y with any input in D_u lands in D_y (corners too)."""
    plant = case.plant
    rng = np.random.default_rng(4)
    Y, U = case.samples(4)
    Y[::2] = np.where(rng.random(Y.shape) < 0.5, plant.y_lower, plant.y_upper)[::2]
    U[::2] = np.where(rng.random(U.shape) < 0.5, plant.u_lower, plant.u_upper)[::2]
    with jax.enable_x64(True):
        out = np.asarray(case.local(jnp.asarray(Y), case.neighbours(jnp.asarray(Y)), U))
    assert np.all(out >= plant.y_lower) and np.all(out <= plant.y_upper)


def test_open_loop_bounded_under_random_inputs(case: Case) -> None:
    """500 steps of uniform inputs in D_u, then 500 of random corners of D_u, from y0."""
    plant = case.plant
    rng = np.random.default_rng(5)
    shape = (500, *plant.u_lower.shape)
    U = np.concatenate(
        [
            rng.uniform(plant.u_lower, plant.u_upper, size=shape),
            np.where(rng.random(shape) < 0.5, plant.u_lower, plant.u_upper),
        ]
    )
    Ys = np.asarray(plant.rollout(jnp.asarray(U)))
    assert Ys.shape == (1001, plant.n_agents, plant.n)
    assert np.all(np.isfinite(Ys))
    assert np.all(Ys >= plant.y_lower) and np.all(Ys <= plant.y_upper)


# ------------------------------------------------------------------- default reference
def test_default_reference_shape_and_box(case: Case) -> None:
    name, plant, opts = case.name, case.plant, case.options
    steps = benchmarks.info(name).steps
    ref = benchmarks.default_reference(name, steps, **opts)
    assert ref.shape == (steps + 2, plant.n_agents, plant.n)
    assert ref.dtype == np.float64
    assert np.all(np.isfinite(ref))
    assert np.all(ref >= plant.y_lower) and np.all(ref <= plant.y_upper)
    np.testing.assert_array_equal(benchmarks.default_reference(name, 7, **opts), ref[:9])


def test_default_reference_is_trackable(case: Case) -> None:
    """u*(k) exists inside D_u with y*(k+1) = f(y*(k), φ*(k), u*(k)) exactly, for every k
    (for ``underactuated`` in both outputs, as its docstring promises)."""
    name, plant, opts = case.name, case.plant, case.options
    ref = benchmarks.default_reference(name, benchmarks.info(name).steps, **opts)
    u_star, residual = _invert(plant, ref)
    assert np.abs(residual).max() < 1e-9
    assert np.all(u_star >= plant.u_lower) and np.all(u_star <= plant.u_upper)


def test_noise_option(case: Case) -> None:
    name, plant, opts = case.name, case.plant, case.options
    assert not np.any(plant.noise_std)
    noisy = benchmarks.make(name, noise_std=0.05, **opts)
    np.testing.assert_allclose(noisy.noise_std, 0.05)
    Y = jnp.zeros((plant.n_agents, plant.n))
    assert float(jnp.abs(noisy.measure(Y, jax.random.key(0))).max()) > 0
    with pytest.raises(PlantError, match="noise_std"):
        benchmarks.make(name, noise_std=-1.0, **opts)


# ------------------------------------------------------------------------- registry
def test_names() -> None:
    assert NAMES == [
        "ring4_siso",
        "mfac_net_siso",
        "coupled_mimo",
        "underactuated",
        "formation",
        "scalable_ring",
    ]
    assert benchmarks.info("underactuated").m < benchmarks.info("underactuated").n


@pytest.mark.parametrize("call", [benchmarks.make, benchmarks.info])
def test_unknown_name_lists_valid_names(call: object) -> None:
    with pytest.raises(ParameterError, match=r"unknown benchmark 'ring5'.*ring4_siso.*formation"):
        call("ring5")  # type: ignore[operator]


def test_unknown_option_names_it_and_the_valid_ones() -> None:
    with pytest.raises(ParameterError, match=r"no option 'n_agents'; valid options are noise_std"):
        benchmarks.make("ring4_siso", n_agents=8)
    with pytest.raises(ParameterError, match=r"no option 'sead'.*noise_std, n_agents, seed"):
        benchmarks.default_reference("scalable_ring", 10, sead=1)


@pytest.mark.parametrize(
    ("name", "options", "match"),
    [
        ("scalable_ring", {"n_agents": 0}, r"n_agents must be an int in 1\.\.10000.*got 0"),
        ("scalable_ring", {"n_agents": 100_001}, r"got 100001"),
        ("scalable_ring", {"n_agents": 12.0}, r"got 12\.0"),
        ("scalable_ring", {"seed": -1}, r"seed must be a non-negative int; got -1"),
        ("mfac_net_siso", {"gamma": 0.0}, r"gamma must be a finite real > 0.*A2.*got 0\.0"),
    ],
)
def test_bad_option_values(name: str, options: dict[str, object], match: str) -> None:
    with pytest.raises(ParameterError, match=match):
        benchmarks.make(name, **options)


def test_bad_reference_horizon() -> None:
    with pytest.raises(ParameterError, match="steps must be a positive int; got 0"):
        benchmarks.default_reference("formation", 0)


# ---------------------------------------------------------------- plant-specific checks
def test_mfac_gamma_sets_input_gain_at_zero() -> None:
    plant = benchmarks.make("mfac_net_siso", gamma=0.5)
    fu = np.asarray(plant.jacobians(jnp.zeros((5, 1)), jnp.zeros((5, 1))).fu)[:, 0, 0]
    np.testing.assert_allclose(fu, 0.5 * np.array([1.0, 0.8, 1.2, 0.9, 1.1]), rtol=1e-6)


def test_scalable_ring_seed_and_degrees() -> None:
    a = benchmarks.make("scalable_ring", n_agents=12, seed=0)
    b = benchmarks.make("scalable_ring", n_agents=12, seed=0)
    c = benchmarks.make("scalable_ring", n_agents=12, seed=1)
    Y = jnp.full((12, 2), 0.5)
    U = jnp.full((12, 2), 0.3)
    np.testing.assert_array_equal(np.asarray(a.step(Y, U)), np.asarray(b.step(Y, U)))
    assert not np.allclose(np.asarray(a.step(Y, U)), np.asarray(c.step(Y, U)))
    assert a.graph.in_degrees.tolist() == [3] * 12
    for n_agents, degree in [(2, 1), (5, 2)]:
        plant = benchmarks.make("scalable_ring", n_agents=n_agents)
        assert plant.graph.in_degrees.tolist() == [degree] * n_agents


def test_scalable_ring_at_a_hundred_thousand_agents_without_a_dense_graph() -> None:
    N = scalable_ring.MAX_AGENTS
    assert N == 100_000
    plant = benchmarks.make("scalable_ring", n_agents=N, seed=7)
    assert plant.n_agents == N and plant.graph.max_degree == 3
    assert plant.graph._dense is None  # 10 GB as a dense int8 matrix
    assert plant.graph.neighbours(0) == (N // 2, N - 2, N - 1)
    rng = np.random.default_rng(6)
    U = rng.uniform(plant.u_lower, plant.u_upper).astype(np.float32)
    Y1 = plant.step(jnp.asarray(plant.y0, jnp.float32), U)
    assert Y1.shape == (N, 2) and bool(jnp.all(jnp.isfinite(Y1)))
    assert bool(jnp.all(jnp.abs(Y1) <= plant.y_upper[0, 0]))
    ref = benchmarks.default_reference("scalable_ring", 3, n_agents=N)
    assert ref.shape == (5, N, 2)
