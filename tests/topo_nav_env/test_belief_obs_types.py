"""BeliefStateWrapper and the base env's obs_type: the "mls" output and `state()` in the base
format, the belief unchanged, the PettingZoo API for every output and format; light pickles that
continue the same trajectory (in this process and in another)."""

from __future__ import annotations

import hashlib
import json
import pickle
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from pettingzoo import ParallelEnv
from pettingzoo.test import parallel_api_test

from topo_nav_env import grid_v0, maze_v0, topo_v0
from topo_nav_env.core import pose_coordinates
from topo_nav_env.planners import QStarMLS
from topo_nav_env.wrappers import BeliefStateWrapper
from topo_nav_env.wrappers.filters import JointFilter

MAKERS = {"grid": grid_v0.parallel_env, "maze": maze_v0.parallel_env, "topo": topo_v0.parallel_env}
FLOAT_TYPES = ("one_hot", "coords")


def random_actions(env, rng) -> dict[str, int]:
    return {a: int(rng.integers(env.action_space(a).n)) for a in env.agents}


def encode(world, obs_type: str, poses: np.ndarray) -> np.ndarray:
    """Per-robot `poses` in a float format, written from `TeamNavEnv`'s description."""
    if obs_type == "one_hot":
        num = world.motion.num_poses
        out = np.zeros(num * len(poses), dtype=np.float32)
        out[np.arange(len(poses)) * num + poses] = 1.0
        return out
    return pose_coordinates(world.map, world.motion)[poses].ravel()


# ---------------------------------------------------------------------- outputs and state
@pytest.mark.parametrize("obs_type", FLOAT_TYPES)
@pytest.mark.parametrize("world", list(MAKERS))
def test_mls_and_state_are_the_most_likely_state_in_the_base_format(world, obs_type):
    """Sensing and filtering do not depend on the format: the float wrapper's observation and
    state are the pose wrapper's most likely poses encoded, in the base env's spaces."""
    make = MAKERS[world]
    floats = BeliefStateWrapper(make(max_cycles=25, obs_type=obs_type), 0.3, seed=0)
    poses = BeliefStateWrapper(make(max_cycles=25), 0.3, seed=0)
    base = floats.unwrapped
    assert floats.obs_type == obs_type and poses.obs_type == "pose"
    assert floats.state_space is base.state_space and floats.state_space.dtype == np.float32
    rng = np.random.default_rng(0)
    obs_f, info_f = floats.reset(seed=0)
    obs_p, info_p = poses.reset(seed=0)
    for _ in range(80):
        assert info_f == info_p
        assert floats.most_likely_state == poses.most_likely_state
        expected = encode(base.world, obs_type, obs_p["robot_0"])
        for agent in floats.possible_agents:
            space = floats.observation_space(agent)
            assert space is base.observation_space(agent)
            value = obs_f[agent]
            assert value is obs_f["robot_0"] and not value.flags.writeable
            assert value.dtype == np.float32 and value in space
            np.testing.assert_array_equal(value, expected)
        state = floats.state()
        assert state.dtype == np.float32 and state in floats.state_space and state.flags.writeable
        np.testing.assert_array_equal(state, expected)
        np.testing.assert_array_equal(poses.state(), obs_p["robot_0"])
        if not floats.agents:
            obs_f, info_f = floats.reset()
            obs_p, info_p = poses.reset()
            continue
        actions = random_actions(floats, rng)
        obs_f, *rest_f, info_f = floats.step(actions)
        obs_p, *rest_p, info_p = poses.step(actions)
        assert rest_f == rest_p  # rewards, terminations, truncations


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
@pytest.mark.parametrize("obs_type", FLOAT_TYPES)
def test_belief_output_does_not_depend_on_the_format(obs_type, dtype):
    floats = BeliefStateWrapper(
        maze_v0.parallel_env(obs_type=obs_type), 0.2, "belief", seed=1, belief_dtype=dtype
    )
    poses = BeliefStateWrapper(maze_v0.parallel_env(), 0.2, "belief", seed=1, belief_dtype=dtype)
    assert floats.observation_space("robot_0") == poses.observation_space("robot_0")
    assert floats.observation_space("robot_0").dtype == dtype
    rng = np.random.default_rng(1)
    obs_f, _ = floats.reset(seed=1)
    obs_p, _ = poses.reset(seed=1)
    for _ in range(30):
        assert obs_f["robot_0"].dtype == dtype
        np.testing.assert_array_equal(obs_f["robot_0"], obs_p["robot_0"])
        np.testing.assert_array_equal(
            floats.state(), floats.unwrapped.observation_of(poses.most_likely_state)
        )
        actions = random_actions(floats, rng)
        obs_f, *_ = floats.step(actions)
        obs_p, *_ = poses.step(actions)


@pytest.mark.parametrize("obs_type", FLOAT_TYPES)
def test_qstar_mls_acts_alike_in_every_format(obs_type):
    runs = []
    for kwargs in ({}, {"obs_type": obs_type}):
        wrapped = BeliefStateWrapper(grid_v0.parallel_env(max_cycles=30, **kwargs), 0.3, seed=2)
        planner = QStarMLS(wrapped)
        obs, _ = wrapped.reset(seed=2)
        chosen = []
        while wrapped.agents:
            actions = planner.predict(obs)
            chosen.append(actions)
            obs, *_ = wrapped.step(actions)
        runs.append(chosen)
    assert runs[0] == runs[1] and len(runs[0]) > 1


class _NoEncoderEnv(ParallelEnv):
    """An exact model, a float obs_type and no `observation_of` to encode a state with."""

    metadata = {"name": "no_encoder"}

    def __init__(self) -> None:
        inner = grid_v0.parallel_env(obs_type="one_hot")
        self.possible_agents = inner.possible_agents
        self.model, self.world, self.joint_state = inner.model, inner.world, inner.joint_state
        self.obs_type = "one_hot"


def test_a_float_format_without_observation_of_is_refused():
    with pytest.raises(TypeError, match="obs_type='one_hot' needs the env's observation_of"):
        BeliefStateWrapper(_NoEncoderEnv())


# ---------------------------------------------------------------------- PettingZoo API
@pytest.mark.parametrize(
    "output,dtype", [("mls", np.float64), ("belief", np.float64), ("belief", np.float32)]
)
@pytest.mark.parametrize("obs_type", FLOAT_TYPES)
@pytest.mark.parametrize("world", list(MAKERS))
def test_parallel_api_in_every_format(world, obs_type, output, dtype):
    # obs_type="pose": test_belief.py::test_parallel_api
    env = MAKERS[world](obs_type=obs_type)
    parallel_api_test(BeliefStateWrapper(env, 0.2, output, belief_dtype=dtype), num_cycles=60)


# ---------------------------------------------------------------------- pickling
def digest(value: np.ndarray) -> list:
    return [value.dtype.str, list(value.shape), hashlib.sha256(value.tobytes()).hexdigest()]


def play(env, steps: int, seed: int) -> list:
    """`steps` steps of seeded random actions (resetting without a seed when an episode ends):
    every observation (digested), reward, flag, info, belief and state."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        if not env.agents:
            obs, infos = env.reset()
            out.append(("reset", {a: digest(o) for a, o in obs.items()}, infos))
        actions = {a: int(rng.integers(env.action_space(a).n)) for a in env.agents}
        obs, rewards, terms, truncs, infos = env.step(actions)
        obs = {a: digest(o) for a, o in obs.items()}
        out.append((obs, rewards, terms, truncs, infos, digest(env.belief), digest(env.state())))
    return out


def mid_episode(make, obs_type: str, output: str, steps: int = 47, **kwargs):
    wrapped = BeliefStateWrapper(
        make(max_cycles=30, obs_type=obs_type), 0.3, output, seed=0, **kwargs
    )
    wrapped.reset(seed=5)
    play(wrapped, steps, seed=1)  # past a few resets and into the buffered uniforms
    return wrapped


@pytest.mark.parametrize("output", ["mls", "belief"])
@pytest.mark.parametrize("obs_type", ["pose", *FLOAT_TYPES])
@pytest.mark.parametrize("world", list(MAKERS))
def test_an_unpickled_wrapper_continues_the_same_trajectory(world, obs_type, output):
    wrapped = mid_episode(MAKERS[world], obs_type, output)
    twin = pickle.loads(pickle.dumps(wrapped))
    assert twin.unwrapped.model is wrapped.unwrapped.model  # fetched from the cache
    assert (twin.obs_type, twin.output, twin.factored) == (obs_type, output, wrapped.factored)
    np.testing.assert_array_equal(twin.belief, wrapped.belief)
    assert play(twin, 400, seed=2) == play(wrapped, 400, seed=2)


def test_pickles_keep_the_joint_filter_the_warning_and_an_unreset_stream():
    # grid 2x2: the readings put the team at its goals mid-episode, the belief goes joint
    joint = BeliefStateWrapper(grid_v0.parallel_env(size=2, max_cycles=40), 0.35, seed=0)
    joint.reset(seed=2)
    rng = np.random.default_rng(2)
    while not isinstance(joint.belief_filter, JointFilter) or not joint.agents:
        if joint.agents:
            joint.step(random_actions(joint, rng))
        else:
            joint.reset()
    twin = pickle.loads(pickle.dumps(joint))
    assert isinstance(twin.belief_filter, JointFilter)
    assert play(twin, 300, seed=3) == play(joint, 300, seed=3)

    # a mis-specified filter warned once: its copy does not warn again
    with pytest.warns(RuntimeWarning, match="zero likelihood"):
        warned = mid_episode(MAKERS["grid"], "pose", "mls", steps=200, filter_noise=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert play(pickle.loads(pickle.dumps(warned)), 300, seed=4) == play(warned, 300, seed=4)

    # before any reset: the constructor's seed (sensor) and np_random (base env) carry over
    fresh = BeliefStateWrapper(maze_v0.parallel_env(obs_type="coords"), 0.3, seed=7)
    copy = pickle.loads(pickle.dumps(fresh))
    with pytest.raises(RuntimeError, match="reset"):
        _ = copy.belief
    for env in (copy, fresh):
        obs, infos = env.reset()
        env.run = [{a: digest(o) for a, o in obs.items()}, infos, *play(env, 100, seed=5)]
    assert copy.run == fresh.run


@pytest.mark.parametrize("output", ["mls", "belief"])
def test_pickles_hold_no_model_and_no_filter_tables(output):
    pytest.importorskip("numba")  # (the compiled backend packs the tables)
    from cql_agents.fast.belief_tables import filter_tables

    wrapped = mid_episode(maze_v0.parallel_env, "one_hot", output)
    tables = filter_tables(wrapped)  # built and kept while the wrapper lives
    size = len(pickle.dumps(wrapped))
    assert size < len(pickle.dumps(wrapped.unwrapped)) + 40_000, size  # the model: ~80 MB
    twin = pickle.loads(pickle.dumps(wrapped))
    rebuilt = filter_tables(twin)
    assert rebuilt.keys() == tables.keys()
    for key, value in tables.items():
        np.testing.assert_array_equal(rebuilt[key], value, err_msg=key)


CHILD = """
import json, pickle, sys
sys.path[:0] = json.loads(sys.argv[1])
from test_belief_obs_types import play
wrapped = pickle.loads(sys.stdin.buffer.read())
print(json.dumps(play(wrapped, 300, seed=2)))
"""


@pytest.mark.parametrize("obs_type,output", [("coords", "mls"), ("one_hot", "belief")])
def test_a_copy_in_another_process_continues_the_same_trajectory(obs_type, output):
    wrapped = mid_episode(MAKERS["maze"], obs_type, output)
    child = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps([str(Path(__file__).parent), *sys.path])],
        input=pickle.dumps(wrapped),
        capture_output=True,
        check=True,
    )
    expected = json.loads(json.dumps(play(wrapped, 300, seed=2)))  # tuples as lists
    assert json.loads(child.stdout) == expected
