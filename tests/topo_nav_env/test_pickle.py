"""Light envs: a pickled env carries its world and simulation state, not the exact model, and the
copy continues the same trajectory (in this process or another)."""

from __future__ import annotations

import copy
import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from topo_nav_env import grid_v0, maze_v0, topo_v0

MAKERS = {
    "grid": lambda **kw: grid_v0.parallel_env(size=3, **kw),
    "maze": lambda **kw: maze_v0.parallel_env(**kw),
    "topo-ring": lambda **kw: topo_v0.parallel_env(**kw),
    "topo-3-robots": lambda **kw: topo_v0.parallel_env(world_map="A..\n.#.\n.Bc\nC.b\n#a#", **kw),
}


def play(env, steps: int, seed: int) -> list:
    """`steps` steps of seeded random actions (resetting without a seed when an episode ends):
    every observation, reward, flag and info."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        if not env.agents:
            obs, infos = env.reset()
            out.append(("reset", {a: o.tolist() for a, o in obs.items()}, infos))
        actions = {a: int(rng.integers(env.action_space(a).n)) for a in env.agents}
        obs, rewards, terms, truncs, infos = env.step(actions)
        out.append(({a: o.tolist() for a, o in obs.items()}, rewards, terms, truncs, infos))
    return out


def mid_episode(make, **kwargs):
    env = make(max_cycles=30, **kwargs)
    env.reset(seed=5)
    play(env, 47, seed=1)  # past a few truncations and into the uniform buffer
    return env


@pytest.mark.parametrize("obs_type", ["pose", "one_hot"])
@pytest.mark.parametrize("world", list(MAKERS))
def test_an_unpickled_env_continues_the_same_trajectory(world, obs_type):
    env = mid_episode(MAKERS[world], obs_type=obs_type)
    twin = pickle.loads(pickle.dumps(env))
    assert twin.unwrapped.joint_state == env.unwrapped.joint_state and twin.agents == env.agents
    assert play(twin, 2000, seed=2) == play(env, 2000, seed=2)


@pytest.mark.parametrize("world", list(MAKERS))
def test_pickles_hold_no_model(world):
    env = mid_episode(MAKERS[world])
    size = len(pickle.dumps(env))
    assert size < 64_000, size  # the maze's model alone is some 100 MB
    twin = pickle.loads(pickle.dumps(env))
    assert twin.unwrapped.model is env.unwrapped.model  # fetched from the cache
    assert copy.deepcopy(env).unwrapped.model is env.unwrapped.model


def test_the_aec_env_and_a_fresh_env_pickle_too():
    aec = maze_v0.env()
    aec.reset(seed=0)
    aec.step(2)
    twin = pickle.loads(pickle.dumps(aec))
    assert len(pickle.dumps(aec)) < 64_000
    for action in [2, 0, 1, 2, 2, 1]:
        aec.step(action)
        twin.step(action)
        assert twin.unwrapped.joint_state == aec.unwrapped.joint_state
        assert twin.rewards == aec.rewards
    fresh = pickle.loads(pickle.dumps(grid_v0.parallel_env()))
    assert fresh.reset(seed=0)[0]["robot_0"].tolist() == [6, 8]


CHILD = """
import json, pickle, sys
sys.path[:0] = json.loads(sys.argv[1])
from test_pickle import play
env = pickle.loads(sys.stdin.buffer.read())
print(json.dumps(play(env, 1500, seed=2)))
"""


def test_a_copy_in_another_process_continues_the_same_trajectory():
    # what SB3's SubprocVecEnv, RLlib's env runners and SuperSuit's concat do with an env
    env = mid_episode(MAKERS["maze"])
    child = subprocess.run(
        [sys.executable, "-c", CHILD, json.dumps([str(Path(__file__).parent), *sys.path])],
        input=pickle.dumps(env),
        capture_output=True,
        check=True,
    )
    expected = json.loads(json.dumps(play(env, 1500, seed=2)))  # tuples as lists, like the child
    assert json.loads(child.stdout) == expected
