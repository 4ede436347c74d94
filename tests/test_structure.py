"""The package's architecture, checked: imports run one way, from the core outward.

Each top-level module or subpackage of ``src/iddc`` has a layer; a module may import
only from its own layer or below (lazy imports inside functions included). The one
allowed exception is a result object's ``.plot()`` accessor, which imports the
plotting module when called (computation never draws; the drawing lives apart).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "iddc"

#: layer -> the top-level names in it, core first (the README's layout, in order)
LAYERS: list[tuple[str, ...]] = [
    ("_errors", "_io", "_box", "_runtime"),
    ("graph", "reference", "metrics", "_local"),
    ("plant", "_plant_forms", "_lagged", "_black_box", "interop", "benchmarks", "data", "model"),
    ("control",),
    ("simulation", "_rollout", "trajectory", "loop"),
    ("monitor", "_monitor_report", "tuning"),
    ("plotting", "report"),
    ("config", "_config_errors", "_plant_file", "pipeline"),
    ("runs", "_run_folder", "_run_parts", "_figures", "sweep", "_sweep_report", "bench", "deploy",
     "testing"),
    ("cli", "_cli_common", "_cli_display", "_cli_scale", "__main__"),
]
LEVEL = {name: i for i, names in enumerate(LAYERS) for name in names}
ALLOWED = {("trajectory", "plotting")}  # Trajectory.plot(), imported when called


def _imports_of(source: str, rel: tuple[str, ...]) -> list[str]:
    """The iddc top-level names that ``source``, placed at ``src/iddc/<rel>.py``,
    imports (absolute and relative, at any depth: lazy imports count)."""
    package = ["iddc", *rel[:-1]]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            base = (node.module or "").split(".") if node.module else []
            if node.level:
                base = package[: len(package) - node.level + 1] + base
            names = [base] if node.module else [[*base, a.name] for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name.split(".") for a in node.names]
        else:
            continue
        out += [n[1] for n in names if len(n) > 1 and n[0] == "iddc"]
    return out


def _upward(path_rel: tuple[str, ...], source: str) -> list[str]:
    me = path_rel[0]
    return sorted({
        t for t in _imports_of(source, path_rel)
        if t in LEVEL and LEVEL[t] > LEVEL[me] and (me, t) not in ALLOWED
    })  # fmt: skip


def _modules() -> list[Path]:
    return sorted(p for p in SRC.rglob("*.py") if p.relative_to(SRC).parts[0] != "__init__.py")


def test_every_module_has_a_layer() -> None:
    tops = {p.relative_to(SRC).with_suffix("").parts[0] for p in _modules()}
    assert sorted(tops - set(LEVEL)) == []


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(SRC)))
def test_imports_run_one_way(path: Path) -> None:
    rel = path.relative_to(SRC).with_suffix("").parts
    upward = _upward(rel, path.read_text(encoding="utf-8"))
    assert upward == [], f"{path.relative_to(SRC)} (layer {LEVEL[rel[0]]}) imports {upward}"


def test_the_check_sees_lazy_relative_and_absolute_imports() -> None:
    """The rule can fail: a core module importing the CLI lazily, a run folder
    relatively and the pipeline absolutely is flagged three times."""
    source = ("import numpy\nfrom . import _errors\n\ndef f():\n    from .cli import app\n"
              "    from . import runs\n    import iddc.pipeline\n")  # fmt: skip
    assert _upward(("graph",), source) == ["cli", "pipeline", "runs"]
    # one level deeper, ``..`` is the package root
    assert _upward(("control", "iddottc", "_law"), "from ...monitor import x\n") == ["monitor"]
    assert _upward(("trajectory",), "from .plotting import plot\n") == []  # .plot()
