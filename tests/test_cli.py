"""The command line and run folders, tried as a user would."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

from iddc._errors import ConfigError
from iddc.cli import app
from iddc.config import load_config, load_plant
from iddc.runs import run_pipeline

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()
PNG = b"\x89PNG\r\n\x1a\n"

# The default run's horizon and network (its closed loops are compiled already: the
# JAX cache it wrote, conftest.py) on a short, quickly fitted record; PNG figures only:
# every rerun below redraws them, and SVG output (half of the drawing time) is checked
# on the default run (test_figures_are_valid_pngs_and_svgs)
SMALL = """
name: small
steps: 200
data: {steps: 600}
model: {epochs: 20, hidden: [64, 64]}
controllers:
  - {kind: iddottc, label: paper}
  - {kind: feedforward}
  - {kind: oracle}
figures: [png]
"""


def write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """The README's run command, exactly, in a fresh folder (a subprocess)."""
    cwd = tmp_path_factory.mktemp("readme")
    proc = subprocess.run(  # (the run's JAX cache, conftest.py)
        [sys.executable, "-m", "iddc.cli", "run"], cwd=cwd, capture_output=True,
        text=True, timeout=600,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    runs = list((cwd / "runs").iterdir())
    assert len(runs) == 1 and runs[0].name.startswith("ring4-")
    return runs[0], proc


def test_default_run_leaves_a_complete_run_folder(default_run):
    folder, proc = default_run
    assert "closed-loop tracking" in proc.stdout and "paper" in proc.stdout
    for rel in ("config.yaml", "dataset.npz", "model.npz", "metrics.json", "report.html",
                "stages.json", "monitor/paper.json"):  # fmt: skip
        assert (folder / rel).is_file(), rel
    metrics = json.loads((folder / "metrics.json").read_text())
    assert set(metrics) == {
        "paper", "plus", "feedforward", "one_step", "mpc", "mfac", "pid", "oracle"
    }  # fmt: skip
    # the peers are tuned (on the tuning seed), and say with what
    for name in ("mfac", "pid", "one_step", "mpc"):
        tuning = json.loads((folder / "tuning" / f"{name}.json").read_text())
        assert tuning["score"] <= tuning["default"] and tuning["seed"] != 0
        assert metrics[name]["tuned_options"] == tuning["best"]
    for name in metrics:
        assert (folder / "trajectories" / f"{name}.npz").is_file()
    # the paper's controller tracks the reference
    assert metrics["paper"]["status"] == "SUCCESS"
    assert metrics["paper"]["overall"]["steady_rmse"] < 0.05


def test_figures_are_valid_pngs_and_svgs(default_run):
    folder, _ = default_run
    pngs = sorted((folder / "figures").glob("*.png"))
    names = {p.stem for p in pngs}
    assert {"outputs", "error_norm", "inputs", "graph", "gains_paper", "monitor_paper"} <= names
    for p in pngs:
        data = p.read_bytes()
        assert data[:8] == PNG and len(data) > 5000, p
        svg = p.with_suffix(".svg").read_text()
        assert "<svg" in svg


def test_report_holds_metrics_table_and_every_figure(default_run):
    folder, _ = default_run
    html = (folder / "report.html").read_text()
    n_png = len(list((folder / "figures").glob("*.png")))
    assert html.count("data:image/png;base64,") == n_png
    metrics = json.loads((folder / "metrics.json").read_text())
    assert "<table" in html
    for name in metrics:
        assert name in html
    assert "http://" not in html and "https://" not in html  # self-contained


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """SMALL run once, in-process, into a fresh folder: (its config file, the folder,
    the first run's result). Tests copy the folder before changing anything in it."""
    root = tmp_path_factory.mktemp("small")
    cfg = write(root / "small.yaml", SMALL)
    config, base = load_config(cfg)
    first = run_pipeline(config, base, root / "run")
    return cfg, root / "run", first


def _copy_run(small_run, tmp_path: Path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(small_run[1], out)
    return out


def test_rerun_reuses_every_stage_and_a_change_redoes_only_what_depends_on_it(
    tmp_path, small_run
):
    cfg, _, first = small_run
    out = _copy_run(small_run, tmp_path)
    config, base = load_config(cfg)
    assert first.reused == []  # the first run, into a fresh folder, computed everything
    again = run_pipeline(config, base, out)
    assert again.redone == [] and "data" in again.reused and "report" in again.reused
    assert again.metrics["paper"]["overall"] == first.metrics["paper"]["overall"]
    changed, _ = load_config(cfg, overrides=["controllers[0].beta=0.9"])
    third = run_pipeline(changed, base, out)
    assert "control:paper" in third.redone and "monitor:paper" in third.redone
    assert {"data", "model", "control:feedforward", "control:oracle"} <= set(third.reused)
    # another data set of the same size (another excitation amplitude): what depends on
    # it is redone (the model fit with the compiled training epoch of the first fit)
    other_data, _ = load_config(cfg, overrides=["data.amplitude=0.8"])
    fourth = run_pipeline(other_data, base, out)
    assert {"data", "model", "control:paper", "control:feedforward"} <= set(fourth.redone)
    assert "control:oracle" in fourth.reused  # the oracle does not use the model


def test_a_stage_killed_before_it_finished_is_redone(tmp_path, small_run):
    cfg = small_run[0]
    config, base = load_config(cfg)
    out = _copy_run(small_run, tmp_path)  # a finished run folder
    (out / "model.npz").unlink()  # as if killed before the model was written
    res = run_pipeline(config, base, out)
    assert "model" in res.redone and "data" in res.reused
    assert not list(out.rglob("*.tmp"))


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("steps: 100\nstepz: 3\n", r":2: stepz: unknown key"),
        ("data:\n  steps: many\n", r":2: data\.steps: .*integer"),
        ("model:\n  epochs: 0\n", r":2: model\.epochs: .*greater than or equal to 1"),
        ("controllers:\n  - kind: pidd\n", r":2: controllers\[0\]\.kind: .*'iddottc'"),
        ("plant: {name: ring4_siso, file: x.py}\n", "exactly one of 'name'"),
        ("name: 'bad name!'\n", r"name: String should match"),
    ],
)
def test_config_errors_name_key_path_and_line(tmp_path, text, match):
    cfg = write(tmp_path / "bad.yaml", text)
    with pytest.raises(ConfigError, match=match):
        load_config(cfg)


def test_missing_plant_file_and_factory_errors(tmp_path):
    cfg = write(tmp_path / "c.yaml", "plant: {file: nope.py}\n")
    config, base = load_config(cfg)
    with pytest.raises(ConfigError, match=r"no such plant file: .*nope\.py"):
        load_plant(config.plant, base)
    write(tmp_path / "p.py", "def other():\n    return 1\n\ndef make_plant():\n    return 42\n")
    config, base = load_config(write(tmp_path / "c2.yaml", "plant: {file: p.py, factory: mk}\n"))
    found = r"has no function 'mk'; callables found: \['make_plant', 'other'\]"
    with pytest.raises(ConfigError, match=found):
        load_plant(config.plant, base)
    config, base = load_config(write(tmp_path / "c3.yaml", "plant: {file: p.py}\n"))
    with pytest.raises(ConfigError, match=r"returned int; expected an iddc\.Plant"):
        load_plant(config.plant, base)


def test_bad_controller_option_is_a_config_error(tmp_path):
    cfg = write(tmp_path / "c.yaml", SMALL.replace("label: paper}", "label: paper, gamma: 2}"))
    config, base = load_config(cfg)
    with pytest.raises(ConfigError, match=r"controllers\[0\] \(paper\).*gamma"):
        run_pipeline(config, base, tmp_path / "run")


def test_cli_errors_are_one_line_with_exit_code_2(tmp_path):
    cfg = write(tmp_path / "bad.yaml", "steps: -3\n")
    res = runner.invoke(app, ["config", "show", str(cfg)])
    assert res.exit_code == 2
    assert "steps" in res.output and "Traceback" not in res.output


def test_config_show_prints_resolved_defaults_and_overrides():
    res = runner.invoke(app, ["config", "show", "--set", "steps=123", "--seed", "4"])
    assert res.exit_code == 0, res.output
    assert re.search(r"^steps: 123$", res.output, re.M)
    assert re.search(r"^seed: 4$", res.output, re.M)
    assert "kind: iddottc" in res.output and "ring4_siso" in res.output


def test_list_shows_plants_controllers_signals():
    res = runner.invoke(app, ["list", "--json"])
    assert res.exit_code == 0
    data = json.loads(res.output)
    assert "ring4_siso" in data["plants"] and "iddottc" in data["controllers"]
    book = data["plants"]["mfac_book_5_2"]  # the literature's plants are listed too
    assert (book["n_agents"], book["n"], book["m"]) == (1, 2, 2)
    assert book["description"].startswith("Hou & Jin (2013) Example 5.2")
    assert "aprbs" in data["signals"]


def test_help_of_every_verb():
    for verb in ([], ["run"], ["config", "show"], ["list"], ["fit"], ["show"], ["plot"], ["bench"]):
        res = runner.invoke(app, [*verb, "--help"])
        assert res.exit_code == 0, verb
        assert "Usage" in res.output


def test_show_plot_and_fit_on_a_small_run(tmp_path, small_run):
    cfg = small_run[0]
    out = _copy_run(small_run, tmp_path)  # `iddc run` finishes it (every stage reused)
    res = runner.invoke(app, ["run", str(cfg), "--out", str(out), "--quiet"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["show", str(out), "--json"])
    assert res.exit_code == 0 and set(json.loads(res.output)) == {"paper", "feedforward", "oracle"}
    (out / "figures" / "outputs.png").unlink()
    res = runner.invoke(app, ["plot", str(out)])
    assert res.exit_code == 0, res.output
    assert (out / "figures" / "outputs.png").read_bytes()[:8] == PNG
    res = runner.invoke(  # SMALL's training: the compiled epoch of its fit is reused
        app, ["fit", str(out / "dataset.npz"), "--npz", "--out", str(tmp_path / "m"),
              "--epochs", "20", "--hidden", "64,64", "--quiet", "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert (tmp_path / "m" / "model.npz").is_file()


def test_fit_from_csv_with_a_graph_file(tmp_path):
    from iddc import benchmarks, excite

    plant = benchmarks.make("ring4_siso")
    excite(plant, 400, seed=0).to_csv(tmp_path / "log.csv")
    (tmp_path / "graph.json").write_text(json.dumps(plant.graph.to_dict()))
    res = runner.invoke(
        app, ["fit", str(tmp_path / "log.csv"), "--csv", "--graph", str(tmp_path / "graph.json"),
              "--out", str(tmp_path / "m"), "--epochs", "5", "--lags", "2,1", "--quiet"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    from iddc import Model

    assert Model.load(tmp_path / "m" / "model.npz").lags == (2, 1)  # a NARX fit of order (2, 1)
    res = runner.invoke(app, ["fit", str(tmp_path / "log.csv"), "--csv", "--out", str(tmp_path)])
    assert res.exit_code == 2 and "needs its graph" in res.output


def test_examples_load(tmp_path):
    for rel in ("ring4_paper.yaml", "coupled_mimo.yaml", "user_plant/config.yaml"):
        config, base = load_config(REPO / "examples" / rel)
        plant = load_plant(config.plant, base)
        assert plant.n_agents >= 3
