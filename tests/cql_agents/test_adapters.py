"""Any PettingZoo env: AEC conversion, spaces, state keys (dense, hashed, state(), state_fn),
action masks, agents that leave early."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv
from pettingzoo.utils import AgentSelector

from cql_agents import ALGORITHMS, CQL, CentralQ, IndependentQ, JointActionQ, evaluate
from cql_agents.adapters import EnvAdapter, as_parallel
from topo_nav_env import grid_v0


class ChainEnv(ParallelEnv):
    """Two agents on a line 0..length-1; both moving right (action 1) advances, reward 1 at the
    end. Configurable spaces, masks, early leavers and ``state()`` to exercise the adapter."""

    metadata = {"name": "chain_v0", "is_parallelizable": True}

    def __init__(
        self,
        length=4,
        obs="discrete",
        mask=None,
        leave_early=False,
        action_space=None,
        actions=3,
        start=0,
    ):
        self.length, self.obs_kind, self.mask_kind = length, obs, mask
        self.leave_early = leave_early
        self.possible_agents = ["a", "b"]
        self.agents = []
        self._actions = actions
        self._start = start
        self._action_space = action_space
        self.position = 0
        self.played = []

    def observation_space(self, agent):
        if self.obs_kind == "discrete":
            base = spaces.Discrete(self.length)
        elif self.obs_kind == "box-int":
            base = spaces.Box(0, self.length - 1, shape=(1,), dtype=np.int64)
        else:  # a float Box: hashed
            base = spaces.Box(0.0, 1.0, shape=(1,), dtype=np.float32)
        if self.mask_kind == "obs":
            mask = spaces.Box(0, 1, shape=(self._actions,), dtype=np.int8)
            return spaces.Dict({"observation": base, "action_mask": mask})
        return base

    def action_space(self, agent):
        if self._action_space is not None and agent == "b":
            return self._action_space
        return spaces.Discrete(self._actions, start=self._start)

    def _obs(self, agent):
        if self.obs_kind == "discrete":
            value = self.position
        elif self.obs_kind == "box-int":
            value = np.array([self.position], dtype=np.int64)
        else:
            value = np.array([self.position / (self.length - 1)], dtype=np.float32)
        if self.mask_kind == "obs":
            return {"observation": value, "action_mask": self._mask()}
        return value

    def _mask(self):
        mask = np.ones(self._actions, dtype=np.int8)
        mask[-1] = 0  # the last action is never allowed
        return mask

    def _infos(self):
        if self.mask_kind == "info":
            return {a: {"action_mask": self._mask()} for a in self.agents}
        return {a: {} for a in self.agents}

    def reset(self, seed=None, options=None):
        self.agents = self.possible_agents[:]
        self.position = 0
        return {a: self._obs(a) for a in self.agents}, self._infos()

    def step(self, actions):
        self.played.append(dict(actions))
        if self.mask_kind is not None:
            for agent, action in actions.items():
                assert action - self._start != self._actions - 1, f"{agent} played a masked action"
        assert set(actions) == set(self.agents), (actions, self.agents)
        moves = [actions[a] - self._start for a in self.agents]
        if all(m == 1 for m in moves):
            self.position += 1
        done = self.position == self.length - 1
        reward = 1.0 if done else 0.0
        agents = self.agents
        obs = {a: self._obs(a) for a in agents}
        terminations = dict.fromkeys(agents, done)
        truncations = dict.fromkeys(agents, False)
        if self.leave_early and "b" in agents and self.position >= 1 and not done:
            terminations["b"] = True  # b is done once the pair has moved once
        infos = self._infos()
        self.agents = [a for a in agents if not terminations[a]]
        return obs, dict.fromkeys(agents, reward), terminations, truncations, infos


class TurnGame(AECEnv):
    """A hand-written AEC env: two players act in turn on one state, the pair's payoff is
    paid after both acted (1 when they match)."""

    metadata = {"name": "turn_game_v0", "is_parallelizable": True}

    def __init__(self, parallelizable=True):
        super().__init__()
        self.metadata = {**self.metadata, "is_parallelizable": parallelizable}
        self.possible_agents = ["p0", "p1"]
        self.render_mode = None

    def observation_space(self, agent):
        return spaces.Discrete(1)

    def action_space(self, agent):
        return spaces.Discrete(2)

    def observe(self, agent):
        return 0

    def reset(self, seed=None, options=None):
        self.agents = self.possible_agents[:]
        self.rewards = dict.fromkeys(self.agents, 0.0)
        self._cumulative_rewards = dict.fromkeys(self.agents, 0.0)
        self.terminations = dict.fromkeys(self.agents, False)
        self.truncations = dict.fromkeys(self.agents, False)
        self.infos = {a: {} for a in self.agents}
        self._selector = AgentSelector(self.agents)
        self.agent_selection = self._selector.reset()
        self._moves = {}

    def step(self, action):
        if self.terminations[self.agent_selection] or self.truncations[self.agent_selection]:
            self._was_dead_step(action)
            return
        agent = self.agent_selection
        self._cumulative_rewards[agent] = 0
        self._moves[agent] = action
        if self._selector.is_last():
            reward = 1.0 if self._moves["p0"] == self._moves["p1"] else 0.0
            self.rewards = dict.fromkeys(self.agents, reward)
            self.terminations = dict.fromkeys(self.agents, True)
        else:
            self._clear_rewards()
        self.agent_selection = self._selector.next()
        self._accumulate_rewards()


# ---------------------------------------------------------------------- env kinds
def test_parallel_env_is_used_as_is():
    env = grid_v0.parallel_env(size=2)
    assert as_parallel(env) is env


def test_topo_nav_aec_env_is_converted():
    """The AEC env learns exactly what its parallel twin learns."""
    model = CQL(grid_v0.env(size=2), seed=0).learn(10_000)
    assert isinstance(model.env, ParallelEnv) and model.adapter.keyed_by == "model"
    twin = CQL(grid_v0.parallel_env(size=2), seed=0).learn(10_000)
    assert model.learners[0].q == twin.learners[0].q
    assert evaluate(model, grid_v0.parallel_env(size=2), episodes=50).success_rate >= 0.9


def test_hand_written_parallelizable_aec_env_learns():
    model = CQL(TurnGame(), seed=0).learn(500)
    assert type(model.env).__name__ == "aec_to_parallel_wrapper"
    actions = model.predict({"p0": 0, "p1": 0})
    assert actions["p0"] == actions["p1"]  # every matching pair pays; BAP keeps one


def test_non_parallelizable_aec_env_gets_a_clear_error():
    with pytest.raises(ValueError, match="is_parallelizable"):
        CQL(TurnGame(parallelizable=False), seed=0)


def test_not_an_env_is_a_type_error():
    with pytest.raises(TypeError, match="expected a PettingZoo ParallelEnv or AECEnv"):
        CQL(gymnasium.make("CartPole-v1"))


@pytest.mark.parametrize(
    "space", [spaces.Box(-1.0, 1.0, shape=(2,)), spaces.MultiDiscrete([2, 2])], ids=repr
)
def test_non_discrete_action_space_names_the_agent(space):
    with pytest.raises(TypeError, match=r"action space of b must be Discrete"):
        CQL(ChainEnv(action_space=space), seed=0)


# ---------------------------------------------------------------------- state keys
def test_dense_observation_keys():
    for kind in ("discrete", "box-int"):
        adapter = EnvAdapter(ChainEnv(obs=kind))
        assert adapter.keyed_by == "observation" and adapter.per_agent
        assert [adapter.num_states(k) for k in range(2)] == [4, 4]
        observations, _ = adapter.env.reset()
        assert adapter.keys(observations) == [0, 0]
        adapter.env.position = 2
        observations = {a: adapter.env._obs(a) for a in "ab"}
        assert adapter.keys(observations) == [2, 2]
        assert adapter.keys({"a": observations["a"]}) == [2, None]


def test_joint_observation_keys_share_one_range_when_the_agents_see_the_same():
    adapter = EnvAdapter(ChainEnv(), state_key="joint_observation")
    assert not adapter.per_agent and adapter.num_states() == 4
    adapter.env.reset()
    assert adapter.keys({"a": 3, "b": 3}) == [3, 3]
    different = adapter.keys({"a": 1, "b": 2})[0]
    assert different >= 4 and adapter.keys({"a": 2, "b": 1})[0] not in (different, 0, 1, 2, 3)
    assert adapter.keys({"a": 1, "b": 2})[0] == different  # numbered once


def test_each_robot_keys_on_its_own_observation():
    """Agents that see different things get different keys: nothing of the other robot's
    observation reaches a learner."""

    class Private(ChainEnv):
        def _obs(self, agent):
            return self.position if agent == "a" else 0

    model = CQL(Private(), seed=0).learn(500)
    observations = {"a": 2, "b": 0}
    assert model.adapter.keys(observations) == [2, 0]
    assert model.adapter.keys({"a": 2, "b": 0}) == model.adapter.keys({"a": 2, "b": 0})
    assert sum(model.learners[1].n_s[1:]) == 0, "robot b only ever saw observation 0"


def test_topo_nav_keys_are_model_indices():
    env = grid_v0.parallel_env(size=3)
    for state_key in ("observation", "joint_observation", "state"):
        adapter = EnvAdapter(env, state_key=state_key)
        assert adapter.keyed_by == "model" and adapter.key_is_joint_pose
        observations, _ = env.reset(seed=0)
        rng = np.random.default_rng(0)
        for _ in range(30):
            assert adapter.keys(observations) == [env.joint_state] * 2
            observations, *_ = env.step({a: int(rng.integers(4)) for a in env.agents})
            if not env.agents:
                observations, _ = env.reset()
        assert adapter.num_states() == env.model.num_states


@pytest.mark.filterwarnings("ignore:the state keys are hashed")
def test_hashed_observations_grow_the_table():
    env = ChainEnv(length=6, obs="float")
    model = CQL(env, seed=0)
    assert model.adapter.num_states() is None and len(model.learners[0].q) == 0
    model.learn(200)
    seen = len(model.learners[0].q)
    assert 1 <= seen <= 6
    model.learn(3_000)
    for learner in model.learners:
        assert len(learner.q) == len(learner.n_s) == len(learner.history) == 6, "all reached"
    assert len(model.adapter.key_tables()) == 2, "one numbering per robot"


class WithState(ChainEnv):
    """`state()` says where the chain is; the observations say nothing (always 0)."""

    state_space = spaces.Discrete(4)

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.state_calls = 0

    def _obs(self, agent):
        return 0

    def state(self):
        self.state_calls += 1
        return self.position


def test_state_method_and_state_fn_keys():
    adapter = EnvAdapter(WithState(), state_key="state")
    assert adapter.keyed_by == "state" and adapter.num_states() == 4
    adapter.env.reset()
    adapter.env.position = 3
    assert adapter.keys({"a": 0, "b": 0}) == [3, 3]
    custom = EnvAdapter(ChainEnv(), state_fn=lambda env: ("pos", env.position))
    assert custom.keyed_by == "state_fn" and custom.num_states() is None
    custom.env.reset()
    assert custom.keys({}) == [0, 0]
    custom.env.position = 2
    assert custom.keys({}) == [1, 1]  # numbered in order of first sight
    with pytest.raises(ValueError, match="state_key='state' needs env.state"):
        EnvAdapter(ChainEnv(), state_key="state")
    with pytest.raises(ValueError, match="state_key must be one of"):
        EnvAdapter(ChainEnv(), state_key="states")


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_default_training_never_reads_state(name):
    """An env's state() is centralised information: by default nothing calls it."""
    env = WithState()
    model = ALGORITHMS[name](env, seed=0).learn(500)
    model.predict({"a": 0, "b": 0})
    assert env.state_calls == 0
    keyed = ALGORITHMS[name](WithState(), seed=0, state_key="state")
    keyed.learn(200)
    assert keyed.env.state_calls > 0
    with pytest.raises(ValueError, match="needs the state's value"):
        keyed.predict({"a": 0, "b": 0})
    assert set(keyed.predict({"a": 0, "b": 0}, state=2)) == {"a", "b"}
    with pytest.raises(ValueError, match="state= is only for"):
        model.predict({"a": 0, "b": 0}, state=2)


def test_joint_action_index_round_trip_with_offset_spaces():
    adapter = EnvAdapter(ChainEnv(actions=3, start=5))
    assert adapter.num_joint_actions == 9 and adapter.strides == (3, 1)
    for x in range(3):
        for y in range(3):
            joint = adapter.joint_index({"a": 5 + x, "b": 5 + y})
            assert joint == 3 * x + y and adapter.own_actions(joint) == (x, y)
    model = CQL(ChainEnv(actions=3, start=5), seed=0).learn(2_000)
    assert all(5 <= a < 8 for a in model.predict({"a": 0, "b": 0}).values())


# ---------------------------------------------------------------------- masks
@pytest.mark.parametrize("where", ["obs", "info"])
@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_action_masks_are_honoured(name, where):
    env = ChainEnv(mask=where)
    model = ALGORITHMS[name](env, seed=0).learn(2_000)  # the env asserts on a masked action
    assert len(env.played) == 2_000
    used = {a for step in env.played for a in step.values()}
    assert used == {0, 1}, "every allowed action is explored, the masked one never"
    observations, infos = env.reset()
    if where == "obs":
        for _ in range(50):
            assert all(a != 2 for a in model.predict(observations).values())


def test_a_mask_allowing_nothing_is_an_error():
    env = ChainEnv(mask="obs")
    model = CQL(env, seed=0)
    observations, _ = env.reset()
    observations["a"]["action_mask"][:] = 0
    with pytest.raises(ValueError, match="action mask of a allows no action"):
        model.act(observations)


# ---------------------------------------------------------------------- leaving early
@pytest.mark.parametrize("cls", [CQL, IndependentQ, JointActionQ, CentralQ])
def test_agents_that_leave_early(cls):
    env = ChainEnv(length=4, leave_early=True)
    model = cls(env, seed=0, state_key="joint_observation").learn(1_000)
    assert any(set(step) == {"a"} for step in env.played), "b left before the end"
    # joint keys without b are numbered after the dense range (a dense key cannot say "absent")
    dense = model.adapter.num_states()
    assert len(model.learners[0].q) > dense and sum(model.learners[0].n_s[dense:]) > 0
    own = cls(ChainEnv(length=4, leave_early=True), seed=0).learn(1_000)
    if cls is not CentralQ:  # each robot keys on its own observation: b's table stops with b
        assert len(own.learners[0].q) == len(own.learners[1].q) == 4


@pytest.mark.filterwarnings("ignore:the state keys are hashed")
@pytest.mark.parametrize(
    "kwargs",
    [{"obs": "float"}, {"leave_early": True, "state_key": "joint_observation"}],
    ids=["hashed", "absent-agents"],
)
def test_save_load_keeps_the_numbering_of_hashed_states(kwargs, tmp_path):
    """Hashed keys are numbered in order of first sight: a loaded model must keep that order,
    or its tables would be read for the wrong states."""
    state_key = kwargs.pop("state_key", None)
    model = CQL(ChainEnv(length=5, **kwargs), seed=0, state_key=state_key).learn(3_000)
    path = tmp_path / "model.npz"
    model.save(path)
    fresh = ChainEnv(length=5, **kwargs)
    loaded = CQL.load(path, env=fresh)
    assert loaded.adapter.key_tables() == model.adapter.key_tables() != {}
    # a state first seen late in training keeps its number, hence its Q row
    env = ChainEnv(length=5, **kwargs)
    env.reset()
    env.position = 3
    observations = {a: env._obs(a) for a in env.possible_agents}
    assert loaded.adapter.keys(observations) == model.adapter.keys(observations)
    assert loaded.predict(observations) == model.predict(observations)
