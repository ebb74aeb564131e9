"""The env side of input types: what the action space accepts is accepted, coercions
that would change the meaning are errors, and messages say what happened."""

import numpy as np
import pytest

from topo_nav_env import grid_v0, topo_v0, warehouse_v0
from topo_nav_env.maps import TopologicalMap


def trajectory(env, actions_of, steps=30):
    env.reset(seed=4)
    out = []
    for t in range(steps):
        obs, *rest = env.step({a: actions_of(t % 3) for a in env.agents})
        out.append(({a: o.tolist() for a, o in obs.items()}, *rest))
        if not env.agents:
            env.reset()
    return out


@pytest.mark.parametrize(
    "make", [lambda: grid_v0.parallel_env(), lambda: warehouse_v0.parallel_env(num_robots=4)]
)
@pytest.mark.parametrize(
    "convert",
    [np.int8, np.uint16, np.int64, np.longlong, lambda a: np.array(a)],
    ids=["int8", "uint16", "int64", "longlong", "0-d array"],
)
def test_every_integer_the_action_space_accepts_steps_like_an_int(make, convert):
    env = make()
    assert env.action_space("robot_0").contains(convert(1))
    assert trajectory(make(), convert) == trajectory(env, int)


@pytest.mark.parametrize("bad", [True, np.bool_(False), 1.0, "1", np.array([1])])
def test_non_integer_actions_are_refused_naming_the_agent(bad):
    env = grid_v0.parallel_env()
    env.reset(seed=0)
    with pytest.raises(TypeError, match="action of robot_1 must be an integer"):
        env.step({"robot_0": 0, "robot_1": bad})


def test_out_of_range_numpy_actions_name_the_agent_and_space():
    env = warehouse_v0.parallel_env(num_robots=3)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action .*7.* of robot_2 is outside Discrete\(4\)"):
        env.step({"robot_0": 0, "robot_1": 0, "robot_2": np.longlong(7)})


def test_step_before_reset_says_so():
    env = grid_v0.parallel_env()
    with pytest.raises(ValueError, match=r"before reset\(\)"):
        env.step({"robot_0": 0, "robot_1": 0})


def test_step_after_the_end_says_so():
    env = grid_v0.parallel_env(max_cycles=1)
    env.reset(seed=0)
    env.step({"robot_0": 0, "robot_1": 0})
    with pytest.raises(ValueError, match="after every agent is done"):
        env.step({"robot_0": 0, "robot_1": 0})


@pytest.mark.parametrize("near", ["bc", b"bc", 3])
def test_adjacency_neighbours_must_be_a_list_not_a_string(near):
    with pytest.raises(ValueError, match="the neighbours of node 'a' must be a list"):
        TopologicalMap.from_adjacency({"a": near, "b": ["a"], "c": ["a"]})


def test_numpy_probabilities_are_probabilities():
    env = topo_v0.parallel_env(success_prob=np.float32(0.75))
    reference = topo_v0.parallel_env(success_prob=float(np.float32(0.75)))
    assert trajectory(env, int) == trajectory(reference, int)
