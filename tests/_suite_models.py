"""Default-fit models of the suite plants, fitted once per test run.

``tests/test_closed_loop.py`` and ``tests/test_beyond_paper.py`` both control the suite
plants ``ring4_siso`` and ``coupled_mimo`` with models of the same recipe,
``iddc.fit(iddc.excite(plant, 3000, seed=seed), seed=seed, quiet=True)``, the default fit
(float32 parameters, (64, 64) tanh networks, 200 epochs at most). Such a fit is the most
expensive computation of either module, so :func:`suite_models` fits each
``(plant, seed)`` once per run and keeps it as an iddc model file in the run's temporary
folder, shared by both pytest-xdist workers (a file lock: the second asker waits for the
first one's fit, then loads it). A model file holds the parameters, the normalisation,
the validation metrics and the fit information exactly (``Model.save`` / ``Model.load``).

The fit always runs in JAX's 32-bit mode, as users run iddc, whichever module asks
first (``test_beyond_paper`` runs in 64-bit mode): the models, and so every test's
numbers, do not depend on the order in which the modules run.
"""

from __future__ import annotations

import fcntl
import functools
import os
from pathlib import Path

import jax
import pytest

import iddc
from iddc import benchmarks

DATA_STEPS = 3000


def _folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder of this run that both xdist workers see (as the JAX cache's)."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder = shared / "suite-models"
    folder.mkdir(exist_ok=True)
    return folder


def _fit(name: str, seed: int) -> iddc.Model:
    """The default fit of ``name`` on ``DATA_STEPS`` excitation steps, in 32-bit mode."""
    with jax.enable_x64(False):
        plant = benchmarks.make(name)
        return iddc.fit(iddc.excite(plant, DATA_STEPS, seed=seed), seed=seed, quiet=True)


@functools.cache  # one load per process and (plant, seed)
def _model(folder: Path, name: str, seed: int) -> iddc.Model:
    path = folder / f"{name}-seed{seed}.npz"
    with open(folder / f"{name}-seed{seed}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # the other worker may be fitting it now
        try:
            if not path.exists():
                _fit(name, seed).save(path)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return iddc.Model.load(path)


def suite_models(
    tmp_path_factory: pytest.TempPathFactory, name: str, seeds: tuple[int, ...]
) -> dict[int, iddc.Model]:
    """``{seed: model}``: the default fit of suite plant ``name`` for each seed."""
    folder = _folder(tmp_path_factory)
    return {seed: _model(folder, name, seed) for seed in seeds}
