"""A finished deployment's records as one trajectory, its summary and its report.

The plant process's ``deploy/world.npz`` is the truth of the physical run (the
outputs, the applied inputs, the held ones); each ``deploy/agent-<i>.npz`` (or the
agent's last checkpoint, where the final record is missing) adds what agent i saw
and did: measurement and prediction, per-row controller diagnostics, the
substitutions of missing neighbour messages by kind, the steps it was down, and
timings. With an external plant there is no world record: the outputs are the
measurements the agents received and the inputs those they sent.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .._errors import IDDCError, Status
from .._io import write_json

__all__ = ["collect", "summarise", "timing_summary", "write_report"]

_KINDS = ("neighbour_prediction", "model_prediction", "last_value")


def collect(folder: Path, config: Any, base: Path | None, label: str) -> tuple[Any, dict]:
    """The deployed :class:`~iddc.Trajectory` and per-agent facts.

    Diagnostics beside the controller's per-row ones: ``down`` (T, N), ``skipped``
    (T, N: a running agent too slow for the rate went on to a newer step), ``rejoined``
    (T, N: the step a restarted agent spent observing), ``input_held`` (T, N: the
    plant held u_i(k)), ``substitution`` (T, N, N: per neighbour column, 0 for a
    received message, else 1 neighbour's prediction, 2 model-based, 3 last value),
    ``substituted_<kind>`` (T, N: how many neighbours of each kind) and
    ``stale_neighbours`` (T, N: all substituted neighbours).
    """
    from .._io import read_npz
    from ..config import load_plant
    from ..pipeline import build_reference
    from ..trajectory import Trajectory
    from ._agent_state import read_checkpoint

    plant = load_plant(config.plant, base)
    ref = build_reference(config, plant)
    N, T = plant.n_agents, int(config.steps)
    ddir = folder / "deploy"
    recs, metas = [], []
    for i in range(N):
        for path, read in ((ddir / f"agent-{i}.npz", read_npz),
                           (ddir / f"agent-{i}.ckpt.npz", read_checkpoint)):  # fmt: skip
            if path.is_file():
                arrays, meta = read(path)
                meta["source"] = path.name
                break
        else:
            raise IDDCError(f"agent {i} left no record in {ddir}; see {ddir}/agent-{i}.log")
        recs.append(arrays)
        metas.append(meta)
    world = read_npz(ddir / "world.npz")[0] if (ddir / "world.npz").is_file() else None
    ran = np.stack([r["ran"] for r in recs], axis=1)  # (T + 1, N)
    sub = np.stack([r["subst"] for r in recs], axis=1).astype(np.int8)  # (T + 1, N, N)
    if world is not None:
        plant_ran = np.all(np.isfinite(world["Y"]), axis=(1, 2))
        complete = bool(plant_ran.all())
        Y = _fill(world["Y"], np.repeat(plant_ran[:, None], N, axis=1), plant.y0)
        Ym = _fill(world["Y_measured"], np.repeat(plant_ran[:, None], N, axis=1), plant.y0)
        U, input_held = world["U"], world["input_held"].astype(bool)
    else:
        Ym = _fill(np.stack([r["y_measured"] for r in recs], axis=1), ran, plant.y0)
        Y = Ym
        U = _fill(np.stack([r["u"] for r in recs], axis=1), ran[:T], np.zeros((N, plant.m)))
        input_held = np.stack([r["input_held"][1:] for r in recs], axis=1)
        complete, plant_ran = True, ran.any(axis=1)
    held = ~ran | np.stack([r["held"] for r in recs], axis=1)
    diag: dict[str, np.ndarray] = {}
    keys = set.intersection(*({k for k in r if k.startswith("diag__")} for r in recs))
    for key in sorted(keys):
        diag[key[6:]] = np.stack([r[key] for r in recs], axis=1)
    skipped = np.stack([r["skipped"] for r in recs], axis=1) & ~ran
    diag["down"] = (~ran & ~skipped)[:T]
    diag["skipped"] = skipped[:T]
    diag["rejoined"] = np.stack([r["rejoined"][:T] for r in recs], axis=1)
    diag["input_held"] = input_held
    diag["substitution"] = sub[:T]
    for code, kind in enumerate(_KINDS, start=1):
        diag[f"substituted_{kind}"] = (sub[:T] == code).sum(axis=2)
    diag["stale_neighbours"] = (sub[:T] > 0).sum(axis=2)
    for key in ("wait_s", "compute_s", "step_s"):
        diag[key] = np.stack([r[key][:T] for r in recs], axis=1)
    bound = 10.0 * float(max(np.abs(plant.y_lower).max(), np.abs(plant.y_upper).max()))
    err = np.abs(Y - ref[: T + 1])
    if not complete:
        last = int(np.flatnonzero(plant_ran).max(initial=-1))
        status, message = Status.PLANT_FAILED, f"the plant stopped after step {last} of {T}"
    elif not np.all(np.isfinite(Y)) or np.nanmax(err) > bound:
        status = Status.DIVERGED
        message = f"{Status.DIVERGED.message} (max |e| {np.nanmax(err):.3g})"
    elif not ran[T].all():
        missing = np.flatnonzero(~ran[T]).tolist()
        status, message = Status.PLANT_FAILED, f"agents {missing} did not reach step {T}"
    else:
        status, message = Status.SUCCESS, "every agent completed every step"
    counts = {kind: int(diag[f"substituted_{kind}"].sum()) for kind in _KINDS}
    if any(counts.values()) or (~ran).any() or input_held.any():
        message += (f"; neighbour values substituted: {counts['neighbour_prediction']} by the "
                    f"neighbour's prediction, {counts['model_prediction']} model-based, "
                    f"{counts['last_value']} last value; {int(diag['down'].sum())} agent-steps "
                    f"down, {int(skipped.sum())} skipped (behind the rate); "
                    f"{int(input_held.sum())} inputs held by the plant")  # fmt: skip
    traj = Trajectory(
        controller=f"{label}-deployed", plant=plant.name, Y=Y, Y_measured=Ym, U=U,
        reference=ref[: T + 2], diagnostics=diag, held=held, status=status, message=message,
        facts={"seed": int(config.seed), "steps_requested": T, "deployed": True,
               "external_plant": world is None,
               "agents": [{k: m.get(k) for k in ("reason", "incarnation", "dropped", "source")}
                          for m in metas]},
    )  # fmt: skip
    lat = np.concatenate([np.asarray(r.get("latency", np.zeros((0, 3))), float).reshape(-1, 3)
                          for r in recs])  # fmt: skip
    loop = world["loop_latency"] if world is not None else np.zeros((0, N))
    return traj, {"recs": recs, "metas": metas, "latency": lat, "loop_latency": loop,
                  "substitutions": counts}  # fmt: skip


def _fill(x: np.ndarray, ran: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Hold each agent's last value over the steps it did not run (NaN-free)."""
    x = x.copy()
    for k in range(x.shape[0]):
        miss = ~ran[k] | ~np.all(np.isfinite(x[k]), axis=-1)
        x[k][miss] = (x[k - 1] if k else np.asarray(first, float))[miss]
    return x


def _sig(x: float) -> float:
    """Three significant digits (a latency of 1.0432004928 ms is reported as 1.04)."""
    return float(f"{x:.3g}")


def timing_summary(facts: dict[str, Any], *, rate: float | None) -> dict[str, Any]:
    """Median and p99 (ms, three significant digits) of message latency, of the loop
    latency (the plant's measurement published → the agent's input received) and of
    the per-step times, over agents."""

    def pct(v: np.ndarray) -> dict[str, float | None]:
        v = np.asarray(v, float)
        v = v[np.isfinite(v)]
        if v.size == 0:
            return {"median_ms": None, "p99_ms": None, "n": 0}
        return {"median_ms": _sig(np.median(v) * 1e3), "p99_ms": _sig(np.percentile(v, 99) * 1e3),
                "n": int(v.size)}  # fmt: skip

    recs = facts["recs"]
    T = min(r["u"].shape[0] for r in recs)
    periods = np.concatenate([np.diff(r["t_wall"][np.isfinite(r["t_wall"])]) for r in recs])
    out = {
        "message_latency": pct(facts["latency"][:, 2]),
        "loop_latency": pct(np.asarray(facts["loop_latency"]).ravel()),
        "neighbour_wait": pct(np.concatenate([r["wait_s"][:T] for r in recs])),
        "compute": pct(np.concatenate([r["compute_s"][:T] for r in recs])),
        "step": pct(np.concatenate([r["step_s"][:T] for r in recs])),
        "period": pct(periods),
    }
    if rate:
        late = np.concatenate([r["late_s"][:T] for r in recs])
        late = late[np.isfinite(late)]
        out["rate_hz"] = float(rate)
        out["late_fraction"] = float(np.mean(late > 0.5 / rate)) if late.size else None
    return out


def summarise(folder: Path, traj: Any, single: Any, facts: dict[str, Any],
              events: dict[str, Any], spec: Any) -> dict[str, Any]:  # fmt: skip
    """``deploy/summary.json``: status, deviation from the single-process run,
    faults, substitutions by kind, timing."""
    T = min(traj.steps, single.steps)
    dev_y = float(np.max(np.abs(traj.Y[: T + 1] - single.Y[: T + 1])))
    dev_u = float(np.max(np.abs(traj.U[:T] - single.U[:T]))) if T else 0.0
    summary = {
        "agents": traj.Y.shape[1], "steps": traj.steps, "status": traj.status.name,
        "message": traj.message,
        "max_abs_deviation_y": dev_y, "max_abs_deviation_u": dev_u,
        "held_neighbour_values": int(traj.diagnostics["stale_neighbours"].sum()),
        "substitutions": facts["substitutions"],
        "down_agent_steps": int(traj.diagnostics["down"].sum()),
        "skipped_agent_steps": int(traj.diagnostics["skipped"].sum()),
        "inputs_held": int(traj.diagnostics["input_held"].sum()),
        "messages_dropped": int(sum(m.get("dropped", 0) or 0 for m in facts["metas"])),
        "external_plant": bool(traj.facts.get("external_plant")),
        "events": {k: v for k, v in events.items() if k != "exit_codes"},
        "exit_codes": {str(k): v for k, v in events.get("exit_codes", {}).items()},
        "timing": timing_summary(facts, rate=spec.rate),
        "deploy": spec.model_dump(mode="json"),
    }  # fmt: skip
    write_json(folder / "deploy" / "summary.json", summary, indent=1, sort_keys=False)
    return summary


def write_report(folder: Path, config: Any, base: Path | None, label: str, single: Any,
                 traj: Any, summary: dict[str, Any]) -> None:  # fmt: skip
    """``metrics.json`` with the deployed run, the figures and ``report.html``."""
    from .. import plotting
    from .._io import jsonable
    from ..config import load_plant
    from ..report import write_report as write_page
    from ._timeline import plot_timeline

    plant = load_plant(config.plant, base)
    mfile = folder / "metrics.json"
    metrics = json.loads(mfile.read_text(encoding="utf-8")) if mfile.is_file() else {}
    skip, delta = config.metrics.skip, config.metrics.delta
    metrics[traj.controller] = jsonable(traj.metrics(skip=skip, delta=delta))
    write_json(mfile, metrics)
    trajs = {label: single, traj.controller: traj}
    figs = {
        "Outputs and references (single process and deployed)": plotting.plot_outputs(trajs),
        "Tracking-error norm ‖E(k)‖": plotting.plot_error_norm(trajs),
        "Inputs": plotting.plot_inputs(trajs, u_bounds=(plant.u_lower, plant.u_upper)),
        "Per-agent timeline: substituted neighbour values, inputs held, downtime":
            plot_timeline(traj),
        "Communication graph": plotting.plot_graph(plant.graph),
    }  # fmt: skip
    paths = {}
    for k, (cap, fig) in enumerate(figs.items()):
        out = plotting.save_figure(
            fig, folder / "figures" / f"deploy_{k}", formats=("png",), close=True
        )
        paths[cap] = out[0]
    t, sub = summary["timing"], summary["substitutions"]
    where = "an external plant" if summary["external_plant"] else "the plant process"
    notes = [
        f"deployed: {summary['agents']} agent processes and {where} over eclipse-zenoh on "
        f"127.0.0.1; status {summary['status']}: {summary['message']}",
        f"max |Y_deployed − Y_single| = {summary['max_abs_deviation_y']:.3g}, "
        f"max |ΔU| = {summary['max_abs_deviation_u']:.3g}",
        f"loop latency (measurement published → input received) {_ms(t['loop_latency'])}; "
        f"neighbour message latency {_ms(t['message_latency'])}; per step: neighbour wait "
        f"{_ms(t['neighbour_wait'])}, compute {_ms(t['compute'])}",
        f"faults: {summary['messages_dropped']} messages dropped; substituted "
        f"{sub['neighbour_prediction']} by the neighbour's prediction, "
        f"{sub['model_prediction']} model-based, {sub['last_value']} last value; "
        f"{summary['inputs_held']} inputs held; {_events(summary['events'])}",
    ]
    write_page(folder / "report.html", title=f"iddc deploy {config.name}: {plant.name}",
               metrics={k: v for k, v in metrics.items() if k in trajs}, figures=paths,
               config_text=config.to_yaml(), notes=notes)  # fmt: skip


def _events(events: dict[str, Any]) -> str:
    """``agent 2 killed at step 40, restarted after step 40`` (or ``no agent killed``)."""
    kills = [f"agent {e['agent']} killed at step {e['step']}" for e in events.get("killed", [])]
    back = [f"agent {e['agent']} restarted after step {e['after_step']}"
            for e in events.get("restarted", [])]  # fmt: skip
    return ", ".join(kills + back) or "no agent killed"


def _ms(d: dict[str, Any]) -> str:
    if d.get("median_ms") is None:
        return "—"
    return f"median {d['median_ms']:.3g} ms (p99 {d['p99_ms']:.3g} ms)"
