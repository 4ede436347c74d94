"""Results that print, export and draw (issue 20): a short ``repr`` and a status that
prints its name, the tidy table (``to_pandas``/``to_csv``), the sample time and
signal names, ``Trajectory.info``, ``ax=`` and pyplot figures that the run folders
close, and the report's legends, gain labels and Controllers table."""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
from types import SimpleNamespace

import matplotlib.pyplot as plt
import numpy as np
import pytest

import iddc
from iddc import Status, benchmarks
from iddc._errors import DataError, ParameterError, ParameterTypeError
from iddc._figures import draw_figures
from iddc._io import atomic_write_npz, read_npz
from iddc.plotting import (
    plot_error_norm,
    plot_gains,
    plot_graph,
    plot_inputs,
    plot_monitor,
    plot_outputs,
    plot_trajectory,
    save_figure,
)
from iddc.report import write_report
from iddc.simulation import _trajectory
from iddc.trajectory import COLUMNS, Trajectory

T = 20


@pytest.fixture(scope="module")
def plant():
    return benchmarks.make("ring4_siso")


@pytest.fixture(scope="module")
def traj(plant) -> Trajectory:
    ref = iddc.reference.sine(T + 2, plant.n_agents, plant.n, amplitude=0.3, period=10.0)
    return iddc.simulate(plant, iddc.Oracle(plant), ref, T, seed=3)


def synthetic(n: int = 2, m: int = 2, *, N: int = 3, steps: int = 6, **kw) -> Trajectory:
    """A run of N agents with n outputs and m inputs; Y(k)_ij = k + 10 i + 100 j."""
    k = np.arange(steps + 1)[:, None, None]
    Y = (k + 10 * np.arange(N)[None, :, None] + 100 * np.arange(n)[None, None, :]).astype(float)
    U = -np.ones((steps, N, m)) * np.arange(1, m + 1)
    ref = np.zeros((steps + 2, N, n))
    return Trajectory("syn", "toy", Y, Y + 0.5, U, ref, {}, np.zeros((steps + 1, N), bool), **kw)


def gains_traj(name: str, *, N: int = 4, steps: int = 30, seed: int = 0,
               gains: bool = True) -> Trajectory:  # fmt: skip
    """A SISO run with saturated inputs and, with ``gains``, IDDOTTC's gain norms."""
    rng = np.random.default_rng(seed)
    traj = synthetic(1, 1, N=N, steps=steps)
    U = np.clip(rng.normal(size=traj.U.shape), -1.0, 1.0)
    diag = {"saturated": np.abs(U[:, :, 0]) >= 1.0}
    if gains:
        diag.update(gain_norm=1 + 0.1 * rng.random((steps, N)),
                    g_check_norm=0.6 + rng.random(steps),
                    g_hat_norm_prev=0.5 + rng.random(steps))  # fmt: skip
    return dataclasses.replace(traj, controller=name, U=U, diagnostics=diag)


# ------------------------------------------------------------ repr and status
def test_repr_is_one_short_line_with_the_runs_facts(traj):
    text = repr(traj)
    steady = traj.metrics()["overall"]["steady_rmse"]
    assert text == (f"Trajectory(controller='oracle', plant='ring4_siso', steps={T}, N=4, n=1, "
                    f"m=1, dt=1, status=SUCCESS, steady_rmse={steady:.4g})")  # fmt: skip
    assert "array" not in text and "\n" not in text
    empty = synthetic(steps=0)
    steady = empty.metrics()["overall"]["steady_rmse"]
    assert repr(empty).endswith(f"steps=0, N=3, n=2, m=2, dt=1, status=SUCCESS, "
                                f"steady_rmse={steady:.4g})")  # fmt: skip


def test_status_prints_its_name_and_stays_an_int():
    assert str(Status.SUCCESS) == "SUCCESS" and f"{Status.DIVERGED}" == "DIVERGED"
    assert format(Status.PLANT_FAILED) == "PLANT_FAILED"
    assert f"{Status.NONFINITE_INPUT:>17}|" == "  NONFINITE_INPUT|"
    assert f"{Status.DIVERGED:d}" == "1" and int(Status.DIVERGED) == 1
    assert isinstance(Status.SUCCESS, int) and Status(2) is Status.PLANT_FAILED
    assert json.dumps({"status": Status.DIVERGED}) == '{"status": 1}'
    assert repr(Status.SUCCESS) == "<Status.SUCCESS: 0>"


# ------------------------------------------------------------ tidy table
def test_to_pandas_is_a_tidy_table_of_every_signal():
    traj = synthetic(2, 3, N=3, steps=6, dt=0.5, output_names=("pos", "vel"))
    df = traj.to_pandas()
    assert tuple(df.columns) == COLUMNS == ("k", "time", "agent", "signal", "channel", "value")
    sizes = df.groupby("signal").size().to_dict()
    assert sizes == {"y": 7 * 3 * 2, "y_measured": 42, "reference": 42, "error": 42,
                     "u": 6 * 3 * 3}  # fmt: skip
    row = df[(df.signal == "y") & (df.k == 5) & (df.agent == 2) & (df.channel == "vel")]
    assert row.value.tolist() == [5 + 20 + 100] and row.time.tolist() == [2.5]
    meas = df[(df.signal == "y_measured") & (df.k == 0) & (df.agent == 1)]
    assert meas.value.tolist() == [10.5, 110.5]
    err = df[df.signal == "error"].value.to_numpy()
    np.testing.assert_array_equal(err, (traj.Y - traj.reference[:7]).ravel())
    u = df[df.signal == "u"]
    assert sorted(set(u.channel)) == ["u1", "u2", "u3"] and u.k.max() == 5
    np.testing.assert_array_equal(u[u.channel == "u3"].value.to_numpy(), np.full(18, -3.0))
    np.testing.assert_allclose(df.time.to_numpy(), 0.5 * df.k.to_numpy())


def test_to_csv_writes_the_same_table_without_pandas(tmp_path, monkeypatch):
    traj = synthetic(2, 1, dt=0.1)
    traj = dataclasses.replace(traj, Y=traj.Y / 3.0)  # values that need all 17 digits
    expected = traj.to_pandas()
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas now fails
    with pytest.raises(ImportError):
        traj.to_pandas()
    path = tmp_path / "run.csv"
    traj.to_csv(path)
    assert [p.name for p in tmp_path.iterdir()] == ["run.csv"]  # atomic: no temporary left
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == COLUMNS and len(rows) - 1 == len(expected)
    for row, (_, want) in zip(rows[1:], expected.iterrows(), strict=True):
        assert (int(row[0]), int(row[2]), row[3], row[4]) == (
            want.k,
            want.agent,
            want.signal,
            want.channel,
        )
        assert float(row[1]) == want.time and float(row[5]) == want.value  # exact round trip


# ------------------------------------------------------------ dt, names, info
@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        ({"dt": 0}, ParameterError, "dt must be a finite number > 0; got 0"),
        ({"dt": float("inf")}, ParameterError, "dt must be a finite number > 0; got inf"),
        ({"dt": "0.1"}, ParameterTypeError, "dt must be a positive number; got '0.1'"),
        ({"dt": True}, ParameterTypeError, "dt must be a positive number; got True"),
        ({"output_names": ("a", "b", "c")}, ParameterError,
         "output_names must have 2 entries (one per output component); got 3: ('a', 'b', 'c')"),
        ({"input_names": ("f", "f")}, ParameterError,
         "input_names must be distinct; 'f' repeats in ('f', 'f')"),
        ({"input_names": ("f", "")}, ParameterError,
         "input_names must hold non-empty strings; got '' in ('f', '')"),
        ({"output_names": "pos"}, ParameterTypeError,
         "output_names must be a tuple of 2 strings; got str 'pos'"),
    ],
)  # fmt: skip
def test_dt_and_names_are_validated(kwargs, error, message):
    with pytest.raises(error) as info:
        synthetic(2, 2, **kwargs)
    assert str(info.value) == message


def test_dt_and_names_default_and_travel_through_the_file(tmp_path):
    plain = synthetic(2, 1)
    assert (plain.dt, plain.output_names, plain.input_names) == (1.0, ("y1", "y2"), ("u1",))
    named = synthetic(2, 1, dt=0.02, output_names=["x", "v"], input_names=("F",))
    assert named.output_names == ("x", "v")  # a list is kept as a tuple
    np.testing.assert_allclose(named.time, 0.02 * np.arange(7))
    named.save(tmp_path / "t.npz")
    back = Trajectory.load(tmp_path / "t.npz")
    assert (back.dt, back.output_names, back.input_names) == (0.02, ("x", "v"), ("F",))
    # a file written before dt and names existed loads with the defaults
    arrays, meta = read_npz(tmp_path / "t.npz")
    for key in ("dt", "output_names", "input_names"):
        del meta[key]
    atomic_write_npz(tmp_path / "old.npz", arrays, meta)
    old = Trajectory.load(tmp_path / "old.npz")
    assert (old.dt, old.output_names, old.input_names) == (1.0, ("y1", "y2"), ("u1",))
    meta.update(dt=-1.0)
    atomic_write_npz(tmp_path / "bad.npz", arrays, meta)
    with pytest.raises(DataError, match=r"bad\.npz: dt must be a finite number > 0; got -1\.0"):
        Trajectory.load(tmp_path / "bad.npz")


def test_simulation_takes_dt_and_names_from_the_plant(plant, traj):
    ctrl = iddc.Oracle(plant)
    parts = (traj.Y, traj.Y_measured, traj.U, traj.held, {}, Status.SUCCESS, "")
    named = SimpleNamespace(name="p", dt=0.25, output_names=("level",), input_names=("valve",))
    out = _trajectory(named, ctrl, traj.reference, 0, T, *parts)
    assert (out.dt, out.output_names, out.input_names) == (0.25, ("level",), ("valve",))
    bare = _trajectory(SimpleNamespace(name="p"), ctrl, traj.reference, 0, T, *parts)
    assert (bare.dt, bare.output_names, bare.input_names) == (1.0, ("y1",), ("u1",))


def test_info_is_a_plain_dict_of_what_the_run_was(traj):
    info = traj.info
    assert info["controller"] == "oracle" and info["plant"] == "ring4_siso"
    assert info["status"] == "SUCCESS" and info["steps"] == T and info["dt"] == 1.0
    assert (info["N"], info["n"], info["m"]) == (4, 1, 1)
    assert info["output_names"] == ["y1"] and info["input_names"] == ["u1"]
    assert info["hyperparameters"] == traj.hyperparameters and info["hyperparameters"]
    assert info["seed"] == 3 and info["steps_requested"] == T  # the run's facts
    assert json.loads(json.dumps(info)) == info  # plain values only


# ------------------------------------------------------------ ax= and pyplot
def test_every_plot_function_draws_into_given_axes(traj, plant):
    fig, axes = plt.subplots(4, 3)
    assert plot_outputs(traj, ax=axes[:, 0]) is fig
    np.testing.assert_array_equal(axes[2, 0].get_lines()[0].get_ydata(), traj.Y[:, 2, 0])
    assert plot_inputs(traj, ax=list(axes[:, 1])) is fig
    assert axes[3, 1].get_ylabel() == "$u_{3}$"
    assert plot_error_norm(traj, ax=axes[0, 2]) is fig and axes[0, 2].get_yscale() == "log"
    assert plot_graph(plant.graph, ax=axes[1, 2]) is fig and len(axes[1, 2].patches) == 5
    assert plot_gains(gains_traj("g"), ax=axes[2:, 2]) is fig
    assert len(axes[3, 2].get_lines()) == 2
    assert fig._suptitle is None and not fig.legends  # the caller's figure keeps its own
    assert axes[0, 0].get_title() == "Outputs and reference"
    assert plt.get_fignums() == [fig.number]  # nothing else was created
    with pytest.raises(ParameterError, match=r"ax must be an array of 4 Axes \(4 agents × 1 "
                                             r"outputs\); got"):  # fmt: skip
        plot_outputs(traj, ax=axes[:2, 0])
    with pytest.raises(ParameterError, match=r"ax must be one Axes \(one panel\)"):
        plot_error_norm(traj, ax="axes")
    figs = plot_trajectory(traj, ax={"error_norm": axes[0, 2]})
    assert figs["error_norm"] is fig and figs["outputs"] is not fig
    with pytest.raises(ParameterError, match=r"unknown figure keys \['eror_norm'\]"):
        plot_trajectory(traj, ax={"eror_norm": axes[0, 2]})
    with pytest.raises(ParameterError, match="ax must be a dict figure key"):
        traj.plot(ax=axes[0, 0])


def test_new_figures_are_pyplots_and_saving_can_close_them(traj, tmp_path):
    figs = traj.plot()
    assert sorted(plt.get_fignums()) == sorted(f.number for f in figs.values())
    assert len(figs) == 3  # outputs, error norm, inputs (no gains for the oracle)
    save_figure(figs["outputs"], tmp_path / "kept", ("png",))
    assert figs["outputs"].number in plt.get_fignums()  # close=False keeps it for show()
    save_figure(figs["outputs"], tmp_path / "out", ("png",), close=True)
    with pytest.raises(ParameterError, match="formats"):
        save_figure(figs["inputs"], tmp_path / "bad", ("bmp-ish",), close=True)
    assert plt.get_fignums() == [figs["error_norm"].number]  # closed even when it failed


def test_run_folder_figures_leave_no_pyplot_figure_open(traj, plant, tmp_path):
    plt.close("all")
    trajs = {"oracle": traj, "paper": gains_traj("paper", steps=T)}
    for name, t in trajs.items():  # the files a figure job reads
        t.save(tmp_path / "trajectories" / f"{name}.npz")
    folder = SimpleNamespace(target=lambda rel: tmp_path / rel, source=lambda rel: tmp_path / rel)
    out = draw_figures(folder, plant, trajs, {}, ["png"])
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == [
        "error_norm.png",
        "gains_paper.png",
        "graph.png",
        "inputs.png",
        "outputs.png",
    ]
    assert len(out) == 5
    assert plt.get_fignums() == []


# ------------------------------------------------------------ the report's figures
def test_input_legend_fits_the_figure():
    names = ["paper", "plus", "feedforward", "one_step", "mpc", "mfac", "pid", "oracle"]
    runs = {n: gains_traj(n, seed=k, gains=False) for k, n in enumerate(names)}
    fig = plot_inputs(runs, u_bounds=(-1.0, 1.0))
    fig.canvas.draw()
    (legend,) = fig.legends
    box, width = legend.get_window_extent(), fig.bbox.width
    assert 0 <= box.x0 and box.x1 <= width, (box, width)  # not clipped on either side
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels[:8] == names and "$D_u$ bounds" in labels
    assert "saturated (at a bound of $D_u$)" in labels


def test_gain_norms_are_told_apart_by_label_and_style():
    fig = plot_gains(gains_traj("paper"))
    g_check, g_hat = fig.axes[1].get_lines()
    assert "desired contraction (42)" in g_check.get_label() and "Ǧ" in g_check.get_label()
    assert "estimate of $G$ (41)" in g_hat.get_label() and "Ĝ" in g_hat.get_label()
    assert g_check.get_linestyle() != g_hat.get_linestyle()
    assert g_check.get_color() != g_hat.get_color() and g_hat.get_marker() == "."
    from iddc.monitor import Theorem2Report

    s = np.full(10, 0.5)
    rep = Theorem2Report(s, s, s, s, s, threshold=0.5 / 3, fraction=1.0, no_root_fraction=0.0,
                         reference_residual=0.0, norm="global")  # fmt: skip
    lows = plot_monitor(rep).axes[1].get_lines()
    assert len({ln.get_linestyle() for ln in lows}) == len(lows) == 3


def test_report_tabulates_each_controllers_hyperparameters(tmp_path, traj):
    params = {"oracle": traj.hyperparameters,
              "paper": {"beta": 0.5, "c": -0.3, "norm": "global", "record_matrices": True,
                        "chunk_size": 1024, "weights": [1, 2]}}  # fmt: skip
    metrics = {"oracle": traj.metrics()}
    out = write_report(tmp_path / "r.html", title="t", metrics=metrics, figures={},
                       parameters=params)  # fmt: skip
    text = out.read_text(encoding="utf-8")
    assert "<h2>Controllers</h2>" in text
    assert ("<td class=\"name\">paper</td><td class=\"name\">beta = 0.5, c = -0.3, norm = "
            "global, record_matrices = True, chunk_size = 1024</td>") in text  # fmt: skip
    first = next(iter(traj.hyperparameters))
    assert f"{first} = " in text
    assert "Controllers" not in write_report(
        tmp_path / "n.html", title="t", metrics=metrics, figures={}
    ).read_text(encoding="utf-8")
    with pytest.raises(ParameterError, match="parameters must be a dict controller name"):
        write_report(
            tmp_path / "x.html", title="t", metrics=metrics, figures={}, parameters={"oracle": 0.5}
        )
