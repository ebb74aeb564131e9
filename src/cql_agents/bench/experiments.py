"""The sweeps behind the README: the paper's experiments and the comparison of algorithms.

- `paper`: the paper's Figs. 4, 5 and 7, CQL on grid-2x2, grid-3x3 and maze-belief: cumulative
  reward and probability of coordination against steps, mean and 95% band over the seeds.
- `compare`: every algorithm on grid-2x2, grid-3x3, maze and maze-belief; a table per world
  (`compare_table`) of steps to coordination, final success and collision rates, discounted
  return / V*, wall time and steps/s.

Both write their runs into ``out`` (resumable, see `cql_agents.bench.backends`), then
``paper.md`` / ``compare.md`` (tables over every finished run in ``out``) and PNGs (`plots`).
"""

from __future__ import annotations

import math
import warnings
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cql_agents.bench import registry
from cql_agents.bench.backends import execute
from cql_agents.bench.runs import RunSpec, read_metrics, read_summary

# default step budgets per run (override with --steps)
PAPER = {"grid-2x2": 20_000, "grid-3x3": 100_000, "maze-belief": 300_000}
PAPER_FIGURES = {"grid-2x2": "Fig. 4", "grid-3x3": "Fig. 5", "maze-belief": "Fig. 7"}
COMPARE = {"grid-2x2": 20_000, "grid-3x3": 100_000, "maze": 300_000, "maze-belief": 300_000}
EXPERIMENTS = ("paper", "compare")

# two-sided 95% Student t quantiles by degrees of freedom (normal beyond 30)
_T95 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
        2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
        2.060, 2.056, 2.052, 2.048, 2.045, 2.042]  # fmt: skip


def t95(n: int) -> float:
    """Half-width factor of a 95% confidence interval of a mean of n samples."""
    return _T95[n - 2] if 2 <= n <= 31 else (1.96 if n > 31 else math.nan)


def _worlds(defaults: dict, env: str | None) -> dict:
    if env is None:
        return dict(defaults)
    registry.env_entry(env)
    if env not in defaults:
        raise registry.UnknownName(
            f"env {env!r} is not part of this experiment; choose from {', '.join(defaults)}"
        )
    return {env: defaults[env]}


def _options(algo: str, options: dict, learner_backend: str | None) -> dict:
    options = dict(options)
    if learner_backend and learner_backend != "python" and registry.ALGOS[algo].family == "tabular":
        options["backend"] = learner_backend
    return options


def specs_for(
    experiment: str,
    seeds: int = 10,
    steps: int | None = None,
    env: str | None = None,
    algos: Sequence[str] | None = None,
    options: dict | None = None,
    learner_backend: str | None = None,
) -> list[RunSpec]:
    """The runs of `experiment` ("paper" or "compare")."""
    if experiment not in EXPERIMENTS:
        raise registry.UnknownName(f"unknown experiment {experiment!r}; choose from {EXPERIMENTS}")
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ValueError(f"seeds must be a positive integer, got {seeds!r}")
    worlds = _worlds(PAPER if experiment == "paper" else COMPARE, env)
    if algos is None:
        algos = ["cql"] if experiment == "paper" else list(registry.ALGOS)
    for algo in algos:
        registry.algo_entry(algo)
    options = options or {}
    return [
        RunSpec(world, algo, seed, steps or budget, _options(algo, options, learner_backend))
        for world, budget in worlds.items()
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
    progress=None,
    plot: bool = True,
    **backend_options,
) -> dict:
    """Run (or resume) `experiment` into `out`; tables and figures of everything in `out`."""
    specs = specs_for(experiment, seeds, steps, env, algos, options, learner_backend)
    summaries = execute(
        specs, out, backend=backend, workers=workers, progress=progress, **backend_options
    )
    out = Path(out)
    groups = group_runs(out)
    tables = {world: compare_table(rows) for world, rows in groups.items()}
    text = f"# {experiment}\n\n" + "\n\n".join(
        f"## {world}\n\n{table}" for world, table in tables.items()
    )
    (out / f"{experiment}.md").write_text(text + "\n")
    figures = []
    if plot:
        from cql_agents import plots

        figures = plots.plot(out)
    return {"summaries": summaries, "tables": tables, "figures": figures, "specs": specs}


# ---------------------------------------------------------------------- aggregation
def find_runs(out: str | Path) -> list[tuple[Path, dict]]:
    """(run dir, summary) of every finished run directly under `out`, sorted by run id."""
    out = Path(out)
    found = []
    for child in sorted(out.iterdir()) if out.is_dir() else []:
        if child.is_dir():
            summary = read_summary(child)
            if summary and "spec" in summary:
                found.append((child, summary))
    return found


def group_runs(out: str | Path) -> dict[str, dict[tuple[str, int], list[tuple[Path, dict]]]]:
    """``{env: {(algo, steps): [(run dir, summary), ...]}}`` in registry order."""
    groups: dict[str, dict] = defaultdict(lambda: defaultdict(list))
    for run_dir, summary in find_runs(out):
        groups[summary["env"]][(summary["algo"], summary["steps"])].append((run_dir, summary))
    algo_order = list(registry.ALGOS)
    env_order = list(registry.ENVS)
    ordered = {}
    for world in sorted(groups, key=lambda w: env_order.index(w) if w in env_order else 99):
        keys = sorted(groups[world], key=lambda k: (algo_order.index(k[0]), k[1]))
        ordered[world] = {key: groups[world][key] for key in keys}
    return ordered


def mean_band(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over axis 0 and the 95% confidence band of the mean (nan-aware)."""
    values = np.asarray(values, dtype=float)
    counts = np.sum(~np.isnan(values), axis=0)
    with warnings.catch_warnings(), np.errstate(invalid="ignore", divide="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(values, axis=0) if values.size else values
        std = np.nanstd(values, axis=0, ddof=1) if len(values) > 1 else np.zeros_like(mean)
        half = np.array([t95(int(n)) for n in np.atleast_1d(counts)]) * std / np.sqrt(counts)
    half = np.where(np.isnan(half), 0.0, half)
    return mean, mean - half, mean + half


def curves(
    run_dirs: Sequence[Path], columns: Sequence[str]
) -> tuple[np.ndarray, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """(steps, {column: (mean, low, high)}) over runs, on the steps every run logged.

    Each run's ``metrics.csv`` is read once for all `columns`.
    """
    tables = [read_metrics(Path(d) / "metrics.csv") for d in run_dirs]
    tables = [t for t in tables if t]
    if not tables:
        empty = np.array([])
        return empty, {column: (empty, empty, empty) for column in columns}
    common = set.intersection(*({row["step"] for row in t} for t in tables))
    steps = np.array(sorted(common))
    bands = {}
    for column in columns:
        values = np.array(
            [[row.get(column, math.nan) for row in t if row["step"] in common] for t in tables]
        )
        bands[column] = mean_band(values)
    return steps, bands


def _fmt_steps(value: float, checked_final: bool) -> str:
    if math.isinf(value):
        return "never"
    return f"≤ {value:,.0f}" if checked_final else f"{value:,.0f}"


def coordination_cell(summaries: Sequence[dict]) -> str:
    """Median and worst seed of steps to coordination, or "never within budget"."""
    values = [
        math.inf if s["steps_to_coordination"] is None else float(s["steps_to_coordination"])
        for s in summaries
    ]
    final = any(s.get("coordination_checked") == "final" for s in summaries)
    median, worst = float(np.median(values)), max(values)
    never = sum(math.isinf(v) for v in values)
    if never == len(values):
        return "never within budget"
    if math.isinf(median):
        best = _fmt_steps(min(values), final)
        return f"never within budget for {never}/{len(values)} seeds (fastest {best})"
    worst_text = f"never, {never}/{len(values)} seeds" if never else _fmt_steps(worst, final)
    return f"{_fmt_steps(median, final)} (worst {worst_text})"


def table_row(algo: str, steps: int, summaries: Sequence[dict]) -> dict:
    final = [s["final_evaluation"] for s in summaries]
    ratios = [f["return_ratio"] for f in final if f.get("return_ratio") is not None]
    return {
        "algo": algo,
        "budget": steps,
        "seeds": len(summaries),
        "steps_to_coordination": coordination_cell(summaries),
        "success_rate": float(np.mean([f["success_rate"] for f in final])),
        "collision_rate": float(np.mean([f["collision_rate"] for f in final])),
        "return_ratio": float(np.mean(ratios)) if ratios else math.nan,
        "wall_time": float(np.mean([s["wall_time"] for s in summaries])),
        "steps_per_second": float(np.mean([s["steps_per_second"] for s in summaries])),
    }


HEADER = (
    "| algo | steps/run | seeds | steps to coordination: median (worst seed) | final success "
    "| collision rate | return / V* | wall time/run | steps/s |\n"
    "|---|---:|---:|---|---:|---:|---:|---:|---:|"
)


def compare_table(groups: dict[tuple[str, int], list[tuple[Path, dict]]]) -> str:
    """A markdown table, one row per (algo, budget)."""
    lines = [HEADER]
    for (algo, steps), runs in groups.items():
        r = table_row(algo, steps, [s for _, s in runs])
        lines.append(
            f"| {algo} | {steps:,} | {r['seeds']} | {r['steps_to_coordination']} "
            f"| {r['success_rate']:.1%} | {r['collision_rate']:.1%} | {r['return_ratio']:.3f} "
            f"| {r['wall_time']:.1f} s | {r['steps_per_second']:,.0f} |"
        )
    return "\n".join(lines)
