"""Packed programs (iddc.control._packed): a tree round-trips exactly through its
layout, dtype changes are refused by name, and a packed step computes the step."""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import iddc
from iddc import benchmarks
from iddc.control import Controller, Observation
from iddc.control._packed import Layout, PackedProgram, packer, program


@pytest.fixture(scope="module")
def ring4() -> dict[str, Any]:
    plant = benchmarks.make("ring4_siso")
    model = iddc.fit(iddc.excite(plant, 300, seed=0), hidden=(8,), epochs=10, seed=0, quiet=True)
    return {"plant": plant, "model": model, "ref": benchmarks.default_reference("ring4_siso", 30)}


def _tree() -> dict:
    return {
        "x": jnp.arange(6, dtype=jnp.float32).reshape(2, 3),
        "k": jnp.int32(7),
        "ok": jnp.array([True, False, True]),
        "big": jnp.linspace(0.0, 1.0, 50, dtype=jnp.float32),
        "beta": jnp.asarray(0.5),  # weakly typed, as a hyper-parameter
        "v": jnp.array([-1.5, 2.5], jnp.float32),
        "none": None,
    }


def test_a_tree_round_trips_bitwise_with_dtypes_and_weak_types() -> None:
    tree = _tree()
    layout = Layout.of(tree, limit=10)
    # in flatten (key) order: int32 (k), bool (ok), float32 (v, x) packed; big (50 > 10)
    # and beta (weak) loose
    assert [np.dtype(d).name for d in layout.dtypes] == ["int32", "bool", "float32"]
    assert layout.sizes == (1, 3, 8) and layout.n_loose == 2
    buffers, loose = layout.pack(tree)
    assert [b.shape for b in buffers] == [(1,), (3,), (8,)]
    np.testing.assert_array_equal(buffers[2], [-1.5, 2.5, 0, 1, 2, 3, 4, 5])
    for back in (jax.jit(layout.unpack)((buffers, loose)), layout.unpack_host((buffers, loose))):
        assert back["none"] is None
        for key in ("x", "k", "ok", "big", "beta", "v"):
            np.testing.assert_array_equal(np.asarray(back[key]), np.asarray(tree[key]))
            assert np.asarray(back[key]).dtype == tree[key].dtype, key
    assert jax.jit(layout.unpack)((buffers, loose))["beta"].weak_type
    assert isinstance(layout.unpack_host((buffers, loose))["x"], np.ndarray)


def test_a_leaf_of_another_dtype_is_refused_naming_it() -> None:
    tree = _tree()
    layout = Layout.of(tree)
    bad = {**tree, "k": jnp.float32(7)}
    with pytest.raises(ValueError, match=r"leaf 2 .*float32.*int32.*must not change"):
        layout.pack(bad)
    with pytest.raises(ValueError, match="structure"):
        layout.pack({"x": tree["x"]})
    with pytest.raises(ValueError, match="2 buffers and 0 loose leaves; the layout has 3 and 1"):
        layout.unpack_host(((np.zeros(1), np.zeros(1)), ()))


def test_a_step_that_changes_its_state_dtype_is_refused() -> None:
    state = {"n": jnp.int32(0)}
    prog = PackedProgram(lambda p, s: (p, {"n": s["n"] + 0.5}), Layout.of(jnp.zeros(2)),
                         Layout.of(state))  # fmt: skip
    with pytest.raises(ValueError, match=r"new state's leaf 0 .*float32.*int32"):
        prog(prog.params_layout.pack(jnp.zeros(2)), prog.layout.pack(state))


def test_a_program_whose_output_layout_would_change_is_refused() -> None:
    prog = PackedProgram(lambda p, s, x: (x * 2, s), Layout.of(jnp.zeros(1)),
                         Layout.of({"a": jnp.zeros(2)}))  # fmt: skip
    pp, ps = prog.params_layout.pack(jnp.zeros(1)), prog.layout.pack({"a": jnp.zeros(2)})
    out, _ = prog(pp, ps, jnp.ones(3))
    assert prog.out_host(out).tolist() == [2.0, 2.0, 2.0]
    with pytest.raises(ValueError, match="one program per argument signature"):
        prog(pp, ps, jnp.ones(4, jnp.int32))


def test_programs_are_kept_per_key_and_layouts() -> None:
    p_lay, lay = Layout.of(jnp.zeros(2)), Layout.of({"a": jnp.zeros(3)})

    def fn(p, s):
        return p, s

    first = program(("test", 1), fn, p_lay, lay)
    assert program(("test", 1), fn, p_lay, lay) is first
    assert program(("test", 2), fn, p_lay, lay) is not first
    assert program(("test", [1]), fn, p_lay, lay) is not program(("test", [1]), fn, p_lay, lay)
    assert packer(lay) is packer(Layout.of({"a": jnp.ones(3)}))


def test_the_packed_iddottc_step_is_the_step_to_rounding(ring4) -> None:
    """Five closed-loop steps of IDDOTTC in float64, the state kept packed between
    them, against the controller's own jitted step: the inputs and every state leaf
    agree to float rounding (measured: 2e-13 and 4e-12), in one buffer per dtype
    (at N = 4 every leaf is small). The exception is the diagnostic α of (39), a root
    of a residual that is nearly flat in α (measured 1e-7 apart; the matrices it
    gives agree to 4e-12)."""
    plant, model, ref = ring4["plant"], ring4["model"], ring4["ref"]
    with jax.enable_x64(True):
        ctrl = iddc.IDDOTTC(model, beta=0.5, c=-0.3, dtype=jnp.float64)
        dt = jnp.float64
        state = ctrl.init(jnp.asarray(ref, dt), jnp.asarray(plant.y0, dt))
        dyn, static = eqx.partition(ctrl, eqx.is_array)

        def fn(d, s, o):
            return eqx.combine(d, static).step(s, o)

        prog = PackedProgram(fn, Layout.of(dyn), Layout.of(state))
        params, packed = packer(prog.params_layout)(dyn), packer(prog.layout)(state)
        buffers, loose = packed
        assert len(buffers) <= 3 and len(loose) == 0
        bare = jax.jit(fn)
        paths = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(state)]
        Y = np.asarray(plant.y0)
        for k in range(5):
            obs = Observation(jnp.int32(k), jnp.asarray(Y, dt), jnp.ones(4, bool))
            u_ref, state = bare(dyn, state, obs)
            out, packed = prog(params, packed, obs)
            np.testing.assert_allclose(prog.out_host(out), u_ref, rtol=0, atol=1e-10)
            mine = jax.tree.leaves(prog.layout.unpack_host(packed))
            for path, a, b in zip(paths, mine, jax.tree.leaves(state), strict=True):
                tol = 1e-5 if path.endswith(".alpha") else 1e-9
                np.testing.assert_allclose(a, np.asarray(b), rtol=0, atol=tol, err_msg=path)
            Y = np.asarray(plant.step(jnp.asarray(Y), jnp.asarray(u_ref, jnp.float32)))


def test_the_loop_state_is_read_in_place_and_its_step_counter_is_the_loops(ring4) -> None:
    plant, model = ring4["plant"], ring4["model"]
    loop = iddc.Loop(iddc.IDDOTTC(model), benchmarks.default_reference("ring4_siso", 10))
    assert loop.state is None
    Y = np.asarray(plant.y0)
    for _ in range(3):
        Y = np.asarray(plant.step(jnp.asarray(Y), jnp.asarray(loop(Y))))
    assert isinstance(loop.state.k, np.ndarray) and int(loop.state.k) == loop.k == 3
    assert loop.state.y_prev.shape == (4, 1)
    np.testing.assert_array_equal(loop.state.y_prev, loop.trajectory().Y[-1].astype(np.float32))


class _DitherState(eqx.Module):
    key: jax.Array
    u: jax.Array


class Dither(Controller):
    """A random input of its own: a PRNG key in the state (which is never packed)."""

    @property
    def name(self) -> str:
        return "dither"

    @property
    def n_inputs(self) -> int:
        return 1

    def init(self, reference: jax.Array, y0: jax.Array) -> _DitherState:
        return _DitherState(jax.random.key(3), jnp.zeros((y0.shape[0], 1), y0.dtype))

    def step(self, state: _DitherState, obs: Observation) -> tuple[jax.Array, _DitherState]:
        key, sub = jax.random.split(state.key)
        u = 0.5 * state.u + 0.1 * jax.random.normal(sub, state.u.shape, state.u.dtype)
        return u, _DitherState(key, u)


def test_a_state_with_a_prng_key_loops_packed_as_simulate_does(ring4) -> None:
    plant = ring4["plant"]
    loop = iddc.Loop(Dither(), benchmarks.default_reference("ring4_siso", 8), y0=plant.y0)
    Y = np.asarray(plant.y0)
    for _ in range(8):
        Y = np.asarray(plant.step(jnp.asarray(Y), jnp.asarray(loop(Y))))
    sim = iddc.simulate(plant, Dither(), benchmarks.default_reference("ring4_siso", 8), steps=8)
    np.testing.assert_array_equal(loop.trajectory(Y).U, sim.U)
    assert jax.dtypes.issubdtype(loop.state.key.dtype, jax.dtypes.extended)
    assert isinstance(loop.state.u, np.ndarray)
