"""Planning on the exact model: Q*, its greedy policy, exact policy evaluation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from topo_nav_env import grid_v0, maze_v0, solve, topo_v0
from topo_nav_env.model import TabularModel


@pytest.fixture(scope="module", params=[2, 3], ids=["grid2", "grid3"])
def solved_grid(request):
    env = grid_v0.parallel_env(size=request.param)
    q = solve.value_iteration(env.unwrapped.model)
    return env, q


def bellman_residual(model: TabularModel, q: np.ndarray) -> float:
    v = q.max(axis=1)
    v[model.terminal] = 0.0
    target = model.rewards + model.gamma * model.expected_next(v)
    target[model.terminal] = 0.0
    return float(np.abs(target - q).max())


def test_q_star_satisfies_the_bellman_equation(solved_grid):
    env, q = solved_grid
    model = env.unwrapped.model
    assert q.shape == (model.num_states, model.num_joint_actions)
    assert bellman_residual(model, q) < 1e-8
    assert (q[model.terminal] == 0).all()
    # values are bounded by the best possible discounted return
    assert q.max() <= 20.0 and q.min() >= -10.0 / (1 - model.gamma)


def test_greedy_policy_reaches_the_goal_without_collision(solved_grid):
    env, q = solved_grid
    model = env.unwrapped.model
    policy = solve.greedy_policy(q)
    for seed in range(300):
        env.reset(seed=seed)
        collisions = 0
        while env.agents:
            joint = int(policy[env.unwrapped.joint_state])
            actions = dict(zip(env.agents, model.decode_actions(joint), strict=True))
            _, _, terms, truncs, infos = env.step(actions)
            collisions += infos["robot_0"]["collision"]
        assert terms["robot_0"] and not truncs["robot_0"], f"seed {seed} did not reach the goal"
        assert collisions == 0, f"seed {seed}: {collisions} collisions"


def test_q_star_value_matches_monte_carlo(solved_grid):
    env, q = solved_grid
    model = env.unwrapped.model
    policy = solve.greedy_policy(q)
    returns = []
    for seed in range(3000):
        env.reset(seed=seed)
        total, t = 0.0, 0
        while env.agents:
            joint = int(policy[env.unwrapped.joint_state])
            _, rewards, _, _, _ = env.step(
                dict(zip(env.agents, model.decode_actions(joint), strict=True))
            )
            total += model.gamma**t * rewards["robot_0"]
            t += 1
        returns.append(total)
    returns = np.asarray(returns)
    v_star = q[model.start_state].max()
    # the sample mean of n returns lies within 5 standard errors (sd / sqrt(n)) of V*
    stderr = returns.std(ddof=1) / math.sqrt(len(returns))
    assert abs(returns.mean() - v_star) < 5 * stderr + 1e-9, (returns.mean(), v_star, stderr)


def test_evaluate_greedy_policy_equals_v_star(solved_grid):
    env, q = solved_grid
    model = env.unwrapped.model
    v = solve.evaluate_policy(model, solve.greedy_policy(q))
    np.testing.assert_allclose(v, q.max(axis=1), atol=1e-6)
    # the same policy given as probabilities
    probs = np.eye(model.num_joint_actions)[solve.greedy_policy(q)]
    np.testing.assert_allclose(solve.evaluate_policy(model, probs), v, atol=1e-9)


def test_uniform_policy_is_worse_than_optimal(solved_grid):
    env, q = solved_grid
    model = env.unwrapped.model
    uniform = np.full((model.num_states, model.num_joint_actions), 1 / model.num_joint_actions)
    v = solve.evaluate_policy(model, uniform)
    assert (v <= q.max(axis=1) + 1e-9).all()
    assert v[model.start_state] < q[model.start_state].max() - 1.0
    # the random policy's value satisfies its own Bellman equation
    target = (uniform * (model.rewards + model.gamma * model.expected_next(v))).sum(axis=1)
    target[model.terminal] = 0.0
    np.testing.assert_allclose(v, target, atol=1e-7)


def test_two_by_two_start_is_a_coordination_problem():
    env = grid_v0.parallel_env(size=2)
    model = env.unwrapped.model
    q = solve.value_iteration(model)
    best = solve.optimal_joint_actions(q, model.start_state)
    assert len(best) >= 2
    pairs = {model.decode_actions(int(a)) for a in best}
    # the robots must agree: mixing two optimal joint actions is not optimal
    own_0 = {p[0] for p in pairs}
    own_1 = {p[1] for p in pairs}
    mixed = {(a0, a1) for a0 in own_0 for a1 in own_1} - pairs
    assert mixed, "every combination of individually optimal actions is optimal"
    for a0, a1 in mixed:
        assert (
            q[model.start_state, model.encode_actions([a0, a1])] < q[model.start_state].max() - 0.1
        )
    assert len(solve.optimal_joint_actions(q, model.start_state, tol=100.0)) == 16


def test_maze_value_iteration(capsys):
    import time

    env = maze_v0.parallel_env()
    model = env.unwrapped.model
    start = time.perf_counter()
    q = solve.value_iteration(model)
    print(f"maze value iteration: {time.perf_counter() - start:.2f} s")
    assert q.shape == (29_584, 9)
    assert bellman_residual(model, q) < 1e-6
    v_start = q[model.start_state].max()
    assert 0 < v_start < 20


def test_three_robot_ring_value_iteration():
    env = topo_v0.parallel_env(
        world_map={k: [(k + 1) % 6] for k in range(6)}, starts=[0, 2, 4], goals=[3, 5, 1]
    )
    model = env.unwrapped.model
    q = solve.value_iteration(model)
    assert bellman_residual(model, q) < 1e-8
    v = solve.evaluate_policy(model, solve.greedy_policy(q))
    np.testing.assert_allclose(v, q.max(axis=1), atol=1e-6)


def test_undiscounted_value_iteration_with_a_proper_policy():
    env = grid_v0.parallel_env(size=2, gamma=1.0)
    model = env.unwrapped.model
    q = solve.value_iteration(model, tol=1e-10)
    # with gamma = 1 and no collisions on the optimal path, V*(start) = 20
    assert q[model.start_state].max() == pytest.approx(20.0, abs=1e-6)


def test_evaluate_policy_rejects_bad_policies():
    model = grid_v0.parallel_env(size=2).unwrapped.model
    with pytest.raises(ValueError, match="policy must have shape"):
        solve.evaluate_policy(model, np.zeros(5, dtype=int))
    with pytest.raises(ValueError, match="joint action -1 of state 0 is outside 0..15"):
        solve.evaluate_policy(model, np.full(16, -1))
    with pytest.raises(ValueError, match="joint action 16 of state 0"):
        solve.evaluate_policy(model, np.full(16, 16))
    with pytest.raises(TypeError, match="integer joint actions"):
        solve.evaluate_policy(model, np.full(16, 1.5))
    with pytest.raises(ValueError, match="probabilities summing to 1"):
        solve.evaluate_policy(model, np.full((16, 16), 0.5))
    with pytest.raises(RuntimeError, match="did not converge"):
        solve.value_iteration(model, max_iter=2)


def test_optimal_q_is_value_iteration_computed_once_per_model():
    model = grid_v0.parallel_env(size=2).unwrapped.model
    q = solve.optimal_q(model)
    np.testing.assert_array_equal(q, solve.value_iteration(model))
    assert solve.optimal_q(model) is q
    with pytest.raises(ValueError, match="read-only"):
        q[0, 0] = 1.0


@pytest.fixture(scope="module")
def solved_maze():
    env = maze_v0.parallel_env()
    return env, solve.optimal_q(env.unwrapped.model)


def test_tabulate_policy_visits_only_reachable_states(solved_maze):
    env, q = solved_maze
    model = env.unwrapped.model
    greedy = solve.greedy_policy(q)
    asked = []
    policy, states = solve.tabulate_policy(model, lambda s: asked.append(s) or int(greedy[s]))
    # each reached non-terminal state is asked once; the set is small and closed
    assert sorted(asked) == sorted(s for s in states.tolist() if not model.terminal[s])
    assert model.start_state in states and len(states) < model.num_states // 10
    successors = model.next_states[states, policy[states]][
        model.next_probs[states, policy[states]] > 0
    ]
    assert set(successors.tolist()) <= set(states.tolist())
    assert solve.tabulate_policy(model, lambda s: int(greedy[s]), max_states=100) is None
    with pytest.raises(ValueError, match=r"returned 9, not a joint action in 0\.\.8"):
        solve.tabulate_policy(model, lambda s: 9)


def test_evaluate_policy_on_a_closed_set_equals_the_full_evaluation(solved_maze):
    env, q = solved_maze
    model = env.unwrapped.model
    policy, states = solve.tabulate_policy(model, lambda s: int(q[s].argmin()))  # a bad policy
    restricted = solve.evaluate_policy(model, policy, states=states)
    full = solve.evaluate_policy(model, policy)
    np.testing.assert_allclose(restricted[states], full[states], atol=1e-8)
    assert np.isnan(np.delete(restricted, states)).all()
    start = model.start_state
    greedy = solve.greedy_policy(q)
    policy, states = solve.tabulate_policy(model, lambda s: int(greedy[s]))
    value = solve.evaluate_policy(model, policy, states=states)[start]
    assert value == pytest.approx(q[start].max(), abs=1e-7)


def test_evaluate_policy_rejects_a_set_the_policy_leaves(solved_maze):
    env, q = solved_maze
    model = env.unwrapped.model
    policy = solve.greedy_policy(q)
    with pytest.raises(ValueError, match="not closed under the policy: state"):
        solve.evaluate_policy(model, policy, states=np.array([model.start_state]))
    with pytest.raises(ValueError, match="integer joint actions"):
        solve.success_probability(model, policy.astype(float), 200)


def test_success_probability_matches_monte_carlo_on_the_maze(solved_maze):
    env, q = solved_maze
    model = env.unwrapped.model
    policy = solve.greedy_policy(q)
    exact = solve.success_probability(model, policy, horizon=200)[model.start_state]
    # the optimal policy takes a collision risk in the corridor
    assert 0.8 < exact < 0.95
    n, successes = 2000, 0
    for seed in range(n):
        env.reset(seed=seed)
        collided = False
        while env.agents:
            joint = int(policy[env.unwrapped.joint_state])
            _, _, terms, _, infos = env.step(
                dict(zip(env.agents, model.decode_actions(joint), strict=True))
            )
            collided |= infos["robot_0"]["collision"]
        successes += terms["robot_0"] and not collided
    stderr = math.sqrt(exact * (1 - exact) / n)
    assert abs(successes / n - exact) < 5 * stderr, (successes / n, exact)


def test_success_probability_counts_the_horizon(solved_grid):
    env, q = solved_grid
    model = env.unwrapped.model
    policy = solve.greedy_policy(q)
    start = model.start_state
    assert solve.success_probability(model, policy, horizon=200)[start] == pytest.approx(1.0)
    assert solve.success_probability(model, policy, horizon=1)[start] == 0.0
