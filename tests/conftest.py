"""Test configuration.

Precision. The tests run in JAX's default 32-bit mode, as users run iddc: every array
iddc creates takes its dtype from the model or controller, float32 by default. A test
module that checks equations to 1e-6 and below opts in to 64-bit mode with one line at
its top::

    pytestmark = pytest.mark.float64

For such a module, 64-bit mode is on while it is imported (at collection, so that its
module-level arrays are float64) and while its tests run (the module-scoped fixture
below), and the previous mode is restored after either. A single test marked
``@pytest.mark.float64`` in a float32 module runs in 64-bit mode too (its module-scoped
fixtures stay float32). ``JAX_ENABLE_X64=1 pytest`` runs every module in 64-bit
mode. This works the same in one process (``-n 0``) and under
``pytest-xdist``: each worker collects every module through the hook below.
"""

import os
import re
import sys
from collections.abc import Iterator
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MPLBACKEND", "Agg")  # figures are drawn, never shown

import jax
import pytest

import iddc  # imported in 32-bit mode, whichever test module comes first

iddc.prefer_fast_compilation()  # as the command line does (before JAX's backend starts)

_FLOAT64_MODULE = re.compile(r"^pytestmark\s*=.*\bmark\.float64\b", re.MULTILINE)


def _declares_float64(path: Path) -> bool:
    """Whether the test file at ``path`` sets ``pytestmark = pytest.mark.float64``."""
    try:
        return path.suffix == ".py" and bool(_FLOAT64_MODULE.search(path.read_text()))
    except OSError:
        return False


class _x64:
    """Set JAX's 64-bit mode for the whole process inside ``with``; restore it after."""

    def __init__(self, on: bool) -> None:
        self.on = on

    def __enter__(self) -> None:
        self.previous = bool(jax.config.read("jax_enable_x64"))
        jax.config.update("jax_enable_x64", self.on)

    def __exit__(self, *exc: object) -> None:
        jax.config.update("jax_enable_x64", self.previous)


#: Test modules by their measured cost on 2 cores (2026-12-22), the dearest first. The
#: two xdist workers take whole modules (``--dist loadfile``) in this order
#: (``--no-loadscope-reorder``; xdist's own order is by number of tests, which put the
#: few long deployment and resume tests last, one worker running them alone at the
#: end); the other modules follow in collection order.
_DEAREST_FIRST = (
    "test_deploy.py", "test_cli.py", "test_iddottc.py", "test_lag_control.py",
    "test_beyond_paper.py", "test_naive_equivalence.py", "test_closed_loop.py",
    "test_fuzz.py", "test_compile_once.py", "test_resume.py", "test_single_agent.py",
    "test_sweep.py", "test_estimator.py", "test_determinism.py", "test_baselines.py",
    "test_mpc.py",
)  # fmt: skip


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The dearest modules first (a stable sort: each module's tests keep their order)."""
    rank = {name: i for i, name in enumerate(_DEAREST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


@pytest.hookimpl(wrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> Iterator[None]:
    """Import a float64 module in 64-bit mode (collecting a module imports it)."""
    if isinstance(collector, pytest.Module) and _declares_float64(collector.path):
        with _x64(True):
            return (yield)
    return (yield)


@pytest.fixture(autouse=True, scope="module")
def _module_precision(request: pytest.FixtureRequest) -> Iterator[None]:
    """64-bit mode for the tests of a module marked ``float64``; other modules run in
    the process's mode (32-bit unless ``JAX_ENABLE_X64=1`` is set)."""
    if request.node.get_closest_marker("float64") is not None:
        with _x64(True):
            yield
    else:
        yield


@pytest.fixture(autouse=True)
def _test_precision(request: pytest.FixtureRequest) -> Iterator[None]:
    """64-bit mode for a single test marked ``float64`` in a float32 module."""
    if any(mark.name == "float64" for mark in request.node.own_markers):
        with _x64(True):
            yield
    else:
        yield


# Hypothesis profiles for tests/test_fuzz.py, chosen by the HYPOTHESIS_PROFILE
# environment variable: "ci" (the default; 30 examples per test, derandomised, so CI
# is reproducible) and "long" (2,000 examples per test, fresh random seeds), e.g.
#     HYPOTHESIS_PROFILE=long pytest tests/test_fuzz.py
# HYPOTHESIS_MAX_EXAMPLES=N overrides the chosen profile's number of examples.
from hypothesis import HealthCheck, settings  # noqa: E402

_SLOW_OK = [HealthCheck.too_slow, HealthCheck.data_too_large]
settings.register_profile(
    "ci", max_examples=30, deadline=None, derandomize=True, database=None,
    suppress_health_check=_SLOW_OK, print_blob=True,
)  # fmt: skip
settings.register_profile(
    "long", max_examples=2000, deadline=None, suppress_health_check=_SLOW_OK, print_blob=True
)
_profile = os.environ.get("HYPOTHESIS_PROFILE", "ci")
if os.environ.get("HYPOTHESIS_MAX_EXAMPLES"):  # e.g. a long profile cut to fit a time budget
    settings.register_profile(
        f"{_profile}-sized", parent=settings.get_profile(_profile),
        max_examples=int(os.environ["HYPOTHESIS_MAX_EXAMPLES"]),
    )  # fmt: skip
    _profile = f"{_profile}-sized"
settings.load_profile(_profile)


@pytest.fixture(autouse=True, scope="session")
def _compilation_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """One persistent JAX compilation cache for the whole run: both xdist workers,
    every module (``_free_compiled_programs`` below drops the in-memory programs after
    each one) and the iddc processes the tests start (``IDDC_JAX_CACHE``) load a
    program compiled once instead of compiling it again. It lives in this run's
    temporary folder, so every run starts cold (as CI does) and nothing is written to
    the user's own cache; ``IDDC_TEST_JAX_CACHE=DIR`` keeps one across runs."""
    base = tmp_path_factory.getbasetemp()
    shared = base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base
    folder = Path(os.environ.get("IDDC_TEST_JAX_CACHE") or shared / "jax-cache")
    previous = os.environ.get("IDDC_JAX_CACHE")
    os.environ["IDDC_JAX_CACHE"] = str(folder)
    iddc.use_compilation_cache(folder)
    yield
    if previous is None:
        os.environ.pop("IDDC_JAX_CACHE", None)
    else:
        os.environ["IDDC_JAX_CACHE"] = previous


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs():
    """Drop JAX's compiled programs after every test module. The whole suite compiles
    thousands of programs in one process; kept alive, their code mappings exhaust
    ``vm.max_map_count`` and XLA's compiler segfaults (seen at 86 % of the suite)."""
    yield
    jax.clear_caches()


@pytest.fixture(autouse=True)
def _close_figures() -> Iterator[None]:
    """Close the pyplot figures a test left open (``iddc.plotting`` draws into new
    pyplot figures; more than 20 open ones warn, and warnings are errors)."""
    yield
    plt = sys.modules.get("matplotlib.pyplot")
    if plt is not None:
        plt.close("all")
