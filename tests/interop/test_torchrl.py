"""TorchRL's `PettingZooWrapper` on every world and on the belief wrapper (the ``[interop]`` extra).

Each case runs `check_env_specs`, then a seeded rollout that is replayed on a fresh copy of the
env with the same seed and actions: TorchRL must hand over exactly the env's observations,
rewards, ``collision`` flags and global state.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch", reason='pip install "topo-nav[interop]"')
pytest.importorskip("torchrl", reason='TorchRL is not installed: pip install "topo-nav[interop]"')

from interop_worlds import NAMES, OBS_TYPES, load_example, make_world  # noqa: E402
from torchrl.envs.libs.pettingzoo import PettingZooWrapper  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from topo_nav_env import grid_v0  # noqa: E402
from topo_nav_env.wrappers import BeliefStateWrapper  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested:UserWarning")
STEPS = 40  # more than one episode of MAX_CYCLES: the rollout resets inside


def as_env_observation(value: torch.Tensor, space) -> np.ndarray:
    """A TorchRL observation back in the env's format (TorchRL one-hot encodes MultiDiscrete)."""
    array = value.numpy()
    return array.argmax(-1) if space.__class__.__name__ == "MultiDiscrete" else array


def replay_matches(make, seed: int) -> None:
    """Roll out ``make()`` in TorchRL, then replay its actions on a fresh ``make()``."""
    env = PettingZooWrapper(make(), return_state=True)
    check_env_specs(env, seed=seed)
    ((group, agents),) = env.group_map.items()
    rollout = env.rollout(
        STEPS, tensordict=env.reset(seed=seed), auto_reset=False, break_when_any_done=False
    )
    assert rollout.batch_size == (STEPS,)

    world = make()
    space = world.observation_space(agents[0])
    obs, infos = world.reset(seed=seed)
    for t in range(STEPS):
        assert np.array_equal(
            as_env_observation(rollout[group, "observation"][t], space),
            np.stack([obs[a] for a in agents]),
        )
        actions = {a: int(rollout[group, "action"][t, k]) for k, a in enumerate(agents)}
        obs, rewards, terminations, truncations, infos = world.step(actions)
        step = rollout["next"][t]
        assert step[group, "reward"].squeeze(-1).tolist() == [rewards[a] for a in agents]
        assert step[group, "info", "collision"].tolist() == [infos[a]["collision"] for a in agents]
        assert np.array_equal(step["state"].numpy(), world.state())
        done = all(terminations.values()) or all(truncations.values())
        assert bool(step["done"]) == done
        if done:  # TorchRL resets unseeded; so does the replay
            obs, infos = world.reset()
        else:
            assert np.array_equal(
                as_env_observation(step[group, "observation"], space),
                np.stack([obs[a] for a in agents]),
            )


@pytest.mark.parametrize("obs_type", OBS_TYPES)
@pytest.mark.parametrize("name", NAMES)
def test_every_world_checks_and_replays(name, obs_type):
    replay_matches(lambda: make_world(name, obs_type), seed=3)


@pytest.mark.parametrize(
    "output, options",
    [("mls", {}), ("belief", {}), ("belief", {"belief_dtype": np.float32})],
    ids=["mls", "belief-float64", "belief-float32"],
)
def test_belief_wrapper_checks_and_replays(output, options):
    def make():
        world = grid_v0.parallel_env(size=2, max_cycles=25)
        return BeliefStateWrapper(world, sensor_noise=0.2, output=output, seed=0, **options)

    replay_matches(make, seed=5)
    env = PettingZooWrapper(make())
    info = env.reset(seed=5)["robot", "info"]
    assert set(info.keys()) == {"collision", "sensor", "true_state"}
    if output == "belief":
        expected = getattr(torch, np.dtype(options.get("belief_dtype", np.float64)).name)
        assert env.observation_spec["robot", "observation"].dtype == expected


def test_example_trains_and_reports(capsys):
    example = load_example("torchrl_mappo")
    returns = example.main(["--iterations", "2", "--frames-per-batch", "200"])
    assert len(returns) == 2 and all(np.isfinite(returns))
    assert "iteration 2" in capsys.readouterr().out
