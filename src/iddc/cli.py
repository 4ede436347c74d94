"""The ``iddc`` command line: a thin Typer layer over :mod:`iddc.runs` and friends.

No logic of its own: every verb parses its arguments, calls the library and prints.
Errors iddc raises on purpose are printed as one line (exit code 2), never as a
traceback.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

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
)
config_app = typer.Typer(help="Inspect configurations.", no_args_is_help=True)
app.add_typer(config_app, name="config")

ConfigArg = Annotated[
    Path | None, typer.Argument(help="YAML config; omit for the built-in default run.")
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a config key, e.g. --set steps=300 (repeatable)."),
]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Override the config's seed.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="Print only the result.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")]


def _setup_jax_cache() -> None:
    """Persistent compilation cache (first run compiles, later runs load)."""
    from ._runtime import use_compilation_cache

    use_compilation_cache()


def _fail(exc: Exception) -> None:
    from rich.console import Console

    Console(stderr=True).print(f"[bold red]error:[/] {exc}", markup=True, highlight=False)
    raise typer.Exit(2)


def _load(config: Path | None, overrides: list[str] | None, seed: int | None) -> tuple:
    from .config import load_config

    sets = list(overrides or [])
    if seed is not None:
        sets.append(f"seed={seed}")
    return load_config(config, overrides=sets)


# --------------------------------------------------------------------------- run
@app.command()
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
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Run the whole job: excite -> fit -> control -> metrics -> figures -> report.

    With no CONFIG it runs the built-in default: ring4_siso, the paper's controller
    beside every baseline. The run folder is runs/<name>-<timestamp>/ unless --out
    names one.
    """
    from rich.console import Console

    from ._errors import IDDCError
    from .runs import new_run_dir, run_pipeline

    console = Console(stderr=True, quiet=quiet or as_json)
    try:
        cfg, base = _load(config, overrides, seed)
        folder = out if out is not None else new_run_dir(root, cfg.name)
        _setup_jax_cache()
        console.print(f"[bold]iddc run[/] {cfg.name} -> {folder}")
        with console.status("starting") as status:

            def on_stage(stage: str, state: str) -> None:
                if state == "start":
                    status.update(f"[cyan]{stage}[/] ...")
                else:
                    mark = "reused" if state == "reused" else "done"
                    console.print(f"  [green]✓[/] {stage} ({mark})")

            result = run_pipeline(cfg, base, folder, on_stage=on_stage, quiet=True)
    except (IDDCError, ValueError) as exc:
        _fail(exc)
        return
    if as_json:
        typer.echo(json.dumps({"run": str(result.path), "seconds": round(result.seconds, 2),
                               "reused": result.reused, "metrics": _summary(result.metrics)},
                              indent=2))  # fmt: skip
        return
    _print_table(result.metrics, Console(quiet=False))
    Console().print(
        f"run folder: {result.path}  ({result.seconds:.1f} s; report: "
        f"{result.path / 'report.html'})"
    )


def _summary(metrics: dict[str, dict[str, Any]]) -> dict[str, Any]:
    return {
        name: {
            **{k: m["overall"][k] for k in ("steady_rmse", "rmse", "convergence_step", "effort")},
            "status": m.get("status"),
            "theorem2_fraction": m.get("theorem2_fraction"),
        }
        for name, m in metrics.items()
    }


def _print_table(metrics: dict[str, dict[str, Any]], console: Any) -> None:
    from rich.table import Table

    from .report import format_number

    table = Table(title="closed-loop tracking (steady: k ≥ skip)")
    for col in ("controller", "steady RMSE", "RMSE", "max |e|", "conv. step", "Σ‖u‖²",
                "saturated", "Thm 2", "status"):  # fmt: skip
        table.add_column(col, justify="left" if col == "controller" else "right")
    for name, m in metrics.items():
        o = m["overall"]
        t2 = m.get("theorem2_fraction")
        table.add_row(
            name, format_number(o["steady_rmse"]), format_number(o["rmse"]),
            format_number(o["max_abs_error"]),
            "—" if o["convergence_step"] is None else str(o["convergence_step"]),
            format_number(o["effort"]), format_number(m.get("saturation_fraction"), "pct"),
            "—" if t2 is None else format_number(t2, "pct"), m.get("status", ""),
        )  # fmt: skip
    console.print(table)


# ------------------------------------------------------------------------- config
@config_app.command("show")
def config_show(config: ConfigArg = None, overrides: SetOpt = None, seed: SeedOpt = None) -> None:
    """Print the resolved config (every default filled in) as YAML."""
    from ._errors import IDDCError

    try:
        cfg, _ = _load(config, overrides, seed)
    except IDDCError as exc:
        _fail(exc)
        return
    typer.echo(cfg.to_yaml(), nl=False)


# --------------------------------------------------------------------------- list
@app.command("list")
def list_(as_json: JsonOpt = False) -> None:
    """List the suite plants, the controllers and the excitation signals."""
    from . import benchmarks
    from .control._registry import CONTROLLERS
    from .data import signals

    plants = {n: benchmarks.info(n) for n in benchmarks.names()}
    if as_json:
        typer.echo(json.dumps({
            "plants": {n: {"description": i.description, "n_agents": i.n_agents, "n": i.n,
                           "m": i.m} for n, i in plants.items()},
            "controllers": {k: v[0] for k, v in CONTROLLERS.items()},
            "signals": signals(),
        }, indent=2))  # fmt: skip
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    t = Table(title="plants (iddc.benchmarks)")
    for col in ("name", "N", "n", "m", "description"):
        t.add_column(col)
    for n, i in plants.items():
        t.add_row(n, str(i.n_agents), str(i.n), str(i.m), i.description)
    console.print(t)
    t = Table(title="controllers")
    t.add_column("kind")
    t.add_column("what")
    t.add_column("needs a model")
    for k, (desc, needs) in CONTROLLERS.items():
        t.add_row(k, desc, "yes" if needs else "no")
    console.print(t)
    console.print("signals: " + ", ".join(signals()))


# ---------------------------------------------------------------------------- fit
@app.command()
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
    seed: Annotated[int, typer.Option()] = 0,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Fit one network per agent to recorded data and save it (never pickled)."""
    from ._errors import IDDCError
    from ._io import atomic_write_text
    from .data import Dataset
    from .graph import Graph
    from .model import fit as fit_model

    try:
        if csv == npz:
            raise ValueError("give exactly one of --csv or --npz")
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
        _setup_jax_cache()
        model = fit_model(ds, hidden=widths, epochs=epochs, seed=seed, quiet=quiet or as_json)
    except (IDDCError, ValueError, FileNotFoundError) as exc:
        _fail(exc)
        return
    out.mkdir(parents=True, exist_ok=True)
    model.save(out / "model.npz")
    val = {k: (v.tolist() if hasattr(v, "tolist") else v) for k, v in model.validation.items()}
    atomic_write_text(out / "fit.json", json.dumps({"validation": val}, indent=2, default=str))
    if as_json:
        typer.echo(json.dumps({"model": str(out / "model.npz"), "validation": val}, default=str))
    else:
        typer.echo(model.report())
        typer.echo(f"saved {out / 'model.npz'}")


# --------------------------------------------------------------------- show, plot
def _run_folder(path: Path) -> Path:
    if not (path / "config.yaml").is_file():
        _fail(FileNotFoundError(f"{path} is not an iddc run folder (no config.yaml)"))
    return path


@app.command()
def show(
    run: Annotated[Path, typer.Argument(help="A run folder.")], as_json: JsonOpt = False
) -> None:
    """Print the metrics table of a finished run."""
    folder = _run_folder(run)
    mfile = folder / "metrics.json"
    if not mfile.is_file():
        _fail(FileNotFoundError(f"{folder} has no metrics.json yet (run it to completion)"))
    metrics = json.loads(mfile.read_text())
    if as_json:
        typer.echo(json.dumps(_summary(metrics), indent=2))
        return
    from rich.console import Console

    _print_table(metrics, Console())


@app.command()
def plot(run: Annotated[Path, typer.Argument(help="A run folder.")]) -> None:
    """Redraw the figures and the report of a run folder from its saved results."""
    from ._errors import IDDCError
    from .config import load_config
    from .runs import run_pipeline

    folder = _run_folder(run)
    try:
        cfg, _ = load_config(folder / "config.yaml")
        stages = folder / "stages.json"
        if stages.is_file():  # forget the figure stages only, then resume
            rec = json.loads(stages.read_text())
            for key in ("figures", "report"):
                rec.pop(key, None)
            from ._io import atomic_write_text

            atomic_write_text(stages, json.dumps(rec, indent=2, sort_keys=True))
        base = _user_plant_base(cfg, folder)
        result = run_pipeline(cfg, base, folder)
    except IDDCError as exc:
        _fail(exc)
        return
    typer.echo(
        f"figures redrawn in {result.path / 'figures'}; report: {result.path / 'report.html'}"
    )


def _user_plant_base(cfg: Any, folder: Path) -> Path | None:
    """User plant files are resolved against the working directory on a redraw."""
    return Path.cwd() if cfg.plant.file is not None else folder


# --------------------------------------------------------------------------- bench
@app.command()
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
    out: Annotated[Path | None, typer.Option("--out", help="Write the JSON results here.")] = None,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Control-quality benchmark: every controller on every suite plant, several seeds."""
    from rich.console import Console

    from ._errors import IDDCError
    from .bench import control_quality, format_table

    console = Console(stderr=True, quiet=quiet or as_json)
    try:
        _setup_jax_cache()
        result = control_quality(
            plants=None if plants == "all" else plants.split(","),
            controllers=None if controllers == "all" else controllers.split(","),
            seeds=seeds, steps=steps, data_steps=data_steps, epochs=epochs, tune=tune,
            log=lambda msg: console.print(msg),
        )  # fmt: skip
    except IDDCError as exc:
        _fail(exc)
        return
    if out is not None:
        from ._io import atomic_write_text

        atomic_write_text(out, json.dumps(result, indent=2))
    if as_json:
        typer.echo(json.dumps(result, indent=2))
    else:
        Console().print(format_table(result))


# ------------------------------------------------------- sweep, agent, deploy
# Thin commands over iddc.sweep and iddc.deploy (the scale extra: dask, zenoh).
@app.command()
def sweep(
    config: Annotated[Path, typer.Argument(help="Run config with a sweep: section.")],
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Sweep folder (default runs/sweep-<name>); rerun to resume."),
    ] = None,
    workers: Annotated[
        int | None, typer.Option(min=1, help="Local worker processes (default: CPU count).")
    ] = None,
    scheduler: Annotated[
        str | None,
        typer.Option(help="A dask.distributed scheduler, e.g. tcp://HOST:8786 (iddc connects)."),
    ] = None,
    overrides: SetOpt = None,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Run a grid of closed loops (seeds x beta x topologies x controllers x plants).

    Each cell is a full run (excite -> fit -> control -> metrics) on a worker; finished
    cells are reused when the sweep is run again into the same folder.
    """
    from rich.console import Console

    from ._errors import IDDCError
    from ._sweep_report import format_table
    from .sweep import load_sweep, run_sweep

    console = Console(stderr=True, quiet=quiet or as_json)
    try:
        sw = load_sweep(config, overrides=list(overrides or []))
        folder = out if out is not None else Path("runs") / f"sweep-{sw.base.name}"
        _setup_jax_cache()
        where = scheduler or f"{workers or os.cpu_count()} local processes"
        console.print(f"[bold]iddc sweep[/] {len(sw.cells())} cells on {where} -> {folder}")
        result = run_sweep(sw, folder, workers=workers, scheduler=scheduler,
                           on_cell=lambda c, st: console.print(f"  {st}: {c.describe()}"))
    except (IDDCError, ValueError) as exc:
        _fail(exc)
        return
    if as_json:
        typer.echo(json.dumps(result.model_dump(mode="json"), indent=2))
    else:
        from rich.console import Console as _Console

        _Console().print(format_table(result.rows))
        typer.echo(f"sweep folder: {result.path} ({result.ran} cells run, {result.reused} reused, "
                   f"{result.seconds:.1f} s; report: {result.path / 'report.html'})")
    if result.failed:
        raise typer.Exit(1)


@app.command()
def agent(
    config: Annotated[Path, typer.Argument(help="The deployment's config (deploy/config.yaml).")],
    agent_id: Annotated[int, typer.Option("--id", min=0, help="This agent's index i.")],
    out: Annotated[Path, typer.Option("--out", help="The run folder iddc deploy made.")],
    rejoin: Annotated[
        bool, typer.Option("--rejoin", help="Join a deployment in progress (after a restart).")
    ] = False,
    overrides: SetOpt = None,
) -> None:
    """Run one agent's controller (and its simulated plant) as this process."""
    from ._errors import IDDCError
    from .deploy.agent import run_agent

    try:
        _setup_jax_cache()
        code = run_agent(config, agent_id, out, overrides=list(overrides or []), rejoin=rejoin)
    except (IDDCError, ValueError) as exc:
        _fail(exc)
        return
    raise typer.Exit(code)


@app.command()
def deploy(
    config: Annotated[Path, typer.Argument(help="Run config (with an optional deploy: section).")],
    out: Annotated[Path | None, typer.Option("--out", help="Run folder.")] = None,
    root: Annotated[Path, typer.Option(help="Where new run folders go.")] = Path("runs"),
    overrides: SetOpt = None,
    drop: Annotated[
        float | None, typer.Option(help="Fault injection: drop this fraction of messages.")
    ] = None,
    kill: Annotated[
        list[str] | None, typer.Option(help="Fault injection: kill agent i at step k, 'i@k'.")
    ] = None,
    rate: Annotated[float | None, typer.Option(help="Sampling rate in Hz.")] = None,
    quiet: QuietOpt = False,
    as_json: JsonOpt = False,
) -> None:
    """Deploy the paper's controller as one process per agent over eclipse-zenoh (loopback).

    Fits the model, starts a zenoh router and N `iddc agent` processes, runs them in
    lockstep and collects their trajectories into a run folder beside the
    single-process run of the same controller.
    """
    from rich.console import Console

    from ._errors import IDDCError
    from .deploy import deploy as run_deploy

    console = Console(stderr=True, quiet=quiet or as_json)
    sets = list(overrides or [])
    sets += [f"deploy.drop={drop}"] if drop is not None else []
    sets += [f"deploy.kill={json.dumps(list(kill))}"] if kill else []
    sets += [f"deploy.rate={rate}"] if rate is not None else []
    try:
        _setup_jax_cache()
        result = run_deploy(config, out=out, root=root, overrides=sets,
                            log=lambda m: console.print(f"  {m}"))
    except (IDDCError, ValueError) as exc:
        _fail(exc)
        return
    s = result.summary
    if as_json:
        typer.echo(json.dumps({"run": str(result.path), **s}, indent=2))
        return
    t = s["timing"]
    typer.echo(f"deployed {s['agents']} agents: {s['status']} ({s['message']})")
    typer.echo(f"max |Y_deployed - Y_single| = {s['max_abs_deviation_y']:.3g}; message latency "
               f"median {t['message_latency']['median_ms']} ms, p99 "
               f"{t['message_latency']['p99_ms']} ms")
    typer.echo(f"run folder: {result.path} (report: {result.path / 'report.html'})")


def main() -> None:
    """Entry point of the ``iddc`` script."""
    try:
        app()
    except KeyboardInterrupt:  # pragma: no cover
        sys.exit(130)


if __name__ == "__main__":  # pragma: no cover
    main()
