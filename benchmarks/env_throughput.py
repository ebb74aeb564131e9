"""Throughput of the topo_nav worlds, next to a straightforward dict-based reference.

Run: ``python benchmarks/env_throughput.py`` (about a minute). Every number is the median of
`Config.repeats` timed repeats in this one process, by the wall clock; the same measured by the
process's CPU time is printed beside it (on a shared machine the wall clock also counts time
other processes hold the CPU). Measured:

1. `ParallelEnv.step` on the 3x3 grid (2 robots), actions drawn in advance as a list of dicts of
   Python ints, resetting when ``env.agents`` is empty; input validation stays on;
2. the same on the maze (29,584 joint states);
3. a straightforward dict-based implementation of the 3x3 grid team game written below (plain
   dicts for the moves, ``random.Random``, validates actions, builds the five return dicts), and the
   ratio ours / reference;
4. the API floor: building the action dict and the five return dicts alone;
5. `VectorTeamEnv` on the maze with 8,192 copies, joint actions drawn in advance;
6. the maze's model build and value iteration;
7. `ParallelEnv.step` with 4 robots on `WAREHOUSE` (32 nodes: shelves, aisles, starts and goals
   that cross; `warehouse_v0` with ``num_robots=4`` too when the package has it), stepped from the
   per-robot motion tables (the joint model, 10^6 states x 256 joint actions, is never built),
   and the ratio to (1);
8. in a fresh process: building a 4-robot world on a 100-node map (a 10 x 10 grid) and stepping it
   `Config.big_steps` times: wall time, and peak resident memory over the process's after its
   imports;
9. `ParallelEnv.step` with `FLEET_SIZES` robots on ``warehouse_v0(num_robots=N, aisles=N // 2)``
   (joint states far beyond int64), timed with (1) and (7), each as many robot-steps as the
   4-robot warehouse's loop: steps/s and the cost per robot-step over the 4-robot warehouse's.

Targets: (1) >= 400,000 steps/s and >= 1.4x (3); (2) >= 350,000 steps/s;
(5) >= 5,000,000 joint steps/s; (6) < 5 s in total. Many robots: (7) >= 150,000 steps/s and
>= 0.35x (1); (8) < 1 s and < 200 MB. Fleets: (9) >= 20,000 steps/s with 32 robots, and a
robot-step of 32 robots at most 1.5x the cost of one of 4 robots.
"""

from __future__ import annotations

import importlib.util
import json
import os
import random
import statistics
import subprocess
import sys
import time
from dataclasses import dataclass

import numpy as np

from topo_nav_env import grid_v0, maze_v0, solve, topo_v0
from topo_nav_env.model import build_team_model
from topo_nav_env.vector import VectorTeamEnv


@dataclass
class Config:
    steps: int = 200_000  # steps per timed repeat of the single-env loops
    repeats: int = 7  # timed repeats; the median is reported
    vector_envs: int = 8_192
    vector_steps: int = 200  # batch steps per repeat
    big_steps: int = 10_000  # steps of the 4-robot world on the 100-node map (8)
    seed: int = 0


FLEET_SIZES = (8, 16, 32)  # (9)
config = Config()
results: list[tuple[str, str, str]] = []


cpu: dict[str, float] = {}  # the same median per second of this process's CPU time


def median_rates(runs: dict[str, tuple]) -> dict[str, float]:
    """Median over repeats of count / seconds taken by each ``runs[name] = (run, count)``, the
    runs timed in alternation (every repeat times each once), so that all see the same load;
    one untimed warm-up of each first.

    Wall-clock time is the measurement; CPU time (`time.process_time`) is recorded beside it
    (in `cpu`) because on a shared machine the wall clock also counts the time other processes
    hold the CPU.
    """
    for run, _ in runs.values():
        run()
    rates: dict[str, list[float]] = {name: [] for name in runs}
    cpu_rates: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(config.repeats):
        for name, (run, count) in runs.items():
            start, start_cpu = time.perf_counter(), time.process_time()
            run()
            rates[name].append(count / (time.perf_counter() - start))
            cpu_rates[name].append(count / max(time.process_time() - start_cpu, 1e-9))
    for name in runs:
        cpu[name] = statistics.median(cpu_rates[name])
    return {name: statistics.median(values) for name, values in rates.items()}


def draw_actions(num_actions: int, count: int, seed: int, robots: int = 2) -> list[dict[str, int]]:
    rng = random.Random(seed)
    agents = [f"robot_{k}" for k in range(robots)]
    return [{agent: rng.randrange(num_actions) for agent in agents} for _ in range(count)]


def step_loop(env, actions):
    def run():
        for a in actions:
            env.step(a)
            if not env.agents:
                env.reset()

    return run


# ---------------------------------------------------------------- (1), (2) ParallelEnv.step
grid = grid_v0.parallel_env(size=3)
grid.reset(seed=config.seed)
grid_actions = draw_actions(4, config.steps, config.seed)

maze = maze_v0.parallel_env()
maze.reset(seed=config.seed)
maze_actions = draw_actions(3, config.steps, config.seed)


# ---------------------------------------------------------------- (3) dict-based reference
class ReferenceGridEnv:
    """The 3x3 grid team game written the straightforward way: dicts and `random.Random`."""

    MOVES = {0: (-1, 0), 1: (1, 0), 2: (0, 1), 3: (0, -1)}  # N, S, E, W

    def __init__(self, size=3, success_prob=0.9, max_cycles=200):
        self.size, self.max_cycles = size, max_cycles
        self.possible_agents = ["robot_0", "robot_1"]
        self.starts = {"robot_0": (size - 1, 0), "robot_1": (size - 1, size - 1)}
        self.goals = {"robot_0": (0, size - 1), "robot_1": (0, 0)}
        # transitions[(cell, action)] = [(next cell, probability), ...]
        self.transitions = {}
        for r in range(size):
            for c in range(size):
                for action, (dr, dc) in self.MOVES.items():
                    nr, nc = r + dr, c + dc
                    if 0 <= nr < size and 0 <= nc < size:
                        outcomes = [((nr, nc), success_prob), ((r, c), 1 - success_prob)]
                    else:
                        outcomes = [((r, c), 1.0)]
                    self.transitions[(r, c), action] = outcomes
        self.rng = random.Random()
        self.agents = []

    def reset(self, seed=None):
        if seed is not None:
            self.rng.seed(seed)
        self.agents = self.possible_agents[:]
        self.positions = dict(self.starts)
        self.cycles = 0
        obs = self._observation()
        return {agent: obs for agent in self.agents}, {agent: {} for agent in self.agents}

    def _observation(self):
        return tuple(r * self.size + c for r, c in self.positions.values())

    def step(self, actions):
        if not self.agents:
            raise ValueError("step() after the episode ended")
        if set(actions) != set(self.agents):
            raise ValueError(f"actions for {sorted(actions)}, expected {self.agents}")
        for agent, action in actions.items():
            if type(action) is not int or not 0 <= action < 4:
                raise ValueError(f"bad action {action!r} for {agent}")
        for agent in self.agents:
            u = self.rng.random()
            outcomes = self.transitions[self.positions[agent], actions[agent]]
            cell = outcomes[-1][0]
            for target, p in outcomes:
                if u < p:
                    cell = target
                    break
                u -= p
            self.positions[agent] = cell
        self.cycles += 1
        at_goal = all(self.positions[a] == self.goals[a] for a in self.agents)
        collision = self.positions["robot_0"] == self.positions["robot_1"]
        reward = 20.0 if at_goal else 0.0
        if collision:
            reward -= 10.0
        truncated = not at_goal and self.cycles >= self.max_cycles
        obs = self._observation()
        result = (
            {agent: obs for agent in self.agents},
            {agent: reward for agent in self.agents},
            {agent: at_goal for agent in self.agents},
            {agent: truncated for agent in self.agents},
            {agent: {"collision": collision} for agent in self.agents},
        )
        if at_goal or truncated:
            self.agents = []
        return result


reference = ReferenceGridEnv()
reference.reset(seed=config.seed)


# ---------------------------------------------------------------- (4) the API floor
def api_floor():
    agents = ["robot_0", "robot_1"]
    obs = np.zeros(2, dtype=np.int64)
    for pair in grid_actions:
        actions = {"robot_0": pair["robot_0"], "robot_1": pair["robot_1"]}
        (
            dict.fromkeys(agents, obs),
            dict.fromkeys(agents, 0.0),
            dict.fromkeys(agents, False),
            dict.fromkeys(agents, False),
            {agent: {"collision": actions is None} for agent in agents},
        )


# ---------------------------------------------------------------- (5) VectorTeamEnv
model = maze.unwrapped.model
venv = VectorTeamEnv(model, config.vector_envs, seed=config.seed)
venv.reset()
joint_actions = np.random.default_rng(config.seed).integers(
    0, model.num_joint_actions, size=(config.vector_steps, config.vector_envs)
)


def vector_run():
    for a in joint_actions:
        venv.step(a)


vector_rate = median_rates({"vector": (vector_run, config.vector_steps * config.vector_envs)})[
    "vector"
]


# ---------------------------------------------------------------- (6) maze model build + Q*
world = maze.unwrapped.world
build_times, solve_times, build_cpu, solve_cpu = [], [], [], []
for _ in range(5):
    start, start_cpu = time.perf_counter(), time.process_time()
    fresh = build_team_model([world.motion] * 2, world.start_poses, world.goal_nodes)
    build_times.append(time.perf_counter() - start)
    build_cpu.append(time.process_time() - start_cpu)
    start, start_cpu = time.perf_counter(), time.process_time()
    q = solve.value_iteration(fresh)
    solve_times.append(time.perf_counter() - start)
    solve_cpu.append(time.process_time() - start_cpu)
build_time, solve_time = statistics.median(build_times), statistics.median(solve_times)


# ---------------------------------------------------------------- (7) 4 robots, 32 nodes
WAREHOUSE = """
d.c.b.a.
.#.#.#.#
........
.#.#.#.#
A.B.C.D.
"""
warehouse = topo_v0.parallel_env(world_map=WAREHOUSE)
warehouse.reset(seed=config.seed)
warehouse_actions = draw_actions(4, config.steps, config.seed, robots=4)
loops = {
    "grid": (step_loop(grid, grid_actions), config.steps),
    "maze": (step_loop(maze, maze_actions), config.steps),
    "reference": (step_loop(reference, grid_actions), config.steps),
    "floor": (api_floor, config.steps),
    "warehouse": (step_loop(warehouse, warehouse_actions), config.steps),
}
if importlib.util.find_spec("topo_nav_env.warehouse_v0") is not None:
    from topo_nav_env import warehouse_v0

    world = warehouse_v0.parallel_env(num_robots=4)
    world.reset(seed=config.seed)
    num_actions = int(world.action_space("robot_0").n)
    world_actions = draw_actions(num_actions, config.steps, config.seed, robots=4)
    loops["warehouse_v0"] = (step_loop(world, world_actions), config.steps)
    for n in FLEET_SIZES:  # (9)
        fleet = warehouse_v0.parallel_env(num_robots=n, aisles=n // 2)
        fleet.reset(seed=config.seed)
        fleet_steps = config.steps * 4 // n  # the 4-robot loop's robot-steps
        fleet_actions = draw_actions(4, fleet_steps, config.seed, robots=n)
        loops[f"fleet_{n}"] = (step_loop(fleet, fleet_actions), fleet_steps)
rates = median_rates(loops)
grid_rate, maze_rate, reference_rate = rates["grid"], rates["maze"], rates["reference"]
floor_rate, warehouse_rate = rates["floor"], rates["warehouse"]
assert "model" not in vars(warehouse.unwrapped)  # stepped without the joint model
world_rates = {name: rates[name] for name in rates if name == "warehouse_v0"}
fleet_rates = {n: rates[f"fleet_{n}"] for n in FLEET_SIZES if f"fleet_{n}" in rates}


# ---------------------------------------------------------------- (8) 100 nodes, fresh process
BIG_WORLD = f"""
import json, os, random, time
def rss(field):
    with open("/proc/self/status") as status:
        return int(dict(line.split(":", 1) for line in status)[field].split()[0]) * 1024
from topo_nav_env import topo_v0
before = rss("VmRSS")
start = time.perf_counter()
grid = "\\n".join(["A.B.C.D...", *["." * 10] * 8, "...d.c.b.a"])
env = topo_v0.parallel_env(world_map=grid)
env.reset(seed=0)
rng = random.Random(0)
agents = env.possible_agents
for _ in range({config.big_steps}):
    env.step({{agent: rng.randrange(4) for agent in agents}})
    if not env.agents:
        env.reset()
elapsed = time.perf_counter() - start
print(json.dumps({{"seconds": elapsed, "memory": rss("VmHWM") - before,
                  "nodes": env.unwrapped.world.map.num_nodes, "robots": len(agents)}}))
"""
big = json.loads(
    subprocess.run(
        [sys.executable, "-c", BIG_WORLD], capture_output=True, text=True, check=True
    ).stdout
)


# ---------------------------------------------------------------- report
def per_second(rate: float) -> str:
    return f"{rate:,.0f} /s"


results = [
    (
        "ParallelEnv.step, grid 3x3",
        per_second(grid_rate),
        per_second(cpu["grid"]),
        ">= 400,000 /s",
    ),
    ("ParallelEnv.step, maze", per_second(maze_rate), per_second(cpu["maze"]), ">= 350,000 /s"),
    (
        "dict-based reference, grid 3x3",
        per_second(reference_rate),
        per_second(cpu["reference"]),
        "~280,000 /s (notes)",
    ),
    (
        "ours / reference (grid 3x3)",
        f"{grid_rate / reference_rate:.2f}x",
        f"{cpu['grid'] / cpu['reference']:.2f}x",
        ">= 1.4x",
    ),
    (
        "API floor: action dict + 5 dicts",
        f"{1e6 / floor_rate:.2f} us/step",
        f"{1e6 / cpu['floor']:.2f} us/step",
        "~1.5 us",
    ),
    (
        "  grid step cost over the floor",
        f"{1e6 / grid_rate - 1e6 / floor_rate:.2f} us",
        f"{1e6 / cpu['grid'] - 1e6 / cpu['floor']:.2f} us",
        "",
    ),
    (
        f"VectorTeamEnv, maze, {config.vector_envs:,} copies",
        per_second(vector_rate),
        per_second(cpu["vector"]),
        ">= 5,000,000 /s",
    ),
    ("maze model build", f"{build_time:.3f} s", f"{statistics.median(build_cpu):.3f} s", ""),
    ("maze value iteration", f"{solve_time:.3f} s", f"{statistics.median(solve_cpu):.3f} s", ""),
    (
        "maze build + value iteration",
        f"{build_time + solve_time:.3f} s",
        f"{statistics.median(build_cpu) + statistics.median(solve_cpu):.3f} s",
        "< 5 s",
    ),
    (
        "ParallelEnv.step, 4 robots, 32 nodes",
        per_second(warehouse_rate),
        per_second(cpu["warehouse"]),
        ">= 150,000 /s",
    ),
    (
        "  4 robots / grid 3x3 (2 robots)",
        f"{warehouse_rate / grid_rate:.3f}x",
        f"{cpu['warehouse'] / cpu['grid']:.3f}x",
        ">= 0.35x",
    ),
    *[
        (
            f"ParallelEnv.step, {name}(num_robots=4)",
            per_second(rate),
            per_second(cpu[name]),
            f"{rate / grid_rate:.3f}x grid 3x3",
        )
        for name, rate in world_rates.items()
    ],
    *[
        row
        for n, rate in fleet_rates.items()
        for row in (
            (
                f"ParallelEnv.step, warehouse_v0, {n} robots, {n // 2} aisles",
                per_second(rate),
                per_second(cpu[f"fleet_{n}"]),
                ">= 20,000 /s" if n == 32 else "",
            ),
            (
                f"  cost per robot-step / 4 robots' ({1e6 / (n * rate):.2f} us)",
                f"{4 * rates['warehouse_v0'] / (n * rate):.3f}x",
                f"{4 * cpu['warehouse_v0'] / (n * cpu[f'fleet_{n}']):.3f}x",
                "<= 1.5x" if n == 32 else "",
            ),
        )
    ],
    (
        f"{big['robots']} robots, {big['nodes']} nodes: build + {config.big_steps:,} steps",
        f"{big['seconds']:.3f} s",
        "",
        "< 1 s",
    ),
    (
        "  peak memory over the imports",
        f"{big['memory'] / 2**20:.1f} MiB",
        "",
        "< 200 MB",
    ),
]
print(
    f"median of {config.repeats} repeats (wall clock; by CPU time beside it); "
    f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; "
    f"V*(maze start) = {q[fresh.start_state].max():.4f}"
)
width = max(len(what) for what, *_ in results)
print(f"{'what':<{width}}  {'measured':>18}  {'by CPU time':>18}  reference / target")
for what, measured, by_cpu, target in results:
    print(f"{what:<{width}}  {measured:>18}  {by_cpu:>18}  {target}")
