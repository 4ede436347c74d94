"""The figures of a run folder, drawn on two processes.

Each figure is a *job*: a small JSON-ready description (which plot, the run files it
reads, where it is written). :func:`draw_figures` hands about half of them, by
estimated cost, to one helper process (``python -m iddc._figures``), started early by
:class:`FigureHelper` so that its imports overlap the closed loops, and draws the rest
itself. Both sides run :func:`draw_job`, the same code on the same files, and the
helper applies the caller's changed matplotlib settings first, so a figure is the
same whichever process draws it (the PNG bytes are tested equal). Matplotlib draws
while holding the GIL, hence a process and not a thread: on two cores the figure
stage of the default run takes about half as long.

The helper speaks JSON lines on its standard input and output (nothing is pickled):
first the settings, then one job a line; it answers ``{"ready": true}`` once it has
imported matplotlib, then one line a job. Whatever the helper fails to draw (it did
not start, died, timed out, or a job raised) the caller draws itself, so an error is
raised where the run is, with its own message.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["FigureHelper", "draw_figures", "draw_job", "figure_captions", "figure_jobs"]

# rough seconds of one figure in PNG (SVG about 60 % more), for sharing the work out
_COST = {
    "outputs": 1.0,
    "error_norm": 1.0,
    "inputs": 1.0,
    "graph": 0.3,
    "gains": 0.7,
    "monitor": 1.0,
}
_MIN_JOBS = 4  # fewer figures are drawn here: a helper would not pay for its start
# what the helper's own matplotlib must not take from the caller's settings
_LOCAL_RC = ("backend", "backend_fallback", "interactive", "webagg.", "savefig.directory")


def _figures_of(
    trajs: Mapping[str, Any], monitors: Mapping[str, Any]
) -> list[tuple[str, str, str]]:
    """(caption, stem, kind) of every figure a run draws, the kind's controller
    after a colon (``"gains:plus"``)."""
    figs = [
        ("Outputs and references", "figures/outputs", "outputs"),
        ("Tracking-error norm ‖E(k)‖", "figures/error_norm", "error_norm"),
        ("Inputs (saturation marked)", "figures/inputs", "inputs"),
        ("Communication graph", "figures/graph", "graph"),
    ]
    for name, traj in trajs.items():
        if "gain_norm" in traj.diagnostics:
            figs.append((f"Gain norms: {name}", f"figures/gains_{name}", f"gains:{name}"))
    for name in monitors:
        figs.append((f"Theorem 2 monitor: {name}", f"figures/monitor_{name}", f"monitor:{name}"))
    return figs


def figure_captions(trajs: Mapping[str, Any], monitors: Mapping[str, Any]) -> list[tuple[str, str]]:
    """(caption, path) of every figure a run draws for these loops and monitors."""
    return [(cap, f"{stem}.png") for cap, stem, _ in _figures_of(trajs, monitors)]


def figure_jobs(
    folder: Any,
    plant: Any,
    trajs: Mapping[str, Any],
    monitors: Mapping[str, Any],
    formats: Sequence[str],
) -> list[dict[str, Any]]:
    """The jobs of every figure of the run, in :func:`figure_captions`' order.

    A job reads the run's files (``trajectories/<name>.npz``, ``monitor/<name>.json``,
    through ``folder.source``) and writes ``figures/<stem>.<format>`` for each format.
    """
    files = {name: str(folder.source(f"trajectories/{name}.npz")) for name in trajs}
    jobs = []
    for _, stem, what in _figures_of(trajs, monitors):
        kind, _, name = what.partition(":")
        job: dict[str, Any] = {
            "kind": kind,
            "stem": stem,
            "formats": list(formats),
            "out": str(folder.target(stem)),
        }
        if kind in ("outputs", "error_norm", "inputs"):
            job["trajectories"] = [[n, path] for n, path in files.items()]
        if kind == "inputs":
            job["u_bounds"] = [_listed(plant.u_lower), _listed(plant.u_upper)]
        if kind == "graph":
            job["graph"] = plant.graph.to_dict()
        if kind == "gains":
            job["trajectories"] = [[name, files[name]]]
        if kind == "monitor":
            job["monitor"] = str(folder.source(f"monitor/{name}.json"))
        job["cost"] = _COST[kind] * (1.0 + 0.6 * (len(formats) - 1))
        jobs.append(job)
    return jobs


def _listed(values: Any) -> Any:
    import numpy as np

    return np.asarray(values, float).tolist()


def draw_job(job: Mapping[str, Any], loaded: Mapping[str, Any] | None = None) -> list[str]:
    """Draw one job's figure and write it in each of its formats; the paths written.

    ``loaded``: trajectories (name → :class:`~iddc.Trajectory`) and monitor reports
    (``"monitor:<path>"`` → dict) this process already holds; the others are read
    from the job's files.
    """
    import numpy as np

    from . import plotting
    from ._monitor_report import Theorem2Report

    loaded = loaded or {}
    kind = job["kind"]
    trajs = {}
    if "trajectories" in job:
        from .trajectory import Trajectory

        trajs = {
            name: loaded[name] if name in loaded else Trajectory.load(path)
            for name, path in job["trajectories"]
        }
    if kind == "outputs":
        fig = plotting.plot_outputs(trajs)
    elif kind == "error_norm":
        fig = plotting.plot_error_norm(trajs)
    elif kind == "inputs":
        low, high = (np.asarray(b, float) for b in job["u_bounds"])
        fig = plotting.plot_inputs(trajs, u_bounds=(low, high))
    elif kind == "graph":
        from .graph import Graph

        fig = plotting.plot_graph(Graph.from_dict(job["graph"]))
    elif kind == "gains":
        fig = plotting.plot_gains(next(iter(trajs.values())))
    elif kind == "monitor":
        key = f"monitor:{job['monitor']}"
        data = loaded[key] if key in loaded else json.loads(Path(job["monitor"]).read_text())
        fig = plotting.plot_monitor(Theorem2Report.from_dict(data))
    else:
        raise ValueError(f"unknown figure kind {kind!r}")
    if fig is None:  # nothing to draw (plot_gains of a run of 0 steps)
        return []
    paths = plotting.save_figure(fig, job["out"], formats=tuple(job["formats"]), close=True)
    return [str(p) for p in paths]


def _rc_changes() -> dict[str, Any] | None:
    """The caller's matplotlib settings that differ from its defaults, JSON-ready;
    None when one of them cannot be sent as JSON (then the caller draws everything)."""
    if "matplotlib" not in sys.modules:
        return {}  # nothing imported, nothing changed
    import matplotlib

    changed = {}
    for key, value in matplotlib.rcParams.items():
        if key.startswith(_LOCAL_RC) or value == matplotlib.rcParamsDefault.get(key, value):
            continue
        try:
            json.dumps(value)
        except TypeError:
            return None
        changed[key] = value
    return changed


class FigureHelper:
    """One helper process that draws figure jobs (started by :meth:`start`, whose
    imports then run while the caller does other work); a context manager that
    stops it. On one core, or where it cannot start, it draws nothing."""

    def __init__(self) -> None:
        self._proc: subprocess.Popen[str] | None = None
        self._reader: threading.Thread | None = None
        self._ready = threading.Event()
        self._replies: list[dict[str, Any]] = []

    def start(self) -> None:
        """Start the process (once; nothing on a one-core machine)."""
        if self._proc is not None or _cores() < 2:
            return
        rc = _rc_changes()
        if rc is None:
            return
        env = {**os.environ, "MPLBACKEND": "agg", "PYTHONUNBUFFERED": "1"}
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "iddc._figures"], stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, text=True, env=env,
            )  # fmt: skip
            assert self._proc.stdin is not None
            self._proc.stdin.write(json.dumps({"rc": rc}) + "\n")
            self._proc.stdin.flush()
        except (OSError, ValueError):
            self.close()
            return
        self._reader = threading.Thread(target=self._read, args=(self._proc,), daemon=True)
        self._reader.start()

    def _read(self, proc: subprocess.Popen[str]) -> None:
        """Collect the helper's replies until it closes its output."""
        assert proc.stdout is not None
        with contextlib.suppress(OSError, ValueError):
            for line in proc.stdout:
                with contextlib.suppress(ValueError):
                    reply = json.loads(line)
                    if isinstance(reply, dict) and reply.get("ready"):
                        self._ready.set()
                    elif isinstance(reply, dict):
                        self._replies.append(reply)

    def draw(self, jobs: Sequence[Mapping[str, Any]], loaded: Mapping[str, Any]) -> list[str]:
        """Draw ``jobs``, about half here and half in the helper; the paths written."""
        if len(jobs) >= _MIN_JOBS:  # fewer: no process is started for them
            self.start()
        proc, mine, theirs = self._proc, list(jobs), []
        if proc is not None and len(jobs) >= _MIN_JOBS:
            mine, theirs = _share(jobs, helper_ready=self._ready.is_set())
            try:
                assert proc.stdin is not None
                proc.stdin.write("".join(json.dumps(j) + "\n" for j in theirs))
                proc.stdin.close()  # the helper's end of work
            except (OSError, ValueError):
                self.close()
                mine, theirs = list(jobs), []
        written = [p for job in mine for p in draw_job(job, loaded)]
        if not theirs:
            return written
        done = self._collect(theirs)
        for job in theirs:  # what the helper did not draw is drawn here
            written += done[job["stem"]] if job["stem"] in done else draw_job(job, loaded)
        return written

    def _collect(self, jobs: Sequence[Mapping[str, Any]]) -> dict[str, list[str]]:
        """stem → paths of the jobs the helper reports drawn; waits at most a minute
        beyond the estimated time, then stops it."""
        assert self._reader is not None
        self._reader.join(timeout=60.0 + 10.0 * sum(float(j["cost"]) for j in jobs))
        self.close()
        done = {}
        for reply in self._replies:
            paths = reply.get("paths")
            if isinstance(paths, list) and all(Path(str(p)).is_file() for p in paths):
                done[str(reply.get("stem"))] = [str(p) for p in paths]
        return done

    def close(self) -> None:
        """Stop the helper (if it runs) and wait for it."""
        proc, self._proc = self._proc, None
        if proc is None:
            return
        with contextlib.suppress(OSError, ValueError):
            if proc.stdin is not None:
                proc.stdin.close()
        with contextlib.suppress(OSError, subprocess.TimeoutExpired):
            proc.kill()
            proc.wait(timeout=10)
        if self._reader is not None:
            self._reader.join(timeout=10)
        with contextlib.suppress(OSError, ValueError):
            if proc.stdout is not None:
                proc.stdout.close()

    def __enter__(self) -> FigureHelper:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _share(jobs: Sequence[Mapping[str, Any]], *, helper_ready: bool) -> tuple[list[Any], list[Any]]:
    """(this process's jobs, the helper's): the dearest first, each to the side with
    less work so far; each side in the jobs' order. The side that has not drawn yet
    starts behind: the helper by its imports, or, once it has drawn its warm-up
    figure, this process by its first figure's set-up (fonts, mathtext)."""
    load = [2.0, 0.0] if helper_ready else [0.0, 1.0]
    sides: list[list[int]] = [[], []]
    for k in sorted(range(len(jobs)), key=lambda k: -float(jobs[k]["cost"])):
        side = 0 if load[0] <= load[1] else 1
        sides[side].append(k)
        load[side] += float(jobs[k]["cost"])
    return [jobs[k] for k in sorted(sides[0])], [jobs[k] for k in sorted(sides[1])]


def draw_figures(
    folder: Any,
    plant: Any,
    trajs: Mapping[str, Any],
    monitors: Mapping[str, Any],
    formats: Sequence[str],
    *,
    helper: FigureHelper | None = None,
) -> dict[str, Path]:
    """Draw every figure of the run into ``folder``'s ``figures/``; caption → path
    (the PNG where one is drawn). ``helper``: the process that takes half of them."""
    jobs = figure_jobs(folder, plant, trajs, monitors, formats)
    loaded: dict[str, Any] = dict(trajs)
    loaded.update({f"monitor:{folder.source(f'monitor/{n}.json')}": m for n, m in monitors.items()})
    with contextlib.ExitStack() as stack:
        if helper is None:
            helper = stack.enter_context(FigureHelper())
        written = set(helper.draw(jobs, loaded))
    out: dict[str, Path] = {}
    for (cap, _), job in zip(figure_captions(trajs, monitors), jobs, strict=True):
        first = "png" if "png" in job["formats"] else job["formats"][0]
        path = f"{job['out']}.{first}"
        if path in written:
            out[cap] = Path(path)
    return out


def _warm_up() -> None:
    """Draw a small figure with mathtext and a log axis into memory: the fonts, the
    mathtext parser and the renderer are set up before the first real job."""
    import io

    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(2, 2), layout="constrained")
    ax = fig.subplots()
    ax.plot([1, 2], [1, 10], label=r"$\delta_c(k)=\|G\|$")
    ax.set_yscale("log")
    ax.legend()
    fig.savefig(io.BytesIO(), format="png", dpi=50)
    plt.close(fig)


def _serve() -> None:
    """The helper's loop: settings, then draw each job it is sent."""
    reply = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # anything a library prints goes to stderr, not into the replies
    import matplotlib

    matplotlib.use("agg")
    from . import plotting  # noqa: F401  (imported before "ready")

    first = sys.stdin.readline()
    if first:
        matplotlib.rcParams.update(json.loads(first).get("rc", {}))
    _warm_up()
    reply.write(json.dumps({"ready": True}) + "\n")
    for line in sys.stdin:
        job = json.loads(line)
        try:
            reply.write(json.dumps({"stem": job["stem"], "paths": draw_job(job)}) + "\n")
        except Exception as exc:  # the caller draws it again and raises there
            reply.write(json.dumps({"stem": job.get("stem"), "error": repr(exc)}) + "\n")
    reply.close()


if __name__ == "__main__":  # pragma: no cover - the helper process
    _serve()
