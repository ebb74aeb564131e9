"""The map builders check `MapLimits` (bytes, nodes, line length, degree) as they read, naming
the cap, and parse in memory proportional to the text. (The huge maps of the command line run
confined in tests/topo_nav/test_hostile_files.py.)"""

from __future__ import annotations

import time
import tracemalloc

import networkx as nx
import pytest

from topo_nav_env import MapLimits, TopologicalMap, topo_v0
from topo_nav_env.maps import DEFAULT_LIMITS

SMALL = "A..\n...\n..a\n"  # 9 cells, lines of 3, 12 characters


@pytest.mark.parametrize(
    ("limits", "message"),
    [
        (MapLimits(max_bytes=11), r"12 characters, over its cap max_bytes=11"),
        (MapLimits(max_nodes=8), r"more than 8 free cells, over its cap max_nodes=8"),
        (MapLimits(max_line_length=2), r"3 characters on line 1, over its cap max_line_length=2"),
    ],
)
def test_an_ascii_map_over_a_cap_is_refused_naming_it(limits, message):
    with pytest.raises(ValueError, match=message):
        TopologicalMap.from_ascii(SMALL, limits)


def test_an_ascii_map_at_the_caps_is_taken():
    world = TopologicalMap.from_ascii(SMALL, MapLimits(12, 9, 3))
    assert world.num_nodes == 9 and world.shape == (3, 3)


def test_an_adjacency_over_the_node_or_degree_cap_is_refused_naming_it():
    ring = {k: [(k + 1) % 6] for k in range(6)}
    assert TopologicalMap.from_adjacency(ring, MapLimits(max_nodes=6)).num_nodes == 6
    with pytest.raises(ValueError, match=r"6 nodes, over its cap max_nodes=5"):
        TopologicalMap.from_adjacency(ring, MapLimits(max_nodes=5))
    # named only as neighbours, the nodes are counted as they come
    with pytest.raises(ValueError, match=r"more than 5 nodes, over its cap max_nodes=5"):
        TopologicalMap.from_adjacency({0: [1, 2], 3: [4, 5]}, MapLimits(max_nodes=5))
    star = {"hub": list(range(4))}  # 5 nodes x (4 + 1) moves
    assert TopologicalMap.from_adjacency(star, MapLimits(max_moves=25)).num_nodes == 5
    with pytest.raises(ValueError, match=r"5 nodes of up to 4 neighbours .*max_moves=24"):
        TopologicalMap.from_adjacency(star, MapLimits(max_moves=24))
    with pytest.raises(ValueError, match=r"5 nodes of up to 4 neighbours .*max_moves=24"):
        TopologicalMap.from_adjacency({k: ["hub"] for k in range(4)}, MapLimits(max_moves=24))


def test_a_neighbour_that_cannot_name_a_node_is_a_value_error():
    with pytest.raises(ValueError, match=r"node 'a' lists \['b'\] as a neighbour"):
        TopologicalMap.from_adjacency({"a": [["b"]], "b": ["a"]})


def test_a_networkx_graph_over_the_node_cap_is_refused_before_it_is_copied():
    with pytest.raises(ValueError, match=r"10 nodes, over its cap max_nodes=9"):
        TopologicalMap.from_networkx(nx.path_graph(10), MapLimits(max_nodes=9))
    assert TopologicalMap.from_networkx(nx.path_graph(10), MapLimits(max_nodes=10)).num_nodes == 10


def test_a_grid_over_the_node_cap_is_refused_before_its_text_is_built():
    with pytest.raises(ValueError, match=r"160,000 nodes, over its cap max_nodes=100,000"):
        TopologicalMap.grid(400)
    assert TopologicalMap.grid(2, 3, MapLimits(max_nodes=6)).num_nodes == 6
    assert TopologicalMap.grid(1, 20_000, MapLimits(max_nodes=20_000)).shape == (1, 20_000)


def test_the_topo_world_builds_its_map_within_map_limits():
    text = "A.B\n...\nb.a\n"
    with pytest.raises(ValueError, match="max_nodes=8"):
        topo_v0.parallel_env(world_map=text, map_limits=MapLimits(max_nodes=8))
    env = topo_v0.parallel_env(world_map=text, map_limits=MapLimits(max_nodes=9))
    assert env.world.map.num_nodes == 9
    assert topo_v0.parallel_env(world_map=text).world.map.num_nodes == 9  # the defaults


@pytest.mark.parametrize("name", ["max_bytes", "max_nodes", "max_line_length", "max_moves"])
@pytest.mark.parametrize("value", [0, -1, True, 2.5, None])
def test_map_limits_are_positive_integers(name, value):
    with pytest.raises(ValueError, match=f"MapLimits.{name} must be an integer >= 1"):
        MapLimits(**{name: value})


def test_the_default_caps_are_the_documented_ones():
    assert MapLimits(16 * 2**20, 100_000, 10_000, 500_000) == DEFAULT_LIMITS


def test_parsing_visits_each_character_once_not_rows_times_width():
    """One long line among many short ones: the lines are not padded to the longest (which
    took rows x width steps: 10^8 here)."""
    text = "A" + "#" * 9_998 + "a\nB\n" + ".\n" * 10_000 + "b\n"  # 30 KB
    started = time.perf_counter()
    world = TopologicalMap.from_ascii(text)
    assert time.perf_counter() - started < 1.0
    assert world.num_nodes == 10_004 and world.shape == (10_003, 10_000)


def test_parsing_takes_memory_in_proportion_to_the_text():
    text = "\n".join(["A" + "." * 198 + "B", *["." * 200] * 198, "b" + "." * 198 + "a"])
    tracemalloc.start()
    world = TopologicalMap.from_ascii(text)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert world.num_nodes == 40_000
    assert peak < 500 * len(text), f"{peak:,} bytes to parse {len(text):,} characters"


def test_line_endings_and_blank_lines_parse_as_before():
    lf = TopologicalMap.from_ascii("\n\n  \nA.#\n\n.a\n\n")
    crlf = TopologicalMap.from_ascii("\r\n\r\nA.#\r\n\r\n.a\r\n")
    cr = TopologicalMap.from_ascii("A.#\r\r.a")
    assert lf.key() == crlf.key() == cr.key()
    assert lf.shape == (3, 3) and lf.cells == ((0, 0), (0, 1), (2, 0), (2, 1))
    assert lf.starts == {0: 0} and lf.goals == {0: 3}
