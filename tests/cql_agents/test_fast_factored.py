"""The compiled backend on worlds of more than `MEMO_ROWS` (state, joint action) rows, which it
steps from the robots' motion rows like `TeamNavEnv.step` (never reading the model): the same
trajectories, draw for draw, through the whole learning loop and step by step without a model."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("numba")

from equality import assert_same  # noqa: E402
from test_fast import snapshot  # noqa: E402

from cql_agents import CQL, IndependentQ  # noqa: E402
from cql_agents.fast import arrays as kernel  # noqa: E402
from cql_agents.fast import loop
from cql_agents.fast.state import _env_arrays, _env_write_back, belief_arrays  # noqa: E402
from topo_nav_env import grid_v0, maze_v0, warehouse_v0  # noqa: E402

NO_MODEL = 2**20  # model_budget_bytes: far below any of these worlds' models
WORLDS = {
    "warehouse3": lambda **kw: warehouse_v0.parallel_env(num_robots=3, **kw),  # swaps collide
    "warehouse3_noswap": lambda **kw: warehouse_v0.parallel_env(
        num_robots=3, swap_collision=False, **kw
    ),
    "grid6_3": lambda **kw: grid_v0.parallel_env(size=6, num_robots=3, **kw),
    # a step cost (`TeamRules.step_reward`): the kernel reads the rule's code rewards
    "warehouse3_cost": lambda **kw: warehouse_v0.parallel_env(num_robots=3, step_reward=-0.5, **kw),
    "warehouse4": lambda **kw: warehouse_v0.parallel_env(num_robots=4, **kw),
    "warehouse8": lambda **kw: warehouse_v0.parallel_env(num_robots=8, **kw),  # 38**8 states
}


def factored(world) -> bool:
    """Whether the kernel steps `world` from its robots' motion."""
    return _env_arrays(world, world.dynamics.num_joint_actions, reset=False).factored


def test_the_stepper_follows_the_rows_python_steps_from():
    assert factored(WORLDS["warehouse3"]().unwrapped)
    assert factored(WORLDS["grid6_3"]().unwrapped)
    assert not factored(maze_v0.parallel_env().unwrapped)
    assert not factored(grid_v0.parallel_env(size=5, num_robots=3).unwrapped)  # 2**20 rows


@pytest.mark.parametrize(
    ("world", "cls", "tables"),
    [
        ("warehouse3", CQL, "sparse"),
        ("warehouse3", IndependentQ, "sparse"),
        ("warehouse3_noswap", IndependentQ, "sparse"),
        ("warehouse3_cost", IndependentQ, "sparse"),
        ("grid6_3", CQL, "dense"),
    ],
)
def test_whole_loop_identical_to_python(world, cls, tables):
    teams = [
        cls(WORLDS[world](), seed=7, backend=backend, tables=tables).learn(10_000, log_interval=500)
        for backend in ("python", "numba")
    ]
    assert factored(teams[1].env.unwrapped)
    assert sum(row["collisions"] for row in teams[0].logger.records) > 0
    assert_same(snapshot(teams[0]), snapshot(teams[1]))


class Twins:
    """Two envs of one world from one seed: `python` steps itself, `compiled` through the
    kernel's env (`_env_arrays`, `_env_advance`, `_env_reset`, `_env_write_back`)."""

    def __init__(self, make, seed: int) -> None:
        self.python, self.compiled = make().unwrapped, make().unwrapped
        self.python.reset(seed=seed)
        self.compiled.reset(seed=seed)
        self.num_robots = len(self.python.possible_agents)
        self.num_actions = int(self.python.action_space("robot_0").n)
        self.belief = belief_arrays(None, None)
        self.env = _env_arrays(self.compiled, self.num_actions**self.num_robots, reset=True)
        assert self.env.factored

    def put(self, state: int, uniforms: list[float] | None = None) -> None:
        """Both envs to joint `state` (and these next draws before the unread ones)."""
        _env_write_back(self.compiled, self.env, self.python.agents)
        for world in (self.python, self.compiled):
            sim = world.get_sim_state()
            if uniforms is not None:
                sim["uniforms"] = uniforms + sim["uniforms"]
            world.set_sim_state({**sim, "state": state, "cycles": 0})
        self.env = _env_arrays(self.compiled, self.num_actions**self.num_robots, reset=False)

    def step(self, actions: list[int]) -> tuple[bool, bool]:
        """One step of both, compared, (collision, terminated); both reset when the episode
        ends."""
        joint = 0
        for a in actions:
            joint = joint * self.num_actions + a
        s = int(self.env.ints[kernel.E_STATE])
        assert s == self.python.joint_state
        s2, key2, collision, terminated, reward, ok = loop.env_advance(
            s, joint, self.env, self.belief
        )
        _, rewards, terms, truncs, infos = self.python.step(
            {agent: a for agent, a in zip(self.python.possible_agents, actions, strict=True)}
        )
        assert ok and key2 == s2
        assert (s2, collision, terminated, reward) == (
            self.python.joint_state,
            infos["robot_0"]["collision"],
            terms["robot_0"],
            rewards["robot_0"],
        )
        if terminated or truncs["robot_0"]:
            loop.env_reset(self.env, self.belief)
            self.python.reset()
        return collision, terminated

    def assert_same_end(self) -> None:
        _env_write_back(self.compiled, self.env, self.python.agents)
        assert_same(self.python.get_sim_state(), self.compiled.get_sim_state())
        assert_same(
            self.python.np_random.bit_generator.state, self.compiled.np_random.bit_generator.state
        )


def random_state(twins: Twins, rng: np.random.Generator, at_goal: float) -> int:
    """A joint state with each robot at a pose of its goal node with probability `at_goal`."""
    dynamics = twins.python.dynamics
    nodes = np.array(dynamics.pose_node)
    state = 0
    for goal in dynamics.goals:
        poses = np.flatnonzero(nodes == goal) if rng.random() < at_goal else np.arange(len(nodes))
        state = state * len(nodes) + int(rng.choice(poses))
    return state


@pytest.mark.parametrize("world", ["warehouse3", "warehouse3_noswap", "grid6_3", "warehouse4"])
def test_steps_identical_to_python_without_the_model(world):
    """Random actions from random states, some with every robot at its goal (absorbing: only
    `set_sim_state` puts them there), others near it (goals are reached); no model is built."""
    twins = Twins(lambda: WORLDS[world](model_budget_bytes=NO_MODEL), seed=3)
    rng = np.random.default_rng(0)
    seen = set()
    for i in range(3_000):
        if i % 30 == 0:
            twins.put(random_state(twins, rng, at_goal=[1.0, 0.8, 0.0][i // 30 % 3]))
        seen.add(twins.step(rng.integers(twins.num_actions, size=twins.num_robots).tolist()))
    twins.assert_same_end()
    for env in (twins.python, twins.compiled):
        assert "model" not in vars(env) and env.model_within_budget() is None
    assert {(True, False), (False, True)} <= seen  # collisions, and goals reached


def test_eight_robots_joint_states_beyond_int32():
    twins = Twins(lambda: WORLDS["warehouse8"](model_budget_bytes=NO_MODEL), seed=5)
    rng = np.random.default_rng(1)
    for i in range(1_000):
        if i % 50 == 0:
            twins.put(random_state(twins, rng, at_goal=0.0))
        twins.step(rng.integers(twins.num_actions, size=twins.num_robots).tolist())
    assert twins.python.joint_state > 2**31
    twins.assert_same_end()


def boundary_draw(twins: Twins, state: int, actions: list[int], rng: np.random.Generator) -> float:
    """A draw at (or an ulp or 1e-12 beside) an end of one of the joint row's outcome intervals,
    or just below 1: where the hierarchical pick may round to another outcome than the row."""
    dynamics = twins.python.dynamics
    cdf, _ = dynamics.joint_outcomes(dynamics.decode(state), actions)
    c = float(rng.choice(cdf[:-1])) if len(cdf) > 1 else 1.0
    near = [np.nextafter(c, 0.0), c, np.nextafter(c, 1.0), c - 1e-12, c + 1e-12, 1.0 - 1e-12]
    return float(rng.choice(near)) % 1.0


@pytest.mark.parametrize("world", ["warehouse3", "grid6_3"])
def test_the_margin_hands_the_step_to_the_joint_row(world, monkeypatch):
    """Draws placed at the joint row's interval ends: Python takes the joint row there
    (`exact_poses`), and so does the kernel; picking hierarchically regardless differs."""
    twins = Twins(lambda: WORLDS[world](model_budget_bytes=NO_MODEL), seed=2)
    dynamics = twins.python.dynamics
    exact = []

    def counted(*args):
        exact.append(args)
        return type(dynamics).exact_poses(dynamics, *args)

    monkeypatch.setattr(dynamics, "exact_poses", counted)
    rng = np.random.default_rng(4)
    differs = 0
    for _ in range(600):
        actions = rng.integers(twins.num_actions, size=twins.num_robots).tolist()
        state = random_state(twins, rng, at_goal=0.0)
        twins.put(state, [boundary_draw(twins, state, actions, rng)])
        # the same draw without the margin: the hierarchical pick alone
        plain = twins.env._replace(motion=twins.env.motion._replace(margin=0.0))
        saved = twins.env.ints.copy()
        s = int(saved[kernel.E_STATE])
        joint = int(np.ravel_multi_index(actions, [twins.num_actions] * twins.num_robots))
        hierarchical, *_ = loop.env_advance(s, joint, plain, twins.belief)
        twins.env.ints[:] = saved
        twins.step(actions)
        differs += hierarchical != twins.python.joint_state
    assert len(exact) > 300
    assert differs > 0
    twins.assert_same_end()
