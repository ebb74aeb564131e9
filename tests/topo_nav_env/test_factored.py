"""Stepping from the per-robot motion tables: the same trajectories as stepping the exact joint
model (for every seed, at every outcome boundary), a lazy model, many robots on big maps."""

from __future__ import annotations

import gc
import math
import pickle
import time
import tracemalloc
from itertools import combinations

import numpy as np
import pytest

from topo_nav_env import core, grid_v0, maze_v0, topo_v0, warehouse_v0
from topo_nav_env.core import TeamNavEnv, World
from topo_nav_env.maps import TopologicalMap
from topo_nav_env.motion import MotionModel, compass
from topo_nav_env.vector import VectorTeamEnv

WORLDS = {
    "grid3": lambda **kw: grid_v0.parallel_env(size=3, max_cycles=30, **kw),
    "grid2-swap": lambda **kw: grid_v0.parallel_env(size=2, swap_collision=True, **kw),
    "grid2-swap-step-cost": lambda **kw: grid_v0.parallel_env(
        size=2, swap_collision=True, step_reward=-0.5, **kw
    ),
    "maze": lambda **kw: maze_v0.parallel_env(max_cycles=60, **kw),
    "topo-ring": lambda **kw: topo_v0.parallel_env(max_cycles=40, **kw),
    "topo-3-robots": lambda **kw: topo_v0.parallel_env(
        world_map="A..\n.#.\n.Bc\nC.b\n#a#", max_cycles=40, **kw
    ),
    "topo-3-robots-swap": lambda **kw: topo_v0.parallel_env(
        world_map="A..\n.#.\n.Bc\nC.b\n#a#", swap_collision=True, max_cycles=40, **kw
    ),
    "oriented-swap": lambda **kw: topo_v0.parallel_env(
        world_map="A.b\n...\nB.a",
        motion="oriented",
        start_headings=("E", "W"),
        swap_collision=True,
        max_cycles=40,
        **kw,
    ),
}


@pytest.fixture(params=["memo", "factored"])
def stepper(request, monkeypatch):
    """Both steppers: small games keep joint rows (memo); MEMO_ROWS = 0 forces the per-robot
    rows everywhere (what games too large for the memo use)."""
    if request.param == "factored":
        monkeypatch.setattr(core, "MEMO_ROWS", 0)
        monkeypatch.setattr(core, "_DYNAMICS", type(core._DYNAMICS)())
    return request.param


def test_the_stepper_fixture_selects_the_stepper(stepper):
    env = grid_v0.parallel_env()
    assert (env.unwrapped._memo is None) == (stepper == "factored")


@pytest.mark.parametrize("world", list(WORLDS))
def test_trajectories_equal_the_joint_models_for_every_seed(world, stepper):
    # the model-based stepper (one VectorTeamEnv copy: one uniform per reset and per step from
    # the same seeded generator, the outcome by bisection of the joint row's cdf), 12 seeds of
    # 2,500 steps with resets
    make = WORLDS[world]
    for seed in range(12):
        env = make()
        model = env.unwrapped.model
        venv = VectorTeamEnv(model, 1, max_cycles=env.unwrapped.max_cycles)
        rng = np.random.default_rng(seed)
        env.reset(seed=seed)
        assert venv.reset(seed=seed)[0] == env.unwrapped.joint_state
        for step in range(2500):
            joint = int(rng.integers(model.num_joint_actions))
            actions = dict(zip(env.agents, model.decode_actions(joint), strict=True))
            _, rewards, terms, truncs, infos = env.step(actions)
            states, v_rewards, v_terms, v_truncs, info = venv.step(np.array([joint]))
            expected = (
                int(info["final_states"][0]),
                float(v_rewards[0]),
                bool(v_terms[0]),
                bool(v_truncs[0]),
                bool(info["collisions"][0]),
            )
            got = (
                env.unwrapped.joint_state,
                rewards["robot_0"],
                terms["robot_0"],
                truncs["robot_0"],
                infos["robot_0"]["collision"],
            )
            assert got == expected, f"seed {seed}, step {step}"
            if not env.agents:
                env.reset()
            assert states[0] == env.unwrapped.joint_state


def boundary_draws(cdf: np.ndarray) -> list[float]:
    """Draws on, just below and just above every cumulative probability of a joint row, and at
    both ends of [0, 1)."""
    draws = {0.0, float(np.nextafter(1.0, 0.0))}
    for c in cdf[cdf < 1.0]:
        draws |= {float(c), float(np.nextafter(c, 0.0)), float(np.nextafter(c, 1.0))}
    return sorted(draws)


def model_pick(model, state: int, joint_action: int, u: float) -> int:
    """The compiled learners' rule: outcomes of positive probability in order, the last at
    cumulative probability exactly 1, the first whose cumulative probability exceeds u."""
    positive = model.next_probs[state, joint_action] > 0
    cdf = model.next_cdf[state, joint_action][positive].copy()
    cdf[-1] = 1.0
    return int(model.next_states[state, joint_action][positive][np.searchsorted(cdf, u, "right")])


class TightRows(TeamNavEnv):
    """A 3x3 grid whose moves succeed w.p. 0.7 and whose rows sum to 1 - 6e-10 (within the
    1e-9 a MotionModel allows): the hierarchical pick must still follow the joint rows."""

    def _build_world(self) -> World:
        grid = TopologicalMap.grid(3)
        base = compass(grid, 0.7)
        prob = base.prob.copy()
        prob[..., 0] -= 6e-10 * (base.prob[..., 0] > 0)
        motion = MotionModel("compass", base.next_pose, prob, base.pose_node, base.action_names)
        return World(grid, motion, (6, 8), (2, 0), ("tight-rows",))


@pytest.mark.parametrize(
    "make",
    [WORLDS["grid2-swap"], WORLDS["topo-ring"], WORLDS["oriented-swap"], TightRows],
    ids=["grid2-swap", "topo-ring", "oriented-swap", "tight-rows"],
)
def test_every_outcome_boundary(make, stepper):
    # every joint action of (up to 150) states at draws where rounding can separate the
    # per-robot pick from the joint row's: the step must take the joint row's outcome (there the
    # margin check hands over to the joint row)
    env = make()
    model = env.unwrapped.model
    env.reset(seed=0)
    sim = env.get_sim_state()
    checked = 0
    live = np.flatnonzero(~model.terminal)
    for state in np.random.default_rng(0).permutation(live)[:150].tolist():
        for joint_action in range(model.num_joint_actions):
            actions = dict(
                zip(env.possible_agents, model.decode_actions(joint_action), strict=True)
            )
            for u in boundary_draws(model.next_cdf[state, joint_action]):
                env.set_sim_state({**sim, "uniforms": [u], "state": state, "cycles": 0})
                env.step(actions)
                assert env.joint_state == model_pick(model, state, joint_action, u), (state, u)
                checked += 1
    assert checked > 1000


def test_a_terminal_state_set_by_set_sim_state_is_absorbing(stepper):
    env = grid_v0.parallel_env(size=3)
    env.reset(seed=0)
    goal = env.unwrapped.model.encode([2, 0])  # robot_0 top-right, robot_1 top-left
    env.set_sim_state({**env.get_sim_state(), "state": goal})
    _, rewards, terms, _, infos = env.step({"robot_0": 1, "robot_1": 1})
    assert env.joint_state == goal and rewards["robot_0"] == 0.0 and terms["robot_0"]
    assert not infos["robot_0"]["collision"]


# --------------------------------------------------------------------------- the lazy model
def test_the_model_is_built_on_first_read_only():
    env = maze_v0.parallel_env(gamma=0.77)  # a model no other test builds
    assert "model" not in vars(env)
    env.reset(seed=0)
    for _ in range(100):
        env.step({"robot_0": 2, "robot_1": 2})
    assert "model" not in vars(env)
    model = env.model
    assert model is env.model and model.gamma == 0.77 and model.num_states == 172**2
    twin = pickle.loads(pickle.dumps(env))
    assert "model" not in vars(twin) and twin.model is model  # from the cache


def random_steps(env, count: int) -> None:
    """`count` steps of seeded random compass moves after ``reset(seed=0)``, resetting at the
    ends of episodes."""
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(count):
        env.step({a: int(rng.integers(4)) for a in env.agents})
        if not env.agents:
            env.reset()


def test_a_model_beyond_its_budget_does_not_stop_the_env():
    env = topo_v0.parallel_env(
        world_map="A......d\n.#.##.#.\nB......c\n.#.##.#.\nC......b\n.#.##.#.\nD......a",
        model_budget_bytes=2**30,
    )
    random_steps(env, 1000)
    with pytest.raises(MemoryError, match="needs about"):
        _ = env.model


# --------------------------------------------------------------------------- many robots
def ring_of(nodes: int) -> dict[int, list[int]]:
    return {k: [(k + 1) % nodes, (k + nodes // 2) % nodes] for k in range(nodes)}


def test_four_robots_on_a_100_node_map_are_light_and_fast():
    gc.collect()
    tracemalloc.start()
    start = time.process_time()
    try:
        env = topo_v0.parallel_env(
            world_map=ring_of(100), starts=[0, 25, 50, 75], goals=[50, 75, 0, 25]
        )
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        actions = [
            {a: int(x) for a, x in zip(env.possible_agents, row, strict=True)}
            for row in rng.integers(3, size=(5000, 4))
        ]
        for a in actions:
            env.step(a)
            if not env.agents:
                env.reset()
        elapsed = time.process_time() - start
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert env.unwrapped.joint_counts().num_states == 100**4
    assert "model" not in vars(env)
    assert peak < 20 * 2**20, peak
    assert elapsed < 5, elapsed  # (the benchmark's target: < 1 s)


EIGHT_ROBOTS = {
    "world_map": ring_of(400),
    "starts": [0, 50, 100, 150, 200, 250, 300, 350],
    "goals": [200, 250, 300, 350, 0, 50, 100, 150],
    "max_cycles": 1000,
}
BEYOND_INT64 = {  # each world and poses to reset to
    "8-robots-400-ring": (
        lambda: topo_v0.parallel_env(**EIGHT_ROBOTS),
        [351, 1, 51, 101, 151, 201, 251, 301],
    ),
    "64-robots-warehouse": (
        lambda: warehouse_v0.parallel_env(num_robots=64, aisles=32, max_cycles=1000),
        list(range(10, 74)),
    ),
}


def joint_index(poses, num_poses: int) -> int:
    return sum(int(p) * num_poses ** (len(poses) - 1 - k) for k, p in enumerate(poses))


@pytest.mark.parametrize("world", list(BEYOND_INT64))
def test_joint_states_beyond_int64_are_exact_python_ints(world):
    make, poses = BEYOND_INT64[world]
    env = make()
    counts = env.joint_counts()
    num_poses, num_actions = counts.pose_counts[0], counts.action_counts[0]
    assert counts.num_states == num_poses ** len(env.possible_agents) > 2**63
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(200):
        obs, *_ = env.step({a: int(rng.integers(num_actions)) for a in env.agents})
    state = env.joint_state
    assert type(state) is int and state == joint_index(obs["robot_0"], num_poses)
    assert env.get_sim_state()["state"] == state
    np.testing.assert_array_equal(env.observation_of(state), obs["robot_0"])
    np.testing.assert_array_equal(env.state(), obs["robot_0"])
    twin = make()
    twin.set_sim_state(env.get_sim_state())
    twin.np_random.bit_generator.state = env.np_random.bit_generator.state
    for _ in range(50):
        actions = {a: int(rng.integers(num_actions)) for a in env.agents}
        assert twin.step(actions)[1] == env.step(actions)[1]
        assert twin.joint_state == env.joint_state
    env.reset(options={"state": poses})
    assert env.joint_state == joint_index(poses, num_poses)
    assert math.log2(env.joint_state) > 63


def pairwise_collision(here: list[int], nodes: list[int]) -> bool:
    """The rule by its definition: two robots end on one node, or two trade nodes."""
    return len(set(nodes)) < len(nodes) or any(
        here[i] == nodes[j] and here[j] == nodes[i] and here[i] != nodes[i]
        for i, j in combinations(range(len(here)), 2)
    )


@pytest.mark.parametrize("num_robots", [4, 9, 16, 64])
def test_collisions_of_every_team_size_follow_the_pairwise_rule(num_robots):
    # few robots try every pair, more take one pass over the robots: both are the rule
    dynamics = warehouse_v0.parallel_env(num_robots=num_robots, aisles=32).unwrapped.dynamics
    assert (dynamics.pairs is None) == (num_robots > core.PAIR_CHECK_ROBOTS)
    rng = np.random.default_rng(num_robots)
    kinds = {"shared": 0, "traded": 0, "none": 0}
    for _ in range(3000):
        # half the robots move to nodes no robot was on, then two may share a start, end on
        # one node or trade nodes
        spots = rng.permutation(4 * num_robots).tolist()
        here, fresh = spots[:num_robots], spots[num_robots : 2 * num_robots]
        nodes = [t if rng.random() < 0.5 else h for h, t in zip(here, fresh, strict=True)]
        i, j = rng.choice(num_robots, 2, replace=False).tolist()
        if rng.random() < 0.2:
            here[i] = here[j]
        change = rng.integers(3)
        if change == 1:
            nodes[i] = nodes[j]
        elif change == 2:
            nodes[i], nodes[j] = here[j], here[i]
        expected = pairwise_collision(here, nodes)
        assert dynamics.collided(here, nodes) == expected, (here, nodes)
        shared = len(set(nodes)) < len(nodes)
        kinds["shared" if shared else "traded" if expected else "none"] += 1
    assert min(kinds.values()) > 100, kinds


def test_joint_rows_too_wide_to_enumerate_are_never_built(monkeypatch):
    # up to JOINT_ROW_OUTCOMES outcomes (16 robots of two) the joint row settles rounding at
    # the intervals' ends; beyond, the robots' rows alone decide, and a fleet steps at once
    assert warehouse_v0.parallel_env(num_robots=16, aisles=8).unwrapped.dynamics.margin > 0
    assert warehouse_v0.parallel_env(num_robots=8).unwrapped.dynamics.fresh_below == 0
    fleet = warehouse_v0.parallel_env(num_robots=17, aisles=9).unwrapped.dynamics
    assert fleet.margin == 0 and fleet.fresh_below == core.FRESH_BELOW

    def refuse(*args):
        raise AssertionError("a joint row was enumerated")

    monkeypatch.setattr(core.TeamDynamics, "joint_outcomes", refuse)
    random_steps(warehouse_v0.parallel_env(num_robots=32, aisles=16), 2000)


@pytest.mark.parametrize("num_robots", [16, 64])
def test_a_fleets_moves_succeed_at_their_rate_when_one_draw_cannot_hold_them(num_robots):
    # every robot moves east, then west, ...: each step spends some 0.47 bits a robot of its
    # draw, which 64 robots use up (53 bits): a fleet's pick then goes on with the next draw
    env = warehouse_v0.parallel_env(num_robots=num_robots, aisles=32, max_cycles=1000)
    env.reset(seed=0)
    unread = np.random.default_rng(0).random(2_000).tolist()  # (a sim state holds <= 2,048)
    env.set_sim_state({**env.get_sim_state(), "uniforms": unread})
    rows = env.unwrapped.dynamics.robot_rows
    steps, moves, successes = 400, 0, 0
    for t in range(steps):
        before = env.state().tolist()
        actions = {a: 2 + (t + k) % 2 for k, a in enumerate(env.agents)}  # E, W in turn
        env.step(actions)
        after = env.state().tolist()
        for k in range(num_robots // 2, num_robots):  # the later robots of each pick
            if len(rows[before[k]][actions[f"robot_{k}"]][0]) == 2:  # a move, not a wall
                moves += 1
                successes += after[k] != before[k]
    read = len(unread) - len(env.get_sim_state()["uniforms"])
    if num_robots == 16:  # the joint row's rule: one draw a step
        assert read == steps
    else:
        assert steps < read < 2 * steps
    assert abs(successes / moves - 0.9) < 4 * math.sqrt(0.9 * 0.1 / moves), (successes, moves)
