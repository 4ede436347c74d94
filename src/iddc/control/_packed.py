"""Programs for a loop that calls them once per sample: state and outputs packed.

At small N a controller step is bound by handing buffers across the host boundary,
not by its arithmetic. IDDOTTC's state at N = 10 is 36 arrays and the controller 30
more; XLA's CPU client then spends about as long creating the 36 output arrays of
one call as the step computes (on this project's 2-core machine a program that only
returns such a state took 0.19–0.31 ms, one with a single output 0.05 ms).

:class:`Layout` packs a pytree's small, strongly typed leaves into one flat buffer
per dtype, in flatten order, and leaves the rest as they are: large arrays (whose
copy would cost more than handing them over), weakly typed scalars such as the
hyper-parameters (whose weak type must survive) and PRNG keys.
:class:`PackedProgram` compiles ``fn(params, state, *args) -> (out, new_state)`` as a
program that takes the params and the state packed and returns ``out`` and the new
state packed. A loop
keeps the state packed from one call to the next, and reads the outputs and the
state on the host, in place (:meth:`Layout.unpack_host`), when it needs them.

The arithmetic is the function's; only the program's top level gains the slices
that unpack and the copy that packs. XLA may fuse a program differently around
them, so results can differ from an unpacked program at float rounding.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from math import prod
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["PACK_LIMIT", "ControllerPrograms", "Layout", "PackedProgram", "packer", "program"]

#: Leaves of at most this many elements are packed; packing copies them into the
#: output buffer once per call (at N = 1,000 IDDOTTC's state leaves are at most
#: 28,000 elements and its packed step was no slower than the unpacked one).
PACK_LIMIT = 32_768

#: Where one leaf lives: ``(group, offset, shape)`` in a packed buffer, or
#: ``(-1, index, shape)``: the ``index``-th leaf passed as it is.
Slot = tuple[int, int, tuple[int, ...]]


@dataclass(frozen=True)
class Layout:
    """Where each leaf of a pytree lives once packed.

    ``dtypes[g]`` and ``sizes[g]`` describe packed buffer ``g``; ``slots`` has one
    entry per leaf, in :func:`jax.tree_util.tree_flatten` order.
    """

    treedef: Any
    slots: tuple[Slot, ...]
    dtypes: tuple[np.dtype, ...]
    sizes: tuple[int, ...]
    n_loose: int
    kinds: tuple[tuple[tuple[int, ...], np.dtype, bool], ...]

    @classmethod
    def of(cls, tree: Any, limit: int = PACK_LIMIT) -> Layout:
        """The layout of ``tree``'s leaves (arrays, :class:`jax.ShapeDtypeStruct` s
        or anything :func:`jnp.asarray` takes): strongly typed leaves of at most
        ``limit`` elements are packed."""
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        kinds = tuple(map(_kind, leaves))
        groups: dict[np.dtype, int] = {}
        sizes: list[int] = []
        slots: list[Slot] = []
        loose = 0
        for shape, dtype, weak in kinds:
            if weak or prod(shape) > limit or not isinstance(dtype, np.dtype):
                slots.append((-1, loose, shape))
                loose += 1
                continue
            g = groups.setdefault(dtype, len(groups))
            if g == len(sizes):
                sizes.append(0)
            slots.append((g, sizes[g], shape))
            sizes[g] += prod(shape)
        return cls(treedef, tuple(slots), tuple(groups), tuple(sizes), loose, kinds)

    def check(self, tree: Any, what: str = "tree") -> list[Any]:
        """``tree``'s leaves; ``ValueError`` naming the first leaf whose structure, shape,
        dtype or weak type is not the layout's."""
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        if treedef != self.treedef:
            raise ValueError(f"the {what}'s structure {treedef} is not the layout's {self.treedef}")
        for i, (kind, want) in enumerate(zip(map(_kind, leaves), self.kinds, strict=True)):
            if kind != want:
                raise ValueError(
                    f"the {what}'s leaf {i} is (shape, dtype, weak type) {kind}, the "
                    f"layout's {want}: its dtypes must not change from call to call"
                )
        return leaves

    def pack(self, tree: Any) -> tuple[tuple[jax.Array, ...], tuple[Any, ...]]:
        """``(buffers, loose)``: one flat buffer per dtype and the unpacked leaves.

        Traceable (inside a program the concatenation is one copy); outside one it
        runs operation by operation, so loops compile it (:func:`packer`)."""
        leaves = self.check(tree)
        parts: list[list[jax.Array]] = [[] for _ in self.dtypes]
        loose = []
        for (g, _, _), leaf in zip(self.slots, leaves, strict=True):
            if g < 0:
                loose.append(leaf)
            else:
                parts[g].append(jnp.ravel(jnp.asarray(leaf, self.dtypes[g])))
        buffers = tuple(
            jnp.concatenate(p) if len(p) > 1 else p[0] for p in parts
        )  # fmt: skip
        return buffers, tuple(loose)

    def unpack(self, packed: tuple[Sequence[Any], Sequence[Any]]) -> Any:
        """The tree back from :meth:`pack`'s result (traceable: static slices)."""
        return self._unpack(packed, lambda b, o, n: jax.lax.slice(b, (o,), (o + n,)))

    def unpack_host(self, packed: tuple[Sequence[Any], Sequence[Any]]) -> Any:
        """The tree as NumPy arrays, read in place from the host's buffers (no
        program runs; the packed leaves are views of one host copy per buffer). A
        PRNG key, which NumPy cannot hold, stays a JAX array."""
        buffers = tuple(np.asarray(b) for b in packed[0])
        loose = tuple(x if _is_key(x) else np.asarray(x) for x in packed[1])
        return self._unpack((buffers, loose), lambda b, o, n: b[o : o + n])

    def _unpack(self, packed: Any, take: Callable[[Any, int, int], Any]) -> Any:
        buffers, loose = packed
        if len(buffers) != len(self.dtypes) or len(loose) != self.n_loose:
            raise ValueError(
                f"a packed tree of {len(buffers)} buffers and {len(loose)} loose leaves; "
                f"the layout has {len(self.dtypes)} and {self.n_loose}"
            )
        leaves = []
        for g, where, shape in self.slots:
            if g < 0:
                leaves.append(loose[where])
            else:
                leaves.append(take(buffers[g], where, prod(shape)).reshape(shape))
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


def _is_key(leaf: Any) -> bool:
    return hasattr(leaf, "dtype") and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.extended)


def _kind(leaf: Any) -> tuple[tuple[int, ...], np.dtype, bool]:
    if not (hasattr(leaf, "shape") and hasattr(leaf, "dtype")):
        leaf = jnp.asarray(leaf)  # a Python number: weakly typed, as jit would see it
    shape = tuple(int(d) for d in leaf.shape)
    if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.extended):  # a PRNG key: never packed
        return shape, leaf.dtype, bool(getattr(leaf, "weak_type", False))
    dtype = jax.dtypes.canonicalize_dtype(leaf.dtype)  # a NumPy float64 is float32 in 32-bit mode
    return shape, np.dtype(dtype), bool(getattr(leaf, "weak_type", False))


class PackedProgram:
    """``fn(params, state, *args) -> (out, new_state)`` compiled on packed trees.

    Call it as ``prog(packed_params, packed_state, *args)``; it returns
    ``(packed_out, packed_new_state)``, both in the layouts of this program
    (``out_layout`` is known once it has been traced, at the first call). With
    ``advances=False``, ``fn`` returns ``out`` only and so does the program.

    One :func:`jax.jit` per instance: a caller that makes many keeps them per
    structure (:func:`program`).

    Examples
    --------
    >>> import jax.numpy as jnp
    >>> state = {"y": jnp.zeros(3), "k": jnp.int32(0)}
    >>> step = lambda p, s, x: (s["y"] * p, {"y": s["y"] + x, "k": s["k"] + 1})
    >>> prog = PackedProgram(step, Layout.of(jnp.float32(2)), Layout.of(state))
    >>> params, packed = prog.params_layout.pack(jnp.float32(2)), prog.layout.pack(state)
    >>> for _ in range(2):
    ...     out, packed = prog(params, packed, jnp.ones(3))
    >>> prog.out_host(out).tolist(), prog.layout.unpack_host(packed)["k"].item()
    ([2.0, 2.0, 2.0], 2)
    """

    def __init__(self, fn: Callable[..., Any], params_layout: Layout, layout: Layout,
                 *, advances: bool = True) -> None:  # fmt: skip
        self.params_layout, self.layout = params_layout, layout
        self.out_layout: Layout | None = None

        def packed(pp: Any, ps: Any, *args: Any) -> Any:
            result = fn(params_layout.unpack(pp), layout.unpack(ps), *args)
            out, new = result if advances else (result, None)
            out_layout = Layout.of(out)
            if self.out_layout is not None and out_layout != self.out_layout:
                raise ValueError(
                    "a PackedProgram called with arguments that change its output's "
                    "layout: make one program per argument signature"
                )
            self.out_layout = out_layout
            if not advances:
                return self.out_layout.pack(out)
            layout.check(new, "new state")
            return self.out_layout.pack(out), layout.pack(new)

        self._fn = jax.jit(packed)

    def __call__(self, packed_params: Any, packed_state: Any, *args: Any) -> Any:
        return self._fn(packed_params, packed_state, *args)

    def out_host(self, packed_out: Any) -> Any:
        """A call's ``out`` as NumPy arrays, read in place (after the first call)."""
        if self.out_layout is None:
            raise RuntimeError("out_host before the program's first call")
        return self.out_layout.unpack_host(packed_out)


_PROGRAMS: dict[Any, PackedProgram] = {}
_PACKERS: dict[Layout, Callable[[Any], Any]] = {}


def program(key: Any, fn: Callable[..., Any], params_layout: Layout, layout: Layout,
            *, advances: bool = True) -> PackedProgram:  # fmt: skip
    """The :class:`PackedProgram` of ``fn`` kept under ``key`` with its layouts, so that
    loops of one structure share one compiled program. ``key`` must determine
    ``fn``: two calls with equal keys get the first call's program. An unhashable
    key keeps nothing."""
    full = (key, params_layout, layout, advances)
    try:
        hash(full)
    except TypeError:
        return PackedProgram(fn, params_layout, layout, advances=advances)
    if full not in _PROGRAMS:
        if len(_PROGRAMS) > 256:
            _PROGRAMS.clear()
        _PROGRAMS[full] = PackedProgram(fn, params_layout, layout, advances=advances)
    return _PROGRAMS[full]


def packer(layout: Layout) -> Callable[[Any], Any]:
    """``layout.pack`` as one compiled program, kept per layout."""
    if layout not in _PACKERS:
        if len(_PACKERS) > 256:
            _PACKERS.clear()
        _PACKERS[layout] = jax.jit(layout.pack)
    return _PACKERS[layout]


class ControllerPrograms:
    """Packed programs of ``fn(controller, state, *args)`` on one controller: its
    array leaves split off and packed once (:attr:`params`), the state's layout taken
    from ``state``, and :attr:`pack` to pack such a state."""

    def __init__(self, controller: Any, state: Any) -> None:
        dyn, self._static = eqx.partition(controller, eqx.is_array)
        self.params_layout, self.layout = Layout.of(dyn), Layout.of(state)
        self.params = packer(self.params_layout)(dyn)
        self.pack = packer(self.layout)

    def program(self, fn: Callable[..., Any], *, key: Any = None,
                advances: bool = True) -> PackedProgram:  # fmt: skip
        """``fn`` as a :class:`PackedProgram` (called ``prog(self.params, packed, *args)``);
        with ``key``, kept per key and layouts (:func:`program`)."""
        static = self._static

        def on_params(d: Any, s: Any, *args: Any) -> Any:
            return fn(eqx.combine(d, static), s, *args)

        if key is None:
            return PackedProgram(on_params, self.params_layout, self.layout, advances=advances)
        return program(key, on_params, self.params_layout, self.layout, advances=advances)
