"""The benchmark plant suite and its registry.

Every benchmark is a :class:`~iddc.Plant` built with :meth:`Plant.from_local
<iddc.Plant.from_local>` (batched, row-separable, ``jax.numpy`` only) with
``f(0, 0, 0) = 0``, ``m <= n``, an input box ``D_u`` and an output box ``D_y`` that
is invariant under any input in ``D_u`` (so random excitation stays in ``D_y``),
and a default reference that the plant can track exactly with inputs in ``D_u``.
Each family lives in its own module, whose docstring gives the equations, the
graph, the boxes, the default reference and the origin:

==================  ==  ==  ==  ====================================================
name                N   n   m   what
==================  ==  ==  ==  ====================================================
``ring4_siso``      4   1   1   saturating SISO agents, ring with a chord
``mfac_net_siso``   5   1   1   ``y/(1+y²) + u³`` (MFAC book) as a network, plus γu
``coupled_mimo``    3   2   2   cross-coupled 2×2 agents after the MFAC book's MIMO
                                example
``underactuated``   4   2   1   two outputs, one input (m < n)
``formation``       6   2   2   planar vehicles keeping a moving hexagon
``scalable_ring``   N   2   2   any N in 1..100 000, circulant graph, for speed
==================  ==  ==  ==  ====================================================

The MFAC book's own plants (Hou & Jin, *Model Free Adaptive Control: Theory and
Applications*, CRC Press, 2013), the standard benchmarks of data-driven control, are
registered too, as single agents of higher order (``Plant(..., lags=...,
time_varying=True)``); ``names(literature=True)`` lists them after the suite:

==================  ==  ==  ==  ====================================================
name                N   n   m   what
==================  ==  ==  ==  ====================================================
``mfac_book_4_1``   1   1   1   Example 4.1: switches structure at k_b = 500, lags
                                (3, 2)
``mfac_book_4_2``   1   1   1   Example 4.2: switches structure and order, lags (3, 2)
``mfac_book_5_2``   1   2   2   Example 5.2: MIMO, time-varying gains, relative
                                degree 2, lags (2, 2)
==================  ==  ==  ==  ====================================================

Examples
--------
>>> from iddc import benchmarks
>>> benchmarks.names()[:2]
['ring4_siso', 'mfac_net_siso']
>>> plant = benchmarks.make("scalable_ring", n_agents=20, seed=3)
>>> ref = benchmarks.default_reference("scalable_ring", 50, n_agents=20)
>>> plant.n_agents, ref.shape, benchmarks.info("scalable_ring").c
(20, (52, 20, 2), -0.3)
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np

from .._errors import ParameterError
from ..plant import Plant
from . import (
    coupled_mimo,
    formation,
    mfac_book_4_1,
    mfac_book_4_2,
    mfac_book_5_2,
    mfac_net_siso,
    ring4_siso,
    scalable_ring,
    underactuated,
)
from ._common import BenchmarkInfo

__all__ = ["BenchmarkInfo", "default_reference", "info", "make", "names"]

_MODULES: dict[str, ModuleType] = {
    mod.INFO.name: mod
    for mod in (ring4_siso, mfac_net_siso, coupled_mimo, underactuated, formation, scalable_ring)
}
#: the MFAC book's plants (single agents with lags, time-varying)
_LITERATURE: dict[str, ModuleType] = {
    mod.INFO.name: mod for mod in (mfac_book_4_1, mfac_book_4_2, mfac_book_5_2)
}


def names(*, literature: bool = False) -> list[str]:
    """The registered benchmark names, in the order of the tables above.

    ``literature=True`` appends the MFAC book's plants (``mfac_book_4_1``, ...);
    by default only the network suite.

    Examples
    --------
    >>> "formation" in names(), names(literature=True)[-1]
    (True, 'mfac_book_5_2')
    """
    return list(_MODULES) + (list(_LITERATURE) if literature else [])


def _module(name: Any) -> ModuleType:
    every = {**_MODULES, **_LITERATURE}
    if not isinstance(name, str) or name not in every:
        raise ParameterError(f"unknown benchmark {name!r}; valid names are {', '.join(every)}")
    return every[name]


def _check_options(mod: ModuleType, options: dict[str, Any]) -> None:
    valid = mod.INFO.options
    unknown = [k for k in options if k not in valid]
    if unknown:
        raise ParameterError(
            f"benchmark {mod.INFO.name!r} has no option {unknown[0]!r}; valid options are "
            f"{', '.join(valid)}"
        )


def make(name: str, **options: Any) -> Plant:
    """Build the benchmark plant ``name``.

    Parameters
    ----------
    name : str
        One of :func:`names`.
    **options
        The plant's options (``info(name).options``); every plant takes
        ``noise_std``, and ``scalable_ring`` also ``n_agents`` and ``seed``.

    Returns
    -------
    Plant

    Raises
    ------
    ParameterError
        For an unknown name or option (the message lists the valid ones), or an
        option out of its range.

    Examples
    --------
    >>> make("ring4_siso", noise_std=0.01).noise_std.tolist()
    [0.01]
    """
    mod = _module(name)
    _check_options(mod, options)
    return mod.make(**options)


def default_reference(name: str, steps: int, **options: Any) -> np.ndarray:
    """The default reference of benchmark ``name`` for a horizon of ``steps`` steps.

    Parameters
    ----------
    name : str
        One of :func:`names`.
    steps : int
        Horizon T; ``info(name).steps`` is the recommended one.
    **options
        The same options as :func:`make` (only those that change N matter).

    Returns
    -------
    numpy.ndarray, shape (steps + 2, N, n)
        Inside the plant's ``D_y`` and exactly trackable with inputs in ``D_u``.

    Examples
    --------
    >>> default_reference("formation", 400).shape
    (402, 6, 2)
    """
    mod = _module(name)
    _check_options(mod, options)
    return mod.default_reference(steps, **options)


def info(name: str) -> BenchmarkInfo:
    """Static facts about benchmark ``name`` (sizes, suggested ``c``, horizon, options).

    Examples
    --------
    >>> i = info("underactuated")
    >>> (i.n, i.m, i.c)
    (2, 1, -0.3)
    """
    return _module(name).INFO
