"""The communication graph: adjacency, neighbours, in-degrees, Λ and Assumption A3.

Convention (docs/algorithm.md §1): ``A[i, j] = 1`` means that j is a neighbour of i, that
is, agent i *receives* ``y_j``. ``N_i = {j : A[i, j] = 1}`` in ascending order,
``d_i = |N_i|`` and ``Λ = diag(1 / d_i)``.

A single agent (N = 1) with no neighbours is a valid graph, trivially strongly
connected: ``Graph([[0]])`` or :meth:`Graph.single`. Its ``d_max`` is 0, so the
batched neighbour arrays are (1, 0) and φ is an (N, 0, n) array; the coupling terms
of the paper vanish and each controller reduces to its single-system (SISO/MIMO)
form. Every agent of a graph of N >= 2 agents needs at least one neighbour.

For batched computation every agent's neighbour list is padded to the largest
in-degree ``d_max``: :attr:`Graph.neighbour_index` is ``(N, d_max)`` (padding
slots point at the agent itself) and :attr:`Graph.neighbour_mask` marks the real
slots. The *support* of agent i, ``S_i = [i, N_i...]``, is the set of column blocks
on which block row i of Ĝ, Ǧ and the gain B can be non-zero (docs/algorithm.md §4.7).

A graph is kept as its edge list. :meth:`Graph.from_edges` and :meth:`Graph.circulant`
never build the (N, N) matrix, which at N = 100,000 would be 10 GB;
:attr:`Graph.adjacency` builds it on first use.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from numbers import Integral
from typing import TYPE_CHECKING, Any

import numpy as np

from ._errors import GraphError

if TYPE_CHECKING:
    import networkx as nx

__all__ = ["Graph"]


class Graph:
    """A directed communication graph that satisfies Assumption A3.

    Parameters
    ----------
    adjacency : array_like, shape (N, N), or networkx.DiGraph
        0/1 matrix, N >= 1; ``adjacency[i, j] = 1`` when agent i receives ``y_j``.
        ``[[0]]`` is the single agent (N = 1, no neighbours). A
        ``networkx.DiGraph`` is read as :meth:`from_networkx` reads it: an edge
        ``u -> v`` means v receives ``y_u``, nodes ordered as ``sorted(g.nodes)``.
    allow_unreachable : bool, default False
        Skip the strong-connectivity check (A3). Every agent must still have a
        neighbour (when N >= 2). Meant for experiments only: Theorem 2 assumes A3.

    Raises
    ------
    GraphError
        For a non-square or empty matrix, entries other than 0/1, self-loops, an
        agent without neighbours in a graph of N >= 2 agents, or a graph that is not
        strongly connected.

    Examples
    --------
    >>> g = Graph([[0, 1, 0], [0, 0, 1], [1, 0, 0]])
    >>> g.neighbours(0), g.in_degrees.tolist()
    ((1,), [1, 1, 1])
    >>> one = Graph([[0]])                 # a single agent: no neighbours, d_max = 0
    >>> one.neighbours(0), one.max_degree, one == Graph.single()
    ((), 0, True)
    """

    def __init__(self, adjacency: Any, *, allow_unreachable: bool = False) -> None:
        if type(adjacency).__module__.split(".")[0] == "networkx":
            adjacency = _networkx_adjacency(adjacency)
        try:
            raw = np.asarray(adjacency)
            if raw.dtype == object or not (
                np.issubdtype(raw.dtype, np.integer)
                or np.issubdtype(raw.dtype, np.floating)
                or raw.dtype == bool
            ):
                raise TypeError(f"dtype {raw.dtype}")
        except (TypeError, ValueError) as exc:
            raise GraphError(
                f"adjacency must be a numeric (N, N) matrix; got {adjacency!r:.200}"
            ) from exc
        if raw.ndim != 2 or raw.shape[0] != raw.shape[1]:
            raise GraphError(f"adjacency must be a square (N, N) matrix; got shape {raw.shape}")
        if raw.shape[0] == 0:
            raise GraphError("adjacency is empty: a graph needs at least 1 agent")
        if raw.dtype == bool or np.issubdtype(raw.dtype, np.integer):
            ok = (raw == 0) | (raw == 1)
        else:
            ok = np.isfinite(raw) & ((raw == 0) | (raw == 1))
        if not ok.all():
            bad = sorted({float(v) for v in raw[~ok].ravel()[:50]}, key=str)[:5]
            raise GraphError(f"adjacency entries must be 0 or 1; found {bad}")
        a = raw.astype(np.int8)  # a copy: the caller's array is never made read-only
        del raw, ok
        rows, cols = np.nonzero(a)  # row-major: neighbours come out in ascending order
        self._build(a.shape[0], rows, cols, allow_unreachable)
        a.setflags(write=False)
        self._dense = a

    @classmethod
    def _from_pairs(cls, n_agents: int, rows: np.ndarray, cols: np.ndarray,
                    allow_unreachable: bool = False) -> Graph:  # fmt: skip
        """The graph of edges ``(rows[e], cols[e])`` (in range, repeats allowed), built
        without the dense (N, N) matrix: what lets a graph of 100,000 agents exist."""
        rows, cols = np.asarray(rows, np.int64), np.asarray(cols, np.int64)
        flat = np.unique(rows * n_agents + cols)  # sorted row-major, repeats merged
        g = cls.__new__(cls)
        g._build(n_agents, flat // n_agents, flat % n_agents, allow_unreachable)
        g._dense = None
        return g

    def _build(self, n_agents: int, rows: np.ndarray, cols: np.ndarray,
               allow_unreachable: bool) -> None:  # fmt: skip
        """Everything from the edge list, sorted row-major (i receives y_j)."""
        loops = np.unique(rows[rows == cols])
        if loops.size:
            raise GraphError(
                f"self-loops are not allowed (A[i, i] must be 0); agents with a self-loop: "
                f"{loops.tolist()}"
            )
        degrees = np.bincount(rows, minlength=n_agents).astype(int)
        lonely = np.flatnonzero(degrees == 0)
        if lonely.size and n_agents > 1:
            raise GraphError(
                f"every agent of a graph of N >= 2 agents needs at least one neighbour (a row "
                f"of A with a 1); agents without a neighbour: {lonely.tolist()}"
            )
        if not allow_unreachable:
            _check_strongly_connected(rows, cols, n_agents)
        self._n = int(n_agents)
        self._rows, self._cols = rows.astype(np.int32), cols.astype(np.int32)
        starts = np.concatenate([[0], np.cumsum(degrees)])
        flat_cols = self._cols.tolist()
        self._neighbours = tuple(
            tuple(flat_cols[starts[i] : starts[i + 1]]) for i in range(n_agents)
        )
        self._degrees = degrees
        d_max = int(degrees.max())
        slot = np.arange(rows.size) - starts[rows]
        index = np.repeat(np.arange(n_agents, dtype=np.int32)[:, None], d_max, axis=1)
        mask = np.zeros((n_agents, d_max), dtype=bool)
        index[rows, slot] = cols
        mask[rows, slot] = True
        for arr in (index, mask, self._degrees, self._rows, self._cols):
            arr.setflags(write=False)
        self._index, self._mask = index, mask
        self._allow_unreachable = bool(allow_unreachable)
        self._hash = hash((self._n, self._rows.tobytes(), self._cols.tobytes()))

    # ------------------------------------------------------------------ builders
    @classmethod
    def from_edges(
        cls, n_agents: int, edges: Iterable[Sequence[int]], *, allow_unreachable: bool = False
    ) -> Graph:
        """Build from an edge list of pairs ``(i, j)``: agent i receives ``y_j``.

        ``from_edges(1, [])`` is the single agent (:meth:`single`).
        """
        _check_count(n_agents, 1)
        try:
            edges = list(edges)
        except TypeError as exc:
            raise GraphError(f"edges must be an iterable of pairs (i, j); got {edges!r}") from exc
        pairs = np.zeros((len(edges), 2), np.int64)
        for e, edge in enumerate(edges):
            if isinstance(edge, str | bytes) or not hasattr(edge, "__len__") or len(edge) != 2:
                raise GraphError(f"each edge must be a pair (i, j); got {edge!r}")
            if not all(isinstance(v, Integral) and not isinstance(v, bool) for v in edge):
                raise GraphError(f"each edge must be a pair of integer agent indices; got {edge!r}")
            i, j = (int(v) for v in edge)
            if not (0 <= i < n_agents and 0 <= j < n_agents):
                raise GraphError(f"edge {edge!r} names an agent outside 0..{n_agents - 1}")
            pairs[e] = i, j
        return cls._from_pairs(int(n_agents), pairs[:, 0], pairs[:, 1], allow_unreachable)

    @classmethod
    def from_networkx(cls, g: nx.DiGraph, *, allow_unreachable: bool = False) -> Graph:
        """Build from a ``networkx.DiGraph``; an edge ``u -> v`` means v receives ``y_u``.

        Nodes are ordered as ``sorted(g.nodes)`` and renumbered 0..N-1. (networkx's
        edge direction is the direction information flows.)
        """
        return cls(_networkx_adjacency(g), allow_unreachable=allow_unreachable)

    @classmethod
    def single(cls) -> Graph:
        """The single agent: N = 1, no neighbours (``Graph([[0]])``).

        Trivially strongly connected; ``d_max = 0``, so φ is an (1, 0, n) array and
        the paper's coupling terms vanish. What :meth:`ring`, :meth:`complete`,
        :meth:`circulant` and :meth:`random_strongly_connected` give for N = 1.

        Examples
        --------
        >>> g = Graph.single()
        >>> g.n_agents, g.in_degrees.tolist(), g.neighbour_index.shape
        (1, [0], (1, 0))
        """
        return cls(np.zeros((1, 1), np.int8))

    @classmethod
    def ring(cls, n_agents: int) -> Graph:
        """Directed ring: agent i receives ``y_{i-1}`` (agent 0 receives ``y_{N-1}``).

        A ring of one agent is the single agent (:meth:`single`: no self-loop).
        """
        _check_count(n_agents, 1)
        if n_agents == 1:
            return cls.single()
        return cls.from_edges(n_agents, [(i, (i - 1) % n_agents) for i in range(n_agents)])

    @classmethod
    def ring_with_chords(cls, n_agents: int, chords: Iterable[Sequence[int]] = ()) -> Graph:
        """Directed ring plus extra edges ``(i, j)`` (agent i also receives ``y_j``).

        With no chords given, agent 0 also receives ``y_{N//2}``.
        """
        _check_count(n_agents, 3)
        chords = list(chords) or [(0, n_agents // 2)]
        edges = [(i, (i - 1) % n_agents) for i in range(n_agents)] + [tuple(c) for c in chords]
        return cls.from_edges(n_agents, edges)

    @classmethod
    def complete(cls, n_agents: int) -> Graph:
        """Every agent receives every other agent's output (N = 1: :meth:`single`)."""
        _check_count(n_agents, 1)
        return cls(np.ones((n_agents, n_agents)) - np.eye(n_agents))

    @classmethod
    def circulant(cls, n_agents: int, offsets: Sequence[int]) -> Graph:
        """Agent i receives ``y_{(i - o) mod N}`` for each offset o (a scalable builder).

        For N = 1 every offset is 0 mod 1: the single agent (:meth:`single`).
        """
        _check_count(n_agents, 1)
        if n_agents == 1:
            return cls.single()
        offs = sorted({int(o) % n_agents for o in offsets} - {0})
        if not offs:
            raise GraphError(f"offsets {list(offsets)!r} give no edge (all are 0 mod N)")
        rows = np.repeat(np.arange(n_agents), len(offs))
        cols = (rows - np.tile(offs, n_agents)) % n_agents
        return cls._from_pairs(int(n_agents), rows, cols)

    @classmethod
    def random_strongly_connected(cls, n_agents: int, *, p: float = 0.3, seed: int = 0) -> Graph:
        """A random strongly connected digraph: a random Hamiltonian cycle plus
        each other edge with probability ``p``. Reproducible from ``seed``. N = 1
        gives the single agent (:meth:`single`)."""
        _check_count(n_agents, 1)
        if not 0.0 <= p <= 1.0:
            raise GraphError(f"p must lie in [0, 1]; got {p!r}")
        if n_agents == 1:
            return cls.single()
        rng = np.random.default_rng(seed)
        perm = rng.permutation(n_agents)
        a = (rng.random((n_agents, n_agents)) < p).astype(float)
        np.fill_diagonal(a, 0)
        for k in range(n_agents):
            a[perm[k], perm[(k - 1) % n_agents]] = 1
        return cls(a)

    # ---------------------------------------------------------------- properties
    @property
    def n_agents(self) -> int:
        """Number of agents N."""
        return self._n

    @property
    def adjacency(self) -> np.ndarray:
        """The (N, N) 0/1 int8 adjacency matrix (read-only), built on first use for a
        graph given by its edges (N² bytes: 10 GB at N = 100,000; :attr:`edges` is
        the same graph in O(edges))."""
        if self._dense is None:
            a = np.zeros((self._n, self._n), np.int8)
            a[self._rows, self._cols] = 1
            a.setflags(write=False)
            self._dense = a
        return self._dense

    @property
    def edges(self) -> np.ndarray:
        """(E, 2) int32 pairs ``(i, j)``, agent i receives ``y_j``, sorted row-major."""
        return np.stack([self._rows, self._cols], axis=1)

    @property
    def in_degrees(self) -> np.ndarray:
        """``d_i``, shape (N,)."""
        return self._degrees

    @property
    def max_degree(self) -> int:
        """``d_max = max_i d_i`` (the padding width of batched neighbour arrays)."""
        return self._index.shape[1]

    @property
    def laplacian_weights(self) -> np.ndarray:
        """``Λ A`` with ``Λ = diag(1/d_i)``: row i averages the neighbours. Shape (N, N).

        The single agent's row is 0 (an average over no neighbours contributes nothing).
        """
        return self.adjacency * self.Lambda.diagonal()[:, None]

    @property
    def Lambda(self) -> np.ndarray:  # the paper's symbol Λ
        """``Λ = diag(1/d_i)``, shape (N, N); 0 on the diagonal where ``d_i = 0`` (the
        single agent, N = 1), so that ``Λ A`` is 0 there."""
        d = self._degrees.astype(float)
        return np.diag(np.divide(1.0, d, out=np.zeros_like(d), where=d > 0))

    @property
    def neighbour_index(self) -> np.ndarray:
        """(N, d_max) int32: neighbours in ascending order, padding slots = i."""
        return self._index

    @property
    def neighbour_mask(self) -> np.ndarray:
        """(N, d_max) bool: True on real neighbour slots."""
        return self._mask

    @property
    def support_index(self) -> np.ndarray:
        """(N, d_max + 1) int32: ``[i, N_i...]`` padded with i (column blocks of row i)."""
        return np.concatenate([np.arange(self.n_agents, dtype=np.int32)[:, None], self._index], 1)

    @property
    def support_mask(self) -> np.ndarray:
        """(N, d_max + 1) bool mask of :attr:`support_index`."""
        return np.concatenate([np.ones((self.n_agents, 1), bool), self._mask], 1)

    def neighbours(self, i: int) -> tuple[int, ...]:
        """``N_i`` in ascending order."""
        return self._neighbours[i]

    def to_networkx(self) -> nx.DiGraph:
        """The graph as a ``networkx.DiGraph`` with edges in the direction data flow
        (``j -> i`` when i receives ``y_j``)."""
        import networkx as nx

        g = nx.DiGraph()
        g.add_nodes_from(range(self.n_agents))
        g.add_edges_from((j, i) for i in range(self.n_agents) for j in self._neighbours[i])
        return g

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable description (edge list)."""
        out: dict[str, Any] = {
            "n_agents": self.n_agents,
            "edges": [[i, j] for i in range(self.n_agents) for j in self._neighbours[i]],
        }
        if self._allow_unreachable:
            out["allow_unreachable"] = True
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Graph:
        """Inverse of :meth:`to_dict`."""
        try:
            return cls.from_edges(
                d["n_agents"], d["edges"],  # checked as an integer there: 4.9 is no count
                allow_unreachable=_flag(d.get("allow_unreachable", False)),
            )  # fmt: skip
        except KeyError as exc:
            raise GraphError(f"graph description lacks the key {exc.args[0]!r}") from exc
        except (TypeError, ValueError) as exc:
            raise GraphError(f"malformed graph description: {exc}") from exc

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, Graph) and self._n == other._n
            and np.array_equal(self._rows, other._rows) and np.array_equal(self._cols, other._cols)
        )  # fmt: skip

    def __hash__(self) -> int:
        return self._hash

    def __repr__(self) -> str:
        edges = int(self._rows.size)
        return f"Graph(n_agents={self.n_agents}, edges={edges}, max_degree={self.max_degree})"


def _networkx_adjacency(g: Any) -> np.ndarray:
    """The 0/1 matrix of a ``networkx.DiGraph``: ``A[v, u] = 1`` for an edge ``u -> v``,
    nodes ordered as ``sorted(g.nodes)``."""
    import networkx as nx

    if not isinstance(g, nx.DiGraph):
        hint = " (undirected: pass g.to_directed())" if isinstance(g, nx.Graph) else ""
        raise GraphError(f"expected a networkx.DiGraph; got {type(g).__name__}{hint}")
    try:
        nodes = sorted(g.nodes)
    except TypeError as exc:
        raise GraphError(
            f"the networkx graph's node labels must be sortable (one type); got "
            f"{list(g.nodes)!r:.200}"
        ) from exc
    pos = {v: k for k, v in enumerate(nodes)}
    a = np.zeros((len(nodes), len(nodes)), np.int8)
    for u, v in g.edges:
        a[pos[v], pos[u]] = 1
    return a


def _flag(value: Any) -> bool:
    if not isinstance(value, bool):
        raise GraphError(f"allow_unreachable must be true or false; got {value!r}")
    return value


def _check_count(n: Any, low: int) -> None:
    if isinstance(n, bool) or not isinstance(n, Integral) or n < low:
        raise GraphError(f"n_agents must be an integer >= {low}; got {n!r}")


#: Up to this many edges reachability is searched in Python (no scipy import).
_PY_BFS_EDGES = 50_000


def _reached_from_0(src: np.ndarray, dst: np.ndarray, n_agents: int) -> np.ndarray:
    """(n_agents,) bool: the agents a path of edges ``src[e] -> dst[e]`` leads to from
    agent 0 (agent 0 included)."""
    if src.size > _PY_BFS_EDGES:
        from scipy.sparse import csr_matrix
        from scipy.sparse.csgraph import breadth_first_order

        adj = csr_matrix((np.ones(src.size, np.int8), (src, dst)), shape=(n_agents, n_agents))
        seen = np.zeros(n_agents, bool)
        seen[breadth_first_order(adj, 0, directed=True, return_predecessors=False)] = True
        return seen
    order = np.argsort(src, kind="stable")
    starts = np.searchsorted(src[order], np.arange(n_agents + 1)).tolist()
    targets = dst[order].tolist()
    seen_list = [False] * n_agents
    seen_list[0] = True
    stack = [0]
    while stack:
        a = stack.pop()
        for b in targets[starts[a] : starts[a + 1]]:
            if not seen_list[b]:
                seen_list[b] = True
                stack.append(b)
    return np.asarray(seen_list, bool)


def _check_strongly_connected(rows: np.ndarray, cols: np.ndarray, n_agents: int) -> None:
    """Assumption A3: every agent's output reaches every other agent.

    Information flows j -> i when ``A[i, j] = 1``; the graph is strongly connected
    exactly when agent 0's output reaches every agent and every agent's reaches agent
    0: two reachability searches, O(edges) each (a depth-first one in Python up to
    ``_PY_BFS_EDGES`` edges, scipy's breadth-first order above, whose import
    alone costs about 0.25 s of every process's start). The error names the agents
    that never receive agent 0's output and those whose output never reaches agent 0.
    """
    hears_0 = _reached_from_0(cols, rows, n_agents)  # along the flow j -> i
    heard_by_0 = _reached_from_0(rows, cols, n_agents)  # against it
    if hears_0.all() and heard_by_0.all():
        return
    parts = []
    if not hears_0.all():
        parts.append(
            f"agents {np.flatnonzero(~hears_0).tolist()[:20]} never receive agent 0's output"
        )
    if not heard_by_0.all():
        parts.append(
            f"the outputs of agents {np.flatnonzero(~heard_by_0).tolist()[:20]} never reach agent 0"
        )
    raise GraphError(
        "the graph is not strongly connected (Assumption A3): "
        + "; ".join(parts)
        + ". Add edges, or pass allow_unreachable=True for an experiment."
    )
