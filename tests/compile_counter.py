"""``new_programs()``: how many programs JAX lowers inside a block (every jit cache
miss lowers one) and how many functions it traces (``eval_shape`` and ``make_jaxpr``
too), for the tests that a value change compiles nothing."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from jax._src import monitoring

_LOWERING = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_TRACING = "/jax/core/compile/jaxpr_trace_duration"
_COUNT = {"n": 0, "traces": 0}


def _listener(event: str, duration: float, **kwargs: Any) -> None:
    if event == _LOWERING:
        _COUNT["n"] += 1
    elif event == _TRACING:
        _COUNT["traces"] += 1


monitoring.register_event_duration_secs_listener(_listener)


@contextmanager
def new_programs() -> Iterator[dict[str, int]]:
    """Counts the programs JAX lowers in the block (every jit cache miss lowers one),
    ``n``, and the functions it traces, ``traces``."""
    out = {"n": 0, "traces": 0}
    start = dict(_COUNT)
    try:
        yield out
    finally:
        out.update({key: _COUNT[key] - start[key] for key in out})
