"""The one pipeline (iddc.pipeline): run_cell, and every entry point computing through it.

The same resolved cell run by ``run_cell``, by ``iddc run``'s run folder and by a
sweep group gives the same numbers, bit for bit: they share the stage functions, so
a default (IDDOTTC's c for a suite plant, the monitor's β) lives in one place.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from iddc import ParameterError, Trajectory, benchmarks, run_cell, theorem2_monitor
from iddc.config import parse_config
from iddc.pipeline import controller_options

CELL = {
    "name": "cell",
    "seed": 3,
    "steps": 40,
    "plant": {"name": "ring4_siso"},
    "data": {"steps": 400},
    "model": {"hidden": [16], "epochs": 5},
    "controllers": [
        {"kind": "iddottc", "label": "p", "beta": 0.8, "norm": "local"},
        {"kind": "pid"},
    ],
    "tune": False,
    "figures": [],
}


@pytest.fixture(scope="module")
def cell():
    config = parse_config(CELL)
    return config, run_cell(config)


def test_run_cell_returns_every_stage(cell) -> None:
    _, res = cell
    assert res.dataset.U.shape == (400, 4, 1) and res.model.n_agents == 4
    assert set(res.trajectories) == set(res.metrics) == {"p", "pid"}
    assert res.trajectories["p"].steps == 40 and res.reference.shape == (42, 4, 1)
    # the monitor ran on the IDDOTTC loop only, and its fraction is in the metrics
    assert set(res.monitors) == {"p"}
    assert res.metrics["p"]["theorem2_fraction"] == res.monitors["p"].fraction
    assert "theorem2_fraction" not in res.metrics["pid"]


def test_the_monitor_reads_beta_and_norm_from_the_trajectory(cell) -> None:
    _, res = cell
    traj = res.trajectories["p"]
    assert traj.hyperparameters["beta"] == 0.8 and traj.hyperparameters["norm"] == "local"
    rep = res.monitors["p"]
    assert rep.threshold == pytest.approx(0.8 / (2 * 1.8)) and rep.norm == "local"
    # restating the same values gives the same report; another β another threshold
    same = theorem2_monitor(res.plant, traj, beta=0.8, norm="local")
    np.testing.assert_array_equal(same.delta_c, rep.delta_c)
    assert theorem2_monitor(res.plant, traj, beta=0.5).threshold == pytest.approx(0.5 / 3)


def test_hyperparameters_survive_save_and_load(cell, tmp_path) -> None:
    _, res = cell
    res.trajectories["p"].save(tmp_path / "p.npz")
    back = Trajectory.load(tmp_path / "p.npz")
    assert back.hyperparameters == res.trajectories["p"].hyperparameters
    assert theorem2_monitor(res.plant, back).fraction == res.monitors["p"].fraction


def test_the_monitor_without_a_recorded_beta_names_what_is_missing(cell) -> None:
    _, res = cell
    traj = res.trajectories["pid"]
    with pytest.raises(ParameterError, match="records no beta"):
        theorem2_monitor(res.plant, traj)


def test_the_suite_plants_c_is_filled_in_one_place() -> None:
    config = parse_config({**CELL, "controllers": [{"kind": "iddottc"}, {"kind": "iddottc",
                                                    "label": "mine", "c": -0.1}]})  # fmt: skip
    auto, mine = (controller_options(config, s) for s in config.controllers)
    assert auto == {"c": benchmarks.info("ring4_siso").c, "label": "iddottc"}
    assert mine == {"c": -0.1, "label": "mine"}


def test_a_run_folder_and_a_sweep_group_compute_the_same_cell(cell, tmp_path) -> None:
    from iddc.runs import run_pipeline
    from iddc.sweep import run_group

    config, res = cell
    run = run_pipeline(config, None, tmp_path / "run")
    stored = json.loads((tmp_path / "run" / "metrics.json").read_text())
    cells = [{"key": s.name, "config": config.model_copy(update={"controllers": [s]})
              .model_dump(mode="json")} for s in config.controllers]  # fmt: skip
    swept = {r["key"]: r["metrics"] for r in run_group({"root": None, "topology":
                                                        {"name": "default"}, "cells": cells})}
    for name in ("p", "pid"):
        want = res.metrics[name]["overall"]
        assert run.metrics[name]["overall"]["steady_rmse"] == want["steady_rmse"]
        assert stored[name]["overall"]["rmse"] == want["rmse"]
        assert swept[name]["overall"]["steady_rmse"] == want["steady_rmse"]
    assert swept["p"]["theorem2_fraction"] == res.metrics["p"]["theorem2_fraction"]


@pytest.mark.parametrize("x64", [True, False])
def test_the_background_compilation_runs_in_the_callers_x64_mode(monkeypatch, x64) -> None:
    """``with jax.enable_x64(True):`` is thread-local: the threads that compile the loops
    beside the fit (iddc deploy's float64 single-process run) must see it too."""
    import jax
    import jax.numpy as jnp

    from iddc import _run_parts
    from iddc import pipeline as cell_mod

    seen: list[bool] = []

    def record(*args, **kwargs):
        seen.append(bool(jax.dtypes.canonicalize_dtype(jnp.float64) == jnp.float64))
        raise RuntimeError("recorded")  # the warm-up ignores failures

    monkeypatch.setattr(cell_mod, "close_loop", record)
    config = parse_config({"steps": 10, "model": {"hidden": [4]},
                           "controllers": [{"kind": "iddottc"}, {"kind": "pid"}]})  # fmt: skip
    plant = benchmarks.make("ring4_siso")
    ref = benchmarks.default_reference("ring4_siso", 10)
    with jax.enable_x64(x64):
        threads = _run_parts.precompile(config, plant, ref)
    for thread in threads:
        thread.join()
    assert seen == [x64, x64]  # one loop per controller, each in the caller's mode


@pytest.mark.parametrize(
    ("given", "name"),
    [
        ({}, "ring4"),  # the default run's folder keeps its name
        ({"plant": {"name": "coupled_mimo"}}, "coupled_mimo"),
        ({"plant": {"file": "plants/my arm.py"}}, "my_arm"),
        ({"name": "mine", "plant": {"name": "formation"}}, "mine"),
    ],
)
def test_a_run_is_named_after_its_plant_unless_named(given, name) -> None:
    assert parse_config(given).name == name


def test_the_background_compilation_covers_a_tuned_peers_structural_choices(monkeypatch):
    """A tuned MPC's search draws its bias estimator (each a program of its own): both
    programs are compiled beside the fit, unless the config fixes the estimator."""
    from iddc import _run_parts
    from iddc import pipeline as cell_mod

    def loops(controllers: list[dict]) -> list[tuple[str, str]]:
        seen: list[tuple[str, str]] = []

        def record(config, plant, ctrl, ref, **kw):
            seen.append((ctrl.name, getattr(ctrl, "estimator", "-")))
            raise RuntimeError("recorded")  # the warm-up ignores failures

        monkeypatch.setattr(cell_mod, "close_loop", record)
        config = parse_config({"steps": 10, "model": {"hidden": [4]},
                               "controllers": controllers})  # fmt: skip
        plant = benchmarks.make("ring4_siso")
        ref = benchmarks.default_reference("ring4_siso", 10)
        for thread in _run_parts.precompile(config, plant, ref):
            thread.join()
        return sorted(seen)

    assert loops([{"kind": "mpc"}]) == [("mpc", "kalman"), ("mpc", "residual")]
    assert loops([{"kind": "mpc", "estimator": "residual"}]) == [("mpc", "residual")]
    assert loops([{"kind": "pid"}]) == [("pid", "-")]


def test_the_configs_tuning_seeds_reach_the_search(monkeypatch):
    from iddc import pipeline as cell_mod
    from iddc import tuning

    seen = {}

    def fake(kind, plant, reference, **kw):
        seen.update(kw)
        return tuning.TuneResult(kind=kind, best={}, score=0.0, default=0.0,
                                 seed=tuning.TUNING_SEED, seeds=kw["seeds"])  # fmt: skip

    monkeypatch.setattr(tuning, "tune", fake)
    config = parse_config({"steps": 10, "tune": {"seeds": 3, "trials": 5},
                           "controllers": [{"kind": "pid"}]})  # fmt: skip
    plant = benchmarks.make("ring4_siso")
    ref = benchmarks.default_reference("ring4_siso", 10)
    out = cell_mod.tuned_options(config, config.controllers[0], plant, ref, None)
    assert seen["seeds"] == 3 and seen["trials"] == 5 and out["seeds"] == 3
