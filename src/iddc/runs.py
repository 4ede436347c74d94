"""Run folders: the staged pipeline excite → fit → control → metrics → figures → report.

A run folder ``runs/<name>-<timestamp>/`` holds::

    iddc-run.json          the manifest: format name and version, iddc version, the
                           config digest, the user plant file (copy, original, SHA-256)
    config.yaml            the resolved config (defaults filled in)
    plant/<file>.py        a copy of the user plant file, if the config names one
    dataset.npz            Phase A record             (stage "data")
    model.npz              the fitted per-agent model (stage "model")
    trajectories/<c>.npz   one closed loop per controller (stage "control:<c>")
    monitor/<c>.json       Theorem 2 monitor of each IDDOTTC run
    metrics.json           every controller's metrics
    figures/*.png|svg      outputs, error norm, inputs, gains, monitor, graph
    report.html            one self-contained page
    stages.json            for each completed stage: the hash of its inputs, its files
                           and their SHA-256

iddc writes only into a new or empty folder or one of its own run folders (one with
the manifest); anything else is a :class:`~iddc.ConfigError` unless ``force`` (and
even then never over a file of the names above). The folder is locked
(``.iddc-run.lock``, an OS lock) while a run is in it. Nothing is written before the
plant loads and the reference is built; ``config.yaml`` and ``metrics.json`` are
written once every stage has succeeded.

Every file is written atomically (write to a temporary ``.<name>.*.tmp`` in the same
folder, fsync, rename), and a stage is recorded in ``stages.json`` only after its
files are in place, with each file's SHA-256. A rerun into the same folder
reuses each stage whose input hash is unchanged and whose files exist with the
recorded content, and redoes the rest, so a run killed at any point (SIGTERM or
SIGKILL) resumes from its last completed stage; temporary files a killed run left
behind are removed when the folder is opened. A rerun's figures stage first removes
the previous figures. Nothing outside the folder is written: every path is checked
by :meth:`RunFolder.target`.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ._figures import FigureHelper, draw_figures, figure_captions
from ._io import digest, json_text, jsonable, write_json
from ._run_folder import RunFolder
from ._run_parts import MANIFEST, manifest_text, open_run, precompile
from .config import RunConfig

__all__ = ["RunFolder", "RunResult", "new_run_dir", "run_pipeline"]

_VERSION = "2"  # bump when a stage's computation changes meaning


def new_run_dir(root: str | Path, name: str) -> Path:
    """``root/<name>-<UTC timestamp>``, made unique with a counter if needed."""
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{name}-{stamp}"
    path, i = base, 1
    while path.exists():
        path = base.with_name(f"{base.name}-{i}")
        i += 1
    return path


@dataclasses.dataclass
class RunResult:
    """What :func:`run_pipeline` produced."""

    path: Path
    metrics: dict[str, dict[str, Any]]
    monitors: dict[str, dict[str, Any]]
    reused: list[str]
    redone: list[str]
    seconds: float
    figures: dict[str, Path]


def run_pipeline(
    config: RunConfig,
    base: Path | None,
    out: str | Path,
    *,
    on_stage: Callable[[str, str], None] | None = None,
    quiet: bool = True,
    force: bool = False,
    plant_from_run: bool = False,
    redraw: bool = False,
) -> RunResult:
    """Run (or resume) the whole job in folder ``out``.

    ``on_stage(stage, status)`` is called with status ``"start"``, ``"done"`` or
    ``"reused"`` (the CLI draws its progress display from it).

    ``out`` must be new, empty or an iddc run folder (``iddc-run.json``); anything
    else (a file, a folder with other content) is a :class:`~iddc.ConfigError`
    unless ``force``. A user plant file is copied into the folder (``plant/``, its
    SHA-256 in the manifest); a rerun whose plant file changed since is an error
    unless ``force``, and ``plant_from_run`` loads the stored copy instead (how
    ``iddc plot`` redraws a run, whatever the current directory holds). Nothing is
    written before the plant loads and the reference is built; ``config.yaml`` and
    ``metrics.json`` are written last, so a rerun that fails leaves them as they
    were. A second process on the same folder gets ``run folder X is in use by PID N``.
    """
    t_start = time.perf_counter()
    path = Path(out)
    with (open_run(config, base, path, force=force, plant_from_run=plant_from_run) as opened,
          FigureHelper() as helper):  # fmt: skip
        result = _run_stages(config, path, opened, on_stage=on_stage, quiet=quiet,
                             redraw=redraw, helper=helper)  # fmt: skip
    result.seconds = time.perf_counter() - t_start
    return result


def _run_stages(
    config: RunConfig,
    path: Path,
    opened: dict[str, Any],
    *,
    on_stage: Callable[[str, str], None] | None,
    quiet: bool,
    redraw: bool = False,
    helper: FigureHelper | None = None,
) -> RunResult:
    from . import pipeline as cell
    from .control._registry import CONTROLLERS
    from .data import Dataset
    from .model import Model
    from .trajectory import Trajectory

    notify = on_stage or (lambda s, st: None)
    folder = RunFolder(path, staged=opened["staged"])
    if redraw:  # forget the figure stages only (rewritten when they are redone)
        folder.forget("figures", "report")
    if opened["plant_copy"] is not None:
        folder.put(*opened["plant_copy"])
    reused: list[str] = []
    redone: list[str] = []
    plant, ref, plant_id = opened["plant"], opened["ref"], opened["plant_id"]
    for spec in config.controllers:  # refuse a bad output path before any work is done
        folder.target(f"trajectories/{spec.name}.npz")
        folder.target(f"monitor/{spec.name}.json")

    def stage(
        name: str, digest: str, files: list[str] | Callable[[], list[str]],
        compute: Callable[[], None],
    ) -> None:  # fmt: skip
        if folder.fresh(name, digest):
            reused.append(name)
            notify(name, "reused")
            return
        notify(name, "start")
        t0 = time.perf_counter()
        compute()
        written = files() if callable(files) else files
        folder.done(name, digest, written, time.perf_counter() - t0)
        redone.append(name)
        notify(name, "done")

    # Phase A: excite and record.
    d_data = digest(_VERSION, "data", plant_id, config.data.model_dump(mode="json"), config.seed)

    def do_data() -> None:
        cell.record_data(config, plant).save(folder.target("dataset.npz"))

    stage("data", d_data, ["dataset.npz"], do_data)

    # Phase B: fit one network per agent.
    d_model = digest(_VERSION, "model", d_data, config.model.model_dump(mode="json"), config.seed)
    need_model = cell.needs_model(config)

    def do_model() -> None:
        ds = Dataset.load(folder.source("dataset.npz"))
        cell.fit_model(config, ds, quiet=quiet).save(folder.target("model.npz"))

    warmers = []
    if need_model and not folder.fresh("model", d_model):
        warmers = precompile(config, plant, ref)  # compiles while the model trains
    if need_model:
        stage("model", d_model, ["model.npz"], do_model)
        model = Model.load(folder.source("model.npz"), graph=plant.graph)
    else:
        model = None

    for thread in warmers:
        thread.join()

    # Phase C: one closed loop per controller, then the Theorem 2 monitor.
    metrics: dict[str, dict[str, Any]] = {}
    monitors: dict[str, dict[str, Any]] = {}
    trajs: dict[str, Any] = {}
    d_ref = hashlib.sha256(np.ascontiguousarray(ref).tobytes()).hexdigest()[:16]
    traj_digests = []
    tuned: dict[str, dict[str, Any]] = {}
    for spec in config.controllers:
        options = cell.controller_options(config, spec)
        upstream = d_model if CONTROLLERS[spec.kind][1] else digest(plant_id)
        if cell.is_tuned(config, spec):
            trel = f"tuning/{spec.name}.json"
            d_tune = digest(_VERSION, "tune", upstream, plant_id, spec.kind, options, d_ref,
                             config.tune.trials, config.steps)  # fmt: skip

            def do_tune(spec: Any = spec, trel: str = trel) -> None:
                res = cell.tuned_options(config, spec, plant, ref, model)
                write_json(folder.target(trel), res, indent=None, sort_keys=False)

            stage(f"tune:{spec.name}", d_tune, [trel], do_tune)
            best = json.loads(folder.source(trel).read_text())["best"]
            options = {**best, **({"label": options["label"]} if "label" in options else {})}
            tuned[spec.name] = best
        d_ctrl = digest(_VERSION, "control", upstream, plant_id, spec.kind, options, d_ref,
                         config.seed)  # fmt: skip
        traj_digests.append(d_ctrl)
        rel = f"trajectories/{spec.name}.npz"

        def do_control(spec: Any = spec, options: dict = options, rel: str = rel) -> None:
            if helper is not None and config.figures:  # its imports overlap the loops
                helper.start()
            ctrl = cell.build_controller(config, spec, model=model, plant=plant, options=options)
            cell.close_loop(config, plant, ctrl, ref).save(folder.target(rel))

        stage(f"control:{spec.name}", d_ctrl, [rel], do_control)
        traj = Trajectory.load(folder.source(rel))
        trajs[spec.name] = traj
        mrel = f"monitor/{spec.name}.json"
        d_mon = digest(_VERSION, "monitor", d_ctrl)
        if cell.wants_monitor(config, spec, plant) and "gain" in traj.diagnostics:

            def do_monitor(spec: Any = spec, traj: Any = traj, mrel: str = mrel) -> None:
                _, rep = cell.evaluate(config, spec, plant, traj)
                write_json(folder.target(mrel), rep.to_dict(), indent=None, sort_keys=False)

            stage(f"monitor:{spec.name}", d_mon, [mrel], do_monitor)
            monitors[spec.name] = json.loads(folder.source(mrel).read_text())
        metrics[spec.name] = traj.metrics(skip=config.metrics.skip, delta=config.metrics.delta)
        if spec.name in tuned:  # the values the result was obtained with
            metrics[spec.name]["tuned_options"] = tuned[spec.name]
        if spec.name in monitors:
            metrics[spec.name]["theorem2_fraction"] = monitors[spec.name]["fraction"]

    # Figures and the report.
    d_fig = digest(_VERSION, "figures", traj_digests, config.figures, config.monitor)
    figures: dict[str, Path] = {}

    def do_figures() -> None:
        for old in _figure_paths(folder.root):  # an earlier attempt's, or (written in
            old.unlink()  # place) an unfinished run's: not this run's
        if config.figures:  # ``figures: []`` asks for none
            figures.update(draw_figures(folder, plant, trajs, monitors, config.figures,
                                        helper=helper))  # fmt: skip

    def figure_files() -> list[str]:
        return [str(p.relative_to(folder.root)) for p in _figure_paths(folder.root)]

    stage("figures", d_fig, figure_files, do_figures)
    if not figures:
        figures = {
            cap: folder.source(rel) for cap, rel in figure_captions(trajs, monitors)
            if folder.source(rel).is_file()
        }  # fmt: skip
    title = f"iddc run {config.name}: {plant.name}"
    parameters = {name: t.hyperparameters for name, t in trajs.items()}
    d_rep = digest(_VERSION, "report", d_fig, jsonable(metrics), title, config.to_yaml(),
                   jsonable(parameters))  # fmt: skip

    def do_report() -> None:
        from .report import write_report

        write_report(
            folder.target("report.html"),
            title=title,
            metrics=metrics,
            figures={cap: p for cap, p in figures.items() if p.suffix == ".png" and p.is_file()},
            config_text=config.to_yaml(),
            monitor=monitors or None,
            parameters=parameters,
            notes=[f"plant: {plant.name}, N = {plant.n_agents}, n = {plant.n}, m = {plant.m}",
                   f"steps: {config.steps}, seed: {config.seed}"],
        )  # fmt: skip

    stage("report", d_rep, ["report.html"], do_report)
    # the run's record, written once every stage has succeeded (the manifest last: a
    # config digest in it marks the run finished)
    manifest = {**opened["manifest"], "config_digest": digest(config.model_dump(mode="json"))}
    folder.commit({
        "metrics.json": json_text(metrics, indent=2, sort_keys=True),
        "config.yaml": config.to_yaml(),
        MANIFEST: manifest_text(manifest),
    })  # fmt: skip
    return RunResult(
        path=folder.path, metrics=metrics, monitors=monitors, reused=reused, redone=redone,
        seconds=0.0, figures={cap: folder.live_path(p) for cap, p in figures.items()},
    )  # fmt: skip


def _figure_paths(root: Path) -> list[Path]:
    fdir = root / "figures"
    if not fdir.is_dir():
        return []
    return [p for p in sorted(fdir.iterdir())
            if p.suffix in (".png", ".svg") and p.is_file() and not p.is_symlink()]  # fmt: skip
