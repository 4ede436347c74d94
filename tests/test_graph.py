"""Graphs built from edges, without the dense (N, N) matrix, are the graphs the dense
matrix gives: the same neighbours, padding, hash and equality; errors are the same."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from iddc import Graph
from iddc._errors import GraphError


@settings(max_examples=40, deadline=None)
@given(n=st.integers(2, 25), p=st.floats(0.0, 0.6), seed=st.integers(0, 1000))
def test_a_graph_from_its_edges_is_the_dense_graph(n: int, p: float, seed: int) -> None:
    dense = Graph.random_strongly_connected(n, p=p, seed=seed)  # the (N, N) matrix path
    edges = dense.edges
    assert edges.shape == (int(dense.adjacency.sum()), 2)
    np.testing.assert_array_equal(edges, np.argwhere(dense.adjacency))  # row-major
    rng = np.random.default_rng(seed)
    shuffled = [tuple(e) for e in rng.permutation(np.concatenate([edges, edges[:3]]))]
    sparse = Graph.from_edges(n, shuffled)  # any order, repeats merged
    assert sparse._dense is None
    assert sparse == dense and hash(sparse) == hash(dense)
    for name in ("neighbour_index", "neighbour_mask", "in_degrees", "support_index",
                 "laplacian_weights", "adjacency"):  # fmt: skip
        np.testing.assert_array_equal(getattr(sparse, name), getattr(dense, name), err_msg=name)
    assert [sparse.neighbours(i) for i in range(n)] == [dense.neighbours(i) for i in range(n)]
    assert Graph.from_dict(sparse.to_dict()) == dense


def test_edge_built_graphs_refuse_what_dense_ones_refuse_with_the_same_message() -> None:
    cases = [
        ([[0, 1, 0], [0, 1, 1], [1, 0, 0]], [(0, 1), (1, 1), (1, 2), (2, 0)], "self-loops"),
        ([[0, 1, 0], [0, 0, 0], [1, 0, 0]], [(0, 1), (2, 0)], "without a neighbour: \\[1\\]"),
        ([[0, 1, 0], [1, 0, 0], [1, 0, 0]], [(0, 1), (1, 0), (2, 0)], "strongly connected"),
    ]
    for matrix, edges, message in cases:
        with pytest.raises(GraphError, match=message) as dense:
            Graph(matrix)
        with pytest.raises(GraphError, match=message) as sparse:
            Graph.from_edges(3, edges)
        assert str(dense.value) == str(sparse.value)


def test_a_circulant_of_a_hundred_thousand_agents_is_built_from_its_edges() -> None:
    g = Graph.circulant(100_000, [1, 2, 50_000])
    assert g._dense is None and g.n_agents == 100_000 and g.max_degree == 3
    assert g.neighbours(0) == (50_000, 99_998, 99_999) and g.neighbours(7) == (5, 6, 50_007)
    assert g.neighbour_index.shape == (100_000, 3) and g.edges.shape == (300_000, 2)
    assert repr(g) == "Graph(n_agents=100000, edges=300000, max_degree=3)"
    small = Graph.circulant(6, [1, 3])
    np.testing.assert_array_equal(small.adjacency, Graph(small.adjacency).adjacency)
    assert small.adjacency[0].tolist() == [0, 0, 0, 1, 0, 1]  # agent 0 hears 5 and 3


def test_the_callers_matrix_is_neither_kept_nor_made_read_only() -> None:
    a = np.array([[0, 1], [1, 0]], np.int8)
    g = Graph(a)
    assert a.flags.writeable and not g.adjacency.flags.writeable
    a[0, 1] = 0  # the graph keeps its own copy
    assert g.neighbours(0) == (1,) and g.adjacency[0, 1] == 1
