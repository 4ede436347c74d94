"""The compiled closed loop: :func:`iddc.simulate`'s loop as chunks of ``lax.scan``.

One chunk is one compiled program: ``CHUNK`` steps of measure → hold → controller
step → plant step, with everything the Python loop does on the host done as array
operations inside the scan:

- a non-finite measurement of agent i is replaced by its last valid one and flagged
  (``valid`` goes to the controller, ``held`` to the trajectory);
- a non-finite input or a non-finite plant output freezes the carry from that step
  on and records why (``code``) and where (``stop``);
- the applied input, the saturation flags and the ``divergence_bound`` test are
  computed after each chunk on the host in float64 from the chunk's outputs (the
  same arithmetic as the Python loop, so both give the same trajectories bitwise).

Every chunk has the same length (the last one is padded, its extra steps masked), and
the reference a controller keeps in its state is padded to whole chunks
(:func:`padded_reference`), so the horizons of one 64-step bucket (T + 2 ≤ 64,
≤ 128, …) compile one program per (plant, controller) structure, and a progress bar
and an early stop after divergence still work between chunks. The plant and the
controller are pytrees: plants, models and controllers that differ only in array
values share that program.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np

from . import _lagged, _local
from ._errors import Status
from .control._base import Controller, Observation
from .plant import Plant

__all__ = [
    "CHUNK",
    "Carry",
    "beyond_bound",
    "can_compile",
    "init_controller",
    "noise_keys",
    "nonfinite_input",
    "nonfinite_output",
    "padded_reference",
    "padded_rows",
    "run",
    "run_chunk",
    "start",
    "widened",
    "with_saturation",
    "working_dtype",
]

#: Steps per compiled chunk (a fixed length), and the reference's padding unit.
CHUNK = 64

#: ``Carry.code`` values.
RUNNING, NONFINITE_INPUT, NONFINITE_OUTPUT = 0, 1, 2


class Carry(NamedTuple):
    """What one step hands the next: the true output Y(k) and the held measurement
    y(k) with its validity, the controller state, and the stop code and step; for a
    plant with lags (or a time-varying one) its true past windows Y(k-1), ... and
    U(k-1), ... (saturated), None otherwise (no leaves: a first-order plant's
    program is what it was)."""

    Y: jax.Array
    y_meas: jax.Array
    valid: jax.Array
    state: Any
    code: jax.Array
    stop: jax.Array
    y_past: jax.Array | None = None
    u_past: jax.Array | None = None


def padded_rows(rows: int) -> int:
    """``rows`` rounded up to a multiple of :data:`CHUNK` (at least one chunk)."""
    return max(1, -(-int(rows) // CHUNK)) * CHUNK


def padded_reference(reference: jax.Array) -> jax.Array:
    """``reference`` (T + 2, N, n) with its last row repeated up to
    :func:`padded_rows` rows.

    Every controller keeps the reference in its state, so its row count is part of
    the state's shape, and so of every compiled program that carries the state: one
    program per horizon. Padded, the horizons of one bucket (T + 2 ≤ 64, ≤ 128, …)
    share the programs. Rows 0 … T + 1 are the reference itself, and a controller
    that looks past the end (an MPC horizon) reads the last row, as it would by
    clamping its index: the inputs are the same bitwise for any padding.
    """
    rows = reference.shape[0]
    extra = padded_rows(rows) - rows
    if extra == 0:
        return jnp.asarray(reference)
    # on the host (the loops call it eagerly): a transfer, not small compiled programs
    # of their own per horizon
    host = np.asarray(reference)
    pad = np.broadcast_to(host[-1:], (extra, *host.shape[1:]))
    return jnp.asarray(np.concatenate([host, pad]))


def noise_keys(seed: int, count: int) -> jax.Array:
    """At least ``count`` keys whose first ``count`` are
    ``jax.random.split(jax.random.key(seed), count)``: :func:`padded_rows` keys, so
    that the split is one compiled program per bucket, not one per horizon. (With
    JAX's partitionable threefry, its default, key i does not depend on the number
    split; without it exactly ``count`` are split.)"""
    root = jax.random.key(int(seed))
    if not jax.config.jax_threefry_partitionable:
        return jax.random.split(root, count)
    return jax.random.split(root, padded_rows(count))


def init_controller(controller: Controller, reference: jax.Array, y0: jax.Array) -> Any:
    """``controller.init`` on the padded reference (:func:`padded_reference`),
    compiled once per controller structure (both loops and :class:`iddc.Loop` use it).

    A controller whose ``init`` is built of compiled programs of its own
    (``compiled_init``) is called as it is, so that its programs are shared with
    other controllers instead of being inlined into one program per controller.
    """
    reference = padded_reference(reference)
    if type(controller).compiled_init:
        return controller.init(reference, y0)
    return _init(controller, reference, y0)


@eqx.filter_jit
def _init(controller: Controller, reference: jax.Array, y0: jax.Array) -> Any:
    return controller.init(reference, y0)


def _hold(y: jax.Array, last: jax.Array) -> tuple[jax.Array, jax.Array]:
    valid = jnp.all(jnp.isfinite(y), axis=1)
    return jnp.where(valid[:, None], y, last), valid


@eqx.filter_jit
def _first_measurement(plant: Plant, Y0: jax.Array, key_data: jax.Array) -> tuple[jax.Array, ...]:
    y, valid = _hold(plant.measure(Y0, jax.random.wrap_key_data(key_data)), Y0)
    return y, valid, ~valid


def start(
    plant: Plant, controller: Controller, reference: jax.Array, Y0: jax.Array, key: jax.Array
) -> tuple[Carry, jax.Array, jax.Array]:
    """Measure y(0) (the preset Y(0) stands in for lost values; ``key`` is raw key
    data) and initialise the controller; returns the first carry, y(0) as measured
    (held) and the held flags."""
    y, valid, held = _first_measurement(plant, Y0, key)
    state = init_controller(controller, reference, y)
    zero = jnp.asarray(np.int32(0))  # a transfer, not a compiled op
    past = _lagged.initial_past(plant, Y0) if plant._windowed else (None, None)
    return Carry(Y0, y, valid, state, zero, zero, *past), y, held


@eqx.filter_jit
def run_chunk(
    plant: Plant, changed: Plant | None, controller: Controller, carry: Carry,
    ks: jax.Array, keys: jax.Array, steps: jax.Array, change_at: jax.Array,
) -> tuple[Carry, dict[str, Any]]:  # fmt: skip
    """``len(ks)`` closed-loop steps from ``carry``; steps k ≥ ``steps`` or after a
    stop leave the carry unchanged. ``keys[j]`` (raw key data) is the noise key of
    y(ks[j] + 1).

    Returns the last carry and, per step, the controller's input ``u`` (unclipped),
    the plant output ``Y`` = Y(k+1), the held measurement ``y`` = y(k+1) with its
    ``held`` flags, and the controller's diagnostics.
    """
    dtype = carry.y_meas.dtype

    def plant_step(c: Carry, u: jax.Array, k: jax.Array) -> jax.Array:
        if not plant._windowed:
            first, second = plant._step, None if changed is None else changed._step
        else:  # Y(k) with the true past windows (same lags for both plants)
            def first(Y: jax.Array, u: jax.Array) -> jax.Array:
                return plant._advance(Y, u, c.y_past, c.u_past, k)

            def second(Y: jax.Array, u: jax.Array) -> jax.Array:
                return changed._advance(Y, u, c.y_past, c.u_past, k)

        Y = c.Y
        if changed is None:
            return first(Y, u)
        # both branches in one dtype (the loop records either plant's output as float64;
        # a widening cast is exact)
        dt = jnp.promote_types(
            jax.eval_shape(first, Y, u).dtype, jax.eval_shape(second, Y, u).dtype
        )
        return jax.lax.cond(
            k >= change_at,
            lambda: second(Y, u).astype(dt),
            lambda: first(Y, u).astype(dt),
        )

    def applied(u: jax.Array, k: jax.Array) -> jax.Array:  # U(k) as the active plant took it
        if changed is None:
            return plant.saturate(u)
        return jnp.where(k >= change_at, changed.saturate(u), plant.saturate(u))

    def body(c: Carry, xs: tuple[jax.Array, jax.Array]) -> tuple[Carry, dict[str, Any]]:
        k, key = xs
        obs = Observation(k, c.y_meas, c.valid)
        # the barriers keep XLA from fusing the controller, the plant and the sensor
        # into each other: each is computed exactly as in its own program (the Python
        # loop's), so both loops give the same numbers bitwise
        u, state = jax.lax.optimization_barrier(controller.step(c.state, obs))
        diag = controller.diagnostics(state)
        running = (c.code == RUNNING) & (k < steps)
        u_ok = jnp.all(jnp.isfinite(u))
        Y_next = jax.lax.optimization_barrier(plant_step(c, u.astype(dtype), k))
        y_ok = jnp.all(jnp.isfinite(Y_next))
        y_raw = jax.lax.optimization_barrier(plant.measure(Y_next.astype(dtype), key))
        y, valid = _hold(y_raw, c.y_meas)
        advance = running & u_ok
        code = jnp.where(
            running & ~u_ok, NONFINITE_INPUT, jnp.where(advance & ~y_ok, NONFINITE_OUTPUT, c.code)
        )
        new = Carry(
            Y=jnp.where(advance, Y_next.astype(dtype), c.Y),
            y_meas=jnp.where(advance, y, c.y_meas),
            valid=jnp.where(advance, valid, c.valid),
            state=jax.tree_util.tree_map(lambda a, b: jnp.where(advance, a, b), state, c.state),
            code=code.astype(jnp.int32),
            stop=jnp.where(running & (code != RUNNING), k, c.stop).astype(jnp.int32),
            **_shifted(c, advance, applied(u.astype(dtype), k)),
        )
        return new, {"u": u, "Y": Y_next, "y": y, "held": ~valid, "diag": diag}

    return jax.lax.scan(body, carry, (ks, jax.random.wrap_key_data(keys)))


def _shifted(c: Carry, advance: jax.Array, u_applied: jax.Array) -> dict[str, Any]:
    """The true past windows one step on (Y(k) and the applied U(k) in front) where the
    loop advanced; nothing for a plant without them."""
    if c.y_past is None:
        return {}
    y_past = _local.shift_past(c.y_past, c.Y)
    u_past = _local.shift_past(c.u_past, u_applied)
    return {
        "y_past": jnp.where(advance, y_past, c.y_past),
        "u_past": jnp.where(advance, u_past, c.u_past),
    }


def widened(controller: Controller, state: Any, obs: Observation) -> Any | None:
    """``state`` with every leaf widened to the dtype ``controller.step`` returns it in,
    repeated to a fixed point (exact: widening casts lose nothing); None when there is
    none (a state whose shapes change from step to step).

    A loop carry keeps its types, while a controller may take float32 measurements into
    a float64 model and return a float64 state from a float32 one. Both loops step from
    the widened state, so they agree bitwise.

    The dtypes depend only on what ``jax.eval_shape`` sees (structures, shapes, dtypes),
    so they are kept per signature of the three arguments: a second loop of the same
    structures does not trace the step for them again (for a warm ``IDDOTTC.plus`` loop
    on ``ring4_siso`` that trace was 0.09 of its 0.11 s).
    """
    key = signature((controller, state, obs))
    if key is None:  # a leaf that cannot be hashed: nothing kept
        return _cast(state, _widened_dtypes(controller, state, obs))
    if key not in _WIDENED:  # None (no fixed point) is kept too
        if len(_WIDENED) > 256:
            _WIDENED.clear()
        _WIDENED[key] = _widened_dtypes(controller, state, obs)
    return _cast(state, _WIDENED[key])


def _widened_dtypes(controller: Controller, state: Any, obs: Observation) -> list | None:
    """The leaf dtypes of :func:`widened`'s fixed point, None when there is none."""
    for _ in range(4):
        _, out = jax.eval_shape(controller.step, state, obs)
        if jax.tree_util.tree_structure(out) != jax.tree_util.tree_structure(state):
            return None
        pairs = list(zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(out),
                         strict=True))  # fmt: skip
        if any(np.shape(a) != b.shape for a, b in pairs):
            return None
        if all(a.dtype == b.dtype for a, b in pairs):
            return [a.dtype for a, _ in pairs]
        state = jax.tree_util.tree_map(
            lambda a, b: jax.ShapeDtypeStruct(a.shape, jnp.promote_types(a.dtype, b.dtype)),
            state, out,
        )  # fmt: skip
    return None


def _cast(state: Any, dtypes: list | None) -> Any | None:
    """``state`` with its leaves cast to ``dtypes`` (itself where nothing changes)."""
    if dtypes is None:
        return None
    leaves, treedef = jax.tree_util.tree_flatten(state)
    if all(a.dtype == d for a, d in zip(leaves, dtypes, strict=True)):
        return state
    return treedef.unflatten([a.astype(d) for a, d in zip(leaves, dtypes, strict=True)])


def signature(tree: Any) -> tuple | None:
    """A hashable key for what ``jax.eval_shape`` sees of ``tree``: its structure and,
    per leaf, an array's shape, dtype and weak type, any other leaf with its type
    (``1 == 1.0`` traces as int32 and float32), and the settings that change traced
    dtypes (64-bit mode here, the promotion rules); None when a leaf cannot be hashed."""
    from ._runtime import x64_enabled

    leaves, treedef = jax.tree_util.tree_flatten(tree)
    modes = (x64_enabled(), str(jax.config.jax_numpy_dtype_promotion))
    key = (modes, treedef, *(
        (tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False)))
        if hasattr(x, "shape") and hasattr(x, "dtype") else (type(x), x)
        for x in leaves
    ))  # fmt: skip
    try:
        hash(key)
    except TypeError:
        return None
    return key


_WIDENED: dict[tuple, list | None] = {}


def _scan_jaxpr(jaxpr: Any) -> bool:
    for eqn in jaxpr.eqns:
        if "callback" in eqn.primitive.name:
            return True
        for sub in jex.core.jaxprs_in_params(eqn.params):
            if _scan_jaxpr(sub):
                return True
    return False


def can_compile(plant: Plant, dtype: Any) -> bool:
    """True when ``plant`` is a plain JAX function the scan can trace: its class keeps
    :class:`Plant`'s ``step`` and ``measure`` and its step calls no host callback."""
    if type(plant).step is not Plant.step or type(plant).measure is not Plant.measure:
        return False
    Y = jax.ShapeDtypeStruct((plant.n_agents, plant.n), dtype)
    U = jax.ShapeDtypeStruct((plant.n_agents, plant.m), dtype)
    leaves, treedef = jax.tree_util.tree_flatten(plant)
    shapes = tuple((np.shape(x), str(getattr(x, "dtype", type(x)))) for x in leaves)
    shapes += (np.dtype(dtype).str,)
    if (treedef, shapes) not in _CHECKED:
        try:
            if plant._windowed:
                (n_y, n_u), N = plant.lags, plant.n_agents
                past = (jax.ShapeDtypeStruct((n_y - 1, N, plant.n), dtype),
                        jax.ShapeDtypeStruct((n_u - 1, N, plant.m), dtype))  # fmt: skip
                jaxpr = jax.make_jaxpr(lambda p, a, b, yp, up: p._advance(a, b, yp, up, 0))(
                    plant, Y, U, *past
                )
            else:
                jaxpr = jax.make_jaxpr(lambda p, a, b: p._step(a, b))(plant, Y, U)
        except Exception:
            return False
        if len(_CHECKED) > 256:
            _CHECKED.clear()
        _CHECKED[(treedef, shapes)] = not _scan_jaxpr(jaxpr.jaxpr)
    return _CHECKED[(treedef, shapes)]


_CHECKED: dict[Any, bool] = {}


def working_dtype(controller: Controller) -> Any:
    """The dtype measurements are passed in: the controller's, else its model's, else
    float32."""
    for obj in (controller, getattr(controller, "model", None)):
        dt = getattr(obj, "dtype", None)
        if dt is not None:
            return jnp.dtype(dt)
    return jnp.dtype(jnp.float32)


def run(
    plant: Plant, controller: Controller, ref: np.ndarray, steps: int, Y: np.ndarray,
    dtype: Any, keys: jax.Array, change_at: int, changed: Plant, divergence_bound: float,
    bar: Any,
) -> tuple[Any, ...]:  # fmt: skip
    """The closed loop as compiled chunks of ``lax.scan`` (the module docstring); None when
    the controller's state has no fixed shape (the Python loop then runs)."""
    L = CHUNK
    n_chunks = -(-steps // L)
    ks = np.arange(n_chunks * L, dtype=np.int32)
    # y(k + 1)'s key at step k; the padding steps (masked) reuse the last key (indexed
    # as raw data on the host: no compiled gather per horizon)
    raw = np.asarray(jax.random.key_data(keys))
    step_keys = raw[np.minimum(ks + 1, steps)]
    other = None if changed is plant else changed
    carry, y0_meas, held0 = start(
        plant, controller, np.asarray(ref, dtype), jnp.asarray(Y, dtype), raw[0]
    )
    state = widened(controller, carry.state, Observation(ks[0], carry.y_meas, carry.valid))
    if state is None:
        return None  # the state changes shape from step to step: no scan carry
    carry = carry._replace(state=state)
    chunks: list[dict[str, Any]] = []
    status, message, T = Status.SUCCESS, Status.SUCCESS.message, steps
    steps_a, change_a = jnp.asarray(steps, jnp.int32), jnp.asarray(min(change_at, 2**31 - 1))
    for c in range(n_chunks):
        sl = slice(c * L, (c + 1) * L)
        carry, out = run_chunk(
            plant, other, controller, carry, ks[sl], step_keys[sl], steps_a, change_a
        )
        chunks.append(out)
        if bar is not None:
            bar[0].update(bar[1], advance=min(L, steps - c * L))
        code = int(carry.code)
        k_sl = ks[sl][ks[sl] < steps]
        # (a host copy first: slicing on the device compiles one program per length)
        err = np.abs(np.asarray(out["Y"], float)[: k_sl.size] - ref[k_sl + 1])
        over = np.flatnonzero(err.max(axis=(1, 2), initial=0.0) > divergence_bound)
        k_over = int(k_sl[over[0]]) if over.size else steps
        k_stop = int(carry.stop) if code != RUNNING else steps
        if min(k_over, k_stop) < steps:
            break
    host = {k: np.concatenate([np.asarray(c[k]) for c in chunks]) for k in ("u", "Y", "y", "held")}
    Ys_all = np.asarray(host["Y"], float)
    diag_all = {
        k: np.concatenate([np.asarray(ch["diag"][k]) for ch in chunks]) for k in chunks[0]["diag"]
    }
    if code == NONFINITE_INPUT and k_stop <= k_over:
        T = k_stop
        status, message = nonfinite_input(T, np.asarray(host["u"][T], float))
    elif code == NONFINITE_OUTPUT and k_stop <= k_over:
        T = k_stop + 1
        status, message = nonfinite_output(T, Ys_all[k_stop])
    elif k_over < steps:
        T = k_over + 1
        status, message = beyond_bound(T, np.abs(Ys_all[k_over] - ref[T]), divergence_bound)
    u_raw = np.asarray(host["u"][:T], float)
    u_applied = np.clip(u_raw, plant.u_lower, plant.u_upper)
    diagnostics = with_saturation(
        {k: v[:T] for k, v in diag_all.items()}, u_raw, u_applied, plant, axis=2
    ) if T else {}  # fmt: skip
    Ys = np.concatenate([Y[None], Ys_all[:T]])
    Yms = np.concatenate([np.asarray(y0_meas, float)[None], np.asarray(host["y"][:T], float)])
    held = np.concatenate([np.asarray(held0)[None], np.asarray(host["held"][:T])])
    if status == Status.DIVERGED:  # stopped right after a plant step: measure once more
        Yms[T], held[T] = Ys[T], False
    return Ys, Yms, u_applied, held, diagnostics, status, message


def nonfinite_input(k: int, u: np.ndarray) -> tuple[Status, str]:
    """The status and message of a run stopped by a non-finite input U(k)."""
    bad = np.flatnonzero(~np.all(np.isfinite(u), axis=1)).tolist()
    return Status.NONFINITE_INPUT, f"{Status.NONFINITE_INPUT.message} (step {k}, agents {bad})"


def nonfinite_output(k: int, Y: np.ndarray) -> tuple[Status, str]:
    """The status and message of a run stopped by a non-finite plant output Y(k)."""
    bad = np.flatnonzero(~np.all(np.isfinite(Y), axis=1)).tolist()
    return Status.DIVERGED, (
        f"{Status.DIVERGED.message} (step {k}: the outputs of agents {bad} are not finite)"
    )


def beyond_bound(k: int, err: np.ndarray, bound: float) -> tuple[Status, str]:
    """The status and message of a run stopped by an error ``err`` = |E(k)| beyond
    ``divergence_bound``."""
    return Status.DIVERGED, (
        f"{Status.DIVERGED.message} (step {k}: max |e| = {err.max():.3g} > {bound:.3g})"
    )


def with_saturation(
    diag: dict[str, Any], u: np.ndarray, u_applied: np.ndarray, plant: Plant, axis: int = 1
) -> dict[str, Any]:
    """The controller's diagnostics with ``saturated`` (N,) always present: an input the
    runner had to clip counts as saturated, and a controller that records no flag of its
    own gets one from the applied input (a component on a bound of D_u)."""
    out = dict(diag)
    clipped = np.any(u != u_applied, axis=axis)
    if "saturated" in out:
        out["saturated"] = np.asarray(out["saturated"], bool) | clipped
    else:
        tol = 1e-6 * (plant.u_upper - plant.u_lower)
        on_bound = (u_applied <= plant.u_lower + tol) | (u_applied >= plant.u_upper - tol)
        out["saturated"] = np.any(on_bound, axis=axis) | clipped
    return out
