"""A loop for hardware: one compiled controller step per sample, the state kept inside.

:func:`iddc.simulate` closes the loop around a simulated plant. On a real system the
loop belongs to the caller: once per sample it reads the sensors, asks the
controller for the input and applies it. :class:`Loop` is that call::

    loop = iddc.Loop(controller, reference)
    while running:
        u = loop(read_sensors())      # y(k) (N, n) in, U(k) (N, m) out; k advances
        apply(u)

It does for one sample exactly what :func:`iddc.simulate`'s step-by-step loop does:
a non-finite row of ``y`` (or one that ``valid`` marks False) is replaced by that
agent's last valid measurement (at k = 0 by ``y0``) and passed to the controller with
``Observation.valid[i] = False``; the controller's ``init`` runs on the first
(held) measurement; every step is the same compiled program (one per controller
structure, shared by every Loop and by :func:`iddc.simulate`). Driven by hand with a
plant's ``step``, it gives :func:`iddc.simulate`'s inputs and outputs bitwise
(``tests/test_loop.py``).
"""

from __future__ import annotations

import types
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import _rollout
from ._errors import ParameterError, ParameterTypeError, ShapeError, Status
from .control._base import Controller, Observation
from .model._model import dtype_name
from .reference import check_reference
from .simulation import Stepper, hyperparameters
from .trajectory import Trajectory

__all__ = ["Loop"]


class Loop:
    """A real-time control loop: ``u = loop(y)`` once per sample.

    Parameters
    ----------
    controller : iddc.Controller
        Any iddc controller (:class:`iddc.IDDOTTC`, a baseline, your own subclass).
    reference : array_like (T + 2, N, n)
        The reference ``Y*`` the controllers use (:func:`iddc.reference.check_reference`);
        it allows T steps, k = 0 … T − 1. N and n must be the controller's (its
        model's) where it has them.
    y0 : array_like (N, n) or (n,), optional
        The output that stands in for an agent whose y(0) is missing or invalid
        (default zeros, the rest state; :func:`iddc.simulate` uses the plant's ``y0``).
    dtype : float32 or float64, optional
        The dtype measurements and the reference are passed to the controller in;
        default the controller's (its model's), else float32, as :func:`iddc.simulate`.

    Attributes
    ----------
    k : int
        The index of the next step (the number of inputs computed so far).
    steps : int
        T, the number of steps the reference allows.
    state : the controller's state after the last step (None before the first), as NumPy
        arrays read in place from the compiled step's output; read-only.
    diagnostics : dict of NumPy arrays, the controller's per-step series of the last
        step (``{}`` before the first).

    Raises
    ------
    ParameterTypeError
        For a controller that is not an :class:`iddc.Controller`.
    ShapeError
        For a reference that is not (T + 2, N, n) with T ≥ 1 and the controller's N,
        n, or a ``y0`` of the wrong shape.
    ParameterError
        For a non-finite reference or ``y0``, or a dtype other than float32/float64.

    Examples
    --------
    >>> import iddc
    >>> plant = iddc.benchmarks.make("ring4_siso")
    >>> ref = iddc.benchmarks.default_reference("ring4_siso", 20)
    >>> loop = iddc.Loop(iddc.PID(plant), ref)
    >>> u = loop(plant.y0)                  # y(0) measured: U(0) back
    >>> u.shape, loop.k
    ((4, 1), 1)
    >>> Y = plant.step(plant.y0, u)         # the plant moves; next sample
    >>> u = loop(Y, valid=[True, True, False, True])   # agent 2's sensor failed
    >>> int(loop.trajectory(plant.step(Y, u)).held.sum())
    1
    """

    def __init__(
        self, controller: Controller, reference: Any, *, y0: Any = None, dtype: Any = None
    ) -> None:
        if not isinstance(controller, Controller):
            raise ParameterTypeError(
                f"controller must be an iddc.Controller (IDDOTTC, a baseline or a subclass); "
                f"got {type(controller).__name__}"
            )
        self._controller = controller
        self._ref = _reference(reference, controller)
        self._shape = self._ref.shape[1:]
        self._dtype = _rollout.working_dtype(controller) if dtype is None else _dtype(dtype)
        self._ref_in = jnp.asarray(self._ref, self._dtype)
        self._trips = np.asarray(1, np.int32)
        self._box = _input_box(controller)
        self._y0 = self._initial(y0)
        self._stepper = Stepper(controller)
        self.reset()

    # ------------------------------------------------------------------ the step
    def __call__(self, y: Any, valid: Any = None) -> np.ndarray:
        """One sample: the measured outputs ``y(k)`` (N, n) in, the input ``U(k)`` (N, m)
        out (a float64 NumPy array, inside the controller's D_u); k advances.

        ``valid`` : (N,) bool, optional, False for an agent whose measurement is not to
        be used. Such a row, and any row with a NaN or inf, is held at the agent's last
        valid measurement (at k = 0 at ``y0``) and flagged to the controller.

        A single agent (N = 1) may give ``y`` as (n,), a number when n = 1, and
        ``valid`` as one bool; ``U(k)`` is still (1, m).

        Raises
        ------
        ShapeError
            For ``y`` not of shape (N, n) or ``valid`` not (N,), or a step beyond the
            reference (k = T).
        ParameterTypeError
            For a non-numeric ``y`` or a ``valid`` that is not boolean.
        FloatingPointError
            When the controller returns a non-finite input (the message names the step
            and the agents); the loop is then stopped (every later call raises it again)
            until :meth:`reset`, and :meth:`trajectory` ends there with status
            ``NONFINITE_INPUT``.
        """
        if self._stopped is not None:
            raise FloatingPointError(self._stopped)
        k = self._k
        if k >= self.steps:
            raise ShapeError(
                f"step k = {k} is beyond the reference: it has {self._ref.shape[0]} rows "
                f"(T + 2 for T = {self.steps} steps, k = 0 … {self.steps - 1}); build the "
                f"Loop with a longer reference"
            )
        y_meas, ok = self._hold(y, valid)
        self._last_valid = y_meas
        self._Y.append(y_meas)
        self._held.append(~ok)
        # NumPy arguments: transfers, no eager conversion ops (one program per step)
        y_in = y_meas.astype(self._dtype)
        state = self._state
        obs = Observation(np.asarray(k, np.int32), y_in, ok)
        if state is None:
            state = _rollout.init_controller(self._controller, self._ref_in, jnp.asarray(y_in))
            state = self._stepper.start(state, obs)
        u, state, diag = self._stepper(state, obs, self._trips)
        u = np.array(u, float)
        if not np.all(np.isfinite(u)):
            self._status, self._stopped = _rollout.nonfinite_input(k, u)
            raise FloatingPointError(self._stopped)
        self._state, self._diag = state, diag
        self._U.append(u)
        self._diags.append(diag)
        self._k = k + 1
        return u

    def reset(self, y0: Any = None) -> None:
        """Start again at k = 0 with the controller's initial state (built from the next
        measurement); the record is cleared. ``y0`` replaces the stand-in for a lost
        y(0) (None keeps the current one)."""
        if y0 is not None:
            self._y0 = self._initial(y0)
        self._k = 0
        self._state: Any = None  # packed, where the stepper packs it
        self._diag: dict[str, Any] = {}
        self._last_valid = self._y0
        self._Y: list[np.ndarray] = []
        self._U: list[np.ndarray] = []
        self._held: list[np.ndarray] = []
        self._diags: list[dict[str, Any]] = []
        self._status, self._stopped = Status.SUCCESS, None

    # ---------------------------------------------------------------- read-outs
    @property
    def k(self) -> int:
        return self._k

    @property
    def steps(self) -> int:
        return self._ref.shape[0] - 2

    @property
    def state(self) -> Any:
        return self._stepper.unpack(self._state)

    @property
    def diagnostics(self) -> dict[str, np.ndarray]:
        return {key: np.asarray(v) for key, v in self._diag.items()}

    def trajectory(
        self, y: Any = None, valid: Any = None, *, plant: str = "hardware"
    ) -> Trajectory:
        """What has been run so far, as an :class:`iddc.Trajectory`.

        On hardware the true outputs are unknown: ``Y`` holds the measured outputs as
        the controller saw them (held where invalid), the same as ``Y_measured``; ``U``
        the inputs returned, ``held`` the flags, ``diagnostics`` the controller's
        series (with ``saturated`` as :func:`iddc.simulate` records it).

        Parameters
        ----------
        y, valid : optional
            The measurement y(k) after the last input (checked and held like a step's).
            With it the record covers all k steps; without it the last input, whose
            outcome is not measured yet, is left out (T = k − 1). After a non-finite
            input the record ends at that step and already holds its measurement.
        plant : str
            The name recorded for the system.
        """
        Y, U, held, diags = list(self._Y), list(self._U), list(self._held), self._diags
        if self._stopped is None and y is not None:
            y_last, ok = self._hold(y, valid)
            Y.append(y_last)
            held.append(~ok)
        elif self._stopped is None and U:
            U, diags = U[:-1], diags[:-1]
        N = self._shape[0]
        T = len(U)
        if not Y:  # nothing run: y(0) stands in
            Y, held = [self._y0], [np.zeros(N, bool)]
        u = np.stack(U) if U else np.zeros((0, N, self._controller.n_inputs))
        diag = {key: np.stack([np.asarray(d[key]) for d in diags]) for key in diags[0]} if T else {}
        if T and self._box is not None:
            diag = _rollout.with_saturation(diag, u, u, self._box, axis=2)
        Ys = np.stack(Y[: T + 1])
        return Trajectory(
            controller=self._controller.name,
            plant=str(plant),
            Y=Ys,
            Y_measured=Ys.copy(),
            U=u,
            reference=self._ref.copy(),
            diagnostics=diag,
            held=np.stack(held[: T + 1]),
            status=self._status,
            message=self._stopped or Status.SUCCESS.message,
            hyperparameters=hyperparameters(self._controller),
        )

    def __repr__(self) -> str:
        return f"Loop({self._controller.name!r}, k={self._k}, steps={self.steps})"

    # ---------------------------------------------------------------- checks
    def _hold(self, y: Any, valid: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(y, ok)``: the measurement checked, with the hold of iddc.simulate's loop
        (a non-finite or invalid row replaced by the agent's last valid one)."""
        y = self._measurement(y)
        ok = np.all(np.isfinite(y), axis=1) & self._mask(valid)
        return np.where(ok[:, None], y, self._last_valid), ok

    def _measurement(self, y: Any) -> np.ndarray:
        arr = _numeric(y, "y", f"{self._shape} (N, n)")
        if self._shape[0] == 1 and arr.size == self._shape[1] and arr.ndim <= 1:
            arr = arr.reshape(self._shape)  # one agent: (n,) or, for n = 1, a number
        if arr.shape != self._shape:
            raise ShapeError(
                f"y must have shape {self._shape} (N, n), the measured outputs of every "
                f"agent; got shape {arr.shape}"
            )
        return arr

    def _mask(self, valid: Any) -> np.ndarray:
        N = self._shape[0]
        if valid is None:
            return np.ones(N, bool)
        arr = np.asarray(valid)
        if N == 1 and arr.shape == ():
            arr = arr.reshape(1)  # one agent: one flag
        if arr.dtype != np.bool_:
            raise ParameterTypeError(
                f"valid must be a boolean array of shape ({N},) (True where agent i's "
                f"measurement is valid); got dtype {arr.dtype}"
            )
        if arr.shape != (N,):
            raise ShapeError(f"valid must have shape ({N},), one flag per agent; got {arr.shape}")
        return arr

    def _initial(self, y0: Any) -> np.ndarray:
        N, n = self._shape
        if y0 is None:
            return np.zeros((N, n))
        arr = _numeric(y0, "y0", f"({N}, {n}) or ({n},)")
        if arr.shape == (n,):
            arr = np.broadcast_to(arr, (N, n)).copy()
        if arr.shape != (N, n):
            raise ShapeError(f"y0 must have shape ({N}, {n}) or ({n},); got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ParameterError(f"y0 must be finite; got {arr.tolist()}")
        return arr


def _numeric(value: Any, name: str, shape: str) -> np.ndarray:
    """``value`` as a float array; a ParameterTypeError naming ``name`` and the
    expected ``shape`` when it is not numeric."""
    try:
        return np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterTypeError(
            f"{name} must be a numeric array of shape {shape}; got {type(value).__name__}"
        ) from exc


def _dimensions(controller: Controller) -> tuple[int, int] | None:
    """(N, n) of the controller (its model's, or its own fields), None when unknown."""
    model = getattr(controller, "model", None)
    for obj, agents in ((model, "graph"), (controller, "n_agents")):
        value, n = getattr(obj, agents, None), getattr(obj, "n", None)
        if value is not None and n is not None:
            N = value.n_agents if agents == "graph" else value
            return int(N), int(n)
    return None


def _reference(reference: Any, controller: Controller) -> np.ndarray:
    """The reference as a float64 (T + 2, N, n) array, T ≥ 1, of the controller's N, n."""
    try:
        a = np.asarray(reference, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ShapeError(
            f"reference must be a numeric (T + 2, N, n) array; got {type(reference).__name__}"
        ) from exc
    dims = _dimensions(controller)
    if dims is None:
        dims = a.shape[1:] if a.ndim == 3 else (1, 1)
    steps = max(a.shape[0] - 2, 1) if a.ndim == 3 else 1
    return check_reference(a, steps, *dims)


def _dtype(dtype: Any) -> Any:
    return np.dtype(dtype_name(dtype))


def _input_box(controller: Controller) -> Any:
    """The controller's D_u as an object with ``u_lower``, ``u_upper`` (for the
    saturation flags of :meth:`Loop.trajectory`), None when it has none."""
    for obj in (controller, getattr(controller, "model", None)):
        lo, hi = getattr(obj, "u_lower", None), getattr(obj, "u_upper", None)
        if lo is not None and hi is not None:
            return types.SimpleNamespace(
                u_lower=np.asarray(jax.device_get(lo), float),
                u_upper=np.asarray(jax.device_get(hi), float),
            )
    return None
