"""The sweeps behind the README: the paper's experiments and the comparison of algorithms.

- `paper`: the paper's Figs. 4, 5 and 7, CQL on grid-2x2, grid-3x3 and maze-belief: cumulative
  reward and probability of coordination against steps, mean and 95% band over the seeds.
- `compare`: every algorithm on grid-2x2, grid-3x3, maze and maze-belief; a table per world
  (`compare_table`) of steps to coordination, final success and collision rates, discounted
  return / V*, wall time and steps/s.

Both write their runs into ``out`` (resumable, see `topo_nav.sweep`), then
``paper.md`` / ``compare.md`` (tables over every finished run in ``out``) and PNGs (`plots`).
"""

from __future__ import annotations

import math
import warnings
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from topo_nav import registry
from topo_nav.evaluation import REFERENCE_SHARE
from topo_nav.run_files import read_metrics, read_summary
from topo_nav.spec import RunSpec
from topo_nav.sweep import execute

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
STEADY_SUCCESS = 0.97  # "stays coordinated": no later evaluation below this success rate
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
        RunSpec(world, algo, seed, steps or budget, _options(world, algo, options, learner_backend))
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
        from topo_nav import plots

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
            if summary is not None:
                found.append((child, summary))
    return found


def group_runs(out: str | Path) -> dict[str, dict[tuple[str, int], list[tuple[Path, dict]]]]:
    """``{env: {(algo, steps): [(run dir, summary), ...]}}`` in registry order."""
    groups: dict[str, dict] = defaultdict(lambda: defaultdict(list))
    for run_dir, summary in find_runs(out):
        groups[summary.env][(summary.algo, summary.steps)].append((run_dir, summary))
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
        math.inf if s.steps_to_coordination is None else float(s.steps_to_coordination)
        for s in summaries
    ]
    final = any(s.coordination_checked == "final" for s in summaries)
    median, worst = float(np.median(values)), max(values)
    never = sum(math.isinf(v) for v in values)
    if never == len(values):
        return "never within budget"
    if math.isinf(median):
        best = _fmt_steps(min(values), final)
        return f"never within budget for {never}/{len(values)} seeds (fastest {best})"
    worst_text = f"never, {never}/{len(values)} seeds" if never else _fmt_steps(worst, final)
    return f"{_fmt_steps(median, final)} (worst {worst_text})"


def stays_coordinated(rows: Sequence[dict], success: float = STEADY_SUCCESS) -> bool | None:
    """Whether every evaluation after the first coordinated one (success >= 99%, return >= 98%
    of V*) kept a success rate >= `success`; None when no evaluation coordinated."""
    evaluated = [r for r in rows if not math.isnan(r.get("eval_success_rate", math.nan))]
    for i, row in enumerate(evaluated):
        if row["eval_success_rate"] >= 0.99 and row.get("eval_return_ratio", 1.0) >= 0.98:
            return all(later["eval_success_rate"] >= success for later in evaluated[i + 1 :])
    return None


def table_row(algo: str, steps: int, runs: Sequence[tuple[Path, dict]]) -> dict:
    summaries = [s for _, s in runs]
    final = [s.final_evaluation for s in summaries]
    ratios = [f["return_ratio"] for f in final if f.get("return_ratio") is not None]
    metrics = [read_metrics(Path(d) / "metrics.csv") for d, _ in runs]
    ends = [t[-1]["coordination_probability"] for t in metrics if t]
    steady = [stays_coordinated(t) for t in metrics]
    row = {
        "algo": algo,
        "budget": steps,
        "seeds": len(summaries),
        "steps_to_coordination": coordination_cell(summaries),
        "success_rate": float(np.mean([f["success_rate"] for f in final])),
        "collision_rate": float(np.mean([f["collision_rate"] for f in final])),
        "return_ratio": float(np.mean(ratios)) if ratios else math.nan,
        "final_coordination_probability": float(np.nanmean(ends)) if ends else math.nan,
        "stays_coordinated": sum(v is True for v in steady),
        "coordinated_seeds": sum(v is not None for v in steady),
        "wall_time": float(np.mean([s.wall_time for s in summaries])),
        "steps_per_second": float(np.mean([s.steps_per_second for s in summaries])),
    }
    if all(s.references for s in summaries):
        shares = [f["reference_ratio"] for f in final]
        reached = [s.steps_to_reference or math.inf for s in summaries]
        row["reference_ratio"] = float(np.mean(shares))
        row["at_reference"] = sum(r >= REFERENCE_SHARE for r in shares)
        row["steps_to_reference"] = float(np.median(reached))  # inf: most seeds never
        row["reached_reference"] = sum(not math.isinf(r) for r in reached)
        refs = summaries[0].references["final"]
        row["qmdp_ratio"] = (
            refs["qmdp"]["mean_discounted_return"] / refs["q_mls"]["mean_discounted_return"]
        )
    return row


HEADER = (
    "| algo | steps/run | seeds | steps to coordination: median (worst seed) | final success "
    "| collision rate | return / V* | coordination prob. (end) | stays coordinated "
    "| wall time/run | steps/s |\n"
    "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|"
)
REFERENCE_HEADER = (
    "| algo | seeds | final return / Q*-MLS (mean) | seeds with final >= {share:.0%} Q*-MLS "
    "| first evaluation >= {share:.0%} Q*-MLS: median (seeds reaching it) | QMDP / Q*-MLS |\n"
    "|---|---:|---:|---:|---|---:|"
)


def compare_table(groups: dict[tuple[str, int], list[tuple[Path, dict]]]) -> str:
    """A markdown table, one row per (algo, budget); under sensor noise a second table against
    the reference planners (Q*-MLS, QMDP) evaluated on the same episodes."""
    lines, reference_lines = [HEADER], []
    for (algo, steps), runs in groups.items():
        r = table_row(algo, steps, runs)
        lines.append(
            f"| {algo} | {steps:,} | {r['seeds']} | {r['steps_to_coordination']} "
            f"| {r['success_rate']:.1%} | {r['collision_rate']:.1%} | {r['return_ratio']:.3f} "
            f"| {r['final_coordination_probability']:.3f} "
            f"| {r['stays_coordinated']}/{r['coordinated_seeds']} "
            f"| {r['wall_time']:.1f} s | {r['steps_per_second']:,.0f} |"
        )
        if "reference_ratio" in r:
            if not reference_lines:
                reference_lines.append(REFERENCE_HEADER.format(share=REFERENCE_SHARE))
            median = r["steps_to_reference"]
            reached = "never" if math.isinf(median) else f"{median:,.0f}"
            reference_lines.append(
                f"| {algo} | {r['seeds']} | {r['reference_ratio']:.3f} "
                f"| {r['at_reference']}/{r['seeds']} "
                f"| {reached} ({r['reached_reference']}/{r['seeds']}) | {r['qmdp_ratio']:.3f} |"
            )
    text = "\n".join(lines)
    if reference_lines:
        text += "\n\n" + "\n".join(reference_lines)
    return text
