"""Process-level set-up: JAX's persistent compilation cache and XLA's CPU code
generator.

Both are process-wide settings, so a library function never changes them on its own:
the command line does, and a program that wants the same calls
:func:`use_compilation_cache` and :func:`prefer_fast_compilation` once at its start.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

__all__ = ["FAST_COMPILE_FLAG", "prefer_fast_compilation", "use_compilation_cache", "x64_enabled"]

#: The XLA flag :func:`prefer_fast_compilation` adds: XLA:CPU's element-wise kernel
#: emitter instead of its newer MLIR fusion emitters.
FAST_COMPILE_FLAG = "--xla_cpu_use_fusion_emitters=false"

#: jaxlib (major, minor) releases whose XLA is known to have that flag (an unknown
#: flag in ``XLA_FLAGS`` aborts the process, and XLA is retiring this one).
_FLAG_VERIFIED = ((0, 10),)


def use_compilation_cache(path: str | os.PathLike[str] | None = None) -> Path | None:
    """Keep compiled programs in ``path`` so that later processes load, not compile, them.

    Parameters
    ----------
    path : path-like, optional
        The cache folder; default ``$IDDC_JAX_CACHE``, else ``~/.cache/iddc/jax``.
        Every program is kept, however quickly it compiled: a closed loop also
        compiles dozens of small programs (its reference inputs, initial state, random
        keys), and with only those over 0.2 s kept, each new process compiled them
        again. Measured on this project's 2-core machine: a second process's ``plus``
        closed loop on ``ring4_siso`` took 1.46–1.55 s against 1.77–1.79 s, and the
        test suite 612 s against 696–740 s. ``IDDC_JAX_CACHE=off`` (with no ``path``)
        keeps none: then nothing is written outside a run folder.

    Returns
    -------
    Path or None
        The folder in use, or None when the cache is off or its folder cannot be
        created (a read-only home): then nothing is cached and nothing fails.

    Examples
    --------
    >>> import iddc, tempfile
    >>> iddc.use_compilation_cache(tempfile.mkdtemp()).is_dir()
    True
    """
    import jax

    default = Path.home() / ".cache" / "iddc" / "jax"
    if path is None and os.environ.get("IDDC_JAX_CACHE", "").strip().lower() == "off":
        return None
    folder = Path(path if path is not None else os.environ.get("IDDC_JAX_CACHE", default))
    try:
        folder.mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(folder))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    except (OSError, AttributeError):  # pragma: no cover - a read-only home
        return None
    return folder


def prefer_fast_compilation() -> bool:
    """Have XLA compile for the CPU with its element-wise kernel emitter.

    On this project's 2-core machine (jaxlib 0.10.2) this cuts the compile time of
    iddc's closed loops by 9–23 % and that of the default ``iddc run`` by 18 %
    (47.7–50.9 s → 39.2–42.5 s from a cold cache), with the same metrics to every
    printed digit and no measurable change in the warm step at N = 1,000
    (``benchmarks/compile_flags.py``). Trajectories may differ at float rounding: the
    compiled and the step-by-step loop of ``IDDOTTC.plus`` agree to about 1e-14 in
    float64 under it (the other tested controllers bitwise), bitwise under XLA's
    default code generator. The command line, its agent and sweep
    processes and the tests call it; call it at the start of your own program, before
    JAX computes anything (XLA reads its flags when its backend starts).

    It adds :data:`FAST_COMPILE_FLAG` to ``XLA_FLAGS`` only when all of these hold,
    and otherwise changes nothing: ``IDDC_XLA_FLAGS`` is not ``off``; ``XLA_FLAGS``
    does not already set ``xla_cpu_use_fusion_emitters`` (yours wins); the installed
    jaxlib is a release known to have the flag; and JAX's backend has not started
    yet. The environment variable is inherited by the processes this one starts.

    Returns
    -------
    bool
        Whether the flag is in ``XLA_FLAGS`` for a backend that starts after the call.

    Examples
    --------
    >>> import iddc
    >>> isinstance(iddc.prefer_fast_compilation(), bool)
    True
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("IDDC_XLA_FLAGS", "").strip().lower() == "off":
        return False
    if "xla_cpu_use_fusion_emitters" in flags:
        return FAST_COMPILE_FLAG in flags.split()
    if not flag_verified():
        return False
    if "jax" in sys.modules:  # (not importing JAX here: the command line starts fast)
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return False
    os.environ["XLA_FLAGS"] = f"{flags} {FAST_COMPILE_FLAG}".strip()
    return True


def flag_verified() -> bool:
    """Whether the installed jaxlib is a release whose XLA is known to have
    :data:`FAST_COMPILE_FLAG` (:data:`_FLAG_VERIFIED`)."""
    try:
        import jaxlib

        release = tuple(int(p) for p in jaxlib.__version__.split(".")[:2])
    except (ImportError, AttributeError, ValueError):  # pragma: no cover
        return False
    return release in _FLAG_VERIFIED


def x64_enabled() -> bool:
    """Whether JAX computes in float64 here: the process switch, or this thread's
    ``with jax.enable_x64(True):`` scope (which other threads do not see)."""
    import jax
    import jax.numpy as jnp

    return bool(jax.dtypes.canonicalize_dtype(jnp.float64) == jnp.float64)
