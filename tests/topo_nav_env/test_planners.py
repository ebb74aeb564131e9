"""Planners under sensor noise (Q*-MLS, QMDP) and their Monte-Carlo evaluation: equal to the
greedy Q* policy without noise, QMDP no worse than Q*-MLS with noise, common random numbers,
the SE, argument checks and determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pettingzoo.utils import BaseParallelWrapper

from topo_nav_env import grid_v0, maze_v0, solve
from topo_nav_env.planners import (
    QMDP,
    MonteCarloEvaluation,
    QStarMLS,
    evaluate_monte_carlo,
    paired_difference,
    standard_error,
)
from topo_nav_env.wrappers import BeliefStateWrapper

WORLDS = {"grid3": lambda: grid_v0.parallel_env(size=3), "maze": maze_v0.parallel_env}
PLANNERS = {"qstar_mls": QStarMLS, "qmdp": QMDP}


def wrapped(world: str, noise: float, output: str = "mls") -> BeliefStateWrapper:
    return BeliefStateWrapper(WORLDS[world](), sensor_noise=noise, output=output)


def v_star(env) -> float:
    model = env.unwrapped.model
    return float(solve.optimal_q(model)[model.start_state].max())


class FixedAction:
    """Every agent plays action 0 (a policy that is neither planner)."""

    def predict(self, observations):
        return dict.fromkeys(observations, 0)


class InfoRecorder(BaseParallelWrapper):
    """Passes through, recording per step whether each robot's reading differs from the truth."""

    def __init__(self, env) -> None:
        super().__init__(env)
        self.misreads: list[list[tuple[bool, ...]]] = []

    def reset(self, seed=None, options=None):
        obs, infos = self.env.reset(seed=seed, options=options)
        self.misreads.append([])
        return obs, infos

    def step(self, actions):
        out = self.env.step(actions)
        info = next(iter(out[4].values()))
        self.misreads[-1].append(
            tuple(s != t for s, t in zip(info["sensor"], info["true_state"], strict=True))
        )
        return out


# ---------------------------------------------------------------------- no noise: exactly Q*
@pytest.mark.parametrize("output", ["mls", "belief"])
@pytest.mark.parametrize("planner", list(PLANNERS))
@pytest.mark.parametrize("world", list(WORLDS))
def test_noise_free_planners_act_as_greedy_q_star_on_the_true_state(world, planner, output):
    env = wrapped(world, 0.0, output)
    model = env.unwrapped.model
    greedy = solve.greedy_policy(solve.optimal_q(model))
    policy = PLANNERS[planner](env)
    steps = 0
    for episode in range(20):
        observations, _ = env.reset(seed=episode)
        while env.agents:
            actions = policy.predict(observations)
            truth = env.unwrapped.joint_state
            assert model.encode_actions([actions[a] for a in env.possible_agents]) == greedy[truth]
            assert all(type(a) is int for a in actions.values())
            observations, *_ = env.step(actions)
            steps += 1
    assert steps > 80


@pytest.mark.parametrize("world", list(WORLDS))
def test_noise_free_means_are_v_star_within_three_standard_errors(world):
    env = wrapped(world, 0.0)
    results = {
        name: evaluate_monte_carlo(env, cls(env), 300, seed=0) for name, cls in PLANNERS.items()
    }
    # the same actions on the same episodes: identical returns
    assert results["qstar_mls"] == results["qmdp"]
    result = results["qmdp"]
    assert result.standard_error > 0
    assert abs(result.mean_return - v_star(env)) <= 3 * result.standard_error
    # and the exact value of the greedy policy is V*(start)
    model = env.unwrapped.model
    exact = solve.evaluate_policy(model, solve.greedy_policy(solve.optimal_q(model)))
    assert exact[model.start_state] == pytest.approx(v_star(env), abs=1e-6)


# ---------------------------------------------------------------------- with noise
def test_qmdp_is_no_worse_than_qstar_mls_on_the_same_episodes():
    env = wrapped("maze", 0.1)
    mls = evaluate_monte_carlo(env, QStarMLS(env), 300, seed=0)
    qmdp = evaluate_monte_carlo(env, QMDP(env), 300, seed=0)
    gain, gain_se = paired_difference(qmdp, mls)
    assert gain == pytest.approx(qmdp.mean_return - mls.mean_return)
    assert gain >= -3 * gain_se
    assert qmdp.mean_return >= mls.mean_return - 3 * math.hypot(
        qmdp.standard_error, mls.standard_error
    )
    # noise costs the MLS rule: V* is out of its reach
    assert mls.mean_return + 3 * mls.standard_error < v_star(env)


def test_qstar_mls_reads_the_wrappers_most_likely_state():
    env = wrapped("maze", 0.3)
    policy = QStarMLS(env)
    observations, _ = env.reset(seed=3)
    seen = set()
    while env.agents:
        assert policy.most_likely_state(observations) == env.most_likely_state
        seen.add(env.most_likely_state != env.unwrapped.joint_state)
        observations, *_ = env.step(policy.predict(observations))
    assert seen == {False, True}  # the MLS was wrong at some step


def test_qmdp_values_are_the_belief_average_of_q_star():
    env = wrapped("maze", 0.3, output="belief")
    policy = QMDP(env)
    q = solve.optimal_q(env.unwrapped.model)
    observations, _ = env.reset(seed=1)
    for _ in range(10):
        values = policy.action_values(observations)
        np.testing.assert_allclose(values, env.belief @ q, rtol=1e-12, atol=1e-12)
        observations, *_ = env.step(policy.predict(observations))


def test_episodes_share_initial_states_and_sensor_noise_across_policies():
    env = InfoRecorder(wrapped("maze", 0.2))
    evaluate_monte_carlo(env, FixedAction(), 5, seed=7)
    first = env.misreads
    env.misreads = []
    evaluate_monte_carlo(env, QStarMLS(env.env), 5, seed=7)
    for a, b in zip(first, env.misreads, strict=True):
        common = min(len(a), len(b))
        assert common > 5 and a[:common] == b[:common]


def test_planners_share_the_cached_q_star_or_take_one():
    env = wrapped("grid3", 0.1)
    q = solve.optimal_q(env.unwrapped.model)
    assert QStarMLS(env).q is q and QMDP(env).q is q
    flat = np.zeros_like(q)
    flat[:, 5] = 1.0
    observations, _ = env.reset(seed=0)
    expected = dict(zip(env.possible_agents, env.unwrapped.model.decode_actions(5), strict=True))
    assert QMDP(env, q=flat).predict(observations) == expected
    assert QStarMLS(env, q=np.zeros_like(q)).predict(observations) == dict.fromkeys(
        env.possible_agents, 0
    )  # ties: the lowest joint index


# ---------------------------------------------------------------------- the estimates
def test_standard_error_and_rates():
    env = wrapped("grid3", 0.1)
    result = evaluate_monte_carlo(env, QMDP(env), 50, seed=0)
    returns = np.array(result.returns)
    assert result.episodes == len(returns) == 50
    assert result.mean_return == pytest.approx(returns.mean())
    assert result.standard_error == pytest.approx(returns.std(ddof=1) / math.sqrt(50))
    assert result.gamma == env.unwrapped.model.gamma and result.seed == 0
    assert 0 <= result.collision_rate <= 1 and result.success_rate + result.collision_rate <= 1
    assert standard_error([1.0, 2.0, 3.0, 4.0]) == pytest.approx(math.sqrt(5 / 3) / 2)
    assert math.isnan(standard_error([1.0]))
    one = evaluate_monte_carlo(env, QMDP(env), 1, seed=0)
    assert one.episodes == 1 and math.isnan(one.standard_error)


def test_a_fixed_action_policy_collides_or_times_out():
    env = wrapped("grid3", 0.0)
    result = evaluate_monte_carlo(env, FixedAction(), 5, seed=0, gamma=1.0)
    assert result.success_rate == 0.0
    assert result.mean_length == env.unwrapped.max_cycles


def test_target_standard_error_stops_when_met_or_at_the_cap():
    env = wrapped("grid3", 0.1)
    policy = QMDP(env)
    target = 0.01 * v_star(env)
    met = evaluate_monte_carlo(env, policy, 20, seed=0, target_se=target, max_episodes=20_000)
    assert met.standard_error <= target < standard_error(met.returns[:-1])
    assert met.episodes > 20
    capped = evaluate_monte_carlo(env, policy, 20, seed=0, target_se=1e-9, max_episodes=30)
    assert capped.episodes == 30 and capped.standard_error > 1e-9
    plain = evaluate_monte_carlo(env, policy, 30, seed=0)
    assert capped == plain


def test_same_seed_same_result_other_seed_other_episodes():
    first_env = wrapped("maze", 0.1)
    first = evaluate_monte_carlo(first_env, QMDP(first_env), 20, seed=4)
    again_env = wrapped("maze", 0.1)
    evaluate_monte_carlo(again_env, QMDP(again_env), 3, seed=99)  # history must not matter
    again = evaluate_monte_carlo(again_env, QMDP(again_env), 20, seed=4)
    assert isinstance(first, MonteCarloEvaluation) and first == again
    other = evaluate_monte_carlo(first_env, QMDP(first_env), 20, seed=5)
    assert other.returns[:-1] == first.returns[1:]  # episode i is seeded seed + i
    assert other.returns != first.returns


# ---------------------------------------------------------------------- argument checks
@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"episodes": 0}, "episodes"),
        ({"episodes": 2.5}, "episodes"),
        ({"episodes": True}, "episodes"),
        ({"seed": -1}, "seed"),
        ({"seed": "0"}, "seed"),
        ({"gamma": 0.0}, "gamma"),
        ({"gamma": 1.5}, "gamma"),
        ({"gamma": "0.9"}, "gamma"),
        ({"target_se": 0.0}, "target_se"),
        ({"target_se": -1.0}, "target_se"),
        ({"target_se": 0.1, "max_episodes": 5}, "max_episodes"),
    ],
)
def test_bad_arguments_name_the_parameter(kwargs, name):
    env = wrapped("grid3", 0.1)
    args = {"episodes": 10, "seed": 0, **kwargs}
    with pytest.raises(ValueError, match=name):
        evaluate_monte_carlo(env, QMDP(env), **args)


def test_bad_envs_policies_and_planner_arguments():
    env = wrapped("grid3", 0.1)
    with pytest.raises(TypeError, match="env"):
        evaluate_monte_carlo("grid", QMDP(env), 10, 0)
    with pytest.raises(TypeError, match="predict"):
        evaluate_monte_carlo(env, object(), 10, 0)
    with pytest.raises(ValueError, match="not env or inside it"):
        evaluate_monte_carlo(wrapped("grid3", 0.1), QMDP(env), 10, 0)
    with pytest.raises(TypeError, match="BeliefStateWrapper"):
        QStarMLS(grid_v0.parallel_env(size=3))
    with pytest.raises(ValueError, match="q must have shape"):
        QMDP(env, q=np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        QMDP(env, q=np.full((81, 16), np.nan))
    observations, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown agent"):
        QMDP(env).predict({"robot_9": observations["robot_0"]})
    with pytest.raises(ValueError, match="observations"):
        QMDP(env).predict({})
    a = evaluate_monte_carlo(env, QMDP(env), 5, 0)
    with pytest.raises(ValueError, match="same episodes"):
        paired_difference(a, evaluate_monte_carlo(env, QMDP(env), 5, 1))
    with pytest.raises(TypeError, match="MonteCarloEvaluation"):
        paired_difference(a, 1.0)
