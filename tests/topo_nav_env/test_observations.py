"""Observation formats (obs_type): spaces, values, PettingZoo conformance, unchanged dynamics;
reset infos carry the step infos' keys."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from pettingzoo.test import api_test, parallel_api_test, state_test

from topo_nav_env import grid_v0, maze_v0, topo_v0
from topo_nav_env.core import OBS_TYPES, pose_coordinates

pytestmark = [
    pytest.mark.filterwarnings("ignore:Observation space for each agent probably:UserWarning"),
    pytest.mark.filterwarnings("ignore:.*numpy array is all zeros:UserWarning"),
]

WORLDS = {
    "grid": (grid_v0, {}),
    "maze": (maze_v0, {}),
    "topo-ring": (topo_v0, {}),
    "topo-3-robots": (topo_v0, {"world_map": "A..\n.#.\n.Bc\nC.b\n#a#"}),
}


@pytest.mark.parametrize("obs_type", OBS_TYPES)
@pytest.mark.parametrize("world", list(WORLDS))
def test_every_world_passes_the_pettingzoo_tests_in_every_format(world, obs_type):
    module, kwargs = WORLDS[world]
    parallel_api_test(module.parallel_env(obs_type=obs_type, **kwargs), num_cycles=200)
    api_test(module.env(obs_type=obs_type, **kwargs), num_cycles=200)
    state_test(
        module.env(obs_type=obs_type, **kwargs), module.parallel_env(obs_type=obs_type, **kwargs)
    )


@pytest.mark.parametrize("obs_type", ["one_hot", "coords"])
@pytest.mark.parametrize("world", list(WORLDS))
def test_float_formats_are_float32_boxes_in_zero_one(world, obs_type):
    module, kwargs = WORLDS[world]
    env = module.parallel_env(obs_type=obs_type, **kwargs)
    assert env.unwrapped.obs_type == obs_type
    n, poses = len(env.possible_agents), env.unwrapped.world.motion.num_poses
    size = n * poses if obs_type == "one_hot" else 3 * n
    for space in [env.observation_space(a) for a in env.possible_agents] + [env.state_space]:
        assert isinstance(space, gymnasium.spaces.Box) and space.dtype == np.float32
        assert space.shape == (size,)
        assert (space.low == 0).all() and (space.high == 1).all()
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(100):
        for agent in env.agents:
            assert obs[agent].dtype == np.float32 and obs[agent] in env.observation_space(agent)
            np.testing.assert_array_equal(obs[agent], env.state())
        assert env.state() in env.state_space
        obs, *_ = env.step({a: int(rng.integers(env.action_space(a).n)) for a in env.agents})
        if not env.agents:
            obs, _ = env.reset()


def test_one_hot_concatenates_each_robots_one_hot_pose():
    env = maze_v0.parallel_env(obs_type="one_hot")
    obs, _ = env.reset(seed=0, options={"state": (4, 9)})
    expected = np.zeros(2 * 172, dtype=np.float32)
    expected[[4, 172 + 9]] = 1.0
    np.testing.assert_array_equal(obs["robot_0"], expected)
    np.testing.assert_array_equal(env.unwrapped.observation_of(env.unwrapped.joint_state), expected)


def test_coords_on_a_grid_map():
    env = grid_v0.parallel_env(size=3, obs_type="coords")
    obs, _ = env.reset(seed=0)  # robot_0 at (2, 0), robot_1 at (2, 2): compass motion, no heading
    np.testing.assert_array_equal(obs["robot_0"], np.array([1, 0, 0, 1, 1, 0], dtype=np.float32))
    env.reset(options={"state": [4, 1]})  # (1, 1) and (0, 1)
    np.testing.assert_array_equal(env.state(), np.array([0.5, 0.5, 0, 0, 0.5, 0], np.float32))


def test_coords_of_oriented_poses_carry_the_heading():
    env = maze_v0.parallel_env(obs_type="coords")
    obs, _ = env.reset(seed=0)  # A at (4, 1) facing E, B at (4, 13) facing W; 6 x 15 grid
    expected = np.array([4 / 5, 1 / 14, 0.25, 4 / 5, 13 / 14, 0.75], dtype=np.float32)
    np.testing.assert_array_equal(obs["robot_1"], expected)


def test_coords_of_a_graph_map_number_the_nodes():
    env = topo_v0.parallel_env(obs_type="coords")  # the 8-node ring, robots at nodes 0 and 4
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["robot_0"], np.array([0, 0, 0, 4 / 7, 0, 0], np.float32))
    world = env.unwrapped.world
    coords = pose_coordinates(world.map, world.motion)
    np.testing.assert_array_equal(coords[:, 0], np.arange(8, dtype=np.float32) / 7)


@pytest.mark.parametrize("world", list(WORLDS))
def test_the_format_changes_the_observation_only(world):
    # same seed and actions: the same joint states, rewards and flags in every format
    module, kwargs = WORLDS[world]

    def run(obs_type):
        env = module.parallel_env(obs_type=obs_type, max_cycles=40, **kwargs)
        rng = np.random.default_rng(1)
        env.reset(seed=4)
        out = []
        for _ in range(300):
            actions = {a: int(rng.integers(env.action_space(a).n)) for a in env.agents}
            _, rewards, terms, truncs, infos = env.step(actions)
            out.append((env.unwrapped.joint_state, rewards, terms, truncs, infos))
            if not env.agents:
                env.reset()
        return out

    pose = run("pose")
    assert run("one_hot") == pose and run("coords") == pose


def test_observations_are_read_only():
    for obs_type in OBS_TYPES:
        env = grid_v0.parallel_env(obs_type=obs_type)
        obs, _ = env.reset(seed=0)
        with pytest.raises(ValueError, match="read-only"):
            obs["robot_0"][0] = 1
        env.state()[0] = 1  # a copy


@pytest.mark.parametrize("bad", ["onehot", "POSE", None, 1])
def test_bad_obs_type(bad):
    with pytest.raises(ValueError, match=f"obs_type must be one of .*got {bad!r}"):
        grid_v0.parallel_env(obs_type=bad)


@pytest.mark.parametrize("world", list(WORLDS))
def test_reset_infos_carry_the_step_infos_keys(world):
    module, kwargs = WORLDS[world]
    env = module.parallel_env(**kwargs)
    _, infos = env.reset(seed=0)
    assert infos == {agent: {"collision": False} for agent in env.possible_agents}
    _, _, _, _, step_infos = env.step({a: 0 for a in env.agents})
    assert {a: set(i) for a, i in infos.items()} == {a: set(i) for a, i in step_infos.items()}
    aec = module.env(**kwargs)
    aec.reset(seed=0)
    assert aec.infos == {agent: {"collision": False} for agent in aec.possible_agents}
