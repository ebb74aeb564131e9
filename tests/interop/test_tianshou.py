"""Tianshou 2.x multi-agent collection on the AEC worlds (the ``[interop]`` extra).

Two DQN learners (one per robot) collect through `tianshou.env.PettingZooEnv` in two vectorised
copies; the first copy's transitions are replayed on a fresh AEC world with the same seed and
actions: Tianshou must see the world's turn order, observations, shared rewards and flags.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("tianshou", reason='Tianshou is not installed: pip install "topo-nav[interop]"')

import torch  # noqa: E402
from interop_worlds import MAX_CYCLES, NAMES, OBS_TYPES, load_example, make_world  # noqa: E402
from tianshou.data import Collector, CollectStats, VectorReplayBuffer  # noqa: E402
from tianshou.env import DummyVectorEnv  # noqa: E402
from tianshou.env.pettingzoo_env import PettingZooEnv  # noqa: E402

EPISODES = 3


@pytest.fixture(scope="module")
def example():
    return load_example("tianshou_dqn")


@pytest.mark.parametrize("obs_type", OBS_TYPES)
@pytest.mark.parametrize("name", NAMES)
def test_collection_replays_on_the_aec_world(name, obs_type, example):
    torch.manual_seed(0)

    def env_fn():
        return PettingZooEnv(make_world(name, obs_type, aec=True))

    envs = DummyVectorEnv([env_fn, env_fn])
    envs.seed(7)  # copy i: reset(seed=7 + i)
    algorithm = example.make_algorithm(env_fn(), gamma=0.95)
    collector = Collector[CollectStats](
        algorithm, envs, VectorReplayBuffer(4 * MAX_CYCLES * EPISODES, 2), exploration_noise=True
    )
    collector.reset()  # each copy's first reset after its seeding one
    stats = collector.collect(n_episode=EPISODES)
    assert stats.n_collected_episodes == EPISODES

    first = collector.buffer.buffers[0]
    world = make_world(name, obs_type, aec=True)
    agents = world.possible_agents
    world.reset(seed=7)
    world.reset()
    for t in range(len(first)):
        k = t % len(agents)  # the robots act in turn, robot_0 first
        assert first.obs.agent_id[t] == agents[k]
        assert np.array_equal(first.obs.obs[t], world.observe(agents[k]))
        world.step(int(first.act[t]))
        rewards = [world.rewards[a] for a in agents]
        assert first.rew[t].tolist() == rewards
        assert len(set(rewards)) == 1  # one team reward
        assert first.terminated[t] == world.terminations[agents[k]]
        assert first.truncated[t] == world.truncations[agents[k]]
        if first.done[t]:
            assert k == len(agents) - 1  # an episode ends on the last robot's turn
            world.reset()
        elif k == len(agents) - 1:  # the joint step happened: its collision flag is recorded
            assert first.info.collision[t] == world.infos[agents[0]]["collision"]


def test_example_trains(example, capsys):
    result = example.main(["--epochs", "1", "--epoch-steps", "200", "--envs", "2"])
    assert result.train_step >= 200 and np.isfinite(result.best_reward)
    assert "after training" in capsys.readouterr().out
