"""`VectorTeamEnv`: batch stepping from the model's arrays, autoreset, truncation, validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from topo_nav_env import grid_v0, maze_v0, solve
from topo_nav_env.vector import VectorTeamEnv


def within(count: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    """`count` successes in `n` draws is within `sigmas` binomial standard errors of `n * p`."""
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1e-9


@pytest.fixture(scope="module")
def grid_model():
    return grid_v0.parallel_env(size=3).unwrapped.model


@pytest.fixture(scope="module")
def maze_model():
    return maze_v0.parallel_env().unwrapped.model


def test_reset_and_step_shapes(grid_model):
    venv = VectorTeamEnv(grid_model, 64, seed=0)
    states = venv.reset(seed=1)
    assert states.shape == (64,) and states.dtype == np.int64
    assert (states == grid_model.start_state).all()
    actions = np.random.default_rng(0).integers(0, 16, size=64)
    states, rewards, terminated, truncated, info = venv.step(actions)
    assert states.shape == rewards.shape == terminated.shape == truncated.shape == (64,)
    assert terminated.dtype == truncated.dtype == bool
    assert rewards.dtype == np.float64
    assert info["final_states"].shape == (64,) and info["collisions"].shape == (64,)
    assert ((states >= 0) & (states < grid_model.num_states)).all()


def test_copies_start_from_the_initial_state_before_reset(grid_model):
    venv = VectorTeamEnv(grid_model, 8, seed=0)
    assert (venv.states == grid_model.start_state).all()


def test_per_robot_actions_equal_joint_actions(grid_model):
    per_robot = np.random.default_rng(0).integers(0, 4, size=(32, 2))
    joint = grid_model.encode_actions(per_robot)
    a, b = VectorTeamEnv(grid_model, 32, seed=5), VectorTeamEnv(grid_model, 32, seed=5)
    for _ in range(20):
        out_a, out_b = a.step(per_robot), b.step(joint)
        for x, y in zip(out_a[:4], out_b[:4], strict=True):
            np.testing.assert_array_equal(x, y)


def test_seeding_is_deterministic(maze_model):
    actions = np.random.default_rng(1).integers(0, 9, size=(50, 128))

    def run(seed):
        venv = VectorTeamEnv(maze_model, 128, max_cycles=20)
        out = [venv.reset(seed=seed)]
        for a in actions:
            out.append(venv.step(a)[0])
        return np.stack(out)

    np.testing.assert_array_equal(run(0), run(0))
    assert not np.array_equal(run(0), run(1))


def test_truncation_at_max_cycles_and_autoreset(grid_model):
    venv = VectorTeamEnv(grid_model, 16, max_cycles=5, seed=0)
    venv.reset()
    stay = np.full(16, grid_model.encode_actions([3, 2]))  # W and E into the walls: nothing moves
    for step in range(1, 11):
        states, rewards, terminated, truncated, info = venv.step(stay)
        assert not terminated.any()
        assert truncated.all() == (step % 5 == 0)
        assert (info["final_states"] == grid_model.start_state).all()
        assert (states == grid_model.start_state).all()
        assert (rewards == 0).all()
    assert (venv.cycles == 0).all()


def test_termination_autoresets_and_reports_the_final_state(grid_model):
    venv = VectorTeamEnv(grid_model, 2000, seed=0)
    venv.reset()
    one_step = grid_model.encode([5, 3])  # robot_0 below its goal (2), robot_1 below its goal (0)
    venv.states[:] = one_step
    states, rewards, terminated, truncated, info = venv.step(
        np.full(2000, grid_model.encode_actions([0, 0]))  # both N
    )
    goal = np.flatnonzero(grid_model.terminal)[0]
    # both moves succeed w.p. 0.81; 5 binomial standard errors
    assert within(int(terminated.sum()), 2000, 0.81)
    assert (rewards[terminated] == 20.0).all()
    assert (info["final_states"][terminated] == goal).all()
    assert (states[terminated] == grid_model.start_state).all()
    assert (states[~terminated] == info["final_states"][~terminated]).all()
    assert not truncated.any()
    assert (venv.cycles[terminated] == 0).all() and (venv.cycles[~terminated] == 1).all()


def test_compass_distribution(grid_model):
    # n copies, one step each; every joint outcome within 5 binomial standard errors
    n = 20_000
    venv = VectorTeamEnv(grid_model, n, seed=3)
    venv.states[:] = grid_model.encode([4, 8])
    action = grid_model.encode_actions([0, 3])  # robot_0 N, robot_1 W
    _, rewards, _, _, info = venv.step(np.full(n, action))
    final = info["final_states"]
    expected = {(1, 7): 0.81, (1, 8): 0.09, (4, 7): 0.09, (4, 8): 0.01}
    assert set(np.unique(final)) <= {grid_model.encode(list(k)) for k in expected}
    for poses, p in expected.items():
        assert within(int((final == grid_model.encode(list(poses))).sum()), n, p)
    assert (rewards == 0).all()


def test_turn_distribution(maze_model):
    n = 20_000
    world = maze_v0.raw_env().world.map
    cell = world.resolve((3, 7))
    far = world.resolve((1, 1))
    venv = VectorTeamEnv(maze_model, n, seed=4)
    venv.states[:] = maze_model.encode([cell * 4 + 0, far * 4 + 1])  # N, E
    action = maze_model.encode_actions([0, 2])  # turn_left, forward
    venv.step(np.full(n, action))
    poses = maze_model.decode(venv.states)
    for heading, p in ((3, 0.9), (0, 0.05), (2, 0.05)):
        assert within(int((poses[:, 0] == cell * 4 + heading).sum()), n, p)
    assert within(int((poses[:, 1] == (far + 1) * 4 + 1).sum()), n, 0.9)
    assert within(int((poses[:, 1] == far * 4 + 1).sum()), n, 0.1)


def test_monte_carlo_value_of_the_greedy_policy(grid_model):
    q = solve.value_iteration(grid_model)
    policy = solve.greedy_policy(q)
    n = 4000
    venv = VectorTeamEnv(grid_model, n, max_cycles=200, seed=9)
    states = venv.reset()
    returns, alive, discount = np.zeros(n), np.ones(n, bool), 1.0
    for _ in range(60):
        states, rewards, terminated, truncated, _ = venv.step(policy[states])
        returns += alive * discount * rewards
        alive &= ~(terminated | truncated)
        discount *= grid_model.gamma
    assert not alive.any()
    stderr = returns.std(ddof=1) / math.sqrt(n)
    # sample mean within 5 standard errors of V*(start)
    assert abs(returns.mean() - q[grid_model.start_state].max()) < 5 * stderr


def test_bad_actions_raise(grid_model):
    venv = VectorTeamEnv(grid_model, 4, seed=0)
    with pytest.raises(ValueError, match=r"shape \(4,\) or \(4, 2\), got \(3,\)"):
        venv.step(np.zeros(3, dtype=int))
    with pytest.raises(ValueError, match=r"shape \(4,\) or \(4, 2\)"):
        venv.step(np.zeros((4, 2, 1), dtype=int))
    with pytest.raises(ValueError, match="one action per robot"):
        venv.step(np.zeros((4, 3), dtype=int))
    with pytest.raises(TypeError, match="actions must be integers, got dtype float64"):
        venv.step(np.zeros(4))
    with pytest.raises(TypeError, match="dtype bool"):
        venv.step(np.zeros(4, dtype=bool))
    with pytest.raises(TypeError, match="must be integers"):
        venv.step(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="joint action 16 of copy 2 is outside 0..15"):
        venv.step(np.array([0, 1, 16, 2]))
    with pytest.raises(ValueError, match="joint action -1 of copy 0"):
        venv.step(np.array([-1, 1, 1, 2]))
    with pytest.raises(ValueError, match="action 4 of robot 1 is outside 0..3"):
        venv.step(np.array([[0, 4]] * 4))
    # nothing was stepped by the rejected calls
    assert (venv.cycles == 0).all()


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "8"])
def test_bad_sizes_raise(grid_model, bad):
    with pytest.raises(ValueError, match="num_envs must be an integer >= 1"):
        VectorTeamEnv(grid_model, bad)
    with pytest.raises(ValueError, match="max_cycles must be an integer >= 1"):
        VectorTeamEnv(grid_model, 4, max_cycles=bad)


@pytest.mark.parametrize(
    "make",
    [
        lambda: grid_v0.parallel_env(size=3, max_cycles=30),
        lambda: maze_v0.parallel_env(max_cycles=50),
    ],
    ids=["grid", "maze"],
)
def test_one_copy_follows_the_parallel_env_for_one_seed(make):
    # both draw one uniform per reset and per step from the same seeded generator and pick the
    # outcome by the same rule, so one copy replays the ParallelEnv's trajectory exactly,
    # autoreset included (the core module's documented promise)
    env = make()
    model = env.unwrapped.model
    venv = VectorTeamEnv(model, 1, max_cycles=env.unwrapped.max_cycles)
    rng = np.random.default_rng(0)
    env.reset(seed=5)
    assert venv.reset(seed=5)[0] == env.unwrapped.joint_state
    episodes = 0
    for _ in range(3000):
        joint = int(rng.integers(model.num_joint_actions))
        actions = dict(zip(env.agents, model.decode_actions(joint), strict=True))
        _, rewards, terms, truncs, _ = env.step(actions)
        states, v_rewards, v_terms, v_truncs, info = venv.step(np.array([joint]))
        assert info["final_states"][0] == env.unwrapped.joint_state
        assert (v_rewards[0], v_terms[0], v_truncs[0]) == (
            rewards["robot_0"],
            terms["robot_0"],
            truncs["robot_0"],
        )
        if not env.agents:
            env.reset()
            episodes += 1
        assert states[0] == env.unwrapped.joint_state
    assert episodes > 10
