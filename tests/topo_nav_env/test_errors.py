"""Bad input gets a clear ValueError/TypeError naming the agent, the value or the map cell."""

from __future__ import annotations

import re

import numpy as np
import pytest

from topo_nav_env import grid_v0, maze_v0, topo_v0
from topo_nav_env.core import TeamNavEnv, World
from topo_nav_env.model import build_team_model


@pytest.fixture
def env():
    env = grid_v0.parallel_env(size=3)
    env.reset(seed=0)
    return env


# --------------------------------------------------------------------------- actions
def test_missing_agent_key(env):
    with pytest.raises(ValueError, match="no action for robot_1"):
        env.step({"robot_0": 0})
    with pytest.raises(ValueError, match="no action for robot_0"):
        env.step({"robot_1": 0})
    with pytest.raises(ValueError, match="no action for robot_0"):
        env.step({})


def test_unknown_agent_key(env):
    with pytest.raises(ValueError, match="unknown agent 'robot_2'"):
        env.step({"robot_0": 0, "robot_1": 1, "robot_2": 0})
    with pytest.raises(ValueError, match="unknown agent 'robot0'"):
        env.step({"robot0": 0, "robot_1": 1})
    with pytest.raises(ValueError, match="unknown agent 0"):
        env.step({0: 0, "robot_1": 1})


@pytest.mark.parametrize("bad", [4, -1, 100, np.int64(4), np.uint8(7)])
@pytest.mark.parametrize("agent", ["robot_0", "robot_1"])
def test_out_of_range_action_names_the_agent_and_value(env, bad, agent):
    actions = {"robot_0": 0, "robot_1": 0, agent: bad}
    # numpy scalars show as their repr, e.g. "np.int64(4)"
    value = rf"(np\.\w+\()?{int(bad)}\)?"
    with pytest.raises(ValueError, match=rf"action {value} of {agent} is outside Discrete\(4\)"):
        env.step(actions)


@pytest.mark.parametrize(
    "bad", [1.0, 2.5, True, False, "1", None, np.float64(1.0), np.array(1.0), [1]]
)
@pytest.mark.parametrize("agent", ["robot_0", "robot_1"])
def test_non_integer_action_names_the_agent(env, bad, agent):
    actions = {"robot_0": 0, "robot_1": 0, agent: bad}
    with pytest.raises(TypeError, match=f"action of {agent} must be an integer"):
        env.step(actions)


def test_actions_must_be_a_dict(env):
    with pytest.raises(TypeError, match="actions must be a dict"):
        env.step([0, 1])
    with pytest.raises(TypeError, match="actions must be a dict"):
        env.step(5)


def test_rejected_actions_do_not_step(env):
    before = (env.unwrapped.joint_state, env.unwrapped._cycles)
    for bad in ({"robot_0": 9, "robot_1": 0}, {"robot_0": 0}, {"robot_0": 1.0, "robot_1": 0}):
        with pytest.raises((ValueError, TypeError)):
            env.step(bad)
    assert (env.unwrapped.joint_state, env.unwrapped._cycles) == before


def test_numpy_integer_actions_are_accepted(env):
    env.step({"robot_0": np.int64(0), "robot_1": np.int32(3)})
    env.step({"robot_0": np.uint8(1), "robot_1": 2})


def test_step_after_done():
    env = grid_v0.parallel_env(max_cycles=2)
    with pytest.raises(ValueError, match=r"step\(\) called before reset\(\)"):
        env.step({"robot_0": 0, "robot_1": 0})
    env.reset(seed=0)
    env.step({"robot_0": 0, "robot_1": 0})
    env.step({"robot_0": 0, "robot_1": 0})
    assert env.agents == []
    with pytest.raises(ValueError, match=r"call reset\(\) first"):
        env.step({"robot_0": 0, "robot_1": 0})


def test_step_after_termination():
    env = grid_v0.parallel_env(size=2, success_prob=1.0)
    env.reset(seed=0, options={"state": [0, 1]})
    _, _, terms, _, _ = env.step({"robot_0": 2, "robot_1": 3})
    assert all(terms.values())
    with pytest.raises(ValueError, match="after every agent is done"):
        env.step({"robot_0": 0, "robot_1": 0})


def test_aec_bad_action():
    aec = grid_v0.env()
    aec.reset(seed=0)
    aec.step(0)
    with pytest.raises(ValueError, match="action 4 of robot_1"):
        aec.step(4)


# --------------------------------------------------------------------------- reset options
@pytest.mark.parametrize(
    ("state", "match"),
    [
        (81, "options\\['state'\\] 81 is not a joint state"),
        (-1, "options\\['state'\\] -1 is not a joint state"),
        (True, "options\\['state'\\] True is not a joint state"),
        (2.0, "options\\['state'\\] 2.0 is not a joint state"),
        ("ab", "options\\['state'\\] 'ab' is not a joint state"),
        ([2, 0], "options\\['state'\\] \\[2, 0\\] is terminal"),
        ([9, 0], "pose 9 of robot 0 is outside 0..8"),
        ([0, 1, 2], "one pose per robot"),
        ([0.0, 1.0], "pose indices must be integers"),
    ],
)
def test_bad_reset_state(env, state, match):
    with pytest.raises((ValueError, TypeError), match=match):
        env.reset(options={"state": state})


# --------------------------------------------------------------------------- construction
@pytest.mark.parametrize("bad", [1, 0, -2, 2.0, True, "3", None])
def test_bad_grid_size(bad):
    with pytest.raises(ValueError, match=f"size must be .*got {bad!r}"):
        grid_v0.parallel_env(size=bad)


@pytest.mark.parametrize("bad", ["rgb", "Human", "", 1])
@pytest.mark.parametrize("module", [grid_v0, maze_v0, topo_v0])
def test_bad_render_mode(module, bad):
    with pytest.raises(ValueError, match=f"render_mode must be one of .*got {bad!r}"):
        module.parallel_env(render_mode=bad)


@pytest.mark.parametrize("bad", [0, -1, 2.5, True])
def test_bad_max_cycles(bad):
    with pytest.raises(ValueError, match=f"max_cycles must be an integer >= 1, got {bad!r}"):
        grid_v0.parallel_env(max_cycles=bad)


@pytest.mark.parametrize("bad", [0.0, -0.5, 1.5])
def test_bad_gamma(bad):
    with pytest.raises(ValueError, match="gamma must be in"):
        grid_v0.parallel_env(gamma=bad)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf"), np.float32("nan")])
@pytest.mark.parametrize("name", ["goal_reward", "collision_reward", "gamma"])
def test_non_finite_arguments_are_refused_by_name(name, bad):
    # collision_reward=inf made NaN rewards (inf - inf on a collision at the goal)
    with pytest.raises(ValueError, match=f"{name} must be a finite number, got"):
        grid_v0.parallel_env(**{name: bad})
    with pytest.raises(ValueError, match=f"{name} must be a finite number, got"):
        build_team_model(grid_v0.raw_env().model.motions, (6, 8), (2, 0), **{name: bad})


@pytest.mark.parametrize("bad", ["1", None, True, [1.0]])
def test_non_numeric_rewards(bad):
    with pytest.raises(
        ValueError, match=f"collision_reward must be a finite number, got {re.escape(repr(bad))}"
    ):
        grid_v0.parallel_env(collision_reward=bad)


@pytest.mark.parametrize("bad", ["no", 0, 1, None])
def test_swap_collision_must_be_a_bool(bad):
    with pytest.raises(ValueError, match=f"swap_collision must be True or False, got {bad!r}"):
        grid_v0.parallel_env(swap_collision=bad)


def test_numpy_scalars_are_accepted_as_numbers():
    env = grid_v0.parallel_env(
        size=2,
        success_prob=np.float32(1.0),
        goal_reward=np.float64(1.0),
        collision_reward=np.float32(-0.5),
        gamma=np.float32(0.5),
        swap_collision=np.bool_(False),
    )
    assert env.unwrapped.model.gamma == 0.5
    env.reset(seed=0, options={"state": [2, 0]})
    _, rewards, _, _, _ = env.step({"robot_0": 0, "robot_1": 0})  # both end on (0, 0)
    assert rewards["robot_0"] == -0.5 and type(rewards["robot_0"]) is float


@pytest.mark.parametrize("bad", [1.1, -0.1, "0.9", True])
def test_bad_probabilities(bad):
    with pytest.raises(
        ValueError, match=f"success_prob must be a probability in \\[0, 1\\], got {bad!r}"
    ):
        grid_v0.parallel_env(success_prob=bad)
    with pytest.raises(ValueError, match="success_prob must be a probability"):
        topo_v0.parallel_env(success_prob=bad)
    with pytest.raises(ValueError, match="turn_prob must be a probability"):
        maze_v0.parallel_env(turn_prob=bad)
    with pytest.raises(ValueError, match="forward_prob must be a probability"):
        maze_v0.parallel_env(forward_prob=bad)


def test_turn_probabilities_must_sum_to_one():
    with pytest.raises(
        ValueError, match="turn_prob \\+ turn_stay_prob \\+ turn_back_prob must be 1"
    ):
        maze_v0.parallel_env(turn_prob=0.8)


def test_bad_start_headings():
    with pytest.raises(ValueError, match="start heading 'X' of robot_1"):
        maze_v0.parallel_env(start_headings=("E", "X"))
    with pytest.raises(ValueError, match="1 start_headings for 2 robots"):
        maze_v0.parallel_env(start_headings=("E",))


# --------------------------------------------------------------------------- maps, starts, goals
def test_start_on_a_wall_or_outside_the_map():
    with pytest.raises(ValueError, match=r"node \(0, 2\) is a wall or outside the map"):
        topo_v0.parallel_env(world_map="..#\n...", starts=[(0, 2), (1, 0)], goals=[(1, 2), (0, 0)])
    with pytest.raises(ValueError, match=r"node \(5, 5\) is a wall or outside the map"):
        topo_v0.parallel_env(world_map="..#\n...", starts=[(5, 5), (1, 0)], goals=[(1, 2), (0, 0)])


def test_goal_on_a_wall_or_outside_the_map():
    with pytest.raises(ValueError, match=r"node \(0, 2\) is a wall or outside the map"):
        topo_v0.parallel_env(world_map="..#\n...", starts=[(0, 0), (1, 0)], goals=[(0, 2), (1, 2)])
    with pytest.raises(ValueError, match=r"node \(-1, 0\) is a wall or outside the map"):
        topo_v0.parallel_env(world_map="..#\n...", starts=[(0, 0), (1, 0)], goals=[(-1, 0), (1, 2)])
    with pytest.raises(ValueError, match="node 'z' is not in the map"):
        topo_v0.parallel_env(world_map={"x": ["y"]}, starts=["x", "y"], goals=["z", "x"])


def test_unreachable_goal_in_two_disconnected_regions():
    with pytest.raises(
        ValueError, match=r"goal \(2, 2\) of robot_0 is unreachable from its start \(0, 0\)"
    ):
        topo_v0.parallel_env(world_map="A.b\n###\nB.a")
    # an interior blank line is a wall row, not a row to drop
    with pytest.raises(ValueError, match="unreachable"):
        topo_v0.parallel_env(world_map="A.b\n\nB.a")
    with pytest.raises(ValueError, match="goal 1 of robot_1 is unreachable from its start 3"):
        topo_v0.parallel_env(world_map={0: [1], 1: [2], 3: [4]}, starts=[0, 3], goals=[2, 1])
    with pytest.raises(ValueError, match="unreachable"):
        maze_v0.parallel_env(layout="#######\n#A.#.a#\n#B.#.b#\n#######")


def test_two_robots_on_one_start_or_goal():
    with pytest.raises(ValueError, match=r"robot_0 and robot_1 share the start \(0, 0\)"):
        topo_v0.parallel_env(world_map="...\n...", starts=[(0, 0), (0, 0)], goals=[(1, 0), (1, 1)])
    with pytest.raises(ValueError, match=r"robot_0 and robot_2 share the goal \(1, 1\)"):
        topo_v0.parallel_env(
            world_map="...\n...", starts=[(0, 0), (0, 1), (0, 2)], goals=[(1, 1), (1, 0), (1, 1)]
        )


def test_unknown_map_characters():
    with pytest.raises(ValueError, match=r"unknown map character '\?' at row 0, column 2"):
        topo_v0.parallel_env(world_map="A.?\nB.ab")
    with pytest.raises(ValueError, match=r"unknown map character '\*' at row 1, column 2"):
        maze_v0.parallel_env(layout="#####\n#A*a#\n#B.b#\n#####")


def test_wrong_number_of_starts_or_goals():
    with pytest.raises(ValueError, match="1 starts for 2 goals"):
        topo_v0.parallel_env(world_map="...\n...", starts=[(0, 0)], goals=[(1, 0), (1, 1)])
    with pytest.raises(ValueError, match="3 starts for 2 goals"):
        topo_v0.parallel_env(
            world_map="...\n...", starts=[(0, 0), (0, 1), (0, 2)], goals=[(1, 0), (1, 1)]
        )
    with pytest.raises(ValueError, match="a team needs at least 2 robots, got 1"):
        topo_v0.parallel_env(world_map="A.a")
    with pytest.raises(ValueError, match=r"found starts for \[0, 1\] and goals for \[0\]"):
        topo_v0.parallel_env(world_map="A.B\na..")
    with pytest.raises(ValueError, match=r"found starts for \[0, 1\] and goals for \[0, 2\]"):
        topo_v0.parallel_env(world_map="A.B\na.c")
    with pytest.raises(ValueError, match=r"found starts for \[0, 2\]"):
        maze_v0.parallel_env(layout="A.C\na.c")
    with pytest.raises(ValueError, match="give both starts and goals"):
        topo_v0.parallel_env(world_map="A.b\nB.a", starts=[(0, 0), (1, 0)])


def test_every_robot_starting_at_its_goal():
    with pytest.raises(ValueError, match="every robot starts at its goal"):
        topo_v0.parallel_env(world_map="...", starts=[(0, 0), (0, 2)], goals=[(0, 0), (0, 2)])


def test_bad_world_map_and_motion():
    with pytest.raises(TypeError, match="world_map must be ASCII text.*got int"):
        topo_v0.parallel_env(world_map=42)
    with pytest.raises(ValueError, match="motion must be one of .*got 'teleport'"):
        topo_v0.parallel_env(motion="teleport")
    with pytest.raises(ValueError, match="compass motion needs compass-labelled edges"):
        topo_v0.parallel_env(motion="compass")


def test_world_validation_names_robot_and_range():
    class Broken(TeamNavEnv):
        def __init__(self, starts, goals):
            self._starts, self._goals = starts, goals
            super().__init__()

        def _build_world(self):
            base = grid_v0.raw_env(size=2).world
            return World(base.map, base.motion, self._starts, self._goals, ("broken",))

    with pytest.raises(ValueError, match="start pose 7 of robot_1 is outside 0..3"):
        Broken((0, 7), (1, 2))
    with pytest.raises(ValueError, match="goal node 9 of robot_0 is outside the map"):
        Broken((0, 1), (9, 2))
