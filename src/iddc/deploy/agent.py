"""One agent as its own process: ``iddc agent --id i CONFIG --out RUN``.

Agent i runs its controller only; the plant is another process (the simulated
world of :mod:`.world`, or an external plant) and the neighbours are other agents,
all reached through a zenoh router (:mod:`.messages`). The agent is driven by its
plant's measurements. Per sampling step k:

1. receive ``y_i(k)`` and the input ``u_i(k−1)`` the plant applied (a missing or
   non-finite value: the last valid one, flagged ``held``);
2. publish ``(k, y_i(k), ŷ_i(k))`` to its out-neighbours, ``ŷ_i(k) = f̂_i(x_i(k−1))``
   being its own prediction (34), computed at the end of step k − 1;
3. wait for every neighbour's step-k message, at most ``timeout`` seconds (not at
   all for a neighbour already past step k). A message that does not come is
   replaced by the best value there is, flagged by kind in the trajectory
   (:data:`SUBSTITUTIONS`): the neighbour's own prediction ``ŷ_j(k)``, which it
   broadcast at the end of step k − 1 (``pred``); else this agent's model-based
   prediction ``f̂_j(x_j(k−1))`` from what it knows (the rows it does not hear
   taken as the reference); else the last value;
4. run the controller step on its own and its neighbours' rows only
   (:func:`._step.agent_step`), publish ``u_i(k)`` to the plant, then ``ŷ_i(k+1)``
   and ``u_i(k)`` to its out-neighbours.

Restart. Every ``checkpoint_every`` steps (default every step) the agent writes
its controller state and its record to ``deploy/agent-<i>.ckpt.npz`` (temp file +
rename, so a kill never leaves half a file). A restarted agent (``--rejoin``, or
one whose first measurement is past step 0) restores the checkpoint and spends the
first step it hears observing: it publishes its measurement, sends no input (the
plant keeps the held one) and hands its state over to the present, ``y(k−1)`` and
``e(k−1)`` on its rows from what it heard and ``u_i(k−1)`` as the plant reports it
applied; from the next step on it controls again. The steps it missed are flagged
``down``. With ``--standby`` the process compiles, then waits for the launcher's
take-over message before doing that.

At the end it writes ``deploy/agent-<i>.npz``: its rows of the measurement, U, ŷ,
the controller's per-row diagnostics, flags, substitutions and timings.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_write_npz
from . import messages as msg
from ._agent_state import AgentRecord, Carry, restore, write_checkpoint

__all__ = ["RECEIVED", "SUBSTITUTIONS", "Agent", "run_agent"]

#: what stands in a neighbour's column of ``subst``: the kinds of substitution
RECEIVED = 0
SUBSTITUTIONS = {1: "neighbour_prediction", 2: "model_prediction", 3: "last_value"}
_PRUNE = 4  # keep messages of the last few steps only
_FINAL_GRACE = 2.0  # s an agent waits for a last measurement the plant says it sent


class _Inbox:
    """Measurements, neighbour step and prediction messages, from zenoh's threads."""

    def __init__(self, neighbours: tuple[int, ...], drop: float, rng: np.random.Generator):
        self.cond = threading.Condition()
        self.step: dict[int, dict[int, msg.Message]] = {j: {} for j in neighbours}
        self.pred: dict[int, dict[int, msg.Message]] = {j: {} for j in neighbours}
        self.newest = {j: -1 for j in neighbours}
        self.meas: dict[int, msg.Message] = {}
        self.plant_done = False
        self.plant_steps: int | None = None  # the last step the plant said it published
        self.done_at = 0.0
        self.drop, self.rng = drop, rng
        self.dropped = 0
        self.latency: list[tuple[int, int, float]] = []  # (step, from, seconds)

    def _decode(self, sample: Any, kind: int) -> msg.Message | None:
        try:
            return msg.decode(sample.payload.to_bytes(), kind)
        except ValueError:
            return None

    def _lost(self) -> bool:
        if self.drop and self.rng.random() < self.drop:
            self.dropped += 1
            return True
        return False

    def on_step(self, sample: Any) -> None:
        now = time.time()
        m = self._decode(sample, msg.STEP)
        with self.cond:
            if m is None or m.agent not in self.step or self._lost():
                return
            self.step[m.agent][m.step] = m
            self.newest[m.agent] = max(self.newest[m.agent], m.step)
            self.latency.append((m.step, m.agent, now - m.sent))
            self.cond.notify_all()

    def on_pred(self, sample: Any) -> None:
        m = self._decode(sample, msg.PREDICTION)
        with self.cond:
            if m is None or m.agent not in self.pred or self._lost():
                return
            self.pred[m.agent][m.step] = m

    def on_measurement(self, sample: Any) -> None:
        m = self._decode(sample, msg.MEASUREMENT)
        if m is None:
            return
        with self.cond:
            self.meas[m.step] = m
            for s in [s for s in self.meas if s < m.step - _PRUNE]:
                del self.meas[s]
            self.cond.notify_all()

    def on_plant_done(self, sample: Any) -> None:
        try:
            steps = int(json.loads(sample.payload.to_bytes())["steps"])
        except (ValueError, KeyError, TypeError):
            steps = None  # not said: nothing more is waited for
        with self.cond:
            self.plant_done, self.plant_steps = True, steps
            self.done_at = time.perf_counter()
            self.cond.notify_all()

    def finished(self, after: int) -> bool:
        """Whether no measurement past step ``after`` will come: the plant is done and
        has published none later, or it did but that message has not come within
        :data:`_FINAL_GRACE` seconds. Zenoh keeps the order of one key's messages, not
        of two keys': the plant's "done" can overtake its last measurement."""
        if not self.plant_done:
            return False
        if self.plant_steps is None or after >= self.plant_steps:
            return True
        return time.perf_counter() - self.done_at > _FINAL_GRACE

    def next_measurement(self, after: int, timeout: float) -> msg.Message | None:
        """The newest measurement of a step past ``after``, waiting at most ``timeout``."""
        deadline = time.perf_counter() + timeout
        with self.cond:
            while not any(s > after for s in self.meas) and not self.finished(after):
                left = deadline - time.perf_counter()
                if left <= 0:
                    return None
                self.cond.wait(min(left, _FINAL_GRACE) if self.plant_done else left)
            newer = [s for s in self.meas if s > after]
            return self.meas[max(newer)] if newer else None

    def neighbours(self, k: int, deadline: float) -> tuple[dict, dict]:
        """Every neighbour's step-k message and step-k prediction by ``deadline``
        (perf_counter); a neighbour already past k is not waited for."""
        with self.cond:
            def settled() -> bool:
                return all(k in box or self.newest[j] > k for j, box in self.step.items())

            while not settled():
                left = deadline - time.perf_counter()
                if left <= 0:
                    break
                self.cond.wait(left)
            got = {j: box.get(k) for j, box in self.step.items()}
            pred = {j: box.get(k) for j, box in self.pred.items()}
            for box in (*self.step.values(), *self.pred.values()):
                for s in [s for s in box if s < k - _PRUNE]:
                    del box[s]
        return got, pred


class Agent:
    """Agent ``agent`` of the deployment in run folder ``folder`` (see the module doc)."""

    def __init__(
        self, config: Any, spec: Any, base: Path | None, folder: Path, agent: int,
        session: dict[str, Any],
    ) -> None:  # fmt: skip
        import jax

        from ._config import build_controller, deployed_controller, needs_x64

        cspec = deployed_controller(config, spec)
        if needs_x64(cspec):
            jax.config.update("jax_enable_x64", True)
        import jax.numpy as jnp

        from ..config import load_plant
        from ..model import Model
        from ..pipeline import build_reference
        from ._step import check_deployable

        self.config, self.spec, self.folder, self.i = config, spec, Path(folder), int(agent)
        self.session = session
        self.plant = load_plant(config.plant, base)
        graph = self.plant.graph
        if not 0 <= self.i < graph.n_agents:
            raise ValueError(f"--id {agent}: the plant has agents 0..{graph.n_agents - 1}")
        model = Model.load(self.folder / "model.npz", graph=graph)
        self.ctrl = build_controller(config, cspec, model, self.plant)
        check_deployable(self.ctrl)
        self.dtype = np.dtype(self.ctrl.dtype)
        self.N, self.n, self.m = graph.n_agents, self.plant.n, self.plant.m
        self.T = int(config.steps)
        self.nb = graph.neighbours(self.i)
        self.rows = np.zeros(self.N, bool)
        self.rows[[self.i, *self.nb]] = True
        self.full_reference = np.asarray(build_reference(config, self.plant)[: self.T + 2], float)
        # only S_i of the reference is the controller's; the rest stands in for rows it
        # does not hear in a model-based guess of a neighbour
        self.reference = np.where(self.rows[None, :, None], self.full_reference, 0.0)
        self.own = np.zeros(self.N, bool)
        self.own[self.i] = True
        self.jnp = jnp
        self.ddir = self.folder / "deploy"
        self.ckpt = self.ddir / f"agent-{self.i}.ckpt.npz"
        self.run_id = session["run_id"]
        self.rec = AgentRecord(self.T, self.N, self.n, self.m)
        self.incarnation = 0
        self._packed: Any = None  # the step and the prediction, packed (compile)

    def compile(self) -> Any:
        """Run init, the predictions and one step on dummy data, so that every jitted
        function is compiled before the agent says it is ready; returns the state."""
        from ..control._base import Observation
        from ._step import PackedAgent, model_prediction

        dt = self.dtype
        y0 = np.asarray(self.plant.y0, float).astype(dt)
        state = _init(self.ctrl, self.reference.astype(dt), y0)
        obs0 = Observation(np.int32(0), y0, np.ones(self.N, bool))
        self._packed = p = PackedAgent(self.ctrl, state)
        model_prediction(self.ctrl, y0, np.zeros((self.N, self.m), dt))
        _, _, new = p.step(p.pack(state), obs0, self.own, y0)
        p.predict(new, y0)
        self._pre = (y0.astype(float), state)
        return state

    def run(self, *, rejoin: bool = False, standby: bool = False) -> int:
        """Run to step T (or rejoin and run to T); returns the process exit code."""
        import zenoh

        i, run = self.i, self.run_id
        seed = [int(self.config.seed), i] + ([int(time.time_ns() % 2**31)] if rejoin else [])
        inbox = _Inbox(self.nb, float(self.spec.drop), np.random.default_rng(seed))
        go = threading.Event()
        start: dict[str, Any] = {}

        def on_start(sample: Any) -> None:
            try:
                start.update(json.loads(sample.payload.to_bytes()))
            except ValueError:
                return

        like = self.compile()  # before saying ready
        session = zenoh.open(msg.zenoh_config("client", self.session["endpoint"]))
        try:
            subs = [session.declare_subscriber(msg.key_y(run, j), inbox.on_step) for j in self.nb]
            subs += [session.declare_subscriber(msg.key_pred(run, j), inbox.on_pred)
                     for j in self.nb]  # fmt: skip
            subs += [
                session.declare_subscriber(msg.key_plant(run, i), inbox.on_measurement),
                session.declare_subscriber(msg.key_plant_done(run), inbox.on_plant_done),
                session.declare_subscriber(msg.key_start(run), on_start),
                session.declare_subscriber(msg.key_takeover(run, i),
                                           lambda s: go.set()),
            ]  # fmt: skip
            opts = {"express": True, "congestion_control": zenoh.CongestionControl.BLOCK}
            pubs = {name: session.declare_publisher(key(run, i), **opts) for name, key in
                    (("y", msg.key_y), ("u", msg.key_u), ("pred", msg.key_pred))}  # fmt: skip
            session.put(msg.key_ready(run, i), json.dumps(
                {"agent": i, "pid": os.getpid(), "rejoin": rejoin, "standby": standby}))
            parent = os.environ.get("IDDC_PARENT_PID")
            if standby:
                while not go.wait(0.05):
                    if parent and not msg.process_alive(int(parent)):
                        return 4
                self.incarnation = 1
            code = self._loop(pubs, inbox, start, like, rejoin or standby, parent)
            session.put(msg.key_done(run, i), json.dumps({"agent": i, "code": code}))
            time.sleep(0.2)  # let the last messages leave before the session closes
            del subs
        finally:
            session.close()
        return code

    def _loop(self, pubs: dict[str, Any], inbox: _Inbox, start: dict[str, Any], like: Any,
              rejoin: bool, parent: str | None) -> int:  # fmt: skip
        from ..control._base import Observation

        i, T, spec, dt, n, m = self.i, self.T, self.spec, self.dtype, self.n, self.m
        r, packed = self.rec, self._packed
        c = Carry(np.asarray(self.plant.y0, float), i, self.m)
        state = None
        k_last = -1
        if rejoin:
            restored = restore(self.ckpt, like, r)
            if restored is not None:
                state, c, k_last, self.incarnation = restored
                state = packed.pack(state)
                self.incarnation += 1
        observe = rejoin
        waited = time.perf_counter()
        while k_last < T:
            meas = inbox.next_measurement(k_last, 0.5)
            if meas is None:
                if parent and not msg.process_alive(int(parent)):
                    self._finish("the launcher is gone", inbox)
                    return 4
                if inbox.finished(k_last) or time.perf_counter() - waited > spec.start_timeout:
                    break
                continue
            k = meas.step
            t_begin = time.perf_counter()
            if not observe and k_last >= 0:  # alive but too slow for the rate: went on
                r.arr["skipped"][k_last + 1 : k] = True
            y, u_applied = meas.split(n, m)
            if k > 0 and k_last < 0 and not rejoin:  # joined a run in progress
                observe = True
            held = not np.all(np.isfinite(y))
            y = c.last_valid if held else y
            c.last_valid = y.copy()
            c.view_y[i] = y
            y_hat = y if (observe or c.pred_next is None) else c.pred_next
            flags = (msg.HELD if held else 0) | (msg.REJOINED if observe else 0)
            flags |= msg.SUBSTITUTED if c.substituted else 0
            pubs["y"].put(msg.encode(msg.STEP, i, k, y, y_hat, flags=flags, sent=time.time()))
            r.measured(k, y, y_hat, held, bool(meas.flags & msg.INPUT_HELD), observe,
                       _late(start, spec.rate, k))  # fmt: skip
            if k == T:
                r.arr["step_s"][k] = time.perf_counter() - t_begin
                k_last = k
                break
            t_pub = time.perf_counter()
            got, pred = inbox.neighbours(k, self._deadline(start, k, t_pub))
            t_heard = time.perf_counter()
            valid = self._fill(c, k, got, pred)
            valid[i] = not held
            if state is None:
                pre_y, pre_state = self._pre
                same = np.array_equal(c.view_y[self.rows], pre_y[self.rows])
                state = pre_state if same else _init(self.ctrl, self.reference.astype(dt),
                                                     c.view_y.astype(dt))  # fmt: skip
                if k > 0:
                    state = state._replace(k=self.jnp.asarray(k, self.jnp.int32))
                state = packed.pack(state)
            if observe:  # rejoin: hand the state over to the present, send no input
                state = packed.pack(self._hand_over(packed.unpack(state), k, c.view_y, u_applied))
                u_i = u_applied
            else:
                obs = Observation(np.int32(k), c.view_y.astype(dt), valid)
                u, diag, state = packed.step(state, obs, self.own, c.heard.astype(dt))
                u_i = np.clip(np.asarray(u, float)[i], self.plant.u_lower[i],
                              self.plant.u_upper[i])  # fmt: skip
                pubs["u"].put(msg.encode(msg.INPUT, i, k, u_i, sent=time.time()))
                r.diagnostics(k, diag, self.i)
            t_u = time.perf_counter()
            c.u_view[i] = u_i
            c.prev_view = np.where(self.rows[:, None], c.view_y, self.full_reference[k])
            c.pred_next = np.asarray(packed.predict(state, c.view_y.astype(dt))[i], float)
            pubs["pred"].put(msg.encode(msg.PREDICTION, i, k + 1, c.pred_next, u_i,
                                        flags=msg.REJOINED if observe else 0, sent=time.time()))
            r.controlled(k, u_i, c.subst, t_heard - t_pub, t_u - t_heard,
                         time.perf_counter() - t_begin)  # fmt: skip
            observe = False
            k_last = k
            waited = time.perf_counter()
            if k % spec.checkpoint_every == 0:
                write_checkpoint(self.ckpt, packed.unpack(state), c, k, self.incarnation, r)
        self._finish("completed" if k_last == T else "the plant stopped early", inbox)
        return 0

    def _deadline(self, start: dict[str, Any], k: int, now: float) -> float:
        """When to stop waiting for neighbours (perf_counter): ``timeout`` seconds on,
        and at a fixed rate early enough to compute before the next sampling instant."""
        deadline = now + float(self.spec.timeout)
        rate, t0 = self.spec.rate, start.get("t0")
        if rate and t0:
            slot = float(t0) + (k + 1 - 0.3) / float(rate) - time.time()
            deadline = min(deadline, now + max(slot, 0.0))
        return deadline

    def _fill(self, c: Carry, k: int, got: dict, pred: dict) -> np.ndarray:
        """Neighbour values of step k into ``c``, substituted where a message is missing."""
        from ._step import model_prediction

        n, m = self.n, self.m
        valid = np.ones(self.N, bool)
        c.subst = np.zeros(self.N, np.int8)
        guess = None
        for j in self.nb:
            p = pred.get(j)
            if p is not None:
                c.u_view[j] = p.split(n, m)[1]
                c.u_known[j] = True
            s = got.get(j)
            if s is not None:
                c.view_y[j], c.heard[j] = s.split(n, n)
                valid[j] = not s.flags & msg.HELD
                continue
            valid[j] = False
            if p is not None:
                value, kind = p.split(n, m)[0], 1
            elif c.u_known[j] and c.prev_view is not None:
                if guess is None:
                    guess = np.asarray(model_prediction(
                        self.ctrl, c.prev_view.astype(self.dtype), c.u_view.astype(self.dtype)),
                        float)  # fmt: skip
                value, kind = guess[j], 2
            else:
                value, kind = c.view_y[j].copy(), 3
            c.view_y[j], c.heard[j] = value, value
            c.subst[j] = kind
        c.substituted = bool(c.subst.any())
        del k
        return valid

    def _hand_over(self, state: Any, k: int, view_y: np.ndarray, u_applied: np.ndarray) -> Any:
        """The restored state moved to step k + 1: ``y(k)``, ``e(k)`` on S_i as heard,
        ``u_i(k)`` as the plant holds it (agent i sent nothing at step k)."""
        jnp, dt, rows = self.jnp, self.dtype, self.rows[:, None]
        y = jnp.asarray(np.where(rows, view_y, np.asarray(state.y_prev)), dt)
        e = jnp.asarray(np.where(rows, view_y - self.reference[k], np.asarray(state.e_prev)), dt)
        u_prev = np.array(state.u_prev)
        u_prev[self.i] = u_applied
        return state._replace(k=jnp.asarray(k + 1, jnp.int32), y_prev=y, e_prev=e, e_prev2=e,
                              u_prev=jnp.asarray(u_prev, dt),
                              u_star_prev=state.u_star[k])  # fmt: skip

    def _finish(self, reason: str, inbox: _Inbox) -> None:
        arrays = self.rec.arrays()
        arrays["latency"] = np.asarray(inbox.latency, float).reshape(-1, 3)
        meta = {"agent": self.i, "reason": reason, "incarnation": self.incarnation,
                "dropped": inbox.dropped, "neighbours": list(self.nb), "steps": self.T}  # fmt: skip
        atomic_write_npz(self.ddir / f"agent-{self.i}.npz", arrays, meta)


def _late(start: dict[str, Any], rate: float | None, k: int) -> float:
    t0 = start.get("t0")
    return max(0.0, time.time() - (float(t0) + k / float(rate))) if (rate and t0) else 0.0


def _call_init(ctrl: Any, reference: Any, y0: Any) -> Any:
    return ctrl.init(reference, y0)


_init_jit: Any = None


def _init(ctrl: Any, reference: Any, y0: Any) -> Any:
    """``ctrl.init`` compiled once (at warm-up), so that step 0 does not wait for it."""
    global _init_jit
    if _init_jit is None:
        import equinox as eqx

        _init_jit = eqx.filter_jit(_call_init)
    return _init_jit(ctrl, reference, y0)


def run_agent(
    config_path: str | os.PathLike[str], agent: int, out: str | os.PathLike[str], *,
    overrides: list[str] = (), rejoin: bool = False, standby: bool = False,  # type: ignore[assignment]
) -> int:  # fmt: skip
    """Entry point of ``iddc agent``: load the config and the run folder's
    ``deploy/session.json`` (written by ``iddc deploy``), then run agent ``agent``."""
    from .._errors import ConfigError
    from ._config import load_deploy

    config, spec, base = load_deploy(config_path, overrides=list(overrides))
    folder = Path(out)
    try:
        session = json.loads((folder / "deploy" / "session.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(
            f"{folder}: no deploy/session.json ({exc}); start agents with iddc deploy"
        ) from None
    if not (folder / "model.npz").is_file():
        raise ConfigError(f"{folder}: no model.npz; iddc deploy fits the model first")
    agent_ = Agent(config, spec, base, folder, agent, session)
    return agent_.run(rejoin=rejoin, standby=standby)
