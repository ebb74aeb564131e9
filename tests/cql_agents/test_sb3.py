"""SB3 adapters and baselines (`cql_agents.sb3`): checkers, VecEnv contract, seeding, training."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo import ParallelEnv

pytest.importorskip("stable_baselines3")

from gymnasium.utils.env_checker import check_env as gym_check_env  # noqa: E402
from stable_baselines3.common.env_checker import check_env as sb3_check_env  # noqa: E402

from cql_agents.sb3 import CentralEnv, SB3Policy, SharedVecEnv, train_sb3  # noqa: E402
from topo_nav_env import grid_v0, maze_v0, topo_v0  # noqa: E402

SMALL = {"net_arch": [32]}


def grid2(**kwargs):
    return grid_v0.parallel_env(size=2, **kwargs)


class ToyEnv(ParallelEnv):
    """Two agents; robot_1 is done after `short` steps, robot_0 after `long` (or truncated).

    Starts are random (so seeded copies differ); spaces are configurable for the error tests.
    """

    metadata = {"name": "toy", "render_modes": []}

    def __init__(self, short=1, long=3, obs_space=None, act_space=None, truncate=False):
        self.possible_agents = ["robot_0", "robot_1"]
        self.agents = []
        self._obs_space = obs_space or spaces.MultiDiscrete([5, 5])
        self._act_space = act_space or spaces.Discrete(2)
        self.short, self.long, self.truncate = short, long, truncate
        self.render_mode = None
        self.rng = np.random.default_rng()

    def observation_space(self, agent):
        return self._obs_space

    def action_space(self, agent):
        return self._act_space

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.t = 0
        self.agents = self.possible_agents[:]
        start = self.rng.integers(0, 5, size=2)
        if not isinstance(self._obs_space, spaces.MultiDiscrete):
            start = self._obs_space.sample()
        return {a: start.copy() for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        assert set(actions) == set(self.agents), (actions, self.agents)
        self.t += 1
        obs = {a: np.full(2, self.t % 5, dtype=np.int64) for a in self.agents}
        if not isinstance(self._obs_space, spaces.MultiDiscrete):
            obs = {a: self._obs_space.sample() for a in self.agents}
        rew = {a: 1.0 + self.possible_agents.index(a) for a in self.agents}
        done = {a: self.t >= (self.short if a == "robot_1" else self.long) for a in self.agents}
        term = {a: d and not self.truncate for a, d in done.items()}
        trunc = {a: d and self.truncate for a, d in done.items()}
        infos = {a: {"t": self.t} for a in self.agents}
        self.agents = [a for a in self.agents if not done[a]]
        return obs, rew, term, trunc, infos


# ---------------------------------------------------------------------- checkers and spaces
@pytest.mark.parametrize(
    "env_fn",
    [grid2, lambda: maze_v0.parallel_env(), lambda: topo_v0.parallel_env(), lambda: ToyEnv()],
)
def test_central_env_passes_both_checkers(env_fn):
    env = CentralEnv(env_fn)
    gym_check_env(env, skip_render_check=True)
    sb3_check_env(env, warn=True)
    assert env.action_space.n == np.prod([env.par_env.action_space(a).n for a in env.codec.agents])


def test_central_joint_action_matches_model_encoding():
    env = CentralEnv(lambda: grid2(success_prob=1.0))
    model = env.par_env.unwrapped.model
    obs, _ = env.reset(seed=0)
    # robot_0 (bottom-left) goes N, robot_1 (bottom-right) goes N: joint action (0, 0) = 0;
    # then E for robot_0 and W for robot_1 would collide; check the decoding instead.
    joint = int(model.encode_actions(np.array([2, 3])))  # robot_0 E, robot_1 W
    before = env.par_env.state()
    env.step(joint)
    after = env.par_env.state()
    assert not np.array_equal(before, after)
    assert env.codec.action_counts == [4, 4]
    assert joint == 2 * 4 + 3


def test_central_goal_terminates_and_limit_truncates():
    env = CentralEnv(lambda: grid2(success_prob=1.0))
    model = env.par_env.unwrapped.model
    env.reset(seed=0)
    north = int(model.encode_actions(np.array([0, 0])))
    swap = int(model.encode_actions(np.array([2, 3])))  # E, W from the top row: swap sides
    _, r, term, trunc, info = env.step(north)
    assert (r, term, trunc) == (0.0, False, False) and info["collision"] is False
    _, r, term, trunc, _ = env.step(swap)
    assert (r, term, trunc) == (20.0, True, False)

    env = CentralEnv(lambda: grid2(max_cycles=2))
    env.reset(seed=0)
    stay = int(model.encode_actions(np.array([3, 2])))  # W from bottom-left, E from bottom-right
    assert env.step(stay)[2:4] == (False, False)
    assert env.step(stay)[2:4] == (False, True)


def test_shared_vec_env_shapes_dtypes_and_step_contract():
    venv = SharedVecEnv(grid2, n_envs=3)
    assert venv.num_envs == 6
    assert isinstance(venv.observation_space, spaces.Box)
    assert venv.observation_space.shape == (4 + 4 + 2,)
    assert venv.action_space == spaces.Discrete(4)
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (6, 10) and obs.dtype == np.float32
    assert all(venv.observation_space.contains(o) for o in obs)
    np.testing.assert_array_equal(obs[:, 8:], np.tile(np.eye(2, dtype=np.float32), (3, 1)))
    np.testing.assert_array_equal(obs[:, :8].sum(axis=1), 2.0)  # one-hot per robot pose
    for _ in range(30):
        obs, rewards, dones, infos = venv.step(np.random.default_rng(0).integers(0, 4, size=6))
        assert obs.shape == (6, 10) and obs.dtype == np.float32
        assert rewards.shape == (6,) and rewards.dtype == np.float32
        assert dones.shape == (6,) and dones.dtype == bool
        assert isinstance(infos, list) and len(infos) == 6
        assert all("TimeLimit.truncated" in info and "collision" in info for info in infos)
        assert all(venv.observation_space.contains(o) for o in obs)
        # both robots of one copy share the common reward and the done flag
        np.testing.assert_array_equal(rewards[0::2], rewards[1::2])
        np.testing.assert_array_equal(dones[0::2], dones[1::2])
    assert venv.get_attr("max_cycles") == [200] * 6
    assert venv.env_is_wrapped(object) == [False] * 6
    venv.close()


def test_shared_vec_env_without_render_mode_does_not_warn():
    """SB3 warned "The `render_mode` attribute is not defined" for PettingZoo envs without
    one (it is optional there); the VecEnv says None, and the copies' mode when they have one."""

    class Bare(ToyEnv):
        def __init__(self):
            super().__init__()
            del self.render_mode

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        venv = SharedVecEnv(Bare, n_envs=2)
    assert venv.render_mode is None and venv.get_attr("render_mode") == [None] * 4
    assert SharedVecEnv(lambda: grid2(render_mode="rgb_array")).render_mode == "rgb_array"


def test_shared_truncation_sets_time_limit_and_terminal_observation():
    venv = SharedVecEnv(lambda: grid2(max_cycles=3, success_prob=0.0), n_envs=2)
    venv.seed(1)
    start = venv.reset()
    for step in range(3):
        obs, rewards, dones, infos = venv.step(np.zeros(4, dtype=np.int64))
        assert dones.all() == (step == 2)
    assert all(info["TimeLimit.truncated"] for info in infos)
    for slot, info in enumerate(infos):
        np.testing.assert_array_equal(info["terminal_observation"], start[slot])
    np.testing.assert_array_equal(obs, start)  # the copies were reset


def test_shared_termination_is_not_truncation():
    venv = SharedVecEnv(lambda: grid2(success_prob=1.0), n_envs=1)
    venv.seed(0)
    venv.reset()
    venv.step(np.array([0, 0]))  # both north
    obs, rewards, dones, infos = venv.step(np.array([2, 3]))  # robot_0 east, robot_1 west
    assert dones.all() and rewards.tolist() == [20.0, 20.0]
    assert not any(info["TimeLimit.truncated"] for info in infos)
    assert all("terminal_observation" in info for info in infos)


def test_shared_pads_agents_that_finish_early_and_autoresets():
    venv = SharedVecEnv(lambda: ToyEnv(short=1, long=3), n_envs=2)
    venv.seed(0)
    venv.reset()
    obs, rewards, dones, infos = venv.step(np.zeros(4, dtype=np.int64))
    # robot_1 (slots 1 and 3) finished: terminal obs kept, then a zero observation
    assert dones.tolist() == [False, True, False, True]
    assert rewards.tolist() == [1.0, 2.0, 1.0, 2.0]
    assert not obs[1].any() and not obs[3].any()
    assert infos[1]["terminal_observation"].any() and not infos[1]["TimeLimit.truncated"]
    obs, rewards, dones, infos = venv.step(np.zeros(4, dtype=np.int64))
    assert dones.tolist() == [False, True, False, True]
    assert rewards.tolist() == [1.0, 0.0, 1.0, 0.0]
    assert infos[1]["padded"] and not infos[1]["terminal_observation"].any()
    obs, rewards, dones, infos = venv.step(np.zeros(4, dtype=np.int64))
    assert dones.all() and obs[1].any() and obs[3].any()  # robot_0 done: copies reset
    assert "padded" not in infos[0] and infos[1]["padded"]
    assert infos[0]["t"] == 3


def test_shared_padding_keeps_truncation_flag():
    venv = SharedVecEnv(lambda: ToyEnv(short=1, long=2, truncate=True), n_envs=1)
    venv.seed(0)
    venv.reset()
    _, _, dones, infos = venv.step(np.zeros(2, dtype=np.int64))
    assert dones.tolist() == [False, True] and infos[1]["TimeLimit.truncated"]
    _, _, dones, infos = venv.step(np.zeros(2, dtype=np.int64))
    assert dones.all() and infos[0]["TimeLimit.truncated"] and not infos[1]["TimeLimit.truncated"]


def test_shared_seeding_copies_differ_and_repeat():
    venv = SharedVecEnv(lambda: ToyEnv(), n_envs=4)
    assert venv.seed(7) == [7, 7, 8, 8, 9, 9, 10, 10]
    first = venv.reset()
    copies = {first[2 * i, :10].tobytes() for i in range(4)}
    assert len(copies) > 1  # copies seeded 7..10, not one seed
    venv.seed(7)
    np.testing.assert_array_equal(venv.reset(), first)

    def trajectory(seed):
        v = SharedVecEnv(grid2, n_envs=3)
        v.seed(seed)
        out = [v.reset()]
        for t in range(20):  # every robot alternates N and S: moves fail w.p. 0.1
            out.append(v.step(np.full(6, t % 2, dtype=np.int64))[0])
        return np.stack(out)

    a, b = trajectory(3), trajectory(3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[:, 0], a[:, 2])  # copies 0 and 1 draw different outcomes
    assert not np.array_equal(a, trajectory(4))


def test_unsupported_spaces_raise_type_error_naming_agent_and_space():
    with pytest.raises(TypeError, match=r"robot_0.*Dict"):
        SharedVecEnv(lambda: ToyEnv(obs_space=spaces.Dict({"a": spaces.Discrete(2)})), n_envs=1)
    with pytest.raises(TypeError, match=r"robot_0.*Box"):
        CentralEnv(lambda: ToyEnv(act_space=spaces.Box(0, 1, (1,))))
    with pytest.raises(TypeError, match="encoder"):
        SharedVecEnv(lambda: ToyEnv(), n_envs=1, encoder=42)


def test_user_encoders_and_box_observations():
    box = spaces.Box(-1.0, 1.0, shape=(2, 2), dtype=np.float32)
    venv = SharedVecEnv(lambda: ToyEnv(obs_space=box), n_envs=1)
    assert venv.observation_space.shape == (4 + 2,)
    assert venv.observation_space.low.min() == -1.0
    venv.seed(0)
    obs = venv.reset()
    assert all(venv.observation_space.contains(o) for o in obs)
    obs = venv.step(np.zeros(2, dtype=np.int64))[0]
    assert all(venv.observation_space.contains(o) for o in obs)

    def enc(obs):
        return np.asarray(obs, dtype=np.float32) / 5.0

    venv = SharedVecEnv(lambda: ToyEnv(), n_envs=2, encoder=(enc, 2))
    venv.seed(0)
    obs = venv.reset()
    assert obs.shape == (4, 4) and (obs[:, :2] < 1).all()
    env = CentralEnv(lambda: ToyEnv(), encoder=(enc, 2))
    assert env.observation_space.shape == (4,)
    with pytest.raises(ValueError, match="shape"):
        SharedVecEnv(lambda: ToyEnv(), n_envs=1, encoder=(enc, 3)).reset()


# ---------------------------------------------------------------------- training and policies
@pytest.mark.parametrize("mode", ["shared", "central"])
@pytest.mark.parametrize("algo", ["PPO", "A2C", "DQN"])
def test_each_algo_and_mode_trains_and_predicts(algo, mode):
    kwargs = {"n_steps": 32, "batch_size": 64} if algo == "PPO" else {"n_steps": 32}
    if algo == "DQN":
        kwargs = {"learning_starts": 200}
    policy = train_sb3(
        grid2,
        algo=algo,
        mode=mode,
        total_timesteps=2_000,
        seed=0,
        policy_kwargs=SMALL,
        algo_kwargs=kwargs,
    )
    assert policy.model.num_timesteps >= 2_000
    env = grid2()
    obs, _ = env.reset(seed=0)
    actions = policy.predict(obs)
    assert set(actions) == set(env.agents)
    assert all(type(a) is int and env.action_space(ag).contains(a) for ag, a in actions.items())
    assert set(policy.predict(obs, deterministic=False)) == set(env.agents)


def test_predict_contract_errors_and_agent_subsets():
    policy = train_sb3(
        grid2,
        "PPO",
        "shared",
        total_timesteps=256,
        policy_kwargs=SMALL,
        algo_kwargs={"n_steps": 32, "batch_size": 64},
    )
    env = grid2()
    obs, _ = env.reset(seed=0)
    assert set(policy.predict({"robot_1": obs["robot_1"]})) == {"robot_1"}
    assert policy.predict({}) == {}
    with pytest.raises(ValueError, match="unknown agent"):
        policy.predict({"robot_7": obs["robot_0"]})
    with pytest.raises(ValueError, match="outside"):
        policy.predict({"robot_0": np.array([0, 4])})
    with pytest.raises(ValueError, match="outside"):
        policy.predict({"robot_0": np.array([0.5, 1.0])})
    assert policy.predict({"robot_0": [2, 3]}) == policy.predict({"robot_0": np.array([2, 3])})


def _parameters(policy):
    return [p.detach().clone() for p in policy.model.policy.parameters()]


@pytest.mark.parametrize(("algo", "mode"), [("PPO", "shared"), ("DQN", "central")])
def test_same_seed_same_policy(algo, mode):
    kwargs = {"n_steps": 64} if algo == "PPO" else {"learning_starts": 200}
    runs = [
        train_sb3(
            grid2,
            algo,
            mode,
            total_timesteps=1_500,
            seed=seed,
            policy_kwargs=SMALL,
            algo_kwargs=kwargs,
        )
        for seed in (0, 0, 1)
    ]
    a, b, c = (_parameters(p) for p in runs)
    assert all(np.array_equal(x.numpy(), y.numpy()) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x.numpy(), y.numpy()) for x, y in zip(a, c, strict=True))


@pytest.mark.parametrize(("algo", "mode"), [("PPO", "shared"), ("DQN", "central")])
def test_save_load_round_trip(tmp_path, algo, mode):
    kwargs = {"n_steps": 64} if algo == "PPO" else {"learning_starts": 200}
    policy = train_sb3(
        grid2, algo, mode, total_timesteps=1_000, policy_kwargs=SMALL, algo_kwargs=kwargs
    )
    path = tmp_path / "policy.zip"
    policy.save(path)
    loaded = SB3Policy.load(path, grid2)
    assert (loaded.algo, loaded.mode) == (algo, mode)
    model = grid2().unwrapped.model
    for state in range(model.num_states):
        poses = np.asarray(model.decode(state), dtype=np.int64)
        obs = {"robot_0": poses, "robot_1": poses}
        assert loaded.predict(obs) == policy.predict(obs)
    with pytest.raises(ValueError, match="agents|dims"):
        SB3Policy.load(path, lambda: grid_v0.parallel_env(size=3))


def goal_rate(policy, env_fn, episodes=100):
    env = env_fn()
    reached = 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=10_000 + episode)
        while env.agents:
            obs, _, terms, _, _ = env.step(policy.predict(obs))
        reached += any(terms.values())
    return reached / episodes


# Budgets measured with benchmarks/sb3_baselines.py (fixed defaults of cql_agents.sb3, 100 greedy
# episodes, seeds 0-4): the smallest budget of the sweep 2k/4k/8k/10k/20k/50k env steps at which
# every seed reached the joint goal in >= 80% of the episodes. PPO-shared: 10k (all seeds 100%);
# DQN-central: 20k (at 10k the mean over seeds was 95%, not every seed).
PPO_SHARED_BUDGET = 10_000
DQN_CENTRAL_BUDGET = 20_000


def test_ppo_shared_reaches_joint_goal_on_grid_2x2():
    policy = train_sb3(grid2, "PPO", "shared", total_timesteps=PPO_SHARED_BUDGET, seed=0)
    assert goal_rate(policy, grid2) >= 0.8


def test_dqn_central_reaches_joint_goal_on_grid_2x2():
    policy = train_sb3(grid2, "DQN", "central", total_timesteps=DQN_CENTRAL_BUDGET, seed=0)
    assert goal_rate(policy, grid2) >= 0.8


def test_on_every_sees_the_policy_at_each_multiple_and_changes_nothing():
    kwargs = {"n_steps": 64}
    seen = []

    def record(steps, policy):
        obs, _ = grid2().reset(seed=0)
        seen.append((steps, policy.predict(obs)))

    with_calls = train_sb3(
        grid2, "PPO", "shared", total_timesteps=1_200, seed=0, policy_kwargs=SMALL,
        algo_kwargs=kwargs, every=400, on_every=record,
    )  # fmt: skip
    assert [steps for steps, _ in seen] == [400, 800, 1200]
    assert all(set(actions) == {"robot_0", "robot_1"} for _, actions in seen)
    plain = train_sb3(
        grid2, "PPO", "shared", total_timesteps=1_200, seed=0, policy_kwargs=SMALL,
        algo_kwargs=kwargs,
    )  # fmt: skip
    for x, y in zip(_parameters(with_calls), _parameters(plain), strict=True):
        assert np.array_equal(x.numpy(), y.numpy())
    with pytest.raises(ValueError, match="every and on_every go together"):
        train_sb3(grid2, "PPO", "shared", total_timesteps=100, every=50)
    with pytest.raises(ValueError, match="every must be a positive integer"):
        train_sb3(grid2, "PPO", "shared", total_timesteps=100, every=0, on_every=record)


def test_trains_on_a_world_whose_exact_model_is_over_its_budget():
    """The discount comes from the world itself (its `gamma`), not from building its joint
    model: with 4 robots that model is refused (~400 GiB), and SB3 trained nowhere."""
    from topo_nav_env import warehouse_v0

    def fleet():
        return warehouse_v0.parallel_env(num_robots=4, gamma=0.9)

    assert fleet().unwrapped.model_within_budget() is None
    policy = train_sb3(
        fleet, algo="PPO", mode="shared", total_timesteps=64, seed=0, policy_kwargs=SMALL,
        algo_kwargs={"n_steps": 32, "batch_size": 32},
    )  # fmt: skip
    assert policy.model.gamma == 0.9
    obs, _ = fleet().reset(seed=0)
    assert set(policy.predict(obs)) == {f"robot_{k}" for k in range(4)}
