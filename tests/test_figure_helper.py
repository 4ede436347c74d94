"""The run folder's figures on two processes (issue 13): the helper draws the same
bytes as this process, takes the settings the caller changed, and whatever it cannot
draw (it did not start, a job failed there) is drawn here, with this process's error
when it fails here too; no helper process outlives its context."""

from __future__ import annotations

from types import SimpleNamespace

import matplotlib.pyplot as plt
import numpy as np
import pytest
from cycler import cycler

from iddc import _figures, benchmarks
from iddc._figures import FigureHelper, _rc_changes, _share, draw_figures, draw_job, figure_jobs
from iddc.trajectory import Trajectory


@pytest.fixture(scope="module")
def plant():
    return benchmarks.make("ring4_siso")


def _traj(name: str, seed: int, steps: int = 12) -> Trajectory:
    """A SISO run of the four agents with IDDOTTC's gain diagnostics."""
    rng = np.random.default_rng(seed)
    Y = rng.normal(size=(steps + 1, 4, 1))
    held = np.zeros((steps + 1, 4), bool)
    U = np.clip(rng.normal(size=(steps, 4, 1)), -1.0, 1.0)
    diag = {
        "saturated": np.abs(U[:, :, 0]) >= 1.0,
        "gain_norm": 1 + rng.random((steps, 4)),
        "g_check_norm": 0.5 + rng.random(steps),
        "g_hat_norm_prev": 0.5 + rng.random(steps),
    }
    ref = np.zeros((steps + 2, 4, 1))
    return Trajectory(name, "ring4_siso", Y, Y + 0.01, U, ref, diag, held)


def _folder(root, *, saved: dict[str, Trajectory]):
    for name, traj in saved.items():  # the files a job reads
        traj.save(root / "trajectories" / f"{name}.npz")
    return SimpleNamespace(target=lambda rel: root / rel, source=lambda rel: root / rel)


@pytest.fixture
def two_cores(monkeypatch):
    monkeypatch.setattr(_figures, "_cores", lambda: 2)


def _jobs(cost: list[float]) -> list[dict]:
    return [{"stem": f"s{k}", "cost": c} for k, c in enumerate(cost)]


def test_share_gives_the_dearest_job_to_the_side_with_less_work():
    # hand-worked: the helper not ready starts 1 behind; ties go to this process
    jobs = _jobs([1.0, 1.0, 1.0, 0.3, 0.7])
    mine, theirs = _share(jobs, helper_ready=False)  # loads end 2.7 / 2.3
    assert [j["stem"] for j in mine] == ["s0", "s1", "s4"]
    assert [j["stem"] for j in theirs] == ["s2", "s3"]
    mine, theirs = _share(jobs, helper_ready=True)  # this process starts 2 behind: 3 / 3
    assert [j["stem"] for j in mine] == ["s2"]
    assert [j["stem"] for j in theirs] == ["s0", "s1", "s3", "s4"]


def test_the_helper_draws_the_same_png_bytes_with_the_callers_settings(plant, tmp_path, two_cores):
    trajs = {"paper": _traj("paper", 0), "plus": _traj("plus", 1)}
    here = figure_jobs(_folder(tmp_path / "here", saved=trajs), plant, trajs, {}, ["png"])
    there = figure_jobs(_folder(tmp_path / "there", saved=trajs), plant, trajs, {}, ["png"])
    with plt.rc_context({"lines.linewidth": 3.5, "axes.grid": True}):
        assert _rc_changes() == {"lines.linewidth": 3.5, "axes.grid": True}
        for job in here:
            draw_job(job, trajs)
        with FigureHelper() as helper:
            helper.start()
            proc = helper._proc
            assert proc is not None
            written = helper.draw(there, trajs)
            helper_drew = {r["stem"] for r in helper._replies if "paths" in r}
        assert proc.poll() is not None and helper._proc is None  # stopped, waited for
    assert helper_drew  # about half of the 6 figures
    assert len(written) == len(there) == 6
    for job in here:
        mine = (tmp_path / "here" / f"{job['stem']}.png").read_bytes()
        theirs = (tmp_path / "there" / f"{job['stem']}.png").read_bytes()
        assert mine == theirs, job["stem"]


def test_what_the_helper_cannot_draw_is_drawn_here(plant, tmp_path, two_cores):
    # the trajectories are held here but not on disk: every job fails in the helper
    trajs = {"paper": _traj("paper", 0), "plus": _traj("plus", 1)}
    folder = SimpleNamespace(target=lambda rel: tmp_path / rel, source=lambda rel: tmp_path / rel)
    with FigureHelper() as helper:
        out = draw_figures(folder, plant, trajs, {}, ["png"], helper=helper)
        errors = [r for r in helper._replies if "error" in r]
    assert errors and all("does not exist" in r["error"] for r in errors)
    assert sorted(p.name for p in out.values()) == sorted(
        f"{s}.png"
        for s in ("outputs", "error_norm", "inputs", "graph", "gains_paper", "gains_plus")
    )
    assert all(p.is_file() for p in out.values())


def test_a_job_that_fails_on_both_sides_raises_here_with_its_message(plant, tmp_path, two_cores):
    trajs = {"paper": _traj("paper", 0)}
    jobs = figure_jobs(_folder(tmp_path, saved=trajs), plant, trajs, {}, ["png"])
    (tmp_path / "trajectories" / "paper.npz").unlink()  # neither side can read it
    with FigureHelper() as helper, pytest.raises(FileNotFoundError, match=r"paper\.npz"):
        helper.draw(jobs, {})


def test_no_helper_where_it_cannot_start_or_cannot_take_the_settings(
    plant, tmp_path, two_cores, monkeypatch
):
    with plt.rc_context({"axes.prop_cycle": cycler(color=["k", "r"])}):
        assert _rc_changes() is None  # a cycler is not JSON: everything is drawn here
        helper = FigureHelper()
        helper.start()
        assert helper._proc is None
    monkeypatch.setattr(_figures.sys, "executable", str(tmp_path / "no-such-python"))
    trajs = {"paper": _traj("paper", 0)}
    folder = _folder(tmp_path, saved=trajs)
    with FigureHelper() as helper:
        helper.start()
        assert helper._proc is None
        out = draw_figures(folder, plant, trajs, {}, ["png"], helper=helper)
    assert len(out) == 5 and all(p.is_file() for p in out.values())


def test_one_core_draws_everything_here(monkeypatch):
    monkeypatch.setattr(_figures, "_cores", lambda: 1)
    helper = FigureHelper()
    helper.start()
    assert helper._proc is None
