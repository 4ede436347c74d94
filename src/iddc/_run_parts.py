"""The parts of :func:`iddc.runs.run_pipeline` around its stages: the guard of a run
folder (its manifest ``iddc-run.json``, its lock, the stored copy of a user plant
file), and the background compilation of every closed loop while the model trains.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ._errors import ConfigError, IDDCError
from ._io import atomic_write_text, json_text
from .config import RunConfig, load_plant

__all__ = ["MANIFEST", "check_target", "finished",
           "folder_lock", "manifest_text", "open_run", "precompile", "read_manifest",
           "run_identity", "stored_plant_file", "write_manifest"]  # fmt: skip

MANIFEST = "iddc-run.json"
_FORMAT = "iddc-run"
_FORMAT_VERSION = 1
_LOCK = ".iddc-run.lock"
PLANT_DIR = "plant"  # the stored copy of a user plant file: plant/<its file name>
_OWN_NAMES = frozenset({MANIFEST, "config.yaml", "stages.json", "dataset.npz", "model.npz",
                        "metrics.json", "report.html", "trajectories", "monitor", "figures",
                        "tuning", "deploy", PLANT_DIR})  # fmt: skip


def read_manifest(path: Path) -> dict[str, Any] | None:
    """The manifest of run folder ``path``, or None when it holds none (or a file of
    that name that is not an iddc run manifest)."""
    try:
        data = json.loads((path / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != _FORMAT:
        return None
    return data


def check_target(path: Path, *, force: bool = False) -> dict[str, Any] | None:
    """Refuse a run folder iddc must not write into; return its manifest, if any.

    iddc writes into a folder that does not exist yet, an empty one, or one of its
    own run folders (holding ``iddc-run.json``). An existing file, or a folder
    with other content (a user's ``config.yaml``, a project folder given as
    ``--out .``), is a :class:`~iddc.ConfigError` naming what it holds, unless
    ``force``.
    """
    if path.exists() and not path.is_dir():
        raise ConfigError(f"run folder {path} is an existing file, not a folder")
    if not path.is_dir():
        return None
    manifest = read_manifest(path)
    if manifest is not None:
        version = manifest.get("version")
        if not isinstance(version, int) or version > _FORMAT_VERSION:
            raise ConfigError(
                f"run folder {path}: manifest format version {version!r} is newer than "
                f"this iddc reads ({_FORMAT_VERSION})"
            )
        return manifest
    if _legacy_run_folder(path):
        return {}  # a run folder of an iddc from before manifests: marked on this run
    held = sorted(p.name for p in path.iterdir() if p.name != _LOCK)
    clash = [name for name in held if name in _OWN_NAMES]
    if held and force and clash:
        raise ConfigError(
            f"refusing to write into {path} even with --force: it is not an iddc run "
            f"folder and holds {', '.join(clash)}, which a run would overwrite"
        )
    if held and not force:
        shown = ", ".join(held[:5]) + (f" and {len(held) - 5} more" if len(held) > 5 else "")
        where = str(path) if path.is_absolute() else f"{path} (= {path.resolve()})"
        raise ConfigError(
            f"refusing to write into {where}: it is not an iddc run folder (no {MANIFEST}) "
            f"and is not empty (it holds {shown}); give an empty or new folder, or --force"
        )
    return None


def _legacy_run_folder(path: Path) -> bool:
    """Whether ``path`` is a run folder an earlier iddc wrote (no manifest yet): it
    holds a ``config.yaml`` and a ``stages.json`` whose every entry is a stage
    record (an input hash and its files)."""
    try:
        record = json.loads((path / "stages.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return (
        (path / "config.yaml").is_file() and isinstance(record, dict) and bool(record)
        and all(isinstance(v, dict) and isinstance(v.get("hash"), str)
                and isinstance(v.get("files"), list) for v in record.values())
    )  # fmt: skip


@contextlib.contextmanager
def folder_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive OS lock on run folder ``path`` (non-blocking): a second
    process gets ``ConfigError: run folder X is in use by PID N``."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - no flock on this platform
        yield
        return
    fd = os.open(path / _LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            pid = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "unknown"
            raise ConfigError(f"run folder {path} is in use by PID {pid}") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        try:
            yield
        finally:
            os.ftruncate(fd, 0)
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)


def manifest_text(manifest: dict[str, Any]) -> str:
    """``manifest`` as the text of ``iddc-run.json`` (format name and version filled in)."""
    from . import __version__

    data = {"format": _FORMAT, "version": _FORMAT_VERSION, "iddc": __version__, **manifest}
    return json_text(data, indent=2, sort_keys=True)


def write_manifest(path: Path, manifest: dict[str, Any]) -> None:
    """Write ``manifest`` as ``iddc-run.json``, unless the folder holds exactly that."""
    text = manifest_text(manifest)
    if read_manifest(path) != json.loads(text):
        atomic_write_text(path / MANIFEST, text)


def finished(path: Path, manifest: dict[str, Any] | None) -> bool:
    """Whether run folder ``path`` holds a finished run (its manifest records the
    config it finished with; a folder of an iddc from before manifests, its metrics)."""
    if manifest is None:
        return False
    if manifest == {}:
        return (path / "metrics.json").is_file()
    return isinstance(manifest.get("config_digest"), str)


def run_identity(config: RunConfig) -> dict[str, Any]:
    """What makes a run folder's run the same run: its plant (kind, file, options).
    A rerun may change anything else (steps, controllers, figures) and reuses the
    stages those leave unchanged; another plant is another run."""
    return {"plant": config.plant.model_dump(mode="json")}


def _check_identity(path: Path, manifest: dict[str, Any], config: RunConfig) -> None:
    held = manifest.get("identity")
    if not isinstance(held, dict) or held == run_identity(config):
        return
    ours = _flat(run_identity(config))
    theirs = _flat(held)
    diff = [f"{k}: {theirs.get(k, '(unset)')!r} there, {ours.get(k, '(unset)')!r} here"
            for k in sorted(set(ours) | set(theirs)) if ours.get(k) != theirs.get(k)]  # fmt: skip
    raise ConfigError(
        f"run folder {path} holds a run of another plant ({'; '.join(diff[:4])}); give a "
        "new --out folder, or --force to replace that run"
    )


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def user_plant_path(config: RunConfig, base: Path | None) -> Path | None:
    """The user plant file ``config`` names, resolved against ``base`` (None for a
    suite plant)."""
    if config.plant.file is None:
        return None
    p = Path(config.plant.file)
    return p if p.is_absolute() or base is None else base / p


def stored_plant_file(folder: Path, manifest: dict[str, Any] | None) -> Path | None:
    """The copy of the user plant file stored in run folder ``folder`` (None when the
    run has none)."""
    rec = (manifest or {}).get("plant_file")
    if not isinstance(rec, dict) or not isinstance(rec.get("copy"), str):
        return None
    p = (folder / rec["copy"]).resolve()
    if folder.resolve() not in p.parents or not p.is_file():
        return None
    return p


def plant_copy(source: Path) -> tuple[dict[str, Any], tuple[str, bytes]]:
    """The manifest entry of user plant file ``source`` (its copy's path in the run
    folder, the original's absolute path, its SHA-256) and the copy to store."""
    data = source.read_bytes()
    rel = f"{PLANT_DIR}/{source.name}"
    entry = {"copy": rel, "original": str(source.resolve()),
             "sha256": hashlib.sha256(data).hexdigest()}  # fmt: skip
    return entry, (rel, data)


@contextlib.contextmanager
def open_run(
    config: RunConfig, base: Path | None, path: Path, *, force: bool, plant_from_run: bool
) -> Iterator[dict[str, Any]]:
    """Check the folder, load the plant and build the reference (nothing written yet),
    then lock the folder and mark it as a run folder; yields the plant, reference,
    plant identity, manifest, the plant file copy to store and whether the folder
    holds a finished run (so that the rerun is staged).

    A finished run of another plant (:func:`run_identity`) is an error unless
    ``force``.
    """
    from . import pipeline as cell

    manifest = check_target(path, force=force)
    if manifest and finished(path, manifest) and not force:
        _check_identity(path, manifest, config)
    source = user_plant_path(config, base)
    recorded = (manifest or {}).get("plant_file") if manifest else None
    stored = stored_plant_file(path, manifest)
    if plant_from_run and source is not None:
        if stored is None:
            raise ConfigError(f"run folder {path} holds no copy of its plant file "
                              f"{config.plant.file!r}; rerun it with iddc run")  # fmt: skip
        source = stored
    elif source is not None and isinstance(recorded, dict) and source.is_file() and not force:
        now = hashlib.sha256(source.read_bytes()).hexdigest()
        if now != recorded.get("sha256"):
            raise ConfigError(
                f"plant file {source} has changed since run folder {path} was made "
                f"(sha256 {recorded.get('sha256')} then, {now} now); give a new --out "
                "folder, or --force to recompute this one with the new file"
            )
    spec = config.plant if source is None else config.plant.model_copy(
        update={"file": str(source)})  # fmt: skip
    plant = load_plant(spec, None if source is not None else base)
    ref = cell.build_reference(config, plant)
    _check_controllers(config, plant)
    plant_id: dict[str, Any] = config.plant.model_dump(mode="json")
    if source is not None:  # as pipeline.plant_identity: an edited file is a new plant
        plant_id["file_sha256"] = hashlib.sha256(source.read_bytes()).hexdigest()
    path.mkdir(parents=True, exist_ok=True)
    with folder_lock(path):
        manifest = check_target(path, force=force)  # again, under the lock
        if manifest and finished(path, manifest) and not force:
            _check_identity(path, manifest, config)
        staged = finished(path, manifest)
        new = {**(manifest or {}), "identity": run_identity(config)}
        copy = None
        if source is not None and source != stored:
            new["plant_file"], copy = plant_copy(source)
        if not staged:  # marks the folder as a run folder (unfinished) from now on
            write_manifest(path, {**new, "config_digest": None})
        yield {"plant": plant, "ref": ref, "plant_id": plant_id, "manifest": new,
               "plant_copy": copy, "staged": staged}  # fmt: skip


def _check_controllers(config: RunConfig, plant: Any) -> None:
    """Build every controller once (with an untrained model of the configured
    architecture) before anything is written, so that a bad option fails a rerun
    before it touches the folder; raises the stage's own ConfigError."""
    from . import pipeline as cell
    from .control._registry import CONTROLLERS

    model = None
    if cell.needs_model(config):
        try:
            model = cell.untrained_model(config, plant)
        except IDDCError:
            return  # the fit meets (and reports) this itself
    for spec in config.controllers:
        if CONTROLLERS[spec.kind][1] and model is None:
            continue
        cell.build_controller(config, spec, model=model, plant=plant,
                              options=cell.start_options(config, spec))  # fmt: skip


def precompile(config: RunConfig, plant: Any, ref: np.ndarray) -> list[threading.Thread]:
    """Compile every closed loop (and the Theorem 2 monitor) in two background threads,
    with an untrained model of the configured architecture, while the main thread
    fits the model.

    Programs depend on shapes, not values (a model is a pytree of parameter leaves),
    so the real runs afterwards find them compiled; on two cores this hides most of
    the compilation behind the fit. Failures here are ignored: the real stage meets
    (and reports) them again. A black-box plant is not warmed up (nothing is compiled
    for it, and its step may drive a device or keep state).
    """
    from . import pipeline as cell
    from ._black_box import BlackBoxPlant

    if isinstance(plant, BlackBoxPlant):  # host code (a device, a stateful simulator):
        return []  # never stepped by background threads
    try:
        model = cell.untrained_model(config, plant)
    except IDDCError:
        return []
    from .tuning import CHOICES

    specs = []
    for spec in config.controllers:
        options = cell.start_options(config, spec)
        specs.append((spec, options))
        if cell.is_tuned(config, spec):  # the tuning's other programs (the MPC's estimators)
            for name, values in CHOICES.get(spec.kind, {}).items():
                if name not in spec.options:
                    specs += [(spec, {**options, name: v}) for v in values[1:]]
    # JAX's x64 mode of the caller (``with jax.enable_x64(True):`` is thread-local): the
    # threads compile the programs the caller will run, not their float32 cousins
    import jax

    from ._runtime import x64_enabled

    x64 = x64_enabled()

    def work(group: list[tuple[Any, dict[str, Any]]]) -> None:
        with jax.enable_x64(x64):
            warm(group)

    def warm(group: list[tuple[Any, dict[str, Any]]]) -> None:
        for spec, options in group:
            try:
                ctrl = cell.build_controller(config, spec, model=model, plant=plant,
                                             options=options)  # fmt: skip
                traj = cell.close_loop(config, plant, ctrl, ref)
                if traj.steps == config.steps:
                    cell.evaluate(config, spec, plant, traj)
            except Exception:
                pass

    heavy = [s for s in specs if s[0].kind == "iddottc"]
    # the feed-forward law runs IDDOTTC's program for Û*: compiled last, so that the
    # heavy thread has compiled that program by then (two threads compiling one
    # program both pay for it)
    light = sorted((s for s in specs if s[0].kind != "iddottc"),
                   key=lambda s: s[0].kind == "feedforward")  # fmt: skip
    threads = [threading.Thread(target=work, args=(g,), daemon=True) for g in (heavy, light) if g]
    for thread in threads:
        thread.start()
    return threads
