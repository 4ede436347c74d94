"""Compile once: values are leaves, the closed loop is one compiled scan.

Models, plants and controllers that differ only in array values (another fit,
another plant instance or noise level, other hyper-parameter values) must share
compiled code; the compiled rollout must give the Python loop's trajectories bitwise
(CPU, XLA's default code generator; float32, and float64 where a case asks for it),
including every way a run can stop early.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from compile_counter import new_programs
from test_faults import Probe, reference, ring3, unstable

import iddc
from iddc import Status, benchmarks
from iddc._runtime import FAST_COMPILE_FLAG
from iddc.testing import changed_plant


@pytest.fixture(scope="module")
def ring4() -> dict[str, Any]:
    plant = benchmarks.make("ring4_siso")
    data = iddc.excite(plant, 400, seed=0)
    models = [iddc.fit(data, hidden=(8, 8), epochs=3, seed=s, quiet=True) for s in (0, 1)]
    return {"plant": plant, "models": models, "ref": benchmarks.default_reference("ring4_siso", 40)}


def test_a_new_fit_plant_instance_or_hyper_parameter_value_compiles_nothing(ring4) -> None:
    plant, (m0, m1), ref = ring4["plant"], ring4["models"], ring4["ref"]
    assert m0.fit_info["seconds"] != m1.fit_info["seconds"]  # two fits, with their own reports
    iddc.simulate(plant, iddc.IDDOTTC(m0, beta=0.5, c=-0.3), ref, 40)  # warm-up
    iddc.simulate(plant, iddc.MFAC(plant), ref, 40)
    iddc.simulate(plant, iddc.PID(plant), ref, 40)
    iddc.simulate(plant, iddc.OneStepInverse(m0), ref, 40)
    with new_programs() as count:
        other_plant = benchmarks.make("ring4_siso")  # a new instance (and its checks)
        a = iddc.simulate(other_plant, iddc.IDDOTTC(m1, beta=0.5, c=-0.3), ref, 40)
        b = iddc.simulate(
            plant, iddc.IDDOTTC(m0, beta=0.9, c=-0.2, eps=1e-2, rcond=1e-5), ref, 40
        )
        iddc.simulate(plant, iddc.MFAC(plant, rho=1.0, lam=0.3, eta=0.5, mu=2.0), ref, 40)
        iddc.simulate(plant, iddc.PID(plant, kp=0.2, ki=0.1, kd=0.05), ref, 40)
        iddc.simulate(plant, iddc.OneStepInverse(m1), ref, 40)
    assert count["n"] == 0
    assert a.ok and b.ok
    assert not np.array_equal(a.U, b.U)  # the values did change the runs


class _Widening(Probe):
    """A Probe whose state's ``y`` comes back float64 from a float32 one (a numpy
    float64 factor, in 64-bit mode): the loop carry must widen to the step's dtypes."""

    def step(self, state: Any, obs: Any) -> Any:
        u, new = super().step(state, obs)
        return u, new._replace(y=new.y * np.float64(1.0))


def test_a_loop_that_compiles_nothing_traces_nothing_either(ring4) -> None:
    """The loop carry's dtypes come from a trace of the controller's step
    (``_rollout.widened``), kept per structure: a second loop of the same structures
    traces nothing, and a state that widens is widened from the kept dtypes as from a
    fresh trace (the bitwise case "a state that widens" below checks both loops)."""
    from iddc import _rollout
    from iddc.control import Observation

    plant, (m0, m1), ref = ring4["plant"], ring4["models"], ring4["ref"]
    iddc.simulate(plant, iddc.IDDOTTC(m0, beta=0.5, c=-0.3), ref, 40)
    with jax.enable_x64(True):
        probe = _Widening(u_value=0.1)
        first = iddc.simulate(ring3(), probe, reference(), 30)
        with new_programs() as count:
            again = iddc.simulate(ring3(), _Widening(u_value=0.2), reference(), 30)
        y0 = jnp.zeros((3, 1), jnp.float32)
        state = probe.init(jnp.asarray(reference(), jnp.float32), y0)
        obs = Observation(np.int32(0), y0, jnp.ones(3, bool))
        kept = _rollout.widened(probe, state, obs)
        fresh = _rollout._cast(state, _rollout._widened_dtypes(probe, state, obs))
    with new_programs() as count32:
        a = iddc.simulate(plant, iddc.IDDOTTC(m1, beta=0.9, c=-0.2), ref, 40)
    assert count == count32 == {"n": 0, "traces": 0}, (count, count32)
    assert a.ok and first.ok and again.ok
    assert np.all(first.U == np.float32(0.1)) and np.all(again.U == np.float32(0.2))
    # the kept dtypes are a fresh trace's: the float32 y widened to float64
    assert [x.dtype for x in jax.tree_util.tree_leaves(kept)] == [
        x.dtype for x in jax.tree_util.tree_leaves(fresh)
    ]
    assert kept.y.dtype == jnp.float64 and state.y.dtype == jnp.float32


class _Widening32(_Widening):
    """:class:`_Widening` with every leaf's dtype given (int32 k, float32 y): the same
    signature in 32- and 64-bit mode, and a state that widens in 64-bit mode only."""

    def init(self, reference: Any, y0: Any) -> Any:
        s = super().init(reference, y0)
        return s._replace(k=jnp.asarray(0, jnp.int32), y=jnp.asarray(y0, jnp.float32))


def test_the_kept_dtypes_belong_to_the_precision_mode_they_were_found_in() -> None:
    """The same leaves widen in 64-bit mode and not in 32-bit mode: a 32-bit loop
    first must not hand its (unwidened) carry to the 64-bit loop after it, whose scan
    would then refuse a carry whose dtypes change."""

    def probe() -> Any:
        return _Widening32(u_value=jnp.float32(0.1), nan_at=jnp.int32(-1))

    narrow = iddc.simulate(ring3(), probe(), reference(), 30)
    with jax.enable_x64(True):
        wide = iddc.simulate(ring3(), probe(), reference(), 30)
    assert narrow.ok and wide.ok
    assert narrow.diagnostics["seen_y"].dtype == np.float32
    assert wide.diagnostics["seen_y"].dtype == np.float64
    np.testing.assert_allclose(wide.Y, narrow.Y, rtol=1e-6, atol=1e-6)
    # a Python leaf keys by its type too: 1 == 1.0, but they trace as int32 and float32
    from iddc._rollout import signature

    assert signature((1,)) != signature((1.0,)) and signature((1,)) == signature((1,))


def test_plants_of_one_family_share_code_across_parameter_draws_and_noise() -> None:
    ref = benchmarks.default_reference("scalable_ring", 20, n_agents=6)
    p0 = benchmarks.make("scalable_ring", n_agents=6, seed=0, noise_std=0.01)
    iddc.simulate(p0, iddc.Oracle(p0), ref, 20)
    with new_programs() as count:
        p1 = benchmarks.make("scalable_ring", n_agents=6, seed=1, noise_std=0.02)
        t = iddc.simulate(p1, iddc.Oracle(p1), ref, 20)
    assert count["n"] == 0 and t.ok
    # the parameters really are the new draw's
    assert not np.array_equal(p1.params["a1"], p0.params["a1"])


def test_the_theorem2_monitor_compiles_once_per_shape(ring4) -> None:
    plant, (m0, m1), ref = ring4["plant"], ring4["models"], ring4["ref"]
    t0 = iddc.simulate(plant, iddc.IDDOTTC(m0), ref, 40)
    t1 = iddc.simulate(plant, iddc.IDDOTTC(m1, beta=0.8), ref, 40)
    r0 = iddc.theorem2_monitor(plant, t0, beta=0.5)
    with new_programs() as count:
        r1 = iddc.theorem2_monitor(benchmarks.make("ring4_siso"), t1, beta=0.8)
    assert count["n"] == 0
    assert not np.array_equal(r0.delta_c, r1.delta_c, equal_nan=True)


def test_fit_reports_do_not_enter_the_pytree_structure(ring4) -> None:
    m0, m1 = ring4["models"]
    assert jax.tree_util.tree_structure(m0) == jax.tree_util.tree_structure(m1)
    assert m0.fit_info["hyper_parameters"]["seed"] == 0
    assert m1.fit_info["hyper_parameters"]["seed"] == 1


def test_hyper_parameters_are_traced_values_that_take_the_arrays_dtype() -> None:
    plant = ring3()
    ctrl = iddc.IDDOTTC(plant, beta=0.7, dtype=jnp.float32)
    assert float(ctrl.beta) == pytest.approx(0.7, rel=1e-7) and ctrl.beta.weak_type  # float32 0.7
    leaves = jax.tree_util.tree_leaves(ctrl)
    assert any(leaf is ctrl.beta for leaf in leaves)  # a leaf, not static structure
    pid = iddc.PID(plant, kp=0.4)
    traj = iddc.simulate(plant, pid, reference(), 5)
    assert traj.diagnostics["saturated"].dtype == bool
    assert float(pid.kp) == pytest.approx(0.4, rel=1e-7)


# ----------------------------------------------------------- the compiled loop
def _x64_plus(plant: Any) -> Any:
    return iddc.IDDOTTC.plus(plant, dtype=jnp.float64)


_CASES: dict[str, Callable[[], tuple[Any, Any, Any, int, dict[str, Any]]]] = {
    "iddottc with noise": lambda: (
        ring3(noise_std=0.02), iddc.IDDOTTC(ring3(), c=-0.3, dtype=jnp.float64), reference(),
        30, {"seed": 3},
    ),
    "plus, plant change": lambda: (
        benchmarks.make("ring4_siso"), _x64_plus(benchmarks.make("ring4_siso")),
        benchmarks.default_reference("ring4_siso", 70), 70,
        {"plant_change": (35, changed_plant(benchmarks.make("ring4_siso"), 1.3))},
    ),
    "mfac, longer than a chunk": lambda: (
        ring3(), iddc.MFAC(ring3()), reference(150), 150, {}
    ),
    "diverges past the bound": lambda: (
        unstable(), Probe(u_value=0.0), reference(), 30, {"y0": [0.3]}
    ),
    "output turns nan": lambda: (
        unstable(nan_above=1.0), Probe(), reference(), 30, {"y0": [[0.3], [0.01], [0.01]]}
    ),
    "non-finite input": lambda: (ring3(), Probe(u_value=0.1, nan_at=3), reference(), 30, {}),
    "saturating pid": lambda: (ring3(), iddc.PID(ring3()), 5.0 * reference(), 30, {}),
    "a state that widens": lambda: (ring3(), _Widening(u_value=0.1), reference(), 30, {}),
    "float32 controller, float64 model": lambda: (
        ring3(), iddc.IDDOTTC.plus(_float64_model(), dtype=jnp.float32), reference(), 30, {}
    ),
}


def _float64_model() -> Any:
    """A model whose map returns float64 from float32 inputs (a numpy float64
    constant); the controller keeps its state in float32 (:class:`_Widening` is a
    state that widens)."""

    def local(y: Any, phi: Any, u: Any) -> Any:
        return np.float64(0.5) * jnp.tanh(y) + 0.2 * phi.sum(1) + np.float64(0.9) * u

    return iddc.Plant.from_local(iddc.Graph.ring(3), local, n=1, m=1, u_bounds=(-1, 1))


_RUNS: dict[str, tuple[Any, Any]] = {}

#: The cases whose programs XLA's element-wise emitter (the suite's setting) fuses
#: differently inside the scan and alone: run with XLA's default code generator.
_DEFAULT_CODEGEN = ("plus, plant change",)


def _run_case(case: str) -> tuple[Any, Any]:
    with jax.enable_x64(True):
        plant, ctrl, ref, steps, kw = _CASES[case]()
        fast = iddc.simulate(plant, ctrl, ref, steps, compiled=True, **kw)
        slow = iddc.simulate(plant, ctrl, ref, steps, compiled=False, **kw)
    return fast, slow


def save_runs(folder: str) -> None:
    """The :data:`_DEFAULT_CODEGEN` cases by both loops into ``folder`` (the child
    process below)."""
    for i, case in enumerate(_DEFAULT_CODEGEN):
        for run, name in zip(_run_case(case), ("compiled", "python"), strict=True):
            run.save(Path(folder) / f"{i}-{name}.npz")


def _fast_compile_flag() -> bool:
    return FAST_COMPILE_FLAG in os.environ.get("XLA_FLAGS", "").split()


def _compiled_and_python(case: str) -> tuple[Any, Any]:
    """The case run by the compiled loop and by the Python loop (each case once per
    module: the bitwise test and the early-stop test below read the same runs).

    Bitwise equality needs XLA to compile the controller's and the plant's operations
    alike inside the scan and alone. Its default code generator does; the element-wise
    emitter that ``iddc.prefer_fast_compilation`` selects (the suite's setting, as the
    command line's) does for every case but :data:`_DEFAULT_CODEGEN` (``plus``: some
    reductions fuse differently in the two programs, 1e-14 apart in float64,
    ``test_..._to_rounding`` below). So where that flag is on, those cases run once in
    a child process with XLA's default; the others run here, in the suite's setting."""
    if case in _DEFAULT_CODEGEN and case not in _RUNS and _fast_compile_flag():
        with tempfile.TemporaryDirectory() as tmp:
            env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
            code = ("import sys; sys.path.insert(0, sys.argv[1]); import iddc; "
                    "iddc.use_compilation_cache(); import test_compile_once as t; "
                    "t.save_runs(sys.argv[2])")  # fmt: skip
            out = subprocess.run(
                [sys.executable, "-c", code, str(Path(__file__).parent), tmp],
                env={**env, "IDDC_XLA_FLAGS": "off"}, capture_output=True, text=True,
                timeout=900,
            )  # fmt: skip
            assert out.returncode == 0, out.stderr[-3000:]
            for i, name in enumerate(_DEFAULT_CODEGEN):
                _RUNS[name] = tuple(
                    iddc.Trajectory.load(Path(tmp) / f"{i}-{run}.npz")
                    for run in ("compiled", "python")
                )  # type: ignore[assignment]
    if case not in _RUNS:
        _RUNS[case] = _run_case(case)
    return _RUNS[case]


@pytest.mark.parametrize("case", list(_CASES))
def test_the_compiled_loop_equals_the_python_loop_bitwise(case: str) -> None:
    fast, slow = _compiled_and_python(case)
    assert fast.status == slow.status and fast.message == slow.message
    for name in ("Y", "Y_measured", "U", "held"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert a.shape == b.shape and a.dtype == b.dtype, name
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert fast.diagnostics.keys() == slow.diagnostics.keys()
    for key in slow.diagnostics:
        np.testing.assert_array_equal(fast.diagnostics[key], slow.diagnostics[key], err_msg=key)


def test_with_the_fast_compile_flag_the_loops_agree_to_rounding() -> None:
    """In this process's own setting (the command line's), the case whose programs XLA's
    element-wise emitter fuses differently: the same run to float64 rounding."""
    fast, slow = _run_case("plus, plant change")
    assert fast.status == slow.status == Status.SUCCESS
    for name in ("Y", "Y_measured", "U"):
        np.testing.assert_allclose(getattr(fast, name), getattr(slow, name), rtol=1e-11,
                                   atol=1e-13, err_msg=name)  # fmt: skip


def test_the_early_stops_are_the_documented_ones() -> None:
    """The bitwise cases above really cover each way a run can end (both loops)."""
    statuses = {}
    for case in _CASES:
        fast, slow = _compiled_and_python(case)
        assert fast.status == slow.status, case
        statuses[case] = fast.status
    with jax.enable_x64(True):  # the default loop (compiled=None) picks the same ends
        for case in ("diverges past the bound", "output turns nan", "non-finite input",
                     "mfac, longer than a chunk"):  # fmt: skip
            plant, ctrl, ref, steps, kw = _CASES[case]()
            assert iddc.simulate(plant, ctrl, ref, steps, **kw).status == statuses[case], case
    assert statuses["diverges past the bound"] == Status.DIVERGED
    assert statuses["output turns nan"] == Status.DIVERGED
    assert statuses["non-finite input"] == Status.NONFINITE_INPUT
    assert statuses["mfac, longer than a chunk"] == Status.SUCCESS


def test_compiled_true_where_the_plant_is_not_a_jax_function_is_an_error() -> None:
    def fault(k: int, y: np.ndarray) -> np.ndarray:
        return y

    with pytest.raises(iddc.ParameterError, match="compiled=True needs a plant that is a JAX"):
        iddc.simulate(ring3(), Probe(), reference(), 5, compiled=True, measurement_fault=fault)
    # the default falls back to the Python loop there, and still runs
    assert iddc.simulate(ring3(), Probe(), reference(), 5, measurement_fault=fault).ok


def test_a_host_callback_in_the_plant_selects_the_python_loop() -> None:
    from iddc import _rollout

    def step(Y: Any, U: Any) -> Any:
        shape = jax.ShapeDtypeStruct(Y.shape, Y.dtype)
        return jax.pure_callback(lambda y: np.asarray(0.5 * y, y.dtype), shape, Y) + U

    plant = iddc.Plant(iddc.Graph.ring(3), 1, 1, step, u_bounds=(-1, 1), check=False)
    assert not _rollout.can_compile(plant, jnp.float32)
    assert _rollout.can_compile(ring3(), jnp.float32)


def test_the_precompiled_untrained_model_serves_the_fitted_one(ring4) -> None:
    """``iddc run`` compiles every loop with an untrained model while the model
    trains: the fitted one (which carries a validation report, the Kalman filter's
    prior) must find those programs, for the paper's law and plus alike."""
    plant, (m0, _), ref = ring4["plant"], ring4["models"], ring4["ref"]
    untrained = iddc.Model.untrained(plant.graph, plant.n, plant.m, hidden=(8, 8),
                                     u_bounds=(plant.u_lower, plant.u_upper))  # fmt: skip
    # alpha_grid=14 (a static option) is used by no other test here: the programs the
    # fitted model finds are the untrained model's, whatever ran before
    for make in (lambda m: iddc.IDDOTTC(m, c=-0.3, alpha_grid=14),
                 lambda m: iddc.IDDOTTC.plus(m, c=-0.3, alpha_grid=14)):  # fmt: skip
        iddc.simulate(plant, make(untrained), ref, 40)
        with new_programs() as count:
            assert iddc.simulate(plant, make(m0), ref, 40).ok
        assert count["n"] == 0


def test_horizons_of_one_bucket_share_the_loop_and_agree_step_for_step(ring4) -> None:
    """Controllers keep the reference in their state, padded to whole chunks of steps
    (64 rows): horizons 30 and 60 (32 and 62 rows) run one program, and the shorter
    run is the longer one's first 30 steps, bitwise (the padding is never read)."""
    m0 = ring4["models"][0]
    ref = benchmarks.default_reference("ring4_siso", 60)
    noisy = benchmarks.make("ring4_siso", noise_std=0.01)
    short = iddc.simulate(noisy, iddc.IDDOTTC(m0, c=-0.25, alpha_grid=10), ref[:32], 30, seed=3)
    with new_programs() as count:
        long = iddc.simulate(noisy, iddc.IDDOTTC(m0, c=-0.25, alpha_grid=10), ref, 60, seed=3)
    assert count["n"] == 0
    assert short.ok and long.ok and long.steps == 60
    np.testing.assert_array_equal(short.Y, long.Y[:31])
    np.testing.assert_array_equal(short.U, long.U[:30])
