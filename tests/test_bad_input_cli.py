"""Bad input at the command line and in config files (bad_input_common.py says what
every row checks): YAML alias bombs, error messages printed as text, and the last
tracebacks turned into documented one-line errors.
"""

from __future__ import annotations

import time
import types
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import typer
from bad_input_common import Row, config, make_ctx, plant_of, ring3, row_test, write
from typer.testing import CliRunner

import iddc
from iddc._errors import ConfigError, DataError, ModelError, ParameterError, ParameterTypeError
from iddc.config import YAML_MAX_DEPTH, YAML_MAX_NODES, load_config, load_sectioned, parse_yaml
from iddc.sweep import load_sweep


@pytest.fixture(scope="module")
def ctx(tmp_path_factory: pytest.TempPathFactory) -> types.SimpleNamespace:
    c = make_ctx(tmp_path_factory)
    write(c.dir / "exits.py", "import sys\n\nsys.exit(3)\n")  # exits on import
    write(c.dir / "exits_later.py", "import sys\n\ndef quit_now():\n    sys.exit()\n")
    c.csv_npz = c.dir / "csv_renamed.npz"
    c.csv_npz.write_bytes((c.dir / "data.csv").read_bytes())
    return c


def laughs(levels: int = 9, width: int = 9) -> str:
    """The "billion laughs": each level a list of ``width`` aliases of the one before."""
    lines = ["l0: &l0 [" + ", ".join(["lol"] * width) + "]"]
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * width) + "]")
    return "\n".join(lines) + "\n"


def cli(*args: str) -> Any:
    from iddc.cli import app

    return CliRunner().invoke(app, list(args))


def one_line(text: str) -> str:
    return " ".join(text.split())


CASES: list[Row] = [
    # --- YAML alias bombs (item 6) -------------------------------------------------
    ("yaml/billion-laughs", lambda c: load_config(config(c, laughs())), ConfigError,
     r"\.yaml: the YAML expands to more than 100,000 values \(an alias counts at every use\)"),
    ("yaml/billion-laughs-sectioned",
     lambda c: load_sectioned(config(c, laughs()), "sweep"), ConfigError,
     r"\.yaml: the YAML expands to more than 100,000 values"),
    ("yaml/billion-laughs-in-set",
     lambda c: load_config(None, overrides=["name=" + laughs().replace("\n", ", ")
                                            .join("{}")]), ConfigError,
     r"--set 'name=.*': the YAML expands to more than 100,000 values"),
    ("yaml/recursive-alias", lambda c: load_config(config(c, "a: &a [*a]\n")), ConfigError,
     r"\.yaml: the YAML nests deeper than 100 levels \(or an alias refers to itself\)"),
    ("yaml/too-deep", lambda c: load_config(config(c, "a: " + "[" * 150 + "]" * 150 + "\n")),
     ConfigError, r"\.yaml: the YAML nests deeper than 100 levels"),
    ("yaml/far-too-deep",
     lambda c: load_config(config(c, "a: " + "[" * 5000 + "]" * 5000 + "\n")),
     ConfigError, r"\.yaml: the YAML nests deeper than 100 levels"),
    # --- tracebacks turned into documented errors (items 8, 9) ------------------------
    ("config/data-options-seed",
     lambda c: load_config(None, overrides=["data.options.seed=3"]), ConfigError,
     r"data\.options: Value error, data\.options cannot set 'seed': the run's seed is the "
     r"top-level 'seed'"),
    ("config/data-options-steps",
     lambda c: load_config(config(c, "data: {options: {steps: 9, amplitude: 1}}\n")),
     ConfigError, r"\.yaml:1: data\.options: .*cannot set 'steps', 'amplitude'"),
    ("config/seed-too-large", lambda c: load_config(None, overrides=[f"seed={2**70}"]),
     ConfigError, r"seed: Input should be less than or equal to 4294967295 \(got 1180591620"),
    ("config/seed-negative", lambda c: load_config(config(c, "seed: -1\n")), ConfigError,
     r"\.yaml:1: seed: Input should be greater than or equal to 0 \(got -1\)"),
    ("config/bool-as-int", lambda c: load_config(config(c, "steps: true\n")), ConfigError,
     r"\.yaml:1: steps: Input should be a valid integer \(got True\)"),
    ("config/bool-as-int-nested", lambda c: load_config(config(c, "data: {steps: false}\n")),
     ConfigError, r"data\.steps: Input should be a valid integer \(got False\)"),
    ("config/fractional-int",
     lambda c: load_config(config(c, "model:\n  hidden: [8, 4.9]\n")), ConfigError,
     r"\.yaml:2: model\.hidden\[1\]: Input should be a valid integer \(got 4\.9\)"),
    ("config/float-as-int", lambda c: load_config(config(c, "tune: {trials: 3.0}\n")),
     ConfigError, r"tune\.trials: Input should be a valid integer \(got 3\.0\)"),
    ("config/no-tuning-seeds", lambda c: load_config(config(c, "tune: {seeds: 0}\n")),
     ConfigError, r"tune\.seeds: Input should be greater than or equal to 1 \(got 0\)"),
    ("config/plant-file-exits",
     lambda c: plant_of(c, "plant: {file: exits.py}\n"), ConfigError,
     r"plant\.file: importing .*exits\.py called sys\.exit\(3\); a plant file defines "
     r"make_plant\(\) and must not exit"),
    ("config/plant-factory-exits",
     lambda c: plant_of(c, "plant: {file: exits_later.py, factory: quit_now}\n"),
     ConfigError,
     r"plant\.factory: quit_now\(\*\*\{\}\) in .*exits_later\.py called sys\.exit\(None\)"),
    ("hyper/iddottc-int-dtype", lambda c: iddc.IDDOTTC(ring3(), dtype=np.int32),
     ParameterError, r"dtype must be a floating dtype \(float32, .*\); got <class "
     r"'numpy\.int32'>"),
    ("hyper/iddottc-unknown-dtype", lambda c: iddc.IDDOTTC(ring3(), dtype="x"),
     ParameterError, r"dtype must be a floating dtype .*; got 'x'"),
    ("graph/from-dict-fractional-count",
     lambda c: iddc.Graph.from_dict({"n_agents": 4.9, "edges": [[0, 1]]}), iddc.GraphError,
     r"malformed graph description: n_agents must be an integer >= 1; got 4\.9"),
    ("graph/from-dict-bool-count",
     lambda c: iddc.Graph.from_dict({"n_agents": True, "edges": []}), iddc.GraphError,
     r"n_agents must be an integer >= 1; got True"),
    ("graph/from-dict-flag-not-bool",
     lambda c: iddc.Graph.from_dict({"n_agents": 2, "edges": [[0, 1], [1, 0]],
                                     "allow_unreachable": "yes"}), iddc.GraphError,
     r"allow_unreachable must be true or false; got 'yes'"),
    ("config/sweep-seed-bool", lambda c: load_sweep(config(c, "sweep: {seeds: true}\n")),
     ConfigError, r"sweep\.seeds: .*valid integer.*got True"),
    ("config/sweep-seed-float", lambda c: load_sweep(config(c, "sweep: {seeds: [1.5]}\n")),
     ConfigError, r"sweep\.seeds.*valid integer.*got 1\.5"),
    ("config/sweep-seed-huge", lambda c: load_sweep(config(c, "sweep: {seeds: [1099511627776]}\n")),
     ConfigError, r"sweep\.seeds.*less than or equal to 4294967295"),
    ("config/sweep-graph-fractional-count",
     lambda c: load_sweep(config(c, "sweep:\n  topologies:\n    - {name: t, graph: {kind: ring, "
                                    "n_agents: 4.9}}\n")),
     ConfigError, r"n_agents: .*valid integer.*got 4\.9"),
    ("files/model-load-graph-str", lambda c: iddc.Model.load(c.dir / "model.npz", graph="x"),
     ParameterTypeError, r"Model\.load: graph must be an iddc\.Graph or None; got str"),
    ("files/csv-as-npz-data", lambda c: iddc.Dataset.load(c.csv_npz), DataError,
     r"csv_renamed\.npz: corrupt or truncated npz file \(not a zip archive, as every npz "
     r"is; a CSV log is read with Dataset\.from_csv"),
    ("files/csv-as-npz-model", lambda c: iddc.Model.load(c.csv_npz), ModelError,
     r"csv_renamed\.npz' is corrupt or truncated \(not a zip archive"),
    ("files/csv-as-npz-trajectory", lambda c: iddc.Trajectory.load(c.csv_npz), DataError,
     r"csv_renamed\.npz: not a readable npz file \(not a zip archive"),
]  # fmt: skip


test_bad_input_raises_a_documented_error_naming_the_value = row_test(CASES)


def test_an_alias_bomb_is_refused_at_once_and_honest_aliases_still_work(tmp_path: Path) -> None:
    bomb = write(tmp_path / "bomb.yaml", laughs())
    assert len(bomb.read_bytes()) < 600  # a few hundred bytes for 9**9 values
    t0 = time.perf_counter()
    res = cli("config", "show", str(bomb))
    assert time.perf_counter() - t0 < 1.0
    assert res.exit_code == 2
    assert "expands to more than 100,000 values" in one_line(res.output)
    # aliases within the limits are expanded as YAML says
    ok = write(tmp_path / "ok.yaml", "model: {hidden: &w [8, 8]}\nx: &p {noise_std: 0.0}\n")
    _, data = parse_yaml(ok.read_text(), "ok.yaml")
    assert data["model"]["hidden"] == [8, 8] and data["x"] == {"noise_std": 0.0}
    text = "plant: {name: ring4_siso, options: &o {noise_std: 0.01}}\nx: *o\n"
    _, data = parse_yaml(text, "a.yaml")
    assert data["x"] == data["plant"]["options"] == {"noise_std": 0.01}
    # exactly at the limits is accepted, one past is not
    flat = "[" + ", ".join(["0"] * (YAML_MAX_NODES - 1)) + "]"
    assert len(parse_yaml(flat, "s")[1]) == YAML_MAX_NODES - 1
    with pytest.raises(ConfigError, match="more than 100,000"):
        parse_yaml(flat[:-1] + ", 0]", "s")
    deep = "[" * YAML_MAX_DEPTH + "]" * YAML_MAX_DEPTH
    assert parse_yaml(deep, "s")[1] is not None
    with pytest.raises(ConfigError, match="deeper than 100"):
        parse_yaml("[" + deep + "]", "s")


# --- error messages are text, never Rich markup (item 8) ---------------------------
@pytest.mark.parametrize(
    "message",
    ["amplitude must be finite; got [nan]", "config file not found: [/x].yaml",
     "[bold]not bold[/bold] and [red]", "ends in a backslash \\"],
)  # fmt: skip
def test_fail_prints_the_message_as_it_is(
    message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from iddc._cli_common import fail

    with pytest.raises(typer.Exit) as info:
        fail(ValueError(message))
    assert info.value.exit_code == 2
    err = capsys.readouterr().err
    assert err.strip() == f"error: {message}"


def test_a_config_path_in_brackets_is_named_not_parsed_as_markup() -> None:
    res = cli("config", "show", "[/x].yaml")
    assert res.exit_code == 2
    assert "config file not found: [/x].yaml" in one_line(res.output)
    assert "Traceback" not in res.output and "MarkupError" not in res.output


# --- the CLI's own arguments (item 8) ----------------------------------------------
@pytest.mark.parametrize(
    ("out", "match"),
    [("a_file", r"--out .*a_file: is a file; --out names the folder for model\.npz"),
     ("a_file/sub", r"--out .*a_file/sub: .*a_file is a file, not a folder"),
     ("a_run", r"--out .*a_run: is an iddc run folder \(its model\.npz belongs to the run\)"),
     ("fitted", r"--out .*fitted: already holds model\.npz and fit\.json; .*--force")],
    ids=["out-is-a-file", "out-under-a-file", "out-is-a-run-folder", "out-holds-a-fit"],
)  # fmt: skip
def test_fit_checks_its_out_folder_before_fitting(
    ctx: types.SimpleNamespace, tmp_path: Path, out: str, match: str,
    monkeypatch: pytest.MonkeyPatch,
) -> None:  # fmt: skip
    import iddc.model

    def no_fit(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("fit ran before --out was checked")

    monkeypatch.setattr(iddc.model, "fit", no_fit)
    (tmp_path / "a_file").write_text("mine\n")
    (tmp_path / "a_run").mkdir()  # a run folder: its manifest says so
    (tmp_path / "a_run/iddc-run.json").write_text('{"format": "iddc-run", "version": 1}')
    (tmp_path / "fitted").mkdir()  # an earlier fit's folder
    for name in ("model.npz", "fit.json"):
        (tmp_path / "fitted" / name).write_text("mine\n")
    res = cli("fit", str(ctx.dir / "data.npz"), "--npz", "--out", str(tmp_path / out))
    assert res.exit_code == 2, res.output
    import re

    assert re.search(match, one_line(res.output)), res.output
    assert (tmp_path / "a_file").read_text() == "mine\n"  # the user's files are untouched
    assert (tmp_path / "fitted/model.npz").read_text() == "mine\n"


@pytest.mark.parametrize("command", [["config", "show"], ["run"]])
def test_a_seed_beyond_32_bits_is_a_usage_error(command: list[str]) -> None:
    res = cli(*command, "--seed", str(2**70))
    assert res.exit_code == 2
    assert "--seed" in res.output and "4294967295" in res.output
    assert "Traceback" not in res.output and "OverflowError" not in res.output


def test_data_options_seed_at_the_cli_is_a_config_error() -> None:
    res = cli("config", "show", "--set", "data.options.seed=3")
    assert res.exit_code == 2
    assert "data.options cannot set 'seed'" in one_line(res.output)


def test_plant_options_set_without_a_plant_section_apply_to_the_default_plant(
    tmp_path: Path,
) -> None:
    cfg_file = write(tmp_path / "c.yaml", "steps: 50\n")
    cfg, _ = load_config(cfg_file, overrides=["plant.options.noise_std=0.01"])
    assert (cfg.plant.name, cfg.plant.options) == ("ring4_siso", {"noise_std": 0.01})
    cfg, _ = load_config(cfg_file, overrides=["plant.file=mine.py", "plant.options.k=2"])
    assert (cfg.plant.name, cfg.plant.file, cfg.plant.options) == (None, "mine.py", {"k": 2})
    cfg, _ = load_config(cfg_file, overrides=["plant.name=ring3_mimo"])
    assert cfg.plant.name == "ring3_mimo"
    with pytest.raises(ConfigError, match="give exactly one of 'name'"):
        load_config(cfg_file, overrides=["plant.name=ring4_siso", "plant.file=mine.py"])
    # a config with a plant: section is changed only where --set says
    cfg, _ = load_config(write(tmp_path / "d.yaml", "plant: {file: p.py}\n"),
                         overrides=["plant.options.k=1"])  # fmt: skip
    assert (cfg.plant.name, cfg.plant.file, cfg.plant.options) == (None, "p.py", {"k": 1})


def test_integers_that_are_integers_still_load(tmp_path: Path) -> None:
    cfg, _ = load_config(write(tmp_path / "c.yaml", "steps: 50\nseed: 4294967295\n"
                                                    "model: {hidden: [3, 2]}\n"))  # fmt: skip
    assert (cfg.steps, cfg.seed, cfg.model.hidden) == (50, 2**32 - 1, [3, 2])
    assert load_config(None, overrides=["steps=7"])[0].steps == 7


def test_fit_refuses_a_graph_file_with_a_fractional_agent_count(
    ctx: types.SimpleNamespace, tmp_path: Path
) -> None:
    gfile = write(tmp_path / "g.json", '{"n_agents": 2.9, "edges": [[0, 1], [1, 2], [2, 0]]}')
    res = cli("fit", str(ctx.dir / "data.csv"), "--csv", "--graph", str(gfile),
              "--out", str(tmp_path / "m"))  # fmt: skip
    assert res.exit_code == 2, res.output
    assert "n_agents must be an integer >= 1; got 2.9" in one_line(res.output)
    assert not (tmp_path / "m").exists()


def test_the_metrics_table_shows_names_and_statuses_as_they_are() -> None:
    import io

    from rich.console import Console

    from iddc._cli_display import print_table

    overall = {"steady_rmse": 0.1, "rmse": 0.2, "max_abs_error": 0.3, "convergence_step": 4,
               "effort": 1.0}  # fmt: skip
    buf = io.StringIO()
    print_table({"[red]p[/red]": {"overall": overall, "status": "[/x] [nan]"}},
                Console(file=buf, width=200))  # fmt: skip
    text = buf.getvalue()
    assert "[red]p[/red]" in text and "[/x] [nan]" in text


@pytest.mark.parametrize("lags", ["2", "2,0", "a,b", "1,2,3", "-1,1"])
def test_fit_refuses_bad_lags_before_fitting(
    ctx: types.SimpleNamespace, tmp_path: Path, lags: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    import iddc.model

    def no_fit(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("fit ran before --lags was checked")

    monkeypatch.setattr(iddc.model, "fit", no_fit)
    res = cli("fit", str(ctx.dir / "data.npz"), "--npz", "--out", str(tmp_path / "m"),
              "--lags", lags)  # fmt: skip
    assert res.exit_code == 2, res.output
    assert f"--lags must be two integers >= 1 as NY,NU (e.g. 2,2); got {lags!r}" in one_line(
        res.output
    )
