"""The MFAC book's plants: iddc's laws against the book's MFAC, as published and tuned.

Plants: ``mfac_book_4_1``, ``mfac_book_4_2``, ``mfac_book_5_2`` (Hou & Jin, *Model
Free Adaptive Control: Theory and Applications*, CRC Press, 2013, Examples 4.1, 4.2
and 5.2), each on its own reference and horizon, noise-free as in the book.

Per plant and seed (the seed draws the excitation and the network's initialisation;
the model-free laws are deterministic, so their rows repeat over seeds): record
one excitation of the book's horizon (what a user would record on a plant that is
only defined over that horizon: 998 samples for ch. 4, 1,499 for Example 5.2; APRBS
at the amplitude in :data:`DATA`), fit a first-order model and a NARX model with the
plant's lags (``fit(..., lags=)``), and close the loop with

- ``plus``, ``paper``: ``IDDOTTC.plus`` and the paper's law, on each model;
- ``one_step``: the one-step inverse of each model; ``mpc_h3``: the MPC with horizon
  3 (otherwise its default options; ``--no-mpc`` leaves it out);
- ``mfac_book[...]``: iddc's MFAC with the listing's parameters (each run of the
  listing, e.g. λ = 0.1 and λ = 2), which reproduces the listing on Examples 4.1 and
  4.2 (``tests/test_literature.py``);
- ``mfac_tuned``, ``pid_tuned``: :func:`iddc.tune` once per plant on the tuning seed
  (MFAC's ρ, λ, η, μ from the listing's first run as trial 0, the rest of the
  listing's algorithm kept).

Every loop goes through :func:`iddc.pipeline.run_cell`. Metrics: RMSE over the
horizon, steady RMSE and max |e| after the first quarter (the metrics' default
skip T // 4). The book states no scalar figure of merit for these examples (its
listings plot e(k) = y_d(k) − y(k)), so none is reported.

Usage::

    python benchmarks/literature.py [--seeds 3] [--quick] [--no-mpc] [--json PATH] [--md PATH]
    python benchmarks/literature.py --plus-candidates NAMES --json PATH   # for choose_plus.py

``--plus-candidates`` runs only the named IDDOTTC combinations of
``benchmarks/choose_plus.py`` on Examples 4.1 and 4.2 (5.2's relative degree of 2 is
beyond every one-step law), for ``choose_plus.py --merge ... --literature PATH``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from iddc import benchmarks
from iddc.config import ControllerSpec, DataSpec, ModelSpec, PlantSpec, RunConfig, TuneSpec
from iddc.pipeline import fit_model, record_data, run_cell

PLANTS = ("mfac_book_4_1", "mfac_book_4_2", "mfac_book_5_2")

#: per plant: (data length, APRBS amplitude as a fraction of D_u), the plant's recommended
#: recording (``BenchmarkInfo.recommended``, which `iddc run` uses too). Example 4.1's
#: second structure is not BIBO: the full box drives it to overflow within the horizon
DATA: dict[str, tuple[int, float]] = {
    name: (benchmarks.info(name).recommended["data"]["steps"],
           benchmarks.info(name).recommended["data"]["amplitude"])
    for name in PLANTS
}  # fmt: skip

#: label -> (kind, options) of the model-based laws
MODEL_LAWS: dict[str, tuple[str, dict[str, Any]]] = {
    "plus": ("iddottc", {"preset": "plus"}),
    "paper": ("iddottc", {"preset": "paper"}),
    "one_step": ("one_step", {}),
    "mpc_h3": ("mpc", {"horizon": 3}),
}

#: the iddc step at which a plant switches structure (the book's k_b = 500)
SWITCH = {"mfac_book_4_1": 498, "mfac_book_4_2": 498}

#: what the table needs to say about a plant
NOTES = {
    "mfac_book_4_1": "Time-varying: the structure switches at k_b = 500 (iddc k = 498) and "
    "a(k) steps from 2 to 3 at k_b = 750; the first structure has ∂f/∂u = 3u², zero at u = 0 "
    "(A2 fails there).",
    "mfac_book_4_2": "Time-varying: structure and order switch at k_b = 500 (iddc k = 498).",
    "mfac_book_5_2": "Relative degree 2: u(k) first acts on y(k+2), so ∂y(k+1)/∂u(k) = 0 and "
    "A2 fails everywhere. IDDOTTC and the one-step inverse are one-step-ahead laws and cannot "
    "track it whatever the model; the MPC with a horizon >= 2 can, given a model that sees "
    "u(k−1) (the NARX model).",
}


def _module(name: str) -> Any:
    import importlib

    return importlib.import_module(f"iddc.benchmarks.{name}")


def _config(name: str, seed: int, steps: int, epochs: int, lags: tuple[int, int],
            controllers: list[ControllerSpec]) -> RunConfig:  # fmt: skip
    data_steps, amplitude = DATA[name]
    return RunConfig(
        name="literature", seed=seed, steps=steps, plant=PlantSpec(name=name),
        data=DataSpec(steps=data_steps, amplitude=amplitude),
        model=ModelSpec(epochs=epochs, lags=lags), controllers=controllers,
        tune=TuneSpec(enabled=False), monitor=False, figures=[],
    )  # fmt: skip


def _label(text: str) -> str:
    return text.replace("=", "").replace(".", "_").replace("[", "_").replace("]", "")


def _one(config: RunConfig, spec: ControllerSpec, plant: Any, ref: np.ndarray, model: Any,
         tuned: dict[str, Any] | None) -> dict[str, Any]:  # fmt: skip
    """One closed loop through the pipeline; an error is recorded, not raised."""
    cfg = config.model_copy(update={"controllers": [spec]})
    try:
        res = run_cell(cfg, plant=plant, reference=ref, model=model,
                       tuned={spec.name: tuned} if tuned is not None else None)  # fmt: skip
    except Exception as exc:  # a law that cannot run on this plant or model yet
        return {"status": "ERROR", "error": f"{type(exc).__name__}: {str(exc)[:200]}"}
    m = res.metrics[spec.name]["overall"]
    out = {"status": str(res.metrics[spec.name]["status"]), "rmse": m["rmse"],
           "steady_rmse": m["steady_rmse"], "max_abs_error": m["max_abs_error"]}  # fmt: skip
    at = SWITCH.get(config.plant.name)
    if at is not None and out["status"] == "SUCCESS":  # RMSE of each structure
        e = res.trajectories[spec.name].error
        out["rmse_before"] = float(np.sqrt(np.mean(e[1 : at + 1] ** 2)))
        out["rmse_after"] = float(np.sqrt(np.mean(e[at + 1 :] ** 2)))
    return out


def literature(
    *,
    plants: Sequence[str] = PLANTS,
    seeds: int = 3,
    epochs: int = 100,
    tune_trials: int = 16,
    mpc: bool = True,
    log: Callable[[str], None] = lambda msg: None,
    laws: dict[str, tuple[str, dict[str, Any]]] | None = None,
    free: bool = True,
) -> dict[str, Any]:
    """Run the benchmark; returns ``{"cells": [...], "config": {...}}`` (JSON-ready).
    ``laws``: the model-based laws (default :data:`MODEL_LAWS`); ``free``: also the
    model-free ones (the book's MFAC, MFAC and PID tuned)."""
    import jax

    from iddc.tuning import tune

    cells: list[dict[str, Any]] = []
    for name in plants:
        mod = _module(name)
        steps = mod.INFO.steps
        plant = benchmarks.make(name)
        ref = benchmarks.default_reference(name, steps)
        t0 = time.perf_counter()
        model_laws = MODEL_LAWS if laws is None else laws
        laws_run = [lb for lb in model_laws if mpc or not lb.startswith("mpc")]
        free_laws: list[tuple[str, ControllerSpec, dict[str, Any] | None]] = []
        if free:
            # MFAC tuned from the book's algorithm (its reset rule, Φ̂(1), norm) and its
            # first run's step sizes (trial 0), so tuning can only improve on the listing
            book0 = next(iter(mod.BOOK_MFAC.values()))
            tuned = {"mfac": tune("mfac", plant, ref, steps=steps, trials=tune_trials,
                                  base=book0).best,
                     "pid": tune("pid", plant, ref, steps=steps,
                                 trials=tune_trials).best}  # fmt: skip
            log(f"{name}: tuned mfac {tuned['mfac']}, pid {tuned['pid']} "
                f"({time.perf_counter() - t0:.0f} s)")  # fmt: skip
            free_laws = [(f"mfac_book[{run}]",
                          ControllerSpec(kind="mfac", label=_label(f"book_{run}"), **opts), None)
                         for run, opts in mod.BOOK_MFAC.items()]  # fmt: skip
            free_laws += [(f"{k}_tuned", ControllerSpec(kind=k, label=f"{k}_tuned"), tuned[k])
                          for k in ("mfac", "pid")]  # fmt: skip
        for seed in range(seeds):
            for label, spec, opts in free_laws:
                cfg = _config(name, seed, steps, epochs, (1, 1), [spec])
                out = _one(cfg, spec, plant, ref, None, opts)
                cells.append({"plant": name, "seed": seed, "controller": label, "model": None,
                              **out})  # fmt: skip
            _model_cells(cells, name, seed, steps, epochs, mod.LAGS, model_laws, laws_run,
                         plant, ref, log)  # fmt: skip
            if free_laws:
                log(f"{name} seed {seed}: " + ", ".join(
                    f"{c['controller']} {c.get('steady_rmse', float('nan')):.3g}"
                    for c in cells if c["plant"] == name and c["seed"] == seed
                    and c["model"] is None))  # fmt: skip
        jax.clear_caches()  # a new plant's programs are new; drop the old ones
    return {"cells": cells, "config": {
        "plants": list(plants), "seeds": seeds, "epochs": epochs, "tune_trials": tune_trials,
        "mpc": mpc, "data": {p: {"steps": DATA[p][0], "amplitude": DATA[p][1]} for p in plants},
        "horizon": {p: _module(p).INFO.steps for p in plants}}}  # fmt: skip


def _model_cells(cells: list[dict[str, Any]], name: str, seed: int, steps: int, epochs: int,
                 lags_narx: tuple[int, int], model_laws: dict[str, tuple[str, dict[str, Any]]],
                 laws: list[str], plant: Any, ref: np.ndarray,
                 log: Callable[[str], None]) -> None:  # fmt: skip
    """The model-based laws of one plant and seed, on a first-order and a NARX model."""
    for lags in ((1, 1), lags_narx):
        specs = [ControllerSpec(kind=model_laws[lb][0], label=_label(lb), **model_laws[lb][1])
                 for lb in laws]  # fmt: skip
        cfg = _config(name, seed, steps, epochs, lags, specs)
        t0 = time.perf_counter()
        data = record_data(cfg, plant)
        try:
            model = fit_model(cfg, data)
        except Exception as exc:  # NARX fitting not available
            err = f"{type(exc).__name__}: {str(exc)[:200]}"
            cells += [{"plant": name, "seed": seed, "controller": lb, "model": list(lags),
                       "status": "ERROR", "error": err} for lb in laws]  # fmt: skip
            continue
        fit_s = time.perf_counter() - t0
        for lb, spec in zip(laws, specs, strict=True):
            cells.append({"plant": name, "seed": seed, "controller": lb,
                          "model": list(lags), "data_steps": DATA[name][0],
                          **_one(cfg, spec, plant, ref, model, None)})  # fmt: skip
        log(f"{name} seed {seed} lags {lags} (fit {fit_s:.0f} s): " + ", ".join(
            f"{c['controller']} {c.get('steady_rmse', float('nan')):.3g}"
            for c in cells[-len(laws):]))  # fmt: skip


def _row_name(cell: dict[str, Any]) -> str:
    if cell["model"] is None:
        return cell["controller"]
    lags = tuple(cell["model"])
    return f"{cell['controller']} ({'first-order' if lags == (1, 1) else f'NARX {lags}'} model)"


def summary(result: dict[str, Any]) -> dict[str, dict[str, dict[str, Any]]]:
    """plant -> row -> mean ± std over seeds of each metric, and the statuses."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for c in result["cells"]:
        row = out.setdefault(c["plant"], {}).setdefault(_row_name(c), {"cells": []})
        row["cells"].append(c)
    for rows in out.values():
        for row in rows.values():
            ok = [c for c in row.pop("cells") if c["status"] == "SUCCESS"]
            row["runs"] = len(ok)
            for key in ("rmse", "steady_rmse", "max_abs_error", "rmse_before", "rmse_after"):
                vals = np.array([c[key] for c in ok if key in c], float)
                row[key] = [float(vals.mean()), float(vals.std())] if len(vals) else None
    return out


def _fmt(v: list[float] | None) -> str:
    if v is None:
        return "—"
    return (
        f"{v[0]:.4g}"
        if v[1] < 1e-9 * max(abs(v[0]), 1e-300) + 1e-15
        else f"{v[0]:.4g} ± {v[1]:.2g}"
    )


def _best(rows: dict[str, dict[str, Any]], test: Callable[[str], bool]) -> tuple[str, float]:
    vals = {r: v["steady_rmse"][0] for r, v in rows.items() if test(r) and v["steady_rmse"]}
    return min(vals.items(), key=lambda kv: kv[1]) if vals else ("—", float("nan"))


def _overview(result: dict[str, Any]) -> list[str]:
    """One line per plant: steady RMSE of the book's MFAC, MFAC tuned, plus, the best
    iddc law."""
    out = []
    for plant, rows in summary(result).items():
        _, book = _best(rows, lambda r: r.startswith("mfac_book"))
        _, tuned = _best(rows, lambda r: r == "mfac_tuned")
        plus_row, plus = _best(rows, lambda r: r.startswith("plus "))
        law_row, law = _best(rows, lambda r: "model)" in r)
        verdict = "yes" if plus < book else "**no**"
        out.append(f"| {plant} | {result['config']['data'][plant]['steps']} | {book:.4g} | "
                   f"{tuned:.4g} | {plus:.4g} {plus_row[5:]} | {law:.4g}: {law_row} | "
                   f"{verdict} |")  # fmt: skip
    return out


def markdown(result: dict[str, Any]) -> str:
    """The result as the Markdown page ``benchmarks/results/literature.md``."""
    cfg = result["config"]
    lines = ["# The MFAC book's plants: iddc against the book's MFAC", "",
             "Produced by `python benchmarks/literature.py`. Hou & Jin, *Model Free Adaptive "
             "Control: Theory and Applications*, CRC Press, 2013, Examples 4.1, 4.2, 5.2 "
             "(`iddc.benchmarks.mfac_book_*`); noise-free, the book's references and "
             f"horizons; {cfg['seeds']} seeds, {cfg['epochs']} epochs, "
             f"{cfg['tune_trials']} tuning trials. iddc's MFAC with a listing's parameters "
             "reproduces the listing (u and y to 1e-12 in float64, `tests/test_literature.py`); "
             "the loops here run in float32, as `iddc.simulate` runs a model-free law. Steady: "
             "k >= T // 4. The book states no scalar figure of merit for these examples (its "
             "listings plot e(k) = y_d(k) − y(k)).", "",
             "| plant | data (samples) | book MFAC (best run) | MFAC tuned | best `plus` | "
             "best iddc law | plus beats the book? |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    lines += _overview(result)
    lines.append("")
    for plant, rows in summary(result).items():
        d = cfg["data"][plant]
        lines += [f"## {plant}", "",
                  f"Horizon T = {cfg['horizon'][plant]}; data: {d['steps']} samples of APRBS "
                  f"at {d['amplitude']:g} × D_u (one recording per seed). {NOTES[plant]}", "",
                  "| controller | runs ok | RMSE | steady RMSE | max abs e (steady) | RMSE before "
                  "/ after the switch |", "|---|---|---|---|---|---|"]  # fmt: skip
        for row, v in rows.items():
            split = (f"{_fmt(v['rmse_before'])} / {_fmt(v['rmse_after'])}"
                     if v.get("rmse_before") else "—")  # fmt: skip
            cols = [str(v["runs"]), _fmt(v["rmse"]), _fmt(v["steady_rmse"]),
                    _fmt(v["max_abs_error"]), split]  # fmt: skip
            lines.append(f"| {row} | " + " | ".join(cols) + " |")
        book = [v["steady_rmse"][0] for r, v in rows.items()
                if r.startswith("mfac_book") and v["steady_rmse"]]  # fmt: skip
        plus = {r: v["steady_rmse"][0] for r, v in rows.items()
                if r.startswith("plus ") and v["steady_rmse"]}  # fmt: skip
        if book and plus:
            r, val = min(plus.items(), key=lambda kv: kv[1])
            verdict = "beats" if val < min(book) else "does **not** beat"
            lines += ["", f"Best `plus`: {r}, steady RMSE {val:.4g}; it {verdict} the book's "
                      f"MFAC (best listing run {min(book):.4g})."]  # fmt: skip
            iddc = {r: v["steady_rmse"][0] for r, v in rows.items()
                    if "model)" in r and v["steady_rmse"]}  # fmt: skip
            r, val = min(iddc.items(), key=lambda kv: kv[1])
            lines += [f"Best iddc law: {r}, steady RMSE {val:.4g} (the book's MFAC's steady RMSE "
                      f"÷ this = {min(book) / val:.3g}; above 1: better)."]  # fmt: skip
        errors = {c.get("error") for c in result["cells"] if c["plant"] == plant
                  and c["status"] == "ERROR"}  # fmt: skip
        for e in sorted(x for x in errors if x):
            lines += ["", f"Not run: {e}"]
        lines.append("")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--trials", type=int, default=16)
    ap.add_argument("--quick", action="store_true", help="1 seed, 60 epochs, 6 trials")
    ap.add_argument("--no-mpc", action="store_true", help="leave the MPC out (faster)")
    ap.add_argument("--plants", nargs="*", default=list(PLANTS))
    ap.add_argument("--json", type=Path, default=None, help="write the result as JSON")
    ap.add_argument("--md", type=Path, default=None, help="write the Markdown table")
    ap.add_argument("--render", type=Path, default=None,
                    help="only render the Markdown of a saved --json result")  # fmt: skip
    ap.add_argument("--plus-candidates", default=None,
                    help="comma-separated candidates of benchmarks/choose_plus.py: run only "
                         "these IDDOTTC combinations (no model-free laws, no MPC) and print "
                         "their mean steady RMSE per plant and model")  # fmt: skip
    args = ap.parse_args(argv)
    if args.plus_candidates:
        from choose_plus import CANDIDATES

        names = args.plus_candidates.split(",")
        bad = [c for c in names if c not in CANDIDATES]
        if bad:
            ap.error(f"unknown candidates {bad}; valid: {list(CANDIDATES)}")
        res = literature(plants=[p for p in args.plants if p != "mfac_book_5_2"],
                         seeds=args.seeds, epochs=args.epochs, free=False,
                         laws={c: ("iddottc", CANDIDATES[c]) for c in names},
                         log=lambda m: print(m, flush=True))  # fmt: skip
        means: dict[tuple[str, str, str], list[float]] = {}
        for c in res["cells"]:
            key = (c["plant"], str(tuple(c["model"])), c["controller"])
            means.setdefault(key, []).append(c.get("steady_rmse", float("nan")))
        for key, vals in sorted(means.items()):
            print(*key, f"{np.mean(vals):.4g}")
        if args.json is not None:
            args.json.write_text(json.dumps(res, indent=1, default=str))
        return
    if args.render is not None:
        res = json.loads(args.render.read_text())
        text = markdown(res) + f"\nWall time {res['config'].get('wall_s', 0):.0f} s.\n"
        print(text)
        if args.md is not None:
            args.md.write_text(text)
        return
    seeds, epochs, trials = (1, 60, 6) if args.quick else (args.seeds, args.epochs, args.trials)
    t0 = time.perf_counter()
    res = literature(plants=args.plants, seeds=seeds, epochs=epochs, tune_trials=trials,
                     mpc=not args.no_mpc, log=lambda m: print(m, flush=True))  # fmt: skip
    res["config"]["wall_s"] = round(time.perf_counter() - t0, 1)
    text = markdown(res)
    print(text)
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=1, default=str))
    if args.md is not None:
        args.md.write_text(text + f"\nWall time {res['config']['wall_s']:.0f} s.\n")


if __name__ == "__main__":
    main()
