"""The ``iddc`` command line: a thin Typer layer over :mod:`iddc.runs` and friends.

No logic of its own: every verb parses its arguments, calls the library and prints.
Errors iddc raises on purpose are printed as one line (exit code 2), never as a
traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from . import _cli_scale
from ._cli_common import (
    ConfigArg,
    FormatOpt,
    JsonOpt,
    QuietOpt,
    SeedOpt,
    SetOpt,
    app_options,
    config_order,
    fail,
    load,
    output_format,
    setup_jax_cache,
)
from ._cli_display import catalogue_json, print_catalogue, print_table, summary
from ._io import json_text, write_json

app = typer.Typer(
    name="iddc",
    help=(
        "Data-driven trajectory tracking for nonlinear multi-agent systems: excite a "
        "plant, fit one network per agent, close the loop with the paper's IDDOTTC "
        "controller or a baseline, and get metrics, figures and a report."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,  # help text as written: "[[i, j], ...]" is not markup
)
config_app = typer.Typer(help="Inspect configurations.", no_args_is_help=True,
                         rich_markup_mode=None)  # fmt: skip
app.add_typer(config_app, name="config")
app.callback()(app_options)  # --version

# The option types, the error exit and the config loader every command shares are in
# _cli_common, the tables they print in _cli_display, and the scale commands (sweep,
# agent, deploy) in _cli_scale, registered below beside the others.


# --------------------------------------------------------------------------- run
@app.command(short_help="The whole job: excite, fit, control, metrics, figures, report.")
def run(
    config: ConfigArg = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="Run folder; an existing one is resumed (unchanged stages reused)."
        ),
    ] = None,
    root: Annotated[Path, typer.Option(help="Where new run folders go.")] = Path("runs"),
    overrides: SetOpt = None,
    seed: SeedOpt = None,
    force: Annotated[
        bool,
        typer.Option(
            "--force",
            help="Write into a non-empty folder that is not an iddc run folder, or "
            "recompute a run whose plant file changed.",
        ),
    ] = False,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
    fmt: FormatOpt = None,
) -> None:
    """Run the whole job: excite -> fit -> control -> metrics -> figures -> report.

    With no CONFIG it runs the built-in default: ring4_siso, the paper's controller
    beside every baseline. The run folder is runs/<name>-<timestamp>/ unless --out
    names one; iddc writes only into a new or empty folder or one of its own run
    folders (marked by iddc-run.json), unless --force.
    """
    from rich.console import Console
    from rich.markup import escape

    from ._errors import ConfigError, IDDCError
    from ._run_parts import check_target
    from .runs import new_run_dir, run_pipeline

    fmt = output_format(fmt, as_json)
    console = Console(stderr=True, quiet=quiet or fmt == "json")
    try:
        cfg, base = load(config, overrides, seed)
        folder = out if out is not None else new_run_dir(root, cfg.name)
        if out is not None and not str(out).strip():
            raise ConfigError("--out is empty: name a run folder")
        check_target(folder, force=force)  # before any work, not after the fit
        setup_jax_cache()
        console.print(f"[bold]iddc run[/] {escape(cfg.name)} -> {escape(str(folder))}")
        with console.status("starting") as status:

            def on_stage(stage: str, state: str) -> None:
                if state == "start":
                    status.update(f"[cyan]{escape(stage)}[/] ...")
                else:
                    mark = "reused" if state == "reused" else "done"
                    console.print(f"  [green]✓[/] {escape(stage)} ({mark})")

            result = run_pipeline(cfg, base, folder, on_stage=on_stage, quiet=True, force=force)
    except (IDDCError, ValueError) as exc:
        fail(exc)
        return
    if fmt == "json":
        typer.echo(json_text({"run": str(result.path), "seconds": round(result.seconds, 2),
                              "reused": result.reused, "metrics": summary(result.metrics)},
                             indent=2))  # fmt: skip
        return
    print_table(result.metrics, Console(quiet=False), fmt)
    typer.echo(f"run folder: {result.path}  ({result.seconds:.1f} s; report: "
               f"{result.path / 'report.html'})", err=fmt == "csv")  # fmt: skip


# ------------------------------------------------------------------------- config
@config_app.command("show")
def config_show(
    config: ConfigArg = None, overrides: SetOpt = None, seed: SeedOpt = None,
    as_json: JsonOpt = False,
) -> None:  # fmt: skip
    """Print the resolved config (every default filled in) as YAML, then each
    controller's hyper-parameters as it is built (as YAML comments: the output is
    still a config). --json: {"config": ..., "controllers": ...}."""
    from ._cli_common import controller_hyperparameters, hyperparameter_lines
    from ._errors import IDDCError

    try:
        cfg, base = load(config, overrides, seed)
        controllers = controller_hyperparameters(cfg, base)
    except IDDCError as exc:
        fail(exc)
        return
    if as_json:
        typer.echo(json_text({"config": cfg.model_dump(mode="json"),
                              "controllers": controllers}, indent=2))  # fmt: skip
        return
    typer.echo(cfg.to_yaml(), nl=False)
    typer.echo("\n".join(hyperparameter_lines(controllers)))


# --------------------------------------------------------------------------- list
@app.command("list")
def list_(as_json: JsonOpt = False) -> None:
    """List the suite plants, the controllers and the excitation signals.

    The MFAC book's plants are listed after the network suite."""
    from . import benchmarks
    from .control._registry import CONTROLLERS
    from .data import signals

    plants = {n: benchmarks.info(n) for n in benchmarks.names(literature=True)}
    if as_json:
        typer.echo(json_text(catalogue_json(plants, CONTROLLERS, signals()), indent=2))
        return
    print_catalogue(plants, CONTROLLERS, signals())


# ---------------------------------------------------------------------------- fit
def _lags_option(text: str) -> tuple[int, int]:
    """``--lags NY,NU`` as two integers >= 1; ValueError naming the text otherwise."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(p.isdigit() and int(p) >= 1 for p in parts):
        raise ValueError(f"--lags must be two integers >= 1 as NY,NU (e.g. 2,2); got {text!r}")
    return int(parts[0]), int(parts[1])


@app.command(short_help="Fit one network per agent to recorded data.")
def fit(
    data: Annotated[Path, typer.Argument(help="Recorded data: an iddc .npz or a CSV log.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for model.npz and fit.json.")],
    csv: Annotated[
        bool, typer.Option("--csv", help="DATA is a CSV log (k, agent, y1.., u1..).")
    ] = False,
    npz: Annotated[bool, typer.Option("--npz", help="DATA is an iddc dataset .npz.")] = False,
    graph: Annotated[
        Path | None,
        typer.Option(help="CSV only: JSON file {n_agents, edges: [[i, j], ...]} (i receives y_j)."),
    ] = None,
    plant: Annotated[
        str | None, typer.Option(help="CSV only: take the graph from this suite plant.")
    ] = None,
    epochs: Annotated[int, typer.Option(min=1)] = 200,
    hidden: Annotated[str, typer.Option(help="Hidden widths, comma separated.")] = "64,64",
    lags: Annotated[
        str,
        typer.Option(help="Agents' order n_y,n_u (past outputs, inputs; NARX); 1,1: first order."),
    ] = "1,1",
    seed: Annotated[int, typer.Option(min=0, max=2**32 - 1)] = 0,
    force: Annotated[
        bool, typer.Option("--force", help="Replace a model.npz and fit.json already in --out.")
    ] = False,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Fit one network per agent to recorded data and save it (never pickled)."""
    from ._errors import IDDCError
    from ._io import jsonable
    from .data import Dataset
    from .graph import Graph
    from .model import fit as fit_model

    try:
        if csv == npz:
            raise ValueError("give exactly one of --csv or --npz")
        _check_out_folder(out, force=force)  # before the fit, not after it
        if npz:
            ds = Dataset.load(data)
        else:
            if (graph is None) == (plant is None):
                raise ValueError("a CSV log needs its graph: give --graph FILE or --plant NAME")
            if plant is not None:
                from . import benchmarks

                g = benchmarks.make(plant).graph
            else:
                assert graph is not None
                try:
                    g = Graph.from_dict(json.loads(graph.read_text()))
                except (OSError, json.JSONDecodeError) as exc:
                    raise ValueError(f"--graph {graph}: cannot read a graph ({exc})") from None
            ds = Dataset.from_csv(data, g)
        widths = tuple(int(w) for w in hidden.split(",") if w.strip())
        order = _lags_option(lags)
        setup_jax_cache()
        model = fit_model(
            ds, hidden=widths, epochs=epochs, seed=seed, lags=order, quiet=quiet or as_json
        )
    except (IDDCError, ValueError, FileNotFoundError) as exc:
        fail(exc)
        return
    val = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in model.validation.items()}
    val = jsonable(val)  # strict JSON: a non-finite number is null, never a NaN token
    try:
        out.mkdir(parents=True, exist_ok=True)
        model.save(out / "model.npz")
        write_json(out / "fit.json", {"validation": val}, sort_keys=False)
    except OSError as exc:
        fail(ValueError(f"--out {out}: cannot write the model there ({exc})"))
        return
    if as_json:
        typer.echo(json_text({"model": str(out / "model.npz"), "validation": val}))
    else:
        typer.echo(model.report())
        typer.echo(f"saved {out / 'model.npz'}")


def _check_out_folder(out: Path, *, force: bool) -> None:
    """``iddc fit --out``: a folder, or a path whose first existing parent is a writable
    folder (it is created); never an iddc run folder (its model is a stage's file),
    and one already holding a fit's files only with ``force``; a ValueError naming
    it otherwise."""
    import os

    from ._errors import ConfigError
    from ._run_parts import check_target

    if out.exists() and not out.is_dir():
        raise ValueError(
            f"--out {out}: is a file; --out names the folder for model.npz and fit.json"
        )
    if out.is_dir():
        try:
            run = check_target(out, force=True) is not None
        except ConfigError:  # a foreign folder holding a run's file names: not a run
            run = False
        if run:
            raise ValueError(f"--out {out}: is an iddc run folder (its model.npz belongs to "
                             "the run); give another folder")  # fmt: skip
        held = [n for n in ("model.npz", "fit.json") if (out / n).exists()]
        if held and not force:
            raise ValueError(f"--out {out}: already holds {' and '.join(held)}; give a new "
                             "folder, or --force to replace them")  # fmt: skip
    parent = out
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"--out {out}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"--out {out}: cannot write in {parent} (permission denied)")


# --------------------------------------------------------------------- show, plot
def _run_folder(path: Path) -> Path:
    """``path`` when it is an iddc run folder (it holds ``iddc-run.json``)."""
    from ._run_parts import MANIFEST, read_manifest

    if not path.is_dir():
        fail(FileNotFoundError(f"{path} is not an iddc run folder (no such folder)"))
    if read_manifest(path) is None:
        fail(FileNotFoundError(f"{path} is not an iddc run folder (no {MANIFEST})"))
    return path


@app.command(short_help="Print the metrics table of a finished run.")
def show(
    run: Annotated[Path, typer.Argument(help="A run folder.")], as_json: JsonOpt = False,
    fmt: FormatOpt = None,
) -> None:  # fmt: skip
    """Print the metrics table of a finished run, its controllers in the order of
    the run's config."""
    from ._errors import ConfigError

    fmt = output_format(fmt, as_json)
    folder = _run_folder(run)
    mfile = folder / "metrics.json"
    if not mfile.is_file():
        fail(FileNotFoundError(f"{folder} has no metrics.json yet (run it to completion)"))
    try:
        metrics = json.loads(mfile.read_text(encoding="utf-8"))
        if not isinstance(metrics, dict) or not all(
            isinstance(m, dict) for m in metrics.values()
        ):
            raise ValueError("not a mapping of controller -> metrics")
        order, skip = config_order(folder)
        metrics = {**{n: metrics[n] for n in order if n in metrics}, **metrics}
        table = summary(metrics)
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        fail(ConfigError(f"{mfile} is not a metrics file iddc wrote ({type(exc).__name__}: "
                         f"{exc}); rerun the run folder with iddc run"))  # fmt: skip
        return
    if fmt == "json":
        typer.echo(json_text(table, indent=2))
        return
    from rich.console import Console

    print_table(metrics, Console(), fmt, skip=skip)


@app.command(short_help="Redraw a run folder's figures and report.")
def plot(
    run: Annotated[Path, typer.Argument(help="A run folder.")],
) -> None:
    """Redraw the figures and the report of a run folder from its saved results.

    A user plant is loaded from the copy stored in the run folder, never from the
    current directory; if the original file has changed since, that is reported.
    """
    from ._errors import ConfigError, IDDCError
    from ._run_parts import read_manifest, stored_plant_file
    from .config import load_config
    from .runs import run_pipeline

    folder = _run_folder(run)
    try:
        cfg, _ = load_config(folder / "config.yaml")
        stages = folder / "stages.json"
        if stages.is_file():  # a damaged record would redo every stage: refuse it
            try:
                rec = json.loads(stages.read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                raise ConfigError(f"{stages} is damaged ({exc}); rerun with iddc run") from None
            if not isinstance(rec, dict):
                raise ConfigError(f"{stages} is damaged (not a mapping); rerun with iddc run")
        manifest = read_manifest(folder)
        if cfg.plant.file is not None and stored_plant_file(folder, manifest) is not None:
            _note_changed_plant(folder, manifest)
        result = run_pipeline(cfg, folder, folder, plant_from_run=True, redraw=True)
    except IDDCError as exc:
        fail(exc)
        return
    typer.echo(
        f"figures redrawn in {result.path / 'figures'}; report: {result.path / 'report.html'}"
    )


def _note_changed_plant(folder: Path, manifest: Any) -> None:
    """Say (on stderr) when a run's original plant file differs from its stored copy."""
    import hashlib

    rec = manifest["plant_file"]
    original = Path(str(rec.get("original", "")))
    if original.is_file():
        now = hashlib.sha256(original.read_bytes()).hexdigest()
        if now != rec.get("sha256"):
            typer.echo(
                f"note: plant file {original} has changed since this run (sha256 "
                f"{rec.get('sha256')} then, {now} now); redrawing with the copy stored in "
                f"{folder / rec['copy']}",
                err=True,
            )


# --------------------------------------------------------------------------- bench
@app.command(short_help="Every controller on every suite plant, several seeds.")
def bench(
    plants: Annotated[str, typer.Option(help="Comma-separated suite plants, or 'all'.")] = "all",
    controllers: Annotated[
        str, typer.Option(help="Comma-separated controller kinds, or 'all'.")
    ] = "all",
    seeds: Annotated[int, typer.Option(min=1, help="Seeds per cell.")] = 3,
    steps: Annotated[int, typer.Option(min=10, help="Closed-loop steps.")] = 200,
    data_steps: Annotated[int, typer.Option(min=100, help="Excitation samples.")] = 3000,
    epochs: Annotated[int, typer.Option(min=1)] = 200,
    tune: Annotated[
        bool, typer.Option("--tune", help="Tune the peers (one-step, MPC, MFAC, PID) first."),
    ] = False,
    agents: Annotated[
        int | None,
        typer.Option("--agents", min=1, help="N of the plants that take it (scalable_ring: 20)."),
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Write the JSON results here.")] = None,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
    fmt: FormatOpt = None,
) -> None:
    """Control-quality benchmark: every controller on every suite plant, several seeds."""
    from rich.console import Console

    from ._cli_display import bench_json, bench_records, emit
    from ._errors import IDDCError
    from .bench import control_quality, format_table

    fmt = output_format(fmt, as_json)
    console = Console(stderr=True, quiet=quiet or fmt == "json")
    try:
        setup_jax_cache()
        result = control_quality(
            plants=None if plants == "all" else plants.split(","),
            controllers=None if controllers == "all" else controllers.split(","),
            seeds=seeds, steps=steps, data_steps=data_steps, epochs=epochs, tune=tune,
            n_agents=agents, log=lambda msg: console.print(msg, markup=False),
        )  # fmt: skip
    except IDDCError as exc:
        fail(exc)
        return
    if out is not None:
        write_json(out, result, sort_keys=False)
    if fmt == "json":
        typer.echo(json_text(bench_json(result), indent=2))
    else:
        records, columns = bench_records(result)
        emit(format_table(result), Console(), fmt, records=records, columns=columns)


# ------------------------------------------------------- sweep, agent, deploy
# Thin commands over iddc.sweep and iddc.deploy (the scale extra: dask, zenoh).
app.command(short_help=_cli_scale.SWEEP)(_cli_scale.sweep)
app.command(hidden=True)(_cli_scale.agent)  # started by iddc deploy, not by hand
app.command(short_help=_cli_scale.DEPLOY)(_cli_scale.deploy)


def main() -> None:
    """Entry point of the ``iddc`` script."""
    from ._runtime import prefer_fast_compilation

    prefer_fast_compilation()  # before JAX starts; the processes iddc starts inherit it
    try:
        app()
    except KeyboardInterrupt:  # pragma: no cover
        sys.exit(130)


if __name__ == "__main__":  # pragma: no cover
    main()
