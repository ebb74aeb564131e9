"""The exact team model: Kronecker build vs brute force, indexing, factored expectation."""

from __future__ import annotations

import itertools
import time

import numpy as np
import pytest

from topo_nav_env import grid_v0, maze_v0, topo_v0
from topo_nav_env.maps import TopologicalMap
from topo_nav_env.model import TabularModel, build_team_model
from topo_nav_env.motion import compass, oriented


def dense(model: TabularModel) -> np.ndarray:
    """P[s, a, s'] from the padded sparse arrays."""
    out = np.zeros((model.num_states, model.num_joint_actions, model.num_states))
    s, a = np.indices(model.next_states.shape[:2])
    for o in range(model.num_outcomes):
        np.add.at(out, (s, a, model.next_states[..., o]), model.next_probs[..., o])
    return out


def brute_force(motions, starts, goals, swap=False, goal_reward=20.0, collision_reward=-10.0):
    """The team game built state by state from per-robot dense tables (robot 0 most significant):
    P[s, a, s'], r[s, a, s'] on every transition, the terminal mask and the initial distribution."""
    tables = [m.matrix() for m in motions]
    pose_counts = [m.num_poses for m in motions]
    action_counts = [m.num_actions for m in motions]
    joint_poses = list(itertools.product(*(range(n) for n in pose_counts)))
    joint_actions = list(itertools.product(*(range(n) for n in action_counts)))
    index = {poses: s for s, poses in enumerate(joint_poses)}
    num_states, num_actions = len(joint_poses), len(joint_actions)
    node_of = [[int(n) for n in m.pose_node] for m in motions]
    nodes = [tuple(node_of[k][p] for k, p in enumerate(ps)) for ps in joint_poses]
    terminal = np.array([node == tuple(goals) for node in nodes])
    pairs = list(itertools.combinations(range(len(motions)), 2))
    P = np.zeros((num_states, num_actions, num_states))
    r = np.zeros((num_states, num_actions, num_states))
    for s, ps in enumerate(joint_poses):
        for a, acts in enumerate(joint_actions):
            if terminal[s]:
                P[s, a, s] = 1.0
                continue
            # each robot's own successors, then every combination of them
            supports = [
                [(q, t[p, act, q]) for q in np.flatnonzero(t[p, act])]
                for t, p, act in zip(tables, ps, acts, strict=True)
            ]
            for combo in itertools.product(*supports):
                s2 = index[tuple(int(q) for q, _ in combo)]
                P[s, a, s2] += np.prod([prob for _, prob in combo])
                here, there = nodes[s], nodes[s2]
                crash = any(there[i] == there[j] for i, j in pairs)
                if swap:
                    crash |= any(
                        here[i] == there[j] and here[j] == there[i] and here[i] != there[i]
                        for i, j in pairs
                    )
                reward = goal_reward if terminal[s2] else 0.0
                r[s, a, s2] = reward + (collision_reward if crash else 0.0)
    initial = np.zeros(num_states)
    initial[index[tuple(starts)]] = 1.0
    return P, r, terminal, initial


def transition_rewards(model: TabularModel) -> np.ndarray:
    """r[s, a, s'] as recorded on each transition of positive probability (NaN elsewhere)."""
    out = np.full((model.num_states, model.num_joint_actions, model.num_states), np.nan)
    for s, a, o in zip(*np.nonzero(model.next_probs > 0), strict=True):
        s2 = model.next_states[s, a, o]
        value = model.next_rewards[s, a, o]
        assert np.isnan(out[s, a, s2]) or out[s, a, s2] == value
        out[s, a, s2] = value
    return out


@pytest.mark.parametrize("size", [2, 3])
@pytest.mark.parametrize("swap", [False, True])
def test_kronecker_build_equals_brute_force_on_grids(size, swap):
    env = grid_v0.parallel_env(size=size, swap_collision=swap)
    model = env.unwrapped.model
    motions = [env.unwrapped.world.motion] * 2
    P, r, terminal, initial = brute_force(
        motions, env.unwrapped.world.start_poses, env.unwrapped.world.goal_nodes, swap=swap
    )
    np.testing.assert_allclose(dense(model), P, atol=1e-12)
    np.testing.assert_array_equal(model.terminal, terminal)
    np.testing.assert_array_equal(model.initial, initial)
    recorded = transition_rewards(model)
    live = P > 0
    np.testing.assert_array_equal(recorded[live], r[live])
    np.testing.assert_allclose(model.rewards, (P * r).sum(axis=-1), atol=1e-12)
    # the paper's rewards: +20 on reaching the joint goal, -10 on a shared node
    assert set(np.unique(model.next_rewards[model.next_probs > 0])) <= {0.0, 20.0, -10.0, 10.0}
    assert (model.rewards[model.terminal] == 0).all()


def test_swap_collision_counts_crossing_an_edge():
    env_plain = grid_v0.parallel_env(size=2)
    env_swap = grid_v0.parallel_env(size=2, swap_collision=True)
    model = env_plain.unwrapped.model
    # robot_0 at (1, 0) moving E and robot_1 at (1, 1) moving W swap w.p. 0.81
    s = model.encode([2, 3])
    a = model.encode_actions([2, 3])
    swapped = model.encode([3, 2])
    for env, expected in ((env_plain, 0.0), (env_swap, -10.0)):
        m = env.unwrapped.model
        o = np.flatnonzero((m.next_states[s, a] == swapped) & (m.next_probs[s, a] > 0))
        assert len(o) == 1
        assert m.next_probs[s, a, o[0]] == pytest.approx(0.81)
        assert m.next_rewards[s, a, o[0]] == expected
        assert m.next_collisions[s, a, o[0]] == (expected < 0)


def test_three_robot_kronecker_build_equals_brute_force():
    grid = TopologicalMap.grid(2)
    motion = compass(grid)
    starts, goals = (2, 3, 0), (1, 0, 3)
    model = build_team_model([motion] * 3, starts, goals, swap_collision=True)
    assert model.num_states == 64 and model.num_joint_actions == 64
    P, r, terminal, initial = brute_force([motion] * 3, starts, goals, swap=True)
    np.testing.assert_allclose(dense(model), P, atol=1e-12)
    np.testing.assert_array_equal(model.terminal, terminal)
    np.testing.assert_array_equal(model.initial, initial)
    live = P > 0
    np.testing.assert_array_equal(transition_rewards(model)[live], r[live])


def test_terminal_rows_are_absorbing_with_zero_reward():
    model = grid_v0.parallel_env(size=3).unwrapped.model
    terminal = np.flatnonzero(model.terminal)
    assert len(terminal) == 1  # both robots at their goals: one joint state
    (t,) = terminal
    assert model.decode(t) == (2, 0)
    assert (model.next_states[t][model.next_probs[t] > 0] == t).all()
    assert (model.next_rewards[t] == 0).all()
    assert (model.next_collisions[t] == 0).all()


@pytest.mark.parametrize(
    "make",
    [
        lambda: grid_v0.parallel_env(size=2),
        lambda: grid_v0.parallel_env(size=3),
        lambda: grid_v0.parallel_env(size=4, swap_collision=True),
        lambda: maze_v0.parallel_env(),
        lambda: topo_v0.parallel_env(),
        lambda: topo_v0.parallel_env(world_map="A..\n.#.\n.Bc\nC.b\n#a#", max_cycles=10),
        lambda: topo_v0.parallel_env(
            world_map="A.b\n...\nB.a", motion="oriented", start_headings=("E", "W")
        ),
    ],
    ids=["grid2", "grid3", "grid4-swap", "maze", "topo-ring", "topo-3-robots", "topo-oriented"],
)
def test_transition_rows_sum_to_one_and_cdf_ends_at_one(make):
    model = make().unwrapped.model
    np.testing.assert_allclose(model.next_probs.sum(axis=-1), 1.0, atol=1e-9)
    assert (model.next_probs >= 0).all()
    assert ((model.next_states >= 0) & (model.next_states < model.num_states)).all()
    assert (model.next_cdf[..., -1] == 1.0).all()
    assert (np.diff(model.next_cdf, axis=-1) >= 0).all()
    assert model.initial.sum() == pytest.approx(1.0)
    assert model.gamma == 0.95


def test_joint_state_and_action_counts():
    for size, states in ((2, 16), (3, 81)):
        model = grid_v0.parallel_env(size=size).unwrapped.model
        assert model.num_states == states
        assert model.num_joint_actions == 16
        assert model.pose_counts == (size * size,) * 2
    env = maze_v0.parallel_env()
    assert env.unwrapped.world.map.num_nodes == 43
    model = env.unwrapped.model
    assert model.pose_counts == (172, 172)
    assert model.num_states == 29_584
    assert model.num_joint_actions == 9


def test_maze_model_build_time_is_reported():
    # not a timed test (the machine is shared): the time is printed, the bound is the benchmark's
    world = maze_v0.raw_env().world
    start = time.perf_counter()
    model = build_team_model([world.motion] * 2, world.start_poses, world.goal_nodes)
    elapsed = time.perf_counter() - start
    print(f"maze model build: {elapsed:.3f} s")
    assert model.num_states == 29_584


def test_encode_decode_round_trip_robot_0_most_significant():
    model = grid_v0.parallel_env(size=3).unwrapped.model
    assert model.encode([0, 0]) == 0
    assert model.encode([0, 1]) == 1
    assert model.encode([1, 0]) == 9
    assert model.encode((8, 8)) == 80
    assert model.decode(10) == (1, 1)
    assert isinstance(model.encode([2, 3]), int)
    assert all(isinstance(x, int) for x in model.decode(np.int64(5)))
    everything = np.arange(model.num_states)
    poses = model.decode(everything)
    assert poses.shape == (81, 2)
    np.testing.assert_array_equal(model.encode(poses), everything)
    np.testing.assert_array_equal(poses[:, 0], everything // 9)
    # joint actions likewise
    assert model.encode_actions([1, 2]) == 6
    assert model.decode_actions(6) == (1, 2)
    acts = model.decode_actions(np.arange(16))
    np.testing.assert_array_equal(model.encode_actions(acts), np.arange(16))


def test_encode_three_robots_and_oriented_poses():
    env = topo_v0.parallel_env(world_map="A..\n.#.\n.Bc\nC.b\n#a#")
    model = env.unwrapped.model
    n = model.pose_counts[0]
    assert model.encode([1, 2, 3]) == (1 * n + 2) * n + 3
    assert model.decode((1 * n + 2) * n + 3) == (1, 2, 3)
    maze = maze_v0.parallel_env().unwrapped
    # pose = node * 4 + heading; robot_0 starts facing E (1), robot_1 facing W (3)
    p0, p1 = maze.model.decode(maze.model.start_state)
    assert p0 == maze.world.map.starts[0] * 4 + 1
    assert p1 == maze.world.map.starts[1] * 4 + 3


def test_encode_decode_reject_bad_input():
    model = grid_v0.parallel_env(size=2).unwrapped.model
    with pytest.raises(ValueError, match="pose 4 of robot 1 is outside 0..3"):
        model.encode([1, 4])
    with pytest.raises(ValueError, match="pose -1 of robot 0"):
        model.encode([-1, 0])
    with pytest.raises(ValueError, match=r"one pose per robot \(2\)"):
        model.encode([1, 2, 3])
    with pytest.raises(TypeError, match="pose indices must be integers"):
        model.encode([1.0, 2])
    with pytest.raises(ValueError, match="joint state index 16 is outside 0..15"):
        model.decode(16)
    with pytest.raises(TypeError, match="must be an integer"):
        model.decode(1.5)
    with pytest.raises(ValueError, match="action 4 of robot 0"):
        model.encode_actions([4, 0])
    with pytest.raises(ValueError, match="joint action index -1"):
        model.decode_actions(-1)


def gather_twin(model: TabularModel) -> TabularModel:
    """The same arrays without the per-robot factors: `expected_next` takes the gather path."""
    return TabularModel(
        pose_counts=model.pose_counts,
        action_counts=model.action_counts,
        next_states=model.next_states,
        next_probs=model.next_probs,
        next_rewards=model.next_rewards,
        next_collisions=model.next_collisions,
        terminal=model.terminal,
        initial=model.initial,
        gamma=model.gamma,
    )


@pytest.mark.parametrize(
    "make",
    [
        lambda: grid_v0.parallel_env(size=2),
        lambda: grid_v0.parallel_env(size=3),
        lambda: maze_v0.parallel_env(),
        lambda: topo_v0.parallel_env(world_map="A..\n.#.\n.Bc\nC.b\n#a#"),
    ],
    ids=["grid2", "grid3", "maze", "topo-3-robots"],
)
def test_factored_expected_next_equals_gather(make):
    model = make().unwrapped.model
    assert model.motions is not None
    twin = gather_twin(model)
    rng = np.random.default_rng(0)
    for _ in range(3):
        values = rng.normal(size=model.num_states)
        np.testing.assert_allclose(
            model.expected_next(values), twin.expected_next(values), rtol=1e-10, atol=1e-10
        )


def test_tabular_model_validation():
    model = grid_v0.parallel_env(size=2).unwrapped.model
    fields = dict(
        pose_counts=model.pose_counts,
        action_counts=model.action_counts,
        next_states=model.next_states,
        next_probs=model.next_probs,
        next_rewards=model.next_rewards,
        next_collisions=model.next_collisions,
        terminal=model.terminal,
        initial=model.initial,
    )
    with pytest.raises(ValueError, match="gamma must be in"):
        TabularModel(**fields, gamma=0.0)
    broken = model.next_probs.copy()
    broken[3, 5, 0] += 0.5
    with pytest.raises(ValueError, match=r"transition row \(state 3, joint action 5\)"):
        TabularModel(**{**fields, "next_probs": broken})
    with pytest.raises(ValueError, match="next_states has shape"):
        TabularModel(**{**fields, "next_states": model.next_states[:4]})
    with pytest.raises(ValueError, match="at least 2 robots"):
        build_team_model([model.motions[0]], [0], [3])
    with pytest.raises(ValueError, match="got 2 start poses and 1 goal nodes"):
        build_team_model(model.motions, [2, 3], [1])  # no silent broadcast of one goal
    with pytest.raises(ValueError, match="got 3 start poses and 2 goal nodes"):
        build_team_model(model.motions, [2, 3, 0], [1, 0])


def test_oriented_team_model_marginals():
    # one robot's marginal over the joint transition is its own motion table
    grid = TopologicalMap.grid(2)
    motion = oriented(grid)
    model = build_team_model([motion, motion], (0, 13), (3, 0))
    assert model.num_states == 256 and model.num_joint_actions == 9
    P = dense(model).reshape(16, 16, 3, 3, 16, 16)  # p0 p1 a0 a1 p0' p1'
    T = motion.matrix()
    live = ~model.terminal.reshape(16, 16)
    marginal = P.sum(axis=5)  # over robot_1's next pose
    for p0, p1 in zip(*np.nonzero(live), strict=True):
        for a0, a1 in itertools.product(range(3), range(3)):
            np.testing.assert_allclose(marginal[p0, p1, a0, a1], T[p0, a0], atol=1e-12)
