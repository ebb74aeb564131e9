"""The PettingZoo worlds: API conformance, registration, determinism, dynamics, rendering."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pettingzoo
import pytest
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, render_test, state_test

import topo_nav_env
from topo_nav_env import grid_v0, maze_v0, topo_v0, warehouse_v0
from topo_nav_env.render import ansi_frame

MODULES = [grid_v0, maze_v0, topo_v0]
IDS = ["grid-v0", "maze-v0", "topo-v0"]
THREE_ROBOTS = "A..\n.#.\n.Bc\nC.b\n#a#"

# pettingzoo.test's advice for other kinds of spaces, and its notes on all-zero observations
pytestmark = [
    pytest.mark.filterwarnings("ignore:Observation space for each agent probably:UserWarning"),
    pytest.mark.filterwarnings("ignore:.*numpy array is all zeros:UserWarning"),
]


def within(count: int, n: int, p: float, sigmas: float = 5.0) -> bool:
    """`count` successes in `n` draws is within `sigmas` binomial standard errors of `n * p`."""
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p)) + 1e-9


# --------------------------------------------------------------------------- pettingzoo.test
@pytest.mark.parametrize("module", MODULES, ids=IDS)
def test_parallel_api(module):
    parallel_api_test(module.parallel_env(), num_cycles=300)


@pytest.mark.parametrize("module", MODULES, ids=IDS)
def test_aec_api(module):
    api_test(module.env(), num_cycles=300)


@pytest.mark.parametrize("module", MODULES, ids=IDS)
def test_render(module, capsys):
    render_test(module.env)
    assert capsys.readouterr().out  # "human" prints the text frames


@pytest.mark.parametrize("module", MODULES, ids=IDS)
def test_max_cycles(module):
    max_cycles_test(module)


@pytest.mark.parametrize("module", MODULES, ids=IDS)
def test_state(module):
    state_test(module.env(), module.parallel_env())


@pytest.mark.parametrize(
    "kwargs",
    [
        {"world_map": {"a": ["b", "c"], "b": ["d"], "c": ["d"]}, "starts": "ad", "goals": "da"},
        {"world_map": THREE_ROBOTS},
        {"world_map": "A.b\n...\nB.a", "motion": "oriented", "start_headings": ("E", "W")},
        {"world_map": "A.b\n...\nB.a", "motion": "graph"},
    ],
    ids=["adjacency", "ascii-3-robots", "ascii-oriented", "ascii-graph"],
)
def test_topo_variants_pass_the_api_tests(kwargs):
    parallel_api_test(topo_v0.parallel_env(**kwargs), num_cycles=200)
    api_test(topo_v0.env(**kwargs), num_cycles=200)


# --------------------------------------------------------------------------- registration
# PettingZoo's env registry (pettingzoo.make) came with 1.27; CI also runs on the floor, 1.24.3
needs_registry = pytest.mark.skipif(
    not hasattr(pettingzoo, "make"), reason="pettingzoo.make needs PettingZoo >= 1.27"
)


@needs_registry
@pytest.mark.parametrize("name", IDS)
def test_pettingzoo_make(name):
    kwargs = {"size": 3} if name == "grid-v0" else {}
    par = pettingzoo.make("parallel", f"topo_nav/{name}", **kwargs)
    assert isinstance(par, pettingzoo.ParallelEnv)
    obs, infos = par.reset(seed=0)
    assert set(obs) == set(infos) == {"robot_0", "robot_1"}
    par.step({agent: 0 for agent in par.agents})
    aec = pettingzoo.make("aec", f"topo_nav/{name}", **kwargs)
    assert isinstance(aec, pettingzoo.AECEnv)
    aec.reset(seed=0)
    assert aec.agent_selection == "robot_0"
    aec.step(0)
    assert aec.agent_selection == "robot_1"
    assert topo_nav_env.WORLDS[name].parallel_env().metadata["name"] == name.replace("-", "_")


@needs_registry
def test_make_passes_keyword_arguments():
    env = pettingzoo.make("parallel", "topo_nav/grid-v0", size=2, max_cycles=7)
    assert env.unwrapped.model.num_states == 16
    assert env.unwrapped.max_cycles == 7


def test_module_docstrings_document_the_worlds():
    for module in MODULES:
        assert module.__doc__ and "| Agents |" in module.__doc__
    assert "single-width corridor" in maze_v0.__doc__


# --------------------------------------------------------------------------- spaces and state
@pytest.mark.parametrize("module", MODULES, ids=IDS)
def test_spaces_and_full_observability(module):
    env = module.parallel_env()
    model = env.unwrapped.model
    for agent in env.possible_agents:
        assert env.observation_space(agent) is env.observation_space(agent)
        assert env.action_space(agent) is env.action_space(agent)
        assert isinstance(env.observation_space(agent), gymnasium.spaces.MultiDiscrete)
        np.testing.assert_array_equal(env.observation_space(agent).nvec, model.pose_counts)
        assert env.action_space(agent).n == model.action_counts[0]
    assert isinstance(env.state_space, gymnasium.spaces.Box)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(50):
        for agent in env.agents:
            assert obs[agent] in env.observation_space(agent)
            np.testing.assert_array_equal(obs[agent], env.state())
        assert env.state() in env.state_space
        assert model.encode(env.state()) == env.unwrapped.joint_state
        actions = {agent: int(rng.integers(env.action_space(agent).n)) for agent in env.agents}
        obs, *_ = env.step(actions)
        if not env.agents:
            obs, _ = env.reset()


def test_grid_starts_and_goals_follow_the_paper():
    env = grid_v0.parallel_env(size=3)
    obs, _ = env.reset(seed=0)
    grid = env.unwrapped.world.map
    assert tuple(obs["robot_0"]) == (grid.resolve((2, 0)), grid.resolve((2, 2)))
    assert env.unwrapped.world.goal_nodes == (grid.resolve((0, 2)), grid.resolve((0, 0)))
    assert env.possible_agents == ["robot_0", "robot_1"]


def test_unknown_agent_for_spaces():
    env = grid_v0.parallel_env()
    with pytest.raises(ValueError, match="unknown agent 'robot_9'"):
        env.action_space("robot_9")
    with pytest.raises(ValueError, match="unknown agent 'robot_9'"):
        env.observation_space("robot_9")


# --------------------------------------------------------------------------- rewards and episode end
def test_collision_goal_and_truncation():
    env = grid_v0.parallel_env(size=3, success_prob=1.0, max_cycles=3)
    model = env.unwrapped.model
    N, S, E, W = range(4)
    # robots at (1, 0) and (1, 2) both move into (1, 1): -10, the episode goes on
    env.reset(seed=0, options={"state": [3, 5]})
    _, rewards, terms, truncs, infos = env.step({"robot_0": E, "robot_1": W})
    assert rewards == {"robot_0": -10.0, "robot_1": -10.0}
    assert infos == {"robot_0": {"collision": True}, "robot_1": {"collision": True}}
    assert not any(terms.values()) and not any(truncs.values())
    assert env.unwrapped.last_collision
    assert env.unwrapped.joint_state == model.encode([4, 4])
    # both step onto their goals: +20 and every agent terminates
    env.reset(options={"state": [5, 3]})
    _, rewards, terms, truncs, infos = env.step({"robot_0": N, "robot_1": N})
    assert rewards == {"robot_0": 20.0, "robot_1": 20.0}
    assert terms == {"robot_0": True, "robot_1": True}
    assert truncs == {"robot_0": False, "robot_1": False}
    assert env.agents == []
    # nothing happens for max_cycles steps: truncation
    env.reset(options={"state": [6, 8]})
    for step in range(1, 4):
        _, rewards, terms, truncs, _ = env.step({"robot_0": W, "robot_1": E})
        assert rewards == {"robot_0": 0.0, "robot_1": 0.0}
        assert not any(terms.values())
        assert all(truncs.values()) == (step == 3)
    assert env.agents == []


def test_swap_collision_option_in_the_env():
    for swap, expected in ((False, 0.0), (True, -10.0)):
        env = grid_v0.parallel_env(size=2, success_prob=1.0, swap_collision=swap)
        env.reset(seed=0, options={"state": [2, 3]})
        _, rewards, _, _, infos = env.step({"robot_0": 2, "robot_1": 3})  # E and W: swap
        assert rewards["robot_0"] == expected
        assert infos["robot_0"]["collision"] == swap


def test_custom_rewards():
    env = grid_v0.parallel_env(
        size=2, success_prob=1.0, goal_reward=1.0, collision_reward=-0.5, gamma=0.9
    )
    assert env.unwrapped.model.gamma == 0.9
    env.reset(seed=0, options={"state": [2, 0]})
    _, rewards, _, _, _ = env.step({"robot_0": 0, "robot_1": 0})  # both end on (0, 0)
    assert rewards["robot_0"] == -0.5
    env.reset(options={"state": [0, 3]})
    _, rewards, terms, _, _ = env.step({"robot_0": 2, "robot_1": 3})  # to (0, 1) and (1, 0)
    assert rewards["robot_0"] == 0.0 and not terms["robot_0"]
    env.reset(options={"state": [0, 1]})
    _, rewards, terms, _, _ = env.step({"robot_0": 2, "robot_1": 3})  # swap onto the goals
    assert rewards["robot_0"] == 1.0 and terms["robot_0"]


def test_reset_state_option():
    env = maze_v0.parallel_env()
    model = env.unwrapped.model
    obs, _ = env.reset(seed=0, options={"state": 12345})
    assert env.unwrapped.joint_state == 12345
    np.testing.assert_array_equal(obs["robot_1"], model.decode(12345))
    obs, _ = env.reset(options={"state": (4, 9)})
    assert tuple(obs["robot_0"]) == (4, 9)
    obs, _ = env.reset()
    assert env.unwrapped.joint_state == model.start_state


# --------------------------------------------------------------------------- determinism
def rollout(env, seed: int, episodes: int) -> list:
    """`episodes` whole episodes after one reset(seed), random actions from a seeded generator;
    every obs, reward, termination and truncation."""
    rng = np.random.default_rng(seed)
    trajectory = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed) if episode == 0 else env.reset()
        trajectory.append(("reset", {a: tuple(o) for a, o in obs.items()}))
        while env.agents:
            actions = {a: int(rng.integers(env.action_space(a).n)) for a in env.agents}
            obs, rewards, terms, truncs, _ = env.step(actions)
            trajectory.append(({a: tuple(o) for a, o in obs.items()}, rewards, terms, truncs))
    return trajectory


@pytest.mark.parametrize(
    "make",
    [
        lambda: grid_v0.parallel_env(size=2, max_cycles=50),
        lambda: maze_v0.parallel_env(max_cycles=60),
        lambda: topo_v0.parallel_env(world_map=THREE_ROBOTS, max_cycles=40),
    ],
    ids=["grid", "maze", "topo-3-robots"],
)
def test_full_episode_determinism_across_resets(make):
    # pettingzoo 1.27's parallel_seed_test checks a single step; this compares whole episodes
    first, second = make(), make()
    trajectories = {}
    for seed in range(8):
        a, b = rollout(first, seed, episodes=4), rollout(second, seed, episodes=4)
        assert a == b, f"seed {seed}: two environments diverged"
        trajectories[seed] = a
    # re-seeding the same environment replays its trajectory
    assert rollout(first, 3, episodes=4) == trajectories[3]
    # different environment seeds (same action draws) give different trajectories
    other = rollout(make(), 1000, episodes=4)
    rng_same = rollout(make(), 0, episodes=4)
    assert rng_same == trajectories[0]
    assert len({repr(t) for t in trajectories.values()}) == len(trajectories)
    assert other != trajectories[0]


def test_env_seed_alone_changes_the_dynamics():
    # same actions, different env seeds: the stochastic outcomes differ
    actions = [{"robot_0": 1, "robot_1": 3}, {"robot_0": 0, "robot_1": 2}] * 40

    def states(seed):
        env = grid_v0.parallel_env(size=3, max_cycles=1000)
        env.reset(seed=seed, options={"state": [4, 4]})
        out = []
        for a in actions:
            env.step(a)
            out.append(env.unwrapped.joint_state)
        return out

    assert states(0) == states(0)
    assert states(0) != states(1)


# --------------------------------------------------------------------------- dynamics (statistical)
def sample_steps(env, state, actions: dict, n: int) -> list[tuple[int, ...]]:
    out = []
    for _ in range(n):
        env.reset(options={"state": state})
        obs, *_ = env.step(actions)
        out.append(tuple(int(x) for x in obs["robot_0"]))
    return out


def test_compass_dynamics_through_step():
    # n draws of one step; every frequency is checked within 5 binomial standard errors
    # (sd of a count = sqrt(n p (1 - p)); with n = 8000, 5 sd of the 0.9 share is 0.017)
    n = 8000
    env = grid_v0.parallel_env(size=3)
    env.reset(seed=123)
    N, S, E, W = range(4)
    samples = sample_steps(env, [4, 8], {"robot_0": N, "robot_1": W}, n)
    counts = {}
    for pair in samples:
        counts[pair] = counts.get(pair, 0) + 1
    expected = {(1, 7): 0.81, (1, 8): 0.09, (4, 7): 0.09, (4, 8): 0.01}
    assert set(counts) <= set(expected)
    for pair, p in expected.items():
        assert within(counts.get(pair, 0), n, p), (pair, counts)
    # into a wall: stays w.p. 1
    samples = sample_steps(env, [0, 8], {"robot_0": N, "robot_1": E}, 200)
    assert set(samples) == {(0, 8)}


def test_turn_dynamics_through_step():
    # 0.9 / 0.05 / 0.05 turns and 0.9 / 0.1 forward; 5 binomial standard errors, n = 8000
    n = 8000
    env = maze_v0.parallel_env()
    env.reset(seed=7)
    world = env.unwrapped.world.map
    cell = world.resolve((3, 7))  # in the corridor, free to the E
    left, right, forward = range(3)
    north = cell * 4 + 0
    east_cell = world.resolve((3, 8))
    other = world.resolve((1, 1)) * 4 + 1  # robot_1 in the far room facing E
    samples = sample_steps(env, [north, other], {"robot_0": left, "robot_1": right}, n)
    heading_0 = [pose[0] - cell * 4 for pose in samples]
    heading_1 = [pose[1] - (other - 1) for pose in samples]
    assert all(pose[0] // 4 == cell for pose in samples)
    for value, p in ((3, 0.9), (0, 0.05), (2, 0.05)):  # turn left from N: W, N, S
        assert within(heading_0.count(value), n, p), (value, heading_0.count(value))
    for value, p in ((2, 0.9), (1, 0.05), (3, 0.05)):  # turn right from E: S, E, W
        assert within(heading_1.count(value), n, p), (value, heading_1.count(value))
    samples = sample_steps(env, [cell * 4 + 1, other], {"robot_0": forward, "robot_1": forward}, n)
    moved = sum(pose[0] == east_cell * 4 + 1 for pose in samples)
    assert within(moved, n, 0.9)
    assert all(pose[0] in (cell * 4 + 1, east_cell * 4 + 1) for pose in samples)
    # robot_1 at (1, 1) facing E moves to (1, 2) w.p. 0.9
    assert within(sum(pose[1] == other + 4 for pose in samples), n, 0.9)
    # (1, 1) facing N is a wall: forward stays w.p. 1
    wall = world.resolve((1, 1)) * 4
    samples = sample_steps(env, [north, wall], {"robot_0": left, "robot_1": forward}, 200)
    assert {pose[1] for pose in samples} == {wall}


def test_graph_dynamics_through_step():
    n = 4000
    env = topo_v0.parallel_env()  # the ring, graph motion
    env.reset(seed=11)
    # node 0's neighbours are 1 and 7; action 2 is stay
    samples = sample_steps(env, [0, 4], {"robot_0": 1, "robot_1": 2}, n)
    assert within(sum(s[0] == 7 for s in samples), n, 0.9)
    assert {s[0] for s in samples} == {0, 7} and {s[1] for s in samples} == {4}


# --------------------------------------------------------------------------- rendering
def test_ansi_shows_robots_as_digits_and_goals():
    env = grid_v0.parallel_env(size=3, render_mode="ansi")
    env.reset(seed=0)
    assert env.render() == "b.a\n...\n0.1\n"
    env.reset(options={"state": [4, 4]})
    assert env.render() == "b.a\n.*.\n...\n"  # '*' marks robots sharing a cell
    env.reset(options={"state": [0, 1]})
    assert env.render() == "01a\n...\n...\n"  # robot_0 stands on b (robot_1's goal)


def test_ansi_keeps_one_character_a_cell_for_a_fleet():
    env = warehouse_v0.parallel_env(num_robots=64, aisles=32, render_mode="ansi")
    env.reset(seed=0)
    lines = env.render().splitlines()
    assert [len(line) for line in lines] == [10] * 65
    assert lines[1] == "#0......1#" and lines[19] == "#I......J#"  # robots 18, 19
    assert lines[21] == "#K......L#" and lines[31] == "#U......V#"  # 20, 21; 30, 31
    assert lines[2 * 18 + 1] == "#@......@#"  # robots 36 and 37 and later ones
    world = env.unwrapped.world
    goals = ansi_frame(world.map, [], world.goal_nodes).splitlines()  # no robot on them
    assert goals[1] == "#b......a#" and goals[25] == "#z......y#" and goals[27] == "#+......+#"


def test_maze_ansi_and_headings():
    env = maze_v0.parallel_env(render_mode="ansi")
    env.reset(seed=0)
    text = env.render()
    lines = text.splitlines()
    assert lines[0] == "###############"
    assert lines[1] == "#b...#...#...a#"
    assert lines[4] == "#0...##.##...1#"
    assert lines[-1] == "0:E  1:W"


@pytest.mark.parametrize(
    "make",
    [
        lambda **kw: grid_v0.parallel_env(size=3, **kw),
        lambda **kw: maze_v0.parallel_env(**kw),
        lambda **kw: topo_v0.parallel_env(**kw),
        lambda **kw: topo_v0.parallel_env(world_map=THREE_ROBOTS, **kw),
    ],
    ids=["grid", "maze", "topo-ring", "topo-3-robots"],
)
def test_rgb_array_frames(make):
    env = make(render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3
    world = env.unwrapped.world.map
    if world.shape is not None:
        assert frame.shape[:2] == (world.shape[0] * 16, world.shape[1] * 16)
    env.step({agent: 0 for agent in env.agents})
    assert env.render().shape == frame.shape
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 3  # walls, cells, goals, robots


def test_graph_map_ansi_lists_the_nodes():
    env = topo_v0.parallel_env(render_mode="ansi")
    env.reset(seed=0)
    lines = env.render().splitlines()
    assert len(lines) == 8
    assert lines[0].split() == ["0", "0"] and lines[4].split() == ["4", "1"]


def test_render_without_mode_warns_and_returns_none():
    env = grid_v0.parallel_env()
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="no render_mode"):
        assert env.render() is None


# --------------------------------------------------------------------------- topo_v0 inputs
def test_topo_default_ring():
    env = topo_v0.parallel_env()
    model = env.unwrapped.model
    assert env.unwrapped.world.map.num_nodes == 8
    assert model.num_states == 64 and model.action_counts == (3, 3)
    assert env.unwrapped.world.goal_nodes == (4, 0)


def test_topo_adjacency_dict_with_names():
    adjacency = {"dock": ["hall"], "hall": ["lab", "office"], "lab": [], "office": []}
    env = topo_v0.parallel_env(world_map=adjacency, starts=["dock", "lab"], goals=["lab", "dock"])
    obs, _ = env.reset(seed=0)
    names = env.unwrapped.world.map.names
    assert names == ("dock", "hall", "lab", "office")
    assert tuple(obs["robot_0"]) == (0, 2)
    assert env.action_space("robot_0").n == 4  # hall has 3 neighbours, plus stay


def test_topo_ascii_letters_three_robots():
    env = topo_v0.parallel_env(world_map=THREE_ROBOTS)
    assert env.possible_agents == ["robot_0", "robot_1", "robot_2"]
    model = env.unwrapped.model
    assert model.num_states == 12**3 and model.num_joint_actions == 64
    obs, _ = env.reset(seed=0)
    grid = env.unwrapped.world.map
    assert tuple(obs["robot_2"]) == tuple(grid.resolve(c) for c in ((0, 0), (2, 1), (3, 0)))
    rng = np.random.default_rng(0)
    while env.agents:
        _, rewards, _, _, _ = env.step({a: int(rng.integers(4)) for a in env.agents})
        assert len(rewards) == 3 and len(set(rewards.values())) == 1


def test_topo_networkx_graph():
    nx = pytest.importorskip("networkx")
    graph = nx.grid_2d_graph(2, 3)
    env = topo_v0.parallel_env(world_map=graph, starts=[(0, 0), (1, 2)], goals=[(1, 2), (0, 0)])
    assert env.unwrapped.world.map.num_nodes == 6
    assert env.unwrapped.world.motion.kind == "graph"
    parallel_api_test(env, num_cycles=100)


def test_topo_explicit_starts_on_an_ascii_map_and_motions():
    env = topo_v0.parallel_env(
        world_map="...\n...", starts=[(0, 0), (1, 2)], goals=[(1, 2), (0, 0)]
    )
    assert env.unwrapped.world.motion.kind == "compass"
    env = topo_v0.parallel_env(
        world_map="...\n...", starts=[(0, 0), (1, 2)], goals=[(1, 2), (0, 0)], motion="oriented"
    )
    assert env.unwrapped.model.pose_counts == (24, 24)
    assert env.unwrapped.model.decode(env.unwrapped.model.start_state) == (0, 20)  # facing N


def test_sim_state_round_trip_continues_the_same_trajectory():
    """`get_sim_state`/`set_sim_state` (the compiled backend's contract): a second instance set to
    the first's state, with the same Generator state, steps exactly as the first does."""
    first, second = maze_v0.parallel_env(), maze_v0.parallel_env()
    first.reset(seed=3)
    second.reset(seed=99)
    rng = np.random.default_rng(0)
    for _ in range(7):
        first.step({a: int(rng.integers(3)) for a in first.agents})
    second.set_sim_state(first.get_sim_state())
    second.np_random.bit_generator.state = first.np_random.bit_generator.state
    for _ in range(50):
        if not first.agents:
            break
        actions = {a: int(rng.integers(3)) for a in first.agents}
        a, b = first.step(actions), second.step(actions)
        assert first.joint_state == second.joint_state and a[1] == b[1] and a[4] == b[4]
    with pytest.raises(ValueError, match="state must be an integer in 0..29583, got 99999"):
        second.set_sim_state({**first.get_sim_state(), "state": 99999})
    with pytest.raises(ValueError, match="unknown agents"):
        second.set_sim_state({**first.get_sim_state(), "agents": ["robot_7"]})
