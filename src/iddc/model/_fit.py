"""Fitting f̂ to recorded data (ALGORITHM.md §3): all agents in one batched job.

The loss is the mean over agents of each agent's one-step mean squared error in
normalised target units. The agents share no parameters, and Adam normalises each
parameter's step by its own gradient scale, so the N problems stay independent:
one jitted update (``jax.vmap`` over agents inside ``jax.grad``) advances all of
them, and each agent keeps its own best-on-validation parameters (per-agent early
stopping). Each epoch's minibatch loop is one ``lax.scan``; within a minibatch step the
agents are processed in chunks of about ``AGENT_CHUNK`` (``lax.map``), so that one
chunk's activations stay in cache instead of streaming every agent's through memory.

Cost. One epoch costs about ``N · n_train`` network passes (forward and backward),
so ``epochs="auto"`` (the default) keeps 200 epochs while ``N · n_train`` is at most
``WORK_BUDGET / 200`` (every small plant) and spends a fixed work budget above it,
never fewer than ``MIN_AUTO_EPOCHS`` epochs. Measured on ``scalable_ring`` with
2,000 samples per agent (1,600 for training), validation one-step RMSE over the output
spread, median (worst) over agents: 40 epochs 1.9 % (3.3 %), 75 epochs 1.2 % (1.7 %),
200 epochs 0.7 % (1.0 %). 1,000 agents take 75 epochs, about 90 s on two cores.
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Callable
from numbers import Integral, Real
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._errors import DataError, ParameterError
from ..graph import Graph
from . import _network
from ._metrics import evaluate, to_json_ready
from ._model import FitRecord, Model, dtype_name

__all__ = ["fit"]

#: Fewest training transitions per agent ``fit`` accepts.
MIN_TRAIN_SAMPLES = 20
#: Fewest validation transitions per agent ``fit`` accepts.
MIN_VALIDATION_SAMPLES = 5
#: Ridge strength (times the number of samples) of the linear part's initial fit.
RIDGE = 1e-3
#: A validation loss must fall by this fraction to count as an improvement.
MIN_REL_IMPROVEMENT = 1e-4
#: Final learning rate of the cosine schedule, as a fraction of the initial one.
FINAL_LR_FRACTION = 0.02
#: Agents per chunk of a training step (a chunk's activations fit in the L2 cache).
AGENT_CHUNK = 50
#: ``epochs="auto"``: most, fewest epochs and the work budget in agent-sample passes
#: (``N · n_train · epochs``); 1.2e8 is about a minute of training on two CPU cores.
MAX_AUTO_EPOCHS = 200
MIN_AUTO_EPOCHS = 40
WORK_BUDGET = 1.2e8


def auto_epochs(n_agents: int, n_train: int) -> int:
    """The epoch count of ``epochs="auto"``: 200 while ``N · n_train · 200`` fits the work
    budget, the budget's worth of epochs above it, at least ``MIN_AUTO_EPOCHS``.

    >>> auto_epochs(4, 2400), auto_epochs(1000, 1600), auto_epochs(10000, 1600)
    (200, 75, 40)
    """
    budget = int(WORK_BUDGET // max(1, n_agents * n_train))
    return max(MIN_AUTO_EPOCHS, min(MAX_AUTO_EPOCHS, budget))


def _is_int(v: Any) -> bool:
    return isinstance(v, Integral) and not isinstance(v, bool)


def _is_real(v: Any) -> bool:
    return isinstance(v, Real) and not isinstance(v, bool) and math.isfinite(float(v))


# name -> (test, what is expected); checked at the call (scikit-learn style).
_CONSTRAINTS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "epochs": (lambda v: v == "auto" or (_is_int(v) and v >= 1), '"auto" or an integer >= 1'),
    "batch_size": (lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "learning_rate": (lambda v: _is_real(v) and v > 0, "a finite number > 0"),
    "weight_decay": (lambda v: _is_real(v) and v >= 0, "a finite number >= 0"),
    "validation": (lambda v: _is_real(v) and 0 < v < 1, "a fraction in (0, 1)"),
    "patience": (lambda v: _is_int(v) and v >= 1, "an integer >= 1"),
    "seed": (_is_int, "an integer"),
    "quiet": (lambda v: isinstance(v, bool), "True or False"),
}


def _check_hyper(hidden: Any, activation: Any, **values: Any) -> tuple[int, ...]:
    for name, value in values.items():
        test, expected = _CONSTRAINTS[name]
        if not test(value):
            raise ParameterError(f"{name} must be {expected}; got {value!r}")
    try:
        widths = tuple(hidden)
    except TypeError as exc:
        raise ParameterError(
            f"hidden must be a sequence of positive integers; got {hidden!r}"
        ) from exc
    if not widths or not all(_is_int(h) and h >= 1 for h in widths):
        raise ParameterError(
            f"hidden must be a non-empty sequence of positive integers; got {hidden!r}"
        )
    if activation not in _network.ACTIVATIONS:
        raise ParameterError(
            f"activation must be one of {sorted(_network.ACTIVATIONS)}; got {activation!r}"
        )
    return tuple(int(h) for h in widths)


def _read_dataset(dataset: Any) -> tuple[Graph, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """graph, Y (T+1, N, n), U (T, N, m), u_lower, u_upper (N, m) of a Dataset-like object."""
    graph = getattr(dataset, "graph", None)
    if not isinstance(graph, Graph):
        raise DataError(
            f"fit needs a Dataset (with .graph, .Y, .U, .u_lower, .u_upper); got "
            f"{type(dataset).__name__}"
        )
    Y = np.asarray(dataset.Y, dtype=float)
    U = np.asarray(dataset.U, dtype=float)
    N = graph.n_agents
    if Y.ndim != 3 or U.ndim != 3 or Y.shape[1] != N or U.shape[1] != N:
        raise DataError(
            f"dataset arrays must be Y (T + 1, {N}, n) and U (T, {N}, m); got {Y.shape} and "
            f"{U.shape}"
        )
    if Y.shape[0] != U.shape[0] + 1:
        raise DataError(
            f"Y must have one more time step than U; got {Y.shape[0]} and {U.shape[0]}"
        )
    bad = np.flatnonzero(~(np.isfinite(Y).all(axis=(0, 2)) & np.isfinite(U).all(axis=(0, 2))))
    if bad.size:
        raise DataError(
            f"the data of agents {bad[:10].tolist()}{' ...' if bad.size > 10 else ''} contain "
            f"non-finite values (NaN or inf)"
        )
    m = U.shape[2]
    lo = getattr(dataset, "u_lower", None)
    hi = getattr(dataset, "u_upper", None)
    lo = U.min(axis=0) if lo is None else np.broadcast_to(np.asarray(lo, float), (N, m))
    hi = U.max(axis=0) if hi is None else np.broadcast_to(np.asarray(hi, float), (N, m))
    return graph, Y, U, lo, hi


class _TrainState(NamedTuple):
    params: Any
    opt_state: Any
    best: Any
    best_val: jax.Array  # (N,)
    since: jax.Array  # (N,) epochs since the last improvement
    best_epoch: jax.Array  # (N,)
    key: jax.Array


def _agent_mse(
    params_i: Any, v: jax.Array, v0: jax.Array, t: jax.Array, activation: str
) -> jax.Array:
    return jnp.mean((_network.agent_scaled(params_i, v, v0, activation) - t) ** 2)


def _chunk_plan(n_agents: int) -> tuple[int, int]:
    """(number of chunks, agents per chunk) for ``n_agents`` (padded up to their product)."""
    if n_agents <= AGENT_CHUNK:
        return 1, n_agents
    n_chunks = -(-n_agents // AGENT_CHUNK)
    return n_chunks, -(-n_agents // n_chunks)


def _pad_agents(tree: Any, n_pad: int) -> Any:
    """Append ``n_pad`` all-zero agents along the leading axis of every leaf."""
    if n_pad == 0:
        return tree
    return jax.tree_util.tree_map(
        lambda a: jnp.concatenate([a, jnp.zeros((n_pad, *a.shape[1:]), a.dtype)]), tree
    )


def _by_chunks(fn: Callable[..., Any], n_chunks: int, *args: Any) -> Any:
    """``fn(*args)`` for agent-major args, evaluated chunk by chunk with ``lax.map``.

    Every agent's result depends on its own rows only (the agents share nothing), so
    this equals ``fn(*args)``; it only bounds the working set.
    """
    if n_chunks == 1:
        return fn(*args)
    split = jax.tree_util.tree_map(lambda a: a.reshape(n_chunks, -1, *a.shape[1:]), args)
    out = jax.lax.map(lambda a: fn(*a), split)
    return jax.tree_util.tree_map(lambda a: a.reshape(-1, *a.shape[2:]), out)


@functools.lru_cache(maxsize=16)
def _make_epoch(
    activation: str,
    n_hidden: int,
    n_batches: int,
    batch: int,
    learning_rate: float,
    decay_steps: int,
    weight_decay: float,
    n_chunks: int = 1,
) -> tuple[optax.GradientTransformation, Callable[..., tuple[_TrainState, jax.Array]]]:
    """The optimiser and the jitted epoch; cached so that repeated fits with the same
    configuration (sweeps, tests) compile once."""
    schedule = optax.cosine_decay_schedule(
        learning_rate, decay_steps=decay_steps, alpha=FINAL_LR_FRACTION
    )
    decay_mask = {
        "linear": False,
        "hidden": [{"w": True, "b": False} for _ in range(n_hidden)],
        "out": {"w": True},
    }
    opt = optax.adamw(schedule, weight_decay=weight_decay, mask=decay_mask)
    per_agent = jax.vmap(functools.partial(_agent_mse, activation=activation))

    def loss(params: Any, V: jax.Array, v0: jax.Array, t: jax.Array) -> jax.Array:
        # N × (mean over agents): Adam is scale-free, so this only keeps eps independent of N.
        return per_agent(params, V, v0, t).sum()

    grad = jax.grad(loss)

    def epoch(
        state: _TrainState, epoch_no: jax.Array, data: tuple
    ) -> tuple[_TrainState, jax.Array]:
        V, v0, t, Vv, tv = data
        key, sub = jax.random.split(state.key)
        order = jax.random.permutation(sub, V.shape[1])[: n_batches * batch]

        def step(carry: tuple, idx: jax.Array) -> tuple[tuple, None]:
            params, opt_state = carry
            grads = _by_chunks(grad, n_chunks, params, V[:, idx], v0, t[:, idx])
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), None

        (params, opt_state), _ = jax.lax.scan(
            step, (state.params, state.opt_state), order.reshape(n_batches, batch)
        )
        val = _by_chunks(per_agent, n_chunks, params, Vv, v0, tv)
        improved = val < state.best_val * (1.0 - MIN_REL_IMPROVEMENT)

        def keep(b: jax.Array, q: jax.Array) -> jax.Array:
            return jnp.where(improved.reshape((-1,) + (1,) * (q.ndim - 1)), q, b)

        new = _TrainState(
            params=params,
            opt_state=opt_state,
            best=jax.tree_util.tree_map(keep, state.best, params),
            best_val=jnp.where(improved, val, state.best_val),
            since=jnp.where(improved, 0, state.since + 1),
            best_epoch=jnp.where(improved, epoch_no, state.best_epoch),
            key=key,
        )
        return new, val

    return opt, jax.jit(epoch)


def fit(
    dataset: Any,
    *,
    hidden: tuple[int, ...] = (64, 64),
    activation: str = "tanh",
    epochs: int | str = "auto",
    batch_size: int = 128,
    learning_rate: float = 3e-3,
    weight_decay: float = 1e-5,
    validation: float = 0.2,
    patience: int = 30,
    seed: int = 0,
    quiet: bool = False,
    dtype: Any = jnp.float32,
) -> Model:
    """Fit one network per agent to a recorded data set (ALGORITHM.md §3, (31)).

    Parameters
    ----------
    dataset : Dataset
        The record: ``graph``, ``Y`` (T + 1, N, n), ``U`` (T, N, m) and the input box
        ``u_lower``, ``u_upper`` (N, m) (the data range when absent).
    hidden : tuple of int, default (64, 64)
        Hidden widths of every agent's MLP.
    activation : {"tanh", "softplus", "silu"}, default "tanh"
        Smooth activation (the controller differentiates f̂).
    epochs : int or "auto", default "auto"
        Most passes over the training data. ``"auto"``: 200, fewer for very large
        jobs (``N · n_train > 600,000``): a fixed work budget of ``1.2e8``
        agent-sample passes, at least 40 epochs (see :func:`auto_epochs`; the number
        used is in ``fit_info``).
    batch_size : int, default 128
        Minibatch length in time steps (every agent sees the same steps).
    learning_rate : float, default 3e-3
        Initial Adam step; cosine decay to 2 % of it over ``epochs``.
    weight_decay : float, default 1e-5
        Decoupled weight decay (AdamW) on the MLP weights (not biases, not the
        linear part).
    validation : float, default 0.2
        Fraction of the record, at its end and contiguous in time, held out for
        early stopping and the validation metrics.
    patience : int, default 30
        Training stops once no agent's validation loss has improved for this many
        epochs; each agent keeps its best parameters.
    seed : int, default 0
        Initialisation and shuffling seed.
    quiet : bool, default False
        No progress bar and no output at all.
    dtype : float32 or float64, default float32
        Parameter dtype; float64 needs ``with jax.enable_x64(True):`` around the call.

    Returns
    -------
    Model
        With ``validation`` (one-step and free-run metrics on the held-out segment,
        see :meth:`Model.evaluate`) and ``fit_info``.

    Raises
    ------
    ParameterError
        For a hyper-parameter out of range (the message names it).
    DataError
        For malformed, non-finite (naming the agents) or too short data (fewer than
        20 training transitions).

    Examples
    --------
    >>> import jax.numpy as jnp, numpy as np
    >>> from iddc import Graph, Plant
    >>> g = Graph.ring(3)
    >>> plant = Plant.from_local(g, lambda y, phi, u: 0.5 * jnp.tanh(y + phi[:, 0]) + u,
    ...                          n=1, m=1, u_bounds=(-1, 1))
    >>> U = np.random.default_rng(0).uniform(-1, 1, (400, 3, 1))
    >>> class Record:
    ...     graph, Y, U, u_lower, u_upper = g, np.asarray(plant.rollout(U)), U, -1.0, 1.0
    >>> model = fit(Record(), epochs=5, quiet=True)
    >>> model.validation["one_step_ratio_overall"].shape
    (3,)
    """
    widths = _check_hyper(
        hidden,
        activation,
        epochs=epochs,
        batch_size=batch_size,
        learning_rate=learning_rate,
        weight_decay=weight_decay,
        validation=validation,
        patience=patience,
        seed=seed,
        quiet=quiet,
    )
    dname = dtype_name(dtype)
    graph, Y, U, lo, hi = _read_dataset(dataset)
    N, n, m = graph.n_agents, Y.shape[2], U.shape[2]
    T = U.shape[0]
    n_val = round(validation * T)
    n_tr = T - n_val
    if n_tr < MIN_TRAIN_SAMPLES:
        raise DataError(
            f"fit needs at least {MIN_TRAIN_SAMPLES} training transitions per agent; the record "
            f"has {T} steps, of which {n_tr} remain for training after validation={validation}"
        )
    if n_val < MIN_VALIDATION_SAMPLES:
        raise DataError(
            f"fit needs at least {MIN_VALIDATION_SAMPLES} validation transitions; validation="
            f"{validation} of {T} steps leaves {n_val}"
        )
    t_start = time.perf_counter()
    X_tr, tgt_tr = _network.build_regressors(graph, Y[: n_tr + 1], U[:n_tr])
    X_va, tgt_va = _network.build_regressors(graph, Y[n_tr:], U[n_tr:])
    mask = _network.regressor_mask(graph, n, m)
    x_mean = np.where(mask, X_tr.mean(axis=1), 0.0)
    x_std = X_tr.std(axis=1)
    x_scale = np.where(mask & (x_std > 1e-12), x_std, 1.0)
    y_std = tgt_tr.std(axis=1)
    y_scale = np.where(y_std > 1e-12, y_std, 1.0)

    def normalise(X: np.ndarray) -> np.ndarray:
        return np.where(mask[:, None], (X - x_mean[:, None]) / x_scale[:, None], 0.0)

    V_tr, V_va = normalise(X_tr), normalise(X_va)
    v0 = np.where(mask, -x_mean / x_scale, 0.0)
    t_tr, t_va = tgt_tr / y_scale[:, None], tgt_va / y_scale[:, None]

    model = Model.untrained(
        graph, n, m, u_bounds=(lo, hi), hidden=widths, activation=activation, seed=seed,
        dtype=dname,
    )
    linear = _network.ridge_linear(V_tr, v0, t_tr, RIDGE)
    params = {**model.params, "linear": jnp.asarray(linear, dname)}

    epochs_rule = "auto" if epochs == "auto" else "given"
    if epochs == "auto":
        epochs = auto_epochs(N, n_tr)
    batch = min(batch_size, n_tr)
    n_batches = n_tr // batch
    n_chunks, chunk = _chunk_plan(N)
    n_pad = n_chunks * chunk - N  # zero agents: no data, zero gradients, dropped at the end
    opt, epoch_fn = _make_epoch(
        activation, len(widths), n_batches, batch, float(learning_rate), epochs * n_batches,
        float(weight_decay), n_chunks,
    )  # fmt: skip
    data = _pad_agents(tuple(jnp.asarray(a, dname) for a in (V_tr, v0, t_tr, V_va, t_va)), n_pad)
    params = _pad_agents(params, n_pad)
    state = _TrainState(
        params=params,
        opt_state=opt.init(params),
        best=params,
        best_val=jnp.full((N + n_pad,), jnp.inf, dname).at[N:].set(0.0),
        since=jnp.zeros((N + n_pad,), jnp.int32).at[N:].set(patience),
        best_epoch=jnp.zeros((N + n_pad,), jnp.int32),
        key=jax.random.PRNGKey(seed + 1),
    )

    stopped = "max_epochs"
    epochs_run = 0
    with _progress(quiet, N, epochs) as bar:
        for k in range(epochs):
            state, val = epoch_fn(state, jnp.int32(k + 1), data)
            epochs_run = k + 1
            val_np = np.asarray(val)
            bar(val_np[:N])
            if np.all(np.asarray(state.since) >= patience):
                stopped = "early_stopping"
                break

    model = model.replace(
        params=jax.tree_util.tree_map(lambda a: a[:N], state.best),
        x_mean=jnp.asarray(x_mean, dname),
        x_scale=jnp.asarray(x_scale, dname),
        y_scale=jnp.asarray(y_scale, dname),
    )
    metrics = evaluate(model, Y[n_tr:], U[n_tr:])
    info = {
        "epochs_run": epochs_run,
        "stopped": stopped,
        "best_epoch": np.asarray(state.best_epoch)[:N].tolist(),
        "best_validation_loss": np.asarray(state.best_val, float)[:N].tolist(),
        "seconds": time.perf_counter() - t_start,
        "dataset": _jsonable_meta(getattr(dataset, "meta", None)),
        "train_samples": n_tr,
        "validation_samples": n_val,
        "hyper_parameters": {
            "hidden": list(widths),
            "activation": activation,
            "epochs": epochs,
            "epochs_rule": epochs_rule,
            "batch_size": batch,
            "learning_rate": float(learning_rate),
            "weight_decay": float(weight_decay),
            "validation": float(validation),
            "patience": patience,
            "seed": seed,
            "dtype": dname,
        },
    }
    return model.replace(record=FitRecord(json.dumps(to_json_ready(metrics)), json.dumps(info)))


def _jsonable_meta(meta: Any) -> dict[str, Any]:
    """The data set's provenance, when it survives JSON (else an empty dict)."""
    try:
        return json.loads(json.dumps(meta)) if isinstance(meta, dict) else {}
    except (TypeError, ValueError):
        return {}


class _progress:
    """A rich progress bar over epochs showing the validation loss; silent when quiet."""

    def __init__(self, quiet: bool, n_agents: int, epochs: int) -> None:
        self.quiet, self.n_agents, self.epochs = quiet, n_agents, epochs
        self._bar: Any = None

    def __enter__(self) -> Callable[[np.ndarray], None]:
        if self.quiet:
            return lambda val: None
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        self._bar = Progress(
            TextColumn("[progress.description]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("{task.fields[val]}"),
            TimeElapsedColumn(),
        )
        self._bar.start()
        task = self._bar.add_task(
            f"fitting {self.n_agents} agents", total=self.epochs, val="val loss —"
        )

        def update(val: np.ndarray) -> None:
            self._bar.update(
                task,
                advance=1,
                val=f"val loss {val.mean():.3e} (worst agent {val.max():.3e})",
            )

        return update

    def __exit__(self, *exc: Any) -> None:
        if self._bar is not None:
            self._bar.stop()
