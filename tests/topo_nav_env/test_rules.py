"""The reward rule (`TeamRules`): validated, and the one rule the env's step, the exact model and
the factored planner all follow, including a step reward and a world's own rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from topo_nav_env import TeamRules, core, grid_v0, warehouse_v0
from topo_nav_env.factored import optimal_values
from topo_nav_env.solve import value_iteration


class CostlyGrid(grid_v0.raw_env):
    """A world with its own rule: trades collide, a step costs 0.5, the goal pays 5."""

    def _team_rules(self, **rewards) -> TeamRules:  # (ignores the reward arguments)
        return TeamRules(
            goal_reward=5.0, collision_reward=-2.0, swap_collision=True, step_reward=-0.5
        )


def test_code_rewards_add_goal_collision_and_step_in_order():
    rules = TeamRules(goal_reward=20.0, collision_reward=-10.0, step_reward=-0.1)
    assert rules.code_rewards == (-0.1, -10.0 + -0.1, 20.0 + -0.1, (20.0 + -10.0) + -0.1)
    assert TeamRules().code_rewards == (0.0, -10.0, 20.0, 10.0)  # the paper's rule


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("goal_reward", math.nan, "goal_reward must be a finite number"),
        ("collision_reward", "bad", "collision_reward must be a finite number"),
        ("step_reward", math.inf, "step_reward must be a finite number"),
        ("swap_collision", "yes", "swap_collision must be True or False"),
    ],
)
def test_bad_rules_name_the_field(field, value, message):
    with pytest.raises(ValueError, match=message):
        TeamRules(**{field: value})
    with pytest.raises(ValueError, match=message):
        grid_v0.parallel_env(**{field: value})


def test_the_env_exposes_its_rule():
    env = warehouse_v0.parallel_env(num_robots=3, step_reward=-1.0)
    assert env.unwrapped.rules == TeamRules(swap_collision=True, step_reward=-1.0)
    assert CostlyGrid().rules.step_reward == -0.5


def test_a_rule_hook_must_return_team_rules():
    class Broken(grid_v0.raw_env):
        def _team_rules(self, **rewards):
            return rewards

    with pytest.raises(TypeError, match="_team_rules must return a TeamRules, got dict"):
        Broken()


def _model_reward(model, state: int, joint: int, next_state: int) -> float:
    (outcome,) = np.flatnonzero(
        (model.next_states[state, joint] == next_state) & (model.next_probs[state, joint] > 0)
    )
    return float(model.next_rewards[state, joint, outcome])


@pytest.mark.parametrize("memo", [True, False])
@pytest.mark.parametrize(
    "make", [lambda: grid_v0.parallel_env(size=3, step_reward=-0.25), CostlyGrid]
)
def test_every_step_reward_is_the_models(make, memo, monkeypatch):
    if not memo:  # the per-robot rows, as games too large to keep joint rows use
        monkeypatch.setattr(core, "MEMO_ROWS", 0)
        monkeypatch.setattr(core, "_DYNAMICS", type(core._DYNAMICS)())
    env = make()
    world = env.unwrapped
    assert (world.dynamics.memo is not None) == memo
    model = world.model
    rng = np.random.default_rng(0)
    env.reset(seed=3)
    codes = set()
    for _ in range(3_000):
        state = world.joint_state
        actions = {agent: int(rng.integers(world.world.motion.num_actions)) for agent in env.agents}
        _, rewards, terminations, truncations, _ = env.step(actions)
        joint = model.encode_actions([actions[a] for a in world.possible_agents])
        reward = rewards[world.possible_agents[0]]
        assert reward == _model_reward(model, state, joint, world.joint_state)
        codes.add(world.rules.code_rewards.index(reward))
        if any(terminations.values()) or any(truncations.values()):
            env.reset()
    assert {0, 1, 2} <= codes  # plain steps, collisions and the goal, each with its reward


@pytest.mark.parametrize(
    "make",
    [lambda: grid_v0.parallel_env(size=3, step_reward=-0.25), CostlyGrid],
)
def test_factored_values_follow_the_rule(make):
    env = make()
    dense = value_iteration(env.unwrapped.model)
    np.testing.assert_allclose(optimal_values(env), dense.max(axis=1), rtol=0, atol=1e-9)
    plain = value_iteration(grid_v0.parallel_env(size=3).unwrapped.model)
    assert not np.allclose(dense, plain)  # the rule changed the values
