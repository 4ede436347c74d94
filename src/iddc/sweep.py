"""Sweeps: a grid of independent closed-loop runs through a ``concurrent.futures`` Executor.

A sweep config is a run config (:mod:`iddc.config`) with a ``sweep:`` section, or a
``sweep:`` section alone whose ``base:`` names a run config file. The grid is

    plants × topologies × seeds × controllers × betas

(``betas`` applies to the ``iddottc`` controllers only; every other controller
appears once per plant, topology and seed). Every *cell* is a complete, validated
:class:`~iddc.config.RunConfig` with one controller: excite → fit → control →
metrics (and, for IDDOTTC with ``monitor: true``, the Theorem 2 monitor), with the peers
tuned when the config's ``tune`` says so, exactly as
``iddc run`` computes it (:mod:`iddc.runs`), without figures.

Topologies. A suite plant's graph is part of its equations, so what a topology
can change depends on the plant:

- ``{name: N6, options: {n_agents: 6}}`` merges plant options: for
  ``scalable_ring``, ``n_agents`` changes N and with it the circulant graph
  (offsets 1, 2, N // 2); for a user plant any factory option (e.g. an edge list);
- ``{name: ring5, graph: {kind: ring, n_agents: 5}}`` builds an :class:`iddc.Graph`
  (``ring``, ``ring_with_chords``, ``complete``, ``circulant``, ``random``,
  ``edges``) and passes it as ``graph=`` to a user plant's factory (a plant file
  whose factory builds its agents with :meth:`Plant.from_local` on that graph).
  ``n_agents: 1`` is the single agent (:meth:`iddc.Graph.single`; not with
  ``ring_with_chords``), as ``options: {n_agents: 1}`` is for ``scalable_ring``.
  Suite plants take no ``graph``; such a pairing is an error before anything runs.

A topology with ``plants: [label, ...]`` applies to those plants only (a plant's
label is its suite name or its file's stem); a plant that no topology applies to,
and every plant when there is no ``topologies`` axis, runs on its own graph
(topology ``default``).

Execution. Cells that share plant, topology and seed share one data set and one
fitted model, so the unit of work sent to the executor is such a *group*; it returns
one result per cell. The client writes each cell's result atomically to
``cells/<hash>.json``, the hash covering everything the cell depends on (its run
config, the topology, the user plant file's content, iddc's version), so a
restarted sweep runs only the cells whose file is missing. The executor is a
``ProcessPoolExecutor`` with the ``spawn`` start method (JAX must not be forked)
by default, or ``distributed.Client(address).get_executor()`` on a dask cluster
(``--scheduler tcp://HOST:8786``; iddc only connects, the user brings the
cluster). Workers need iddc installed and any user plant file at the same path;
they need no access to the sweep folder.

Results: ``summary.json`` and ``summary.csv`` (mean ± std over seeds for each
plant, topology, controller and β), box plots of the steady RMSE and the effort
over seeds (``figures/``), and ``report.html``.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import os
import socket
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictInt, ValidationError, model_validator

from . import __version__
from ._errors import ConfigError
from ._io import atomic_write_text, write_json
from .config import ControllerSpec, PlantSpec, RunConfig, Strict

__all__ = ["GraphSpec", "Sweep", "SweepResult", "SweepSpec", "TopologySpec", "load_sweep",
           "make_executor", "run_sweep"]  # fmt: skip

_VERSION = "1"  # bump when a cell's computation changes meaning


class GraphSpec(Strict):
    """A communication graph from one of :class:`iddc.Graph`'s builders."""

    kind: Literal["ring", "ring_with_chords", "complete", "circulant", "random", "edges"]
    n_agents: Annotated[StrictInt, Field(ge=1, le=10_000)]  # 1: the single agent
    offsets: list[StrictInt] | None = None  # circulant
    chords: list[tuple[StrictInt, StrictInt]] | None = None  # ring_with_chords
    edges: list[tuple[StrictInt, StrictInt]] | None = None  # edges: (i, j) = agent i receives y_j
    p: Annotated[float, Field(ge=0, le=1)] = 0.3  # random
    seed: Annotated[StrictInt, Field(ge=0, le=2**32 - 1)] = 0  # random

    @model_validator(mode="after")
    def _buildable(self) -> GraphSpec:
        self.build()  # a GraphError (a ValueError: A3, a builder's minimum N) at load time
        return self

    def build(self) -> Any:
        """The :class:`iddc.Graph` (GraphError for a graph that violates A3)."""
        from .graph import Graph

        n = self.n_agents
        if self.kind == "ring":
            return Graph.ring(n)
        if self.kind == "ring_with_chords":
            return Graph.ring_with_chords(n, self.chords or ())
        if self.kind == "complete":
            return Graph.complete(n)
        if self.kind == "circulant":
            return Graph.circulant(n, self.offsets or [1])
        if self.kind == "random":
            return Graph.random_strongly_connected(n, p=self.p, seed=self.seed)
        return Graph.from_edges(n, self.edges or [])


class TopologySpec(Strict):
    """One value of the topology axis: plant options to merge, or a graph to pass."""

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")]
    options: dict[str, Any] = Field(default_factory=dict)
    graph: GraphSpec | None = None
    plants: list[str] | None = None  # the plant labels it applies to (default: every plant)


class SweepSpec(Strict):
    """The ``sweep:`` section: the grid axes (each defaults to the base run's value)."""

    base: str | None = None
    seeds: (
        list[Annotated[StrictInt, Field(ge=0, le=2**32 - 1)]]
        | Annotated[StrictInt, Field(ge=1, le=10_000)]
    ) = Field(default_factory=lambda: [0])
    betas: list[Annotated[float, Field(gt=0)]] | None = None
    plants: list[PlantSpec] | None = None
    topologies: list[TopologySpec] | None = None
    controllers: list[ControllerSpec] | None = None

    @model_validator(mode="after")
    def _unique(self) -> SweepSpec:
        for axis, names in (
            ("topologies", [t.name for t in self.topologies or []]),
            ("controllers", [c.name for c in self.controllers or []]),
        ):
            dup = sorted({n for n in names if names.count(n) > 1})
            if dup:
                raise ValueError(f"{axis} names must be unique; repeated: {dup}")
        return self

    @property
    def seed_list(self) -> list[int]:
        return list(range(self.seeds)) if isinstance(self.seeds, int) else list(self.seeds)


class _SweepDoc(Strict):
    sweep: SweepSpec


class Cell(BaseModel):
    """One run of the grid; ``config`` is the complete run config of that run."""

    model_config = ConfigDict(frozen=True)
    key: str
    group: str
    plant: str
    topology: str
    controller: str
    kind: str
    beta: float | None
    seed: int
    config: RunConfig
    topology_spec: TopologySpec

    def describe(self) -> dict[str, Any]:
        return {"plant": self.plant, "topology": self.topology, "controller": self.controller,
                "kind": self.kind, "beta": self.beta, "seed": self.seed}  # fmt: skip


class Sweep(BaseModel):
    """A loaded sweep: the base run, the axes, the folder user plant files live in."""

    model_config = ConfigDict(frozen=True, arbitrary_types_allowed=True)
    base: RunConfig
    spec: SweepSpec
    root: Path | None = None
    source_text: str = ""

    def cells(self) -> list[Cell]:
        """Expand the grid; every cell's config is validated here, before anything runs."""
        from ._io import digest
        from .pipeline import plant_identity

        plants = self.spec.plants or [self.base.plant]
        topologies = self.spec.topologies or [TopologySpec(name="default")]
        controllers = self.spec.controllers or list(self.base.controllers)
        labels = _plant_labels(plants)
        for t in topologies:
            unknown = sorted(set(t.plants or ()) - set(labels))
            if unknown:
                raise ConfigError(f"topology {t.name!r} names unknown plants {unknown}; the "
                                  f"plants are {labels}")  # fmt: skip
        out: list[Cell] = []
        for plant, plabel in zip(plants, labels, strict=True):
            mine = [t for t in topologies if t.plants is None or plabel in t.plants]
            for topo in mine or [TopologySpec(name="default")]:
                _check_topology(plant, topo, plabel)
                options = {**plant.options, **topo.options}
                pspec = plant.model_copy(update={"options": options})
                for seed in self.spec.seed_list:
                    base = self.base.model_dump(mode="json")
                    base.update(seed=seed, plant=pspec.model_dump(mode="json"))
                    group = digest("sweep-group", _VERSION, _identity(base, self.root),
                                    topo.model_dump(mode="json"))  # fmt: skip
                    for ctrl in controllers:
                        betas = self.spec.betas if ctrl.kind == "iddottc" and self.spec.betas \
                            else [None]  # fmt: skip
                        for beta in betas:
                            c = ctrl.model_dump(mode="json", exclude_none=True)
                            if beta is not None:
                                c["beta"] = beta
                            cfg = _validate({**base, "controllers": [c]})
                            b = beta if beta is not None else c.get("beta")
                            what = cfg.model_dump(mode="json", exclude={"name", "figures"})
                            key = digest("sweep-cell", _VERSION, __version__, what,
                                          plant_identity(cfg, self.root),
                                          topo.model_dump(mode="json"))  # fmt: skip
                            out.append(Cell(
                                key=key, group=group, plant=plabel, topology=topo.name,
                                controller=ctrl.name, kind=ctrl.kind,
                                beta=None if b is None else float(b), seed=seed, config=cfg,
                                topology_spec=topo,
                            ))  # fmt: skip
        return out


def _plant_labels(plants: Sequence[PlantSpec]) -> list[str]:
    raw = [p.name or Path(p.file or "plant").stem for p in plants]
    return [f"{r}#{raw[:i].count(r) + 1}" if raw.count(r) > 1 else r for i, r in enumerate(raw)]


def _identity(run: dict[str, Any], root: Path | None) -> Any:
    """What a cell's data and model depend on (not its controllers)."""
    from .pipeline import plant_identity

    cfg = _validate({**run, "controllers": [{"kind": "pid"}]})
    keep = ("seed", "steps", "reference", "data", "model")
    return [plant_identity(cfg, root), {k: run[k] for k in keep}]


def _validate(data: dict[str, Any]) -> RunConfig:
    from .config import parse_config

    return parse_config(data, source="sweep cell")


def _check_topology(plant: PlantSpec, topo: TopologySpec, label: str) -> None:
    if plant.name is None:
        if topo.graph is not None and "graph" in plant.options:
            raise ConfigError(f"topology {topo.name!r}: plant {label!r} already sets 'graph'")
        return
    from . import benchmarks

    try:
        info = benchmarks.info(plant.name)
    except ValueError as exc:
        raise ConfigError(f"sweep.plants: {exc}") from None
    if topo.graph is not None:
        raise ConfigError(
            f"topology {topo.name!r} passes a graph, but suite plant {label!r} has its graph in "
            f"its equations; vary it with options (e.g. scalable_ring's n_agents) or use a plant "
            f"file whose factory takes graph="
        )
    bad = [k for k in topo.options if k not in info.options]
    if bad:
        raise ConfigError(
            f"topology {topo.name!r}: suite plant {label!r} has no option {bad[0]!r}; valid: "
            f"{', '.join(info.options)}"
        )


# ----------------------------------------------------------------------- loading
def load_sweep(path: str | os.PathLike[str], *, overrides: Sequence[str] = ()) -> Sweep:
    """Read and validate a sweep config (see the module docstring); ConfigError if bad."""
    from .config import format_errors, load_config, load_sectioned, parse_config

    data, sec, root, base, text = load_sectioned(path, "sweep", overrides)
    if not isinstance(sec, dict):
        raise ConfigError(f"{path}: 'sweep' must be a mapping of axes")
    try:
        spec = _SweepDoc.model_validate({"sweep": sec}).sweep
    except ValidationError as exc:
        raise ConfigError(format_errors(exc, str(path), root)) from None
    if spec.base is not None:
        if data:
            raise ConfigError(
                f"{path}: with sweep.base the run config comes from {spec.base}; move the keys "
                f"{sorted(data)} there"
            )
        bpath = Path(spec.base) if Path(spec.base).is_absolute() else base / spec.base
        run, run_base = load_config(bpath)
        base = run_base or base
    else:
        run = parse_config(data, source=str(path), yaml_root=root)
    sweep = Sweep(base=run, spec=spec, root=base, source_text=text)
    sweep.cells()  # validate every cell now
    return sweep


# --------------------------------------------------------------------- execution
@contextlib.contextmanager
def make_executor(
    *, workers: int | None = None, scheduler: str | None = None
) -> Iterator[cf.Executor]:
    """The sweep's executor: local ``spawn`` processes, or a dask cluster at ``scheduler``."""
    if scheduler is not None:
        try:
            from distributed import Client
        except ImportError as exc:  # pragma: no cover - the scale extra is missing
            raise ConfigError(
                "--scheduler needs dask.distributed: pip install 'iddc[scale]'"
            ) from exc
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise ConfigError(f"cannot reach the dask scheduler at {scheduler}: {exc}") from None
        try:
            yield client.get_executor(pure=False)
        finally:
            client.close()
        return
    import multiprocessing

    n = workers or max(1, os.cpu_count() or 1)
    with cf.ProcessPoolExecutor(
        max_workers=n, mp_context=multiprocessing.get_context("spawn")
    ) as ex:
        yield ex


_WORKER_READY = False


def _worker_setup() -> None:
    global _WORKER_READY
    if _WORKER_READY:
        return
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from ._runtime import prefer_fast_compilation, use_compilation_cache

    prefer_fast_compilation()
    use_compilation_cache()
    _WORKER_READY = True


def run_group(job: dict[str, Any]) -> list[dict[str, Any]]:
    """Run the cells of one group (same plant, topology and seed) in this process.

    ``job = {"root": str | None, "topology": TopologySpec dict, "cells": [{"key",
    "config"}]}``; returns one ``{"key", "metrics", "seconds", "host", "pid"}`` per
    cell. The data set and the model are made once for the group. This is the
    function the executor runs; it is importable (``iddc.sweep.run_group``) so that
    dask and process pools can pickle it by reference.
    """
    _worker_setup()
    from . import pipeline as cell_pipeline
    from ._io import jsonable

    root = Path(job["root"]) if job.get("root") else None
    topo = TopologySpec.model_validate(job["topology"])
    configs = [RunConfig.model_validate(c["config"]) for c in job["cells"]]
    first = configs[0]
    t0 = time.perf_counter()
    plant = _load_plant(first, topo, root)
    ref = cell_pipeline.build_reference(first, plant)
    dataset = model = None
    if any(cell_pipeline.needs_model(c) for c in configs):
        dataset = cell_pipeline.record_data(first, plant)
        model = cell_pipeline.fit_model(first, dataset)
    shared = time.perf_counter() - t0
    out = []
    for cell, cfg in zip(job["cells"], configs, strict=True):
        t1 = time.perf_counter()
        res = cell_pipeline.run_cell(cfg, plant=plant, reference=ref, dataset=dataset,
                                     model=model)  # fmt: skip
        out.append({
            "key": cell["key"], "metrics": jsonable(res.metrics[cfg.controllers[0].name]),
            "seconds": time.perf_counter() - t1 + shared / len(configs),
            "host": socket.gethostname(), "pid": os.getpid(),
        })  # fmt: skip
    return out


def _load_plant(config: RunConfig, topo: TopologySpec, root: Path | None) -> Any:
    from .config import load_plant

    spec = config.plant
    if topo.graph is not None:
        spec = spec.model_copy(update={"options": {**spec.options, "graph": topo.graph.build()}})
    plant = load_plant(spec, root)
    if topo.graph is not None and plant.graph != spec.options["graph"]:
        raise ConfigError(
            f"topology {topo.name!r}: {spec.factory}() ignored the graph it was given "
            f"(returned {plant.graph!r})"
        )
    return plant


class SweepResult(BaseModel):
    """What :func:`run_sweep` produced."""

    model_config = ConfigDict(arbitrary_types_allowed=True)
    path: Path
    cells: int
    ran: int
    reused: int
    failed: list[str]
    rows: list[dict[str, Any]]
    seconds: float


def run_sweep(
    sweep: Sweep,
    out: str | os.PathLike[str],
    *,
    executor: cf.Executor | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    figures: Sequence[str] = ("png",),
    on_cell: Callable[[Cell, str], None] | None = None,
) -> SweepResult:
    """Run (or resume) ``sweep`` in folder ``out``; see the module docstring.

    ``executor`` is any ``concurrent.futures.Executor``; without it one is made by
    :func:`make_executor` from ``workers`` / ``scheduler`` (only when some cell is
    missing). ``on_cell(cell, status)`` reports ``"reused"``, ``"done"`` or
    ``"failed"``. A failing group is reported (``failed``), not cached, and rerun on
    the next call.
    """
    t_start = time.perf_counter()
    folder = Path(out)
    (folder / "cells").mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "sweep.yaml", sweep.source_text)
    notify = on_cell or (lambda c, s: None)
    cells = sweep.cells()
    results: dict[str, dict[str, Any]] = {}
    pending: dict[str, list[Cell]] = {}
    for cell in cells:
        res = _read_cell(folder, cell.key)
        if res is not None:
            results[cell.key] = res
            notify(cell, "reused")
        else:
            pending.setdefault(cell.group, []).append(cell)
    reused = len(results)
    failed: list[str] = []
    if pending:
        jobs = {
            g: {"root": None if sweep.root is None else str(sweep.root),
                "topology": cs[0].topology_spec.model_dump(mode="json"),
                "cells": [{"key": c.key, "config": c.config.model_dump(mode="json")} for c in cs]}
            for g, cs in pending.items()
        }  # fmt: skip
        n = min(workers or os.cpu_count() or 1, len(jobs))  # no idle local workers
        ctx = contextlib.nullcontext(executor) if executor is not None else make_executor(
            workers=n, scheduler=scheduler)  # fmt: skip
        with ctx as ex:
            futures = {ex.submit(run_group, job): g for g, job in jobs.items()}
            for fut in cf.as_completed(futures):
                group = futures[fut]
                try:
                    rows = fut.result()
                except Exception as exc:  # a cell's plant or controller failed: report it
                    msg = f"{type(exc).__name__}: {exc}"
                    for c in pending[group]:
                        failed.append(f"{c.plant}/{c.topology}/{c.controller}"
                                      f"/beta={c.beta}/seed={c.seed}: {msg}")  # fmt: skip
                        notify(c, "failed")
                    continue
                by_key = {c.key: c for c in pending[group]}
                for row in rows:
                    cell = by_key[row["key"]]
                    row = {**row, "cell": cell.describe(),
                           "config": cell.config.model_dump(mode="json")}  # fmt: skip
                    write_json(folder / "cells" / f"{cell.key}.json", row, indent=1)
                    results[cell.key] = row
                    notify(cell, "done")
    from ._sweep_report import aggregate, write_outputs

    rows = aggregate(cells, results)
    write_outputs(folder, sweep, cells, results, rows, figures, failed,
                  seconds=time.perf_counter() - t_start)  # fmt: skip
    return SweepResult(path=folder, cells=len(cells), ran=len(results) - reused, reused=reused,
                       failed=failed, rows=rows,
                       seconds=time.perf_counter() - t_start)  # fmt: skip


def _read_cell(folder: Path, key: str) -> dict[str, Any] | None:
    path = folder / "cells" / f"{key}.json"
    try:
        row = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return row if isinstance(row, dict) and row.get("key") == key and "metrics" in row else None
