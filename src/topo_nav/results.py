"""Aggregation of run directories into tables: the numbers behind ``paper.md`` and the figures.

- `find_runs`, `group_runs`: the finished runs under an output directory, by world (env and
  team) and by (algorithm, budget);
- `curves`, `mean_band`, `t95`: mean and 95% confidence band over seeds of metrics columns;
- `coordination_cell`, `stays_coordinated`, `table_row`, `compare_table`: one markdown table per
  world (steps to coordination, final success and collision rates, discounted return / V*,
  coordination probability at the end, whether it stays coordinated, wall time and steps/s),
  then the reference planners' rows, and where there are reference planners (under sensor
  noise, or when the exact model is over its budget) a second table against them.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from topo_nav import registry
from topo_nav.evaluation import REFERENCE_SHARE
from topo_nav.run_files import METRICS, SUMMARY, RunFileError, read_metrics, read_run
from topo_nav.summary import RunSummary

log = logging.getLogger(__name__)
STEADY_SUCCESS = 0.97  # "stays coordinated": no later evaluation below this success rate
Runs = list[tuple[Path, RunSummary]]  # (run dir, summary) of the seeds of one (algo, budget)

# two-sided 95% Student t quantiles by degrees of freedom (normal beyond 30)
_T95 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179,
        2.160, 2.145, 2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064,
        2.060, 2.056, 2.052, 2.048, 2.045, 2.042]  # fmt: skip


def t95(n: int) -> float:
    """Half-width factor of a 95% confidence interval of a mean of n samples."""
    return _T95[n - 2] if 2 <= n <= 31 else (1.96 if n > 31 else math.nan)


def find_runs(out: str | Path) -> Runs:
    """(run dir, summary) of every finished run directly under `out`, sorted by run id.

    A directory whose ``summary.json`` cannot be read as one, or whose files differ from what
    it records (`topo_nav.run_files.read_run`), is left out with a logged warning saying why.
    """
    out = Path(out)
    found = []
    for child in sorted(out.iterdir()) if out.is_dir() else []:
        if child.is_dir() and (child / SUMMARY).exists():
            try:
                found.append((child, read_run(child)))
            except RunFileError as error:
                log.warning("%s; left out", error)
    return found


def group_runs(out: str | Path) -> dict[str, dict[tuple[str, int], Runs]]:
    """``{world: {(algo, steps): [(run dir, summary), ...]}}``, worlds (`RunSpec.world`: the
    env, and the team when it is not the env's default) in registry order, then by team size."""
    groups: dict[str, dict] = defaultdict(lambda: defaultdict(list))
    rank: dict[str, tuple[int, int]] = {}
    env_order = list(registry.ENVS)
    for run_dir, summary in find_runs(out):
        spec = summary.spec
        groups[spec.world][(spec.algo, spec.steps)].append((run_dir, summary))
        rank[spec.world] = (env_order.index(spec.env), spec.robots or 0)
    algo_order = list(registry.ALGOS)
    ordered = {}
    for world in sorted(groups, key=rank.__getitem__):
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
    tables = [read_metrics(Path(d) / METRICS) for d in run_dirs]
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


def coordination_cell(summaries: Sequence[RunSummary]) -> str:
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


def table_row(algo: str, steps: int, runs: Runs) -> dict:
    """The numbers of one table row over the seeds of (algo, budget)."""
    summaries = [s for _, s in runs]
    final = [s.final_evaluation for s in summaries]
    ratios = [f["return_ratio"] for f in final if f.get("return_ratio") is not None]
    metrics = [read_metrics(Path(d) / METRICS) for d, _ in runs]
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
        first = summaries[0].references
        assert first is not None  # every summary has references (checked above)
        names, refs = reference_names(first), first["final"]
        primary = next(iter(refs.values()))["mean_discounted_return"]
        row["reference"] = names[0]
        row["other_references"] = {
            label: result["mean_discounted_return"] / primary
            for label, result in zip(names[1:], list(refs.values())[1:], strict=True)
        }
    return row


def reference_names(references: dict[str, dict]) -> list[str]:
    """The printed names of a summary's reference planners, the first the compared one."""
    return [registry.REFERENCE_NAMES.get(key, key) for key in references["final"]]


def reference_rows(summary: RunSummary) -> list[str]:
    """Rows of the compare table for the reference planners of `summary`'s world: their final
    success, collision rate and return / V*, on the learner's final evaluation episodes."""
    assert summary.references is not None
    v_star, rows = summary.optimal_value, []
    for label, result in zip(
        reference_names(summary.references), summary.references["final"].values(), strict=True
    ):
        ratio = result["mean_discounted_return"] / v_star if v_star else math.nan
        rows.append(
            f"| {label} (reference) | - | - | - | {result['success_rate']:.1%} "
            f"| {result['collision_rate']:.1%} | {ratio:.3f} | - | - | - | - |"
        )
    return rows


HEADER = (
    "| algo | steps/run | seeds | steps to coordination: median (worst seed) | final success "
    "| collision rate | return / V* | coordination prob. (end) | stays coordinated "
    "| wall time/run | steps/s |\n"
    "|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|"
)
REFERENCE_HEADER = (
    "| algo | seeds | final return / {ref} (mean) | seeds with final >= {share:.0%} {ref} "
    "| first evaluation >= {share:.0%} {ref}: median (seeds reaching it) |{others}\n"
    "|---|---:|---:|---:|---|{rules}"
)


def compare_table(groups: dict[tuple[str, int], Runs]) -> str:
    """A markdown table, one row per (algo, budget), then one per reference planner; where there
    are reference planners (`registry.reference_policies`: under sensor noise, or when the exact
    model is over its budget) a second table against the first of them, on the same episodes."""
    lines: list[str] = [HEADER]
    reference_lines: list[str] = []
    planner_rows: list[str] = []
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
            others = r["other_references"]
            if not reference_lines:
                planner_rows = reference_rows(runs[0][1])
                reference_lines.append(
                    REFERENCE_HEADER.format(
                        ref=r["reference"],
                        share=REFERENCE_SHARE,
                        others="".join(f" {name} / {r['reference']} |" for name in others),
                        rules="---:|" * len(others),
                    )
                )
            median = r["steps_to_reference"]
            reached = "never" if math.isinf(median) else f"{median:,.0f}"
            reference_lines.append(
                f"| {algo} | {r['seeds']} | {r['reference_ratio']:.3f} "
                f"| {r['at_reference']}/{r['seeds']} "
                f"| {reached} ({r['reached_reference']}/{r['seeds']}) |"
                + "".join(f" {ratio:.3f} |" for ratio in others.values())
            )
    lines += planner_rows
    text = "\n".join(lines)
    if reference_lines:
        text += "\n\n" + "\n".join(reference_lines)
    return text
