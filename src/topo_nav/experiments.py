"""The sweeps behind the README: the paper's experiments and the comparison of algorithms.

- `paper`: the paper's Figs. 4, 5 and 7, CQL on grid-2x2, grid-3x3 and maze-belief: cumulative
  reward and probability of coordination against steps, mean and 95% band over the seeds.
- `compare`: every algorithm on grid-2x2, grid-3x3, maze and maze-belief (and on warehouse when
  ``env="warehouse"`` asks for it); a table per world (`compare_table`) of steps to coordination,
  final success and collision rates, discounted return / V*, wall time and steps/s.

``robots`` gives the team sizes to run each world with (every size a run of its own, a table and
figures of its own); by default the worlds' default teams.

Both write their runs into ``out`` (resumable, see `topo_nav.sweep`), then
``paper.md`` / ``compare.md`` (tables over every finished run in ``out``) and PNGs (`plots`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from topo_nav import plots, registry
from topo_nav.results import compare_table, group_runs
from topo_nav.run_files import atomic_write
from topo_nav.spec import RunSpec
from topo_nav.sweep import Progress, execute
from topo_nav_env.checks import check_int

# default step budgets per run (override with --steps)
PAPER = {"grid-2x2": 20_000, "grid-3x3": 100_000, "maze-belief": 5_000_000}
# default run options per world (options given by the caller win): the belief maze needs
# millions of steps (the compiled backend) and hundreds of evaluation episodes (SE ~2% of Q*-MLS,
# ~1% for the final evaluation)
WORLD_OPTIONS = {
    "maze-belief": {
        "backend": "numba",
        "eval_interval": 250_000,
        "eval_episodes": 500,
        "final_episodes": 3_000,
    },
}
COMPARE = {"grid-2x2": 20_000, "grid-3x3": 100_000, "maze": 300_000, "maze-belief": 300_000}
# worlds `compare` runs only when `env` names them, with their default budgets
# (CQL with 2 robots on the warehouse: coordinated by 50,000-100,000 steps in seeds 0 and 1)
COMPARE_ON_REQUEST = {"warehouse": 300_000}
EXPERIMENTS = ("paper", "compare")


def _worlds(defaults: dict, env: str | None, on_request: dict) -> dict:
    if env is None:
        return dict(defaults)
    registry.env_entry(env)
    budgets = {**defaults, **on_request}
    if env not in budgets:
        raise registry.UnknownName(
            f"env {env!r} is not part of this experiment; choose from {', '.join(budgets)}"
        )
    return {env: budgets[env]}


def _options(world: str, algo: str, options: dict, learner_backend: str | None) -> dict:
    tabular = registry.ALGOS[algo].family == "tabular"
    defaults = {k: v for k, v in WORLD_OPTIONS.get(world, {}).items() if tabular or k != "backend"}
    options = {**defaults, **options}
    if learner_backend and tabular:
        options["backend"] = learner_backend
    if options.get("backend") == "python":
        del options["backend"]  # the default: the same run id as without the option
    return options


def specs_for(
    experiment: str,
    seeds: int = 10,
    steps: int | None = None,
    env: str | None = None,
    algos: Sequence[str] | None = None,
    options: dict | None = None,
    learner_backend: str | None = None,
    robots: Sequence[int] | None = None,
) -> list[RunSpec]:
    """The runs of `experiment` ("paper" or "compare"), each world with each team size of
    `robots` (None: its default team)."""
    if experiment not in EXPERIMENTS:
        raise registry.UnknownName(f"unknown experiment {experiment!r}; choose from {EXPERIMENTS}")
    seeds = check_int("seeds", seeds)
    if experiment == "paper":
        worlds = _worlds(PAPER, env, {})
    else:
        worlds = _worlds(COMPARE, env, COMPARE_ON_REQUEST)
    if algos is None:
        algos = ["cql"] if experiment == "paper" else list(registry.ALGOS)
    for algo in algos:
        registry.algo_entry(algo)
    options = options or {}
    teams: Sequence[int | None] = robots or [None]
    return [
        RunSpec(
            world,
            algo,
            seed,
            steps or budget,
            _options(world, algo, options, learner_backend),
            robots=team,
        )
        for world, budget in worlds.items()
        for team in teams
        for algo in algos
        for seed in range(seeds)
    ]


def run_experiment(
    experiment: str,
    out: str | Path,
    seeds: int = 10,
    steps: int | None = None,
    env: str | None = None,
    algos: Sequence[str] | None = None,
    options: dict | None = None,
    backend: str = "local",
    workers: int | None = None,
    learner_backend: str | None = None,
    progress: Progress | None = None,
    plot: bool = True,
    robots: Sequence[int] | None = None,
    **backend_options: Any,
) -> dict:
    """Run (or resume) `experiment` into `out`; tables and figures of everything in `out`."""
    specs = specs_for(experiment, seeds, steps, env, algos, options, learner_backend, robots)
    summaries = execute(
        specs, out, backend=backend, workers=workers, progress=progress, **backend_options
    )
    out = Path(out)
    groups = group_runs(out)
    tables = {world: compare_table(rows) for world, rows in groups.items()}
    text = f"# {experiment}\n\n" + "\n\n".join(
        f"## {world}\n\n{table}" for world, table in tables.items()
    )
    atomic_write(out / f"{experiment}.md", lambda tmp: tmp.write_text(text + "\n"))
    figures = plots.plot(out) if plot else []
    return {"summaries": summaries, "tables": tables, "figures": figures, "specs": specs}
