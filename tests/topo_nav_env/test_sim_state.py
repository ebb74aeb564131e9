"""`TeamNavEnv.set_sim_state` takes only what `get_sim_state` could give: anything else is a
ValueError naming the field, and the env is left as it was (before the checks a bad value was
an IndexError or a RecursionError at the next step, an episode that never truncates, or a
state silently truncated or parsed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from topo_nav_env import maze_v0, warehouse_v0


def _maze():
    env = maze_v0.parallel_env()
    env.reset(seed=0)
    env.step(dict.fromkeys(env.agents, 0))
    return env


def _set(field: str, value):
    return lambda state: state.update({field: value})


def _drop(field: str):
    return lambda state: state.pop(field)


BAD = [
    (_set("uniforms", [5.0]), r"uniforms hold 5\.0, not a float in \[0, 1\)"),
    (_set("uniforms", [math.nan]), r"uniforms hold nan"),
    (_set("uniforms", [1.0]), r"uniforms hold 1\.0"),
    (_set("uniforms", [-0.25]), r"uniforms hold -0\.25"),
    (_set("uniforms", [True]), r"uniforms hold True"),
    (_set("uniforms", ["0.5"]), r"uniforms hold '0\.5'"),
    (_set("uniforms", "0.5"), r"uniforms must be a list"),
    (_set("uniforms", [0.5] * 2049), r"uniforms must be a list of at most 2048 draws"),
    (_set("agents", ["robot_0", "robot_0"]), r"name an agent twice"),
    (_set("agents", ["robot_0", "robot_1", "robot_1"]), r"name an agent twice"),
    (_set("agents", ["robot_1"]), r"agents must be none or all of"),
    (_set("agents", ["robot_7", "robot_1"]), r"unknown agents \['robot_7'\]"),
    (_set("agents", "robot_0"), r"agents must be a list of agent names"),
    (_set("agents", [0, 1]), r"agents must be a list of agent names"),
    (_set("cycles", -(10**12)), r"cycles must be an integer in 0\.\.200, got -1000000000000"),
    (_set("cycles", 201), r"cycles must be an integer in 0\.\.200, got 201"),
    (_set("cycles", 3.0), r"cycles must be an integer in 0\.\.200, got 3\.0"),
    (_set("cycles", True), r"cycles must be an integer in 0\.\.200, got True"),
    (_set("state", 3.9), r"state must be an integer in 0\.\.\d+, got 3\.9"),
    (_set("state", "5"), r"state must be an integer in 0\.\.\d+, got '5'"),
    (_set("state", False), r"state must be an integer in 0\.\.\d+, got False"),
    (_set("state", -1), r"state must be an integer in 0\.\.\d+, got -1"),
    (_set("state", 2**300), r"state must be an integer in 0\.\.\d+, got \d+"),
    (_set("last_collision", 1), r"last_collision must be a bool, got 1"),
    (_set("last_collision", "no"), r"last_collision must be a bool, got 'no'"),
    (_drop("cycles"), r"the sim state lacks \['cycles'\]"),
]


@pytest.mark.parametrize(("edit", "message"), BAD, ids=[m for _, m in BAD])
def test_a_sim_state_get_sim_state_could_not_give_is_refused_naming_the_field(edit, message):
    env = _maze()
    before = env.get_sim_state()
    state = env.get_sim_state()
    edit(state)
    with pytest.raises(ValueError, match=message):
        env.set_sim_state(state)
    assert env.get_sim_state() == before
    env.step(dict.fromkeys(env.agents, 1))  # the env goes on as it was


def test_a_sim_state_that_is_not_a_dict_is_refused():
    with pytest.raises(ValueError, match="a sim state is a dict, got list"):
        _maze().set_sim_state([])


def test_the_joint_state_bound_is_the_worlds():
    env = _maze()
    top = env.unwrapped.dynamics.num_states - 1
    state = env.get_sim_state()
    with pytest.raises(ValueError, match=f"state must be an integer in 0..{top}, got {top + 1}"):
        env.set_sim_state({**state, "state": top + 1})
    env.set_sim_state({**state, "state": np.int64(top)})  # numpy integers, as reset takes them
    assert env.get_sim_state()["state"] == top


def test_what_get_sim_state_gives_is_taken_and_continues_the_same_trajectory():
    env, twin = _maze(), _maze()
    twin.set_sim_state(env.get_sim_state())
    twin.np_random.bit_generator.state = env.np_random.bit_generator.state
    for _ in range(30):
        if not env.agents:
            env.reset()
            twin.reset()
        actions = dict.fromkeys(env.agents, 2)
        assert env.step(actions)[1] == twin.step(actions)[1]
        assert env.get_sim_state() == twin.get_sim_state()


def test_an_episode_over_and_a_tuple_of_draws_are_taken():
    env = _maze()
    state = {**env.get_sim_state(), "agents": [], "cycles": 200, "uniforms": (0.0, 0.5)}
    env.set_sim_state(state)
    assert env.get_sim_state() == {**state, "uniforms": [0.0, 0.5]}


def test_the_factored_stepper_refuses_the_same_values():
    """A world too big for joint rows (each robot steps from its own row) checks alike."""
    env = warehouse_v0.parallel_env(num_robots=4)
    env.reset(seed=0)
    assert env.unwrapped.dynamics.memo is None
    before = env.get_sim_state()
    for field, value in (("uniforms", [math.inf]), ("agents", ["robot_2"]), ("state", 1.5)):
        with pytest.raises(ValueError, match=field):
            env.set_sim_state({**before, field: value})
    assert env.get_sim_state() == before
    env.step(dict.fromkeys(env.agents, 0))
