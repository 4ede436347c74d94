"""The closed-loop runner: one loop that drives any controller on any plant."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from numbers import Integral, Real
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import _lagged, _local, _rollout
from ._black_box import BlackBoxPlant
from ._errors import ModelError, ParameterError, PlantError, ShapeError, Status
from .control._base import Controller, Observation
from .plant import Plant
from .reference import check_reference
from .trajectory import Trajectory

__all__ = ["simulate"]

#: ``measurement_fault(k, y) -> y'``: (N, n) measured outputs in, the same shape out;
#: a non-finite entry (or ``None`` for the whole step) marks a missing measurement.
MeasurementFault = Callable[[int, np.ndarray], Any]


@eqx.filter_jit
def _controller_step(
    controller: Controller, state: Any, obs: Observation, trips: jax.Array
) -> tuple[jax.Array, Any, dict[str, jax.Array]]:
    """One controller step, compiled inside a while loop of ``trips`` (= 1) trips.

    The compiled loop runs the step as a scan body; XLA's CPU backend gives a
    program's top level other (multi-threaded) kernels than a loop body, which round
    differently. Compiled in the same context, the step-by-step loop and the scan
    give the same numbers bitwise.
    """
    wide = _rollout.widened(controller, state, obs)
    if wide is None:  # a state without fixed shapes: no loop carry, a plain step
        u, new = controller.step(state, obs)
        return u, new, controller.diagnostics(new)
    state = wide
    u0 = jax.eval_shape(controller.step, state, obs)[0]
    u0 = jnp.zeros(u0.shape, u0.dtype)

    def body(carry: tuple[jax.Array, Any, jax.Array]) -> tuple[jax.Array, Any, jax.Array]:
        i, st, _ = carry
        u, st = controller.step(st, obs)
        return i + 1, st, u

    init = (jnp.zeros_like(trips), state, u0)
    _, state, u = jax.lax.while_loop(lambda c: c[0] < trips, body, init)
    return u, state, controller.diagnostics(state)


def _packed_step(controller: Controller, state: Any, obs: Observation, trips: Any) -> Any:
    """:func:`_controller_step` as a packed program takes it: ``((U, diagnostics), state)``."""
    u, new, diag = _controller_step(controller, state, obs, trips)
    return (u, diag), new


class Stepper:
    """:func:`_controller_step` for a loop that calls it once per sample, on a packed
    state: the step-by-step loop of :func:`simulate` and :class:`iddc.Loop` use it.

    :meth:`start` takes the controller's initial state and returns it packed (one
    buffer per dtype, :mod:`iddc.control._packed`); each call then hands a few
    buffers to the program and back instead of every leaf of the state and the
    diagnostics, which at N = 10 was most of a step's cost. The program runs the
    same one-trip loop between the slices that unpack and the copy that packs, and
    gives the compiled scan's numbers bitwise (``tests/test_loop.py``). Programs are
    kept per controller structure, shared by every loop. A state without fixed
    shapes is stepped unpacked.
    """

    def __init__(self, controller: Controller) -> None:
        self.controller = controller
        #: the packed program (None: the state is stepped unpacked) and its packed params
        self.program: Any = None
        self.params: Any = None

    def start(self, state: Any, obs: Observation) -> Any:
        """The initial ``state``, widened and packed for this controller's program."""
        from .control._packed import ControllerPrograms

        self.program = None
        wide = _rollout.widened(self.controller, state, obs)
        if wide is None:
            return state
        programs = ControllerPrograms(self.controller, wide)
        key = ("iddc.Stepper", _rollout.signature((self.controller, wide, obs)))
        self.program = programs.program(_packed_step, key=key)
        self.params = programs.params
        return programs.pack(wide)

    def __call__(self, state: Any, obs: Observation, trips: Any) -> tuple[Any, Any, Any]:
        """``(U, new state, diagnostics)``; U and the diagnostics as NumPy arrays."""
        if self.program is None:
            u, state, diag = _controller_step(self.controller, state, obs, trips)
            return np.asarray(u), state, {key: np.asarray(v) for key, v in diag.items()}
        out, state = self.program(self.params, state, obs, trips)
        u, diag = self.program.out_host(out)
        return u, state, diag

    def unpack(self, state: Any) -> Any:
        """A state from :meth:`__call__` as the controller's tree (NumPy leaves, read
        in place, where it is packed)."""
        if self.program is None or state is None:
            return state
        return self.program.layout.unpack_host(state)


def _check_arguments(
    plant: Any, controller: Any, steps: Any, seed: Any, divergence_bound: Any,
    measurement_fault: Any,
) -> None:  # fmt: skip
    if not isinstance(plant, Plant):
        raise ParameterError(f"plant must be an iddc.Plant; got {type(plant).__name__}")
    if not isinstance(controller, Controller):
        raise ParameterError(
            f"controller must be an iddc controller; got {type(controller).__name__}"
        )
    if isinstance(steps, bool) or not isinstance(steps, Integral) or steps < 1:
        raise ParameterError(f"steps must be a positive integer; got {steps!r}")
    if isinstance(seed, bool) or not isinstance(seed, Integral) or seed < 0:
        raise ParameterError(f"seed must be a non-negative integer; got {seed!r}")
    if divergence_bound is not None and (
        isinstance(divergence_bound, bool)
        or not isinstance(divergence_bound, Real)
        or not np.isfinite(divergence_bound)
        or divergence_bound <= 0
    ):
        raise ParameterError(
            f"divergence_bound must be a finite number > 0 or None; got {divergence_bound!r}"
        )
    if measurement_fault is not None and not callable(measurement_fault):
        raise ParameterError(
            f"measurement_fault must be a callable fault(k, y) -> y or None; got "
            f"{measurement_fault!r}"
        )
    if controller.n_inputs != plant.m:
        raise ShapeError(
            f"controller {controller.name!r} produces m = {controller.n_inputs} inputs per "
            f"agent but plant {plant.name!r} takes m = {plant.m}"
        )
    model = getattr(controller, "model", None)
    if model is None:
        return
    if getattr(model, "graph", plant.graph) != plant.graph:
        raise ModelError(
            f"controller {controller.name!r} was built for a different graph than plant "
            f"{plant.name!r} ({model.graph!r} vs {plant.graph!r})"
        )
    for dim in ("n", "m"):
        have, want = getattr(model, dim, None), getattr(plant, dim)
        if have is not None and int(have) != want:
            raise ModelError(
                f"controller {controller.name!r} uses a model with {dim} = {have} per agent but "
                f"plant {plant.name!r} has {dim} = {want}"
            )


def _check_change(change: Any, plant: Plant) -> tuple[int, Plant]:
    """``(k, plant2)`` validated; ``(huge, plant)`` when there is no change."""
    if change is None:
        return 2**62, plant
    try:
        k, other = change
    except (TypeError, ValueError):
        raise ParameterError(f"plant_change must be a pair (k, Plant); got {change!r}") from None
    if isinstance(k, bool) or not isinstance(k, Integral) or k < 0:
        raise ParameterError(f"plant_change step must be an integer >= 0; got {k!r}")
    if not isinstance(other, Plant):
        raise ParameterError(f"plant_change needs an iddc.Plant; got {type(other).__name__}")
    if other.graph != plant.graph or (other.n, other.m) != (plant.n, plant.m):
        raise ShapeError(
            f"plant_change: plant {other.name!r} has another graph or dimensions than "
            f"{plant.name!r} (n={other.n}, m={other.m} vs n={plant.n}, m={plant.m})"
        )
    if other.lags != plant.lags or other._windowed != plant._windowed:
        raise ShapeError(
            f"plant_change: plant {other.name!r} has lags={other.lags} (time-varying: "
            f"{other.time_varying}) but {plant.name!r} has lags={plant.lags} (time-varying: "
            f"{plant.time_varying}); the true past windows carry over, so both need the "
            f"same lags, and both or neither a window form (lags or time_varying)"
        )
    return int(k), other


def _measure(
    plant: Plant, Y: np.ndarray, key: jax.Array, dtype: Any, k: int,
    fault: MeasurementFault | None,
) -> np.ndarray:  # fmt: skip
    """``y(k)`` as the controller would see it, non-finite entries meaning "missing"."""
    shape = (plant.n_agents, plant.n)
    y = np.array(plant.measure(jnp.asarray(Y, dtype), key), dtype=float)
    if y.shape != shape:
        raise ShapeError(f"plant.measure returned shape {y.shape} at step {k}; expected {shape}")
    if fault is not None:
        out = fault(k, y.copy())
        if out is None:
            return np.full(shape, np.nan)
        try:
            y = np.array(out, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ShapeError(
                f"measurement_fault returned {type(out).__name__} at step {k}; expected a "
                f"numeric array of shape {shape} or None"
            ) from exc
        if y.shape != shape:
            raise ShapeError(
                f"measurement_fault returned shape {y.shape} at step {k}; expected {shape}"
            )
    return y


def simulate(
    plant: Plant,
    controller: Controller,
    reference: Any,
    steps: int,
    *,
    seed: int = 0,
    y0: Any = None,
    divergence_bound: float | None = None,
    measurement_fault: MeasurementFault | None = None,
    plant_change: tuple[int, Plant] | None = None,
    progress: bool = False,
    compiled: bool | None = None,
) -> Trajectory:
    """Run ``controller`` on ``plant`` for ``steps`` steps against ``reference``.

    Each step k: measure ``y(k)`` (plant output plus the plant's seeded noise, then
    ``measurement_fault`` if given), call ``controller.step`` (jitted) for ``U(k)``,
    apply it through ``plant.step`` (saturation to D_u inside). Faults never produce
    garbage silently:

    - a non-finite or missing measurement of agent i is replaced by agent i's last
      valid one (at k = 0: the initial output), flagged in ``Trajectory.held`` and
      passed to the controller with ``Observation.valid[i] = False``; the loop goes on;
    - the run stops early, with a :class:`~iddc.Status` and a message, when the plant
      step (or its measurement) raises (``PLANT_FAILED``), the controller returns a
      non-finite input (``NONFINITE_INPUT``), or the plant output is non-finite or
      ``‖E(k)‖_∞`` exceeds ``divergence_bound`` (``DIVERGED``); everything up to that
      step is kept;
    - inputs on a bound of D_u (or outside it, clipped here) are flagged in
      ``diagnostics["saturated"]``; IDDOTTC's regularised gain solve flags
      ``ill_conditioned``.

    Parameters
    ----------
    plant : Plant
        A JAX plant, or a black-box one (:meth:`Plant.from_numpy`): stepped on the
        host, step by step, after ``plant.reset(y(0))``; a step whose output is
        unusable (wrong shape, non-finite on its first call) raises its PlantError.
        A plant with ``lags`` (or a time-varying one) is stepped with its true past
        windows, from Y(-j) = Y(0) and U(-j) = 0, and the step index k.
    controller : Controller
    reference : array_like (T + 2, N, n)
        Longer in time is allowed (see :func:`iddc.reference.check_reference`).
    steps : int, T ≥ 1
    seed : int ≥ 0
        Seed of the measurement noise.
    y0 : array_like, optional
        Initial output (N, n) or (n,); default ``plant.y0``.
    divergence_bound : float > 0, optional
        Default: 10 × the largest bound of D_y.
    measurement_fault : callable, optional
        ``measurement_fault(k, y) -> y'`` sees each measured ``y(k)`` (an (N, n)
        float array) and returns what the sensors deliver: the same shape, with NaN
        or inf where a value is lost, or ``None`` when the whole measurement is
        missing. For fault-injection experiments.
    plant_change : (k, Plant), optional
        From step k on the system evolves as the second plant (same graph, n, m,
        lags and boxes): a plant whose parameters change mid-run. Measurement noise stays
        the first plant's.
    progress : bool
        Show a progress bar.
    compiled : bool, optional
        Run the loop as compiled chunks of ``lax.scan`` (:mod:`iddc._rollout`: no
        host round trip per step, one program per plant and controller structure)
        or step by step in Python. Default (None): compiled whenever the plant is a
        JAX function (its class keeps ``Plant.step``/``Plant.measure`` and its step
        makes no host callback) and there is no ``measurement_fault`` hook; both give
        the same trajectories (bitwise on CPU in float64 with XLA's default code
        generator; with the one :func:`iddc.prefer_fast_compilation` selects, bitwise
        too except for ``IDDOTTC.plus``, to rounding, about 1e-14). ``True`` where
        that is not possible is a ParameterError.

    Returns
    -------
    Trajectory

    Raises
    ------
    ParameterError
        For a bad plant, controller, ``steps``, ``seed``, ``divergence_bound`` or
        ``measurement_fault``, or a non-finite reference.
    ShapeError
        For a reference or ``y0`` of the wrong shape, a reference too short for the
        horizon, or a controller with another m than the plant.
    ModelError
        For a controller whose model was built for another graph or other n, m.

    Examples
    --------
    >>> import iddc
    >>> plant = iddc.benchmarks.make("ring4_siso")
    >>> ref = iddc.benchmarks.default_reference("ring4_siso", 50)
    >>> traj = iddc.simulate(plant, iddc.Oracle(plant), ref, 50)
    >>> traj.Y.shape
    (51, 4, 1)
    """
    _check_arguments(plant, controller, steps, seed, divergence_bound, measurement_fault)
    steps = int(steps)
    change_at, changed = _check_change(plant_change, plant)
    ref = check_reference(reference, steps, plant.n_agents, plant.n)
    if divergence_bound is None:
        divergence_bound = 10.0 * float(
            max(np.abs(plant.y_lower).max(), np.abs(plant.y_upper).max())
        )
    Y = np.asarray(plant.y0 if y0 is None else plant._initial(y0), float)
    dtype = _rollout.working_dtype(controller)
    keys = _rollout.noise_keys(int(seed), steps + 1)
    plants = {id(plant): plant, id(changed): changed}.values()
    for p in plants:  # a black-box plant with internal state restarts at y(0)
        if isinstance(p, BlackBoxPlant):
            p.reset(Y)
    possible = measurement_fault is None and all(_rollout.can_compile(p, dtype) for p in plants)
    if compiled and not possible:
        raise ParameterError(
            "compiled=True needs a plant that is a JAX function (no overridden step/measure, "
            "no host callback) and no measurement_fault hook; use compiled=None or False"
        )
    args = (plant, controller, ref, steps, Y, dtype, keys, change_at, changed, divergence_bound)
    bar = _progress(progress, steps, controller.name)
    try:
        parts = _rollout.run(*args, bar) if possible and compiled is not False else None
        if parts is None:
            parts = _run_loop(*args, measurement_fault, bar)
    finally:
        if bar is not None:
            bar[0].stop()
    return _trajectory(plant, controller, ref, seed, steps, *parts)


def _run_loop(
    plant: Plant, controller: Controller, ref: np.ndarray, steps: int, Y: np.ndarray,
    dtype: Any, keys: jax.Array, change_at: int, changed: Plant, divergence_bound: float,
    measurement_fault: MeasurementFault | None, bar: Any,
) -> tuple[Any, ...]:  # fmt: skip
    """The loop step by step in Python: for plants that are not JAX functions (a
    subclass whose step or sensor is Python code, a host callback) and fault hooks."""
    Ys, Yms, Us, helds, diags = [Y], [], [], [], []
    status, message = Status.SUCCESS, Status.SUCCESS.message
    last_valid = Y.copy()  # the preset initial output stands in for a lost y(0)
    state, stepper, trips = None, Stepper(controller), np.asarray(1, np.int32)
    windows = plant._windowed  # the true past windows, Y(-j) = Y(0) and U(-j) = 0
    y_past, u_past = _lagged.initial_past(plant, Y, np) if windows else (None, None)
    for k in range(steps + 1):
        try:
            y_meas = _measure(plant, Y, keys[k], dtype, k, measurement_fault)
        except ShapeError:
            raise
        except Exception as exc:  # a user plant's sensor may raise; keep what we have
            status = Status.PLANT_FAILED
            message = (
                f"{Status.PLANT_FAILED.message} (measurement at step {k}: "
                f"{type(exc).__name__}: {exc})"
            )
            break
        valid = np.all(np.isfinite(y_meas), axis=1)
        y_meas = np.where(valid[:, None], y_meas, last_valid)
        last_valid = y_meas
        Yms.append(y_meas)
        helds.append(~valid)
        if k == steps:
            break
        obs = Observation(np.asarray(k, np.int32), y_meas.astype(dtype), valid)
        if state is None:
            state = _rollout.init_controller(
                controller, np.asarray(ref, dtype), jnp.asarray(y_meas, dtype)
            )
            state = stepper.start(state, obs)
        u, state, diag = stepper(state, obs, trips)
        u = np.array(u, float)
        if not np.all(np.isfinite(u)):
            status, message = _rollout.nonfinite_input(k, u)
            break
        try:
            active = changed if k >= change_at else plant
            past = {"y_past": y_past, "u_past": u_past, "k": k} if windows else {}
            if isinstance(active, BlackBoxPlant):  # host code: the float64 state as it is
                Y_next = active.step(Y, u, **past)
            else:
                Y_j, u_j = jnp.asarray(Y, dtype), jnp.asarray(u, dtype)
                if windows:  # the windows as the compiled loop carries them
                    past = {"y_past": jnp.asarray(y_past, dtype),
                            "u_past": jnp.asarray(u_past, dtype), "k": np.int32(k)}  # fmt: skip
                Y_next = np.asarray(active.step(Y_j, u_j, **past), float)
            if Y_next.shape != Y.shape:
                raise ShapeError(f"plant.step returned shape {Y_next.shape}; expected {Y.shape}")
        except PlantError:  # a black-box step's output unusable (shape; first call non-finite)
            raise
        except Exception as exc:  # a user plant may raise; keep what we have
            status = Status.PLANT_FAILED
            message = f"{Status.PLANT_FAILED.message} (step {k}: {type(exc).__name__}: {exc})"
            break
        u_applied = np.clip(u, plant.u_lower, plant.u_upper)
        Us.append(u_applied)
        diags.append(_rollout.with_saturation(diag, u, u_applied, plant))
        Ys.append(Y_next)
        if windows:  # U(k) as the active plant took it (the compiled loop's arithmetic)
            if isinstance(active, BlackBoxPlant):
                taken = np.clip(u, active.u_lower, active.u_upper)
            else:
                taken = np.asarray(active.saturate(jnp.asarray(u, dtype)), float)
            y_past = _local.shift_past(y_past, np.asarray(Y))  # host arrays: NumPy shifts
            u_past = _local.shift_past(u_past, np.asarray(taken))
        Y = Y_next
        if bar is not None:
            bar[0].update(bar[1], advance=1)
        finite = np.all(np.isfinite(Y_next), axis=1)
        if not finite.all():
            status, message = _rollout.nonfinite_output(k + 1, Y_next)
            break
        err = np.abs(Y_next - ref[k + 1])
        if err.max() > divergence_bound:
            status, message = _rollout.beyond_bound(k + 1, err, divergence_bound)
            break
    T = len(Us)
    Ys = Ys[: T + 1]
    Yms = Yms[: T + 1]
    if len(Yms) < T + 1 and status == Status.PLANT_FAILED:  # y(T) could not be measured
        Yms.append(last_valid)
        helds.append(np.ones(plant.n_agents, bool))
    while len(Yms) < T + 1:  # stopped right after a plant step: measure once more
        Yms.append(Ys[len(Yms)])
        helds.append(np.zeros(plant.n_agents, bool))
    diagnostics = (
        {key: np.stack([np.asarray(d[key]) for d in diags]) for key in diags[0]} if diags else {}
    )
    U = np.stack(Us) if Us else np.zeros((0, plant.n_agents, plant.m))
    return np.stack(Ys), np.stack(Yms), U, np.stack(helds[: T + 1]), diagnostics, status, message


def _trajectory(
    plant: Plant, controller: Controller, ref: np.ndarray, seed: int, steps: int,
    Ys: np.ndarray, Yms: np.ndarray, U: np.ndarray, held: np.ndarray,
    diagnostics: dict[str, np.ndarray], status: Status, message: str,
) -> Trajectory:  # fmt: skip
    return Trajectory(
        controller=controller.name,
        plant=plant.name,
        Y=Ys,
        Y_measured=Yms,
        U=U,
        reference=ref,
        diagnostics=diagnostics,
        held=held,
        status=status,
        message=message,
        facts={"seed": int(seed), "steps_requested": steps},
        hyperparameters=hyperparameters(controller),
        dt=getattr(plant, "dt", 1.0),
        output_names=getattr(plant, "output_names", None),
        input_names=getattr(plant, "input_names", None),
    )


def hyperparameters(controller: Controller) -> dict[str, Any]:
    """The controller's scalar hyper-parameters as JSON-ready values: its fields that
    are Python scalars or strings, or 0-d arrays (numeric hyper-parameters are array
    leaves, so that values share compiled code); arrays, models and plants are left
    out. Recorded on every :class:`Trajectory`."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(controller):  # type: ignore[arg-type]
        value = getattr(controller, f.name, None)
        if isinstance(value, bool | int | float | str):
            out[f.name] = value
        elif isinstance(value, np.ndarray | jax.Array) and np.ndim(value) == 0:
            item = np.asarray(value)[()]  # a NumPy scalar of the leaf's dtype
            # its shortest repr: a float32 0.99 is recorded as 0.99, not 0.9900000095
            out[f.name] = item.item() if item.dtype.kind in "biu" else float(str(item))
    return out


def _progress(enabled: bool, total: int, label: str) -> Any:
    if not enabled:
        return None
    from rich.progress import Progress

    prog = Progress(transient=True)
    prog.start()
    return prog, prog.add_task(f"closed loop: {label}", total=total)
