"""Black-box plants (Plant.from_numpy): stepped on the host, never traced.

A NumPy copy of ``ring4_siso`` records the same data as the JAX plant, closes the
loop with IDDOTTC through the pipeline's stages, saturates, adds the same noise,
reports faults like any plant, and is refused (with the alternative named) only
where the true plant's equations are needed. Plant metadata (dt, names) lives here
too.
"""

from __future__ import annotations

import re

import jax
import numpy as np
import pytest

import iddc
from iddc import Graph, Plant, PlantError, Status, benchmarks, pipeline
from iddc._rollout import can_compile
from iddc.benchmarks import ring4_siso

GRAPH = Graph.ring_with_chords(4)
NEIGHBOURS = [list(GRAPH.neighbours(i)) for i in range(4)]


def ring4_numpy(Y: np.ndarray, U: np.ndarray) -> np.ndarray:
    """ring4_siso's equations in NumPy (see iddc.benchmarks.ring4_siso)."""
    a, b, g = ring4_siso.A[:, None], ring4_siso.B[:, None], ring4_siso.G[:, None]
    mean = np.stack([Y[nb].mean(axis=0) for nb in NEIGHBOURS])
    t = np.tanh(Y)
    return a * t + b * np.tanh(mean) + g * (1 + 0.3 * t**2) * U


def numpy_ring4(**kwargs: object) -> Plant:
    opts = {"u_bounds": (-1, 1), "y_bounds": (-3, 3), "name": "ring4_numpy", **kwargs}
    return Plant.from_numpy(GRAPH, 1, 1, ring4_numpy, **opts)


def test_the_numpy_plant_records_the_jax_plants_data() -> None:
    """Same signal, same noise draws; outputs equal to float32 rounding."""
    p_np, p_jax = numpy_ring4(noise_std=0.02), benchmarks.make("ring4_siso", noise_std=0.02)
    d_np = iddc.excite(p_np, 300, seed=3)
    d_jax = iddc.excite(p_jax, 300, seed=3)
    np.testing.assert_array_equal(d_np.U, d_jax.U)
    assert np.max(np.abs(d_np.Y - d_jax.Y)) < 2e-6
    assert d_np.meta["plant"] == "ring4_numpy" and d_np.meta["noise_std"] == [0.02]
    assert not can_compile(p_np, np.float32)


def test_record_fit_and_iddottc_track_a_constant_reference() -> None:
    """The pipeline's stages on the NumPy plant, then IDDOTTC's closed loop (the
    recommended ``plus``): the steady RMSE on y* = 0.5 is 2.8e-8 (measured; 3.3e-5
    with the level-only bias filter; the paper's law leaves 0.123 with this 20-epoch
    model); bound 1e-3, the initial error 0.5."""
    plant = numpy_ring4()
    config = iddc.config.parse_config({
        "plant": {"name": "ring4_siso"}, "seed": 0, "steps": 60,
        "data": {"steps": 600}, "model": {"hidden": [16], "epochs": 20, "patience": 20},
    })  # fmt: skip
    data = pipeline.record_data(config, plant)
    model = pipeline.fit_model(config, data)
    ref = np.full((62, 4, 1), 0.5)
    traj = iddc.simulate(plant, iddc.IDDOTTC.plus(model), ref, 60)
    assert traj.status is Status.SUCCESS and traj.Y.shape == (61, 4, 1)
    assert traj.metrics(skip=30)["overall"]["steady_rmse"] < 1e-3


def test_inputs_are_saturated_before_the_step_sees_them() -> None:
    seen: list[np.ndarray] = []

    def step(Y: np.ndarray, U: np.ndarray) -> np.ndarray:
        seen.append(U.copy())
        return 0.5 * Y + U

    p = Plant.from_numpy(Graph.ring(3), 1, 1, step, u_bounds=(-0.5, 1.0))
    out = p.step(np.zeros((3, 1)), np.array([[3.0], [-2.0], [0.25]]))
    np.testing.assert_array_equal(seen[0].ravel(), [1.0, -0.5, 0.25])
    np.testing.assert_array_equal(out.ravel(), [1.0, -0.5, 0.25])


def test_measurement_noise_is_the_jax_plants() -> None:
    p_np, p_jax = numpy_ring4(noise_std=0.1), benchmarks.make("ring4_siso", noise_std=0.1)
    Y = np.linspace(-1, 1, 4)[:, None].astype(np.float32)
    key = jax.random.key(7)
    np.testing.assert_allclose(p_np.measure(Y, key), np.asarray(p_jax.measure(Y, key)), atol=1e-7)
    assert p_np.measure(Y, key) is not Y and numpy_ring4().measure(Y, key) is Y


def test_reset_restarts_a_stateful_simulator_at_every_run() -> None:
    starts: list[list[float]] = []
    p = numpy_ring4(y0=[0.1], reset=lambda y0: starts.append(y0.ravel().tolist()))
    iddc.excite(p, 20, seed=0)
    ref = np.zeros((22, 4, 1))
    iddc.simulate(p, iddc.PID(p), ref, 20)
    assert starts == [[0.1] * 4, [0.1] * 4]


class _Faulty:
    """ring4 in NumPy that raises, or returns NaN, from its call number ``at`` on."""

    def __init__(self, at: int, mode: str) -> None:
        self.at, self.mode, self.calls = at, mode, 0

    def __call__(self, Y: np.ndarray, U: np.ndarray) -> np.ndarray:
        self.calls += 1
        if self.calls > self.at and self.mode == "raise":
            raise RuntimeError("sensor bus timeout")
        out = ring4_numpy(Y, U)
        return out * np.nan if self.calls > self.at else out


def _pid_run(step: object, steps: int = 20) -> iddc.Trajectory:
    p = Plant.from_numpy(GRAPH, 1, 1, step, u_bounds=(-1, 1), y_bounds=(-3, 3))
    pid = iddc.PID(p)
    return iddc.simulate(p, pid, benchmarks.default_reference("ring4_siso", steps), steps)


def test_a_step_that_raises_stops_the_run_as_plant_failed() -> None:
    traj = _pid_run(_Faulty(5, "raise"))
    assert traj.status is Status.PLANT_FAILED and traj.U.shape[0] == 5
    assert "step 5: RuntimeError: sensor bus timeout" in traj.message


def test_a_non_finite_output_stops_the_run_as_diverged() -> None:
    traj = _pid_run(_Faulty(5, "nan"))
    assert traj.status is Status.DIVERGED and traj.U.shape[0] == 6


@pytest.mark.parametrize(
    ("returned", "message"),
    [
        (lambda Y, U: Y[:, 0], "step(Y, U) returned ndarray of shape (4,); expected (4, 1) (N, n)"),
        (lambda Y, U: "abc",
         "step(Y, U) returned str 'abc'; expected a float array of shape (4, 1)"),
        (lambda Y, U: Y + np.array([[np.nan], [0], [np.inf], [0]]),
         "step(Y, U) returned non-finite values for agents [0, 2] on its first call"),
    ],
)  # fmt: skip
def test_an_unusable_first_output_is_a_plant_error(returned: object, message: str) -> None:
    """Raised out of simulate and excite alike (a bug in the step, not a fault)."""
    expected = re.escape("plant 'plant': " + message)
    with pytest.raises(PlantError, match=expected):
        _pid_run(returned)
    with pytest.raises(PlantError, match=expected):
        iddc.excite(Plant.from_numpy(GRAPH, 1, 1, returned, u_bounds=(-1, 1)), 10)


def test_excite_names_the_step_that_raised() -> None:
    p = Plant.from_numpy(GRAPH, 1, 1, _Faulty(3, "raise"), u_bounds=(-1, 1))
    with pytest.raises(PlantError, match=r"step raised at step 3: RuntimeError: sensor bus"):
        iddc.excite(p, 10)


def test_what_needs_the_equations_refuses_it_naming_the_alternative() -> None:
    p = numpy_ring4()
    head = "needs the true plant's equations .* plant 'ring4_numpy' is a black-box plant"
    with pytest.raises(PlantError, match=f"the Oracle controller {head}.*OneStepInverse"):
        iddc.Oracle(p)
    with pytest.raises(PlantError, match=f"Plant.jacobians {head}.*model.jacobians"):
        p.jacobians(np.zeros((4, 1)), np.zeros((4, 1)))
    traj = _pid_run(ring4_numpy, 5)
    with pytest.raises(PlantError, match=f"theorem2_monitor .*{head}.*'g_check'"):
        iddc.theorem2_monitor(p, traj)
    config = iddc.config.parse_config({"plant": {"name": "ring4_siso"}})
    spec = config.controllers[0]
    assert spec.kind == "iddottc" and pipeline.wants_monitor(config, spec, p) is False
    assert pipeline.wants_monitor(config, spec, benchmarks.make("ring4_siso")) is True
    with pytest.raises(iddc.ParameterError, match="compiled=True needs a plant that is a JAX"):
        iddc.simulate(p, iddc.PID(p),
                      np.zeros((7, 4, 1)), 5, compiled=True)  # fmt: skip


# ------------------------------------------------------------------ metadata


def test_metadata_defaults_and_survives_the_pytree() -> None:
    p = benchmarks.make("ring4_siso")
    assert (p.dt, p.output_names, p.input_names) == (1.0, None, None)
    q = Plant.from_local(GRAPH, ring4_siso._local, n=1, m=1, u_bounds=(-1, 1), dt=0.05,
                         output_names=["temp"], input_names=("heater",),
                         params=p.params)  # fmt: skip
    leaves, tree = jax.tree_util.tree_flatten(q)
    r = jax.tree_util.tree_unflatten(tree, leaves)
    assert (r.dt, r.output_names, r.input_names) == (0.05, ("temp",), ("heater",))
    assert tree == jax.tree_util.tree_structure(p)  # the same compiled program
    b = numpy_ring4(dt=0.5, output_names=["y"], input_names=["u"])
    assert (b.dt, b.output_names, b.input_names) == (0.5, ("y",), ("u",))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"dt": 0.0}, "dt (the sample time) must be a finite number > 0; got 0.0"),
        ({"dt": float("inf")}, "dt (the sample time) must be a finite number > 0; got inf"),
        ({"dt": "1"}, "dt (the sample time) must be a finite number > 0; got '1'"),
        ({"dt": True}, "dt (the sample time) must be a finite number > 0; got True"),
        ({"output_names": "y"}, "output_names must be a sequence of 1 strings or None; got 'y'"),
        ({"output_names": ["a", "b"]},
         "output_names must be 1 non-empty strings (one per n = 1); got ['a', 'b']"),
        ({"input_names": [""]},
         "input_names must be 1 non-empty strings (one per m = 1); got ['']"),
    ],
)  # fmt: skip
def test_bad_metadata_is_a_plant_error(kwargs: dict, message: str) -> None:
    message = re.escape(message)
    with pytest.raises(PlantError, match=message):
        numpy_ring4(**kwargs)
    with pytest.raises(PlantError, match=message):
        Plant(GRAPH, 1, 1, lambda Y, U: U, u_bounds=(-1, 1), **kwargs)


def test_names_must_be_distinct() -> None:
    with pytest.raises(PlantError, match=r"output_names must be distinct; got \('y', 'y'\)"):
        Plant(Graph.ring(3), 2, 1, lambda Y, U: 0 * Y, u_bounds=(-1, 1),
              output_names=("y", "y"))  # fmt: skip
