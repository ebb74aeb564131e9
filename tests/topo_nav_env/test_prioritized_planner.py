"""The prioritised planner: goals reached without collision in every deterministic world, near-1
success on the stochastic 4-robot warehouse, reservations kept, observation checks,
determinism, and use on an env it was not built from."""

from __future__ import annotations

import math

import numpy as np
import pytest

from topo_nav_env import grid_v0, maze_v0, solve, topo_v0, warehouse_v0
from topo_nav_env.planners import PrioritizedPlanner, evaluate_monte_carlo

DETERMINISTIC_MAZE = {"turn_prob": 1.0, "turn_stay_prob": 0.0, "turn_back_prob": 0.0}
DETERMINISTIC = {
    "grid-2x2": lambda: grid_v0.parallel_env(size=2, success_prob=1.0),
    "grid-3x3": lambda: grid_v0.parallel_env(size=3, success_prob=1.0),
    "grid-3x3-3robots": lambda: grid_v0.parallel_env(size=3, num_robots=3, success_prob=1.0),
    "maze": lambda: maze_v0.parallel_env(forward_prob=1.0, **DETERMINISTIC_MAZE),
    "ring-4robots": lambda: topo_v0.parallel_env(num_robots=4, success_prob=1.0),
    **{
        f"warehouse-{n}robots": (
            lambda n=n: warehouse_v0.parallel_env(num_robots=n, success_prob=1)
        )
        for n in range(2, 9)
    },
}


def outcome_nodes(env, pose: int, action: int) -> set[int]:
    """The nodes `action` can take a robot at `pose` to (positive probability)."""
    motion = env.unwrapped.world.motion
    targets = motion.next_pose[pose, action][motion.prob[pose, action] > 0]
    return {int(motion.pose_node[t]) for t in targets}


@pytest.mark.parametrize("make", DETERMINISTIC.values(), ids=DETERMINISTIC.keys())
def test_reaches_every_goal_without_collision_on_deterministic_worlds(make):
    env = make()
    result = evaluate_monte_carlo(env, PrioritizedPlanner(env), episodes=1, seed=0)
    assert result.success_rate == 1.0
    assert result.collision_rate == 0.0
    assert result.mean_length < env.unwrapped.max_cycles


def test_near_every_episode_succeeds_on_the_stochastic_four_robot_warehouse():
    env = warehouse_v0.parallel_env(num_robots=4)
    n = 200
    result = evaluate_monte_carlo(env, PrioritizedPlanner(env), episodes=n, seed=0)
    # at a true success rate of 0.97 the rate of n episodes is below this w.p. ~0.1%
    assert result.success_rate >= 0.97 - 3 * math.sqrt(0.97 * 0.03 / n)
    assert result.collision_rate <= 0.03 + 3 * math.sqrt(0.03 * 0.97 / n)


@pytest.mark.parametrize(
    ("make", "share"), [(lambda: grid_v0.parallel_env(size=3), 0.95), (maze_v0.parallel_env, 0.75)]
)
def test_exact_value_is_close_to_optimal_on_the_small_worlds(make, share):
    env = make()
    model, planner, dynamics = env.unwrapped.model, PrioritizedPlanner(env), env.unwrapped.dynamics

    def choose(state: int) -> int:
        actions = planner.joint_actions(dynamics.decode(state))
        return int(np.ravel_multi_index(actions, model.action_counts))

    policy, states = solve.tabulate_policy(model, choose)
    value = solve.evaluate_policy(model, policy, states=states)[model.start_state]
    v_star = solve.optimal_q(model)[model.start_state].max()
    assert share * v_star <= value <= v_star + 1e-9


def visited_poses(env, episodes: int) -> list[tuple[int, ...]]:
    planner, seen = PrioritizedPlanner(env), []
    for episode in range(episodes):
        obs, _ = env.reset(seed=episode)
        while env.agents:
            seen.append(tuple(obs["robot_0"].tolist()))
            obs, *_ = env.step(planner.predict(obs))
    return seen


@pytest.mark.parametrize("num_robots", [4, 8])
def test_plans_never_use_a_node_another_robot_reserved(num_robots):
    env = warehouse_v0.parallel_env(num_robots=num_robots)
    planner, nodes = PrioritizedPlanner(env), env.unwrapped.dynamics.pose_node
    for poses in visited_poses(env, 20):
        plans = planner.plan(poses)
        for t in range(planner.window + 1):
            at = [nodes[path[t][0]] for path in plans if t < len(path)]
            assert len(set(at)) == len(at), (poses, t)
        # the first step: no outcome of one robot's action (a slip too) meets another's
        first = [
            outcome_nodes(env, pose, path[1][1]) for pose, path in zip(poses, plans, strict=True)
        ]
        for i, mine in enumerate(first):
            assert not mine & set().union(*(first[:i] + first[i + 1 :])), poses


def test_a_robot_at_its_goal_steps_aside_for_a_higher_priority_robot():
    corridor = "#######\n#.....#\n###.###\n#######"  # one niche, below the middle cell
    env = topo_v0.parallel_env(
        world_map=corridor, starts=[(1, 1), (1, 3)], goals=[(1, 5), (1, 3)], success_prob=1.0
    )
    planner = PrioritizedPlanner(env)
    obs, _ = env.reset(seed=0)
    assert planner.predict(obs)["robot_1"] == 1  # S: into the niche, off its goal
    result = evaluate_monte_carlo(env, planner, episodes=1, seed=0)
    assert (result.success_rate, result.mean_length) == (1.0, 4)  # robot_0 never waits


def test_observations_outside_the_space_are_refused_naming_the_agent():
    env = warehouse_v0.parallel_env(num_robots=3)
    planner = PrioritizedPlanner(env)
    obs, _ = env.reset(seed=0)
    bad = {
        "a pose out of range": np.array([0, 1, 38]),
        "too few poses": np.array([0, 1]),
        "float poses": np.array([0.0, 1.0, 2.0]),
        "a nested list": [[0, 1, 2]],
    }
    for value in bad.values():
        with pytest.raises(ValueError, match="observation of robot_2"):
            planner.predict({**obs, "robot_2": value})
    with pytest.raises(ValueError, match="unknown agent 'robot_9'"):
        planner.predict({**obs, "robot_9": obs["robot_0"]})
    with pytest.raises(ValueError, match="non-empty dict"):
        planner.predict({})


def test_constructor_arguments_are_checked_naming_them():
    env = warehouse_v0.parallel_env()
    with pytest.raises(ValueError, match="window must be an integer >= 1"):
        PrioritizedPlanner(env, window=0)
    with pytest.raises(ValueError, match="priority must list each of"):
        PrioritizedPlanner(env, priority=["robot_0", "robot_0"])
    with pytest.raises(TypeError, match="topo_nav world"):
        PrioritizedPlanner(object())


def test_deterministic_for_a_seed():
    make = lambda: warehouse_v0.parallel_env(num_robots=4)  # noqa: E731
    runs = [evaluate_monte_carlo(make(), PrioritizedPlanner(make()), 30, seed=5) for _ in "ab"]
    assert runs[0] == runs[1]


@pytest.mark.parametrize("obs_type", ["pose", "one_hot", "coords"])
def test_works_on_an_env_it_was_not_built_from(obs_type):
    built_on = warehouse_v0.parallel_env(num_robots=4)
    other = warehouse_v0.parallel_env(num_robots=4, obs_type=obs_type)
    own = warehouse_v0.parallel_env(num_robots=4, obs_type=obs_type)
    moved = evaluate_monte_carlo(other, PrioritizedPlanner(built_on), episodes=10, seed=3)
    assert moved == evaluate_monte_carlo(own, PrioritizedPlanner(own), episodes=10, seed=3)
    assert moved.success_rate == 1.0


def test_priority_orders_the_robots():
    env = warehouse_v0.parallel_env(success_prob=1.0)
    first = PrioritizedPlanner(env).plan(env.unwrapped.dynamics.decode(env.unwrapped.joint_state))
    last = PrioritizedPlanner(env, priority=["robot_1", "robot_0"]).plan(
        env.unwrapped.dynamics.decode(env.unwrapped.joint_state)
    )
    straight = [path[1][1] for path in (first[0], last[1])]  # the robot planned first goes on
    assert straight == [2, 3]  # E for robot_0, W for robot_1
