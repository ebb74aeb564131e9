"""Learners key on what their robots observe: the belief wrapper (Fig. 7's setting) and a
policy used on an env instance it was not trained on."""

from __future__ import annotations

import numpy as np
import pytest

from cql_agents import ALGORITHMS, CQL, evaluate
from topo_nav_env import grid_v0
from topo_nav_env.solve import optimal_q
from topo_nav_env.wrappers import BeliefStateWrapper


def belief_grid(noise: float, size: int = 3) -> BeliefStateWrapper:
    return BeliefStateWrapper(grid_v0.parallel_env(size=size), sensor_noise=noise, output="mls")


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_noiseless_belief_wrapper_learns_what_the_bare_grid_learns(name):
    """With sensor_noise=0 the most likely state is the true one: the same seed gives the same
    tables as the bare world, so the wrapper adds no information and hides none."""
    bare = ALGORITHMS[name](grid_v0.parallel_env(size=3), seed=3).learn(3_000)
    wrapped = ALGORITHMS[name](belief_grid(0.0), seed=3).learn(3_000)
    assert wrapped.adapter.keyed_by in ("observation", "joint_observation")
    assert bare.adapter.keyed_by == "model"
    for a, b in zip(bare.learners, wrapped.learners, strict=True):
        for table, values in a.tables().items():
            np.testing.assert_array_equal(values, b.tables()[table], err_msg=table)
    assert [r["optimal_action_rate"] for r in bare.logger.records] == [
        r["optimal_action_rate"] for r in wrapped.logger.records
    ]


def test_noiseless_belief_wrapper_policy_succeeds_like_the_bare_one():
    bare = CQL(grid_v0.parallel_env(size=3), seed=0).learn(30_000)
    wrapped = CQL(belief_grid(0.0), seed=0).learn(30_000)
    on_bare = evaluate(bare, grid_v0.parallel_env(size=3), episodes=100, seed=7)
    on_belief = evaluate(wrapped, belief_grid(0.0), episodes=100, seed=7)
    assert on_belief.success_rate == on_bare.success_rate >= 0.9


def test_predict_uses_the_observations_it_is_given_not_the_training_env(tmp_path):
    """The defect behind Fig. 7: predict read the training env's state. Two copies of one model,
    bound to env instances in different states, must act alike on the same observations."""
    CQL(belief_grid(0.1), seed=0).learn(20_000).save(tmp_path / "m.npz")
    first = CQL.load(tmp_path / "m.npz", env=belief_grid(0.1))
    second = CQL.load(tmp_path / "m.npz", env=belief_grid(0.1))
    first.env.reset(seed=1)
    second.env.reset(seed=2)
    rng = np.random.default_rng(0)
    other = belief_grid(0.1)
    observations, _ = other.reset(seed=11)
    for _ in range(200):
        actions = first.predict(observations)
        assert second.predict(observations) == actions
        mls = other.most_likely_state
        assert first.adapter.keys(observations) == [mls, mls]
        second.env.step({a: int(rng.integers(4)) for a in second.env.agents})
        if not second.env.agents:
            second.env.reset()
        observations, *_ = other.step(actions)
        if not other.agents:
            observations, _ = other.reset()


def test_a_policy_trained_on_one_instance_works_on_another():
    """Before keys came from observations this was 0% success (the training env's state)."""
    model = CQL(belief_grid(0.1), seed=0).learn(60_000)
    result = evaluate(model, belief_grid(0.1), episodes=200, seed=123)
    world = grid_v0.parallel_env(size=3).model
    v_star = optimal_q(world).max(axis=1)[world.start_state]
    assert result.success_rate >= 0.6 and result.mean_discounted_return >= 0.7 * v_star, result
