"""What every ``iddc`` command shares: the option types, the one-line error exit, the
config loader, the controllers' resolved hyper-parameters and the compilation cache
set-up."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import typer

ConfigArg = Annotated[
    Path | None, typer.Argument(help="YAML config; omit for the built-in default run.")
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a config key, e.g. --set steps=300 (repeatable)."),
]
SeedOpt = Annotated[
    int | None,
    typer.Option("--seed", min=0, max=2**32 - 1, help="Override the config's seed."),
]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="Print only the result.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print machine-readable JSON.")]
FormatOpt = Annotated[
    Literal["table", "markdown", "csv", "json"] | None,
    typer.Option(
        "--format",
        help="How the result is printed: table (a rich table on a terminal, an "
        "untruncated plain-text table elsewhere), markdown, csv or json.",
    ),
]


def output_format(fmt: str | None, as_json: bool) -> str:
    """The format a command prints in: ``--format``, or json for ``--json`` (its
    alias); table when neither is given. ``--json`` with another ``--format`` is an
    error naming both."""
    if as_json and fmt not in (None, "json"):
        fail(ValueError(f"--json is --format json; it cannot be combined with --format {fmt}"))
    return "json" if as_json else fmt or "table"


def print_version(value: bool) -> None:
    """``iddc --version``: print ``iddc <version>`` and exit."""
    if value:
        from . import __version__

        typer.echo(f"iddc {__version__}")
        raise typer.Exit()


def app_options(
    version: Annotated[
        bool,
        typer.Option("--version", callback=print_version, is_eager=True,
                     help="Print iddc's version and exit."),
    ] = False,
) -> None:  # fmt: skip
    """The options of ``iddc`` itself, before a command (the app's help describes it)."""


def setup_jax_cache() -> None:
    """Persistent compilation cache (first run compiles, later runs load)."""
    from ._runtime import use_compilation_cache

    use_compilation_cache()


def fail(exc: Exception) -> None:
    """Print ``exc`` as one red line on stderr and exit with code 2 (no traceback).

    The message is printed as plain text, never read as Rich markup: a value in
    brackets (``[nan]``, a file named ``[/x].yaml``) shows as it is.
    """
    from rich.console import Console
    from rich.text import Text

    # soft_wrap: no line breaks inserted at the console's width (a path stays whole
    # in a log; a terminal wraps the line itself)
    Console(stderr=True).print(Text.assemble(("error:", "bold red"), " ", str(exc)),
                               highlight=False, soft_wrap=True)  # fmt: skip
    raise typer.Exit(2)


def config_order(folder: Path) -> tuple[list[str], int | None]:
    """The controllers' names in the order of a run folder's config.yaml, and its
    ``metrics.skip`` (metrics.json is written with sorted keys); no names and None
    when the config cannot be read."""
    from ._errors import IDDCError
    from .config import load_config

    try:
        cfg, _ = load_config(folder / "config.yaml")
    except (IDDCError, OSError, ValueError):
        return [], None
    return [spec.name for spec in cfg.controllers], cfg.metrics.skip


def load(config: Path | None, overrides: list[str] | None, seed: int | None) -> tuple[Any, Any]:
    """The resolved run config and its base folder; ``seed`` overrides the config's."""
    from .config import load_config

    sets = list(overrides or [])
    if seed is not None:
        sets.append(f"seed={seed}")
    return load_config(config, overrides=sets)


def controller_hyperparameters(config: Any, base: Path | None) -> dict[str, dict[str, Any]]:
    """Per controller of ``config``: its kind, the options a tuning searches before
    the run (``tuned``; the values shown for them are the search's first trial), and
    ``hyperparameters``: what the controller is built with, as
    :func:`iddc.simulation.hyperparameters` lists them plus its per-output and
    per-agent vectors (IDDOTTC's c, the MPC's weights). Built as ``iddc run`` builds
    them (:func:`iddc.pipeline.controller_options`), on an untrained model of the
    configured architecture; a bad option is the run's own ConfigError."""
    import dataclasses

    import numpy as np

    from . import pipeline as cell
    from .config import load_plant
    from .simulation import hyperparameters
    from .tuning import CHOICES, SPACES

    plant = load_plant(config.plant, base)
    model = cell.untrained_model(config, plant) if cell.needs_model(config) else None
    out: dict[str, dict[str, Any]] = {}
    for spec in config.controllers:
        tuned: list[str] = []
        if cell.is_tuned(config, spec):
            space = [*SPACES.get(spec.kind, {}), *CHOICES.get(spec.kind, {})]
            tuned = [k for k in space if k not in spec.options]
        ctrl = cell.build_controller(config, spec, model=model, plant=plant,
                                     options=cell.start_options(config, spec))  # fmt: skip
        values = hyperparameters(ctrl)
        values.pop("label", None)  # the controller's name
        for f in dataclasses.fields(ctrl):
            v = getattr(ctrl, f.name, None)
            if (not f.name.startswith("_") and f.name not in values and hasattr(v, "dtype")
                    and np.ndim(v) == 1 and np.asarray(v).dtype.kind == "f"):  # fmt: skip
                values[f.name] = [float(str(x)) for x in np.asarray(v)]
        out[spec.name] = {"kind": spec.kind, "tuned": tuned, "hyperparameters": values}
    return out


def hyperparameter_lines(controllers: dict[str, dict[str, Any]]) -> list[str]:
    """:func:`controller_hyperparameters` as YAML comments (the config printed above
    them stays a config iddc reads)."""

    def text(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, list):
            return "[" + ", ".join(text(x) for x in v) + "]"
        return str(v)

    lines = ["# the controllers as built (tuned: searched on the tuning seed before the run,",
             "# starting from the value shown)"]  # fmt: skip
    for name, c in controllers.items():
        lines.append(f"#   {name} ({c['kind']})")
        for key, value in c["hyperparameters"].items():
            mark = "  (tuned)" if key in c["tuned"] else ""
            lines.append(f"#     {key}: {text(value)}{mark}")
    return lines
