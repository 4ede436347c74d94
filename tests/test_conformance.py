"""Conformance of every registered controller kind to the controller interface.

The kinds come from the registry (:data:`iddc.control.KINDS`), so a kind registered
there is tested here without a line added. Each kind, built through
:func:`iddc.make_controller` on a small suite plant (``ring4_siso``) with a quickly
fitted model, must: jit-compile its ``init`` and ``step``; compile its closed loop
once (a controller differing only in hyper-parameter *values*, another fit of the
model, or another plant instance runs the same program); keep every input inside
D_u, also against a reference out of reach; record diagnostics of the documented
shapes (one row per agent or one network-wide value per step; ``saturated`` an (N,)
bool flag); be deterministic (one
seed, one trajectory, bitwise); reject an unknown keyword naming it; and survive a
save and restore of its state (flatten, write, read, unflatten: the loop goes on
with the same inputs, bitwise). Runs in float32, the library's default.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from compile_counter import new_programs

import iddc
from iddc import benchmarks
from iddc._errors import ParameterError
from iddc.control import KINDS, Controller, Observation
from iddc.tuning import SPACES

KIND_NAMES = list(KINDS)

#: Options that keep a kind's programs small here; a kind not listed runs its defaults.
FAST: dict[str, dict[str, Any]] = {"mpc": {"horizon": 3}}

STEPS = 12



@pytest.fixture(scope="module")
def suite() -> dict[str, Any]:
    plant = benchmarks.make("ring4_siso")
    data = iddc.excite(plant, 400, seed=0)
    models = [iddc.fit(data, hidden=(8, 8), epochs=3, seed=s, quiet=True) for s in (0, 1)]
    ref = benchmarks.default_reference("ring4_siso", STEPS)
    return {"plant": plant, "models": models, "ref": ref}


def build(kind: str, suite: dict[str, Any], model: int = 0, plant: Any = None,
          **options: Any) -> Controller:  # fmt: skip
    return iddc.make_controller(
        kind, model=suite["models"][model], plant=plant or suite["plant"],
        options={**FAST.get(kind, {}), **options},
    )  # fmt: skip


def other_values(kind: str) -> dict[str, Any]:
    """Hyper-parameter values other than the defaults: the middle of the kind's tuning
    space (geometric where the space is logarithmic), IDDOTTC's ``c`` negative as the
    suite plant's."""
    out = {}
    for name, (lo, hi, scale) in SPACES.get(kind, {}).items():
        v = math.sqrt(lo * hi) if scale == "log" else 0.5 * (lo + hi)
        out[name] = -v if (kind, name) == ("iddottc", "c") else v
    return out


def observation(k: int, y: jax.Array) -> Observation:
    return Observation(jnp.asarray(k), y, jnp.ones(y.shape[0], bool))


def test_every_registered_kind_is_tested_and_described() -> None:
    assert KIND_NAMES == list(iddc.control.CONTROLLERS)
    assert set(SPACES) <= set(KINDS)  # every tunable kind is a registered one
    for kind, entry in KINDS.items():
        assert entry.description and isinstance(entry.needs_model, bool), kind
        assert callable(entry.build), kind


@pytest.mark.parametrize("kind", KIND_NAMES)
def test_init_and_step_jit_compile(suite: dict[str, Any], kind: str) -> None:
    ctrl = build(kind, suite)
    assert isinstance(ctrl, Controller) and isinstance(ctrl.name, str) and ctrl.name
    plant = suite["plant"]
    ref = jnp.asarray(suite["ref"], jnp.float32)
    y = jnp.full((plant.n_agents, plant.n), 0.1, jnp.float32)
    # jitted with the controller's arrays traced too (not baked in as constants), as
    # the closed loop runs them; the tests below reuse these compiled programs
    state = eqx.filter_jit(ctrl.init)(ref, y)
    assert isinstance(state, tuple) and hasattr(state, "_fields")  # a NamedTuple
    u, new_state = eqx.filter_jit(ctrl.step)(state, observation(0, y))
    assert u.shape == (plant.n_agents, ctrl.n_inputs) == (4, plant.m)
    assert u.dtype == jnp.float32
    assert jax.tree_util.tree_structure(new_state) == jax.tree_util.tree_structure(state)
    for old, new in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(new_state),
                        strict=True):  # fmt: skip
        assert old.shape == new.shape and old.dtype == new.dtype  # a scan-able carry


@pytest.mark.parametrize("kind", KIND_NAMES)
def test_the_closed_loop_compiles_once(suite: dict[str, Any], kind: str) -> None:
    """Other hyper-parameter values, another fit of the model and another instance of
    the plant are leaves of the same program: nothing is compiled again."""
    plant, ref = suite["plant"], suite["ref"]
    first = iddc.simulate(plant, build(kind, suite), ref, STEPS)
    with new_programs() as count:
        again = iddc.simulate(
            benchmarks.make("ring4_siso"),
            build(kind, suite, model=1, plant=benchmarks.make("ring4_siso"),
                  **other_values(kind)),
            ref, STEPS,
        )  # fmt: skip
    assert count["n"] == 0, kind
    assert first.steps == again.steps == STEPS
    if KINDS[kind].needs_model or other_values(kind):
        assert not np.array_equal(first.U, again.U)  # the new values were used


@pytest.mark.parametrize("kind", KIND_NAMES)
@pytest.mark.parametrize("scale", [1.0, 4.0], ids=["reachable", "out-of-reach"])
def test_inputs_stay_inside_the_input_box(suite: dict[str, Any], kind: str, scale: float) -> None:
    plant = suite["plant"]
    traj = iddc.simulate(plant, build(kind, suite), scale * suite["ref"], STEPS, seed=1)
    assert traj.steps >= 1 and traj.U.shape[1:] == (4, 1)
    assert np.all(np.isfinite(traj.U)), kind
    assert np.all(traj.U >= plant.u_lower) and np.all(traj.U <= plant.u_upper), kind
    if scale > 1.0:  # out of reach: some agent sits on a bound, and says so
        assert traj.diagnostics["saturated"].any(), kind


@pytest.mark.parametrize("kind", KIND_NAMES)
def test_diagnostics_have_one_row_per_agent_and_step(suite: dict[str, Any], kind: str) -> None:
    plant, ref = suite["plant"], suite["ref"]
    ctrl = build(kind, suite)
    init = eqx.filter_jit(ctrl.init)  # the programs test_init_and_step_jit_compile compiled
    state = init(jnp.asarray(ref, jnp.float32), jnp.zeros((4, 1), jnp.float32))
    _, state = eqx.filter_jit(ctrl.step)(state, observation(0, jnp.zeros((4, 1), jnp.float32)))
    diag = ctrl.diagnostics(state)
    assert isinstance(diag, dict) and "saturated" in diag, kind
    assert diag["saturated"].shape == (plant.n_agents,) and diag["saturated"].dtype == bool
    for key, value in diag.items():  # per agent, or one network-wide value (a norm of Ĝ)
        assert value.shape == () or value.shape[0] == plant.n_agents, (kind, key, value.shape)
    traj = iddc.simulate(plant, ctrl, ref, STEPS)
    for key, value in diag.items():
        assert traj.diagnostics[key].shape == (STEPS, *value.shape), (kind, key)


@pytest.mark.parametrize("kind", KIND_NAMES)
def test_one_seed_gives_one_trajectory_bitwise(suite: dict[str, Any], kind: str) -> None:
    noisy = benchmarks.make("ring4_siso", noise_std=0.02)
    ref = suite["ref"]
    a = iddc.simulate(noisy, build(kind, suite, plant=noisy), ref, STEPS, seed=3)
    b = iddc.simulate(noisy, build(kind, suite, plant=noisy), ref, STEPS, seed=3)
    c = iddc.simulate(noisy, build(kind, suite, plant=noisy), ref, STEPS, seed=4)
    np.testing.assert_array_equal(a.Y, b.Y)
    np.testing.assert_array_equal(a.Y_measured, b.Y_measured)
    np.testing.assert_array_equal(a.U, b.U)
    assert a.diagnostics.keys() == b.diagnostics.keys()
    for key in a.diagnostics:
        np.testing.assert_array_equal(a.diagnostics[key], b.diagnostics[key], err_msg=key)
    assert not np.array_equal(a.Y_measured, c.Y_measured)  # the seed is the noise's


@pytest.mark.parametrize("kind", KIND_NAMES)
def test_an_unknown_keyword_is_rejected_by_name(suite: dict[str, Any], kind: str) -> None:
    with pytest.raises(ParameterError, match=rf"controller '{kind}'.*'no_such_option'"):
        build(kind, suite, no_such_option=1)


@pytest.mark.parametrize("kind", KIND_NAMES)
def test_a_saved_and_restored_state_continues_the_loop_bitwise(
    suite: dict[str, Any], kind: str, tmp_path: Path
) -> None:
    plant, ref = suite["plant"], jnp.asarray(suite["ref"], jnp.float32)
    ctrl = build(kind, suite)
    step = eqx.filter_jit(ctrl.step)
    plant_step = eqx.filter_jit(plant.step)
    y = jnp.zeros((4, 1), jnp.float32)
    state = eqx.filter_jit(ctrl.init)(ref, y)

    def run(state: Any, y: jax.Array, ks: range) -> tuple[list[np.ndarray], Any, jax.Array]:
        inputs = []
        for k in ks:
            u, state = step(state, observation(k, y))
            inputs.append(np.asarray(u))
            y = plant_step(y, u).astype(jnp.float32)
        return inputs, state, y

    _, state, y = run(state, y, range(5))
    leaves, treedef = jax.tree_util.tree_flatten(state)
    np.savez(tmp_path / "state.npz", **{f"leaf{i}": np.asarray(x) for i, x in enumerate(leaves)})
    with np.load(tmp_path / "state.npz", allow_pickle=False) as z:
        loaded = [jnp.asarray(z[f"leaf{i}"]) for i in range(len(leaves))]
    restored = jax.tree_util.tree_unflatten(treedef, loaded)
    for a, b in zip(leaves, loaded, strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
    going_on, _, _ = run(state, y, range(5, 10))
    resumed, _, _ = run(restored, y, range(5, 10))
    for k, (u, v) in enumerate(zip(going_on, resumed, strict=True)):
        np.testing.assert_array_equal(u, v, err_msg=f"{kind}, step {5 + k}")
