"""Bad input in graphs, dimensions, boxes, files and data sets (bad_input_common.py
says what every row checks), and the file-safety checks: nothing is ever unpickled.
"""

from __future__ import annotations

import json
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from bad_input_common import (
    CATEGORIES,
    R,
    Row,
    box_plant,
    make_ctx,
    ring3,
    ring3_mimo,
    row_test,
    simulate,
)

import iddc
from iddc import Dataset, Graph, Model, Plant, Trajectory
from iddc._errors import (
    BoundsError,
    DataError,
    GraphError,
    ModelError,
    ParameterError,
    PlantError,
    ShapeError,
)


@pytest.fixture(scope="module")
def ctx(tmp_path_factory: pytest.TempPathFactory) -> types.SimpleNamespace:
    return make_ctx(tmp_path_factory)


CASES: list[Row] = [
    # --- graphs --------------------------------------------------------------------
    ("graph/non-square", lambda c: Graph(np.zeros((2, 3))), GraphError,
     r"square \(N, N\) matrix; got shape \(2, 3\)"),
    ("graph/self-loop", lambda c: Graph([[1, 1], [1, 0]]), GraphError,
     r"self-loops are not allowed.*agents with a self-loop: \[0\]"),
    ("graph/not-strongly-connected", lambda c: Graph([[0, 1, 0], [1, 0, 0], [1, 0, 0]]),
     GraphError, r"not strongly connected \(Assumption A3\).*agents \[2\] never reach agent 0"),
    ("graph/non-0-1", lambda c: Graph([[0, 2], [1, 0]]), GraphError,
     r"entries must be 0 or 1; found \[2\.0\]"),
    ("graph/nan-entry", lambda c: Graph([[0, np.nan], [1, 0]]), GraphError,
     r"entries must be 0 or 1; found \[nan\]"),
    ("graph/empty", lambda c: Graph(np.zeros((0, 0))), GraphError,
     r"adjacency is empty: a graph needs at least 1 agent"),
    ("graph/agent-without-neighbours", lambda c: Graph([[0, 1, 0], [1, 0, 0], [0, 0, 0]]),
     GraphError, r"agents without a neighbour: \[2\]"),
    ("graph/not-numeric", lambda c: Graph([["a", "b"], ["c", "d"]]), GraphError,
     r"numeric \(N, N\) matrix; got \[\['a'"),
    ("graph/edge-outside", lambda c: Graph.from_edges(3, [(0, 1), (1, 5)]), GraphError,
     r"edge \(1, 5\) names an agent outside 0\.\.2"),
    ("graph/edge-not-integer", lambda c: Graph.from_edges(3, [("a", 1)]), GraphError,
     r"pair of integer agent indices; got \('a', 1\)"),
    ("graph/n-agents-not-integer", lambda c: Graph.from_edges("x", []), GraphError,
     r"n_agents must be an integer >= 1; got 'x'"),
    ("graph/description-without-edges", lambda c: Graph.from_dict({"n_agents": 3}), GraphError,
     r"lacks the key 'edges'"),
    ("graph/ring-of-no-agent", lambda c: Graph.ring(0), GraphError,
     r"n_agents must be an integer >= 1; got 0"),
    ("graph/single-agent-self-loop", lambda c: Graph([[1]]), GraphError,
     r"self-loops are not allowed.*agents with a self-loop: \[0\]"),
    # --- dimensions ----------------------------------------------------------------
    ("dims/m-greater-than-n",
     lambda c: Plant(Graph.ring(3), 1, 2, lambda Y, U: Y, u_bounds=(-1, 1)), PlantError,
     r"needs m <= n.*got n=1, m=2"),
    ("dims/n-zero", lambda c: Plant(Graph.ring(3), 0, 1, lambda Y, U: Y, u_bounds=(-1, 1)),
     PlantError, r"n must be a positive integer; got 0"),
    ("dims/step-returns-wrong-shape",
     lambda c: Plant(Graph.ring(3), 1, 1, lambda Y, U: Y[:2], u_bounds=(-1, 1)), ShapeError,
     r"step must return shape \(3, 1\); got \(2, 1\)"),
    ("dims/f-of-zero-not-zero",
     lambda c: Plant(Graph.ring(3), 1, 1, lambda Y, U: Y + 1.0, u_bounds=(-1, 1)), PlantError,
     r"requires f_i\(0, 0, 0\) = 0.*max \|f\| = 1"),
    ("dims/reference-wrong-agents", lambda c: simulate(c, ref=np.zeros((12, 4, 1))), ShapeError,
     r"reference has shape \(12, 4, 1\); expected \(12, 3, 1\)"),
    ("dims/reference-too-short", lambda c: simulate(c, ref=np.zeros((8, 3, 1))), ShapeError,
     r"reference has shape \(8, 3, 1\); expected \(12, 3, 1\) .*steps = 10"),
    ("dims/reference-2d", lambda c: simulate(c, ref=np.zeros((12, 3))), ShapeError,
     r"reference has shape \(12, 3\); expected \(12, 3, 1\)"),
    ("dims/reference-not-numeric", lambda c: simulate(c, ref="ramp"), ShapeError,
     r"reference must be a numeric array; got str"),
    ("dims/y0-wrong-shape", lambda c: simulate(c, y0=np.zeros((3, 2))), ShapeError,
     r"y0 must have shape \(3, 1\) or \(1,\); got \(3, 2\)"),
    ("dims/plant-y0-wrong-shape", lambda c: ring3(y0=np.zeros((2, 1))), ShapeError,
     r"y0 must have shape \(3, 1\) or \(1,\); got \(2, 1\)"),
    ("dims/controller-m-differs",
     lambda c: iddc.simulate(ring3_mimo(2), iddc.Oracle(ring3_mimo(1)), np.zeros((7, 3, 2)), 5),
     ShapeError, r"produces m = 1 inputs per agent but plant 'plant' takes m = 2"),
    ("dims/model-for-other-n",
     lambda c: iddc.simulate(ring3_mimo(1), iddc.IDDOTTC(c.model), np.zeros((7, 3, 2)), 5),
     ModelError, r"uses a model with n = 1 per agent but plant 'plant' has n = 2"),
    ("dims/model-for-other-graph",
     lambda c: iddc.simulate(
         Plant.from_local(Graph.complete(3), lambda y, p, u: 0.5 * y + u, n=1, m=1,
                          u_bounds=(-1, 1)),
         iddc.FeedForward(c.model), c.ref, 10),
     ModelError, r"built for a different graph.*max_degree=1.*max_degree=2"),
    # --- bounds --------------------------------------------------------------------
    ("bounds/lower-above-upper", lambda c: box_plant(u_bounds=(1.0, -1.0)), BoundsError,
     r"u_bounds needs lower < upper.*lower=\[1\.0\], upper=\[-1\.0\]"),
    ("bounds/nan", lambda c: box_plant(u_bounds=(np.nan, 1.0)), BoundsError,
     r"u_bounds lower bound contains NaN"),
    ("bounds/infinite", lambda c: box_plant(u_bounds=(-1.0, np.inf)), BoundsError,
     r"u_bounds upper bound must be finite.*got \[inf\]"),
    ("bounds/without-zero", lambda c: box_plant(u_bounds=(0.5, 1.0)), BoundsError,
     r"u_bounds must contain 0.*lower=\[0\.5\]"),
    ("bounds/not-a-pair", lambda c: box_plant(u_bounds=1.0), BoundsError,
     r"u_bounds must be a pair \(lower, upper\).*got 1\.0"),
    ("bounds/y-bounds-nan", lambda c: box_plant(u_bounds=(-1, 1), y_bounds=(-1, np.nan)),
     BoundsError, r"y_bounds upper bound contains NaN"),
    ("bounds/csv-box-reversed",
     lambda c: Dataset.from_csv(c.dir / "data.csv", Graph.ring(3), u_bounds=(1.0, -1.0)),
     BoundsError, r"u_bounds needs lower < upper.*lower=\[1\.0\], upper=\[-1\.0\]"),
    ("bounds/data-outside-box",
     lambda c: Dataset(Graph.ring(3), np.zeros((6, 3, 1)), 2 * np.ones((5, 3, 1)), -R, R),
     DataError, r"U\[0, 0, 0\] = 2\.0 lies outside the input box \[-1\.0, 1\.0\]"),
    # --- files ---------------------------------------------------------------------
    ("files/truncated-dataset", lambda c: Dataset.load(c.dir / "data_truncated.npz"), DataError,
     r"data_truncated\.npz: corrupt or truncated npz"),
    ("files/truncated-model", lambda c: Model.load(c.dir / "model_truncated.npz"), ModelError,
     r"model_truncated\.npz' is corrupt or truncated"),
    ("files/truncated-trajectory", lambda c: Trajectory.load(c.dir / "traj_truncated.npz"),
     DataError, r"traj_truncated\.npz: not a readable npz file"),
    ("files/junk-model", lambda c: Model.load(c.dir / "junk.npz"), ModelError,
     r"junk\.npz' is corrupt or truncated"),
    ("files/object-array", lambda c: Trajectory.load(c.dir / "object.npz"), DataError,
     r"object\.npz: not a readable npz file \(Object arrays cannot be loaded"),
    ("files/model-for-other-graph",
     lambda c: Model.load(c.dir / "model.npz", graph=Graph.complete(3)), ModelError,
     r"was saved for Graph\(n_agents=3, edges=3.*loaded with Graph\(n_agents=3, edges=6"),
    ("files/dataset-as-model", lambda c: Model.load(c.dir / "data.npz"), ModelError,
     r"data\.npz' is not an iddc model \(no format 'iddc\.model'\)"),
    ("files/model-as-trajectory", lambda c: Trajectory.load(c.dir / "model.npz"), DataError,
     r"model\.npz: missing the 'meta_json' entry|not an iddc trajectory"),
    ("files/inconsistent-trajectory", lambda c: Trajectory.load(c.dir / "traj_inconsistent.npz"),
     DataError, r"entry 'U' has shape \(7, 3, 1\).*expected \(10, 3, 1\)"),
    ("files/missing-model", lambda c: Model.load(c.dir / "nowhere.npz"), FileNotFoundError,
     r"nowhere\.npz' does not exist"),
    ("files/missing-dataset", lambda c: Dataset.load(c.dir / "nowhere.npz"), DataError,
     r"nowhere\.npz: no such data file"),
    ("files/csv-missing-column",
     lambda c: Dataset.from_csv(c.dir / "missing_column.csv", Graph.ring(3)), DataError,
     r"missing_column\.csv: missing column u1"),
    ("files/csv-nan-cell", lambda c: Dataset.from_csv(c.dir / "nan_cell.csv", Graph.ring(3)),
     DataError, r"nan_cell\.csv, line 6, column 'y1': 'nan' is not a finite number"),
    ("files/csv-empty-cell", lambda c: Dataset.from_csv(c.dir / "empty_cell.csv", Graph.ring(3)),
     DataError, r"empty_cell\.csv, line 8, column 'u1': empty cell \(expected a number\)"),
    ("files/csv-other-graph", lambda c: Dataset.from_csv(c.dir / "data.csv", Graph.ring(4)),
     DataError, r"the graph has 4 agents but step k=0 has rows for agents \[0, 1, 2\] only"),
    # --- data ----------------------------------------------------------------------
    ("data/too-short-to-fit",
     lambda c: iddc.fit(Dataset(Graph.ring(3), np.zeros((16, 3, 1)), np.zeros((15, 3, 1)), -R, R),
                        quiet=True),
     DataError, r"at least 20 training transitions.*has 15 steps, of which 12 remain"),
    ("data/too-short-to-split",
     lambda c: Dataset(Graph.ring(3), np.zeros((31, 3, 1)), np.zeros((30, 3, 1)), -R, R).split(),
     DataError, r"gives 24 training and 6 validation samples; each part needs at least 10"),
    ("data/non-finite",
     lambda c: Dataset(Graph.ring(3), np.full((6, 3, 1), np.inf), np.zeros((5, 3, 1)), -R, R),
     DataError, r"Y must be finite; first non-finite entry at \[0, 0, 0\]"),
    ("data/excite-too-short", lambda c: iddc.excite(c.plant, 1), ParameterError,
     r"steps must be an integer >= 2; got 1"),
    ("data/not-a-dataset", lambda c: iddc.fit({"Y": [1, 2]}, quiet=True), DataError,
     r"fit needs a Dataset .*; got dict"),
    ("data/Y-U-mismatch",
     lambda c: Dataset(Graph.ring(3), np.zeros((6, 3, 1)), np.zeros((4, 3, 1)), -R, R),
     ShapeError, r"U must have shape \(5, 3, m\) to match Y of shape \(6, 3, 1\); got \(4, 3, 1\)"),
]  # fmt: skip


test_bad_input_raises_a_documented_error_naming_the_value = row_test(CASES)


def test_the_tables_cover_every_required_category_with_at_least_40_cases() -> None:
    from test_bad_input_config import CASES as CONFIG
    from test_bad_input_parameters import CASES as PARAMETERS

    ids = [row[0] for row in (*CASES, *CONFIG, *PARAMETERS)]
    assert len(ids) == len(set(ids))
    assert len(ids) >= 40, len(ids)
    assert {i.split("/")[0] for i in ids} == CATEGORIES


def test_saved_files_are_plain_json_and_arrays(ctx: types.SimpleNamespace) -> None:
    """Every iddc file opens with allow_pickle=False and carries JSON metadata."""
    for name in ("data.npz", "model.npz", "traj.npz"):
        with np.load(ctx.dir / name, allow_pickle=False) as z:
            assert all(z[k].dtype != object for k in z.files)
            assert isinstance(json.loads(str(z["meta_json"])), dict)


# ------------------------------------------------------------------ safety
SRC = Path(__file__).resolve().parents[1] / "src" / "iddc"


class _Payload:
    """Unpickling this would create ``marker`` (the classic pickle exploit)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (Path.touch, (self.marker,))


def test_no_file_is_ever_unpickled(tmp_path: Path) -> None:
    import pickle

    marker = tmp_path / "pwned"
    (tmp_path / "raw.npz").write_bytes(pickle.dumps(_Payload(marker)))
    np.save(tmp_path / "obj.npy", np.array([_Payload(marker)], dtype=object), allow_pickle=True)
    np.savez(tmp_path / "obj.npz", meta_json=np.array('{"format": "iddc.trajectory"}'),
             Y=np.array([_Payload(marker)], dtype=object))  # fmt: skip
    for name in ("raw.npz", "obj.npz"):
        for load, error in ((Dataset.load, DataError), (Model.load, ModelError),
                            (Trajectory.load, DataError)):  # fmt: skip
            with pytest.raises(error):
                load(tmp_path / name)
    assert not marker.exists()


_FORBIDDEN_CALLS = {
    "pickle.load", "pickle.loads", "cloudpickle.load", "cloudpickle.loads", "dill.load",
    "dill.loads", "marshal.load", "marshal.loads", "shelve.open", "yaml.load",
    "yaml.unsafe_load", "yaml.full_load", "eval", "exec", "compile", "__import__",
    "pandas.read_pickle", "pd.read_pickle", "torch.load", "joblib.load",
}  # fmt: skip


def _dotted(node: Any) -> str:
    import ast

    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return ""


def test_the_source_never_unpickles_evaluates_or_imports_from_data() -> None:
    """Static check of src/iddc: no unpickling or eval; every np.load says
    allow_pickle=False; modules are executed only by config.load_plant (the named user
    plant file; in _plant_file.py) and imported by name only by the lazy public API."""
    import ast

    problems = []
    for path in sorted(SRC.rglob("*.py")):
        rel = path.relative_to(SRC).as_posix()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if not isinstance(node, ast.Call):
                continue
            name = _dotted(node.func)
            where = f"{rel}:{node.lineno}: {name}"
            if name in _FORBIDDEN_CALLS:
                problems.append(where)
            if name in ("np.load", "numpy.load"):
                kw = {k.arg: k.value for k in node.keywords}
                if not (isinstance(kw.get("allow_pickle"), ast.Constant)
                        and kw["allow_pickle"].value is False):  # fmt: skip
                    problems.append(where + " without allow_pickle=False")
            if name.endswith("exec_module") and rel != "_plant_file.py":
                problems.append(where)
            if name.endswith("import_module") and rel != "__init__.py":
                problems.append(where)
    assert not problems, problems


# ------------------------------------------------------------------ unusable data
def _record(T: int = 120, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A varied 3-agent SISO ring record: Y (T + 1, 3, 1), U (T, 3, 1)."""
    U = np.random.default_rng(seed).uniform(-1.0, 1.0, (T, 3, 1))
    Y = np.zeros((T + 1, 3, 1))
    for k in range(T):
        Y[k + 1] = 0.5 * np.tanh(Y[k]) + 0.2 * np.roll(Y[k], 1, axis=0) + U[k]
    return Y, U


def _csv(tmp_path: Path, Y: np.ndarray, U: np.ndarray, cell: tuple[int, int] | None = None,
         text: str = "") -> Path:
    """Y, U in the long CSV format, the y1 cell of (step, agent) ``cell`` replaced."""
    lines = ["k,agent,y1,u1"]
    for k in range(Y.shape[0]):
        for i in range(Y.shape[1]):
            y = text if (k, i) == cell else repr(float(Y[k, i, 0]))
            u = repr(float(U[k, i, 0])) if k < U.shape[0] else ""
            lines.append(f"{k},{i},{y},{u}")
    path = tmp_path / "log.csv"
    path.write_text("\n".join(lines) + "\n")
    return path


def _fit(ds: Any) -> Model:
    return iddc.fit(ds, hidden=(8,), epochs=2, quiet=True)


def _from_csv_then_fit(path: Path) -> Model:
    with pytest.warns(iddc.RichnessWarning, match=r"condition number"):
        ds = Dataset.from_csv(path, Graph.ring(3))  # the read warns; the fit refuses
    return _fit(ds)


def _huge_cell(tmp_path: Path) -> Model:
    Y, U = _record()
    return _fit(Dataset.from_csv(_csv(tmp_path, Y, U, (5, 1), "1e308"), Graph.ring(3)))


def _zero_inputs(tmp_path: Path) -> Model:
    Y, U = _record()
    return _from_csv_then_fit(_csv(tmp_path, Y, np.zeros_like(U)))


def _constant_output(tmp_path: Path) -> Model:
    Y, U = _record()
    Y[:, 2] = 0.5
    return _from_csv_then_fit(_csv(tmp_path, Y, U))


def _nan_cell(tmp_path: Path) -> Model:
    Y, U = _record()
    return _fit(Dataset.from_csv(_csv(tmp_path, Y, U, (7, 0), "nan"), Graph.ring(3)))


def _huge_dataset(tmp_path: Path) -> Model:
    Y, U = _record()
    Y[3, 0, 0] = -1e36  # finite in float64, beyond float32 (3.4e38) with no headroom
    return _fit(Dataset(Graph.ring(3), Y, U, -np.ones((3, 1)), np.ones((3, 1))))


def _huge_float64(tmp_path: Path) -> Model:
    import jax

    Y, U = _record()
    U[9, 2, 0] = 1e200
    with jax.enable_x64(True):
        return iddc.fit(types.SimpleNamespace(graph=Graph.ring(3), Y=Y, U=U, u_lower=None,
                                              u_upper=None), epochs=2, quiet=True,
                        dtype=np.float64)  # fmt: skip


def _constant_input_npz(tmp_path: Path) -> Model:
    Y, U = _record()
    U[:, 1] = 0.0
    Dataset(Graph.ring(3), Y, U, -np.ones((3, 1)), np.ones((3, 1))).save(tmp_path / "d.npz")
    return _fit(Dataset.load(tmp_path / "d.npz"))


def _flat_box(tmp_path: Path) -> Model:
    Y, U = _record()
    return _fit(types.SimpleNamespace(graph=Graph.ring(3), Y=Y, U=U, u_lower=0.0, u_upper=0.0))


UNUSABLE: list[tuple[str, Callable[[Path], Any], str]] = [
    ("csv/one-1e308-cell", _huge_cell,
     r"agent 1, output y1 holds 1e\+308 at step 5: beyond 3\.4e\+35 in magnitude.*rescale"),
    ("csv/all-zero-inputs", _zero_inputs,
     r"agent 0, input u1 is constant \(0 at every one of 120 steps\) \(and 2 more channel"
     r".*input box would be \[0, 0\]"),
    ("csv/constant-output", _constant_output,
     r"agent 2, output y1 is constant \(0\.5 at every one of 121 steps\): the model could "
     r"not learn its dynamics"),
    ("csv/nan-cell", _nan_cell, r"log\.csv, line 23, column 'y1': 'nan' is not a finite number"),
    ("dataset/beyond-float32", _huge_dataset,
     r"agent 0, output y1 holds -1e\+36 at step 3: beyond 3\.4e\+35"),
    ("object/beyond-1e150-in-float64", _huge_float64,
     r"agent 2, input u1 holds 1e\+200 at step 9: beyond 1e\+150"),
    ("npz/constant-input", _constant_input_npz,
     r"agent 1, input u1 is constant \(0 at every one of 120 steps\): .*\[0, 0\]"),
    ("object/flat-input-box", _flat_box,
     r"the input box of agent 0, input u1 is \[0, 0\]: it must have lower < upper"),
]  # fmt: skip


@pytest.mark.parametrize(("make", "match"), [row[1:] for row in UNUSABLE],
                         ids=[row[0] for row in UNUSABLE])  # fmt: skip
def test_unusable_data_is_refused_naming_agent_channel_and_value(
    tmp_path: Path, make: Callable[[Path], Any], match: str
) -> None:
    with pytest.raises(DataError, match=match):
        make(tmp_path)


def test_weak_excitation_fits_with_a_richness_warning() -> None:
    """Two nearly collinear inputs: the fit runs but warns, naming every agent."""
    Y, U1 = _record()
    noise = np.random.default_rng(1).normal(0.0, 1e-9, U1.shape)
    U = np.concatenate([U1, U1 + noise], axis=2)
    ds = Dataset(Graph.ring(3), Y, U, -2 * np.ones((3, 2)), 2 * np.ones((3, 2)))
    with pytest.warns(iddc.RichnessWarning, match=r"agents \[0, 1, 2\] has condition"):
        model = _fit(ds)
    assert np.all(np.isfinite(model.validation["one_step_rmse"]))


def test_non_finite_validation_metrics_are_written_as_strict_json(tmp_path: Path) -> None:
    """Agent 0's output is constant over the held-out end only: its validation ratios
    are infinite. Every JSON text (record, saved meta) stays strict and reads back."""
    Y, U = _record()
    Y[90:, 0] = Y[90, 0]
    model = _fit(Dataset(Graph.ring(3), Y, U, -np.ones((3, 1)), np.ones((3, 1))))
    strict: dict[str, Any] = {"parse_constant": lambda c: pytest.fail(f"bare {c} in JSON")}
    val = json.loads(model.record.validation_json, **strict)
    json.loads(model.record.fit_info_json, **strict)
    assert val["one_step_ratio_overall"][0] is None and val["worst_one_step_ratio"] is None
    assert np.isinf(model.validation["one_step_ratio_overall"][0])
    assert np.all(np.isfinite(model.validation["one_step_ratio_overall"][1:]))
    assert "inf" in model.report()
    model.save(tmp_path / "model.npz")
    with np.load(tmp_path / "model.npz", allow_pickle=False) as z:
        meta = json.loads(str(z["meta_json"]), **strict)
    assert meta["validation"]["worst_one_step_ratio"] is None
    back = Model.load(tmp_path / "model.npz")
    assert np.isinf(back.validation["worst_one_step_ratio"])
    np.testing.assert_array_equal(back.validation["one_step_rmse"],
                                  model.validation["one_step_rmse"])  # fmt: skip
