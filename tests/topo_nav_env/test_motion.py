"""Per-robot motion tables: the paper's probabilities, walls, headings, graph moves."""

from __future__ import annotations

import numpy as np
import pytest

from topo_nav_env import motion
from topo_nav_env.maps import TopologicalMap

N, S, E, W = range(4)
TURN_LEFT, TURN_RIGHT, FORWARD = range(3)


def distribution(model: motion.MotionModel, pose: int, action: int) -> dict[int, float]:
    out: dict[int, float] = {}
    for target, p in zip(model.next_pose[pose, action], model.prob[pose, action], strict=True):
        if p > 0:
            out[int(target)] = out.get(int(target), 0.0) + float(p)
    return out


@pytest.mark.parametrize(
    "model",
    [
        motion.compass(TopologicalMap.grid(3)),
        motion.oriented(TopologicalMap.grid(3)),
        motion.graph(TopologicalMap.from_adjacency({0: [1, 2, 3], 1: [2]})),
    ],
    ids=["compass", "oriented", "graph"],
)
def test_rows_sum_to_one_and_targets_are_poses(model):
    np.testing.assert_allclose(model.prob.sum(axis=-1), 1.0, atol=1e-12)
    assert (model.prob >= 0).all()
    assert ((model.next_pose >= 0) & (model.next_pose < model.num_poses)).all()
    np.testing.assert_allclose(model.matrix().sum(axis=-1), 1.0, atol=1e-12)


def test_compass_moves_w_p_09_and_walls_stay():
    grid = TopologicalMap.grid(3)
    model = motion.compass(grid)
    assert model.action_names == ("N", "S", "E", "W")
    centre = grid.resolve((1, 1))
    assert distribution(model, centre, N) == pytest.approx({1: 0.9, centre: 0.1})
    assert distribution(model, centre, S) == pytest.approx({7: 0.9, centre: 0.1})
    assert distribution(model, centre, E) == pytest.approx({5: 0.9, centre: 0.1})
    assert distribution(model, centre, W) == pytest.approx({3: 0.9, centre: 0.1})
    corner = grid.resolve((0, 0))
    assert distribution(model, corner, N) == {corner: 1.0}
    assert distribution(model, corner, W) == {corner: 1.0}


def test_compass_success_prob_is_a_parameter():
    model = motion.compass(TopologicalMap.grid(2), success_prob=0.7)
    assert distribution(model, 0, E) == pytest.approx({1: 0.7, 0: 0.3})
    certain = motion.compass(TopologicalMap.grid(2), success_prob=1.0)
    assert distribution(certain, 0, E) == {1: 1.0}


def test_oriented_turns_and_forward():
    grid = TopologicalMap.grid(3)
    model = motion.oriented(grid)
    assert model.action_names == ("turn_left", "turn_right", "forward")
    assert model.num_poses == 36 and model.poses_per_node == 4
    centre = grid.resolve((1, 1))
    pose = centre * 4 + 0  # facing N
    west, east, south = centre * 4 + 3, centre * 4 + 1, centre * 4 + 2
    assert distribution(model, pose, TURN_LEFT) == pytest.approx(
        {west: 0.9, pose: 0.05, south: 0.05}
    )
    assert distribution(model, pose, TURN_RIGHT) == pytest.approx(
        {east: 0.9, pose: 0.05, south: 0.05}
    )
    north_cell = grid.resolve((0, 1))
    assert distribution(model, pose, FORWARD) == pytest.approx({north_cell * 4: 0.9, pose: 0.1})
    # facing a wall, forward stays w.p. 1
    assert distribution(model, north_cell * 4, FORWARD) == {north_cell * 4: 1.0}
    # facing E from the centre, forward goes to (1, 2) keeping the heading
    assert distribution(model, east, FORWARD) == pytest.approx(
        {grid.resolve((1, 2)) * 4 + 1: 0.9, east: 0.1}
    )
    np.testing.assert_array_equal(model.pose_node, np.repeat(np.arange(9), 4))


def test_oriented_probabilities_are_parameters():
    model = motion.oriented(
        TopologicalMap.grid(2), turn_prob=0.8, turn_stay_prob=0.15, turn_back_prob=0.05
    )
    assert distribution(model, 0, TURN_RIGHT) == pytest.approx({1: 0.8, 0: 0.15, 2: 0.05})
    with pytest.raises(ValueError, match="must be 1"):
        motion.oriented(TopologicalMap.grid(2), turn_prob=0.8)


def test_graph_motion_goes_to_kth_neighbour_and_has_stay():
    world = TopologicalMap.from_adjacency({"a": ["b", "c"], "b": []})
    model = motion.graph(world, success_prob=0.8)
    a, b, c = (world.resolve(x) for x in "abc")
    assert model.action_names == ("to_neighbour_0", "to_neighbour_1", "stay")
    assert distribution(model, a, 0) == pytest.approx({b: 0.8, a: 0.2})
    assert distribution(model, a, 1) == pytest.approx({c: 0.8, a: 0.2})
    assert distribution(model, a, 2) == {a: 1.0}
    # b has one neighbour: action 1 is like a wall
    assert distribution(model, b, 1) == {b: 1.0}


@pytest.mark.parametrize("bad", [1.5, -0.1, "0.9", True, None])
def test_bad_probabilities(bad):
    world = TopologicalMap.grid(2)
    with pytest.raises(ValueError, match="success_prob must be a probability"):
        motion.compass(world, success_prob=bad)
    with pytest.raises(ValueError, match="turn_prob must be a probability"):
        motion.oriented(world, turn_prob=bad)
    with pytest.raises(ValueError, match="success_prob must be a probability"):
        motion.graph(world, success_prob=bad)


def test_compass_needs_compass_labels():
    world = TopologicalMap.from_adjacency({0: [1]})
    with pytest.raises(ValueError, match="compass-labelled edges.*node 0.*motion='graph'"):
        motion.compass(world)
    with pytest.raises(ValueError, match="oriented motion needs compass-labelled edges"):
        motion.oriented(world)


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("prob", np.nan, "pose 1, action 'E' has a negative or non-finite probability"),
        ("prob", np.inf, "pose 1, action 'E' has a negative or non-finite probability"),
        ("prob", -0.1, "pose 1, action 'E' has a negative or non-finite probability"),
        ("prob", 0.5, r"pose 1, action 'E' has probabilities not summing to 1 \(.*0\.5"),
        ("next_pose", 4, "pose 1, action 'E' has a next pose outside the poses"),
        ("next_pose", -1, "pose 1, action 'E' has a next pose outside the poses"),
    ],
)
def test_motion_tables_are_validated(field, value, match):
    # a world may bring its own MotionModel: bad tables are refused where they are made
    good = motion.compass(TopologicalMap.grid(2))
    arrays = {"next_pose": good.next_pose.copy(), "prob": good.prob.copy()}
    arrays[field][1, E, 0] = value
    with pytest.raises(ValueError, match=f"compass motion: {match}"):
        motion.MotionModel(
            "compass", arrays["next_pose"], arrays["prob"], good.pose_node, good.action_names
        )


def test_motion_table_shapes_are_validated():
    good = motion.compass(TopologicalMap.grid(2))
    with pytest.raises(ValueError, match="must share one 3-D shape"):
        motion.MotionModel(
            "x", good.next_pose, good.prob[:, :, :1], good.pose_node, good.action_names
        )
    with pytest.raises(ValueError, match="4 poses and 4 actions need as many"):
        motion.MotionModel("x", good.next_pose, good.prob, good.pose_node[:3], good.action_names)
    with pytest.raises(ValueError, match="next_pose must hold integer poses"):
        motion.MotionModel("x", good.prob, good.prob, good.pose_node, good.action_names)


def test_numpy_probabilities_are_accepted():
    world = TopologicalMap.grid(2)
    assert distribution(motion.compass(world, np.float32(0.5)), 2, E) == {3: 0.5, 2: 0.5}
