"""Agents as processes over eclipse-zenoh, all on 127.0.0.1.

The step-level tests check the decentralisation claim itself (row i of an agent's
step depends only on its own and its neighbours' data, and equals the batched
controller's row); the deployment tests start a real zenoh router and real agent
processes (`iddc agent`) through `iddc.deploy.deploy` and compare with the
single-process run. Every process started is ended by the launcher's `finally`;
each test also has a hard time limit so a hang fails instead of blocking CI.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import iddc
from iddc import benchmarks
from iddc.control._base import Observation
from iddc.deploy import messages as msg
from iddc.deploy._step import agent_step, own_prediction

pytestmark = pytest.mark.float64

REPO = Path(__file__).resolve().parents[1]

CONFIG = """
name: dep
steps: {steps}
data: {{steps: 600}}
model: {{hidden: [16], epochs: 20}}
monitor: false
figures: [png]
controllers:
  - {{kind: iddottc, label: local, norm: local, dtype: float64}}
deploy: {{timeout: {timeout}, start_timeout: 240}}
"""


# --------------------------------------------------------------- checkpoints
def test_a_checkpoint_restores_state_carry_and_record_exactly(tmp_path):
    """Written packed (one array per dtype and an index), read back by name: every
    state leaf, carried array and record row as it was, dtypes included; a damaged
    index is a DataError naming the file, and restore then starts afresh (None)."""
    from typing import NamedTuple

    from iddc import DataError
    from iddc.deploy._agent_state import (
        AgentRecord,
        Carry,
        read_checkpoint,
        restore,
        write_checkpoint,
    )

    class State(NamedTuple):
        k: jax.Array
        gain: jax.Array
        frozen: jax.Array

    state = State(jnp.asarray(7, jnp.int32), jnp.arange(12.0).reshape(3, 2, 2),
                  jnp.asarray([True, False, True]))  # fmt: skip
    rec = AgentRecord(6, 3, 1, 1)
    rec.measured(2, np.array([0.25]), np.array([0.5]), False, True, False, 0.0)
    rec.controlled(2, np.array([-0.75]), np.array([0, 1, 3], np.int8), 1e-3, 2e-3, 4e-3)
    rec.diagnostics(2, {"gain_norm": np.array([1.5, 2.5, 3.5]), "total": 9.0}, 1)
    carry = Carry(np.array([[0.1], [0.2], [0.3]]), 1, 1)
    carry.pred_next, carry.subst = np.array([0.4]), np.array([0, 2, 0], np.int8)
    path = tmp_path / "agent-1.ckpt.npz"
    write_checkpoint(path, state, carry, 2, 3, rec)

    arrays, meta = read_checkpoint(path)
    assert meta["k_last"] == 2 and meta["incarnation"] == 3
    assert arrays["u"].dtype == np.float64 and arrays["subst"].dtype == np.int8
    back = AgentRecord(6, 3, 1, 1)
    got, c, k_last, incarnation = restore(path, state, back)
    assert (k_last, incarnation) == (2, 3)
    for a, b in zip(got, state, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    for key, value in rec.arr.items():
        np.testing.assert_array_equal(back.arr[key], value, err_msg=key)
        assert back.arr[key].dtype == value.dtype, key
    np.testing.assert_array_equal(back.diag["gain_norm"], rec.diag["gain_norm"])
    assert back.diag["gain_norm"][2] == 2.5
    np.testing.assert_array_equal(c.view_y, carry.view_y)
    np.testing.assert_array_equal(c.pred_next, [0.4])
    assert c.prev_view is None and c.substituted

    # the index no longer matches its packs: refused by name, and restore starts afresh
    from iddc._io import atomic_write_npz, read_npz

    packed, meta = read_npz(path)
    index = json.loads(meta["packed"])
    index["arrays"][0][3] = 10**6  # an offset past the end of its pack
    atomic_write_npz(path, packed, {**meta, "packed": json.dumps(index)})
    with pytest.raises(DataError, match=r"agent-1\.ckpt\.npz: corrupt checkpoint index"):
        read_checkpoint(path)
    assert restore(path, state, AgentRecord(6, 3, 1, 1)) is None


# ------------------------------------------------------------------ messages
def test_messages_round_trip_and_reject_garbage():
    data = msg.encode(msg.STEP, 3, 17, [0.5, -1.0], [0.25, 0.0], flags=msg.HELD, sent=123.5)
    assert len(data) == 32 + 4 * 8 and data[:6] == b"IDDC\x02\x03"
    m = msg.decode(data, msg.STEP)
    assert (m.kind, m.agent, m.step, m.flags, m.sent) == (msg.STEP, 3, 17, msg.HELD, 123.5)
    y, y_hat = m.split(2, 2)
    np.testing.assert_array_equal(y, [0.5, -1.0])
    np.testing.assert_array_equal(y_hat, [0.25, 0.0])
    with pytest.raises(ValueError, match="carries 4 values; expected 3"):
        m.split(2, 1)
    for bad in (b"", b"XXXX" + data[4:], data[:-8]):
        with pytest.raises(ValueError):
            msg.decode(bad)
    with pytest.raises(ValueError, match="expected a input message"):
        msg.decode(data, msg.INPUT)
    assert msg.key_plant("r1", 4) == "iddc/r1/plant/4/y"
    assert msg.key_u("r1", 0) == "iddc/r1/agent/0/u"
    with pytest.raises(ValueError, match="loopback"):
        msg.zenoh_config("client", "tcp/10.0.0.1:7447")


def test_external_plant_example_speaks_the_same_layout():
    """examples/external_plant.py (no iddc import) packs what iddc decodes, and its
    NumPy ring4_siso is the benchmark's step to rounding."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("ext", REPO / "examples" / "external_plant.py")
    ext = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ext)
    m = msg.decode(ext.encode(ext.MEASUREMENT, 2, 5, np.array([0.5, 0.25]), ext.INPUT_HELD))
    assert (m.kind, m.agent, m.step, m.flags) == (msg.MEASUREMENT, 2, 5, msg.INPUT_HELD)
    assert ext.decode(msg.encode(msg.INPUT, 1, 9, [0.75], sent=1.0))[:3] == (msg.INPUT, 1, 9)
    plant = benchmarks.make("ring4_siso")
    rng = np.random.default_rng(0)
    Y, U = rng.normal(size=(4, 1)), rng.uniform(-1.5, 1.5, size=(4, 1))
    np.testing.assert_allclose(ext.plant_step(Y, U), np.asarray(plant.step(Y, U)), atol=1e-15)
    src = (REPO / "examples" / "external_plant.py").read_text()
    assert "import iddc" not in src and "from iddc" not in src


def test_lagged_plant_is_refused_by_the_world():
    from iddc.deploy.world import check_world_plant

    lagged = iddc.Plant(iddc.Graph.ring_with_chords(4), 1, 1,
                        lambda Yw, Uw: 0.5 * Yw[0] + 0.1 * Yw[1] + Uw[0], lags=(2, 1),
                        u_bounds=(-1, 1))  # fmt: skip
    with pytest.raises(iddc.ConfigError, match=r"lags \(2, 1\).*first-order"):
        check_world_plant(lagged)
    check_world_plant(benchmarks.make("ring4_siso"))


# ------------------------------------------------------- the agent's step
@pytest.fixture(scope="module")
def exact_loop():
    """States of the batched controller along a closed loop with the exact model."""
    import equinox as eqx

    name, steps = "ring4_siso", 12
    plant = benchmarks.make(name)
    ref = benchmarks.default_reference(name, steps)
    ctrl = iddc.IDDOTTC(plant, norm="local", c=-0.3, dtype="float64")
    y = np.asarray(plant.y0, float)
    state = ctrl.init(jnp.asarray(ref), jnp.asarray(y))
    out = []
    step = eqx.filter_jit(lambda c, s, o: c.step(s, o))
    for k in range(steps):
        obs = Observation(jnp.asarray(k, jnp.int32), jnp.asarray(y), jnp.ones(4, bool))
        u, new = step(ctrl, state, obs)
        out.append((state, obs, u, new))
        y = np.asarray(plant.step(jnp.asarray(y), u))
        state = new
    return plant, ctrl, out


def test_agent_step_equals_batched_step_row_by_row(exact_loop):
    _, ctrl, loop = exact_loop
    for state, obs, u, new in loop:
        for i in range(4):
            own = np.eye(4, dtype=bool)[i]
            ua, sa, _ = agent_step(ctrl, state, obs, jnp.asarray(own), new.diagnostics.y_hat)
            np.testing.assert_allclose(np.asarray(ua)[i], np.asarray(u)[i], rtol=0, atol=1e-12)
            np.testing.assert_allclose(np.asarray(sa.b_prev)[i], np.asarray(new.b_prev)[i],
                                       rtol=0, atol=1e-12)  # fmt: skip
            pred = own_prediction(ctrl, state, obs.y)
            np.testing.assert_allclose(np.asarray(pred)[i], np.asarray(new.diagnostics.y_hat)[i],
                                       atol=1e-12)  # fmt: skip


def test_agent_row_ignores_data_outside_its_neighbourhood(exact_loop):
    """Garbage in every row outside S_i = {i} ∪ N_i (state, measurement, heard
    predictions) leaves row i of the input and of the next state unchanged."""
    plant, ctrl, loop = exact_loop
    rng = np.random.default_rng(0)
    for state, obs, _, new in loop[1:]:
        for i in range(4):
            support = [i, *plant.graph.neighbours(i)]
            outside = np.ones(4, bool)
            outside[support] = False
            if not outside.any():
                continue
            own = jnp.asarray(np.eye(4, dtype=bool)[i])

            def spoil(x, outside=outside):
                x = np.array(x)
                if x.ndim >= 1 and x.shape[0] == 4:
                    x[outside] = rng.normal(size=x[outside].shape) if x.dtype != bool else True
                elif x.ndim >= 2 and x.shape[1] == 4:  # (T, N, ...) reference and Û*
                    x[:, outside] = rng.normal(size=x[:, outside].shape)
                return jnp.asarray(x)

            bad_state = jax.tree_util.tree_map(spoil, state)._replace(k=state.k)
            bad_obs = Observation(obs.k, spoil(obs.y), obs.valid)
            ua, sa, _ = agent_step(ctrl, state, obs, own, new.diagnostics.y_hat)
            ub, sb, _ = agent_step(ctrl, bad_state, bad_obs, own, spoil(new.diagnostics.y_hat))
            np.testing.assert_array_equal(np.asarray(ub)[i], np.asarray(ua)[i])
            for f in ("u_prev", "b_prev", "g_prev", "e_prev", "diagnostics.y_hat"):
                part_b, part_a = sb, sa
                for name in f.split("."):
                    part_b, part_a = getattr(part_b, name), getattr(part_a, name)
                np.testing.assert_array_equal(np.asarray(part_b)[i], np.asarray(part_a)[i])


def test_missing_neighbour_values_are_substituted_best_first(exact_loop):
    """Agent 0 hears agents 2 and 3. A step message wins; without it the neighbour's
    broadcast prediction; without that the model's f̂_j(y(k−1), φ(k−1), u_j(k−1));
    with no input ever heard, the last value. Each flagged by its kind."""
    from types import SimpleNamespace

    from iddc.deploy._agent_state import Carry
    from iddc.deploy.agent import Agent

    _, ctrl, _ = exact_loop
    me = SimpleNamespace(n=1, m=1, N=4, nb=(2, 3), ctrl=ctrl, dtype=np.dtype("float64"))
    c = Carry(np.zeros((4, 1)), 0, 1)
    c.prev_view = np.array([[0.1], [0.2], [0.3], [0.4]])  # y(k−1) as agent 0 knows it
    c.view_y[3] = 0.7  # the last value heard from agent 3
    step = {2: msg.decode(msg.encode(msg.STEP, 2, 5, [0.5], [0.45], sent=0.0))}
    pred = {3: msg.decode(msg.encode(msg.PREDICTION, 3, 5, [0.33], [0.2], sent=0.0))}
    valid = Agent._fill(me, c, 5, step, pred)
    assert c.view_y[2, 0] == 0.5 and c.heard[2, 0] == 0.45 and c.subst[2] == 0
    assert c.view_y[3, 0] == c.heard[3, 0] == 0.33 and c.subst[3] == 1
    assert valid[2] and not valid[3]
    # agent 3's messages lost; its u(k−1) = 0.2 known from the last prediction
    Agent._fill(me, c, 6, {2: step[2]}, {})
    # by hand (the exact model is the plant): y_3(k) = a tanh(0.4) + b tanh(y_2 = 0.3)
    # + g (1 + 0.3 tanh²(0.4)) u_3, ring4_siso's a, b, g of agent 3
    t = np.tanh(0.4)
    f3 = 0.55 * t + 0.2 * np.tanh(0.3) + 0.9 * (1 + 0.3 * t**2) * 0.2
    assert c.subst[3] == 2 and abs(c.view_y[3, 0] - f3) < 1e-12, (c.view_y[3, 0], f3)
    fresh = Carry(np.zeros((4, 1)), 0, 1)
    fresh.view_y[3] = 0.7
    Agent._fill(me, fresh, 1, {}, {})
    assert list(fresh.subst[[2, 3]]) == [3, 3] and fresh.view_y[3, 0] == 0.7


def test_the_last_measurement_is_waited_for_when_the_plants_done_overtakes_it():
    """Zenoh orders one key's messages, not two keys': the plant's "done" (steps = 7)
    can arrive before its step-7 measurement. The agent waits for that measurement
    (it ran step 7 in the plant), but not for one the plant never sent, nor forever."""
    import threading
    import time
    from types import SimpleNamespace

    from iddc.deploy.agent import _FINAL_GRACE, _Inbox

    def sample(data: bytes):
        return SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data))

    def measurement(k: int):
        return sample(msg.encode(msg.MEASUREMENT, 0, k, [0.1], [0.0], sent=0.0))

    inbox = _Inbox((), 0.0, np.random.default_rng(0))
    inbox.on_measurement(measurement(6))
    assert inbox.next_measurement(5, 1.0).step == 6
    inbox.on_plant_done(sample(json.dumps({"steps": 7}).encode()))
    assert not inbox.finished(6) and inbox.finished(7)
    later = threading.Timer(0.2, inbox.on_measurement, args=(measurement(7),))
    later.start()
    t0 = time.perf_counter()
    got = inbox.next_measurement(6, 5.0)  # before: None at once (the plant is done)
    assert got is not None and got.step == 7 and time.perf_counter() - t0 < 2.0
    later.join()
    # a measurement that never comes: given up after the grace period, not the timeout
    lost = _Inbox((), 0.0, np.random.default_rng(0))
    lost.on_plant_done(sample(json.dumps({"steps": 3}).encode()))
    t0 = time.perf_counter()
    assert lost.next_measurement(2, 30.0) is None
    assert _FINAL_GRACE <= time.perf_counter() - t0 < _FINAL_GRACE + 1.0
    assert lost.finished(2)
    # a "done" that does not say its steps: nothing more is waited for
    bare = _Inbox((), 0.0, np.random.default_rng(0))
    bare.on_plant_done(sample(b"garbage"))
    assert bare.finished(0) and bare.next_measurement(0, 30.0) is None


def test_global_norm_is_refused():
    from iddc.deploy._config import load_deploy

    cfg = REPO / "examples" / "deploy.yaml"
    with pytest.raises(iddc.ConfigError, match="norm: local"):
        load_deploy(cfg, overrides=["controllers[0].norm=global"])


# -------------------------------------------------------------- deployments
@pytest.fixture(scope="module")
def deploy_env(tmp_path_factory):
    """One folder for the deployments. Every deployment below runs the same config but
    for its ``deploy:`` section (same ``STEPS``), so the data, the model, the
    single-process run and its figures are computed once (the later deployments reuse
    those stages) and the agents' programs (their shapes follow ``steps``) are compiled
    once: later agents load them from the run's JAX cache (conftest.py)."""
    root = tmp_path_factory.mktemp("deploy")
    mp = pytest.MonkeyPatch()
    mp.setenv("JAX_PLATFORMS", "cpu")
    yield root
    mp.undo()


@pytest.fixture
def hard_timeout():
    """``hard_timeout(s)``: raise TimeoutError in the test after s seconds (SIGALRM), so a
    hang fails the test; the launcher's ``finally`` then ends every process it started."""

    def handler(signum, frame):
        raise TimeoutError("the deployment test ran past its time limit")

    old = signal.signal(signal.SIGALRM, handler)
    yield lambda seconds: signal.alarm(int(seconds))
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


#: the length of every deployment here: one length, so that they share the run
#: folder's stages and the compiled programs (deploy_env)
STEPS = 40

#: the neighbour-message timeout (s) of the deployments without faults, which must
#: equal the single-process run: long, so that a machine loaded by the other test
#: worker cannot turn a slow message into a substitution (once seen with 5 s)
NO_FAULT_TIMEOUT = 30.0


def _config(root: Path, steps: int, timeout: float) -> Path:
    path = root / f"dep-{steps}-{timeout:g}.yaml"
    path.write_text(textwrap.dedent(CONFIG.format(steps=steps, timeout=timeout)))
    return path


def test_four_agent_processes_reproduce_the_single_process_run(deploy_env, hard_timeout):
    hard_timeout(400)
    from iddc.deploy import deploy

    cfg = _config(deploy_env, STEPS, NO_FAULT_TIMEOUT)
    res = deploy(cfg, out=deploy_env / "run")
    s = res.summary
    assert s["agents"] == 4 and s["status"] == "SUCCESS", s["message"]
    assert s["held_neighbour_values"] == 0 and s["down_agent_steps"] == 0
    assert s["inputs_held"] == 0 and not s["external_plant"]
    assert s["max_abs_deviation_y"] < 1e-9 and s["max_abs_deviation_u"] < 1e-9, s
    assert set(s["exit_codes"].values()) == {0}
    folder = res.path
    for rel in ("trajectories/local.npz", "trajectories/local-deployed.npz", "model.npz",
                "deploy/summary.json", "report.html", "deploy/agent-3.npz",
                "deploy/world.npz"):  # fmt: skip
        assert (folder / rel).is_file(), rel
    metrics = json.loads((folder / "metrics.json").read_text())
    assert {"local", "local-deployed"} <= set(metrics)
    for key in ("message_latency", "loop_latency"):
        t = s["timing"][key]
        assert t["n"] > 0 and 0 < t["median_ms"] < 1000
        assert t["median_ms"] == float(f"{t['median_ms']:.3g}")  # 3 significant digits
    assert "deployed" in (folder / "report.html").read_text()
    assert "timeline" in (folder / "report.html").read_text()


def test_external_numpy_plant_reproduces_the_single_process_run(deploy_env, hard_timeout):
    """examples/external_plant.py (zenoh and NumPy, no iddc) as the plant of
    ``deploy --external-plant``: equal to the single-process run to 1e-9 (float64)."""
    hard_timeout(400)
    from iddc.deploy import deploy

    port = msg.free_port()
    cfg = _config(deploy_env, STEPS, NO_FAULT_TIMEOUT)
    log = deploy_env / "external_plant.log"
    with open(log, "wb") as fh:
        plant = subprocess.Popen(
            [sys.executable, str(REPO / "examples" / "external_plant.py"), "--connect",
             f"tcp/127.0.0.1:{port}", "--wait", "380"],
            stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        )  # fmt: skip
    try:
        res = deploy(cfg, out=deploy_env / "run",
                     overrides=[f"deploy.port={port}", "deploy.external_plant=true"])  # fmt: skip
        assert plant.wait(timeout=30) == 0, log.read_text()
    finally:
        if plant.poll() is None:
            plant.kill()
            plant.wait()
    s = res.summary
    assert s["status"] == "SUCCESS" and s["external_plant"], s["message"]
    assert not (res.path / "deploy" / "world.npz").exists()
    assert s["held_neighbour_values"] == 0 and s["inputs_held"] == 0
    np.testing.assert_allclose(res.trajectory.Y, res.single.Y, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.trajectory.U, res.single.U, rtol=0, atol=1e-9)


def test_drops_and_a_killed_agent_keep_tracking_bounded(deploy_env, hard_timeout):
    hard_timeout(500)
    from iddc.deploy import deploy

    cfg = _config(deploy_env, STEPS, 0.25)
    res = deploy(cfg, out=deploy_env / "run",
                 overrides=["deploy.drop=0.1", 'deploy.kill=["2@15"]'])  # fmt: skip
    s, traj = res.summary, res.trajectory
    d = traj.diagnostics
    assert s["events"]["killed"][0]["agent"] == 2 and s["events"]["restarted"], s["events"]
    assert not d["down"][:, [0, 1, 3]].any()
    assert s["messages_dropped"] > 0 and s["held_neighbour_values"] > 0
    # a lost step message is replaced by the neighbour's own prediction first
    assert s["substitutions"]["neighbour_prediction"] > 0, s["substitutions"]
    assert traj.status.name == "SUCCESS", traj.message  # every agent reached the last step
    rejoin = np.flatnonzero(d["rejoined"][:, 2])
    assert rejoin.size == 1 and rejoin[0] > 15, rejoin
    held = np.flatnonzero(d["input_held"][:, 2])  # the plant ran on agent 2's last input
    assert held.size and held.min() >= 15 and held.max() <= rejoin[0], held
    assert not d["input_held"][:, [0, 1, 3]].any()
    err = np.abs(traj.error)
    assert np.all(np.isfinite(err)) and err.max() < 3.0  # inside D_y: bounded
    tail = np.sqrt(np.mean(err[-20:] ** 2))
    assert tail < 0.3, tail  # tracking again after the rejoin


def test_latency_benchmark_prints_median_and_p99(tmp_path, deploy_env):
    """The benchmark script runs and prints its table, on the deployments' own config
    at 100 Hz (``--config``: the point is the script and its figures, not the numbers;
    the run folder's stages and the agents' programs are the deployments' above)."""
    out = tmp_path / "lat.json"
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "deploy_latency.py"), "--config",
         str(_config(deploy_env, STEPS, 5.0)), "--rate", "100", "--json", str(out),
         "--out", str(deploy_env / "run")],
        capture_output=True, text=True, timeout=480,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "median" in proc.stdout and "p99" in proc.stdout
    assert "4 agents at 100 Hz, 40 steps, status SUCCESS" in proc.stdout, proc.stdout[-2000:]
    data = json.loads(out.read_text())
    assert data["agents"] == 4 and data["rate_hz"] == 100 and data["steps"] == STEPS
    assert data["timing"]["message_latency"]["median_ms"] > 0
    # the agents ran at the benchmark's rate, not the config's lockstep
    assert data["timing"]["rate_hz"] == 100.0 and data["timing"]["late_fraction"] is not None


def test_cli_refuses_what_cannot_be_deployed(tmp_path):
    from typer.testing import CliRunner

    from iddc.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["deploy", str(REPO / "examples" / "deploy.yaml"), "--out",
                              str(tmp_path / "x"), "--set", "controllers[0].norm=global"])
    assert res.exit_code == 2 and "norm: local" in res.output, res.output
    assert not (tmp_path / "x").exists()  # refused before anything ran
    res = runner.invoke(app, ["agent", str(REPO / "examples" / "deploy.yaml"), "--id", "0",
                              "--out", str(tmp_path)])
    assert res.exit_code == 2 and "session.json" in res.output, res.output
