"""Topological maps: node order, labelled edges and the builders."""

from __future__ import annotations

import textwrap

import pytest

from topo_nav_env.maps import COMPASS, TopologicalMap


def test_grid_node_order_is_row_major_top_row_first():
    grid = TopologicalMap.grid(3)
    assert grid.num_nodes == 9
    assert grid.names == tuple((r, c) for r in range(3) for c in range(3))
    assert grid.shape == (3, 3)
    assert grid.resolve((0, 0)) == 0
    assert grid.resolve([2, 2]) == 8  # lists are accepted as (row, col)


def test_grid_edges_are_compass_moves_without_the_borders():
    grid = TopologicalMap.grid(3)
    centre = grid.resolve((1, 1))
    assert grid.edges[centre] == {"N": 1, "S": 7, "E": 5, "W": 3}
    corner = grid.resolve((0, 0))
    assert grid.edges[corner] == {"S": 3, "E": 1}
    assert all(set(out) <= set(COMPASS) for out in grid.edges)


def test_rectangular_grid():
    grid = TopologicalMap.grid(2, 4)
    assert grid.shape == (2, 4)
    assert grid.num_nodes == 8
    assert grid.edges[grid.resolve((0, 3))] == {"S": 7, "W": 2}


def test_from_ascii_skips_walls_and_reads_letters():
    world = TopologicalMap.from_ascii(
        textwrap.dedent(
            """
            #####
            #A.b#
            #.#.#
            #B.a#
            #####
            """
        )
    )
    # free cells in row-major order, top row first
    assert world.names[:3] == ((1, 1), (1, 2), (1, 3))
    assert world.num_nodes == 8
    assert world.starts == {0: world.resolve((1, 1)), 1: world.resolve((3, 1))}
    assert world.goals == {0: world.resolve((3, 3)), 1: world.resolve((1, 3))}
    # the wall at (2, 2) blocks the vertical move from (1, 2)
    assert "S" not in world.edges[world.resolve((1, 2))]
    with pytest.raises(ValueError, match=r"\(2, 2\) is a wall or outside the map"):
        world.resolve((2, 2))
    with pytest.raises(ValueError, match=r"\(9, 9\) is a wall or outside the map"):
        world.resolve((9, 9))


def test_from_ascii_interior_blank_line_is_a_wall_row():
    world = TopologicalMap.from_ascii("A.\n\n.a\n")
    assert world.shape == (3, 2)
    assert world.names == ((0, 0), (0, 1), (2, 0), (2, 1))
    top, bottom = world.resolve((0, 0)), world.resolve((2, 0))
    assert world.distances_from(top)[bottom] is None


def test_from_ascii_ragged_lines_are_padded_with_walls():
    world = TopologicalMap.from_ascii("...\n.\n")
    assert world.shape == (2, 3)
    assert world.num_nodes == 4
    assert world.edges[world.resolve((0, 1))] == {"E": 2, "W": 0}


def test_from_adjacency_is_undirected_and_sorted():
    world = TopologicalMap.from_adjacency({"b": ["a"], "c": ["b"], "a": []})
    assert world.names == ("a", "b", "c")
    assert world.cells is None and world.shape is None
    # the edge to a node's k-th neighbour (sorted) is labelled k
    assert world.edges[world.resolve("b")] == {0: 0, 1: 2}
    assert world.edges[world.resolve("a")] == {0: 1}
    assert world.neighbours(world.resolve("b")) == [0, 2]
    assert world.distances_from(world.resolve("a")) == [0, 1, 2]
    with pytest.raises(ValueError, match="'z' is not in the map"):
        world.resolve("z")


def test_from_adjacency_ignores_self_loops_and_keeps_isolated_nodes():
    world = TopologicalMap.from_adjacency({0: [0, 1], 1: [], 5: []})
    assert world.names == (0, 1, 5)
    assert world.edges == ({0: 1}, {0: 0}, {})
    assert world.distances_from(0) == [0, 1, None]


def test_from_networkx_matches_adjacency():
    nx = pytest.importorskip("networkx")
    graph = nx.cycle_graph(5)
    from_graph = TopologicalMap.from_networkx(graph)
    from_dict = TopologicalMap.from_adjacency({k: [(k + 1) % 5] for k in range(5)})
    assert from_graph.key() == from_dict.key()
    directed = nx.DiGraph([(0, 1), (1, 2)])
    assert TopologicalMap.from_networkx(directed).edges == ({0: 1}, {0: 0, 1: 2}, {0: 1})


def test_key_identifies_equal_maps():
    assert TopologicalMap.grid(3).key() == TopologicalMap.from_ascii("...\n...\n...").key()
    assert TopologicalMap.grid(3).key() != TopologicalMap.grid(2).key()


@pytest.mark.parametrize("bad", [0, -1, 2.0, True, "3"])
def test_grid_rejects_bad_sizes(bad):
    with pytest.raises(ValueError, match="grid rows must be an integer >= 1"):
        TopologicalMap.grid(bad)


def test_bad_ascii_maps():
    with pytest.raises(ValueError, match=r"unknown map character '\?' at row 0, column 2"):
        TopologicalMap.from_ascii("A.?\nB.ab")
    with pytest.raises(ValueError, match="letter 'A' appears twice"):
        TopologicalMap.from_ascii("A.A\n...")
    with pytest.raises(ValueError, match="empty"):
        TopologicalMap.from_ascii("\n   \n")
    with pytest.raises(ValueError, match="no free cell"):
        TopologicalMap.from_ascii("###\n###")


def test_edges_to_unknown_nodes_are_rejected():
    with pytest.raises(ValueError, match="leads to unknown node 5"):
        TopologicalMap(edges=({0: 5},), names=("x",))
    with pytest.raises(ValueError, match="2 names for 1 nodes"):
        TopologicalMap(edges=({},), names=("x", "y"))
