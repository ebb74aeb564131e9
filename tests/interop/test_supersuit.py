"""SuperSuit on the worlds: vector envs for SB3 (PPO), subprocess copies, observation wrappers.

The observation wrappers need a `Box` observation (``obs_type="one_hot"`` / ``"coords"``); each
wrapped env must pass PettingZoo's API tests and transform the world's observation as SuperSuit
documents. ``color_reduction_v0`` and ``resize_v1`` are image wrappers (3-d observations) and do
not apply to these vectors. ``black_death_v3`` accepts the Box formats but is broken in SuperSuit
3.11 for any env: it ends an episode only when an agent is both terminated and truncated, so it
steps the world past its end (and it reports ``np.bool_`` flags); the robots of a world finish
together, so it has nothing to do here anyway.
"""

from __future__ import annotations

import numpy as np
import pytest

ss = pytest.importorskip(
    "supersuit", reason='SuperSuit is not installed: pip install "topo-nav[interop]"'
)
pytest.importorskip("stable_baselines3", reason='pip install "topo-nav[interop]"')

import torch  # noqa: E402
from interop_worlds import FLOAT_TYPES, MAX_CYCLES, NAMES, load_example, make_world  # noqa: E402
from pettingzoo.test import api_test, parallel_api_test  # noqa: E402

from topo_nav_env import grid_v0  # noqa: E402

pytestmark = [
    # SuperSuit's subprocess vector env raises in __del__ in forked children; nothing to act on
    pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning"),
    # delay_observations_v0 starts with zeros, as it should
    pytest.mark.filterwarnings("ignore:Observation numpy array is all zeros:UserWarning"),
]


@pytest.fixture(scope="module")
def example():
    return load_example("supersuit_sb3_ppo")


def rollout(vec_env, actions: np.ndarray) -> list[tuple]:
    """(observations, rewards, dones) of each step of `actions` (steps x slots)."""
    return [tuple(np.copy(x) for x in vec_env.step(a)[:3]) for a in actions]


@pytest.mark.parametrize("name", NAMES)
def test_subprocess_copies_match_the_in_process_ones(name, example):
    slots = 2 * len(make_world(name).possible_agents)
    actions = np.random.default_rng(0).integers(0, 3, size=(2 * MAX_CYCLES, slots))
    steps = []
    for cpus in (0, 2):
        vec_env = example.make_vec_env(make_world(name), copies=2, cpus=cpus, seed=11)
        steps.append(rollout(vec_env, actions))
        vec_env.close()
    for (obs0, rew0, done0), (obs2, rew2, done2) in zip(*steps, strict=True):
        assert np.array_equal(obs0, obs2) and np.array_equal(rew0, rew2)
        assert np.array_equal(done0, done2)
    assert any(done.any() for _, _, done in steps[0])  # copies reset on the way


def test_copies_are_seeded_apart(example):
    vec_env = example.make_vec_env(grid_v0.parallel_env(size=3), copies=2, cpus=0, seed=11)
    first, _ = vec_env.venv.reset(seed=11)
    for copy in range(2):
        world = grid_v0.parallel_env(size=3)
        observations, _ = world.reset(seed=11 + copy)
        assert np.array_equal(first[2 * copy], observations["robot_0"])


def _trained_parameters(example, obs_type: str) -> np.ndarray:
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(0)
    world = ss.agent_indicator_v0(
        grid_v0.parallel_env(size=3, max_cycles=MAX_CYCLES, obs_type=obs_type)
    )
    vec_env = example.make_vec_env(world, copies=2, cpus=0, seed=0)
    model = PPO("MlpPolicy", vec_env, n_steps=64, batch_size=64, n_epochs=2, verbose=0)
    model.learn(total_timesteps=512)
    vec_env.close()
    assert model.num_timesteps == 512
    return torch.nn.utils.parameters_to_vector(model.policy.parameters()).detach().numpy()


@pytest.mark.parametrize("obs_type", FLOAT_TYPES)
def test_sb3_ppo_trains_the_same_for_one_seed(obs_type, example):
    first = _trained_parameters(example, obs_type)
    assert np.isfinite(first).all()
    assert np.array_equal(first, _trained_parameters(example, obs_type))


def test_example_trains_and_reports(example, capsys):
    model = example.main(["--timesteps", "256", "--copies", "2"])
    assert model.num_timesteps >= 256
    assert "greedy team return" in capsys.readouterr().out


# ------------------------------------------------------------------ observation wrappers
def _stacked(history: list[np.ndarray], k: int, pad: np.ndarray | None = None) -> np.ndarray:
    """The last `k` observations end to end, padded before the first with `pad` (else zeros)."""
    frames = [np.zeros_like(history[0]) if pad is None else pad] * k + history
    return np.concatenate(frames[-k:])


# name -> (wrap, expected wrapped observation from the world's observations so far, agent index)
WRAPPERS = {
    "agent_indicator_v0": (
        ss.agent_indicator_v0,
        lambda history, k: np.concatenate([history[-1], np.eye(2, dtype=np.float32)[k]]),
    ),
    "delay_observations_v0": (
        lambda env: ss.delay_observations_v0(env, 2),
        lambda history, k: history[-3] if len(history) > 2 else np.zeros_like(history[0]),
    ),
    "dtype_v0": (
        lambda env: ss.dtype_v0(env, np.float16),
        lambda history, k: history[-1].astype(np.float16),
    ),
    "flatten_v0": (ss.flatten_v0, lambda history, k: history[-1].ravel()),
    "frame_stack_v1": (
        lambda env: ss.frame_stack_v1(env, 3),
        lambda history, k: _stacked(history, 3),
    ),
    "frame_stack_v2": (  # v2 pads with the reset observation
        lambda env: ss.frame_stack_v2(env, 3),
        lambda history, k: _stacked(history, 3, pad=history[0]),
    ),
    "max_observation_v0": (
        lambda env: ss.max_observation_v0(env, 2),
        lambda history, k: np.max(history[-2:], axis=0),
    ),
    "normalize_obs_v0": (
        lambda env: ss.normalize_obs_v0(env, env_min=-1.0, env_max=1.0),
        lambda history, k: history[-1] * 2 - 1,
    ),
    "pad_action_space_v0": (ss.pad_action_space_v0, lambda history, k: history[-1]),
    "pad_observations_v0": (ss.pad_observations_v0, lambda history, k: history[-1]),
    "reshape_v0": (
        lambda env: ss.reshape_v0(env, (2, env.observation_space("robot_0").shape[0] // 2)),
        lambda history, k: history[-1].reshape(2, -1),
    ),
}


@pytest.mark.parametrize("obs_type", FLOAT_TYPES)
@pytest.mark.parametrize("wrapper", sorted(WRAPPERS))
def test_observation_wrapper(wrapper, obs_type):
    wrap, expected = WRAPPERS[wrapper]
    parallel_api_test(wrap(grid_v0.parallel_env(size=3, obs_type=obs_type)), num_cycles=50)
    api_test(wrap(grid_v0.env(size=3, obs_type=obs_type)), num_cycles=50)

    world = grid_v0.parallel_env(size=3, max_cycles=MAX_CYCLES, obs_type=obs_type)
    wrapped = wrap(grid_v0.parallel_env(size=3, max_cycles=MAX_CYCLES, obs_type=obs_type))
    plain, _ = world.reset(seed=2)
    observations, _ = wrapped.reset(seed=2)
    history = [plain["robot_0"]]
    rng = np.random.default_rng(2)
    while True:
        for k, agent in enumerate(world.possible_agents):
            want = expected(history, k)  # every robot observes the same joint pose
            assert observations[agent].dtype == want.dtype
            assert np.allclose(observations[agent], want), (wrapper, agent, len(history))
            assert wrapped.observation_space(agent).contains(observations[agent])
        if not world.agents:
            break
        actions = {a: int(rng.integers(4)) for a in world.agents}
        plain, *_ = world.step(actions)
        observations, *_ = wrapped.step(actions)
        history.append(plain["robot_0"])
