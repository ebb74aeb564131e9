"""SB3 baselines (PPO/A2C/DQN, shared and central) on topo_nav worlds: budget, success, speed.

Trains each baseline for each budget and seed with the fixed defaults of `cql_agents.sb3`, then
evaluates the greedy policy on `--episodes` episodes (seeded 10_000 + episode, `cql_agents.metrics.evaluate`) and prints one
Markdown row per (world, baseline, budget): mean over seeds of

- success: the episode reached the joint goal with no collision; goal: it reached the joint goal
  (worst: the lowest goal rate of any seed);
- collision: at least one collision in the episode;
- return: mean discounted return (the model's gamma), next to V*(start) from value iteration;
- coord.: fraction of seeds meeting the benchmark criterion `Evaluation.coordinated`
  (success >= 99% and return >= 98% of V*(start));
- train goals: training episodes (all seeds, in shared mode one per agent slot) that ended at
  the joint goal;
- train seconds (wall; cpu: process CPU time, robust to a busy machine since torch uses one
  thread) and environment steps per wall second (joint transitions; shared mode trains
  ``n_agents`` SB3 slots per step).

    python benchmarks/sb3_baselines.py --envs grid2 grid3 --steps 5000 20000 --seeds 3
    python benchmarks/sb3_baselines.py --envs maze --baselines PPO-central --steps 200000 --seeds 1
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from cql_agents import metrics
from cql_agents.sb3 import train_sb3
from topo_nav_env import grid_v0, maze_v0
from topo_nav_env.solve import value_iteration

WORLDS = {
    "grid2": lambda: grid_v0.parallel_env(size=2),
    "grid3": lambda: grid_v0.parallel_env(size=3),
    "maze": lambda: maze_v0.parallel_env(),
}
EVAL_SEED = 10_000
BASELINES = ["PPO-shared", "A2C-shared", "DQN-shared", "PPO-central", "DQN-central"]


class GoalCounter(BaseCallback):
    """Counts training episodes that ended at the joint goal (terminated, not padded)."""

    def __init__(self) -> None:
        super().__init__()
        self.goals, self.first_goal_step = 0, None

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"], strict=True):
            if done and not info.get("TimeLimit.truncated") and not info.get("padded"):
                self.goals += 1
                if self.first_goal_step is None:
                    self.first_goal_step = self.num_timesteps
        return True


@dataclass
class Row:
    world: str
    baseline: str
    steps: int
    seeds: int
    success: float
    goal: float
    worst_goal: float
    collision: float
    ret: float
    ret_std: float
    v_star: float
    coordinated: float
    train_goals: int
    train_s: float
    cpu_s: float
    steps_per_s: float


def evaluate(policy, env_fn, episodes: int, v_star: float) -> tuple[float, ...]:
    """(success, goal, collision, return, coordinated) of greedy `policy`.

    Success, collision, return and the coordination criterion come from
    `cql_agents.metrics.evaluate`, the code every method is evaluated with; the goal rate (joint
    goal reached, collisions allowed) from the same episodes replayed here.
    """
    result = metrics.evaluate(policy, env_fn(), episodes=episodes, seed=EVAL_SEED)
    env, goal = env_fn(), 0
    for episode in range(episodes):
        observations, _ = env.reset(seed=EVAL_SEED + episode)
        while env.agents:
            observations, _, terms, _, _ = env.step(policy.predict(observations))
        goal += all(terms.values())
    return (
        result.success_rate,
        goal / episodes,
        result.collision_rate,
        result.mean_discounted_return,
        float(result.coordinated(v_star)),
    )


def run(world: str, baseline: str, steps: int, seeds: int, n_envs: int, episodes: int) -> Row:
    env_fn = WORLDS[world]
    model = env_fn().unwrapped.model
    v_star = float(value_iteration(model)[model.start_state].max())
    algo, mode = baseline.split("-")
    results, times, cpu, goals = [], [], [], 0
    for seed in range(seeds):
        start, start_cpu = time.perf_counter(), time.process_time()
        counter = GoalCounter()
        policy = train_sb3(
            env_fn,
            algo=algo,
            mode=mode,
            total_timesteps=steps,
            seed=seed,
            n_envs=n_envs,
            callback=counter,
        )
        goals += counter.goals
        times.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
        results.append(evaluate(policy, env_fn, episodes, v_star))
    res = np.array(results)
    return Row(
        world,
        baseline,
        steps,
        seeds,
        round(float(res[:, 0].mean()), 3),
        round(float(res[:, 1].mean()), 3),
        round(float(res[:, 1].min()), 3),
        round(float(res[:, 2].mean()), 3),
        round(float(res[:, 3].mean()), 2),
        round(float(res[:, 3].std()), 2),
        round(v_star, 2),
        round(float(res[:, 4].mean()), 2),
        goals,
        round(float(np.mean(times)), 1),
        round(float(np.mean(cpu)), 1),
        round(steps / float(np.mean(times))),
    )


def main(argv: list[str] | None = None) -> list[Row]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", nargs="+", default=["grid2", "grid3"], choices=sorted(WORLDS))
    parser.add_argument("--baselines", nargs="+", default=BASELINES, choices=BASELINES)
    parser.add_argument(
        "--steps",
        nargs="+",
        type=int,
        default=[20_000],
        help="training budgets in environment steps",
    )
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 per budget")
    parser.add_argument("--n-envs", type=int, default=4, help="env copies per VecEnv")
    parser.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args(argv)

    header = (
        "| world | baseline | steps | seeds | success | goal | worst goal | collision | return ± sd "
        "| V*(start) | coord. | train goals | train s | cpu s | steps/s |"
    )
    print(header)
    print("|" + "---|" * 15)
    rows = []
    for world in args.envs:
        for baseline in args.baselines:
            for steps in args.steps:
                r = run(world, baseline, steps, args.seeds, args.n_envs, args.episodes)
                rows.append(r)
                print(
                    f"| {r.world} | {r.baseline} | {r.steps} | {r.seeds} | {r.success:.2f} "
                    f"| {r.goal:.2f} | {r.worst_goal:.2f} | {r.collision:.2f} | {r.ret:.2f} ± {r.ret_std:.2f} "
                    f"| {r.v_star:.2f} | {r.coordinated:.2f} | {r.train_goals} | {r.train_s} | {r.cpu_s} | {r.steps_per_s} |",
                    flush=True,
                )
    if args.json:
        with open(args.json, "w") as f:
            json.dump([asdict(r) for r in rows], f, indent=1)
    return rows


if __name__ == "__main__":
    main()
