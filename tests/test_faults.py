"""Faults at run time: held measurements, failing plants, divergence, rank deficiency,
saturation. Each is flagged or ends the run with a status; nothing is silently garbage.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import iddc
from iddc import Controller, Graph, Observation, Plant, Status, Trajectory
from iddc.control import KINDS

STEPS = 30


def _ring3_local(y: Any, phi: Any, u: Any, params: Any) -> Any:
    return 0.5 * jnp.tanh(y) + 0.2 * phi.sum(1) + params["b"].astype(y.dtype) * u


def ring3(gain: Any = 1.0, **kwargs: Any) -> Plant:
    """Three stable SISO agents on a ring; ``gain`` (3,) is each agent's input gain.

    One module-level local map with the gains as ``params`` (pytree leaves): every
    ring3 shares its compiled programs, whatever its gains, bounds or noise."""
    b = jnp.asarray(np.broadcast_to(np.asarray(gain, float), (3,))[:, None])
    return Plant.from_local(Graph.ring(3), _ring3_local, n=1, m=1,
                            **{"u_bounds": (-1, 1), "params": {"b": b}, **kwargs})  # fmt: skip


def reference(steps: int = STEPS, amplitude: float = 0.4) -> np.ndarray:
    k = np.arange(steps + 2)[:, None, None]
    return amplitude * np.sin(2 * np.pi * k / 20 + np.arange(3)[None, :, None])


class _State(NamedTuple):
    k: jax.Array
    valid: jax.Array
    y: jax.Array


class Probe(Controller):
    """A controller that records what it was shown and outputs ``u_of(k)``.

    ``u_value`` and ``nan_at`` are array leaves, not static fields: every Probe on
    one plant shares one compiled loop, whatever the values."""

    u_value: jax.Array = eqx.field(default=0.0, converter=jnp.asarray)
    nan_at: jax.Array = eqx.field(default=-1, converter=jnp.asarray)

    @property
    def name(self) -> str:
        return "probe"

    @property
    def n_inputs(self) -> int:
        return 1

    def init(self, reference: Any, y0: Any) -> _State:
        return _State(jnp.asarray(0), jnp.ones(y0.shape[0], bool), jnp.asarray(y0))

    def step(self, state: _State, obs: Observation) -> tuple[jax.Array, _State]:
        u = jnp.full((obs.y.shape[0], 1), self.u_value, obs.y.dtype)
        u = jnp.where(state.k == self.nan_at, jnp.nan, u)
        return u, _State(state.k + 1, obs.valid, obs.y)

    def diagnostics(self, state: _State) -> dict[str, jax.Array]:
        return {"seen_valid": state.valid, "seen_y": state.y}


def assert_clean(traj: Trajectory) -> None:
    """No NaN/inf in what a run reports, and metrics computed without a warning."""
    for name in ("Y", "Y_measured", "U", "reference"):
        assert np.all(np.isfinite(getattr(traj, name))), name
    traj.metrics()


# ------------------------------------------------------------- held measurements
class NaNSensor(Plant):
    """ring3 whose sensor of agent 1 returns NaN at steps 5, 6, 7 (and inf at 12)."""

    def measure(self, Y: Any, key: Any) -> Any:
        self.calls = getattr(self, "calls", 0) + 1
        k = self.calls - 1
        Y = np.array(Y, dtype=float)
        if k in (5, 6, 7):
            Y[1] = np.nan
        if k == 12:
            Y[1, 0] = np.inf
        return jnp.asarray(Y)


def test_a_nan_measurement_is_held_flagged_and_the_loop_goes_on() -> None:
    base = ring3()
    plant = NaNSensor(base.graph, 1, 1, base._step_raw, u_bounds=(-1, 1))
    traj = iddc.simulate(plant, Probe(u_value=0.3), reference(), STEPS)
    assert traj.status == Status.SUCCESS and traj.steps == STEPS
    held = np.argwhere(traj.held)
    assert held.tolist() == [[5, 1], [6, 1], [7, 1], [12, 1]]
    for k in (5, 6, 7):  # the last valid value: y_1(4)
        assert traj.Y_measured[k, 1] == traj.Y_measured[4, 1] == traj.Y[4, 1]
    assert traj.Y_measured[12, 1] == traj.Y[11, 1]
    np.testing.assert_array_equal(traj.Y_measured[~traj.held], traj.Y[~traj.held])
    # the controller was told which measurements were lost, and saw the held value
    seen = traj.diagnostics["seen_valid"]
    assert (~seen).sum() == 4 and not seen[5, 1] and not seen[12, 1]
    np.testing.assert_array_equal(traj.diagnostics["seen_y"], traj.Y_measured[:STEPS])
    assert traj.metrics()["held_measurements"] == 4
    assert_clean(traj)


def test_the_measurement_fault_hook_loses_values_and_whole_steps() -> None:
    plant = ring3()

    def fault(k: int, y: np.ndarray) -> np.ndarray | None:
        if k == 0:
            y[2] = np.nan  # no valid value yet: the initial output stands in
        if k == 3:
            return None  # nothing arrived at step 3
        if k in (8, 9):
            y[0] = -np.inf
        return y

    y0 = np.array([[0.1], [-0.2], [0.3]])
    ctrl = iddc.IDDOTTC(plant, c=-0.3)
    traj = iddc.simulate(plant, ctrl, reference(), STEPS, y0=y0, measurement_fault=fault)
    assert traj.ok and traj.steps == STEPS, traj.message
    expected = np.zeros((STEPS + 1, 3), bool)
    expected[0, 2] = expected[3, :] = expected[8, 0] = expected[9, 0] = True
    np.testing.assert_array_equal(traj.held, expected)
    assert traj.Y_measured[0, 2, 0] == 0.3
    np.testing.assert_array_equal(traj.Y_measured[3], traj.Y[2])
    assert traj.Y_measured[9, 0] == traj.Y[7, 0]
    assert_clean(traj)
    # the error still converges: holding a value for a few steps is not a catastrophe
    assert np.abs(traj.error[-5:]).max() < 0.05


def test_a_measurement_fault_of_the_wrong_shape_is_an_error() -> None:
    with pytest.raises(iddc.ShapeError, match=r"measurement_fault returned shape \(2, 1\) at "
                       r"step 0; expected \(3, 1\)"):  # fmt: skip
        iddc.simulate(ring3(), Probe(), reference(), 5, measurement_fault=lambda k, y: y[:2])


# ------------------------------------------------------------- failing plants
class FlakyPlant(Plant):
    """ring3 whose step raises on its ``fail_at``-th call (a hardware link dropping)."""

    fail_at = 7

    def step(self, Y: Any, U: Any) -> Any:
        self.calls = getattr(self, "calls", 0) + 1
        if self.calls - 1 == self.fail_at:
            raise ConnectionError("actuator bus timed out")
        return super().step(Y, U)


def test_a_plant_step_that_raises_ends_the_run_with_a_status_keeping_every_step() -> None:
    base = ring3()
    plant = FlakyPlant(base.graph, 1, 1, base._step_raw, u_bounds=(-1, 1))
    traj = iddc.simulate(plant, iddc.IDDOTTC(base, c=-0.3), reference(), STEPS)
    assert traj.status == Status.PLANT_FAILED and not traj.ok
    assert "step 7: ConnectionError: actuator bus timed out" in traj.message
    assert traj.steps == 7 and traj.Y.shape == (8, 3, 1) and traj.held.shape == (8, 3)
    # the fault-free run, compiled; 15 steps (past the fault at 7) share its program
    # with test_saturation_is_flagged_for_every_controller_kind[iddottc]
    full = iddc.simulate(base, iddc.IDDOTTC(base, c=-0.3), reference(), 15)
    np.testing.assert_array_equal(traj.Y, full.Y[:8])  # everything up to the fault is kept
    np.testing.assert_array_equal(traj.U, full.U[:7])
    for key, series in traj.diagnostics.items():
        assert series.shape[0] == 7, key
    assert_clean(traj)


def test_a_jax_runtime_error_inside_the_plant_is_a_status_not_a_traceback() -> None:
    """A plant calling out of JAX (a simulator, a device) fails inside XLA at step 4."""
    calls = {"n": 0}

    def device(y: np.ndarray) -> np.ndarray:
        calls["n"] += 1
        if calls["n"] == 5:
            raise RuntimeError("device returned an error frame")
        return np.asarray(0.5 * y, dtype=y.dtype)

    def step(Y: Any, U: Any) -> Any:
        shape = jax.ShapeDtypeStruct(Y.shape, Y.dtype)
        return jax.pure_callback(device, shape, Y) + 0.2 * Y[jnp.array([2, 0, 1])] + U

    plant = Plant(Graph.ring(3), 1, 1, step, u_bounds=(-1, 1), check=False)
    traj = iddc.simulate(plant, Probe(u_value=0.1), reference(), STEPS)
    assert traj.status == Status.PLANT_FAILED and traj.steps == 4
    assert "step 4" in traj.message and "device returned an error frame" in traj.message
    assert_clean(traj)


class BrokenSensor(Plant):
    def measure(self, Y: Any, key: Any) -> Any:
        self.calls = getattr(self, "calls", 0) + 1
        if self.calls == 6:
            raise OSError("sensor unplugged")
        return Y


def test_a_measurement_that_raises_ends_the_run_with_a_status() -> None:
    base = ring3()
    plant = BrokenSensor(base.graph, 1, 1, base._step_raw, u_bounds=(-1, 1))
    traj = iddc.simulate(plant, Probe(u_value=0.2), reference(), STEPS)
    assert traj.status == Status.PLANT_FAILED
    assert "measurement at step 5: OSError: sensor unplugged" in traj.message
    assert traj.steps == 5 and traj.Y.shape == (6, 3, 1)
    assert traj.held[5].all() and not traj.held[:5].any()  # y(5) never arrived: held
    np.testing.assert_array_equal(traj.Y_measured[5], traj.Y[4])
    assert_clean(traj)


# ------------------------------------------------------------- divergence
def _unstable_step(Y: Any, U: Any) -> Any:
    return 1.8 * Y + 0.1 * Y[jnp.array([2, 0, 1])] + U


def _unstable_nan_step(Y: Any, U: Any, nan_above: Any) -> Any:
    return jnp.where(jnp.abs(Y) > nan_above, jnp.nan, _unstable_step(Y, U))


def unstable(nan_above: float | None = None) -> Plant:
    """A diverging ring of 3 (module-level steps: every instance shares its programs);
    with ``nan_above`` its output turns NaN once |y| exceeds that value."""
    if nan_above is None:
        return Plant(Graph.ring(3), 1, 1, _unstable_step, u_bounds=(-1, 1), y_bounds=(-2, 2))
    return Plant(Graph.ring(3), 1, 1, _unstable_nan_step, u_bounds=(-1, 1), y_bounds=(-2, 2),
                 params=float(nan_above))  # fmt: skip


def test_divergence_stops_the_run_with_a_status() -> None:
    plant = unstable()
    traj = iddc.simulate(plant, Probe(u_value=0.0), reference(), STEPS, y0=[0.3])
    assert traj.status == Status.DIVERGED
    bound = 10 * 2.0  # default: 10 × the largest bound of D_y
    assert f"> {bound:.3g}" in traj.message
    assert np.abs(traj.error[-1]).max() > bound >= np.abs(traj.error[:-1]).max()
    assert traj.steps < STEPS
    traj.metrics()  # no warning on the diverged record
    tight = iddc.simulate(plant, Probe(u_value=0.0), reference(), STEPS, y0=[0.3],
                          divergence_bound=1.0)  # fmt: skip
    assert tight.status == Status.DIVERGED and tight.steps < traj.steps
    assert np.abs(tight.error[:-1]).max() <= 1.0 < np.abs(tight.error[-1]).max()


def test_a_plant_output_that_turns_nan_is_divergence_named_by_agent() -> None:
    plant = unstable(nan_above=1.0)
    traj = iddc.simulate(plant, Probe(u_value=0.0), reference(), STEPS, y0=[[0.3], [0.01], [0.01]])
    assert traj.status == Status.DIVERGED
    assert "the outputs of agents [0] are not finite" in traj.message
    assert np.isnan(traj.Y[-1, 0]).all() and np.isfinite(traj.Y[:-1]).all()
    traj.metrics()  # no RuntimeWarning on all-NaN rows


def test_a_non_finite_controller_input_stops_the_run() -> None:
    traj = iddc.simulate(ring3(), Probe(u_value=0.1, nan_at=3), reference(), STEPS)
    assert traj.status == Status.NONFINITE_INPUT and traj.steps == 3
    assert "(step 3, agents [0, 1, 2])" in traj.message
    assert_clean(traj)


# ------------------------------------------------------------- rank deficiency
def test_a_rank_deficient_input_jacobian_is_regularised_and_flagged() -> None:
    """Agent 2 has no input authority (F_{2,u} = 0: A4 fails): the gain solve (47) is
    Tikhonov-filtered, flagged ``ill_conditioned`` for that agent only, never NaN."""
    plant = ring3(gain=[1.0, 1.0, 0.0])
    traj = iddc.simulate(plant, iddc.IDDOTTC(plant, c=-0.3), reference(), STEPS)
    assert traj.ok, traj.message
    ill = traj.diagnostics["ill_conditioned"]
    assert ill[2:, 2].all() and not ill[:, :2].any()
    assert np.all(np.isfinite(traj.diagnostics["gain_norm"]))
    assert_clean(traj)
    assert traj.metrics()["ill_conditioned_fraction"] > 0
    # the agents that can act stay near their references (agent 0 hears the drifting y_2)
    assert np.abs(traj.error[-10:, :2]).max() < 0.25


# ------------------------------------------------------------- saturation
@pytest.mark.parametrize("kind", list(KINDS))
def test_saturation_is_flagged_for_every_controller_kind(kind: str) -> None:
    """Every registered kind (the model-based ones on the exact model, the plant)."""
    plant = ring3()
    far = 5.0 * np.sign(reference()) + 1e-3  # out of reach of u in [-1, 1]
    options = {"iddottc": {"c": -0.3}, "mpc": {"horizon": 3}}.get(kind, {})
    ctrl = iddc.make_controller(kind, model=plant, plant=plant, options=options)
    traj = iddc.simulate(plant, ctrl, far, 15)
    assert traj.saturated.shape == (15, 3) and traj.saturated.any(), kind
    assert traj.metrics()["saturation_fraction"] > 0.5, kind
    assert np.all(np.abs(traj.U) <= 1.0)


def test_the_runner_flags_saturation_for_a_controller_that_does_not() -> None:
    inside = iddc.simulate(ring3(), Probe(u_value=0.5), reference(), 10)
    assert not inside.saturated.any()
    on_bound = iddc.simulate(ring3(), Probe(u_value=1.0), reference(), 10)
    assert on_bound.saturated.all()
    outside = iddc.simulate(ring3(), Probe(u_value=3.0), reference(), 10)
    assert outside.saturated.all() and np.all(outside.U == 1.0)  # clipped and flagged


def test_a_faulted_run_round_trips_through_its_file(tmp_path: Any) -> None:
    base = ring3()
    plant = FlakyPlant(base.graph, 1, 1, base._step_raw, u_bounds=(-1, 1))
    traj = iddc.simulate(plant, Probe(u_value=0.2), reference(), STEPS,
                         measurement_fault=lambda k, y: None if k == 2 else y)  # fmt: skip
    traj.save(tmp_path / "t.npz")
    back = Trajectory.load(tmp_path / "t.npz")
    assert back.status == Status.PLANT_FAILED and back.message == traj.message
    np.testing.assert_array_equal(back.held, traj.held)
    np.testing.assert_array_equal(back.Y, traj.Y)
    assert back.metrics()["held_measurements"] == 3


def test_plant_change_switches_dynamics_at_the_given_step():
    from iddc.testing import changed_plant

    plant = iddc.benchmarks.make("ring4_siso")
    ref = iddc.benchmarks.default_reference("ring4_siso", 40)
    other = changed_plant(plant, 1.2)
    base = iddc.simulate(plant, iddc.Oracle(plant), ref, 40)
    switched = iddc.simulate(plant, iddc.Oracle(plant), ref, 40, plant_change=(20, other))
    np.testing.assert_array_equal(switched.Y[:21], base.Y[:21])  # identical up to the switch
    assert np.abs(switched.Y[22:] - base.Y[22:]).max() > 1e-3  # the oracle is now wrong
    # the changed plant's input effect is 1.2 × the original's
    Y = np.full((4, 1), 0.3)
    U = np.full((4, 1), 0.5)
    free = np.asarray(plant.step(Y, 0 * U))
    np.testing.assert_allclose(
        np.asarray(other.step(Y, U)) - free, 1.2 * (np.asarray(plant.step(Y, U)) - free), atol=1e-6
    )
    with pytest.raises(iddc.ParameterError, match="plant_change must be a pair"):
        iddc.simulate(plant, iddc.Oracle(plant), ref, 40, plant_change=other)
