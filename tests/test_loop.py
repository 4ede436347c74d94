"""iddc.Loop: the hardware loop gives simulate's closed loop bitwise, compiles once,
holds invalid measurements as simulate does, and refuses bad input at the boundary."""

from __future__ import annotations

import csv
import importlib.util
import re
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from compile_counter import new_programs

import iddc
from iddc import ParameterError, ParameterTypeError, ShapeError, Status, benchmarks
from iddc.control._base import Controller, Observation

T = 30
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "hardware_loop" / "replay.py"



@pytest.fixture(scope="module")
def ring4() -> dict[str, Any]:
    plant = benchmarks.make("ring4_siso")
    data = iddc.excite(plant, 300, seed=0)
    model = iddc.fit(data, hidden=(8,), epochs=10, seed=0, quiet=True)
    return {"plant": plant, "model": model, "ref": benchmarks.default_reference("ring4_siso", T)}


def drive(loop: iddc.Loop, plant: iddc.Plant, fault: Any = None) -> tuple[iddc.Trajectory, Any]:
    """Close the loop by hand: measure, call the loop, step the plant (as simulate does)."""
    Y = np.asarray(plant.y0, float)
    Ys = [Y]
    dt = loop._dtype
    for k in range(loop.steps):
        y, valid = (Y, None) if fault is None else fault(k, Y)
        u = loop(y, valid)
        Y = np.asarray(plant.step(jnp.asarray(Y, dt), jnp.asarray(u, dt)), float)
        Ys.append(Y)
    y, valid = (Y, None) if fault is None else fault(loop.steps, Y)
    return loop.trajectory(y, valid), np.stack(Ys)


def assert_same_run(mine: iddc.Trajectory, true_Y: np.ndarray, sim: iddc.Trajectory) -> None:
    assert sim.ok and mine.ok and mine.steps == sim.steps == T
    np.testing.assert_array_equal(mine.U, sim.U)
    np.testing.assert_array_equal(true_Y, sim.Y)
    np.testing.assert_array_equal(mine.Y_measured, sim.Y_measured)
    np.testing.assert_array_equal(mine.Y, mine.Y_measured)  # on hardware: what was measured
    np.testing.assert_array_equal(mine.held, sim.held)
    assert set(mine.diagnostics) == set(sim.diagnostics)
    for key, value in sim.diagnostics.items():
        np.testing.assert_array_equal(mine.diagnostics[key], value, err_msg=key)
    assert mine.hyperparameters == sim.hyperparameters


def test_loop_gives_simulates_iddottc_run_bitwise(ring4) -> None:
    plant, ctrl = ring4["plant"], iddc.IDDOTTC(ring4["model"], beta=0.5, c=-0.3)
    sim = iddc.simulate(plant, ctrl, ring4["ref"], T, compiled=False)
    mine, true_Y = drive(iddc.Loop(ctrl, ring4["ref"]), plant)
    assert_same_run(mine, true_Y, sim)
    assert np.abs(sim.U).max() > 0.05  # the run did something


def test_loop_gives_simulates_compiled_mfac_run_bitwise(ring4) -> None:
    plant, ctrl = ring4["plant"], iddc.MFAC(ring4["plant"])
    sim = iddc.simulate(plant, ctrl, ring4["ref"], T)  # the compiled scan
    mine, true_Y = drive(iddc.Loop(ctrl, ring4["ref"]), plant)
    assert_same_run(mine, true_Y, sim)


#: (k, agent) -> how the measurement is lost: NaN/inf in the row, or valid=False
LOST = {(0, 1): "nan", (4, 2): "nan", (5, 2): "mask", (6, 0): "inf", (6, 3): "mask",
        (11, 1): "mask", (12, 1): "nan", (T, 0): "mask"}  # fmt: skip


def test_invalid_measurements_are_held_as_simulate_holds_them(ring4) -> None:
    plant, ctrl = ring4["plant"], iddc.IDDOTTC(ring4["model"], beta=0.5, c=-0.3)

    def sensors(k: int, y: np.ndarray) -> np.ndarray:  # simulate's fault hook
        y = y.copy()
        for (kk, i), _ in LOST.items():
            if kk == k:
                y[i] = np.nan
        return y

    def to_loop(k: int, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y, valid = y.copy(), np.ones(plant.n_agents, bool)
        for (kk, i), how in LOST.items():
            if kk == k and how == "mask":
                y[i], valid[i] = 1e3, False  # a finite reading flagged as invalid
            elif kk == k:
                y[i] = np.nan if how == "nan" else np.inf
        return y, valid

    sim = iddc.simulate(plant, ctrl, ring4["ref"], T, measurement_fault=sensors)
    mine, true_Y = drive(iddc.Loop(ctrl, ring4["ref"], y0=plant.y0), plant, to_loop)
    assert_same_run(mine, true_Y, sim)
    assert sorted(map(tuple, np.argwhere(mine.held).tolist())) == sorted(LOST)
    # a held row is the agent's last valid value; y(0) lost: y0 stands in
    assert mine.Y_measured[0, 1, 0] == 0.0
    assert mine.Y_measured[5, 2, 0] == mine.Y_measured[3, 2, 0] == true_Y[3, 2, 0]


def test_the_step_compiles_once_and_is_shared_by_loops_of_one_structure(ring4) -> None:
    plant, model, ref = ring4["plant"], ring4["model"], ring4["ref"]
    for ctrl in (iddc.IDDOTTC(model, beta=0.5, c=-0.3), iddc.PID(plant)):  # warm up
        iddc.Loop(ctrl, ref)(plant.y0)
    with new_programs() as count:
        loops = [iddc.Loop(iddc.IDDOTTC(model, beta=0.9, c=-0.2, eps=1e-2), ref),
                 iddc.Loop(iddc.PID(plant, kp=0.2, ki=0.1), ref)]  # fmt: skip
        for loop in loops:
            for _ in range(5):
                u = loop(plant.y0)
            assert u.shape == (4, 1) and loop.k == 5
            loop.reset()
            loop(plant.y0)
    assert count["n"] == 0


def test_steps_beyond_the_reference_are_refused_naming_its_length(ring4) -> None:
    plant = ring4["plant"]
    loop = iddc.Loop(iddc.PID(plant), benchmarks.default_reference("ring4_siso", 3))
    for _ in range(3):
        loop(plant.y0)
    with pytest.raises(
        ShapeError,
        match=re.escape(
            "step k = 3 is beyond the reference: it has 5 rows (T + 2 for T = 3 steps, k = 0 … 2)"
        ),
    ):
        loop(plant.y0)
    loop.reset()
    assert loop.k == 0 and loop.state is None and loop(plant.y0).shape == (4, 1)


def test_state_k_diagnostics_and_the_record(ring4) -> None:
    plant, ref = ring4["plant"], ring4["ref"]
    loop = iddc.Loop(iddc.PID(plant, kp=0.5, ki=0.3), ref)
    assert loop.state is None and loop.diagnostics == {} and loop.trajectory().steps == 0
    with pytest.raises(AttributeError):
        loop.state = None  # type: ignore[misc]
    u0 = loop(np.zeros((4, 1)))
    # hand-worked PI step from rest: u = (kp + ki) e(0), e(0) = y*(0), clipped to D_u
    np.testing.assert_allclose(u0, np.clip(0.8 * ref[0], plant.u_lower, plant.u_upper), rtol=1e-6)
    assert isinstance(loop.diagnostics["saturated"], np.ndarray)
    # the state holds the reference padded to whole chunks (one program per bucket of
    # horizons), its last row repeated
    rows = np.asarray(loop.state.reference)
    assert rows.shape[0] == -(-(T + 2) // 64) * 64 and rows.shape[0] >= T + 2
    np.testing.assert_array_equal(rows[: T + 2], np.asarray(ref, rows.dtype)[: T + 2])
    np.testing.assert_array_equal(rows[T + 2 :], np.broadcast_to(rows[T + 1], rows[T + 2 :].shape))
    loop(np.ones((4, 1)))
    assert loop.trajectory().steps == 1  # the last input's outcome not measured yet
    traj = loop.trajectory(np.ones((4, 1)))
    assert (
        traj.steps == 2
        and traj.Y.shape == (3, 4, 1)
        and traj.diagnostics["saturated"].shape == (2, 4)
    )
    assert traj.hyperparameters["kp"] == 0.5 and traj.status == Status.SUCCESS


class _BrokenState(NamedTuple):
    k: jax.Array


class Broken(Controller):
    """Returns a NaN input for agent 1 from step 2 on (dimensions from the reference)."""

    @property
    def name(self) -> str:
        return "broken"

    @property
    def n_inputs(self) -> int:
        return 1

    def init(self, reference: jax.Array, y0: jax.Array) -> _BrokenState:
        return _BrokenState(jnp.asarray(0, jnp.int32))

    def step(self, state: _BrokenState, obs: Observation) -> tuple[jax.Array, _BrokenState]:
        bad = (state.k >= 2) & (jnp.arange(obs.y.shape[0]) == 1)
        return jnp.where(bad[:, None], jnp.nan, 0.0) * jnp.ones((obs.y.shape[0], 1)), _BrokenState(
            state.k + 1
        )


def test_a_non_finite_input_stops_the_loop_and_ends_the_record() -> None:
    loop = iddc.Loop(Broken(), np.zeros((12, 3, 2)))  # N = 3, n = 2 from the reference
    loop(np.zeros((3, 2)))
    loop(np.zeros((3, 2)))
    message = "the controller produced a non-finite input; the run was stopped (step 2, agents [1])"
    for _ in range(2):  # stopped until reset
        with pytest.raises(FloatingPointError, match=re.escape(message)):
            loop(np.zeros((3, 2)))
    traj = loop.trajectory(np.zeros((3, 2)))
    assert traj.status == Status.NONFINITE_INPUT and traj.message == message
    assert traj.steps == 2 and traj.Y.shape == (3, 3, 2)
    loop.reset()
    assert loop(np.zeros((3, 2))).shape == (3, 1)


BAD = [
    ("y shape", lambda L: L(np.zeros((4, 2))), ShapeError,
     "y must have shape (4, 1) (N, n), the measured outputs of every agent; got shape (4, 2)"),
    ("y flat", lambda L: L(np.zeros(4)), ShapeError, "y must have shape (4, 1) (N, n)"),
    ("y text", lambda L: L("zeros"), ParameterTypeError,
     "y must be a numeric array of shape (4, 1) (N, n); got str"),
    ("valid ints", lambda L: L(np.zeros((4, 1)), [1, 1, 0, 1]), ParameterTypeError,
     "valid must be a boolean array of shape (4,) (True where agent i's measurement is valid); "
     "got dtype int64"),
    ("valid shape", lambda L: L(np.zeros((4, 1)), np.ones(3, bool)), ShapeError,
     "valid must have shape (4,), one flag per agent; got (3,)"),
]  # fmt: skip


@pytest.mark.parametrize(("case", "call", "error", "message"), BAD, ids=[b[0] for b in BAD])
def test_bad_measurements_are_refused_naming_the_expected_shape(
    ring4, case: str, call: Any, error: type, message: str
) -> None:
    loop = iddc.Loop(iddc.PID(ring4["plant"]), ring4["ref"])
    with pytest.raises(error, match=re.escape(message)):
        call(loop)
    assert loop.k == 0  # nothing was recorded


def test_bad_construction_is_refused(ring4) -> None:
    plant, ref = ring4["plant"], ring4["ref"]
    with pytest.raises(
        ParameterTypeError, match=r"controller must be an iddc\.Controller .* got dict"
    ):
        iddc.Loop({"kind": "pid"}, ref)  # type: ignore[arg-type]
    with pytest.raises(
        ShapeError,
        match=re.escape(
            f"reference has shape (32, 3, 1); expected ({T + 2}, 4, 1) = (steps + 2, n_agents, n)"
        ),
    ):
        iddc.Loop(iddc.PID(plant), ref[:, :3])
    with pytest.raises(
        ShapeError, match=re.escape("reference has shape (32, 4); expected (3, 4, 1)")
    ):
        iddc.Loop(iddc.PID(plant), ref[:, :, 0])
    with pytest.raises(
        ShapeError, match=re.escape("reference has shape (2, 4, 1); expected (3, 4, 1)")
    ):
        iddc.Loop(iddc.PID(plant), ref[:2])
    with pytest.raises(ParameterError, match="reference must be finite"):
        iddc.Loop(iddc.PID(plant), np.full_like(ref, np.nan))
    with pytest.raises(ShapeError, match=re.escape("y0 must have shape (4, 1) or (1,); got (2,)")):
        iddc.Loop(iddc.PID(plant), ref, y0=[0.0, 0.0])
    with pytest.raises(ParameterError, match="dtype must be float32 or float64; got int32"):
        iddc.Loop(iddc.PID(plant), ref, dtype="int32")


def _replay_module() -> Any:
    spec = importlib.util.spec_from_file_location("replay", EXAMPLE)
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def test_the_replay_example_feeds_a_csv_log_through_the_loop(ring4, tmp_path: Path) -> None:
    plant = ring4["plant"]
    data = iddc.excite(plant, 12, seed=3)
    log = tmp_path / "log.csv"
    data.to_csv(log)
    lines = log.read_text().splitlines()
    lines = [line for line in lines if not line.startswith("5,2,")]  # agent 2's row lost at k = 5
    log.write_text("\n".join(lines) + "\n")
    out = tmp_path / "inputs.csv"
    assert _replay_module().main([str(log), "--steps", "20", "--out", str(out)]) == 0
    with open(out, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["k", "agent", "u1"] and len(rows) == 1 + 13 * 4
    U = np.array([float(r[2]) for r in rows[1:]]).reshape(13, 4, 1)
    # the same inputs as the loop fed directly with the log's measurements
    loop = iddc.Loop(iddc.PID(plant), benchmarks.default_reference("ring4_siso", 20))
    for k in range(13):
        y = np.asarray(data.Y[k], float).copy()
        if k == 5:
            y[2] = np.nan
        np.testing.assert_array_equal(U[k], loop(y))
    assert loop.trajectory().held[5, 2]
