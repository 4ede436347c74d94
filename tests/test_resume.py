"""Resumability: ``iddc run`` killed (SIGTERM, SIGKILL) inside different stages.

One folder is run to completion without interruption (first, so that the killed runs
load its compiled programs from the JAX cache instead of compiling them a second
time beside it). A second folder is started six
times and killed each time once ``stages.json`` records a further stage (so the kill
lands in the stage after it), alternating SIGTERM and SIGKILL; a seventh start runs to
the end. After every kill, each file a completed stage recorded exists, opens, and has
its recorded SHA-256; a rerun rewrites none of them; and the finished folder's
``metrics.json`` equals the uninterrupted run's, byte for byte.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from iddc import Dataset, Model, Trajectory

SMALL = """\
name: small
steps: 40
data: {steps: 600}
model: {epochs: 20, hidden: [16]}
figures: [png]
controllers:
  - {kind: iddottc, label: paper}
  - {kind: feedforward}
  - {kind: oracle}
"""

# (kill once this stage is recorded -- None: as soon as the run has started, signal)
KILLS = [
    (None, signal.SIGTERM),  # inside "data"
    ("data", signal.SIGKILL),  # inside "model"
    ("model", signal.SIGTERM),  # inside "control:paper"
    ("control:paper", signal.SIGKILL),  # inside "monitor:paper"
    ("control:feedforward", signal.SIGTERM),  # inside "control:oracle"
    ("control:oracle", signal.SIGKILL),  # inside "figures"
]


def _env(cache: Path) -> dict[str, str]:
    return {**os.environ, "IDDC_JAX_CACHE": str(cache), "JAX_PLATFORMS": "cpu"}


def _command(cfg: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "iddc.cli", "run", str(cfg), "--out", str(out), *extra]


def _stages(folder: Path) -> dict:
    try:
        return json.loads((folder / "stages.json").read_text())
    except (OSError, ValueError):
        return {}


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _check_folder(folder: Path) -> dict[str, tuple[int, int]]:
    """Every recorded file exists, opens and matches its recorded sum; every npz and json
    in the folder opens (nothing half-written). Returns each recorded file's stat."""
    stamps = {}
    for stage, rec in _stages(folder).items():
        for rel in rec["files"]:
            path = folder / rel
            assert path.is_file(), (stage, rel)
            assert rec["sha256"][rel] == _sha(path), (stage, rel)
            st = path.stat()
            stamps[rel] = (st.st_mtime_ns, st.st_size)
    for path in folder.rglob("*"):
        if path.name.endswith(".tmp") or not path.is_file():
            continue
        if path.name == "dataset.npz":
            Dataset.load(path)
        elif path.name == "model.npz":
            Model.load(path)
        elif path.suffix == ".npz":
            Trajectory.load(path)
        elif path.suffix == ".json":
            json.loads(path.read_text())
        elif path.suffix == ".png":
            assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    return stamps


def _run_and_kill(cfg: Path, out: Path, cache: Path, after: str | None, sig: int) -> int:
    before = set(_stages(out))
    proc = subprocess.Popen(_command(cfg, out, "--quiet"), env=_env(cache),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)  # fmt: skip
    deadline = time.monotonic() + 300
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            started = (out / "iddc-run.json").is_file() if after is None else after in _stages(out)
            if started and (after is None or after not in before):
                proc.send_signal(sig)
                break
            time.sleep(0.005)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:  # pragma: no cover - a hung child
            proc.kill()
            proc.wait()
        proc.stderr.close()
    return proc.returncode


@pytest.fixture(scope="module")
def cache() -> Path:
    return Path(os.environ["IDDC_JAX_CACHE"])  # the run's cache (conftest.py)


def test_killed_runs_resume_and_end_with_the_uninterrupted_metrics(
    tmp_path: Path, cache: Path
) -> None:
    cfg = tmp_path / "small.yaml"
    cfg.write_text(SMALL)
    whole = tmp_path / "whole"
    # the uninterrupted run, in its own process, first: it shares nothing with the
    # killed runs but the compilation cache (which it fills for them)
    whole_proc = subprocess.run(_command(cfg, whole, "--quiet"), env=_env(cache),
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                text=True, timeout=1200)  # fmt: skip
    assert whole_proc.returncode == 0, whole_proc.stderr[-3000:]
    out = tmp_path / "killed"
    log = []
    for after, sig in KILLS:
        stamps = _check_folder(out) if out.exists() else {}
        rc = _run_and_kill(cfg, out, cache, after, sig)
        assert rc == -sig, (after, sig, rc)  # killed by the signal, not finished
        done = list(_stages(out))
        log.append((after, signal.Signals(sig).name, done))
        assert after is None or after in done
        assert "report" not in done
        new = _check_folder(out)
        for rel, stamp in stamps.items():  # the rerun reused every completed stage
            assert new.get(rel) == stamp, (after, rel)

    stamps = _check_folder(out)
    proc = subprocess.run(_command(cfg, out, "--json"), env=_env(cache), capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout)
    assert set(result["reused"]) >= {"data", "model", "control:paper", "monitor:paper",
                                     "control:feedforward", "control:oracle"}, log  # fmt: skip
    final = _check_folder(out)
    for rel, stamp in stamps.items():
        assert final[rel] == stamp, rel
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    assert (out / "metrics.json").read_bytes() == (whole / "metrics.json").read_bytes()
    for name in ("paper", "feedforward", "oracle"):
        a = Trajectory.load(whole / "trajectories" / f"{name}.npz")
        b = Trajectory.load(out / "trajectories" / f"{name}.npz")
        for field in ("Y", "Y_measured", "U", "held"):
            assert getattr(a, field).tobytes() == getattr(b, field).tobytes(), (name, field)
    assert set(_stages(out)) == set(_stages(whole))
    assert (out / "report.html").is_file()
    np.testing.assert_array_equal(Dataset.load(out / "dataset.npz").Y,
                                  Dataset.load(whole / "dataset.npz").Y)  # fmt: skip


def test_a_damaged_stage_file_is_redone_not_read(tmp_path: Path, cache: Path) -> None:
    """A recorded file whose content no longer matches its sum (damaged by hand, a full
    disk, a foreign tool) is recomputed; stale temporaries are removed."""
    from iddc.config import load_config
    from iddc.runs import run_pipeline

    cfg_path = tmp_path / "small.yaml"
    cfg_path.write_text(SMALL.replace("figures: [png]\n", "")
                        .replace("controllers:\n  - {kind: iddottc, label: paper}\n"
                                      "  - {kind: feedforward}\n", "controllers:\n")
                        + "figures: []\n")  # fmt: skip
    cfg, base = load_config(cfg_path)
    out = tmp_path / "run"
    first = run_pipeline(cfg, base, out)
    traj = out / "trajectories" / "oracle.npz"
    traj.write_bytes(traj.read_bytes()[:100])  # truncated behind iddc's back
    (out / ".dataset.npz.x1y2.tmp").write_bytes(b"half")  # as left by a SIGKILL
    (out / "trajectories" / ".oracle.npz.abc.tmp").write_bytes(b"half")
    again = run_pipeline(cfg, base, out)
    assert "control:oracle" in again.redone and "data" in again.reused
    assert again.metrics == first.metrics
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
