"""An agent's record of its run, what it carries between steps, and its checkpoints."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .._errors import DataError
from .._io import atomic_write_npz, read_npz

__all__ = ["AgentRecord", "Carry", "read_checkpoint", "restore", "write_checkpoint"]

_CARRY = ("view_y", "heard", "u_view", "u_known", "prev_view", "pred_next", "last_valid",
          "subst")  # fmt: skip


class Carry:
    """What an agent carries from step to step besides the controller state."""

    def __init__(self, y0: np.ndarray, agent: int, m: int) -> None:
        n_agents = y0.shape[0]
        self.view_y = y0.copy()  # (N, n): own and neighbours' y(k) (others unused)
        self.heard = y0.copy()  # (N, n): neighbours' ŷ_j(k)
        self.u_view = np.zeros((n_agents, m))  # own and neighbours' last known u
        self.u_known = np.zeros(n_agents, bool)
        self.prev_view: np.ndarray | None = None  # y(k−1), reference outside S_i
        self.pred_next: np.ndarray | None = None  # ŷ_i(k+1)
        self.last_valid = y0[agent].copy()
        self.subst = np.zeros(n_agents, np.int8)
        self.substituted = False


class AgentRecord:
    """Agent i's rows of the run, step by step (NaN or False where it did not run;
    ``skipped`` where it was running but went on to a newer measurement).

    ``subst`` (T + 1, N) holds, per neighbour column, 0 for a received message or
    the kind of substitution (:data:`iddc.deploy.agent.SUBSTITUTIONS`).
    """

    def __init__(self, T: int, N: int, n: int, m: int) -> None:
        nan = np.nan
        self.T, self.N = T, N
        self.arr: dict[str, np.ndarray] = {
            "y_measured": np.full((T + 1, n), nan), "y_hat": np.full((T + 1, n), nan),
            "u": np.full((T, m), nan), "ran": np.zeros(T + 1, bool),
            "held": np.zeros(T + 1, bool), "input_held": np.zeros(T + 1, bool),
            "rejoined": np.zeros(T + 1, bool), "skipped": np.zeros(T + 1, bool),
            "subst": np.zeros((T + 1, N), np.int8),
            "wait_s": np.full(T + 1, nan), "compute_s": np.full(T + 1, nan),
            "step_s": np.full(T + 1, nan), "late_s": np.full(T + 1, nan),
            "t_wall": np.full(T + 1, nan),
        }  # fmt: skip
        self.diag: dict[str, np.ndarray] = {}

    def measured(self, k: int, y: np.ndarray, y_hat: np.ndarray, held: bool, input_held: bool,
                 rejoined: bool, late: float) -> None:  # fmt: skip
        a = self.arr
        a["y_measured"][k], a["y_hat"][k], a["ran"][k], a["held"][k] = y, y_hat, True, held
        a["input_held"][k], a["rejoined"][k], a["late_s"][k] = input_held, rejoined, late
        import time

        a["t_wall"][k] = time.time()

    def controlled(self, k: int, u: np.ndarray, subst: np.ndarray, wait: float, compute: float,
                   step: float) -> None:  # fmt: skip
        a = self.arr
        a["u"][k], a["subst"][k] = u, subst
        a["wait_s"][k], a["compute_s"][k], a["step_s"][k] = wait, compute, step

    def diagnostics(self, k: int, diag: dict[str, Any], agent: int) -> None:
        import jax

        for key, value in jax.device_get(diag).items():
            v = np.asarray(value)
            if v.ndim == 0 or v.shape[0] != self.N:
                continue  # a whole-system reduction: not this agent's to report
            if key not in self.diag:
                fill = False if v.dtype == bool else np.nan
                dt = bool if v.dtype == bool else float
                self.diag[key] = np.full((self.T, *v.shape[1:]), fill, dtype=dt)
            self.diag[key][k] = v[agent]

    def arrays(self) -> dict[str, np.ndarray]:
        out = dict(self.arr)
        out.update({f"diag__{k}": v for k, v in self.diag.items()})
        return out


def write_checkpoint(path: Path, state: Any, carry: Carry, k: int, incarnation: int,
                     rec: AgentRecord) -> None:  # fmt: skip
    """The state after step k, the carry and the record, atomically (temp + rename).

    The arrays (about 60: the record's, the diagnostics', the state's leaves) are
    written as one flat array per dtype with an index in the metadata. An npz member
    costs about 70 µs to write, so 60 of them took 3.5–4 ms, several times the
    controller's step; with a checkpoint every step, that alone kept 4 agents on 2
    cores from 100 Hz. Packed, a checkpoint is a handful of members (1.1 ms)."""
    from ._step import state_to_arrays

    arrays = {**rec.arrays(), **state_to_arrays(state)}
    for name in _CARRY:
        value = getattr(carry, name)
        if value is not None:
            arrays[f"ck_{name}"] = np.asarray(value)
    packed, index = _pack(arrays)
    # the index as JSON text of plain lists (the metadata's generic encoder walked its
    # 60 entries value by value, 0.6 ms)
    meta = {"k_last": int(k), "incarnation": int(incarnation), "packed": json.dumps(index)}
    # no fsync: a checkpoint guards against a killed process, and is rewritten every step
    atomic_write_npz(path, packed, meta, durable=False)


def read_checkpoint(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """``(arrays, meta)`` of a checkpoint, the arrays by their names again."""
    packed, meta = read_npz(path)
    index = meta.pop("packed", None)
    if index is None:
        return packed, meta
    try:
        return _unpack(packed, json.loads(index)), meta
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise DataError(f"{path}: corrupt checkpoint index ({exc!r})") from None


def _pack(arrays: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The arrays as one flat array per dtype, ``pack_<j>``, and the index that
    :func:`_unpack` reads them back with (name, dtype, shape, offset per array)."""
    flat: dict[str, list[np.ndarray]] = {}
    size: dict[str, int] = {}
    entries = []
    for name, value in arrays.items():
        a = np.asarray(value)
        key = a.dtype.str
        offset = size.get(key, 0)
        entries.append([name, key, list(a.shape), offset])
        flat.setdefault(key, []).append(a.ravel())
        size[key] = offset + a.size
    dtypes = list(flat)
    packed = {f"pack_{j}": np.concatenate(flat[key]) for j, key in enumerate(dtypes)}
    return packed, {"dtypes": dtypes, "arrays": entries}


def _unpack(packed: dict[str, np.ndarray], index: dict[str, Any]) -> dict[str, np.ndarray]:
    flat = {key: packed[f"pack_{j}"] for j, key in enumerate(index["dtypes"])}
    out = {}
    for name, key, shape, offset in index["arrays"]:
        count = int(np.prod(shape, dtype=np.int64))
        part = flat[key][int(offset) : int(offset) + count]
        if part.size != count or part.dtype.str != key:
            raise ValueError(f"array {name!r} does not fit its pack")
        out[name] = part.reshape(shape).copy()
    return out


def restore(path: Path, like: Any, rec: AgentRecord) -> tuple[Any, Carry, int, int] | None:
    """``(state, carry, k_last, incarnation)`` from the checkpoint (the record is
    restored into ``rec``); None when there is none."""
    from ._step import state_from_arrays

    try:
        arrays, meta = read_checkpoint(path)
    except (OSError, ValueError):
        return None
    for key in rec.arr:
        rec.arr[key] = arrays[key]
    rec.diag = {k[6:]: v for k, v in arrays.items() if k.startswith("diag__")}
    state = state_from_arrays(arrays, like)
    carry = Carry(arrays["ck_view_y"], 0, arrays["ck_u_view"].shape[1])
    for name in _CARRY:
        setattr(carry, name, arrays.get(f"ck_{name}"))
    carry.substituted = bool(np.any(carry.subst))
    return state, carry, int(meta["k_last"]), int(meta.get("incarnation", 0))
